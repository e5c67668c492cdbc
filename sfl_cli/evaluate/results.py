"""Per-level evaluation results of one run seed, cached as Parquet in the run directory:

    RUN/eval/<levels digest>-e<episodes>-seed<S>.parquet

one row per (pass, level): run, method, seed, pass ("A" or "B"), level_id, success, mean_return,
episodes. The digest is of the level set's content (env, params, levels, ids), so a copied or
rewritten file of the same levels reuses the results; the file also records a digest of the seed's
parameters and is ignored once those change (e.g. the run was resumed). Since a level's result depends
only on its key and level (`episodes`), later calls evaluate just the levels not cached yet.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import jax
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from sfl_cli import runs
from sfl_cli.atomic import atomic_path
from sfl_cli.errors import SflError
from sfl_cli.evaluate import episodes as episode_runner

CACHE_VERSION = 1
METADATA_KEY = b"sfl_eval"
COLUMNS = ("run", "method", "seed", "pass", "level_id", "success", "mean_return", "episodes")


def levels_digest(level_set) -> str:
    digest = hashlib.sha256(json.dumps([level_set.env_name, level_set.metadata["env_params"]],
                                       sort_keys=True).encode())
    for leaf in jax.tree.leaves(level_set.levels) + [level_set.column("level_id")]:
        leaf = np.ascontiguousarray(leaf)
        digest.update(f"{leaf.dtype}{leaf.shape}".encode())
        digest.update(leaf.tobytes())
    return digest.hexdigest()[:16]


def cache_path(run_dir, digest: str, episodes: int, seed: int) -> Path:
    return Path(run_dir) / "eval" / f"{digest}-e{episodes}-seed{seed}.parquet"


class LevelResults:
    """Pass A and pass B results of one seed of a run on one level set: success and mean return per level
    in the level set's order (NaN where not evaluated). What cvar.py and dominate.py read, from a trained
    run's cache (`SeedResults`) or from imported results (`imported.ImportedSeedResults`)."""

    def __init__(self, run, seed: int, level_ids, episodes: int | None, name: str):
        self.run, self.seed, self.episodes, self.name = run, seed, episodes, name
        self.level_ids = np.asarray(level_ids)
        count = len(self.level_ids)
        self.success = {pass_name: np.full(count, np.nan) for pass_name in ("A", "B")}
        self.mean_return = {pass_name: np.full(count, np.nan) for pass_name in ("A", "B")}

    def ensure(self, pass_name: str, rows, track=None) -> int:
        """Make the levels at `rows` (indices into the level set) available for `pass_name` -> how many
        were rolled out."""
        raise NotImplementedError

    def table(self, run_label: str | None = None) -> pa.Table:
        """The evaluated rows, pass A then pass B, in level-set order."""
        parts = {name: [] for name in COLUMNS}
        for name in ("A", "B"):
            done = ~np.isnan(self.success[name])
            count = int(done.sum())
            parts["run"] += [run_label or self.name] * count
            parts["method"] += [self.run.method] * count
            parts["seed"] += [self.seed] * count
            parts["pass"] += [name] * count
            parts["level_id"] += self.level_ids[done].tolist()
            parts["success"] += self.success[name][done].tolist()
            parts["mean_return"] += self.mean_return[name][done].tolist()
            parts["episodes"] += [self.episodes] * count
        schema = pa.schema([("run", pa.string()), ("method", pa.string()), ("seed", pa.int64()), ("pass", pa.string()),
                            ("level_id", pa.int64()), ("success", pa.float64()), ("mean_return", pa.float64()),
                            ("episodes", pa.int64())])
        return pa.table(parts, schema=schema)


class SeedResults(LevelResults):
    """A trained run's results of one seed, read from and written back to the cache (rolled out where
    missing)."""

    def __init__(self, run, seed: int, level_set, digest: str, episodes: int):
        super().__init__(run, seed, level_set.column("level_id"), episodes, run.trained.path.name)
        self.level_set = level_set
        self.path = cache_path(run.trained.path, digest, episodes, seed)
        self.key = {"cache_version": CACHE_VERSION, "levels_digest": digest, "episodes": episodes, "seed": seed,
                    "params_digest": hashlib.sha256(runs.params_path(run.trained.path, seed).read_bytes()).hexdigest()}
        self._read()

    def _read(self) -> None:
        if not self.path.exists():
            return
        try:
            table = pq.read_table(self.path)
            stored = json.loads((table.schema.metadata or {}).get(METADATA_KEY, b"{}"))
        except (pa.ArrowException, OSError, ValueError):
            return  # unreadable: evaluated again and overwritten
        if stored != self.key:
            return
        position = {level_id: index for index, level_id in enumerate(self.level_ids)}
        for row in table.select(["pass", "level_id", "success", "mean_return"]).to_pylist():
            index = position.get(row["level_id"])
            if index is not None and row["pass"] in self.success:
                self.success[row["pass"]][index] = row["success"]
                self.mean_return[row["pass"]][index] = row["mean_return"]

    def ensure(self, pass_name: str, rows, track=None) -> int:
        """Evaluate the levels at `rows` (indices into the level set) not cached for `pass_name` yet,
        then save; -> how many were rolled out. `track(description, total)` returns a progress callback."""
        rows = np.asarray(rows, np.int64)
        missing = rows[np.isnan(self.success[pass_name][rows])]
        if missing.size == 0:
            return 0
        advance = track(f"{self.run.label} seed {self.seed} pass {pass_name}", int(missing.size)) if track else None
        levels = jax.tree.map(lambda x: np.asarray(x)[missing], self.level_set.levels)
        success, returns = episode_runner.evaluate_levels(
            self.run.trained.trainer.module, self.run.trained.params[self.seed], self.level_set.env_name, self.level_set.params, levels,
            self.level_ids[missing], episode_runner.pass_key(self.seed, pass_name), self.episodes, advance)
        self.success[pass_name][missing] = success
        self.mean_return[pass_name][missing] = returns
        self._write()
        return int(missing.size)

    def _write(self) -> None:
        table = self.table()
        table = table.replace_schema_metadata({METADATA_KEY: json.dumps(self.key).encode()})
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise SflError(f"cannot write the evaluation cache {self.path}: {error.strerror}")
        with atomic_path(self.path) as temporary:
            pq.write_table(table, temporary)
