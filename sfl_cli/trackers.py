"""Experiment trackers, optional: Weights & Biases (the `wandb` extra) and TensorBoard (the `tensorboard`
extra). Neither package is imported unless its tracker is asked for.

A run's trackers are one tracker run per seed (the seeds trained together in one program stay apart), each
given the resolved config with its own seed and every metrics row at x = `total_env_steps`; the test-set
success per level is in the rows that evaluate it (`test_success/LEVEL`). Files go under the run directory:

    tensorboard/seed-S/  TensorBoard event files of seed S (tensorboard's own event-file writer)
    wandb/               wandb's run directories, offline unless WANDB_MODE says otherwise (`wandb sync`)

The wandb run of seed S is named RUN/seed-S (RUN: the run directory's name), has id ID-seed-S and is in group
`group` (default RUN) of project `project`; a resumed run logs on into the same ids.
"""

from __future__ import annotations

import json
import os
import secrets
import textwrap
import time
from pathlib import Path

from sfl_cli.errors import SflError

BACKENDS = ("wandb", "tensorboard")
DEFAULT_PROJECT = "sfl"


def settings(backends, project: str | None = None, group: str | None = None) -> dict:
    """The `trackers` section of a run's config: the backends (each one checked to be installed), the wandb
    project and group (None: the run directory's name) and the id of the run's wandb runs."""
    backends = list(dict.fromkeys(backends))
    require(backends)
    return {"backends": backends, "project": project or DEFAULT_PROJECT, "group": group, "id": secrets.token_hex(4)}


def require(backends) -> None:
    """Check that every tracker of `backends` is known and installed (before anything is written)."""
    for backend in backends:
        if backend not in BACKENDS:
            raise SflError(f"unknown tracker {backend!r}; choose {' or '.join(BACKENDS)}")
        _modules(backend)


def _modules(backend: str) -> dict:
    """The modules a backend writes with, imported now; a missing package is one line naming the extra."""
    try:
        if backend == "wandb":
            import wandb

            return {"wandb": wandb}
        from tensorboard.compat.proto import event_pb2, summary_pb2
        from tensorboard.plugins.scalar.summary_v2 import scalar_pb
        from tensorboard.plugins.text.summary_v2 import text_pb
        from tensorboard.summary.writer.event_file_writer import EventFileWriter

        return {"event_pb2": event_pb2, "summary_pb2": summary_pb2, "scalar_pb": scalar_pb, "text_pb": text_pb,
                "EventFileWriter": EventFileWriter}
    except ImportError:
        raise SflError(f"the {backend} tracker needs the {backend} package: pip install \"sfl-cli[{backend}]\" "
                       f"(in a checkout: pip install -e \".[{backend}]\")") from None


def scalars(row: dict) -> dict[str, float]:
    """What a tracker plots of a metrics row: every number but the seed (the tracker run's identity); a column
    a row lacks (None: evaluations are every few updates) is left out."""
    return {key: value for key, value in row.items()
            if key != "seed" and isinstance(value, (int, float)) and not isinstance(value, bool)}


class TensorBoardRun:
    """One seed's event files in `log_dir`: the config as text at step 0, each row's scalars as one event."""

    def __init__(self, log_dir: Path, config: dict):
        self._tb = _modules("tensorboard")
        self._writer = self._tb["EventFileWriter"](str(log_dir))
        self._write(0, self._tb["text_pb"]("config", textwrap.indent(json.dumps(config, indent=2), "    ")))

    def _write(self, step: int, summary) -> None:
        self._writer.add_event(self._tb["event_pb2"].Event(step=step, wall_time=time.time(), summary=summary))

    def log(self, step: int, values: dict[str, float]) -> None:
        summary = self._tb["summary_pb2"].Summary()
        for tag, value in values.items():
            summary.value.extend(self._tb["scalar_pb"](tag, value).value)
        self._write(step, summary)
        self._writer.flush()  # a killed run keeps every row logged so far

    def close(self) -> None:
        self._writer.close()


