"""sfl report: one self-contained HTML page per comparison (docs/report.md)."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from sfl_cli.cli import common
from sfl_cli.cli.common import app, bootstrap_seed_option, print_json, progress_bar, samples_option, stderr, stdout
from sfl_cli.cli.evaluation import (EPISODES_HELP, LEVELS_HELP, NUM_LEVELS_HELP, RUNS_HELP, _bootstrap,
                                    _evaluation_progress, _interval, _mean_se)


@app.command()
def report(
    run_dirs: List[str] = typer.Argument(..., metavar="RUN...", help=RUNS_HELP + " All of one env."),
    output: Path = typer.Option(..., "-o", "--output", metavar="FILE", help="The HTML file to write (one file: "
                                "figures embedded as PNG, styles inline, no script; it opens from disk or a mail "
                                "attachment). Written only when everything succeeded."),
    baseline: Optional[str] = typer.Option(None, "--baseline", metavar="RUN", help="One of the RUN arguments: every "
                                           "other run's mean success and CVaR minus this run's (with the interval of "
                                           "the difference), and the domination heatmaps of this run against each "
                                           "other. Default: the first RUN."),
    levels: Optional[Path] = typer.Option(None, "--levels", help=LEVELS_HELP),
    num_levels: Optional[int] = typer.Option(None, "--num-levels", metavar="N", help=NUM_LEVELS_HELP),
    episodes: int = typer.Option(10, "--episodes", help=EPISODES_HELP + " Per-level results of `sfl cvar` / "
                                 "`sfl dominate` with the same levels and episodes are reused (no rollouts)."),
    alphas: List[float] = typer.Option([], "--alpha", help="α in (0, 100] (repeatable); default: the env's α list, "
                                       "as `sfl cvar`."),
    ci: Optional[float] = typer.Option(95.0, "--ci", metavar="LEVEL", help="The LEVEL % stratified bootstrap interval "
                                       "of every statistic (as `sfl cvar --ci`; over seeds only for the test set and "
                                       "the curves). 0: mean ± SE over seeds instead."),
    bootstrap_samples: int = samples_option(),
    bootstrap_seed: int = bootstrap_seed_option(),
    test_set: Optional[str] = typer.Option(None, "--test-set", help="The hand-designed test set, as `sfl eval "
                                           "--test-set` (default: the env's standard one), or none to leave it out. "
                                           "It is rolled out (E episodes per level and seed; not cached)."),
    smooth: int = typer.Option(1, "--smooth", metavar="W", help="Trailing moving average over W points of the "
                               "training curves, as `sfl curves --smooth`."),
    score_analysis_dirs: List[Path] = typer.Option([], "--score-analysis", metavar="DIR", help="Also show the "
                                                   "summary.json of an `sfl score-analysis --out DIR` (repeatable); "
                                                   "those in RUN/score-analysis/ are shown anyway."),
    as_json: bool = typer.Option(False, "--json", help="Print on stdout what the page shows, as JSON: {title, env, "
                                 "baseline, levels, num_levels, level_params, episodes, interval, warnings, runs, "
                                 "config_differences, headline, cvar, dominate, test_set, curves, buffers, "
                                 "score_analysis, provenance} (docs/report.md); cvar, dominate, test_set and curves "
                                 "are the --json objects of those commands."),
):
    """One HTML page comparing runs: the runs and their compute ledger, warnings first, CVaR with intervals
    and each run minus the baseline, domination heatmaps with P(improvement), the hand-designed test set,
    training curves against total_env_steps and wall_seconds, the buffer and score analyses where the runs
    have them, and how the page was made. Every statistic is computed by the code of `sfl cvar`, `sfl
    dominate`, `sfl eval` and `sfl curves`."""
    from sfl_cli import atomic
    from sfl_cli import report as reporting

    atomic.check_writable(output)
    bootstrap = _bootstrap(None if not ci else ci, bootstrap_samples, bootstrap_seed, "percentile", stratified=True)
    with progress_bar() as progress:
        data = reporting.build(run_dirs, levels, num_levels, episodes, alphas, baseline, bootstrap, test_set, smooth,
                               score_analysis_dirs, ["sfl", *common.invocation], _evaluation_progress(progress),
                               log=lambda text: stderr.print(text, highlight=False, soft_wrap=True))
    written = reporting.write(data, output)
    for line in data["warnings"]:
        stderr.print(f"warning: {line}", highlight=False, markup=False, soft_wrap=True)
    if as_json:
        print_json(data)
    else:
        print_report(data)
    stderr.print(f"wrote {written['path']} ({written['bytes'] / 1024:,.0f} kB, {written['figures']} figures)",
                 highlight=False)


def print_report(data: dict) -> None:
    """The page's summary on the terminal: per run its stop, compute, mean success and the difference
    against the baseline (the page has the rest)."""
    from rich.table import Table

    against = {row["run"]: row for row in data["headline"]}
    table = Table(title=f"{data['title']}: {data['num_levels']:,} levels, {data['episodes']} episodes per level "
                        f"({data['interval']})", header_style="bold")
    for column in ("run", "method", "stopped by", "total env steps", "mean success", f"− {data['baseline']}",
                   "verdict"):
        table.add_column(column, justify="left" if column in ("run", "method", "stopped by", "verdict") else "right")
    for run, evaluated in zip(data["runs"], data["cvar"]["runs"]):
        row = against.get(run["run"])
        difference = "" if row is None else f"{row['mean_success']['value']:+.3f}" + (
            f" {_interval(row['mean_success']['ci'], True)}" if "ci" in row["mean_success"] else "")
        table.add_row(run["run"], run["method"], run["stopped_by"],
                      "—" if run["total_env_steps"] is None else f"{run['total_env_steps']:,}",
                      _mean_se(evaluated["mean_success"]), difference, "baseline" if row is None else row["verdict"])
    stdout.print(table)
