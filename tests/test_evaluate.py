"""Evaluation (SPEC §5): the two-pass CVaR estimator and heatmaps on constructed tables (hand-worked),
episodes that run to completion, pass independence, the per-level cache, and `sfl cvar`, `sfl dominate`
and `sfl eval` end to end on tiny trained runs."""

import json
import math
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pyarrow.parquet as pq
import pytest
from minigrid_support import FORWARD, pad13

from sfl_cli import envs, levelsets, rollout, train
from sfl_cli.envs.minigrid import level_from_text
from sfl_cli.errors import SflError
from sfl_cli.evaluate import cvar, dominate, episodes, inputs, results

PASS_A = np.array([0.5, 0.0, 1.0, 0.2, 0.0, 0.9, 0.3, 0.7, 0.1, 0.6])
PASS_B = np.array([0.4, 0.1, 0.9, 0.3, 0.2, 1.0, 0.5, 0.6, 0.0, 0.8])
# Ranked by pass A (ties in level order): 1, 4, 8, 3, 6, 0, 9, 7, 5, 2.


def test_two_pass_estimator_by_hand():
    np.testing.assert_array_equal(cvar.ranking(PASS_A), [1, 4, 8, 3, 6, 0, 9, 7, 5, 2])
    alphas = (0.01, 10, 20, 25, 50, 100)
    np.testing.assert_array_equal(cvar.pass_b_rows(PASS_A, alphas), [1, 4, 8, 3, 6])  # α = 50 needs 5 levels
    assert cvar.pass_b_rows(PASS_A, (100,)).size == 0  # α = 100 needs no second pass
    only_needed = np.where(np.isin(np.arange(10), [1, 4, 8, 3, 6]), PASS_B, np.nan)
    values = cvar.cvar_at(PASS_A, only_needed, alphas)
    expected = {0.01: 0.1, 10: 0.1, 20: (0.1 + 0.2) / 2, 25: (0.1 + 0.2 + 0.0) / 3,  # ceil(2.5) = 3 levels
                50: (0.1 + 0.2 + 0.0 + 0.3 + 0.5) / 5, 100: 4.3 / 10}  # α = 100: mean pass-A success
    assert values == pytest.approx(expected)
    with pytest.raises(ValueError, match="missing levels"):
        cvar.cvar_at(PASS_A, only_needed, (60,))


def test_worst_counts_and_alphas():
    assert [cvar.worst_count(a, 10000) for a in (0.01, 0.1, 1, 10, 100)] == [1, 10, 100, 1000, 10000]
    assert cvar.worst_count(1, 50) == 1 and cvar.worst_count(30, 7) == 3 and cvar.worst_count(0.001, 10) == 1
    assert cvar.validate_alphas([10, 1, 10.0, 100]) == (1, 10, 100)
    for bad in (0, -1, 100.5, math.nan):
        with pytest.raises(SflError, match="outside \\(0, 100\\]"):
            cvar.validate_alphas([bad])
    assert [cvar.alpha_label(a) for a in (0.01, 10.0, 100)] == ["0.01", "10", "100"]


def test_standard_error_over_seeds():
    stats = cvar.over_seeds([0.2, 0.4, 0.6])
    assert stats["mean"] == pytest.approx(0.4) and stats["per_seed"] == [0.2, 0.4, 0.6]
    assert stats["se"] == pytest.approx(0.2 / math.sqrt(3))  # std(ddof=1) = 0.2
    one = cvar.over_seeds([0.7])
    assert one["mean"] == 0.7 and math.isnan(one["se"])


def test_heatmap_counts_and_fractions():
    a = [0.0, 0.05, 0.1, 0.55, 1.0, 1.0]
    b = [0.0, 0.95, 0.1, 0.5, 1.0, 0.0]
    counts = dominate.histogram(a, b)
    expected = np.zeros((10, 10), int)
    for i, j in [(0, 0), (0, 9), (1, 1), (5, 5), (9, 9), (9, 0)]:  # 0.1 opens bin 1; 1.0 is in bin 9
        expected[i, j] += 1
    np.testing.assert_array_equal(counts, expected)
    assert dominate.fractions(a, b) == pytest.approx({"better": 2 / 6, "equal": 3 / 6, "worse": 1 / 6})
    narrow = dominate.histogram([0.2, 0.4], [0.25, 0.45])  # the range is [0, 1], not the data's
    assert narrow[2, 2] == 1 and narrow[4, 4] == 1 and narrow.sum() == 2


