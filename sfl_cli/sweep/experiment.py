"""A sweep's experiment directory: its record of the runs, each run's next `sfl train`, the snapshots at
each budget, the one-driver lock and the status table."""

from __future__ import annotations

import contextlib
import dataclasses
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


def record(sweep: Sweep, write: bool = True) -> dict[str, Growth]:
    """Checks the sweep against what its experiment directory was started with: runs it holds may not change
    (SflError, with the difference), except that their budgets may grow (`growth`); new runs may be added.
    When `write`: moves the snapshots of grown runs to their new fractions and writes EXP/sweep.json (all runs).
    -> {name: Growth} of the runs whose budgets grow (what `plan` needs to tell their next steps)."""
    path = sweep.out / SWEEP_FILE
    if write:
        _finish_moves(sweep.out)
    stored = runs.read_json(path)["runs"] if path.exists() else {}
    for data in stored.values():  # recorded before snapshots took fractions: true or false
        if isinstance(data.get("snapshots"), bool):
            data["snapshots"] = [1.0] if data["snapshots"] else []
    growths = {}
    for run in sweep.runs:
        if run.name in stored and stored[run.name] != run.record():
            old, new = stored[run.name], run.record()
            changes = [f"{key}: {json.dumps(old.get(key))} -> {json.dumps(new.get(key))}"
                       for key in sorted({*old, *new}) if old.get(key) != new.get(key)]
            grown = growth(sweep.out, old, run, changes)
            if grown is None:
                raise SflError(f"{sweep.spec_path} changes run {run.name} of {sweep.out} ({'; '.join(changes)}); a "
                               f"sweep continues the runs it started as they are (only their budgets may grow): "
                               f"restore the spec, name the changed run differently, or give another --out")
            growths[run.name] = grown
    if write:
        moves = [(source, target) for grown in growths.values() for source, target in grown.moves]
        if moves:
            runs.write_json(sweep.out / MOVES_FILE, moves)
            _finish_moves(sweep.out)
        merged = {**stored, **{run.name: run.record() for run in sweep.runs}}
        runs.write_json(path, {"spec": str(sweep.spec_path), "runs": merged})
    return growths


@dataclasses.dataclass(frozen=True)
class Growth:
    """A run whose budgets grow: it continues from where it stopped, as if it had been given the larger budgets
    from the start (a budget only stops a run), and its snapshots move to the new fractions they sit at."""

    name: str
    changes: tuple[str, ...]  # "step_budget: 10000000 -> 20000000"
    moves: tuple[tuple[str, str], ...]  # (snapshot directory, its new one), relative to EXP
    labels: frozenset[str]  # the run's snapshot directories after the moves

    def describe(self) -> str:
        moved = ", ".join(f"{source.rsplit('/', 1)[0]} -> {target.rsplit('/', 1)[0]}" for source, target in self.moves)
        return f"{self.name}: budgets grow ({'; '.join(self.changes)})" + (f"; snapshots {moved}" if moved else "")


EARLIER = "earlier"  # EXP/earlier/KIND-AMOUNT/NAME: a snapshot that sits at no fraction of a grown budget
MOVES_FILE = ".growth-moves.json"  # the snapshot moves of a growth under way: finished on the next start


