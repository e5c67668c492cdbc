"""The laptop artifact's training state, kept beside its figures so that run.sh continues on another machine
(a new clone, another day) where it stopped: what `sfl sweep` needs to go on with the runs and what the
evaluations read. That is the experiment's sweep.json and, per run, its directory and its snapshots
(docs/sweeps.md: the experiment directory). Left out, because they are remade or only speed things up: JAX's
compilation cache, the logs, the level draws, the locks, the evaluations' caches (`eval/`) and the snapshots'
checkpoints (a snapshot's checkpoint only serves a grown budget's rewind; without it, the run starts again).
Of a copy at a fraction of a budget (steps-0.25/NAME, ...; earlier/...) only what `sfl cvar` reads is kept:
its parameters, config, status and snapshot record; the metrics and buffers are read at the whole budgets.

    python experiments/laptop/state.py save OUT STATE GROUP   # STATE holds OUT's runs GROUP-* as they are now
    python experiments/laptop/state.py restore STATE OUT      # OUT gets each run directory of STATE it lacks
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
from pathlib import Path

SWEEP_FILE = "sweep.json"
CHECKPOINT = "checkpoint.msgpack"  # sfl_cli.runs.CHECKPOINT
RUNS = "runs"
# A run's directories under the experiment directory: runs/NAME, each snapshot LABEL/NAME (steps, steps-0.25,
# time-0.5, ...), earlier/KIND-AMOUNT/NAME, and results/NAME-... (the score analysis report.html reads).
SNAPSHOT_PATTERNS = ("steps", "steps-*", "time", "time-*", "earlier/*")
LEFT_OUT = ("train.lock", ".*", "eval")  # the training lock; partial copies and journals; evaluation caches
WHOLE_SNAPSHOTS = ("steps", "time")  # the copies at a whole budget, which every evaluation reads
FRACTION_LEFT_OUT = ("metrics.parquet", "buffer*.parquet")  # what only the whole budgets' evaluations read


def run_directories(root: Path, group: str = "*") -> set[str]:
    """The run directories (relative to `root`) of the runs named GROUP-*."""
    root = Path(root)
    found = set()
    for pattern in (RUNS, *SNAPSHOT_PATTERNS, "results"):
        for path in root.glob(f"{pattern}/{group}-*"):
            if path.is_dir() and not path.name.startswith("."):
                found.add(path.relative_to(root).as_posix())
    return found


def left_out(relative: str) -> tuple[str, ...]:
    """The file patterns of a run directory (`run_directories`' relative path) the state does not keep."""
    kind = relative.split("/")[0]
    if kind in (RUNS, "results"):
        return LEFT_OUT
    if kind in WHOLE_SNAPSHOTS:
        return (*LEFT_OUT, CHECKPOINT)
    return (*LEFT_OUT, CHECKPOINT, *FRACTION_LEFT_OUT)


def _copy(source: Path, target: Path, ignored: tuple[str, ...] = ()) -> None:
    """`source` copied to `target` whole, less the `ignored` patterns, replacing it (a kill leaves the old copy
    or the new one)."""
    partial = target.with_name(f".{target.name}.partial")
    shutil.rmtree(partial, ignore_errors=True)
    partial.parent.mkdir(parents=True, exist_ok=True)
    shutil.copytree(source, partial, ignore=shutil.ignore_patterns(*ignored))
    if target.exists():
        old = target.with_name(f".{target.name}.old")
        shutil.rmtree(old, ignore_errors=True)
        os.replace(target, old)
        os.replace(partial, target)
        shutil.rmtree(old)
    else:
        os.replace(partial, target)


def save(out: Path, state: Path, group: str) -> list[str]:
    """Make STATE's copy of the group's runs what OUT holds: copy each of their directories, remove those OUT
    no longer has (a grown budget moved them), and copy sweep.json. Returns the directories copied."""
    out, state = Path(out), Path(state)
    held = run_directories(out, group)
    for relative in sorted(run_directories(state, group) - held):
        shutil.rmtree(state / relative)
    for relative in sorted(held):
        _copy(out / relative, state / relative, left_out(relative))
    if (out / SWEEP_FILE).exists():
        state.mkdir(parents=True, exist_ok=True)
        partial = state / f".{SWEEP_FILE}.partial"
        shutil.copyfile(out / SWEEP_FILE, partial)
        os.replace(partial, state / SWEEP_FILE)
    return sorted(held)


def restore(state: Path, out: Path) -> list[str]:
    """Copy into OUT each run directory of STATE that OUT does not have (and sweep.json, if OUT has none).
    What OUT holds is newer than the state, or the same: it is never replaced. Returns what was copied."""
    state, out = Path(state), Path(out)
    if not state.is_dir():
        return []
    copied = []
    for relative in sorted(run_directories(state)):
        if not (out / relative).exists():
            _copy(state / relative, out / relative)
            copied.append(relative)
    if (state / SWEEP_FILE).exists() and not (out / SWEEP_FILE).exists():
        out.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(state / SWEEP_FILE, out / SWEEP_FILE)
    return copied


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    saving = commands.add_parser("save", help="STATE holds OUT's runs GROUP-* as they are now")
    saving.add_argument("out", type=Path)
    saving.add_argument("state", type=Path)
    saving.add_argument("group")
    restoring = commands.add_parser("restore", help="OUT gets each run directory of STATE it lacks")
    restoring.add_argument("state", type=Path)
    restoring.add_argument("out", type=Path)
    args = parser.parse_args(argv)
    if args.command == "save":
        saved = save(args.out, args.state, args.group)
        print(f"state: {len(saved)} directories of {args.group} saved in {args.state}", file=sys.stderr)
    else:
        restored = restore(args.state, args.out)
        if restored:
            print(f"state: {len(restored)} run directories restored from {args.state} into {args.out}",
                  file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
