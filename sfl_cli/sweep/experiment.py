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


def record(sweep: Sweep, write: bool = True, chosen: list[Run] | None = None) -> dict[str, Growth]:
    """Checks the sweep against what its experiment directory was started with: runs it holds may not change
    (SflError, with the difference), except that their budgets may grow (`growth`); new runs may be added.
    When `write`: moves the snapshots of grown runs to their new fractions and writes EXP/sweep.json (all runs).
    Only the `chosen` runs (default all: `--only`) grow; the others keep their record until they are chosen.
    -> {name: Growth} of the chosen runs whose budgets grow (what `plan` needs to tell their next steps)."""
    path = sweep.out / SWEEP_FILE
    if write:
        _finish_moves(sweep.out)
    stored = runs.read_json(path)["runs"] if path.exists() else {}
    for data in stored.values():  # recorded before snapshots took fractions: true or false
        if isinstance(data.get("snapshots"), bool):
            data["snapshots"] = [1.0] if data["snapshots"] else []
    growths, chosen_names = {}, None if chosen is None else {run.name for run in chosen}
    restated = set()
    for run in sweep.runs:
        trained = run_dir(sweep.out, run) / runs.CONFIG
        changes = config_changes(runs.read_json(trained), run.config()) if trained.exists() else []
        if changes:
            raise SflError(f"run {run.name} of {sweep.out} trained with another configuration than its spec gives now "
                           f"({'; '.join(changes)}): its preset (or a default) changed since it started, and a sweep "
                           f"continues a run as it is; name the run differently, or give another --out")
        if run.name not in stored or stored[run.name] == run.record():
            continue
        if _holds_nothing(sweep.out, run, stored[run.name]):
            if chosen_names is None or run.name in chosen_names:
                restated.add(run.name)  # never started: it takes its new record in silence
        else:
            old, new = stored[run.name], run.record()
            changes = [f"{key}: {json.dumps(old.get(key))} -> {json.dumps(new.get(key))}"
                       for key in sorted({*old, *new}) if old.get(key) != new.get(key)]
            grown = growth(sweep.out, old, run, changes)
            if grown is None:
                raise SflError(f"{sweep.spec_path} changes run {run.name} of {sweep.out} ({'; '.join(changes)}); a "
                               f"sweep continues the runs it started as they are (only their budgets may grow): "
                               f"restore the spec, name the changed run differently, or give another --out")
            if chosen_names is None or run.name in chosen_names:
                growths[run.name] = grown
    by_name = {run.name: run for run in sweep.runs}
    for name in growths:  # a matching run's step stops are its leader's copies: they must have moved with its own
        leader = by_name[name].match_steps
        if leader is not None and leader not in growths and (stored.get(leader) or {}).get("step_budget") != \
                by_name[name].step_budget:
            raise SflError(f"run {name} of {sweep.out} stops where {leader} stopped (match_steps), and its budgets grow "
                           f"with {leader}'s: grow both in one sweep (add --only name={leader}), or {leader} first")
    if write:
        moves = [(source, target) for grown in growths.values() for source, target in grown.moves]
        rewinds = [(grown.rewind[1], str(run_dir(Path("."), name))) for name, grown in growths.items()
                   if grown.rewind is not None]
        if moves or rewinds:
            runs.write_json(sweep.out / MOVES_FILE, {"moves": moves, "rewinds": rewinds})
            _finish_moves(sweep.out)
        merged = {**stored, **{run.name: run.record() for run in sweep.runs
                               if run.name not in stored or stored[run.name] == run.record() or run.name in growths
                               or run.name in restated}}
        runs.write_json(path, {"spec": str(sweep.spec_path), "runs": merged})
    return growths


def _holds_nothing(out: Path, run: Run, old: dict) -> bool:
    """Whether the experiment holds nothing of a run (`old`: its sweep.json record): it never started (no
    directory, no copy) and was never submitted to SLURM (a queued job trains the run it was given)."""
    jobs = Path(out) / "jobs.json"
    labels = {label for label, _, _ in (*run.stops(), *Run.from_record(old).stops())}
    return not run_dir(out, run).exists() and not any(snapshot_path(out, label, run.name).exists() for label in labels) \
        and not (jobs.exists() and any(job["name"] == run.name for job in runs.read_json(jobs)))


# What a run's config.json may hold other than its spec: budgets and sessions (`run`, `history`), the packages and
# device, trackers; its updates, which `sfl train --resume --updates` may extend (the spec's are checked apart).
NOT_OF_THE_SPEC = ("run", "history", *runs.ENVIRONMENT, "trackers", "ppo.updates")