def test_episodes_stop_when_all_have_ended():
    """A scripted always-forward policy: the goal straight ahead ends the episode at step 1 (reward
    1 - 0.9·1/5); facing a wall it times out at max_steps = 5. The batch stops at its last finish."""
    env = envs.make("minigrid", max_steps=5)
    params = env.default_params
    goal_ahead, wall_ahead = level_from_text(pad13(">G")), level_from_text(pad13(">#G."))
    forward = lambda net_params, hidden, obs, resets, key: (hidden, jnp.full(resets.shape, FORWARD),
                                                            jnp.zeros(resets.shape + (1,)), jnp.zeros(resets.shape + (1,)))
    run = jax.jit(lambda levels: rollout.complete_episodes(env, params, forward, None, jax.random.split(
        jax.random.PRNGKey(0), 2), levels, lambda batch: jnp.zeros((batch, 1)), 1, params.max_steps))
    stack = lambda *levels: jax.tree.map(lambda *x: jnp.stack(x), *levels)
    arrived, active, returns, steps = run(stack(goal_ahead, wall_ahead))
    np.testing.assert_array_equal(arrived, [1, 0])
    np.testing.assert_array_equal(active, [1, 1])
    np.testing.assert_allclose(returns, [1 - 0.9 / 5, 0.0], rtol=1e-6)
    assert int(steps) == 5
    assert int(run(stack(goal_ahead, goal_ahead))[3]) == 1


@pytest.fixture(scope="module")
def level_file(tmp_path_factory):
    """16 solvable Minigrid levels at the default settings."""
    env = envs.make("minigrid")
    keys = jax.random.split(jax.random.PRNGKey(4), 64)
    levels = jax.vmap(env.sample_level, (0, None))(keys, env.default_params)
    solvable = np.flatnonzero(np.asarray(jax.vmap(env.is_solvable, (0, None))(levels, env.default_params)))[:16]
    path = tmp_path_factory.mktemp("levels") / "levels16.parquet"
    levelsets.write(path, "minigrid", jax.tree.map(lambda x: np.asarray(x)[solvable], levels))
    return path


def test_passes_are_independent_and_results_do_not_depend_on_the_batch(tiny_minigrid_runs, level_file):
    run = train.load_run(tiny_minigrid_runs["dr"], [0])
    level_set = levelsets.read(level_file)
    ids = level_set.column("level_id")
    evaluate = lambda key, rows: episodes.evaluate_levels(
        run.trainer.module, run.params[0], "minigrid", level_set.params,
        jax.tree.map(lambda x: np.asarray(x)[rows], level_set.levels), ids[rows], key, 10)
    every = np.arange(16)
    success_a, return_a = evaluate(episodes.pass_key(0, "A"), every)
    _, return_b = evaluate(episodes.pass_key(0, "B"), every)
    assert not np.array_equal(return_a, return_b)  # independent episodes
    assert np.all((0 <= success_a) & (success_a <= 1)) and np.all(success_a * 10 == np.round(success_a * 10))
    again, _ = evaluate(episodes.pass_key(0, "A"), every)
    np.testing.assert_array_equal(again, success_a)  # deterministic given the key
    subset = np.array([13, 2, 7])
    part_success, part_return = evaluate(episodes.pass_key(0, "A"), subset)  # another chunk shape and order
    np.testing.assert_array_equal(part_success, success_a[subset])
    np.testing.assert_allclose(part_return, return_a[subset], rtol=1e-6)


