"""sfl cvar, dominate and eval: robustness of trained runs (paper §6)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import List, Optional

import typer
from rich.progress import Progress
from rich.table import Table

from sfl_cli.cli.common import (app, bootstrap_seed_option, ci_method_option, print_json, progress_bar, samples_option,
                                stderr, stdout)
from sfl_cli.errors import SflError

RUNS_HELP = ("A run directory written by `sfl train` (all its seeds), or some of its seeds as RUN:seed=1 or "
             "RUN:seed=0,2; or a directory of imported results written by `sfl import-results` (docs/import.md). "
             "Runs are labelled by directory name.")
LEVELS_HELP = ("Level set to evaluate on (Parquet, of the runs' env). Default: the env's 10,000 solvable levels "
               "shipped with sfl of the distribution the runs trained on (minigrid-10k.parquet, 60 walls, or "
               "minigrid-25walls-10k.parquet; jaxnav-10k.parquet, fill 0.6, or jaxnav-fill0.3-10k.parquet; "
               "jaxnav-multi-10k.parquet; xland-10k.parquet; the repository's levelsets/, installed as package "
               "data); the paper's when none matches or the runs differ. A run trained at other env params than "
               "the set's gets a warning.")
NUM_LEVELS_HELP = ("Evaluate on the first N levels of the set only (a quicker, noisier estimate; the "
                   "published protocol uses all 10,000).")
EPISODES_HELP = "Independent episodes per level and pass, run in parallel to completion."
CI_HELP = ("Also give a LEVEL % bootstrap confidence interval (e.g. --ci 95) of every statistic, printed as "
           "0.62 [0.55, 0.68] and in the JSON as ci, ci_level, bootstrap_samples (docs/statistics.md).")
STRATIFIED_HELP = (" Stratified: every resample draws the levels and each run's seeds with replacement, "
                   "independently, and recomputes the statistic (over levels only for a one-seed run).")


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


def _bootstrap(ci, samples: int, seed: int, method: str, stratified: bool):
    """The --ci options -> a statistics.Bootstrap, or None without --ci (the others are checked anyway)."""
    from sfl_cli import statistics

    bootstrap = statistics.Bootstrap.from_options(ci, samples, seed, method)
    if stratified and method == "bca":
        raise SflError("--ci-method bca needs a statistic of one resampled sample, but cvar and dominate resample "
                       "seeds and levels together; use --ci-method percentile here (bca serves sfl eval)")
    return bootstrap


def _episodes(episodes) -> str:
    """"10 episodes per level", or what imported results without a recorded count say."""
    return "episodes per level not recorded" if episodes is None else f"{episodes} episodes per level"


def _missing(value) -> bool:
    return value is None or (isinstance(value, float) and math.isnan(value))


def _interval(interval, signed: bool = False) -> str:
    if interval is None or any(_missing(bound) for bound in interval):
        return "[—]"
    number = "{:+.3f}" if signed else "{:.3f}"
    return "[" + ", ".join(number.format(bound) for bound in interval) + "]"


def _mean_se(stats: dict) -> str:
    """mean ± SE, or mean [low, high] when the statistic has a bootstrap interval."""
    if "ci" in stats:
        return f"{stats['mean']:.3f} {_interval(stats['ci'])}"
    se = stats["se"]
    return f"{stats['mean']:.3f}" + (" ± —" if _missing(se) else f" ± {se:.3f}")


def _spread(report_runs: list) -> str:
    """What the ± or [ ] of a table means."""
    stats = report_runs[0]["mean_success"]
    return f"{stats['ci_level']:g} % bootstrap CI" if "ci" in stats else "mean ± SE over seeds"


def _warn(text: str) -> None:
    stderr.print(text, highlight=False, markup=False, soft_wrap=True)


def _warner(warned: list):
    """`_warn` that also keeps each line in `warned` (the `warnings` of --json)."""
    def warn(text: str) -> None:
        warned.append(text)
        _warn(text)

    return warn


def _load(run_dirs, warn):
    """The runs, with a warning for each one not finished, for unmatched compute, and one line for the runs
    started with other versions of sfl, jax, jaxlib, flax or optax than those installed."""
    from sfl_cli import runs as run_files
    from sfl_cli.evaluate import inputs

    runs = inputs.load_runs(run_dirs, warn)
    for line in inputs.status_warnings(runs):
        warn(line)
    trained = [run for run in runs if not run.imported]  # imported results record no versions
    mismatch = run_files.version_warning([run.trained.path for run in trained], [run.label for run in trained]) if trained else None
    if mismatch is not None:
        warn(mismatch)
    return runs


def _print_status(rows: list) -> None:
    """Per run: updates done / total (state), total env steps, wall seconds ("—" where not recorded)."""
    table = Table(title="what each run did (RUN/status.json)", header_style="bold")
    for column in ("run", "method", "updates", "state", "total env steps", "wall seconds"):
        table.add_column(column, justify="left" if column in ("run", "method", "state") else "right")
    shown = lambda value, form: "—" if value is None else form.format(value)
    for row in rows:
        table.add_row(row["run"], row["method"], f"{shown(row['updates_done'], '{}')} / {shown(row['updates_total'], '{}')}",
                      shown(row["state"], "{}"), shown(row["total_env_steps"], "{:,}"),
                      shown(row["wall_seconds"], "{:,.0f}"))
    stdout.print(table)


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
                                       "(repeatable). Default per env (paper §6): 1 2 5 10 20 50 100; Minigrid adds "
                                       "0.01 0.1, jaxnav-multi 0.1; XLand 1 2 5 10 20 30 ... 90 95 100. The worst "
                                       "α% is the ceil(α·N/100) lowest by "
                                       "pass A (ties in level-set order); α = 100 is the mean pass-A success."),
    episodes: int = typer.Option(10, "--episodes", help=EPISODES_HELP),
    compare: Optional[str] = typer.Option(None, "--compare", metavar="RUN", help="One of the RUN arguments: also "
                                          "give every other run's mean success and CVaR at each α minus this run's "
                                          "(with --ci, the interval of the difference, paired on the same resampled "
                                          "levels)."),
    ci: Optional[float] = typer.Option(None, "--ci", metavar="LEVEL", help=CI_HELP + STRATIFIED_HELP),
    bootstrap_samples: int = samples_option(),
    bootstrap_seed: int = bootstrap_seed_option(),
    ci_method: str = ci_method_option(),
    as_json: bool = typer.Option(False, "--json", help="Print the results as JSON on stdout: {levels (the file), "
                                 "num_levels, episodes, runs: [{run, env, method, seeds, updates_done, updates_total, "
                                 "state, total_env_steps, wall_seconds, mean_success, cvar: {α: {mean, se, "
                                 "per_seed}}}]}; se is null for one seed. --ci adds ci, ci_level, bootstrap_samples "
                                 "to each {mean, se, per_seed} and ci_over per run; --compare adds reference and "
                                 "differences: [{run, reference, mean_success, cvar: {α: {value, ci...}}}]. warnings: the lines "
                                 "warned on stderr (unfinished runs, unmatched compute, other package versions, runs "
                                 "trained at other env params than the level set's)."),
    plot: Optional[Path] = typer.Option(None, "--plot", help="Draw CVaR against α (log x, mean ± SE over seeds or "
                                        "the --ci interval, one line per run) and mean success per run into this "
                                        "image file."),
    out: Optional[Path] = typer.Option(None, "--out", help="Also write cvar.json (the --json object) and "
                                       "per_level.parquet (run, method, seed, pass, level_id, success, mean_return, "
                                       "episodes) into this directory (created, with its parents, if missing)."),
):
    """CVaR of success at α (paper §6), two passes per seed: pass A ranks levels by success over EPISODES
    episodes, pass B (independent randomness) measures the worst α% again. Mean ± SE over seeds
    (SE = std(ddof=1)/sqrt(seeds); none for one seed), or with --ci a stratified bootstrap interval.
    Per-level results are cached in RUN/eval/ and reused."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from sfl_cli import atomic
    from sfl_cli.evaluate import cvar as risk
    from sfl_cli.evaluate import inputs

    if episodes < 1:
        raise SflError(f"--episodes must be at least 1, got {episodes}")
    risk.validate_alphas(alphas or [100])
    bootstrap = _bootstrap(ci, bootstrap_samples, bootstrap_seed, ci_method, stratified=True)
    _check_outputs(plot)
    if out is not None and out.exists() and not out.is_dir():
        raise SflError(f"--out {out} exists and is not a directory")
    reference = None if compare is None else inputs.run_index(run_dirs, compare)
    if reference is not None and len(run_dirs) < 2:
        raise SflError(f"--compare {compare} needs at least one other run to compare with")
    warned = []
    runs = _load(run_dirs, _warner(warned))
    level_set = inputs.load_levels(levels, runs, _warner(warned), num_levels)
    episodes = inputs.episodes_of(runs, level_set, episodes, _warner(warned))
    chosen = risk.validate_alphas(alphas or risk.default_alphas(runs[0].env_name))
    stderr.print(f"evaluating {len(runs)} run(s) on {len(level_set):,} levels of {level_set.path}, {_episodes(episodes)}; "
                 f"compiling ...", highlight=False, soft_wrap=True)
    with progress_bar() as progress:
        report, tables = risk.evaluate(runs, level_set, chosen, episodes, _evaluation_progress(progress), bootstrap,
                                       reference)
    report = {**_json_safe(report), "warnings": warned}
    _draw_evaluation("cvar_figure", report, plot)
    if out is not None:
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise SflError(f"cannot create --out {out}: {error.strerror}")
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

    _print_status(report["runs"])
    alphas = list(report["runs"][0]["cvar"])
    table = Table(title=f"CVaR of success on {count:,} levels of {report['levels']}, {_episodes(report['episodes'])} "
                        f"({_spread(report['runs'])})", header_style="bold")
    table.add_column("")
    for run in report["runs"]:
        table.add_column(run["run"], justify="right")
    table.add_row("method", *[run["method"] for run in report["runs"]])
    table.add_row("seeds", *[",".join(map(str, run["seeds"])) for run in report["runs"]])
    table.add_row("mean success", *[_mean_se(run["mean_success"]) for run in report["runs"]])
    for alpha in alphas:
        table.add_row(f"CVaR α={alpha}%", *[_mean_se(run["cvar"][alpha]) for run in report["runs"]])
    stdout.print(table)
    if report.get("differences"):
        table = Table(title=f"difference against {report['reference']}", header_style="bold")
        table.add_column("")
        for difference in report["differences"]:
            table.add_column(f"{difference['run']} − {difference['reference']}", justify="right")
        rows = [("mean success", lambda difference: difference["mean_success"])]
        rows += [(f"CVaR α={alpha}%", lambda difference, alpha=alpha: difference["cvar"][alpha]) for alpha in alphas]
        for name, pick in rows:
            table.add_row(name, *[f"{pick(d)['value']:+.3f}" + (f" {_interval(pick(d)['ci'], True)}" if "ci" in pick(d)
                                                               else "") for d in report["differences"]])
        stdout.print(table)
    partial = [alpha for alpha in alphas if float(alpha) < 100]
    if partial:
        stdout.print("α<100: mean pass-B success on the worst ceil(α·N/100) levels by pass A ("
                     + ", ".join(f"α={alpha}: {worst_count(float(alpha), count)}" for alpha in partial) + ")",
                     highlight=False)
    if "100" in alphas:
        stdout.print("α=100: the mean pass-A success over all levels (no second pass)", highlight=False)
    _print_ci_notes(report["runs"])