class WandbRun:
    """One seed's wandb run, with `total_env_steps` as the x axis of every metric."""

    def __init__(self, root: Path, name: str, run_id: str, project: str, group: str, config: dict, job_type: str):
        wandb = _modules("wandb")["wandb"]
        mode = os.environ.get("WANDB_MODE", "offline")
        try:
            self._run = wandb.init(project=project, group=group, name=name, id=run_id, resume="allow", config=config,
                                   dir=str(root), job_type=job_type, reinit="create_new", mode=mode,
                                   settings=wandb.Settings(console="off"))
        except wandb.errors.Error as error:
            raise SflError(f"wandb could not start {name} (WANDB_MODE={mode}): {error}") from None
        self._run.define_metric("total_env_steps")
        self._run.define_metric("*", step_metric="total_env_steps")

    def log(self, step: int, values: dict[str, float]) -> None:
        self._run.log({**values, "total_env_steps": step})

    def close(self) -> None:
        self._run.finish()


class Trackers:
    """The tracker runs of a run directory's seeds: rows go to the runs of their `seed`."""

    def __init__(self, runs: dict[int, list]):
        self.runs = runs

    def log_rows(self, rows: list[dict]) -> None:
        for row in rows:
            for tracker in self.runs.get(row["seed"], ()):
                tracker.log(int(row["total_env_steps"]), scalars(row))

    def close(self) -> None:
        for trackers in self.runs.values():
            for tracker in trackers:
                tracker.close()


def tensorboard_dir(root, seed: int) -> Path:
    return Path(root) / "tensorboard" / f"seed-{seed}"


def open_runs(tracking: dict | None, config: dict, run_dir, seeds, root=None, job_type: str = "train") -> Trackers:
    """The tracker runs of `seeds` for the backends of `tracking` (a `settings` section; None: none), their
    files under `root` (default `run_dir`)."""
    if not tracking:
        return Trackers({})
    run_name = Path(run_dir).resolve().name
    root = Path(root or run_dir)
    runs = {}
    for seed in seeds:
        seed_config = {**config, "seed": seed}
        runs[seed] = [TensorBoardRun(tensorboard_dir(root, seed), seed_config) if backend == "tensorboard" else
                      WandbRun(root, f"{run_name}/seed-{seed}", f"{tracking['id']}-seed-{seed}", tracking["project"],
                               tracking["group"] or run_name, seed_config, job_type)
                      for backend in tracking["backends"]]
    return Trackers(runs)


def export(run_dir, tracking: dict, root=None) -> dict:
    """Replay the finished (or stopped) run in `run_dir` into the trackers of `tracking` (a `settings`
    section): its metrics.parquet, one tracker run per seed, the files under `root` (default `run_dir`) ->
    a summary of what was logged. Refuses a TensorBoard directory that already holds event files."""
    from sfl_cli import runs

    config = runs.without_environment(runs.read_config(run_dir))
    rows = runs.read_metrics(run_dir)
    if not rows:
        raise SflError(f"{run_dir} has no {runs.METRICS} yet: train it first (sfl train --resume {run_dir})")
    if "total_env_steps" not in rows[0]:
        raise SflError(f"{run_dir} was written before the compute ledger (no total_env_steps column); trackers plot "
                       f"against total_env_steps")
    root = Path(root or run_dir)
    seeds = sorted({row["seed"] for row in rows})
    if "tensorboard" in tracking["backends"]:
        for seed in seeds:
            if any(tensorboard_dir(root, seed).glob("events.out.tfevents.*")):
                raise SflError(f"{tensorboard_dir(root, seed)} already holds TensorBoard event files; export into "
                               f"another directory with --out")
    root.mkdir(parents=True, exist_ok=True)
    trackers = open_runs(tracking, config, run_dir, seeds, root, job_type="export")
    trackers.log_rows(rows)
    trackers.close()
    levels = sorted(key.split("/", 1)[1] for key in rows[0] if key.startswith("test_success/"))
    return {"run": str(run_dir), "to": tracking["backends"], "seeds": seeds, "rows": len(rows),
            "test_levels": levels, "root": str(root)}
