"""Evaluation (paper §6): the two-pass CVaR estimator and heatmaps on constructed tables (hand-worked),
episodes that run to completion, pass independence, the per-level cache, and `sfl cvar`, `sfl dominate`
and `sfl eval` end to end on tiny trained runs."""

import json
import math
import shutil
import types

import jax
import jax.numpy as jnp
import numpy as np
import pyarrow.parquet as pq
import pytest
from minigrid_support import FORWARD, pad13, write_solvable_levels

from sfl_cli import envs, levelsets, rollout, runs, train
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
    return write_solvable_levels(tmp_path_factory.mktemp("levels") / "levels16.parquet", 16, seed=4, sampled=64)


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
    # acting on the mode in Minigrid (dynamics deterministic given the level): every episode of a level is the
    # same, whatever the key, so each level is solved always or never
    mode = lambda key: episodes.evaluate_levels(run.trainer.module, run.params[0], "minigrid", level_set.params,
                                                level_set.levels, ids, key, 10, deterministic=True)
    (mode_a, mode_return_a), (mode_b, mode_return_b) = mode(episodes.pass_key(0, "A")), mode(episodes.pass_key(0, "B"))
    np.testing.assert_array_equal(mode_a, mode_b)
    np.testing.assert_allclose(mode_return_a, mode_return_b, rtol=1e-6)
    assert set(np.unique(mode_a)) <= {0.0, 1.0}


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
    assert set(report) == {"levels", "num_levels", "episodes", "runs", "warnings"} and report["episodes"] == 10
    assert report["warnings"] == [line for line in err.splitlines() if line.startswith("warning")]
    for run in ("dr", "sfl"):  # trained at the cpu preset's 25 walls, evaluated on 60-wall levels
        assert report["warnings"].count(f"warning: {run} trained at n_walls 25, evaluating levels of n_walls 60 (give "
                                        f"--levels with a set of the trained distribution: sfl sample-levels --env "
                                        f"minigrid --set n_walls=25 -n 16 --solvable-only -o levels.parquet)") == 1
    assert report["num_levels"] == 16
    alphas = ["0.01", "0.1", "1", "2", "5", "10", "20", "50", "100"]  # Minigrid's default list
    for row, seeds in zip(report["runs"], ([0, 1], [0])):
        assert set(row) == {"run", "env", "method", "seeds", "mean_success", "cvar", *inputs.STATUS_KEYS,
                            inputs.STOPPED_BY, *inputs.READ_KEYS}
        assert row["stopped_by"] == "finished"
        assert row["seeds"] == seeds and row["state"] == "finished" and row["updates_done"] == row["updates_total"] == 4
        assert row["params_from"] == "params" and row["params_update"] == 4 and row["trained_by"] is None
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


def stand_in(label, env_name="minigrid", **params):
    """A trained run as the evaluation inputs see it, trained at env params `params` (nothing trained)."""
    env = envs.make(env_name, **params)
    trainer = types.SimpleNamespace(env=env, env_params=env.default_params)
    return types.SimpleNamespace(label=label, imported=False, env_name=env_name,
                                 trained=types.SimpleNamespace(trainer=trainer))


def test_the_default_level_set_is_the_training_distribution():
    """Without --levels: the shipped set of the runs' training distribution, else the paper's (the first)."""
    shipped = lambda *runs: inputs.shipped_levels(runs[0].env_name, runs).name
    assert shipped(stand_in("a", n_walls=25)) == "minigrid-25walls-10k.parquet"
    assert shipped(stand_in("a", n_walls=60)) == shipped(stand_in("a")) == "minigrid-10k.parquet"
    assert shipped(stand_in("a", n_walls=25, max_steps=100)) == "minigrid-25walls-10k.parquet"  # not a level param
    assert shipped(stand_in("a", n_walls=40)) == "minigrid-10k.parquet"  # no set matches: the default
    assert shipped(stand_in("a", n_walls=25), stand_in("b", n_walls=60)) == "minigrid-10k.parquet"  # runs differ
    assert shipped(stand_in("a", "jaxnav", fill=0.3)) == "jaxnav-fill0.3-10k.parquet"
    assert shipped(stand_in("a", "jaxnav", fill=0.3, max_v=2.0)) == "jaxnav-fill0.3-10k.parquet"  # dynamics
    assert shipped(stand_in("a", "jaxnav")) == "jaxnav-10k.parquet"
    for name in ("minigrid", "jaxnav"):  # each set holds what the env declares it for
        for path in inputs.declared_levels(name):
            level_set = levelsets.read(path, expected_env=name)
            assert len(level_set) == 10_000 and level_set.column("solvable").all()
            assert inputs.shipped_levels(name, [stand_in("a", name, **level_set.metadata["env_params"])]) == path


