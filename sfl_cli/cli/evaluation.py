"""sfl cvar, dominate and eval: robustness of trained runs (SPEC §5)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import List, Optional

import typer
from rich.progress import Progress
from rich.table import Table

from sfl_cli.cli.common import app, print_json, progress_bar, stderr, stdout
from sfl_cli.errors import SflError

RUNS_HELP = ("A run directory written by `sfl train` (all its seeds), or some of its seeds as RUN:seed=1 or "
             "RUN:seed=0,2. Runs are labelled by directory name.")
LEVELS_HELP = ("Level set to evaluate on (Parquet, of the runs' env). Default: the env's shipped 10,000 solvable "
               "levels (levelsets/minigrid-10k.parquet, jaxnav-10k.parquet, jaxnav-multi-10k.parquet).")
NUM_LEVELS_HELP = ("Evaluate on the first N levels of the set only (a quicker, noisier estimate; the "
                   "published protocol uses all 10,000).")
EPISODES_HELP = "Independent episodes per level and pass, run in parallel to completion."


def _evaluation_progress(progress: Progress):
    """`track(description, total)` for the evaluation library: one bar per pass and seed."""
    def track(description: str, total: int):
        task = progress.add_task(description, total=total)
        return lambda done: progress.update(task, completed=done)

    return track


def _check_outputs(*paths) -> None:
    from sfl_cli import atomic

    for path in paths:
        if path is not None:
            atomic.check_writable(path)


def _mean_se(stats: dict) -> str:
    se = stats["se"]
    return f"{stats['mean']:.3f}" + (" ± —" if se is None or math.isnan(se) else f" ± {se:.3f}")


def _json_safe(value):
    """NaN (the SE of one seed) as null, so that --json output is strict JSON."""
    if isinstance(value, float) and math.isnan(value):
        return None
    if isinstance(value, dict):
        return {key: _json_safe(item) for key, item in value.items()}
    if isinstance(value, list):
        return [_json_safe(item) for item in value]
    return value


@app.command()
def cvar(
    run_dirs: List[str] = typer.Argument(..., metavar="RUN...", help=RUNS_HELP),
    levels: Optional[Path] = typer.Option(None, "--levels", help=LEVELS_HELP),
    num_levels: Optional[int] = typer.Option(None, "--num-levels", metavar="N", help=NUM_LEVELS_HELP),
    alphas: List[float] = typer.Option([], "--alpha", help="α in (0, 100]: CVaR over the worst α% of levels "
                                       "(repeatable). Default per env (SPEC §5): 1 2 5 10 20 50 100; Minigrid adds "
                                       "0.01 0.1, jaxnav-multi 0.1; XLand 1 2 5 10 20 30 ... 90 95 100. The worst "
                                       "α% is the ceil(α·N/100) lowest by "
                                       "pass A (ties in level-set order); α = 100 is the mean pass-A success."),
    episodes: int = typer.Option(10, "--episodes", help=EPISODES_HELP),
    as_json: bool = typer.Option(False, "--json", help="Print the results as JSON on stdout: {levels (the file), "
                                 "num_levels, episodes, runs: [{run, env, method, seeds, mean_success, cvar: {α: {mean, se, "
                                 "per_seed}}}]}; se is null for one seed."),
    plot: Optional[Path] = typer.Option(None, "--plot", help="Draw CVaR against α (log x, mean ± SE over seeds, one "
                                        "line per run) and mean success per run into this image file."),
    out: Optional[Path] = typer.Option(None, "--out", help="Also write cvar.json (the --json object) and "
                                       "per_level.parquet (run, method, seed, pass, level_id, success, mean_return, "
                                       "episodes) into this directory."),
):
    """CVaR of success at α (SPEC §5), two passes per seed: pass A ranks levels by success over EPISODES
    episodes, pass B (independent randomness) measures the worst α% again. Mean ± SE over seeds
    (SE = std(ddof=1)/sqrt(seeds); none for one seed). Per-level results are cached in RUN/eval/ and reused."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from sfl_cli import atomic
    from sfl_cli.evaluate import cvar as risk
    from sfl_cli.evaluate import inputs

    if episodes < 1:
        raise SflError(f"--episodes must be at least 1, got {episodes}")
    risk.validate_alphas(alphas or [100])
    _check_outputs(plot)
    if out is not None and out.exists() and not out.is_dir():
        raise SflError(f"--out {out} exists and is not a directory")
    if out is not None and not out.parent.is_dir():
        raise SflError(f"cannot write into {out}: directory {out.parent} does not exist")
    warn = lambda text: stderr.print(text, highlight=False, markup=False, soft_wrap=True)
    runs = inputs.load_runs(run_dirs, warn)
    level_set = inputs.load_levels(levels, runs, warn, num_levels)
    chosen = risk.validate_alphas(alphas or risk.ALPHAS.get(runs[0].env_name, risk.ALPHAS["jaxnav"]))
    stderr.print(f"evaluating {len(runs)} run(s) on {len(level_set):,} levels of {level_set.path}, {episodes} episodes "
                 f"per level; compiling ...", highlight=False, soft_wrap=True)
    with progress_bar() as progress:
        report, tables = risk.evaluate(runs, level_set, chosen, episodes, _evaluation_progress(progress))
    report = _json_safe(report)
    _draw_evaluation("cvar_figure", report, plot)
    if out is not None:
        out.mkdir(exist_ok=True)
        atomic.write_bytes(out / "cvar.json", (json.dumps(report, indent=2) + "\n").encode())
        sink = pa.BufferOutputStream()
        pq.write_table(pa.concat_tables(tables), sink)
        atomic.write_bytes(out / "per_level.parquet", sink.getvalue().to_pybytes())
    if as_json:
        print_json(report)
    else:
        print_cvar(report, len(level_set))
    if out is not None:
        stderr.print(f"wrote {out / 'cvar.json'}, {out / 'per_level.parquet'}", highlight=False)


