"""The Parquet level-set store and deterministic generation."""

import json

import duckdb
import jax
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from sfl_cli import envs, generate, levelsets
from sfl_cli.envs.minigrid import parse_named_levels
from sfl_cli.errors import SflError
from script_support import ROOT, default_compiler_environment, load_script

SOURCES = ROOT / "levelsets" / "sources"


def assert_same_levels(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(x, y)


@pytest.fixture(scope="module")
def written(tmp_path_factory, minigrid_levels):
    path = tmp_path_factory.mktemp("sets") / "levels.parquet"
    levels = jax.tree.map(lambda x: np.asarray(x)[:40], minigrid_levels)
    levelsets.write(path, "minigrid", levels, extra_columns={"name": [f"l{i}" for i in range(40)]},
                    generator={"kind": "test", "seed": 7})
    return path, levels


def test_round_trip_is_bit_identical(written):
    path, levels = written
    level_set = levelsets.read(path)
    assert len(level_set) == 40 and level_set.env_name == "minigrid"
    assert level_set.params == envs.make("minigrid").default_params
    assert_same_levels(level_set.levels, levels)
    assert level_set.table.column("name").to_pylist()[:2] == ["l0", "l1"]


def test_schema_and_metadata(written):
    path, levels = written
    schema = pq.read_schema(path)
    assert schema.field("wall_map").type == pa.list_(pa.bool_())
    assert schema.field("agent_pos").type == pa.list_(pa.int32())
    assert schema.field("agent_dir").type == pa.int32()
    assert schema.field("level_id").type == pa.int64()
    assert schema.field("solvable").type == pa.bool_()
    metadata = json.loads(schema.metadata[b"sfl"])
    assert metadata["format_version"] == levelsets.FORMAT_VERSION
    assert metadata["env"] == "minigrid" and metadata["env_params"]["n_walls"] == 60
    assert metadata["generator"] == {"kind": "test", "seed": 7}
    # wall_map is row-major [y][x] and positions are (x, y)
    table = pq.read_table(path)
    first_walls = np.array(table.column("wall_map")[0].as_py()).reshape(13, 13)
    np.testing.assert_array_equal(first_walls, levels.wall_map[0])
    assert table.column("agent_pos")[0].as_py() == list(levels.agent_pos[0])


def test_metrics_columns(written, minigrid):
    env, params = minigrid
    path, levels = written
    table = pq.read_table(path)
    walls = table.column("n_walls").to_numpy()
    np.testing.assert_array_equal(walls, levels.wall_map.reshape(40, -1).sum(1))
    solvable = table.column("solvable").to_numpy(zero_copy_only=False)
    paths = table.column("shortest_path")
    assert paths.null_count == int((~solvable).sum())  # no path: null, not -1
    assert np.all(table.column("level_id").to_numpy() == np.arange(40))


def test_opens_in_pandas_and_duckdb(written):
    path, _ = written
    frame = pd.read_parquet(path)
    assert len(frame) == 40 and len(frame.wall_map[0]) == 169
    count, walls = duckdb.sql(f"select count(*), sum(n_walls) from '{path}'").fetchall()[0]
    assert count == 40 and walls == frame.n_walls.sum()


def test_streams_in_row_groups_atomically(tmp_path, minigrid_levels):
    path = tmp_path / "stream.parquet"
    chunk = jax.tree.map(lambda x: np.asarray(x)[:10], minigrid_levels)
    levelsets.write_chunks(path, "minigrid", [(chunk, None)] * 3)
    assert pq.ParquetFile(path).metadata.num_row_groups == 3
    assert levelsets.read(path).column("level_id").tolist() == list(range(30))

    def failing():
        yield chunk, None
        raise RuntimeError("killed mid-write")

    before = path.read_bytes()
    with pytest.raises(RuntimeError):
        levelsets.write_chunks(path, "minigrid", failing())
    assert path.read_bytes() == before  # the old file survives, no temporary left behind
    assert sorted(p.name for p in tmp_path.iterdir()) == ["stream.parquet"]
    with pytest.raises(SflError, match="already exists"):
        levelsets.write(path, "minigrid", chunk, force=False)


def _rewrite(source, target, table=None, metadata=None):
    table = pq.read_table(source) if table is None else table
    if metadata is not None:
        table = table.replace_schema_metadata({b"sfl": json.dumps(metadata).encode()})
    pq.write_table(table, target)
    return target


def test_read_names_what_is_wrong(tmp_path, written):
    path, _ = written
    metadata = json.loads(pq.read_schema(path).metadata[b"sfl"])
    (tmp_path / "notes.txt").write_text("not parquet")
    cases = {
        "no such file": tmp_path / "missing.parquet",
        "not a Parquet file": tmp_path / "notes.txt",
        "not an sfl level set": _rewrite(path, tmp_path / "plain.parquet", table=pq.read_table(path).replace_schema_metadata({})),
        "newer than this sfl": _rewrite(path, tmp_path / "new.parquet", metadata={**metadata, "format_version": 99}),
        "no column 'goal_pos'": _rewrite(path, tmp_path / "cut.parquet",
                                         table=pq.read_table(path).drop_columns(["goal_pos"]), metadata=metadata),
        "unknown env 'chess'": _rewrite(path, tmp_path / "chess.parquet", metadata={**metadata, "env": "chess"}),
        "metadata is corrupt": _rewrite(path, tmp_path / "corrupt.parquet", metadata={"format_version": "x"}),
    }
    for message, bad in cases.items():
        with pytest.raises(SflError, match=message):
            levelsets.read(bad)
    with pytest.raises(SflError, match="holds minigrid levels, but jaxnav levels are needed"):
        levelsets.read(path, expected_env="jaxnav")


def test_wrong_list_length_is_reported(tmp_path, written):
    path, _ = written
    table = pq.read_table(path)
    short = pa.array([row[:168] for row in table.column("wall_map").to_pylist()], type=pa.list_(pa.bool_()))
    table = table.set_column(table.column_names.index("wall_map"), "wall_map", short)
    bad = _rewrite(path, tmp_path / "short.parquet", table=table, metadata=json.loads(pq.read_schema(path).metadata[b"sfl"]))
    with pytest.raises(SflError, match="row 0 has 168 values, expected 169"):
        levelsets.read(bad)


def test_generation_is_deterministic_and_prefix_stable(minigrid):
    env, params = minigrid
    collect = lambda **kw: np.concatenate([c.levels.wall_map for c in generate.sample_levels(env, params, **kw)])
    a = collect(n=50, seed=3, solvable_only=True, chunk_size=16)  # chunks of 16, 16, 16 and 2 (padded)
    b = collect(n=50, seed=3, solvable_only=True, chunk_size=25)
    c = collect(n=20, seed=3, solvable_only=True, chunk_size=16)  # a's program: 2 compiled in all, not 3
    d = collect(n=50, seed=4, solvable_only=True, chunk_size=16)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a[:20], c)
    assert not np.array_equal(a, d)