def config_changes(trained: dict, resolved: dict) -> list[str]:
    """'key: trained -> resolved' for each setting both hold that differs (a key the run's config.json lacks
    was added after the run started, with the behaviour it had then)."""
    def flat(config: dict, prefix: str = "") -> dict:
        items = {}
        for key, value in config.items():
            dotted = f"{prefix}{key}"
            if dotted in NOT_OF_THE_SPEC:
                continue
            items.update(flat(value, f"{dotted}.") if isinstance(value, dict) else {dotted: value})
        return items

    trained, resolved = flat(trained), flat(resolved)
    return [f"{key}: {json.dumps(trained[key])} -> {json.dumps(resolved[key])}"
            for key in sorted(trained.keys() & resolved.keys()) if trained[key] != resolved[key]]


@dataclasses.dataclass(frozen=True)
class Growth:
    """A run whose budgets grow: it continues from where it stopped, as if it had been given the larger budgets
    from the start (a budget only stops a run), and its snapshots move to the new fractions they sit at."""

    name: str
    changes: tuple[str, ...]  # "step_budget: 10000000 -> 20000000"
    moves: tuple[tuple[str, str], ...]  # (snapshot directory, its new one), relative to EXP
    labels: frozenset[str]  # the run's snapshot directories after the moves
    # When the run has passed a new stop it holds no copy at: the snapshot it goes back to, (where it is, where it
    # will be), both relative to EXP; ("", "") to start again; None: it continues from where it is.
    rewind: tuple[str, str] | None = None
    # Starting again although it holds copies before the stop: none of them has a checkpoint to train on from
    # (a copy kept without it, as experiments/laptop/state.py keeps them).
    no_checkpoint: bool = False

    def copies(self) -> dict[str, str]:
        """{snapshot label the run will hold: where that copy is now} (its moves carried out)."""
        now = {target.rsplit("/", 1)[0]: source.rsplit("/", 1)[0] for source, target in self.moves}
        return {label: now.get(label, label) for label in self.labels}

    def describe(self) -> str:
        moved = ", ".join(f"{source.rsplit('/', 1)[0]} -> {target.rsplit('/', 1)[0]}" for source, target in self.moves)
        text = f"{self.name}: budgets grow ({'; '.join(self.changes)})" + (f"; snapshots {moved}" if moved else "")
        if self.rewind is not None:
            text += ("; it is past a new stop without a copy there, and trains again from " +
                     (f"its {self.rewind[1].rsplit('/', 1)[0]} copy" if self.rewind[0] else "the start"))
            if self.no_checkpoint:
                text += " (its copies before that stop hold no checkpoint to train on from)"
        return text


EARLIER = "earlier"  # EXP/earlier/KIND-AMOUNT/NAME: a snapshot that sits at no fraction of a grown budget
MOVES_FILE = ".growth-moves.json"  # the snapshot moves of a growth under way: finished on the next start


def growth(out: Path, old: dict, run: Run, changes: list[str]) -> Growth | None:
    """The growth of a stored run (`old`, its sweep.json record) to `run`, or None when that is not a growth
    (anything else changed, a budget shrank or was added or removed). SflError when it finished its updates."""
    new, before = run.record(), Run.from_record(old)
    if any(old.get(key) != new.get(key) for key in {*old, *new} - {"step_budget", "time_budget"}):
        return None
    for kind in BUDGET_KINDS:
        was, grown = before.budget(kind), run.budget(kind)
        if (was is None) != (grown is None) or (was is not None and grown < was):
            return None
    directory = run_dir(out, run)
    status = runs.read_json(directory / runs.STATUS) if (directory / runs.STATUS).exists() else {}
    if stopped_by(status) == "updates":
        raise SflError(f"run {run.name} of {out} finished its {status.get('updates_done')} updates before its budgets; "
                       f"larger budgets would not train it further: raise `updates` under another name or --out")
    same = lambda a, b: abs(a - b) <= 1e-9 * max(abs(a), abs(b))
    moves, labels, copies = [], set(), []  # copies: (its status, where it is, where it will be)
    for label, kind, fraction in before.stops():
        path = snapshot_path(out, label, run.name)
        if not path.exists():
            continue
        at = fraction * before.budget(kind)
        target = next((new_label for new_label, new_kind, new_fraction in run.stops()
                       if new_kind == kind and same(new_fraction * run.budget(kind), at)), None)
        if target is None:
            target = f"{EARLIER}/{kind}-{round(at)}" + ("s" if kind == "time" else "")
        else:
            labels.add(target)
        if target != label:
            moves.append((f"{label}/{run.name}", f"{target}/{run.name}"))
        if (path / runs.STATUS).exists():
            copies.append((runs.read_json(path / runs.STATUS), f"{label}/{run.name}", f"{target}/{run.name}",
                           (path / runs.CHECKPOINT).exists()))
    # A new stop the run has passed where it holds no copy: it goes back to its latest snapshot before every such
    # stop (or to the start) and trains again from there. Training is deterministic by seed, resumed or not, so
    # it retraces the same updates, and the copies it keeps are points of the same run.
    spent = _spent(status)
    passed = [(kind, fraction * run.budget(kind)) for label, kind, fraction in run.stops()
              if label not in labels and _reached(spent[kind], fraction * run.budget(kind))]
    rewind, no_checkpoint = None, False
    if passed and run.match_steps is not None:
        # Its step stops are the matched run's spends, known only once that run has trained to them: going back
        # to a copy before them is not something it can tell. (Grown x2, the old stops are the new ones.)
        kind, amount = passed[0]
        raise SflError(f"run {run.name} of {out} stops where {run.match_steps} stopped (match_steps), and it has "
                       f"trained past the new {kind} stop at {amount:g} where it holds no copy: such a run grows only to "
                       f"stops it has not passed (x2 or x4 of [0.25, 0.5, 1]), or give it another name or --out")
    if passed:
        before_stops = [(copy.get("updates_done", 0), where, moved, resumable) for copy, where, moved, resumable
                        in copies if not any(_reached(_spent(copy)[kind], stop) for kind, stop in passed)]
        earlier = [(updates, where, moved) for updates, where, moved, resumable in before_stops if resumable]
        rewind = max(earlier)[1:] if earlier else ("", "")
        no_checkpoint = bool(before_stops) and not earlier
    return Growth(run.name, tuple(changes), tuple(moves), frozenset(labels), rewind, no_checkpoint)