def print_cvar(report: dict, count: int) -> None:
    from sfl_cli.evaluate.cvar import worst_count

    alphas = list(report["runs"][0]["cvar"])
    table = Table(title=f"CVaR of success on {count:,} levels of {report['levels']}, {report['episodes']} episodes "
                        f"per level (mean ± SE over seeds)", header_style="bold")
    table.add_column("")
    for run in report["runs"]:
        table.add_column(run["run"], justify="right")
    table.add_row("method", *[run["method"] for run in report["runs"]])
    table.add_row("seeds", *[",".join(map(str, run["seeds"])) for run in report["runs"]])
    table.add_row("mean success", *[_mean_se(run["mean_success"]) for run in report["runs"]])
    for alpha in alphas:
        table.add_row(f"CVaR α={alpha}%", *[_mean_se(run["cvar"][alpha]) for run in report["runs"]])
    stdout.print(table)
    partial = [alpha for alpha in alphas if float(alpha) < 100]
    if partial:
        stdout.print("α<100: mean pass-B success on the worst ceil(α·N/100) levels by pass A ("
                     + ", ".join(f"α={alpha}: {worst_count(float(alpha), count)}" for alpha in partial) + ")",
                     highlight=False)
    if "100" in alphas:
        stdout.print("α=100: the mean pass-A success over all levels (no second pass)", highlight=False)
    if any(len(run["seeds"]) == 1 for run in report["runs"]):
        stdout.print("— : no standard error from one seed", highlight=False)


