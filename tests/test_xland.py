"""XLand-Minigrid (paper §7.4 and Appendix B): rulesets drawn with the high-3m recipe, as levels in xminigrid's encoding.

Checked against: a line-by-line Python port of xminigrid's generator (statistics), xminigrid's own goal
and rule classes (the encoding), xminigrid's own environment (dynamics, step by step), hand-worked
rulesets (the text form, the chain metrics, success), and the CLI end to end. Compiled functions are
shared: the 1024 levels of the `levels` fixture come from the same compiled sampler the CLI uses.
"""

import bz2
import json
import pickle
import random
from collections import Counter
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pytest
import xminigrid
from xminigrid.benchmarks import save_bz2_pickle

from sfl_cli import envs, generate, levelsets
from sfl_cli.envs.xland import XMINIGRID_ENV, Level, level_to_text, reference
from sfl_cli.envs.xland.benchmark_files import read_benchmark
from sfl_cli.errors import SflError

N = 1024


@pytest.fixture(scope="module")
def xland():
    env = envs.make("xland")
    return env, env.default_params


@pytest.fixture(scope="module")
def levels(xland):
    env, params = xland
    (chunk,) = generate.sample_levels(env, params, N, seed=0)
    return chunk.levels


@pytest.fixture(scope="module")
def metrics(xland, levels):
    env, params = xland
    return {k: np.asarray(v) for k, v in jax.jit(jax.vmap(lambda level: env.level_metrics(level, params)))(levels).items()}


def take(levels, index):
    return jax.tree.map(lambda x: np.asarray(x)[index], levels)


