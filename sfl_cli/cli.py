"""The `sfl` command line: parse, call the library, print (a table on stdout, or `--json`).

Progress bars and logs go to stderr. Bad input ends in one line on stderr and a non-zero exit code.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import List, Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from sfl_cli import __version__
from sfl_cli.errors import SflError

app = typer.Typer(
    name="sfl",
    help="Curriculum discovery for RL: Sampling For Learnability, UED baselines, JaxNav, CVaR evaluation.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
)
stdout = Console(soft_wrap=True)
stderr = Console(stderr=True)

ENV_HELP = ("Environment: minigrid, jaxnav (one robot), jaxnav-multi (4 robots by default; --set num_agents=N) or "
            "xland (XLand-Minigrid rulesets, the high-3m recipe).")
SET_HELP = "Override an environment parameter, KEY=VALUE (repeatable), e.g. --set n_walls=30."


def _version(value: bool):
    if value:
        print(f"sfl {__version__}")
        raise typer.Exit()


@app.callback()
def _main(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                       help="Print the version and exit.")):
    pass


def parse_sets(pairs: list[str]) -> dict[str, str]:
    values = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise SflError(f"--set expects KEY=VALUE, got {pair!r}")
        values[key.strip()] = value.strip()
    return values


def progress_bar() -> Progress:
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    TextColumn("ETA"), TimeRemainingColumn(), console=stderr, transient=True)


def print_json(data) -> None:
    sys.stdout.write(json.dumps(data, indent=2) + "\n")


def print_summary(summary: dict, title: str) -> None:
    table = Table(title=title, show_header=True, header_style="bold")
    table.add_column("")
    table.add_column("value", justify="right")
    table.add_row("file", summary["path"])
    table.add_row("env", summary["env"])
    table.add_row("params", ", ".join(f"{k}={v}" for k, v in summary["env_params"].items()))
    if summary.get("generator"):
        table.add_row("generator", ", ".join(f"{k}={v}" for k, v in summary["generator"].items()))
    table.add_row("levels", f"{summary['levels']:,}")
    if "acceptance_rate" in summary:
        table.add_row("acceptance rate", f"{summary['acceptance_rate']:.3f}")
    for name, stats in summary["metrics"].items():
        if stats["count"] == 0:
            table.add_row(name, "—")
        elif name == "solvable":
            table.add_row("solvable fraction", f"{stats['mean']:.3f}")
        else:
            table.add_row(f"mean {name}", f"{stats['mean']:.2f}  (min {stats['min']:g}, max {stats['max']:g})")
    stdout.print(table)


@app.command("sample-levels")
def sample_levels(
    env: str = typer.Option(..., "--env", help=ENV_HELP),
    n: int = typer.Option(..., "-n", "--num-levels", help="Number of levels to write."),
    output: Path = typer.Option(..., "-o", "--output", help="Output Parquet file."),
    seed: int = typer.Option(0, "--seed", help="Random seed: same arguments, same levels."),
    solvable_only: bool = typer.Option(False, "--solvable-only", help="Redraw unsolvable levels (vectorised)."),
    sets: List[str] = typer.Option([], "--set", help=SET_HELP),
    from_benchmark: Optional[Path] = typer.Option(None, "--from-benchmark", help="xland only: take the rulesets "
                                                  "from an xminigrid benchmark file on disk (e.g. "
                                                  "~/.xland_minigrid/high_3m_v3), N of them chosen by --seed "
                                                  "without replacement; nothing is downloaded."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing output file."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON on stdout."),
):
    """Sample a level set and store it as Parquet (one row per level)."""
    from sfl_cli import atomic, envs, generate

    overrides = parse_sets(sets)
    environment = envs.make(env, **overrides)  # validate everything before any work
    if n <= 0:
        raise SflError(f"-n must be positive, got {n}")
    if from_benchmark is not None and env != "xland":
        raise SflError(f"--from-benchmark reads xminigrid benchmark files; use it with --env xland, not {env}")
    atomic.check_writable(output, force)
    with progress_bar() as progress:
        task = progress.add_task(f"sampling {env} levels", total=n)
        on_chunk = lambda done: progress.update(task, completed=done)
        if from_benchmark is not None:
            from sfl_cli.envs.xland import benchmark_files

            summary = benchmark_files.write_level_set(from_benchmark, output, n, seed, environment.default_params,
                                                      force=force, on_chunk=on_chunk)
        else:
            summary = generate.write_level_set(output, env, n, seed, solvable_only, overrides, force=force,
                                               on_chunk=on_chunk)
    print_json(summary) if as_json else print_summary(summary, f"wrote {summary['levels']:,} levels")


@app.command()
def info(
    path: Path = typer.Argument(..., help="A level-set Parquet file or a run directory."),
    level: Optional[str] = typer.Option(None, "--level", help="Also show these rows (comma-separated indices) in "
                                        "words: xland's goal, rules and objects."),
    as_json: bool = typer.Option(False, "--json", help="Print as JSON on stdout."),
):
    """Show what a level set holds (env, params, generator, count, metrics) or summarise a run."""
    if path.is_dir():
        from sfl_cli import runs

        summary = runs.summarize(path)
        print_json(summary) if as_json else print_run(summary)
        return
    from sfl_cli import levelsets

    summary = levelsets.summarize(path)
    if level is not None:
        indices = parse_indices(level, "--level")
        summary["level_texts"] = [{"index": i, "text": text} for i, text in zip(indices, level_texts(path, indices))]
    if as_json:
        print_json(summary)
        return
    print_summary(summary, str(path))
    for entry in summary.get("level_texts", []):
        stdout.print(f"level {entry['index']}:\n{entry['text']}", highlight=False, markup=False)


def parse_indices(text: str, option: str) -> list[int]:
    try:
        return [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise SflError(f"{option} expects comma-separated integers, got {text!r}")


def check_level_texts(path: Path):
    """The env of level set `path`, if its levels have a text form (`env.level_text`); SflError otherwise."""
    from sfl_cli import envs, levelsets

    env = envs.make(levelsets.read_metadata(path)[0]["env"])
    if not hasattr(env, "level_text"):
        raise SflError(f"{env.name} levels have no text form here (xland rulesets do)")
    return env


def level_texts(path: Path, indices: list[int]) -> list[str]:
    """Rows `indices` of level set `path` in words."""
    import operator

    import jax

    from sfl_cli import levelsets

    env = check_level_texts(path)
    level_set = levelsets.read(path)
    bad = [i for i in indices if not 0 <= i < len(level_set)]
    if bad:
        raise SflError(f"index {bad[0]} is out of range: {path} holds {len(level_set)} levels")
    return [env.level_text(jax.tree.map(operator.itemgetter(i), level_set.levels), level_set.params) for i in indices]


def print_run(summary: dict) -> None:
    table = Table(title=f"run {summary['path']}", show_header=False)
    table.add_column("")
    table.add_column("value", justify="right")
    for key in ("env", "method", "preset", "seeds"):
        table.add_row(key, str(summary[key]))
    status = summary["status"]
    if status:
        table.add_row("updates", f"{status['updates_done']} / {status['updates_total']} ({status['state']})")
        table.add_row("elapsed", f"{status.get('elapsed_seconds', 0):.0f} s")
    for key, value in summary.get("last_update", {}).items():
        if key in ("mean_return", "success_rate", "test_success", "env_steps", "steps_per_second", "entropy",
                   "levels_learnability_mean", "buffer_score_mean"):
            table.add_row(f"last {key} (mean over seeds)", f"{value:,.4g}")
    stdout.print(table)


@app.command()
def train(
    env: Optional[str] = typer.Option(None, "--env", help="minigrid, jaxnav or jaxnav-multi."),
    method: str = typer.Option("sfl", "--method", help="Curriculum: sfl, dr (domain randomisation), plr, robust-plr, "
                               "accel, robust-accel, or perfect-regret (the oracle: SFL with score 1-p on solvable "
                               "levels only)."),
    score: Optional[str] = typer.Option(None, "--score", help="Level score. plr, robust-plr, accel, robust-accel: "
                                        "maxmc (default), pvl, l1, learnability, peak:P (0<P<1), uniform, linear0, "
                                        "linear1. sfl: learnability (default), peak:P, uniform, linear0, linear1, "
                                        "perfect_regret (1-p; the perfect-regret default)."),
    preset: str = typer.Option("paper", "--preset", help="paper (published settings), paper-table (the paper's "
                               "table where it differs), or cpu (small, learns on a laptop CPU; not the paper's)."),
    seeds: int = typer.Option(1, "--seeds", help="Seeds trained together in one compiled program."),
    seed: int = typer.Option(0, "--seed", help="First seed; seed i of the run is SEED + i."),
    config_file: Optional[Path] = typer.Option(None, "--config", help="TOML file of overrides ([ppo] lr = 1e-4)."),
    sets: List[str] = typer.Option([], "--set", help="Override a config key, dotted: --set ppo.lr=1e-4, "
                                   "--set sfl.buffer_size=500, --set env.params.n_walls=30 (repeatable)."),
    updates: Optional[int] = typer.Option(None, "--updates", help="Number of PPO updates (overrides the preset)."),
    time_budget: Optional[str] = typer.Option(None, "--time-budget", help="Stop cleanly after this wall time "
                                              "(e.g. 30m, 2h), for compute-matched comparisons; resumable."),
    out: Optional[Path] = typer.Option(None, "--out", help="Run directory (default runs/ENV-METHOD-TIMESTAMP)."),
    resume: Optional[Path] = typer.Option(None, "--resume", help="Continue the run in this directory after a kill."),
    as_json: bool = typer.Option(False, "--json", help="Print the final status as JSON on stdout."),
    multi_host: bool = typer.Option(False, "--distributed", help="Join a multi-host run (jax.distributed): run the "
                                    "same command on every host, with --out on a shared filesystem. The coordinator "
                                    "is found on SLURM, Open MPI, Kubernetes and Cloud TPU; elsewhere set "
                                    "JAX_COORDINATOR_ADDRESS=HOST:PORT, SFL_NUM_PROCESSES and SFL_PROCESS_ID."),
):
    """Train PPO on a curriculum; writes a run directory that every evaluation command reads."""
    import time

    from sfl_cli import config as configuration, distributed, runs, train as training

    if multi_host:
        if out is None and resume is None:
            raise SflError("--distributed needs --out DIR (or --resume DIR) on a filesystem every host shares")
        distributed.initialize()
    if resume is not None:
        config = runs.read_config(resume)
        config.pop("versions", None)
        if time_budget is not None:
            config["run"]["time_budget"] = time_budget
        run_dir = resume
    else:
        if env is None:
            raise SflError("give --env (minigrid, jaxnav or jaxnav-multi), or --resume RUN_DIR")
        overrides = parse_sets(sets)
        overrides.update({"seeds": str(seeds), "seed": str(seed)})
        if updates is not None:
            overrides["ppo.updates"] = str(updates)
        if score is not None:
            overrides[configuration.score_key(method)] = score
        if time_budget is not None:
            training.parse_duration(time_budget)
            overrides["run.time_budget"] = time_budget
        config = configuration.resolve(env, method, preset, config_file, overrides)
        run_dir = out or Path("runs") / f"{env}-{method}-{time.strftime('%Y%m%d-%H%M%S')}"
        if distributed.is_writer():
            runs.create(run_dir, config)
    stderr.print(f"training {config['env']['name']} with {config['method']} ({config['preset']} preset, "
                 f"{config['seeds']} seed(s)) into {run_dir}; compiling ...", highlight=False)
    with Progress(TextColumn("update {task.completed}/{task.total}"), BarColumn(), TextColumn("{task.fields[info]}"),
                  TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(), console=stderr,
                  transient=True) as progress:
        task = progress.add_task("train", total=config["ppo"]["updates"], info="")

        def on_update(done, total, row):
            test = f" · test success {row['test_success']:.2f}" if "test_success" in row else ""
            info = (f"{row['env_steps']:,} steps · {row['steps_per_second']:,.0f} steps/s · "
                    f"return {row['mean_return']:.2f} · success {row['success_rate']:.2f}{test}")
            progress.update(task, completed=done, info=info)

        status = training.run(config, run_dir, resume=resume is not None, on_update=on_update,
                              log=lambda text: stderr.print(text, highlight=False))
    if not distributed.is_writer():
        return
    if as_json:
        print_json({"run": str(run_dir), **status})
    else:
        print_run(runs.summarize(run_dir))


@app.command()
def render(
    path: Path = typer.Argument(..., help="A level-set Parquet file."),
    output: Path = typer.Option(..., "-o", "--output", help="Output image (PNG, or any matplotlib format)."),
    index: Optional[str] = typer.Option(None, "--index", help="Comma-separated row indices, e.g. 0,5,9."),
    first: Optional[int] = typer.Option(None, "--first", help="Render the first N levels (default 16)."),
    columns: Optional[int] = typer.Option(None, "--columns", help="Images per row of the grid."),
    text: Optional[Path] = typer.Option(None, "--text", help="Also write the rendered levels in words to this text "
                                        "file (xland: goal, rules and objects of each ruleset)."),
):
    """Render levels of a level set as a captioned grid (name or level_id, solvable, shortest path); xland
    images show one initial grid (the layout and object places are drawn anew at each reset)."""
    from sfl_cli import atomic, plotting

    if index is not None and first is not None:
        raise SflError("give either --index or --first, not both")
    indices = None if index is None else parse_indices(index, "--index")
    if first is not None and first <= 0:
        raise SflError(f"--first must be positive, got {first}")
    if text is not None:
        check_level_texts(path)
        atomic.check_writable(text)
    result = plotting.render_level_set(path, output, indices=indices, first=first, columns=columns)
    if text is not None:
        blocks = [f"level {i}:\n{words}" for i, words in zip(result["levels"], level_texts(path, result["levels"]))]
        atomic.write_bytes(text, ("\n\n".join(blocks) + "\n").encode())
    stderr.print(f"wrote {result['output']}{f' and {text}' if text else ''} ({len(result['levels'])} levels)")


@app.command("score-analysis")
def score_analysis(
    run_dirs: List[Path] = typer.Argument(..., metavar="RUN...", help="A run directory written by `sfl train` "
                                          "(with --buffers: one or more)."),
    buffers: bool = typer.Option(False, "--buffers", help="Buffer analysis (paper Table 7) of every RUN from its "
                                 "metrics: mean and median learnability and success of the levels its curriculum "
                                 "trains on, averaged over training, mean ± std over seeds. Uses --out, --json, --plot."),
    seed: Optional[int] = typer.Option(None, "--seed", help="Trained seed of RUN to analyse (default: its first)."),
    levels: Optional[Path] = typer.Option(None, "--levels", help="Score this level set instead of collecting one, "
                                          "e.g. the levels.parquet an earlier analysis wrote."),
    bins: int = typer.Option(10, "--bins", help="Success-rate bins of width 1/BINS: (-inf, 1/BINS], ..., (1-1/BINS, 1]."),
    per_bin: int = typer.Option(250, "--per-bin", help="Levels to collect into each bin."),
    collect_steps: int = typer.Option(5000, "--collect-steps", help="Steps each random level is rolled (auto-replay) "
                                      "to measure the success rate it is binned by."),
    collect_batch: int = typer.Option(1000, "--collect-batch", help="Random levels rolled together per collection batch."),
    max_batches: int = typer.Option(100, "--max-batches", help="Stop collecting after this many batches even if some "
                                    "bins are not full (they are reported)."),
    copies: int = typer.Option(10, "--copies", help="Parallel copies of every level in the scoring rollout."),
    steps: int = typer.Option(512, "--steps", help="Steps of the scoring rollout (auto-replay)."),
    sample_seed: int = typer.Option(0, "--sample-seed", help="Random seed of level sampling and rollouts."),
    out: Optional[Path] = typer.Option(None, "--out", help="Output directory (default RUN/score-analysis/seed-S; "
                                       "with --buffers ./buffer-analysis, written only with --plot)."),
    as_json: bool = typer.Option(False, "--json", help="Print the results as JSON on stdout."),
    plot: bool = typer.Option(False, "--plot", help="Also draw the figures into the output directory."),
):
    """Do regret approximations find the learning frontier? Bin levels by success, score them (learnability,
    MaxMC, PVL, L1 value loss, std of V) and correlate each score with success and return (paper §4.2)."""
    from sfl_cli.analysis import score_analysis as analysis

    if buffers:
        if levels is not None:
            raise SflError("--levels does not apply to --buffers (it reads the runs' metrics)")
        summary = analysis.run_buffer_analysis(run_dirs, out, plot)
        print_json(summary) if as_json else print_buffer_analysis(summary)
        return
    if len(run_dirs) != 1:
        raise SflError(f"score-analysis takes one RUN (got {len(run_dirs)}); compare several with --buffers")
    with progress_bar() as progress:
        tasks = {}

        def on_collect(batches, counts):
            if "collect" not in tasks:
                tasks["collect"] = progress.add_task("collecting levels", total=max_batches)
            full = int((counts >= per_bin).sum())
            progress.update(tasks["collect"], completed=batches,
                            description=f"collecting levels ({full}/{len(counts)} bins full)")

        def on_score(done, total):
            if "score" not in tasks:
                tasks["score"] = progress.add_task("scoring levels", total=total)
            progress.update(tasks["score"], completed=done)

        summary = analysis.run_score_analysis(run_dirs[0], seed, levels, bins, per_bin, collect_steps, collect_batch,
                                              max_batches, copies, steps, out, sample_seed, plot, on_collect, on_score,
                                              log=lambda text: stderr.print(text, highlight=False))
    unfilled = (summary["collection"] or {}).get("unfilled")
    if unfilled:
        stderr.print(f"not filled after {summary['collection']['batches']} batches: {', '.join(unfilled)} "
                     "(raise --max-batches or lower --per-bin)", highlight=False)
    if as_json:
        print_json(summary)
        return
    print_score_analysis(summary)
    stderr.print(f"wrote {', '.join(summary['files'])}", highlight=False)


def _number(value, spec: str = ".3f") -> str:
    return "—" if value is None else format(value, spec)


def print_score_analysis(summary: dict) -> None:
    wanted = (summary["collection"] or {}).get("per_bin")
    bins = Table(title=f"levels per success bin (binned by {summary['binned_by']})", header_style="bold")
    for column in ("bin", "levels") + (("wanted",) if wanted else ()):
        bins.add_column(column, justify="right")
    for row in summary["bins"]:
        bins.add_row(row["range"], str(row["count"]), *((str(wanted),) if wanted else ()))
    stdout.print(bins)
    table = Table(title=f"score analysis: {summary['method']} on {summary['env']}, seed {summary['seed']}, "
                        f"{summary['levels']} levels × {summary['copies']} copies × {summary['steps']} steps",
                  header_style="bold")
    for column in ("score", "r vs success", "p", "r vs return", "p", "levels"):
        table.add_column(column, justify="left" if column == "score" else "right")
    for name, stats in summary["scores"].items():
        success, returns = stats["vs_success"], stats["vs_return"]
        table.add_row(name, _number(success["r"]), _number(success["p"], ".2g"), _number(returns["r"]),
                      _number(returns["p"], ".2g"), str(success["n"]))
    stdout.print(table)
    missing = summary["no_episode"]
    if missing["copies"]:
        stdout.print(f"{missing['copies']} copies ({missing['levels']} levels) completed no episode; their regret "
                     "scores are left out of the level means (levels without any are left out of r)", highlight=False)


def print_buffer_analysis(summary: dict) -> None:
    from sfl_cli.analysis.score_analysis import QUANTITIES

    table = Table(title="levels the curriculum trains on, averaged over training (mean ± std over seeds)",
                  header_style="bold")
    table.add_column("")
    for row in summary["runs"]:
        table.add_column(f"{Path(row['run']).name}\n{row['method']}, {len(row['seeds'])} seed(s)", justify="right")
    for quantity in QUANTITIES:
        table.add_row(quantity.replace("_", " "), *[f"{_number(row[quantity]['mean'])} ± {_number(row[quantity]['std'])}"
                                                     for row in summary["runs"]])
    stdout.print(table)
    for row in summary["runs"]:
        stdout.print(f"{row['run']}: " + ", ".join(f"{q} from {row['columns'][q]}" for q in QUANTITIES), highlight=False)
    if summary["files"]:
        stderr.print(f"wrote {', '.join(summary['files'])}", highlight=False)


RUNS_HELP = ("A run directory written by `sfl train` (all its seeds), or some of its seeds as RUN:seed=1 or "
             "RUN:seed=0,2. Runs are labelled by directory name.")
LEVELS_HELP = ("Level set to evaluate on (Parquet, of the runs' env). Default: the env's shipped 10,000 solvable "
               "levels (levelsets/minigrid-10k.parquet, jaxnav-10k.parquet, jaxnav-multi-10k.parquet).")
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
    alphas: List[float] = typer.Option([], "--alpha", help="α in (0, 100]: CVaR over the worst α% of levels "
                                       "(repeatable). Default per env (SPEC §5): 1 2 5 10 20 50 100; Minigrid adds "
                                       "0.01 0.1, jaxnav-multi 0.1; XLand 1 2 5 10 20 30 ... 90 95 100. The worst "
                                       "α% is the ceil(α·N/100) lowest by "
                                       "pass A (ties in level-set order); α = 100 is the mean pass-A success."),
    episodes: int = typer.Option(10, "--episodes", help=EPISODES_HELP),
    as_json: bool = typer.Option(False, "--json", help="Print the results as JSON on stdout: {levels (the file), "
                                 "episodes, runs: [{run, env, method, seeds, mean_success, cvar: {α: {mean, se, "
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
    level_set = inputs.load_levels(levels, runs, warn)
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
    written = [str(path) for path in (plot, out) if path is not None]
    if written:
        stderr.print(f"wrote {', '.join(written)}", highlight=False)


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
    episodes: int = typer.Option(10, "--episodes", help=EPISODES_HELP + " Results of `sfl cvar` with the same "
                                 "levels and episodes are reused."),
    plot: Optional[Path] = typer.Option(None, "--plot", help="Draw the heatmaps (10×10 bins over [0, 1]², colour "
                                        "log(count+1), counts in the cells, y = x line) into this image file."),
    as_json: bool = typer.Option(False, "--json", help="Print as JSON on stdout: {levels, episodes, reference, "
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
    level_set = inputs.load_levels(levels, runs, warn)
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


def main(argv: list[str] | None = None) -> None:
    """Entry point: runs the app, turning errors into one line on stderr and an exit code.

    Usage errors are recognised by duck typing, since typer has both used and vendored click."""
    command = typer.main.get_command(app)
    try:
        code = command.main(args=argv, prog_name="sfl", standalone_mode=False)
    except SflError as error:
        stderr.print(f"sfl: error: {error}", highlight=False, markup=False, soft_wrap=True)
        sys.exit(1)
    except (typer.Abort, KeyboardInterrupt):
        stderr.print("sfl: interrupted; no partial output was left", highlight=False)
        sys.exit(130)
    except Exception as error:
        if not (hasattr(error, "format_message") and hasattr(error, "exit_code")):
            raise
        if type(error).__name__ == "NoArgsIsHelpError":  # bare `sfl`: the help text is the answer
            print(error.format_message())
            sys.exit(0)
        hint = f" (see 'sfl {error.ctx.info_name} --help')" if getattr(error, "ctx", None) is not None else ""
        stderr.print(f"sfl: error: {error.format_message()}{hint}", highlight=False, markup=False, soft_wrap=True)
        sys.exit(error.exit_code)
    sys.exit(code if isinstance(code, int) else 0)