def test_cache_is_reused_and_extended(tiny_minigrid_runs, level_file, tmp_path, monkeypatch):
    shutil.copytree(tiny_minigrid_runs["sfl"], tmp_path / "sfl")
    rolled = []
    real = episodes.evaluate_levels
    monkeypatch.setattr(episodes, "evaluate_levels", lambda *args, **kw: rolled.append(len(args[5])) or real(*args, **kw))
    runs = inputs.load_runs([str(tmp_path / "sfl")])
    level_set = levelsets.read(level_file)
    first, _ = cvar.evaluate(runs, level_set, [25, 100], 10)
    assert rolled == [16, 4]  # pass A on all 16 levels, pass B on the worst ceil(25% · 16) = 4
    again, _ = cvar.evaluate(runs, levelsets.read(level_file), [25, 100], 10)
    assert rolled == [16, 4] and again == first  # nothing rolled out again
    wider, tables = cvar.evaluate(runs, level_set, [25, 50, 100], 10)
    assert rolled == [16, 4, 4] and wider["runs"][0]["cvar"]["25"] == first["runs"][0]["cvar"]["25"]
    cached = pq.read_table(next((tmp_path / "sfl" / "eval").glob("*-e10-seed0.parquet"))).to_pandas()
    assert list(cached.columns) == list(results.COLUMNS)
    assert (cached["pass"] == "A").sum() == 16 and (cached["pass"] == "B").sum() == 8
    assert set(cached["run"]) == {"sfl"} and set(cached["method"]) == {"sfl"} and set(cached["episodes"]) == {10}
    assert tables[0].num_rows == 24


def test_cvar_dominate_eval_end_to_end(run_cli, tiny_minigrid_runs, level_file, tmp_path):
    dr, sfl = tiny_minigrid_runs["dr"], tiny_minigrid_runs["sfl"]
    code, out, err = run_cli("cvar", dr, sfl, "--levels", level_file, "--json", "--plot", tmp_path / "cvar.png",
                             "--out", tmp_path / "out")
    assert code == 0, err
    report = json.loads(out)
    assert set(report) == {"levels", "num_levels", "episodes", "runs"} and report["episodes"] == 10
    assert report["num_levels"] == 16
    alphas = ["0.01", "0.1", "1", "2", "5", "10", "20", "50", "100"]  # Minigrid's default list
    for row, seeds in zip(report["runs"], ([0, 1], [0])):
        assert set(row) == {"run", "env", "method", "seeds", "mean_success", "cvar"} and row["seeds"] == seeds
        assert list(row["cvar"]) == alphas and row["env"] == "minigrid"
        for stats in [row["mean_success"], *row["cvar"].values()]:
            assert set(stats) == {"mean", "se", "per_seed"} and len(stats["per_seed"]) == len(seeds)
            assert 0 <= stats["mean"] <= 1
        assert row["cvar"]["100"] == row["mean_success"]
    assert [row["run"] for row in report["runs"]] == ["dr", "sfl"]
    assert report["runs"][1]["mean_success"]["se"] is None  # one seed: no standard error
    assert (tmp_path / "cvar.png").stat().st_size > 0
    assert json.loads((tmp_path / "out" / "cvar.json").read_text()) == report
    per_level = pq.read_table(tmp_path / "out" / "per_level.parquet").to_pandas()
    assert len(per_level) == 3 * (16 + 8)  # three run seeds × (pass A + pass B on the worst 50%)

    code, out, err = run_cli("cvar", f"{dr}:seed=1", "--levels", level_file, "--alpha", 50)
    assert code == 0 and "dr:seed=1" in out and "α=100" not in out and "CVaR α=50%" in out
    # --num-levels N: the first N levels only; their pass-A results are the cached ones of the full set.
    code, out, err = run_cli("cvar", dr, "--levels", level_file, "--num-levels", 4, "--alpha", 50, "--json")
    head = json.loads(out)
    assert code == 0 and head["num_levels"] == 4, err
    first = per_level[(per_level["pass"] == "A") & per_level["level_id"].isin(levelsets.read(level_file).column("level_id")[:4])]
    for seed, stats in zip(head["runs"][0]["seeds"], head["runs"][0]["mean_success"]["per_seed"]):
        assert stats == pytest.approx(first[(first["run"] == "dr") & (first["seed"] == seed)]["success"].mean())

    code, out, err = run_cli("dominate", sfl, dr, "--levels", level_file, "--json", "--plot", tmp_path / "heat.png")
    assert code == 0, err
    heat = json.loads(out)
    assert heat["reference"] == "sfl" and [c["run"] for c in heat["comparisons"]] == ["dr"] and heat["num_levels"] == 16
    comparison = heat["comparisons"][0]
    assert np.sum(comparison["counts"]) == 16 and np.shape(comparison["counts"]) == (10, 10)
    assert comparison["better"] + comparison["equal"] + comparison["worse"] == pytest.approx(1)
    assert (tmp_path / "heat.png").stat().st_size > 0

    code, out, err = run_cli("eval", dr, "--json", "--plot", tmp_path / "test.png")
    assert code == 0, err
    test = json.loads(out)
    assert test["test_set"] == "holdout" and len(test["levels"]) == 8 and "SixteenRooms" in test["levels"]
    levels = test["runs"][0]["levels"]
    assert [level["name"] for level in levels] == test["levels"]
    assert all(len(level["success"]["per_seed"]) == 2 and 0 <= level["success"]["mean"] <= 1 for level in levels)
    assert (tmp_path / "test.png").stat().st_size > 0
    code, out, _ = run_cli("eval", sfl)
    assert code == 0 and "StandardMaze" in out and "mean" in out


