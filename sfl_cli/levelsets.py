"""The one level-set store: a batch of levels as a Parquet file, one row per level (docs/python-api.md).

Columns: the env's level columns, `level_id`, `solvable`, the env's metrics, and any extra columns
(e.g. `name`). The schema metadata key `sfl` holds JSON with the format version, the env name and
params, the generator settings and seed, and the sfl version. Files open as they are in pandas,
polars and DuckDB. Writes are atomic and stream in row groups.

The level sets shipped with sfl have one copy, the repository's top-level `levelsets/`: a checkout
(editable install, or `python -m` from the tree) reads it there, and a wheel carries it as the package
data `sfl_cli/shipped/` (pyproject.toml maps that package to `levelsets/`). `shipped_path` finds either.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.resources
import json
from pathlib import Path
from typing import Any, Iterable

import jax
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from sfl_cli import __version__, envs
from sfl_cli.atomic import atomic_path
from sfl_cli.errors import SflError

FORMAT_VERSION = 1
METADATA_KEY = b"sfl"
SHIPPED_DATA = "shipped"  # the folder inside the installed package that holds levelsets/*.parquet


def shipped_path(name: str) -> Path:
    """The path of the level set `name` shipped with sfl (e.g. "minigrid-10k.parquet"): the installed
    package's data if sfl was installed from a wheel, else the checkout's `levelsets/`."""
    installed = importlib.resources.files("sfl_cli") / SHIPPED_DATA
    folder = installed if installed.is_dir() else Path(__file__).resolve().parents[1] / "levelsets"
    return Path(folder) / name


@dataclasses.dataclass
class LevelSet:
    path: Path
    env_name: str
    params: Any  # the env's Params
    levels: Any  # batched Level pytree of numpy arrays
    table: pa.Table
    metadata: dict

    def __len__(self) -> int:
        return self.table.num_rows

    @property
    def env(self):
        return envs.make(self.env_name, **self.metadata["env_params"])

    def column(self, name: str) -> np.ndarray:
        return self.table.column(name).to_numpy(zero_copy_only=False)

    def head(self, count: int) -> LevelSet:
        """The first `count` levels (all of them if there are fewer)."""
        return dataclasses.replace(self, levels=jax.tree.map(lambda leaf: leaf[:count], self.levels),
                                   table=self.table.slice(0, count))


@functools.lru_cache(maxsize=None)
def _describe_fn(env_name: str, params):
    env = envs.make(env_name)

    def describe(level):
        return {"solvable": env.is_solvable(level, params), **env.level_metrics(level, params)}

    return jax.jit(jax.vmap(describe))


def level_table(env, params, levels, first_id: int = 0, extra_columns: dict | None = None) -> pa.Table:
    """The rows of a batch of levels: level columns, id, solvability, metrics, extra columns."""
    levels = jax.tree.map(np.asarray, levels)
    n = len(jax.tree.leaves(levels)[0])
    described = jax.tree.map(np.asarray, _describe_fn(env.name, params)(levels))
    columns = dict(env.levels_to_columns(levels))
    columns["level_id"] = pa.array(np.arange(first_id, first_id + n, dtype=np.int64))
    columns["solvable"] = pa.array(described.pop("solvable").astype(bool))
    for name, values in described.items():
        values = np.asarray(values)
        mask = values < 0 if name == "shortest_path" else None  # -1 = no path: stored as null
        columns[name] = pa.array(values, mask=mask)
    for name, values in (extra_columns or {}).items():
        if name in columns:
            raise SflError(f"extra column {name!r} clashes with a built-in column")
        columns[name] = pa.array(values)
    return pa.table(columns)


def _metadata(env, params, generator: dict | None) -> dict:
    return {
        "format_version": FORMAT_VERSION,
        "env": env.name,
        "env_params": env.params_to_dict(params),
        "generator": generator,
        "sfl_version": __version__,
    }


def write_chunks(
    path,
    env_name: str,
    chunks: Iterable[tuple[Any, dict | None]],
    params=None,
    generator: dict | None = None,
    force: bool = True,
) -> Path:
    """Stream `(levels, extra_columns)` chunks into one file, one row group per chunk."""
    env = envs.make(env_name)
    params = env.default_params if params is None else params
    metadata = json.dumps(_metadata(env, params, generator)).encode()
    with atomic_path(path, force=force) as temporary:
        writer, next_id = None, 0
        try:
            for levels, extra_columns in chunks:
                table = level_table(env, params, levels, next_id, extra_columns)
                if writer is None:
                    schema = table.schema.with_metadata({METADATA_KEY: metadata})
                    writer = pq.ParquetWriter(temporary, schema)
                writer.write_table(table.cast(writer.schema))
                next_id += table.num_rows
            if writer is None:
                raise SflError("no levels to write")
        finally:
            if writer is not None:
                writer.close()
    return Path(path)


def write(path, env_name: str, levels, params=None, extra_columns: dict | None = None,
          generator: dict | None = None, force: bool = True) -> Path:
    """Write one batch of levels (a Level pytree with a leading batch axis)."""
    return write_chunks(path, env_name, [(levels, extra_columns)], params=params, generator=generator, force=force)


def read_metadata(path) -> tuple[dict, pa.Schema]:
    path = Path(path)
    if not path.exists():
        raise SflError(f"{path}: no such file")
    if path.is_dir():
        raise SflError(f"{path} is a directory, not a level set")
    try:
        schema = pq.read_schema(path)
    except (pa.ArrowException, OSError) as error:
        raise SflError(f"{path} is not a Parquet file ({str(error).splitlines()[0]})")
    raw = (schema.metadata or {}).get(METADATA_KEY)
    if raw is None:
        raise SflError(f"{path} is a Parquet file but not an sfl level set (no 'sfl' metadata); write it with `sfl sample-levels`")
    try:
        metadata = json.loads(raw)
        version = int(metadata["format_version"])
        metadata["env"], metadata["env_params"]
    except (ValueError, KeyError, TypeError):
        raise SflError(f"{path}: the 'sfl' metadata is corrupt")
    if version > FORMAT_VERSION:
        raise SflError(f"{path} has level-set format {version}, newer than this sfl reads ({FORMAT_VERSION}); upgrade sfl")
    return metadata, schema


def read(path, expected_env: str | None = None) -> LevelSet:
    """Read and validate a level set; SflError names what is wrong."""
    path = Path(path)
    metadata, _ = read_metadata(path)
    env_name = metadata["env"]
    if expected_env is not None and env_name != expected_env:
        raise SflError(f"{path} holds {env_name} levels, but {expected_env} levels are needed here")
    env = envs.make(env_name)
    try:
        params = env.params_from_dict(metadata["env_params"])
    except SflError as error:
        raise SflError(f"{path}: bad env params in metadata: {error}")
    table = pq.read_table(path)
    for name in ("level_id", "solvable"):
        if name not in table.column_names:
            raise SflError(f"{path}: level set has no column {name!r}")
    try:
        levels = env.levels_from_columns(table, params)
    except SflError as error:
        raise SflError(f"{path}: {error}")
    return LevelSet(path=path, env_name=env_name, params=params, levels=levels, table=table, metadata=metadata)


def _unsolvable(generator: dict | None, metrics: dict) -> dict:
    """The unsolvable fraction of the distribution a sampled set was drawn from, and the draws it was
    measured on: a solvable-only set's is in its generator metadata (`generate.write_level_set`); a set
    sampled without solvable-only is itself draws of the training sampler. {} for other sets."""
    generator = generator or {}
    if "unsolvable_fraction" in generator:
        return {"unsolvable_fraction": generator["unsolvable_fraction"], "unsolvable_draws": generator["unsolvable_draws"]}
    solvable = metrics.get("solvable", {})
    if generator.get("kind") == "sample" and not generator.get("solvable_only") and solvable.get("count"):
        count = solvable["count"]
        return {"unsolvable_fraction": round(count * (1 - solvable["mean"])) / count, "unsolvable_draws": count}
    return {}


def summarize(path) -> dict:
    """What a level set holds: env, params, generator, count, mean/min/max of each metric column, and for a
    sampled set the unsolvable fraction of its distribution (`unsolvable_fraction`, `unsolvable_draws`)."""
    metadata, schema = read_metadata(path)
    env = envs.make(metadata["env"])
    skip = set(env.level_columns()) | {"level_id"}
    numeric = [f.name for f in schema if f.name not in skip and (pa.types.is_integer(f.type) or
               pa.types.is_floating(f.type) or pa.types.is_boolean(f.type))]
    table = pq.read_table(path, columns=numeric)
    metrics = {}
    for name in numeric:
        values = table.column(name).to_numpy(zero_copy_only=False).astype(float)
        values = values[~np.isnan(values)]
        metrics[name] = ({"mean": float(values.mean()), "min": float(values.min()), "max": float(values.max()),
                          "count": int(values.size)} if values.size else {"mean": None, "min": None, "max": None, "count": 0})
    return {
        "path": str(path),
        "env": metadata["env"],
        "env_params": metadata["env_params"],
        "generator": metadata.get("generator"),
        "sfl_version": metadata.get("sfl_version"),
        "format_version": metadata["format_version"],
        "levels": pq.read_metadata(path).num_rows,
        "columns": schema.names,
        "metrics": metrics,
        **_unsolvable(metadata.get("generator"), metrics),
    }