def _print_ci_notes(report_runs: list) -> None:
    """What a bootstrap interval resampled, and what a dash means."""
    one_seed = [run["run"] for run in report_runs if len(run["seeds"]) == 1]
    if "ci" not in report_runs[0]["mean_success"]:
        if one_seed:
            stdout.print("— : no standard error from one seed", highlight=False)
        return
    stats = report_runs[0]["mean_success"]
    over = report_runs[0].get("ci_over")
    stdout.print(f"[low, high]: {stats['ci_level']:g} % bootstrap CI, {stats['bootstrap_samples']} resamples"
                 + (f" of {over}" if over else ""), highlight=False, markup=False)
    if one_seed and over != "seeds":
        stdout.print(f"one seed: the interval of {', '.join(one_seed)} is over levels only", highlight=False)
    elif one_seed:
        stdout.print(f"[—]: one seed gives no interval over seeds ({', '.join(one_seed)})", highlight=False,
                     markup=False)


@app.command()
def dominate(
    run_dirs: List[str] = typer.Argument(..., metavar="RUN_A RUN_B [RUN...]", help=RUNS_HELP + " RUN_A (x axis) is "
                                         "compared with each other run (y axis)."),
    levels: Optional[Path] = typer.Option(None, "--levels", help=LEVELS_HELP),
    num_levels: Optional[int] = typer.Option(None, "--num-levels", metavar="N", help=NUM_LEVELS_HELP),
    episodes: int = typer.Option(10, "--episodes", help=EPISODES_HELP + " Results of `sfl cvar` with the same "
                                 "levels and episodes are reused."),
    ci: Optional[float] = typer.Option(None, "--ci", metavar="LEVEL", help="Also give a LEVEL % bootstrap "
                                       "confidence interval (e.g. --ci 95) of the probability of improvement."
                                       + STRATIFIED_HELP),
    bootstrap_samples: int = samples_option(),
    bootstrap_seed: int = bootstrap_seed_option(),
    ci_method: str = ci_method_option(),
    plot: Optional[Path] = typer.Option(None, "--plot", help="Draw the heatmaps (10×10 bins over [0, 1]², colour "
                                        "log(count+1), counts in the cells, y = x line; P(A > B) in the title) into "
                                        "this image file."),
    as_json: bool = typer.Option(False, "--json", help="Print as JSON on stdout: {levels, num_levels, episodes, reference, "
                                 "runs: [{run, method, seeds, updates_done, updates_total, state, total_env_steps, "
                                 "wall_seconds}], comparisons: [{run, better, equal, worse, probability_of_improvement: "
                                 "{value, ci}, counts}]}; counts[i][j] = levels with RUN_A's success in bin i and the "
                                 "other run's in bin j; ci is null without --ci; warnings: the lines warned on stderr."),
):
    """Domination heatmaps (paper §6): per-level pass-A success averaged over seeds, RUN_A against each other
    run, the fractions of levels where RUN_A is better, equal or worse, and the probability of improvement
    P(A > B): per level, the fraction of (seed of A, seed of B) pairs where A's success is higher (ties
    count one half), averaged over levels."""
    from sfl_cli.evaluate import dominate as domination
    from sfl_cli.evaluate import inputs

    if len(run_dirs) < 2:
        raise SflError(f"dominate compares RUN_A with at least one other run; got {len(run_dirs)} run")
    if episodes < 1:
        raise SflError(f"--episodes must be at least 1, got {episodes}")
    bootstrap = _bootstrap(ci, bootstrap_samples, bootstrap_seed, ci_method, stratified=True)
    _check_outputs(plot)
    warned = []
    runs = _load(run_dirs, _warner(warned))
    level_set = inputs.load_levels(levels, runs, _warner(warned), num_levels)
    episodes = inputs.episodes_of(runs, level_set, episodes, _warner(warned))
    stderr.print(f"comparing {len(runs)} runs on {len(level_set):,} levels of {level_set.path}; compiling ...",
                 highlight=False, soft_wrap=True)
    with progress_bar() as progress:
        report = _json_safe(domination.compare(runs, level_set, episodes, _evaluation_progress(progress), bootstrap))
    report["warnings"] = warned
    _draw_evaluation("domination_figure", report, plot)
    if as_json:
        print_json(report)
        return
    _print_status(report["runs"])
    table = Table(title=f"{report['reference']} against each run, per level on {len(level_set):,} levels "
                        f"(success averaged over seeds)", header_style="bold")
    for column in ("run", f"{report['reference']} better", "equal", "worse", f"P({report['reference']} > run)"):
        table.add_column(column, justify="left" if column == "run" else "right")
    for comparison in report["comparisons"]:
        improvement = comparison["probability_of_improvement"]
        table.add_row(comparison["run"], *[f"{comparison[key]:.1%}" for key in ("better", "equal", "worse")],
                      f"{improvement['value']:.3f}" + (f" {_interval(improvement['ci'])}" if bootstrap else ""))
    stdout.print(table)
    if bootstrap:
        stdout.print(f"[low, high]: {bootstrap.level:g} % bootstrap CI of P, {bootstrap.samples} resamples of seeds "
                     f"and levels (levels only for a one-seed run)", highlight=False, markup=False)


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
    ci: Optional[float] = typer.Option(None, "--ci", metavar="LEVEL", help=CI_HELP + " Over seeds only: the "
                                       "hand-designed levels are a fixed set, not a sample (none for one seed)."),
    bootstrap_samples: int = samples_option(),
    bootstrap_seed: int = bootstrap_seed_option(),
    ci_method: str = ci_method_option(),
    as_json: bool = typer.Option(False, "--json", help="Print as JSON on stdout: {test_set, episodes, levels, runs: "
                                 "[{run, env, method, seeds, updates_done, updates_total, state, total_env_steps, "
                                 "wall_seconds, mean_success, levels: [{name, success, mean_return}]}]}, each "
                                 "statistic {mean, se, per_seed} over seeds (se null for one seed); --ci adds ci, "
                                 "ci_level, bootstrap_samples; warnings: the lines warned on stderr."),
    plot: Optional[Path] = typer.Option(None, "--plot", help="Draw success and mean return per level (one bar per "
                                        "run, error bars ± SE or the --ci interval) into this image file."),
):
    """Success and mean return on each hand-designed test level (paper Appendix D), mean ± SE over seeds (or a
    bootstrap interval over seeds with --ci)."""
    from sfl_cli.evaluate import inputs, testsets

    if episodes < 1:
        raise SflError(f"--episodes must be at least 1, got {episodes}")
    bootstrap = _bootstrap(ci, bootstrap_samples, bootstrap_seed, ci_method, stratified=False)
    _check_outputs(plot)
    warned = []
    runs = _load(run_dirs, _warner(warned))
    inputs.trained_only(runs, "sfl eval")
    name, levels = testsets.load(inputs.common_env(runs), test_set)
    with progress_bar() as progress:
        report = _json_safe(testsets.evaluate(runs, name, levels, episodes, _evaluation_progress(progress), bootstrap))
    report["warnings"] = warned
    _draw_evaluation("hand_designed_figure", report, plot)
    if as_json:
        print_json(report)
        return
    _print_status(report["runs"])
    table = Table(title=f"test set {report['test_set']}: {episodes} episodes per level ({_spread(report['runs'])})",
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
    if bootstrap:
        _print_ci_notes(report["runs"])
