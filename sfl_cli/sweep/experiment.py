"""A sweep's experiment directory: its record of the runs, each run's next `sfl train`, the snapshots at
each budget, the one-driver lock and the status table."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from pathlib import Path

from sfl_cli import runs
from sfl_cli.errors import SflError
from sfl_cli.sweep.spec import BUDGET_KINDS, SWEEP_FILE, Run, Sweep, snapshot_label


def run_dir(out: Path, run: Run | str) -> Path:
    return Path(out) / "runs" / (run if isinstance(run, str) else run.name)


def log_path(out: Path, run: Run | str) -> Path:
    return Path(out) / "logs" / f"{run if isinstance(run, str) else run.name}.log"


def record(sweep: Sweep, write: bool = True) -> list[Run]:
    """Checks the sweep against what its experiment directory was started with: runs it holds may not change
    (SflError, with the difference), new runs may be added. Writes EXP/sweep.json (all runs) when `write`."""
    path = sweep.out / SWEEP_FILE
    stored = runs.read_json(path)["runs"] if path.exists() else {}
    for data in stored.values():  # recorded before snapshots took fractions: true or false
        if isinstance(data.get("snapshots"), bool):
            data["snapshots"] = [1.0] if data["snapshots"] else []
    for run in sweep.runs:
        if run.name in stored and stored[run.name] != run.record():
            old, new = stored[run.name], run.record()
            changes = [f"{key}: {json.dumps(old.get(key))} -> {json.dumps(new.get(key))}"
                       for key in sorted({*old, *new}) if old.get(key) != new.get(key)]
            raise SflError(f"{sweep.spec_path} changes run {run.name} of {sweep.out} ({'; '.join(changes)}); a sweep "
                           f"continues the runs it started as they are: restore the spec, name the changed run "
                           f"differently, or give another --out")
    if write:
        merged = {**stored, **{run.name: run.record() for run in sweep.runs}}
        runs.write_json(path, {"spec": str(sweep.spec_path), "runs": merged})
    return sweep.runs


def stored_runs(out) -> dict[str, dict]:
    """{name: run record} of the experiment directory, in the order they were added."""
    path = Path(out) / SWEEP_FILE
    if not path.exists():
        raise SflError(f"{out} is not a sweep's experiment directory (no {SWEEP_FILE}); start one with `sfl sweep SWEEP.toml`")
    return runs.read_json(path)["runs"]


# The budget (and snapshot directory) of each of `runs.stopped_by`'s reasons a sweep stops for.
STOPPED_BY = {"finished": "updates", "step budget": "steps", "time budget": "time"}


def stopped_by(status: dict) -> str | None:
    """Which limit ended the run: "updates" (finished), "steps" or "time" (a budget), or None
    (`runs.stopped_by` in the sweep's words)."""
    return STOPPED_BY.get(runs.stopped_by(status))


def snapshot_labels(record: dict) -> list[str]:
    """The snapshot directories a stored run (sweep.json's record) may have, in stop order; runs recorded
    before fractions existed stored snapshots as true or false."""
    fractions = record.get("snapshots")
    fractions = (1.0,) if fractions is True else tuple(fractions or ())
    kinds = [kind for kind, key in zip(BUDGET_KINDS, ("step_budget", "time_budget")) if record.get(key)]
    return [snapshot_label(kind, fraction) for kind in kinds for fraction in fractions]


def snapshot_path(out: Path, kind: str, name: str) -> Path:
    return Path(out) / kind / name


def next_step(run: Run, out: Path, act: bool = True) -> tuple[list[str], str] | None:
    """The `sfl train` arguments the run needs next (and why), or None when it is done. Acting, it first
    removes a run killed before its first checkpoint and takes the snapshot of a budget just reached
    (`snapshots`); with act=False it only says what it would do."""
    directory = run_dir(out, run)
    if not (directory / runs.CONFIG).exists():
        return run.train_args(directory), "start"
    if not (directory / runs.CHECKPOINT).exists():  # killed before its first checkpoint: nothing to keep
        if act:
            shutil.rmtree(directory)
        return run.train_args(directory), "start again (killed before its first checkpoint)"
    status = runs.read_json(directory / runs.STATUS) if (directory / runs.STATUS).exists() else {}
    reason = stopped_by(status)
    if reason is None:
        return ["train", "--resume", str(directory)], f"resume ({status.get('state', 'killed')})"
    if not run.snapshots:
        return None
    # Each stop is given to `sfl train` as a budget, so the run stops at every one: the stops it has met are
    # those whose budget its status has reached (all of them once it has finished its updates).
    spent = {"steps": status.get("total_env_steps", 0), "time": status.get("wall_seconds", 0.0)}
    whole = {"steps": run.step_budget, "time": runs.parse_duration(run.time_budget or "")}
    pending: dict[str, float] = {}
    labels = []
    for label, kind, fraction in run.stops():
        if snapshot_path(out, label, run.name).exists():
            continue
        if reason == "updates" or spent[kind] >= fraction * whole[kind] * (1 - 1e-9):
            if act:
                snapshot(directory, snapshot_path(out, label, run.name))
        elif kind not in pending:
            pending[kind] = fraction
            labels.append(label)
    if not pending:
        return None
    args = run.budget_args(pending.get("steps"), pending.get("time"))
    if "steps" in run.kinds() and "steps" not in pending:
        args += ["--step-budget", "0"]
    if "time" in run.kinds() and "time" not in pending:
        args += ["--time-budget", ""]
    return ["train", "--resume", str(directory), *args], f"resume to the {' and '.join(labels)} budget" + "s" * (
        len(labels) > 1)


SNAPSHOT_FILE = "snapshot.json"  # in each copy: when it was taken and the machine's load average then


def snapshot(directory: Path, target: Path) -> None:
    """A copy of a run directory, appearing whole or not at all, with SNAPSHOT_FILE."""
    import datetime

    partial = target.with_name(f".{target.name}.partial")
    shutil.rmtree(partial, ignore_errors=True)
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copytree(directory, partial)
    load = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    runs.write_json(partial / SNAPSHOT_FILE, {"taken_at": datetime.datetime.now(datetime.timezone.utc).isoformat(
        timespec="seconds"), "load_average": load, "cores": os.cpu_count()})
    os.replace(partial, target)


def plan(sweep: Sweep, chosen: list[Run] | None = None) -> list[tuple[Run, tuple[list[str], str] | None]]:
    """[(run, its next `sfl train` arguments and why, or None when done)] of `chosen` (default all), writing
    nothing."""
    return [(run, next_step(run, sweep.out, act=False)) for run in (sweep.runs if chosen is None else chosen)]


@contextlib.contextmanager
def lock(out: Path):
    """One driver per experiment directory: the run directories' lock (`runs.holding`) on EXP/.sweep.lock,
    held while the sweep runs or submits; a second `sfl sweep` on it is refused, in this process too."""
    refused = lambda record: SflError(
        f"{out} is being run by another `sfl sweep` ({runs.describe_holder(record)}); wait for it, or watch it "
        f"with `sfl sweep status {out}`")
    with runs.holding(Path(out) / ".sweep.lock", out, refused, "a second `sfl sweep`", reentrant=False):
        yield


def status(out) -> list[dict]:
    """A row per run of the experiment: name, state, updates, total_env_steps, wall_seconds, stopped_by,
    snapshots and the last SLURM job id."""
    out = Path(out)
    stored = stored_runs(out)
    jobs = {}
    if (out / "jobs.json").exists():
        jobs = {job["name"]: job["job_id"] for job in runs.read_json(out / "jobs.json")}
    rows = []
    for name in stored:
        directory = run_dir(out, name)
        data = runs.read_json(directory / runs.STATUS) if (directory / runs.STATUS).exists() else {}
        state = data.get("state") or ("started" if directory.exists() else "not started")
        rows.append({"name": name, "state": state, "updates_done": data.get("updates_done"),
                     "updates_total": data.get("updates_total"), "total_env_steps": data.get("total_env_steps"),
                     "wall_seconds": data.get("wall_seconds"), "stopped_by": stopped_by(data),
                     "snapshots": [label for label in snapshot_labels(stored[name])
                                   if snapshot_path(out, label, name).exists()],
                     "env": stored[name]["env"], "method": stored[name]["method"],
                     "job_id": jobs.get(name), "log": str(log_path(out, name))})
    return rows