def test_bad_input(run_cli, tiny_minigrid_runs, level_file, tmp_path):
    dr = tiny_minigrid_runs["dr"]
    (tmp_path / "bare").mkdir()
    shutil.copy(dr / "config.json", tmp_path / "bare" / "config.json")
    level_set = levelsets.read(level_file)
    empty, unsolvable = tmp_path / "empty.parquet", tmp_path / "unsolvable.parquet"
    pq.write_table(level_set.table.slice(0, 0), empty)
    column = level_set.table.column_names.index("solvable")
    flagged = level_set.table.set_column(column, "solvable", [np.arange(16) != 3])
    pq.write_table(flagged, unsolvable)
    output = tmp_path / "out.png"
    cases = [
        (["cvar", dr, "--levels", levelsets.shipped_path("jaxnav_test_maps.parquet")], "is a minigrid run but"),
        (["cvar", dr, "--levels", level_file, "--alpha", 0], "outside (0, 100]"),
        (["cvar", dr, "--levels", level_file, "--alpha", 150], "outside (0, 100]"),
        (["cvar", dr, "--levels", empty], "holds no levels"),
        (["cvar", dr, "--levels", level_file, "--num-levels", 0], "--num-levels must be at least 1"),
        (["cvar", tmp_path / "bare", "--levels", level_file], "has no parameters"),
        (["cvar", dr, dr, "--levels", level_file], "given twice"),
        (["cvar", tmp_path / "nowhere", "--levels", level_file], "is not a directory"),
        (["cvar", dr, "--levels", tmp_path / "missing.parquet"], "no such file"),
        (["cvar", f"{dr}:seed=7", "--levels", level_file], "not 7"),
        (["cvar", f"{dr}:seed=x", "--levels", level_file], "cannot read the seeds"),
        (["cvar", dr, "--levels", level_file, "--plot", tmp_path / "no" / "x.png"], "does not exist"),
        (["dominate", dr, "--levels", level_file], "at least one other run"),
        (["eval", dr, "--test-set", "single"], "unknown test set 'single'"),
    ]
    for args, message in cases:
        code, out, err = run_cli(*args, *(["--plot", output] if "--plot" not in args else []))
        assert code == 1 and out == "" and message in err and len(err.strip().splitlines()) == 1, (args, err)
    assert not output.exists() and not (tmp_path / "bare" / "eval").exists()

    code, out, err = run_cli("cvar", dr, "--levels", unsolvable, "--alpha", 50, "--json")
    assert code == 0 and "1 of 16 levels" in err and "unsolvable" in err and json.loads(out)["runs"]


def test_clashing_run_names_are_told_apart(tiny_minigrid_runs, tmp_path):
    for parent in ("a", "b"):
        shutil.copytree(tiny_minigrid_runs["sfl"], tmp_path / parent / "run")
    warnings = []
    runs = inputs.load_runs([str(tmp_path / "a" / "run"), str(tmp_path / "b" / "run")], warnings.append)
    assert [run.label for run in runs] == ["a/run", "b/run"] and "share a directory name" in warnings[0]