def test_a_run_of_another_distribution_is_warned_about():
    warned = []
    level_set = inputs.load_levels(None, [stand_in("forty", n_walls=40), stand_in("sixty")], warned.append, count=5)
    assert level_set.path.name == "minigrid-10k.parquet" and len(level_set) == 5
    assert warned == ["warning: forty trained at n_walls 40, evaluating levels of n_walls 60 (give --levels with a "
                      "set of the trained distribution: sfl sample-levels --env minigrid --set n_walls=40 -n 5 "
                      "--solvable-only -o levels.parquet)"]
    warned.clear()
    inputs.load_levels(None, [stand_in("easy", n_walls=25)], warned.append, count=5)
    assert warned == []  # trained on the set's distribution
    nav = levelsets.read(levelsets.shipped_path("jaxnav-10k.parquet")).head(3)
    assert inputs.distribution_warnings([stand_in("jaxnav-dr", "jaxnav", fill=0.3)], nav) == [
        "warning: jaxnav-dr trained at fill 0.3, evaluating levels of fill up to 0.6 (give --levels with a set of the "
        "trained distribution: sfl sample-levels --env jaxnav --set fill=0.3 -n 3 --solvable-only -o levels.parquet)"]
    assert inputs.distribution_warnings([stand_in("fast", "jaxnav", max_v=2.0)], nav) == [
        "warning: fast is evaluated with the level set's max_v 1.0 (trained at max_v 2.0; the rollouts use the level "
        "set's params) (give --levels with a set of the trained params: sfl sample-levels --env jaxnav --set "
        "max_v=2.0 -n 3 --solvable-only -o levels.parquet)"]
    assert inputs.distribution_warnings([stand_in("nav", "jaxnav")], nav) == []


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
        (["cvar", dr, "--levels", level_file, "--ci", 0], "--ci 0 is outside (0, 100)"),
        (["cvar", dr, "--levels", level_file, "--ci", 100], "--ci 100 is outside (0, 100)"),
        (["dominate", dr, dr, "--levels", level_file, "--ci", 120], "--ci 120 is outside (0, 100)"),
        (["eval", dr, "--ci", 120], "--ci 120 is outside (0, 100)"),
        (["cvar", dr, "--levels", level_file, "--bootstrap-samples", 0], "--bootstrap-samples must be a positive"),
        (["cvar", dr, "--levels", level_file, "--ci", 95, "--ci-method", "bca"], "use --ci-method percentile"),
        (["eval", dr, "--ci", 95, "--ci-method", "basic"], "not one of: percentile, bca"),
        (["cvar", dr, "--levels", level_file, "--compare", tmp_path / "bare"], "is not one of the runs given"),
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


def _copies(tiny_minigrid_runs, tmp_path, names=("dr", "sfl")):
    """Copies of the tiny runs (their caches stay untouched by what these tests add to pass B)."""
    for name in names:
        shutil.copytree(tiny_minigrid_runs[name], tmp_path / name)
    return [tmp_path / name for name in names]