def test_solvable_only_and_acceptance(tmp_path):
    summary = generate.write_level_set(tmp_path / "s.parquet", "minigrid", 300, seed=1, solvable_only=True)
    assert summary["metrics"]["solvable"]["mean"] == 1.0
    assert 0.5 < summary["acceptance_rate"] < 1.0  # ~85% of 60-wall mazes are solvable
    loose = generate.write_level_set(tmp_path / "u.parquet", "minigrid", 300, seed=1)
    assert loose["acceptance_rate"] == 1.0 and loose["metrics"]["solvable"]["mean"] < 1.0


def test_too_rare_solvable_levels_fail_clearly(tmp_path, monkeypatch):
    monkeypatch.setattr(generate, "MAX_ATTEMPTS", 2)
    with pytest.raises(SflError, match="too rare"):  # 160 walls: almost never solvable
        generate.write_level_set(tmp_path / "x.parquet", "minigrid", 64, seed=0, solvable_only=True,
                                 overrides={"n_walls": 160})
    assert not (tmp_path / "x.parquet").exists()


def test_shipped_minigrid_sets_regenerate():
    shipped = levelsets.read(levelsets.shipped_path("minigrid-10k.parquet"), expected_env="minigrid")
    assert len(shipped) == 10_000 and shipped.column("solvable").all()
    env = envs.make("minigrid")
    chunks = list(generate.sample_levels(env, env.default_params, 10_000, seed=0, solvable_only=True))
    assert_same_levels(jax.tree.map(lambda *xs: np.concatenate(xs), *[c.levels for c in chunks]), shipped.levels)
    holdout = levelsets.read(levelsets.shipped_path("minigrid_holdout.parquet"))
    names, levels = parse_named_levels((SOURCES / "minigrid_holdout.txt").read_text())
    assert holdout.column("name").tolist() == names and len(names) == 8
    assert_same_levels(holdout.levels, jax.tree.map(lambda *xs: np.stack(xs), *levels))


def test_a_checkout_reads_the_shipped_sets_from_levelsets():
    """levelsets/ is the one copy: a checkout reads it; only a wheel has the package data sfl_cli/shipped/."""
    assert levelsets.shipped_path("minigrid-10k.parquet") == ROOT / "levelsets" / "minigrid-10k.parquet"
    assert not (ROOT / "sfl_cli" / levelsets.SHIPPED_DATA).exists()