@app.command()
def dominate(
    run_dirs: List[str] = typer.Argument(..., metavar="RUN_A RUN_B [RUN...]", help=RUNS_HELP + " RUN_A (x axis) is "
                                         "compared with each other run (y axis)."),
    levels: Optional[Path] = typer.Option(None, "--levels", help=LEVELS_HELP),
    num_levels: Optional[int] = typer.Option(None, "--num-levels", metavar="N", help=NUM_LEVELS_HELP),
    episodes: int = typer.Option(10, "--episodes", help=EPISODES_HELP + " Results of `sfl cvar` with the same "
                                 "levels and episodes are reused."),
    plot: Optional[Path] = typer.Option(None, "--plot", help="Draw the heatmaps (10×10 bins over [0, 1]², colour "
                                        "log(count+1), counts in the cells, y = x line) into this image file."),
    as_json: bool = typer.Option(False, "--json", help="Print as JSON on stdout: {levels, num_levels, episodes, reference, "
                                 "comparisons: [{run, better, equal, worse, counts}]}; counts[i][j] = levels with "
                                 "RUN_A's success in bin i and the other run's in bin j."),
):
    """Domination heatmaps (SPEC §5): per-level pass-A success averaged over seeds, RUN_A against each other
    run, and the fractions of levels where RUN_A is better, equal or worse."""
    from sfl_cli.evaluate import dominate as domination
    from sfl_cli.evaluate import inputs

    if len(run_dirs) < 2:
        raise SflError(f"dominate compares RUN_A with at least one other run; got {len(run_dirs)} run")
    if episodes < 1:
        raise SflError(f"--episodes must be at least 1, got {episodes}")
    _check_outputs(plot)
    warn = lambda text: stderr.print(text, highlight=False, markup=False, soft_wrap=True)
    runs = inputs.load_runs(run_dirs, warn)
    level_set = inputs.load_levels(levels, runs, warn, num_levels)
    stderr.print(f"comparing {len(runs)} runs on {len(level_set):,} levels of {level_set.path}; compiling ...",
                 highlight=False, soft_wrap=True)
    with progress_bar() as progress:
        report = domination.compare(runs, level_set, episodes, _evaluation_progress(progress))
    _draw_evaluation("domination_figure", report, plot)
    if as_json:
        print_json(report)
        return
    table = Table(title=f"{report['reference']} against each run, per level on {len(level_set):,} levels "
                        f"(success averaged over seeds)", header_style="bold")
    for column in ("run", f"{report['reference']} better", "equal", "worse"):
        table.add_column(column, justify="left" if column == "run" else "right")
    for comparison in report["comparisons"]:
        table.add_row(comparison["run"], *[f"{comparison[key]:.1%}" for key in ("better", "equal", "worse")])
    stdout.print(table)


def _draw_evaluation(figure: str, report: dict, plot: Optional[Path]) -> None:
    """Draw `report` with sfl_cli.plotting.evaluation.<figure> into `plot`, if one was asked for."""
    if plot is None:
        return
    from sfl_cli.plotting import evaluation

    getattr(evaluation, figure)(report, plot)
    stderr.print(f"wrote {plot}", highlight=False)


@app.command("eval")
def evaluate_test_set(
    run_dirs: List[str] = typer.Argument(..., metavar="RUN...", help=RUNS_HELP),
    test_set: Optional[str] = typer.Option(None, "--test-set", help="holdout (Minigrid's hold-out mazes), single or "
                                           "multi (JaxNav's single- and multi-robot maps), or a level-set file of "
                                           "the runs' env. Default: holdout for Minigrid, single for jaxnav, multi "
                                           "for jaxnav-multi."),
    episodes: int = typer.Option(10, "--episodes", help="Independent episodes per level."),
    as_json: bool = typer.Option(False, "--json", help="Print as JSON on stdout: {test_set, episodes, levels, runs: "
                                 "[{run, env, method, seeds, mean_success, levels: [{name, success, mean_return}]}]}, "
                                 "each statistic {mean, se, per_seed} over seeds (se null for one seed)."),
    plot: Optional[Path] = typer.Option(None, "--plot", help="Draw success and mean return per level (one bar per "
                                        "run) into this image file."),
):
    """Success and mean return on each hand-designed test level (SPEC §5), mean ± SE over seeds."""
    from sfl_cli.evaluate import inputs, testsets

    if episodes < 1:
        raise SflError(f"--episodes must be at least 1, got {episodes}")
    _check_outputs(plot)
    runs = inputs.load_runs(run_dirs, lambda text: stderr.print(text, highlight=False, markup=False, soft_wrap=True))
    name, levels = testsets.load(inputs.common_env(runs), test_set)
    with progress_bar() as progress:
        report = _json_safe(testsets.evaluate(runs, name, levels, episodes, _evaluation_progress(progress)))
    _draw_evaluation("hand_designed_figure", report, plot)
    if as_json:
        print_json(report)
        return
    table = Table(title=f"test set {report['test_set']}: {episodes} episodes per level (mean ± SE over seeds)",
                  header_style="bold")
    table.add_column("level")
    for run in report["runs"]:
        table.add_column(f"{run['run']} success", justify="right")
        table.add_column("return", justify="right")
    for index, level_name in enumerate(report["levels"]):
        cells = [text for run in report["runs"] for text in (_mean_se(run["levels"][index]["success"]),
                                                             _mean_se(run["levels"][index]["mean_return"]))]
        table.add_row(level_name, *cells)
    table.add_row("mean", *[text for run in report["runs"] for text in (_mean_se(run["mean_success"]), "")])
    stdout.print(table)