def growth(out: Path, old: dict, run: Run, changes: list[str]) -> Growth | None:
    """The growth of a stored run (`old`, its sweep.json record) to `run`, or None when that is not a growth
    (anything else changed, a budget shrank or was added or removed). SflError when the run cannot grow so:
    it finished its updates, or it is past a new snapshot fraction it holds no copy at."""
    new = run.record()
    if any(old.get(key) != new.get(key) for key in {*old, *new} - {"step_budget", "time_budget"}):
        return None
    amount = lambda record, kind: (record["step_budget"] if kind == "steps"
                                   else runs.parse_duration(record["time_budget"] or ""))
    for kind in BUDGET_KINDS:
        before, after = amount(old, kind), amount(new, kind)
        if (before is None) != (after is None) or (before is not None and after < before):
            return None
    directory = run_dir(out, run)
    status = runs.read_json(directory / runs.STATUS) if (directory / runs.STATUS).exists() else {}
    if stopped_by(status) == "updates":
        raise SflError(f"run {run.name} of {out} finished its {status.get('updates_done')} updates before its budgets; "
                       f"larger budgets would not train it further: raise `updates` under another name or --out")
    spent = {"steps": status.get("total_env_steps", 0), "time": status.get("wall_seconds", 0.0)}
    same = lambda a, b: abs(a - b) <= 1e-9 * max(abs(a), abs(b))
    moves, labels = [], set()
    for label in snapshot_labels(old):
        if not snapshot_path(out, label, run.name).exists():
            continue
        kind = label.split("-")[0]
        fraction = float(label.split("-")[1]) if "-" in label else 1.0
        at = fraction * amount(old, kind)
        target = next((new_label for new_label, new_kind, new_fraction in run.stops()
                       if new_kind == kind and same(new_fraction * amount(new, kind), at)), None)
        if target is None:
            target = f"{EARLIER}/{kind}-{round(at)}" + ("s" if kind == "time" else "")
        else:
            labels.add(target)
        if target != label:
            moves.append((f"{label}/{run.name}", f"{target}/{run.name}"))
    for label, kind, fraction in run.stops():
        if label not in labels and spent[kind] >= fraction * amount(new, kind) * (1 - 1e-9):
            raise SflError(
                f"run {run.name} of {out} is already past {label} of its grown budget ({'; '.join(changes)}) and holds "
                f"no copy there: grow each budget by a factor that puts its snapshots on the fractions (x2 or x4 for "
                f"snapshots = [0.25, 0.5, 1]), or give another --out")
    return Growth(run.name, tuple(changes), tuple(moves), frozenset(labels))


def _finish_moves(out: Path) -> None:
    """Carries out the snapshot moves of MOVES_FILE (each step a rename, repeatable after a kill): every source
    goes to a staging name first, so that a move into a directory another move empties cannot collide."""
    journal = Path(out) / MOVES_FILE
    if not journal.exists():
        return
    moves = runs.read_json(journal)
    staged = lambda index: Path(out) / ".growth-staging" / str(index)
    for index, (source, _) in enumerate(moves):
        if (Path(out) / source).exists() and not staged(index).exists():
            staged(index).parent.mkdir(parents=True, exist_ok=True)
            os.replace(Path(out) / source, staged(index))
    for index, (_, target) in enumerate(moves):
        if staged(index).exists():
            (Path(out) / target).parent.mkdir(parents=True, exist_ok=True)
            os.replace(staged(index), Path(out) / target)
    shutil.rmtree(Path(out) / ".growth-staging", ignore_errors=True)
    journal.unlink()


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


def next_step(run: Run, out: Path, act: bool = True, held: frozenset[str] | None = None
              ) -> tuple[list[str], str] | None:
    """The `sfl train` arguments the run needs next (and why), or None when it is done. Acting, it first
    removes a run killed before its first checkpoint and takes the snapshot of a budget just reached
    (`snapshots`); with act=False it only says what it would do. `held`: the snapshot directories the run
    will hold (a growth not yet carried out, `Growth.labels`) instead of those it holds."""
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
    # Each stop is given to `sfl train` as a budget, so the run stops at every one: the stops it has met are
    # those whose budget its status has reached (all of them once it has finished its updates).
    spent = {"steps": status.get("total_env_steps", 0), "time": status.get("wall_seconds", 0.0)}
    whole = {"steps": run.step_budget, "time": runs.parse_duration(run.time_budget or "")}
    if not run.snapshots:  # done at the first budget it reaches; one it has not (grown budgets): on to them
        if reason == "updates" or any(spent[kind] >= whole[kind] * (1 - 1e-9) for kind in run.kinds()):
            return None
        return ["train", "--resume", str(directory), *run.budget_args(1, 1)], "resume to its grown budgets"
    pending: dict[str, float] = {}
    labels = []
    for label, kind, fraction in run.stops():
        if (label in held) if held is not None else snapshot_path(out, label, run.name).exists():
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


def plan(sweep: Sweep, chosen: list[Run] | None = None, growths: dict[str, Growth] | None = None
         ) -> list[tuple[Run, tuple[list[str], str] | None]]:
    """[(run, its next `sfl train` arguments and why, or None when done)] of `chosen` (default all), writing
    nothing; `growths` (`record`'s) as if carried out."""
    growths = growths or {}
    return [(run, next_step(run, sweep.out, act=False, held=growths[run.name].labels if run.name in growths else None))
            for run in (sweep.runs if chosen is None else chosen)]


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