def test_hand_designed_sets_rebuild_from_their_sources_in_the_repository(tmp_path):
    build = load_script("scripts/build_levelsets.py", "build_levelsets")
    build.build_minigrid_holdout(SOURCES / "minigrid_holdout.txt", tmp_path / "minigrid_holdout.parquet")
    build.build_jaxnav_test_maps(SOURCES / "jaxnav_test_maps.json", tmp_path / "jaxnav_test_maps.parquet")
    for name in ("minigrid_holdout.parquet", "jaxnav_test_maps.parquet"):
        rebuilt, shipped = pq.read_table(tmp_path / name), pq.read_table(levelsets.shipped_path(name))
        assert rebuilt.replace_schema_metadata(None).equals(shipped.replace_schema_metadata(None)), name
        rebuilt_meta, shipped_meta = ({k: v for k, v in json.loads(t.schema.metadata[b"sfl"]).items() if k != "sfl_version"}
                                      for t in (rebuilt, shipped))
        assert rebuilt_meta == shipped_meta, name


# Run by a child process under XLA's default optimisation level, as the shipped sets were made: JaxNav's
# float positions differ in their last bit at the suite's level 0 (tests/conftest.py).
REGENERATE = """
import json, sys, jax, numpy as np
from sfl_cli import envs, generate, levelsets
file, name, overrides = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
shipped = levelsets.read(levelsets.shipped_path(file), expected_env=name)
env = envs.make(name, **overrides)
(chunk,) = generate.sample_levels(env, env.default_params, 256, seed=0, solvable_only=True)
prefix = jax.tree.map(lambda x: x[:256], shipped.levels)  # the prefix property
for x, y in zip(jax.tree.leaves(chunk.levels), jax.tree.leaves(prefix), strict=True):
    x, y = np.asarray(x), np.asarray(y)
    assert x.dtype == y.dtype and x.shape == y.shape
    np.testing.assert_array_equal(x, y)
"""


@pytest.mark.parametrize("file, name, overrides", [
    ("jaxnav-10k.parquet", "jaxnav", {}), ("jaxnav-multi-10k.parquet", "jaxnav-multi", {}),
    ("jaxnav-fill0.3-10k.parquet", "jaxnav", {"fill": 0.3}), ("minigrid-25walls-10k.parquet", "minigrid", {"n_walls": 25})])
def test_shipped_sampled_sets_regenerate(file, name, overrides):
    """Each is `sfl sample-levels --env NAME -n 10000 --seed 0 --solvable-only [--set K=V]`: its params, its
    generator settings and its first 256 levels (the prefix property) are those of the command."""
    import subprocess
    import sys

    shipped = levelsets.read(levelsets.shipped_path(file), expected_env=name)
    assert len(shipped) == 10_000 and shipped.column("solvable").all()
    env = envs.make(name, **overrides)
    assert shipped.params == env.default_params
    generator = {key: value for key, value in shipped.metadata["generator"].items() if key != "unsolvable_fraction"}
    assert generator == {"kind": "sample", "seed": 0, "n": 10_000, "solvable_only": True,
                         "max_attempts": generate.MAX_ATTEMPTS, "unsolvable_draws": generate.UNSOLVABLE_DRAWS}
    done = subprocess.run([sys.executable, "-c", REGENERATE, file, name, json.dumps(overrides)], capture_output=True,
                          text=True, env=default_compiler_environment())
    assert done.returncode == 0, done.stderr[-3000:]


def test_unsolvable_fraction_is_of_the_training_sampler(tmp_path):
    """A solvable-only set records the fraction of the first D plain draws of its seed that `is_solvable`
    rejects: the unsolvable rows among the first D levels of the same set without solvable-only (counted
    here by hand), not of JaxNav's restricted solvable sampler (accepted at every draw). The sizes are the
    shipped-set tests' (their programs are compiled once)."""
    plain = generate.write_level_set(tmp_path / "plain.parquet", "jaxnav", 256, seed=0)
    unsolvable = int((~levelsets.read(tmp_path / "plain.parquet").column("solvable")).sum())
    assert 0 < unsolvable < 256
    assert plain["unsolvable_fraction"] == unsolvable / 256 and plain["unsolvable_draws"] == 256
    kept = generate.write_level_set(tmp_path / "kept.parquet", "jaxnav", 256, seed=0, solvable_only=True,
                                    unsolvable_draws=256)
    assert kept["acceptance_rate"] == 1.0  # its solvable-only draws say nothing of the training sampler
    assert kept["unsolvable_fraction"] == unsolvable / 256 and kept["unsolvable_draws"] == 256
    assert kept["generator"]["unsolvable_fraction"] == unsolvable / 256
    assert levelsets.summarize(tmp_path / "kept.parquet")["unsolvable_fraction"] == unsolvable / 256  # sfl info
    skipped = generate.write_level_set(tmp_path / "skip.parquet", "minigrid", 300, seed=1, solvable_only=True,
                                       unsolvable_draws=0)
    assert "unsolvable_fraction" not in skipped and "unsolvable_fraction" not in skipped["generator"]
    with pytest.raises(SflError, match="--unsolvable-draws must be 0 or more"):
        generate.write_level_set(tmp_path / "bad.parquet", "minigrid", 8, seed=0, solvable_only=True, unsolvable_draws=-1)
