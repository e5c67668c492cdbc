"""sfl import-results and export-results: per-level results in and out of sfl (docs/import.md)."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer
from rich.table import Table

from sfl_cli.cli.common import app, print_json, stderr, stdout
from sfl_cli.errors import SflError

LAYOUTS = ("auto", "table", "sfl-repository")


@app.command("import-results")
def import_results(
    source: Path = typer.Argument(..., metavar="SOURCE", help="A long table (CSV or Parquet: run or method, seed, "
                                  "pass, level_id, success, return; docs/import.md), or a folder of the SFL paper's "
                                  "repository layout holding NAME_seed_0/ and NAME_seed_1/ (passes A and B), each with "
                                  "GROUP/<training seed>.csv files (env-id, win-rates, returns)."),
    out: Path = typer.Option(..., "--out", help="Write one imported-results directory per run or group here, "
                             "OUT/<label>/ (imported.json, results.parquet), for `sfl cvar` and `sfl dominate` to take "
                             "as they take run directories. Created if missing."),
    env: Optional[str] = typer.Option(None, "--env", help="The env the results are of (minigrid, jaxnav, "
                                      "jaxnav-multi, xland). Needed for the SFL repository's layout and for a long table "
                                      "without an env column."),
    layout: str = typer.Option("auto", "--layout", help="table, sfl-repository, or auto (a file is a table, a "
                               "folder the SFL repository's layout)."),
    labels: List[str] = typer.Option([], "--label", metavar="GROUP=NAME", help="Name the results of GROUP (a folder "
                                     "of the SFL repository's layout) NAME (repeatable). Defaults: the paper's method "
                                     "for each published group (e.g. rsim_learnability_single_v4=sfl, "
                                     "MA-PLR-PVL=plr-pvl), else the group's own name; `--json` lists them."),
    groups: List[str] = typer.Option([], "--group", metavar="GROUP", help="Import only this group of the SFL "
                                     "repository's layout (repeatable; default every group)."),
    level_set: Optional[str] = typer.Option(None, "--level-set", metavar="NAME", help="The level set's name (results "
                                            "are compared only with results of the same name, count and level ids). "
                                            "Default: the table's level_set column, else its file name; ENV/NAME for "
                                            "the SFL repository's layout (e.g. jaxnav/eval_10000_envs)."),
    episodes: Optional[int] = typer.Option(None, "--episodes", help="Episodes per level and pass behind each success "
                                           "(recorded and shown; default: the table's episodes column, else "
                                           "unrecorded)."),
    as_json: bool = typer.Option(False, "--json", help="Print what was written as JSON on stdout: {env, level_set, "
                                 "num_levels, levels_digest, episodes, source, runs: [{run, method, group, seeds, "
                                 "path}]}."),
):
    """Read per-level results made elsewhere (no rollouts) into imported-results directories that `sfl cvar`,
    `sfl dominate` and their figures evaluate exactly as trained runs: pass A ranks the levels, pass B measures
    the worst α %. A training seed with one pass only is left out with a warning; any bad row is an error
    naming its file and line, and nothing is written."""
    from sfl_cli import envs
    from sfl_cli.evaluate import imported

    if layout not in LAYOUTS:
        raise SflError(f"--layout {layout!r} is not one of: {', '.join(LAYOUTS)}")
    if env is not None and env not in envs.names():
        raise SflError(f"--env {env!r} is not one of: {', '.join(envs.names())}")
    if episodes is not None and episodes < 1:
        raise SflError(f"--episodes must be at least 1, got {episodes}")
    imported.check_out(out)
    if layout == "auto":
        layout = "sfl-repository" if source.is_dir() else "table"
    if layout == "sfl-repository":
        if env is None:
            raise SflError("the SFL repository's layout records no env; give --env (minigrid, jaxnav, jaxnav-multi, xland)")
        read = imported.read_sfl_repository(source, env, imported.parse_labels(labels), level_set, episodes,
                                            groups or None)
    else:
        if labels or groups:
            raise SflError("--label and --group apply to the SFL repository's layout; a long table names its runs")
        read = imported.read_long_table(source, env, level_set, episodes)
        if read.env not in envs.names():
            raise SflError(f"{source}: env {read.env!r} is not one of: {', '.join(envs.names())}")
    for line in read.warnings:
        stderr.print(line, highlight=False, markup=False, soft_wrap=True)
    targets = imported.write_imported(read, out)
    summary = imported.summary(read, targets)
    if as_json:
        print_json(summary)
        return
    table = Table(title=f"imported {summary['env']} results on {summary['level_set']} ({summary['num_levels']:,} levels)",
                  header_style="bold")
    for column in ("run", "method", "from", "seeds", "written to"):
        table.add_column(column)
    for run in summary["runs"]:
        table.add_row(run["run"], run["method"], run["group"], ",".join(map(str, run["seeds"])), run["path"])
    stdout.print(table)


@app.command("export-results")
def export_results(
    run_dir: str = typer.Argument(..., metavar="RUN", help="A run directory written by `sfl train` (or RUN:seed=1), "
                                  "evaluated by `sfl cvar` on the level set and episodes given here."),
    out: Path = typer.Option(..., "--out", help="The long table to write: .parquet for Parquet, any other name CSV "
                             "(columns run, method, seed, pass, level_id, success, return, env, level_set, "
                             "levels_digest, episodes; docs/import.md)."),
    levels: Optional[Path] = typer.Option(None, "--levels", help="The level set the run was evaluated on (default: "
                                          "the env's shipped 10,000 levels of the run's training distribution, as for `sfl cvar`)."),
    num_levels: Optional[int] = typer.Option(None, "--num-levels", metavar="N", help="As given to `sfl cvar`: its "
                                             "first N levels."),
    episodes: int = typer.Option(10, "--episodes", help="As given to `sfl cvar`."),
):
    """Write a run's cached per-level results (RUN/eval/, made by `sfl cvar`; no rollouts) as the long table
    that `sfl import-results` reads, for other tools or another machine."""
    from sfl_cli import atomic
    from sfl_cli.evaluate import imported, inputs

    atomic.check_writable(out)
    runs = inputs.load_runs([run_dir])
    inputs.trained_only(runs, "sfl export-results")
    level_set = inputs.load_levels(levels, runs, lambda text: stderr.print(text, highlight=False, markup=False),
                                   num_levels)
    table = imported.export_table(runs[0], level_set, episodes)
    imported.write_table(table, out)
    stderr.print(f"wrote {table.num_rows:,} rows ({len(runs[0].seeds)} seeds, {len(level_set):,} levels) to {out}",
                 highlight=False)