def test_bootstrap_intervals_end_to_end(run_cli, tiny_minigrid_runs, level_file, tmp_path):
    dr, sfl = _copies(tiny_minigrid_runs, tmp_path)
    args = ("cvar", dr, sfl, "--levels", level_file, "--alpha", 25, "--alpha", 100, "--ci", 90,
            "--bootstrap-samples", 300, "--compare", dr)
    code, out, err = run_cli(*args, "--json", "--plot", tmp_path / "cvar.png", "--out", tmp_path / "deep" / "er" / "out")
    assert code == 0, err
    report = json.loads(out)
    for row, over in zip(report["runs"], ("seeds and levels", "levels")):
        assert row["ci_over"] == over
        for stats in [row["mean_success"], *row["cvar"].values()]:
            assert stats["ci_level"] == 90 and stats["bootstrap_samples"] == 300
            assert stats["ci"][0] <= stats["mean"] <= stats["ci"][1]
    assert report["reference"] == "dr" and [d["run"] for d in report["differences"]] == ["sfl"]
    difference = report["differences"][0]
    for alpha in ("25", "100"):
        expected = report["runs"][1]["cvar"][alpha]["mean"] - report["runs"][0]["cvar"][alpha]["mean"]
        assert difference["cvar"][alpha]["value"] == pytest.approx(expected)
        assert difference["cvar"][alpha]["ci"][0] <= difference["cvar"][alpha]["ci"][1]
    assert difference["mean_success"]["value"] == pytest.approx(difference["cvar"]["100"]["value"])
    per_level = pq.read_table(tmp_path / "deep" / "er" / "out" / "per_level.parquet").to_pandas()
    pass_b = per_level[per_level["pass"] == "B"].groupby(["run", "seed"]).size()
    assert (pass_b > 4).all()  # the resamples reached beyond the worst ceil(25% · 16) = 4: pass B was extended
    assert (tmp_path / "cvar.png").stat().st_size > 0
    code, again, _ = run_cli(*args, "--json")
    assert code == 0 and json.loads(again) == report  # same --bootstrap-seed, same numbers
    code, other, _ = run_cli(*args, "--json", "--bootstrap-seed", 1)
    assert json.loads(other)["runs"][0]["cvar"]["25"]["mean"] == report["runs"][0]["cvar"]["25"]["mean"]
    code, out, _ = run_cli(*args)
    assert code == 0 and "[low, high]: 90 % bootstrap CI, 300 resamples of seeds and levels" in out and "sfl − dr" in out
    assert "one seed: the interval of sfl is over levels only" in out
    mean = report["runs"][0]["mean_success"]
    assert f"{mean['mean']:.3f} [{mean['ci'][0]:.3f}, {mean['ci'][1]:.3f}]" in out

    code, out, err = run_cli("dominate", sfl, dr, "--levels", level_file, "--ci", 90, "--bootstrap-samples", 300,
                             "--json", "--plot", tmp_path / "heat.png")
    assert code == 0, err
    improvement = json.loads(out)["comparisons"][0]["probability_of_improvement"]
    success = {(run, seed): group.sort_values("level_id")["success"].to_numpy()
               for (run, seed), group in per_level[per_level["pass"] == "A"].groupby(["run", "seed"])}
    pairs = [np.where(success["sfl", 0] == success["dr", seed], 0.5, success["sfl", 0] > success["dr", seed])
             for seed in (0, 1)]
    assert improvement["value"] == pytest.approx(np.mean(pairs))  # by hand: levels × (sfl seed, dr seed) pairs
    assert 0 <= improvement["ci"][0] <= improvement["ci"][1] <= 1 and improvement["ci_level"] == 90
    code, out, _ = run_cli("dominate", sfl, dr, "--levels", level_file)
    assert code == 0 and f"{improvement['value']:.3f}" in out and "P(sfl > run)" in out

    for method in ("percentile", "bca"):
        code, out, err = run_cli("eval", dr, sfl, "--ci", 90, "--bootstrap-samples", 200, "--ci-method", method, "--json",
                                 "--plot", tmp_path / "test.png")
        assert code == 0, err
        test = json.loads(out)
        two, one = test["runs"]
        for stats in [two["mean_success"], *(level["success"] for level in two["levels"])]:
            assert stats["ci"][0] <= stats["mean"] <= stats["ci"][1] and stats["bootstrap_samples"] == 200
        assert one["mean_success"]["ci"] == [None, None] and one["ci_over"] == "seeds"  # one seed: none over seeds


def _write_status(run_dir, **status):
    (run_dir / "status.json").write_text(json.dumps(status))