def _stopped_at(status: dict, steps: float) -> bool:
    """Whether a run's last `sfl train` was stopped by a step budget of `steps` (at the update boundary nearest it)."""
    return status.get("step_budget") is not None and round(status["step_budget"]) == round(steps) and \
        "steps" in runs.budgets_met(status)


def _spent(status: dict) -> dict[str, float]:
    """What a run (its status.json) has spent of each budget kind: total env steps, training wall seconds; a
    budget its stop met (`budgets_met`: at the update boundary nearest it, perhaps just short) counts as spent."""
    spent = {"steps": status.get("total_env_steps", 0), "time": status.get("wall_seconds", 0.0)}
    budgets = {"steps": status.get("step_budget"), "time": runs.parse_duration(status.get("time_budget") or "")}
    for kind in runs.budgets_met(status):
        spent[kind] = max(spent[kind], budgets[kind])
    return spent


def _reached(spent: float, amount: float) -> bool:
    """Whether `spent` has reached a budget of `amount` (up to rounding: a budget stop is at or past it)."""
    return spent >= amount * (1 - 1e-9)


def _finish_moves(out: Path) -> None:
    """Carries out the snapshot moves and run rewinds of MOVES_FILE, repeatable after a kill at any point. Every
    move's source goes to a staging name first, so that a move into a directory another move empties cannot
    collide; a rewound run's directory is staged, then replaced by a copy of its snapshot (none: it starts again)."""
    out = Path(out)
    journal, staging = out / MOVES_FILE, out / ".growth-staging"
    if not journal.exists():
        shutil.rmtree(staging, ignore_errors=True)  # left by a kill after the journal went
        return
    plan = runs.read_json(journal)
    moves, rewinds = plan["moves"], plan["rewinds"]
    staged = lambda index: staging / str(index)
    for index, (source, _) in enumerate(moves):
        if (out / source).exists() and not staged(index).exists():
            staging.mkdir(parents=True, exist_ok=True)
            os.replace(out / source, staged(index))
    for index, (_, target) in enumerate(moves):
        if staged(index).exists():
            (out / target).parent.mkdir(parents=True, exist_ok=True)
            os.replace(staged(index), out / target)
    for index, (snapshot_dir, directory) in enumerate(rewinds):
        old_run = staging / f"rewound-{index}"
        if not old_run.exists():
            staging.mkdir(parents=True, exist_ok=True)
            if (out / directory).exists():
                os.replace(out / directory, old_run)
            else:
                old_run.mkdir()
        if snapshot_dir and not (out / directory).exists():
            partial = (out / directory).with_name(f".{Path(directory).name}.partial")
            shutil.rmtree(partial, ignore_errors=True)
            shutil.copytree(out / snapshot_dir, partial, ignore=shutil.ignore_patterns(SNAPSHOT_FILE))
            os.replace(partial, out / directory)
    journal.unlink()
    shutil.rmtree(staging, ignore_errors=True)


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
    """The snapshot directories a stored run (sweep.json's record) may have, in stop order."""
    return [label for label, _, _ in Run.from_record(record).stops()]


def snapshot_path(out: Path, kind: str, name: str) -> Path:
    return Path(out) / kind / name


