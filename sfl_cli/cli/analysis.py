"""sfl score-analysis: regret approximations against success (paper §4.2 and Appendices F and H)."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer
from rich.table import Table

from sfl_cli.cli.common import (app, bootstrap_seed_option, ci_method_option, print_json, progress_bar, samples_option,
                                stderr, stdout)
from sfl_cli.errors import SflError


BUFFER_OPTIONS = ("run_dirs", "buffers", "out", "as_json", "plot")  # what --buffers takes; the rest are refused


def _given_options(ctx: typer.Context) -> list[str]:
    """The options given on the command line that --buffers does not take, as the user spelled them."""
    return [param.opts[0] for param in ctx.command.params if param.name not in BUFFER_OPTIONS
            and ctx.get_parameter_source(param.name).name == "COMMANDLINE"]


@app.command("score-analysis")
def score_analysis(
    ctx: typer.Context,
    run_dirs: List[Path] = typer.Argument(..., metavar="RUN...", help="A run directory written by `sfl train` "
                                          "(with --buffers: one or more)."),
    buffers: bool = typer.Option(False, "--buffers", help="Buffer analysis (paper Table 7) of every RUN from its "
                                 "metrics: mean and median learnability and success of the levels its curriculum "
                                 "trains on, as the probe measured them for every method alike (the buffer, "
                                 "probe_buffer_*; DR: its fresh levels, probe_*), averaged over the probed updates, "
                                 "mean ± std over seeds. Takes --out, --json and --plot; the options of the level "
                                 "analysis are refused."),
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
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON on stdout (run, seed, env, "
                                 "method, levels, bins with their counts, and per score its Pearson r, p and n "
                                 "against success and against return; the same object is written to summary.json). "
                                 "With --buffers: {runs: [{run, env, method, seeds, updates, learnability_mean, "
                                 "learnability_median, success_mean, success_median: {mean, std}}], files}."),
    plot: bool = typer.Option(False, "--plot", help="Also draw scores-vs-success.png and scores-vs-return.png (each "
                              "score against the target, marginal histograms, linear fit; with --buffers: "
                              "buffer-analysis.png, each quantity over training) into the output directory."),
):
    """Do regret approximations find the learning frontier? Bin levels by success, score them (learnability,
    MaxMC, PVL, L1 value loss, std of V) and correlate each score with success and return (paper §4.2)."""
    from sfl_cli.analysis import score_analysis as analysis

    if buffers:
        refused = _given_options(ctx)
        if refused:
            raise SflError(f"{', '.join(refused)} {'does' if len(refused) == 1 else 'do'} not apply to --buffers "
                           "(it reads the runs' metrics; it takes --out, --json and --plot)")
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

    table = Table(title="levels the curriculum trains on, measured by the probe (the same for every method), "
                        "averaged over training (mean ± std over seeds)",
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


@app.command("curves")
def training_curves(
    run_dirs: List[Path] = typer.Argument(..., metavar="RUN...", help="Run directories written by `sfl train`, "
                                          "of one env; each is one line (mean over its seeds)."),
    metrics: List[str] = typer.Option([], "--metric", metavar="M", help="A metrics.parquet column to draw "
                                      "(repeatable), e.g. test_success, mean_return, success_rate, "
                                      "probe_success_mean. Default: test_success and mean_return."),
    x: str = typer.Option("total_env_steps", "--x", metavar="COUNTER", help="The counter on x: updates (update + 1), "
                          "train_env_steps (env steps PPO trained on), total_env_steps (training + scoring + "
                          "evaluation rollouts) or wall_seconds (training time without compilation). Runs trained "
                          "before the compute ledger have only updates."),
    plot: Optional[Path] = typer.Option(None, "--plot", metavar="FILE", help="Draw one panel per metric, one line "
                                        "per run with a band of ± SE over seeds, into this image file."),
    as_json: bool = typer.Option(False, "--json", help="Print {x, x_label, env, smooth, band, metrics, runs: [{run, "
                                 "env, method, seeds, metrics: {M: {x, mean, se, per_seed: {seed: [...]}}}, "
                                 "trained_by}], warnings} on stdout; se is null where fewer than two seeds have a "
                                 "value; trained_by names the process training a run now (its curves end early)."),
    smooth: int = typer.Option(1, "--smooth", metavar="W", help="Replace each seed's curve, before the mean over "
                               "seeds, by its trailing moving average over W points: point i is the mean of points "
                               "i-W+1..i (fewer at the start). 1: no smoothing."),
    per_level: bool = typer.Option(False, "--per-level", help="Draw test_success per named test level (the "
                                   "test_success/<name> columns), one panel each, in place of their mean."),
    ci: Optional[float] = typer.Option(None, "--ci", metavar="LEVEL", help="Band the LEVEL % bootstrap confidence "
                                       "interval over seeds of the mean (seeds resampled with replacement) instead of "
                                       "± SE; the JSON gains ci: [low, high] per curve, ci_level, bootstrap_samples "
                                       "(docs/statistics.md)."),
    bootstrap_samples: int = samples_option(),
    bootstrap_seed: int = bootstrap_seed_option(),
    ci_method: str = ci_method_option(),
):
    """Training curves: each metric of each run against one counter of the compute ledger, mean ± SE over
    seeds (SE = std(ddof=1)/sqrt(seeds)), at the updates where the metric was logged (test_success: every
    eval.every updates). Reads metrics.parquet only; prints a table per run, or --json."""
    from sfl_cli import atomic
    from sfl_cli.analysis import curves as analysis

    from sfl_cli import statistics

    bootstrap = statistics.Bootstrap.from_options(ci, bootstrap_samples, bootstrap_seed, ci_method)
    if plot is not None:
        atomic.check_writable(plot)
    report = analysis.curves(run_dirs, metrics, x, smooth, per_level, bootstrap)
    for warning in report["warnings"]:
        stderr.print(warning, highlight=False, markup=False, soft_wrap=True)
    if plot is not None:
        from sfl_cli.plotting.curves import curves_figure

        curves_figure(report, plot)
        stderr.print(f"wrote {plot}", highlight=False)
    print_json(report) if as_json else print_curves(report)


def _count(value) -> str:
    """A counter in 4 significant digits with k, M or G (112,721,920 -> 112.7M); the JSON holds it exactly."""
    if value is None:
        return "—"
    for scale, suffix in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if abs(value) >= scale:
            return f"{value / scale:.4g}{suffix}"
    return f"{value:.4g}"


def print_curves(report: dict) -> None:
    """One table per run: each metric's points, the x reached, and its first and last mean ± SE."""
    from rich import box

    smoothing = f", trailing moving average over {report['smooth']} points" if report["smooth"] > 1 else ""
    def mean_se(curve, at):
        if "ci" in curve:
            return f"{_number(curve['mean'][at])} [{_number(curve['ci'][0][at])}, {_number(curve['ci'][1][at])}]"
        return f"{_number(curve['mean'][at])} ± {_number(curve['se'][at])}"

    band = (f"mean [{report['ci_level']:g} % bootstrap CI over seeds]" if report.get("band") == "ci"
            else "mean ± SE over seeds")
    for run in report["runs"]:
        table = Table(title=f"{Path(run['run']).name} ({run['method']} on {report['env']}, {len(run['seeds'])} "
                            f"seed(s)) against {report['x_label']}: {band}{smoothing}",
                      header_style="bold", box=box.SIMPLE_HEAD, pad_edge=False)
        table.add_column("metric", no_wrap=True)
        for column in ("points", "x reached", "first", "last"):
            table.add_column(column, justify="right", no_wrap=True)
        for metric, curve in run["metrics"].items():
            table.add_row(metric, str(len(curve["x"])), _count(curve["x"][-1]), mean_se(curve, 0), mean_se(curve, -1))
        stdout.print(table)