def test_evaluations_report_what_each_run_did(run_cli, tiny_minigrid_runs, level_file, tmp_path):
    stopped, finished = _copies(tiny_minigrid_runs, tmp_path, ("dr", "sfl"))
    ledger = {"train_env_steps": 900, "scoring_env_steps": 80, "eval_env_steps": 20, "compile_seconds": 3.0}
    _write_status(stopped, updates_done=31, updates_total=200, state="stopped", **ledger, total_env_steps=1000,
                  wall_seconds=12.5)
    _write_status(finished, updates_done=200, updates_total=200, state="finished", **ledger, total_env_steps=1200,
                  wall_seconds=30.0)
    code, out, err = run_cli("cvar", stopped, finished, "--levels", level_file, "--num-levels", 100, "--alpha", 100,
                             "--json")
    assert code == 0, err
    report = json.loads(out)
    assert report["num_levels"] == 16 and "--num-levels 100 is more than the 16 levels" in err
    assert [{key: row[key] for key in inputs.STATUS_KEYS} for row in report["runs"]] == [
        {"updates_done": 31, "updates_total": 200, "state": "stopped", "total_env_steps": 1000, "wall_seconds": 12.5},
        {"updates_done": 200, "updates_total": 200, "state": "finished", "total_env_steps": 1200, "wall_seconds": 30.0}]
    warnings = [line for line in err.splitlines() if line.startswith("warning")]
    trained_elsewhere = [line for line in warnings if "trained at" in line]  # the cpu preset's 25 walls, not the file's
    warnings = [line for line in warnings if line not in trained_elsewhere]
    assert len(warnings) == 3 and len(trained_elsewhere) == 2, err
    # the warning names the update of the parameters evaluated (the fixture's last checkpoint, update 4), not
    # the faked status.json's 31
    assert "dr is stopped at 4 of 200 updates" in warnings[0] and "differ by more than 10%" in warnings[1]
    assert report["runs"][0]["params_update"] == 4
    assert "more than the 16 levels" in warnings[2]
    code, out, _ = run_cli("cvar", stopped, finished, "--levels", level_file, "--alpha", 100)
    assert code == 0 and "31 / 200" in out and "stopped" in out and "1,200" in out

    _write_status(stopped, updates_done=4, updates_total=4, state="finished", total_env_steps=1100, wall_seconds=1.0)
    _write_status(finished, updates_done=4, updates_total=4, state="finished")  # written before the compute ledger
    code, out, err = run_cli("dominate", stopped, finished, "--levels", level_file, "--json")
    assert code == 0 and "warning" not in err.replace("warning: dr trained at", "").replace(
        "warning: sfl trained at", ""), err  # one run's steps are unknown: nothing to compare
    rows = json.loads(out)["runs"]
    assert rows[1]["total_env_steps"] is None and rows[1]["wall_seconds"] is None and rows[0]["total_env_steps"] == 1100
    code, out, err = run_cli("eval", stopped, finished)
    assert code == 0 and "warning" not in err and "4 / 4" in out and "—" in out
    # stopped by their budgets, as planned: no "before the end" warning; the same time budget reached within 10 %
    # of the same wall time: matched by time, whatever their env steps; a step budget: matched by steps
    _write_status(stopped, updates_done=4, updates_total=200, state="stopped", total_env_steps=1000,
                  wall_seconds=12.5, time_budget="12s", step_budget=None)
    _write_status(finished, updates_done=4, updates_total=200, state="stopped", total_env_steps=3000,
                  wall_seconds=12.9, time_budget="12s", step_budget=None)
    code, out, err = run_cli("dominate", stopped, finished, "--levels", level_file, "--json")
    assert code == 0 and all("trained at" in line for line in err.splitlines() if "warning" in line), err
    assert [row["stopped_by"] for row in json.loads(out)["runs"]] == ["time budget", "time budget"]
    _write_status(finished, updates_done=4, updates_total=200, state="stopped", total_env_steps=3000,
                  wall_seconds=12.9, time_budget=None, step_budget=3000)
    code, out, err = run_cli("dominate", stopped, finished, "--levels", level_file, "--json")
    assert code == 0 and "differ by more than 10%" in err and "before the end" not in err, err  # by steps, by time
    (finished / "status.json").unlink()
    code, out, err = run_cli("eval", finished, "--json")
    assert code == 0 and "has no status.json" in err and json.loads(out)["runs"][0]["state"] is None


