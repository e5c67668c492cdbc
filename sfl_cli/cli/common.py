"""The pieces every `sfl` command shares: the typer app, the two consoles, option parsing and printing.

Progress bars and logs go to stderr. Bad input ends in one line on stderr and a non-zero exit code.
"""

from __future__ import annotations

import json
import sys
import time

import typer
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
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
invocation: list[str] = []  # the arguments of the running command line (set by `main`), for provenance
stdout = Console(soft_wrap=True)
stderr = Console(stderr=True)

ENV_HELP = ("Environment: minigrid, jaxnav (one robot), jaxnav-multi (4 robots by default; --set num_agents=N) or "
            "xland (XLand-Minigrid rulesets, the high-3m recipe); `sfl envs` lists them with installed plug-ins.")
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


LOG_EVERY = 30.0  # seconds between progress lines when stderr is not a terminal


class LoggedProgress(Progress):
    """Rich's live bar on a terminal. Where stderr is a file or a pipe (a background job's log), the live
    bar would show nothing until the end, so it prints a plain line instead, at most every LOG_EVERY
    seconds and when a task finishes: `description: 120/400 · info · 2:00 elapsed, ETA 4:40`."""

    def __init__(self, *columns, **kwargs):
        super().__init__(*columns, console=stderr, transient=True, disable=not stderr.is_terminal, **kwargs)
        self._logged: dict = {}

    def update(self, task_id, **kwargs):
        super().update(task_id, **kwargs)
        if stderr.is_terminal:
            return
        task = self._tasks[task_id]
        now = time.monotonic()
        if not task.finished and now - self._logged.get(task_id, task.start_time or now) < LOG_EVERY:
            return
        self._logged[task_id] = now
        info = task.fields.get("info")
        remaining = task.time_remaining
        eta = "" if task.finished or remaining is None else f", ETA {_clock(remaining)}"
        total = f"/{task.total:.0f}" if task.total is not None else ""
        stderr.print(f"{task.description}: {task.completed:.0f}{total}" + (f" · {info}" if info else "")
                     + f" · {_clock(task.elapsed or 0)} elapsed{eta}", highlight=False, markup=False, soft_wrap=True)


def _clock(seconds: float) -> str:
    minutes, seconds = divmod(int(seconds), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{seconds:02d}" if hours else f"{minutes}:{seconds:02d}"


def progress_bar(*columns) -> Progress:
    """A progress bar on stderr with elapsed time and ETA (custom `columns` replace the default ones)."""
    columns = columns or (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn())
    return LoggedProgress(*columns, TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn())


def samples_option():
    """--bootstrap-samples, as every command with --ci takes it."""
    from sfl_cli.statistics import DEFAULT_SAMPLES

    return typer.Option(DEFAULT_SAMPLES, "--bootstrap-samples", metavar="B", help="Bootstrap resamples for --ci.")


def bootstrap_seed_option():
    return typer.Option(0, "--bootstrap-seed", metavar="S", help="Seed of the bootstrap's draws for --ci: the same "
                        "seed gives the same intervals.")


def ci_method_option():
    return typer.Option("percentile", "--ci-method", help="percentile (the default) or bca (scipy's bias-corrected "
                        "and accelerated interval; only for intervals over seeds: sfl eval, sfl curves).")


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
    if "unsolvable_fraction" in summary:
        table.add_row("unsolvable fraction", f"{summary['unsolvable_fraction']:.3f} of {summary['unsolvable_draws']:,} "
                      f"draws of the training sampler")
    for name, stats in summary["metrics"].items():
        if stats["count"] == 0:
            table.add_row(name, "—")
        elif name == "solvable":
            table.add_row("solvable fraction", f"{stats['mean']:.3f}")
        else:
            table.add_row(f"mean {name}", f"{stats['mean']:.2f}  (min {stats['min']:g}, max {stats['max']:g})")
    stdout.print(table)


def _versions(versions: dict) -> str:
    return ", ".join(f"{name} {version}" for name, version in versions.items())


def print_run(summary: dict) -> None:
    from sfl_cli import provenance

    table = Table(title=f"run {summary['path']}", show_header=False)
    table.add_column("")
    table.add_column("value", justify="right")
    for key in ("env", "method", "preset", "seeds"):
        table.add_row(key, str(summary[key]))
    sessions = summary.get("sessions", [])
    first = sessions[0] if sessions and sessions[0]["from_update"] == 0 else {}
    if "versions" in first:
        table.add_row("versions", _versions(first["versions"]))
    if "device" in first:
        table.add_row("device", provenance.describe(first["device"]))
    for session in sessions[1:] if first else sessions:  # a resume under another device or other versions
        changed = {name: version for name, version in session.get("versions", {}).items()
                   if first.get("versions", {}).get(name) != version}
        device = session.get("device")
        parts = ([f"on {provenance.describe(device)}"] if device and device != first.get("device") else []) + (
            [f"with {_versions(changed)}"] if changed else [])
        if parts:
            table.add_row(f"resumed at update {session['from_update']}", " ".join(parts))
    devices = list(dict.fromkeys(provenance.describe(session["device"]) for session in sessions if "device" in session))
    measured_on = f" on {' then '.join(devices)}" if devices else ""  # where the timings were measured
    status = summary["status"]
    if status:
        table.add_row("updates", f"{status['updates_done']} / {status['updates_total']} ({status['state']})")
        if "wall_seconds" in status:  # the compute ledger (runs written before it have elapsed_seconds only)
            table.add_row("training wall time (no compilation)", f"{status['wall_seconds']:.0f} s{measured_on}")
            table.add_row("compilation", f"{status['compile_seconds']:.0f} s")
            for key in ("train_env_steps", "scoring_env_steps", "eval_env_steps", "total_env_steps"):
                table.add_row(key, f"{status[key]:,}")
        else:
            table.add_row("elapsed", f"{status.get('elapsed_seconds', 0):.0f} s{measured_on}")
    for key, value in summary.get("last_update", {}).items():
        if key in ("mean_return", "success_rate", "test_success", "env_steps", "steps_per_second", "entropy",
                   "levels_learnability_mean", "buffer_score_mean"):
            table.add_row(f"last {key} (mean over seeds)",
                          f"{value:,.4g}" + (measured_on if key == "steps_per_second" else ""))
    stdout.print(table)