def stop_amount(out: Path, run: Run, kind: str, fraction: float, matched: dict[str, str] | None = None
                ) -> float | None:
    """Where the run stops for a budget kind at a fraction of it: that fraction of the budget, or for the steps
    of a run with `match_steps`, the total env steps of the matched run's copy there (None: not made yet).
    `matched`: the matched run's growth not yet carried out, {snapshot label: where that copy is now}."""
    if kind == "steps" and run.match_steps is not None:
        label = snapshot_label(kind, fraction)
        if matched is not None:
            if label not in matched:
                return None
            label = matched[label]
        copy = snapshot_path(out, label, run.match_steps) / runs.STATUS
        return runs.read_json(copy).get("total_env_steps") if copy.exists() else None
    return fraction * run.budget(kind)


def _waits(run: Run, label: str) -> tuple[None, str]:
    return None, f"waits for {run.match_steps}'s {label} copy (match_steps)"


def next_step(run: Run, out: Path, act: bool = True, held: frozenset[str] | None = None,
              rewind: tuple[str, str] | None = None, matched: dict[str, str] | None = None
              ) -> tuple[list[str] | None, str] | None:
    """The `sfl train` arguments the run needs next (and why), or None when it is done; the arguments are None
    while the run waits for a copy of the run it matches (`match_steps`) to know where it stops. Acting, it
    first removes a run killed before its first checkpoint and takes the snapshot of a budget just reached
    (`snapshots`); with act=False it only says what it would do. `held`: the snapshot directories the run
    will hold (a growth not yet carried out, `Growth.labels`) instead of those it holds, and `rewind` the
    snapshot it will go back to (`Growth.rewind`); `matched` that of the run it matches (`Growth.copies`)."""
    directory = run_dir(out, run)
    state = directory if rewind is None else out / rewind[0] if rewind[0] else None  # None: it starts again

    def start(why: str):
        if run.match_steps is None:
            return run.train_args(directory), why
        steps = stop_amount(out, run, "steps", run.snapshots[0], matched)  # match_steps: a step budget and snapshots
        return _waits(run, snapshot_label("steps", run.snapshots[0])) if steps is None else (
            run.train_args(directory, steps), why)

    if state is None or not (state / runs.CONFIG).exists():
        return start("start")
    if not (state / runs.CHECKPOINT).exists():  # killed before its first checkpoint: nothing to keep
        if act:
            shutil.rmtree(directory)
        return start("start again (killed before its first checkpoint)")
    status = runs.read_json(state / runs.STATUS) if (state / runs.STATUS).exists() else {}
    reason = stopped_by(status)
    if reason is None:
        return ["train", "--resume", str(directory)], f"resume ({status.get('state', 'killed')})"
    # Each stop is given to `sfl train` as a budget, so the run stops at every one: the stops it has met are
    # those whose budget its status has reached (all of them once it has finished its updates).
    spent = _spent(status)
    if not run.snapshots:  # done at the first budget it reaches; one it has not (grown budgets): on to them
        if reason == "updates" or any(_reached(spent[kind], run.budget(kind)) for kind in run.kinds()):
            return None
        return ["train", "--resume", str(directory), *run.budget_args(run.step_budget, run.budget("time"))], \
            "resume to its grown budgets"
    pending: dict[str, float | None] = {}
    labels = []
    for label, kind, fraction in run.stops():
        if (label in held) if held is not None else snapshot_path(out, label, run.name).exists():
            continue
        amount = stop_amount(out, run, kind, fraction, matched)
        if reason == "updates" or (amount is not None and _reached(spent[kind], amount)):
            if kind == "steps" and run.match_steps is not None and reason != "updates" and not _stopped_at(status, amount):
                raise SflError(f"run {run.name} of {out} is at {spent[kind]:g} env steps, past the {label} stop it takes "
                               f"from {run.match_steps} ({amount:g}, match_steps) without having stopped there: give it "
                               f"another name or --out to train it again")
            if act:
                snapshot(directory, snapshot_path(out, label, run.name))
        elif kind not in pending:
            pending[kind] = amount
            labels.append(label)
    if not pending:
        return None
    if pending.get("steps", 0) is None:  # its next step stop is the matched run's, not made yet
        return _waits(run, labels[list(pending).index("steps")])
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
    steps = []
    for run in sweep.runs if chosen is None else chosen:
        grown, leader = (growths or {}).get(run.name), (growths or {}).get(run.match_steps)
        steps.append((run, next_step(run, sweep.out, act=False, held=grown and grown.labels,
                                     rewind=grown and grown.rewind, matched=leader and leader.copies())))
    return steps


def take_owed_snapshots(out: Path, done: list[Run]) -> None:
    """The copies owed by runs a plan counts as done: a budget its trainer reached whose copy was never taken (the
    driver ended between the trainer's exit and the copy). `next_step` acting takes them; a done run trains no
    more. Call with the experiment's lock held."""
    for run in done:
        next_step(run, out)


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