def assert_same_levels(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        assert np.asarray(x).dtype == np.asarray(y).dtype
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def ruleset(goal, rules, objects, params):
    """A hand-built ruleset padded to `params`' shapes."""
    padded_rules = np.zeros((params.max_rules, 7), np.uint8)
    for i, rule in enumerate(rules):
        padded_rules[i, : len(rule)] = rule
    tiles = np.zeros((params.max_init_tiles, 2), np.uint8)
    tiles[: len(objects)] = np.array(objects, np.uint8).reshape(-1, 2)
    return Level(goal=np.array(goal + [0] * (5 - len(goal)), np.uint8), rules=padded_rules, init_tiles=tiles)


# Tiles: ball 3, square 4, pyramid 5, goal 6, key 7, hex 11, star 12, floor 1; colours: red 1, green 2,
# blue 3, purple 4, yellow 5, black 7, orange 8, white 9, pink 11.
HAND_GOAL = [1, 4, 2]  # hold the green square
HAND_RULES = [
    [3, 5, 3, 3, 5, 4, 2],  # blue pyramid next to yellow ball -> green square   (chain level 1)
    [11, 4, 4, 5, 3],  # purple square left of the agent -> blue pyramid         (chain level 2)
    [1, 7, 1, 1, 7],  # hold red key -> nothing (black floor)                    (distractor)
    [4, 3, 2, 12, 11, 11, 9],  # pink star above green ball -> white hex         (distractor)
]
HAND_OBJECTS = [(4, 4), (3, 5), (7, 1), (3, 2), (12, 11)]
HAND_TEXT = """goal: hold green square
rules:
  1. blue pyramid next to yellow ball → green square
  2. purple square left of agent → blue pyramid
  3. hold red key → nothing
  4. pink star above green ball → white hex
objects: purple square, yellow ball, red key, green ball, pink star"""


def test_text_and_metrics_of_a_hand_built_ruleset(xland):
    env, params = xland
    level = ruleset(HAND_GOAL, HAND_RULES, HAND_OBJECTS, params)
    assert env.level_text(level, params) == HAND_TEXT
    metrics = {k: int(v) for k, v in jax.jit(lambda level: env.level_metrics(level, params))(level).items()}
    assert metrics == {"num_rules": 4, "chain_depth": 2, "num_distractor_rules": 2, "num_objects": 5}
    assert bool(env.is_solvable(level, params))
    empty = ruleset([3, 6, 8], [], [], params)  # agent next to an orange goal tile, no rules, no objects
    assert level_to_text(empty) == "goal: agent next to orange goal\nrules: none\nobjects: none"
    on_position = ruleset([5, 3, 1, 4, 7], [], [], params)  # xminigrid's tile-on-position goal: (row, column)
    assert level_to_text(on_position).splitlines()[0] == "goal: red ball at row 4, column 7"


def test_encoding_is_xminigrids(xland):
    """Rulesets of the reference port, encoded by hand and by xminigrid's own goal and rule classes."""
    _, params = xland
    rng = random.Random(1)
    for _ in range(4):
        sampled = reference.sample_ruleset(rng, params)
        goal, rules = reference.xminigrid_objects(sampled)
        ours = reference.to_arrays(sampled, params)
        np.testing.assert_array_equal(np.asarray(goal.encode()), ours["goal"])
        theirs = np.stack([np.asarray(rule.encode()) for rule in rules])
        np.testing.assert_array_equal(theirs, ours["rules"][: len(theirs)])


def test_statistics_match_the_recipe(xland, metrics):
    _, params = xland
    rng = random.Random(0)
    port = [reference.to_arrays(reference.sample_ruleset(rng, params), params) for _ in range(N)]
    port_levels = Level(**{k: np.stack([p[k] for p in port]) for k in ("goal", "rules", "init_tiles")})
    env = envs.make("xland")
    theirs = {k: np.asarray(v) for k, v in jax.jit(jax.vmap(lambda l: env.level_metrics(l, params)))(port_levels).items()}
    for name, ours in metrics.items():
        standard_error = np.sqrt(ours.var() / N + theirs[name].var() / N)
        assert abs(ours.mean() - theirs[name].mean()) < 4 * standard_error, name
    # worked by hand: the goal has two tiles with probability 5/11; the chain is empty when every goal
    # tile is pruned (p = 0.1 each); the distractor rules are uniform in 0..4; a full chain has 14 rules
    p_empty = 6 / 11 * 0.1 + 5 / 11 * 0.01
    assert abs(np.mean(metrics["chain_depth"] == 0) - p_empty) < 4 * np.sqrt(p_empty * (1 - p_empty) / N)
    assert abs(metrics["num_distractor_rules"].mean() - 2.0) < 4 * np.sqrt(2.0 / N)
    assert set(np.unique(metrics["num_distractor_rules"])) == {0, 1, 2, 3, 4}
    assert metrics["chain_depth"].max() == 3 and set(np.unique(metrics["chain_depth"])) == {0, 1, 2, 3}
    assert metrics["num_rules"].max() <= params.max_rules == 18
    assert np.all(metrics["num_rules"] - metrics["num_distractor_rules"] <= 14)
    assert np.all(metrics["num_objects"] >= 1 + metrics["num_distractor_rules"])


def test_rules_are_packed_and_padded(levels, metrics):
    ids = np.asarray(levels.rules)[..., 0]
    assert np.array_equal((ids != 0).sum(axis=1), metrics["num_rules"])
    first_empty = np.argmin(np.concatenate([ids, np.zeros((N, 1))], axis=1) != 0, axis=1)
    assert np.array_equal(first_empty, metrics["num_rules"])  # non-empty rules come first
    tiles = np.asarray(levels.init_tiles)[..., 0]
    assert np.array_equal((tiles != 0).sum(axis=1), metrics["num_objects"])


def test_level_i_depends_only_on_seed_and_i(xland, levels):
    env, params = xland
    sample = generate._sampler(env, params, False)  # the compiled sampler of the fixture and the CLI
    shifted, _ = sample(jax.random.PRNGKey(0), jnp.int32(N // 2), N)
    assert_same_levels(take(shifted, slice(0, N // 2)), take(levels, slice(N // 2, N)))
    other_seed, _ = sample(jax.random.PRNGKey(1), jnp.int32(0), N)
    assert np.mean(np.all(np.asarray(other_seed.rules) == np.asarray(levels.rules), axis=(1, 2))) < 0.01


def test_parquet_round_trip(tmp_path, xland, levels):
    path = tmp_path / "rulesets.parquet"
    levelsets.write(path, "xland", levels)
    level_set = levelsets.read(path, expected_env="xland")
    assert level_set.params == xland[1]
    assert_same_levels(level_set.levels, levels)
    frame = pd.read_parquet(path)
    assert len(frame.loc[0, "rules"]) == 18 * 7 and len(frame.loc[0, "init_tiles"]) == 25 * 2
    assert frame["solvable"].all() and {"num_rules", "chain_depth", "num_distractor_rules"} <= set(frame.columns)


def test_shipped_set_is_seed_0(levels):
    """levelsets/xland-10k.parquet = `sfl sample-levels --env xland -n 10000 --seed 0`: its first rows are
    the fixture's (level i depends only on the seed and i)."""
    shipped = levelsets.read(Path(__file__).resolve().parents[1] / "levelsets" / "xland-10k.parquet", "xland")
    assert len(shipped) == 10_000 and shipped.metadata["generator"]["seed"] == 0
    assert shipped.params == envs.make("xland").default_params
    assert_same_levels(take(shipped.levels, slice(0, N)), levels)


def test_runs_in_xminigrids_environment(xland, levels):
    """Generated and hand-built rulesets reset and step in xminigrid's environment through the wrapper
    (which hands the ruleset to xminigrid's own reset and step; bench_xland.py times the two side by side)."""
    env, params = xland
    assert xminigrid.make(XMINIGRID_ENV)[1].max_steps == params.max_steps
    floor_goal = ruleset([2, 1, 7], [], [], params)  # stand on a black floor tile: any forward move
    batch = jax.tree.map(lambda *x: np.stack(x), floor_goal, floor_goal, *[take(levels, i) for i in range(6)])
    actions = np.array([[1, 0, 0], [1, 1, 2]] + [[0, 3, 4]] * 6, dtype=np.int32)  # turn, forward, ...

    def play(level, actions):
        key = jax.random.PRNGKey(7)
        first_obs, first = env.reset_to_level(key, level, params)

        def step(state, action):
            obs, state, reward, done, info = env.step(key, state, action, params)
            return state, (obs, reward, done, info["success"])

        _, steps = jax.lax.scan(step, first, actions)
        return first_obs, first.grid, steps

    first_obs, grids, (obs, reward, done, success) = jax.tree.map(np.asarray, jax.jit(jax.vmap(play))(batch, actions))
    assert first_obs.shape == (8, 5, 5, 2) and obs.shape == (8, 3, 5, 5, 2) and obs.dtype == np.uint8
    # the episode ends on the first forward move; stepping on regardless, the next forward succeeds again
    assert success[0].tolist() == [False, True, True] and done[0].tolist() == [False, True, True]
    np.testing.assert_allclose(reward[0, 1], 1 - 0.9 * 2 / params.max_steps, rtol=1e-6)
    assert not success[1].any() and not reward[1].any() and not done[1].any()
    # at reset, every object of the ruleset is on the grid, in four rooms walled in (wall = tile 2)
    for row in range(8):
        placed = Counter(map(tuple, grids[row].reshape(-1, 2).tolist()))
        wanted = Counter(tuple(tile) for tile in np.asarray(batch.init_tiles[row]).tolist() if tile[0] != 0)
        assert all(placed[tile] >= count for tile, count in wanted.items())
    assert np.all(grids[:, [0, -1], :, 0] == 2) and np.all(grids[:, :, [0, 6, -1], 0] != 1)


def test_accel_does_not_apply(xland, levels):
    env, params = xland
    with pytest.raises(SflError, match="ACCEL is not applicable to XLand"):
        env.mutate(jax.random.PRNGKey(0), take(levels, 0), params, 1)


# --- the command line ----------------------------------------------------------------------------
def test_cli_sample_info_render(run_cli, tmp_path, levels):
    path = tmp_path / "xland.parquet"
    code, out, _ = run_cli("sample-levels", "--env", "xland", "-n", N, "--seed", 0, "-o", path, "--json")
    assert code == 0 and json.loads(out)["metrics"]["num_rules"]["max"] <= 18
    assert_same_levels(levelsets.read(path).levels, levels)

    code, out, _ = run_cli("info", path, "--level", "0,5", "--json")
    texts = json.loads(out)["level_texts"]
    assert code == 0 and [t["index"] for t in texts] == [0, 5]
    assert texts[1]["text"] == level_to_text(take(levels, 5))
    code, out, _ = run_cli("info", path, "--level", "3")
    assert code == 0 and level_to_text(take(levels, 3)) in out

    image, words = tmp_path / "rulesets.png", tmp_path / "rulesets.txt"
    code, _, _ = run_cli("render", path, "-o", image, "--index", "0,1", "--text", words)
    assert code == 0 and image.stat().st_size > 0
    assert words.read_text() == f"level 0:\n{level_to_text(take(levels, 0))}\n\nlevel 1:\n{level_to_text(take(levels, 1))}\n"


def test_cli_text_needs_an_env_with_words(run_cli, tmp_path):
    holdout = Path(__file__).resolve().parents[1] / "levelsets" / "minigrid_holdout.parquet"
    code, out, err = run_cli("render", holdout, "-o", tmp_path / "maze.png", "--text", tmp_path / "maze.txt")
    assert code == 1 and out == "" and "no text form" in err
    assert not (tmp_path / "maze.png").exists() and not (tmp_path / "maze.txt").exists()


def test_cli_from_benchmark(run_cli, tmp_path, levels):
    """A file in xminigrid's benchmark format (written by xminigrid's own saver, jax arrays, shapes trimmed
    to the longest ruleset as upstream does): rows drawn by seed, padded back to the recipe's shapes."""
    rules = int((np.asarray(levels.rules)[..., 0] != 0).sum(axis=1).max())
    tiles = int((np.asarray(levels.init_tiles)[..., 0] != 0).sum(axis=1).max())
    benchmark = tmp_path / "high_test"
    save_bz2_pickle({"goals": jnp.asarray(levels.goal), "rules": jnp.asarray(levels.rules[:, :rules]),
                     "init_tiles": jnp.asarray(levels.init_tiles[:, :tiles]),
                     "num_rules": jnp.zeros((N, 1), jnp.uint8),
                     "generation_config": {"chain_depth": 3, "prune_prob": 0.1, "num_distractor_rules": 4,
                                           "sample_distractor_rules": True, "num_distractor_objects": 1,
                                           "save_path": "high_test"}}, str(benchmark))
    assert read_benchmark(benchmark)["rules"].shape == (N, rules, 7)
    path = tmp_path / "from_benchmark.parquet"
    code, out, _ = run_cli("sample-levels", "--env", "xland", "--from-benchmark", benchmark, "-n", 10, "--seed", 3,
                           "-o", path, "--json")
    assert code == 0 and json.loads(out)["generator"]["kind"] == "benchmark"
    level_set = levelsets.read(path)
    rows = level_set.column("benchmark_index")
    assert len(set(rows)) == 10 and list(rows) == sorted(rows)
    assert_same_levels(level_set.levels, take(levels, rows))


class _Harmless:
    def __reduce__(self):
        return (print, ("a benchmark file must not be able to call this",))


def test_cli_refuses_unsafe_or_foreign_benchmark_files(run_cli, tmp_path):
    unsafe, not_bz2, output = tmp_path / "unsafe", tmp_path / "plain", tmp_path / "out.parquet"
    with bz2.open(unsafe, "wb") as file:
        pickle.dump({"goals": _Harmless()}, file)
    not_bz2.write_text("goals,rules\n")
    for path, message in [(unsafe, "refusing to load: the pickle asks for builtins.print"),
                          (not_bz2, "not bz2-compressed"), (tmp_path / "missing", "no such benchmark file")]:
        code, out, err = run_cli("sample-levels", "--env", "xland", "--from-benchmark", path, "-n", 1, "-o", output)
        assert code == 1 and out == "" and message in err and "a benchmark file must not" not in out + err
        assert not output.exists()
    code, _, err = run_cli("sample-levels", "--env", "minigrid", "--from-benchmark", unsafe, "-n", 1, "-o", output)
    assert code == 1 and "use it with --env xland" in err
