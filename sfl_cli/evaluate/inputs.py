"""What the evaluation commands are given: runs (a run directory, or some of its seeds) and a level set,
checked against each other before any rollout."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from sfl_cli import levelsets, train
from sfl_cli.errors import SflError

SHIPPED_LEVELS = {"minigrid": "minigrid-10k.parquet", "jaxnav": "jaxnav-10k.parquet",
                  "jaxnav-multi": "jaxnav-multi-10k.parquet", "xland": "xland-10k.parquet"}
SEED_SUFFIX = ":seed="


@dataclasses.dataclass
class EvalRun:
    label: str  # how tables, JSON and figures name the run
    trained: train.TrainedRun

    @property
    def seeds(self) -> list[int]:
        return sorted(self.trained.params)

    @property
    def env_name(self) -> str:
        return self.trained.env_name


def parse_run(text: str) -> tuple[Path, list[int] | None]:
    """'RUN' (every seed) or 'RUN:seed=1' / 'RUN:seed=0,2' (those seeds) -> (run directory, seeds)."""
    path, sep, seeds = str(text).rpartition(SEED_SUFFIX)
    if not sep:
        return Path(text), None
    try:
        chosen = [int(part) for part in seeds.split(",") if part.strip()]
    except ValueError:
        chosen = []
    if not chosen:
        raise SflError(f"cannot read the seeds in {text!r}; write RUN:seed=1 or RUN:seed=0,2")
    return Path(path), sorted(set(chosen))


def load_runs(texts: list[str], warn=lambda text: None) -> list[EvalRun]:
    """The runs named on the command line, labelled by directory name (plus `:seed=…` when chosen). Two
    runs whose names clash are labelled by as much of their paths as tells them apart (with a warning);
    the same run and seeds given twice is an error."""
    parsed = [parse_run(text) for text in texts]
    seen = {}
    for text, (path, seeds) in zip(texts, parsed):
        identity = (path.resolve(), tuple(seeds or ()))
        if identity in seen:
            raise SflError(f"{text} is given twice (as {seen[identity]} too); name each run once")
        seen[identity] = text
    loaded = [train.load_run(path, seeds) for path, seeds in parsed]
    suffix = lambda seeds: f"{SEED_SUFFIX}{','.join(map(str, seeds))}" if seeds else ""
    depth, labels = 1, None
    while True:
        labels = ["/".join(path.resolve().parts[-depth:]) + suffix(seeds) for path, seeds in parsed]
        if len(set(labels)) == len(labels) or depth > max(len(path.resolve().parts) for path, _ in parsed):
            break
        depth += 1
    if depth > 1:
        warn(f"runs share a directory name; labelled by their paths: {', '.join(labels)}")
    return [EvalRun(label=label, trained=run) for label, run in zip(labels, loaded)]


def common_env(runs: list[EvalRun]) -> str:
    names = {run.env_name for run in runs}
    if len(names) > 1:
        listed = ", ".join(f"{run.label} ({run.env_name})" for run in runs)
        raise SflError(f"the runs are of different envs ({listed}); compare runs of one env on one level set")
    return names.pop()


def load_levels(path, runs: list[EvalRun], warn=lambda text: None, count: int | None = None) -> levelsets.LevelSet:
    """The level set to evaluate on (default: the env's shipped 10,000 solvable levels), checked against
    the runs' env; only its first `count` levels when given."""
    if count is not None and count < 1:
        raise SflError(f"--num-levels must be at least 1, got {count}")
    env_name = common_env(runs)
    if path is None:
        path = levelsets.shipped_path(SHIPPED_LEVELS.get(env_name, f"{env_name}-10k.parquet"))
        if not path.exists():
            raise SflError(f"no shipped level set for {env_name} ({path.name}); give one with --levels")
    level_set = levelsets.read(path)
    if level_set.env_name != env_name:
        raise SflError(f"{runs[0].label} is a {env_name} run but {path} holds {level_set.env_name} levels; "
                       f"give --levels with {env_name} levels")
    if len(level_set) == 0:
        raise SflError(f"{path} holds no levels")
    if count is not None:
        level_set = level_set.head(count)
    ids = level_set.column("level_id")
    if len(np.unique(ids)) != len(ids):
        raise SflError(f"{path} has repeated level_id values; every level needs its own id")
    if ids.min() < 0 or ids.max() >= 2**32:
        raise SflError(f"{path} has level_id values outside [0, 2^32)")
    unsolvable = int(np.sum(~level_set.column("solvable").astype(bool)))
    if unsolvable:
        warn(f"warning: {unsolvable} of {len(level_set)} levels in {path} are unsolvable; they count as failures "
             f"(write solvable sets with `sfl sample-levels --solvable-only`)")
    return level_set