def _untrained_run(run_dir, config, **status):
    """A run directory holding an untrained policy (random parameters; nothing is trained or compiled)."""
    runs.create(run_dir, config)
    trainer = train.trainer_for(config)
    shapes = jax.eval_shape(trainer._init_one, jax.random.PRNGKey(0)).train_state.params
    for seed in range(config["seed"], config["seed"] + config["seeds"]):
        key = jax.random.PRNGKey(seed)
        leaves, tree = jax.tree.flatten(shapes)
        runs.save_params(run_dir, seed, jax.tree.unflatten(tree, [
            0.1 * jax.random.normal(jax.random.fold_in(key, index), leaf.shape, leaf.dtype)
            for index, leaf in enumerate(leaves)]))
    _write_status(run_dir, **status)
    return run_dir


def test_multi_robot_evaluation_end_to_end(run_cli, tmp_path):
    """jaxnav-multi, two hand-made 2-robot levels (of 4 slots) whose outcome any policy gets at step 1: on
    level 0 robot 0 starts on its goal (it arrives) and robot 1 overlaps the left wall (it collides), so
    success = 1/2 of the active robots; on level 1 both start on their goals: success 1."""
    from jaxnav_support import open_map
    from sfl_cli.envs import jaxnav
    from sfl_cli.envs.jaxnav.level import stack_levels
    from train_support import tiny

    params = envs.make("jaxnav-multi").default_params
    level = lambda starts, goals: jaxnav.make_level(open_map(params.height), np.array(starts)[:, :2],
                                                    np.array(starts)[:, 2], goals, params)
    half = level([(5.5, 5.5, 0.0), (1.1, 8.5, 0.0)], [(5.5, 5.5), (8.5, 2.5)])
    both = level([(5.5, 5.5, 0.0), (8.5, 2.5, 1.0)], [(5.5, 5.5), (8.5, 2.5)])
    path = levelsets.write(tmp_path / "two.parquet", "jaxnav-multi", stack_levels([half, both]), params=params)
    config = tiny("jaxnav-multi", "dr", seeds=2)
    done = {"updates_done": 4, "updates_total": 4, "state": "finished", "total_env_steps": 100, "wall_seconds": 1.0}
    a, b = _untrained_run(tmp_path / "a", config, **done), _untrained_run(tmp_path / "b", config, **done)

    code, out, err = run_cli("cvar", a, b, "--levels", path, "--alpha", 50, "--alpha", 100, "--episodes", 3, "--json",
                             "--ci", 95, "--bootstrap-samples", 100)
    assert code == 0, err
    for row in json.loads(out)["runs"]:
        assert row["env"] == "jaxnav-multi" and row["cvar"]["50"]["per_seed"] == [0.5, 0.5]
        assert row["cvar"]["100"]["per_seed"] == [0.75, 0.75] and row["cvar"]["100"]["ci"] == [0.5, 1.0]
    code, out, err = run_cli("dominate", a, b, "--levels", path, "--episodes", 3, "--json")
    comparison = json.loads(out)["comparisons"][0]
    assert code == 0 and comparison["equal"] == 1 and comparison["probability_of_improvement"]["value"] == 0.5, err
    code, out, err = run_cli("eval", a, "--test-set", path, "--episodes", 3, "--json")
    assert code == 0, err
    assert [level["success"]["per_seed"] for level in json.loads(out)["runs"][0]["levels"]] == [[0.5, 0.5], [1.0, 1.0]]


def test_the_test_set_figure_draws_a_mean_a_rounding_error_outside_its_interval(tmp_path):
    """Seeds' successes 0.6, 0.8, 0.7 average to 0.6999999999999998 while every bootstrap resample of
    the one level gives the interval [0.7, 0.7] (measured on a JaxNav run); the bars were refused then."""
    from sfl_cli.plotting import evaluation as figures
    mean = sum([0.6, 0.8, 0.7]) / 3
    assert mean < 0.7
    band = {"mean": mean, "ci": [0.7, 0.7], "ci_level": 95.0, "per_seed": [0.6, 0.8, 0.7]}
    assert figures._band(band) == (mean, 0.0, 0.7 - mean)
    level = {"name": "SingleNav1", "success": band, "mean_return": {"mean": 1.0, "ci": [0.5, 1.5], "ci_level": 95.0}}
    report = {"test_set": "single", "episodes": 10, "levels": ["SingleNav1"],
              "runs": [{"run": "plr", "levels": [level], "mean_success": band}]}
    figures.hand_designed_figure(report, tmp_path / "test-set.png")
    assert (tmp_path / "test-set.png").stat().st_size > 0
