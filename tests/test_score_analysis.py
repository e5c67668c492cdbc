"""`sfl score-analysis`: binning and its stopping rule, the per-level aggregation over copies, Pearson, the
command end to end on the tiny runs (collection, --levels reuse, --json, --plot) and `--buffers`."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from scipy import stats as scipy_stats

from sfl_cli import config as configuration
from sfl_cli import levelsets, runs, train
from sfl_cli.analysis import score_analysis as analysis
from sfl_cli.curricula import scores
from sfl_cli.errors import SflError

# Collection rolls past Minigrid's 250-step limit, so every level completes an episode (failures too).
TINY = ["--per-bin", 2, "--collect-steps", 260, "--collect-batch", 16, "--max-batches", 2, "--copies", 2,
        "--steps", 260]


# --- bins ------------------------------------------------------------------------------------------

def test_bins_close_on_their_upper_edge():
    assert analysis.bin_labels(10)[0] == "(-inf, 0.1]" and analysis.bin_labels(10)[-1] == "(0.9, 1]"
    rates = [0.0, 0.05, 0.1, 0.1000001, 0.95, 1.0, np.nan]
    np.testing.assert_array_equal(analysis.bin_index(rates, 10), [0, 0, 0, 1, 9, 9, -1])
    # k/n exactly on an edge, from counts (3/10, 6/20, and two agents 1+2 of 2x5): all close (0.2, 0.3]
    rate = analysis.success_rates([[3], [6], [0]], [10, 20, 0])
    np.testing.assert_array_equal(analysis.bin_index(rate, 10), [2, 2, -1])
    np.testing.assert_array_equal(analysis.bin_index(analysis.success_rates([[1, 2]], [5]), 10), [2])
    np.testing.assert_array_equal(analysis.bin_index([1 / 3, 0.34, 2 / 3], 3), [0, 1, 1])


def test_take_into_bins_fills_each_bin_in_batch_order_up_to_its_room():
    accept = analysis.take_into_bins([0, 0, 1, -1, 0, 2, 1, 1], counts=[1, 0, 5], per_bin=2)
    np.testing.assert_array_equal(accept, [1, 0, 1, 0, 0, 0, 1, 0])


def _scripted(batches):
    """sample_batch over scripted success rates; level i of batch b has id 100·b + i."""

    def sample_batch(index):
        if index >= len(batches):
            raise AssertionError(f"batch {index} was drawn after the bins were full")
        rates = np.asarray(batches[index], np.float64)
        return {"id": 100 * index + np.arange(len(rates))}, rates

    return sample_batch


def test_collection_stops_once_every_bin_is_full():
    seen = []
    collection = analysis.collect(_scripted([[0.0, 0.4, np.nan, 0.3], [0.9, 0.0, 1.0, 0.8]]), num_bins=2, per_bin=2,
                                  max_batches=10, on_batch=lambda batches, counts: seen.append(counts.tolist()))
    assert collection.complete and collection.unfilled() == [] and collection.batches == 2
    assert (collection.tried, collection.no_episode) == (8, 1)
    np.testing.assert_array_equal(collection.levels["id"], [0, 1, 100, 102])
    np.testing.assert_array_equal(collection.success, [0.0, 0.4, 0.9, 1.0])
    np.testing.assert_array_equal(collection.bins, [0, 0, 1, 1])
    assert seen == [[2, 0], [2, 2]]


def test_collection_reports_the_bins_it_could_not_fill():
    collection = analysis.collect(_scripted([[0.1, 0.2, 0.9]] * 3), num_bins=3, per_bin=2, max_batches=3)
    assert not collection.complete and collection.batches == 3
    np.testing.assert_array_equal(collection.counts, [2, 0, 2])
    assert collection.unfilled() == [1]


# --- per-level aggregation over copies -------------------------------------------------------------

def test_level_summary_over_copies_by_hand():
    # 3 levels x 2 copies (level-major: copies 0,1 = level 0; 2,3 = level 1; 4,5 = level 2), one agent.
    column = lambda *values: jnp.asarray(values, jnp.float32)[:, None]
    stats = scores.EpisodeStats(
        completed=jnp.array([2, 1, 1, 0, 0, 0]), successes=jnp.array([[1], [1], [0], [0], [0], [0]]),
        positive_advantage=column(0.2, 0.4, 0.05, 0, 0, 0), absolute_advantage=column(0.6, 0.2, 0.1, 0, 0, 0),
        value=column(0.3, 0.2, 0.4, 0, 0, 0), mean_return=column(0.5, 1.0, 0.1, 0, 0, 0),
        max_return=column(0.8, 1.0, 0.1, -np.inf, -np.inf, -np.inf))
    # V over two steps; level 1's copy 2 is inactive at step 1 (its 100 does not count); level 2 never acts.
    values = jnp.asarray([[1, 5, 2, 4, 9, 9], [3, 7, 100, 4, 9, 9]], jnp.float32)[..., None]
    masks = jnp.asarray([[1, 1, 1, 1, 0, 0], [1, 1, 0, 1, 0, 0]], bool)[..., None]
    summary = jax.device_get(analysis.level_summary(stats, values, masks, copies=2))
    np.testing.assert_array_equal(summary["episodes"], [3, 1, 0])
    np.testing.assert_array_equal(summary["scored_copies"], [2, 1, 0])
    # pooled over the copies' episodes: p = 2/3, 0/1; learnability p(1-p), 0 without an episode
    np.testing.assert_allclose(analysis.success_rates(summary["successes"], summary["episodes"]), [2 / 3, 0, np.nan])
    np.testing.assert_allclose(summary["learnability"], [2 / 9, 0, 0], rtol=1e-6)
    np.testing.assert_allclose(summary["mean_return"], [(0.5 * 2 + 1.0) / 3, 0.1, np.nan], rtol=1e-6)
    # MaxMC with the level's R_max, the highest return over its copies: level 0's is copy 1's 1.0, so
    # (1.0-0.3 + 1.0-0.2)/2 (each copy's own, 0.8 and 1.0, would give 0.65); level 1: copy 3 (-inf) is left out
    np.testing.assert_allclose(summary["maxmc"], [0.75, -0.3, np.nan], rtol=1e-6)
    np.testing.assert_allclose(summary["pvl"], [0.3, 0.05, np.nan], rtol=1e-6)
    np.testing.assert_allclose(summary["l1_value_loss"], [0.4, 0.1, np.nan], rtol=1e-6)
    # population std of V over the level's active steps: {1,3,5,7} and {2,4,4}
    np.testing.assert_allclose(summary["value_std"], [np.sqrt(5), np.sqrt(8 / 9), np.nan], rtol=1e-6)


@pytest.mark.parametrize("env_name,network,trial_return", [
    ("xland", {"network.embed_size": "4", "network.gru_size": "8", "network.head_size": "8"}, True),
    ("minigrid", {"network.lstm_size": "8", "network.head_size": "8"}, False)])
def test_scoring_takes_the_trial_return_on_a_meta_rl_env(monkeypatch, env_name, network, trial_return):
    """XLand's episodes are parts of one trial: the scorer's GAE runs on across them, as training's does
    (train.agent_advantages with trial_return, whose semantics tests/test_xland_train.py checks by hand).
    Traced only (jax.eval_shape): nothing compiles."""
    asked = []
    advantages = train.agent_advantages
    monkeypatch.setattr(train, "agent_advantages", lambda *args, **kwargs: asked.append(
        kwargs.get("trial_return", False)) or advantages(*args, **kwargs))
    config = configuration.resolve(env_name, "dr", "cpu", overrides={"ppo.num_envs": "2", **network})
    trainer = train.trainer_for(config)
    state = jax.eval_shape(trainer.init, train.seed_keys(config))
    params = jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape[1:], s.dtype), state.train_state.params)
    levels = jax.eval_shape(jax.vmap(lambda key: trainer.env.sample_level(key, trainer.env_params)),
                            jax.random.split(jax.random.PRNGKey(0), 2))
    score = analysis._scorer.__wrapped__(trainer, 2, 16)  # a fresh jit, so it is traced here
    assert jax.eval_shape(score, params, jax.random.PRNGKey(0), levels)["pvl"].shape == (2,)
    assert asked == [trial_return]


# --- statistics ----------------------------------------------------------------------------------

def test_pearson_matches_a_direct_computation():
    rng = np.random.default_rng(0)
    x = rng.normal(size=40)
    y = 0.5 * x + rng.normal(size=40)
    x_bad, y_bad = np.append(x, [np.nan, 1.0, -np.inf]), np.append(y, [1.0, np.inf, 2.0])
    result = analysis.pearson(x_bad, y_bad)
    dx, dy = x - x.mean(), y - y.mean()
    r = np.sum(dx * dy) / np.sqrt(np.sum(dx ** 2) * np.sum(dy ** 2))
    t = r * np.sqrt((len(x) - 2) / (1 - r ** 2))
    assert result["n"] == 40
    np.testing.assert_allclose(result["r"], r, rtol=1e-12)
    np.testing.assert_allclose(result["p"], 2 * scipy_stats.t.sf(abs(t), len(x) - 2), rtol=1e-8)
    assert analysis.pearson([1.0, 1.0, 1.0], [1.0, 2.0, 3.0]) == {"r": None, "p": None, "n": 3}
    assert analysis.pearson([1.0, np.nan], [1.0, 2.0]) == {"r": None, "p": None, "n": 1}


# --- the command -------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def collected(tiny_minigrid_runs, tmp_path_factory, run_cli_module):
    """One collection + scoring of the tiny DR run's second seed, with --json and --plot."""
    out = tmp_path_factory.mktemp("analysis") / "seed-1"
    code, stdout, err = run_cli_module("score-analysis", tiny_minigrid_runs["dr"], "--seed", 1, *TINY, "--out", out,
                                       "--json", "--plot")
    assert code == 0, err
    return out, json.loads(stdout), err


@pytest.fixture(scope="module")
def run_cli_module():
    """run_cli for module-scoped fixtures (capsys is function-scoped): stdout captured by redirection."""
    import contextlib
    import io

    from sfl_cli.cli import main

    def run(*args):
        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), pytest.raises(SystemExit) as exit_:
            main([str(a) for a in args])
        return exit_.value.code, out.getvalue(), err.getvalue()

    return run


def test_collection_and_scoring_end_to_end(collected):
    out, summary, err = collected
    assert summary["seed"] == 1 and summary["method"] == "dr" and summary["env"] == "minigrid"
    collection = summary["collection"]
    counts = {row["range"]: row["count"] for row in summary["bins"]}
    assert summary["binned_by"] == "collect_success" and sum(counts.values()) == summary["levels"] > 0
    assert all(count <= 2 for count in counts.values())
    assert collection["unfilled"] == [label for label, count in counts.items() if count < 2]
    assert collection["complete"] == (not collection["unfilled"])
    assert collection["batches"] == 2 or collection["complete"]
    if collection["unfilled"]:
        assert "not filled after" in err and collection["unfilled"][0] in err

    level_set = levelsets.read(out / "levels.parquet", expected_env="minigrid")
    np.testing.assert_array_equal(level_set.column("bin"), analysis.bin_index(level_set.column("collect_success"), 10))
    table = pd.read_parquet(out / "scores.parquet")
    assert len(table) == len(level_set) == summary["levels"]
    np.testing.assert_array_equal(table["level_id"], level_set.column("level_id"))
    # 260 steps > the 250-step limit: every copy completes an episode, so every score is defined
    assert (table["episodes"] >= 2).all() and (table["scored_copies"] == 2).all()
    assert table["success"].between(0, 1).all() and (table["value_std"] >= 0).all()
    np.testing.assert_allclose(table["learnability"], table["success"] * (1 - table["success"]), atol=1e-6)
    assert np.isfinite(table[["maxmc", "pvl", "l1_value_loss", "mean_return"]].to_numpy()).all()

    assert set(summary["scores"]) == set(analysis.SCORE_COLUMNS)
    for name, result in summary["scores"].items():
        for target, column in analysis.TARGETS.items():
            assert result[target] == analysis.pearson(table[name], table[column])
    assert json.loads((out / "summary.json").read_text()) == summary
    for figure in ("scores-vs-success.png", "scores-vs-return.png"):
        assert (out / figure).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and str(out / figure) in summary["files"]


def test_levels_file_is_reused_without_collection(collected, tiny_minigrid_runs, run_cli, tmp_path):
    first_out, first, _ = collected
    code, stdout, err = run_cli("score-analysis", tiny_minigrid_runs["dr"], "--seed", 1, *TINY, "--levels",
                                first_out / "levels.parquet", "--out", tmp_path)
    assert code == 0, err
    assert "score analysis: dr on minigrid, seed 1" in stdout and "maxmc" in stdout and "r vs success" in stdout
    assert not (tmp_path / "levels.parquet").exists() and not list(tmp_path.glob("*.png"))
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["collection"] is None and summary["levels_file"] == str(first_out / "levels.parquet")
    assert summary["bins"] == first["bins"] and summary["scores"] == first["scores"]  # same levels, same keys
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "scores.parquet"),
                                  pd.read_parquet(first_out / "scores.parquet"))


@pytest.mark.parametrize("extra,message", [
    (["--seed", 7], "has seeds 0, 1, not 7"),
    (["--per-bin", 0], "--per-bin must be at least 1"),
    (["--copies", -1], "--copies must be at least 1"),
    (["--levels", levelsets.shipped_path("jaxnav-10k.parquet")], "holds jaxnav levels, but minigrid levels are needed"),
    (["--levels", "missing.parquet"], "missing.parquet: no such file"),
])
def test_bad_input_is_one_line_and_writes_nothing(run_cli, tiny_minigrid_runs, tmp_path, extra, message):
    out = tmp_path / "out"
    code, stdout, err = run_cli("score-analysis", tiny_minigrid_runs["dr"], *extra, "--out", out)
    assert code == 1 and stdout == "" and message in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_levels_of_another_size_are_refused(run_cli, tiny_minigrid_runs, tmp_path):
    # a 5x7 Minigrid level set, written by hand (the run's network sees 13x13 mazes)
    metadata = json.loads(pq.read_schema(levelsets.shipped_path("minigrid_holdout.parquet")).metadata[b"sfl"])
    metadata["env_params"].update(height=5, width=7, n_walls=3)
    wall_map = [[False] * 35]
    table = pa.table({"wall_map": pa.array(wall_map, pa.list_(pa.bool_())), "agent_pos": pa.array([[1, 1]], pa.list_(pa.int32())),
                      "agent_dir": pa.array([0], pa.int32()), "goal_pos": pa.array([[3, 2]], pa.list_(pa.int32())),
                      "level_id": pa.array([0], pa.int64()), "solvable": pa.array([True])})
    pq.write_table(table.replace_schema_metadata({b"sfl": json.dumps(metadata).encode()}), tmp_path / "small.parquet")
    code, _, err = run_cli("score-analysis", tiny_minigrid_runs["dr"], "--levels", tmp_path / "small.parquet")
    assert code == 1 and "levels of another size than the run's" in err, err


def test_missing_run_and_several_runs(run_cli, tiny_minigrid_runs, tmp_path):
    code, _, err = run_cli("score-analysis", tmp_path / "nope")
    assert code == 1 and "is not a directory" in err
    code, _, err = run_cli("score-analysis", tiny_minigrid_runs["dr"], tiny_minigrid_runs["sfl"])
    assert code == 1 and "takes one RUN (got 2)" in err


# --- buffer analysis ----------------------------------------------------------------------------

def _run_with_metrics(tmp_path, source_run, name, columns):
    """A copy of `source_run`'s config with hand-written metrics: `columns` maps a column to its values per
    seed, each a list over updates."""
    run_dir = tmp_path / name
    run_dir.mkdir()
    (run_dir / "config.json").write_text((source_run / "config.json").read_text())
    seeds = len(next(iter(columns.values())))
    updates = len(next(iter(columns.values()))[0])
    rows = [{"update": update, "seed": seed, "env_steps": 32 * (update + 1),
             **{column: values[seed][update] for column, values in columns.items()}}
            for update in range(updates) for seed in range(seeds)]
    runs.write_metrics(run_dir, rows)
    return run_dir


def test_buffers_by_hand(run_cli, tiny_minigrid_runs, tmp_path):
    """Table 7 from the probe alone: DR's probe_* (its fresh levels), SFL's probe_buffer_* (its buffer), each
    quantity averaged over the probed updates per seed, mean ± std (ddof 0) over seeds."""
    nan = float("nan")
    probe = {f"probe_{q}": [[0.1, 0.1, 0.1], [0.3, 0.3, 0.3]] for q in analysis.QUANTITIES}
    probe["probe_success_mean"] = [[0.2, nan, 0.4], [0.5, 0.7, 0.9]]  # an update without a probe is skipped
    old = {f"levels_{q}": [[0.9, 0.9, 0.9], [0.9, 0.9, 0.9]] for q in analysis.QUANTITIES}  # never read
    dr = _run_with_metrics(tmp_path, tiny_minigrid_runs["dr"], "dr", {**probe, **old})
    sfl = _run_with_metrics(tmp_path, tiny_minigrid_runs["sfl"], "sfl", {
        **{f"probe_{q}": [[0.0, 0.0]] for q in analysis.QUANTITIES},
        "probe_buffer_learnability_mean": [[0.2, 0.24]], "probe_buffer_learnability_median": [[0.25, 0.25]],
        "probe_buffer_success_mean": [[0.5, 0.6]], "probe_buffer_success_median": [[0.5, 0.5]],
        "buffer_score_mean": [[0.9, 0.9]]})
    code, stdout, err = run_cli("score-analysis", "--buffers", dr, sfl, "--json", "--plot", "--out", tmp_path / "out")
    assert code == 0, err
    summary = json.loads(stdout)
    rows = {row["method"]: row for row in summary["runs"]}
    assert rows["dr"]["seeds"] == [0, 1] and rows["dr"]["updates"] == 3 and rows["sfl"]["seeds"] == [0]
    assert rows["dr"]["columns"] == {q: f"probe_{q}" for q in analysis.QUANTITIES}
    assert rows["sfl"]["columns"] == {q: f"probe_buffer_{q}" for q in analysis.QUANTITIES}
    success = rows["dr"]["success_mean"]
    np.testing.assert_allclose(success["per_seed"], [0.3, 0.7])
    np.testing.assert_allclose([success["mean"], success["std"]], [0.5, 0.2])  # std over seeds, ddof 0
    np.testing.assert_allclose([rows["dr"]["learnability_median"]["mean"], rows["dr"]["learnability_median"]["std"]],
                               [0.2, 0.1])
    np.testing.assert_allclose([rows["sfl"]["learnability_mean"]["mean"], rows["sfl"]["success_mean"]["mean"]],
                               [0.22, 0.55])
    assert rows["sfl"]["learnability_mean"]["std"] == 0.0
    figure = tmp_path / "out" / "buffer-analysis.png"
    assert summary["files"] == [str(figure)] and figure.read_bytes()[:4] == b"\x89PNG"

    code, stdout, _ = run_cli("score-analysis", "--buffers", dr, sfl)
    assert code == 0 and "0.500 ± 0.200" in stdout and "probe_success_mean" in stdout
    assert "probe_buffer_learnability_mean" in stdout and "sfl, 1 seed(s)" in stdout


def test_buffer_columns_read_the_probe_only():
    probe = [f"probe_{q}" for q in analysis.QUANTITIES]
    buffer = [f"probe_buffer_{q}" for q in analysis.QUANTITIES]
    old = [f"levels_{q}" for q in analysis.QUANTITIES] + ["buffer_score_mean", "buffer_success_mean"]
    pick = lambda columns: list(analysis.buffer_columns({"method": "plr"}, columns).values())
    assert pick(old + probe + buffer) == buffer and pick(old + probe) == probe
    with pytest.raises(SflError, match="no probe columns"):
        analysis.buffer_columns({"method": "plr"}, old + probe[:3])


def test_buffers_on_the_tiny_runs_and_bad_input(run_cli, tiny_minigrid_runs, tmp_path):
    # the tiny runs train with probe.every = 0: nothing to report, said in one line
    code, stdout, err = run_cli("score-analysis", "--buffers", tiny_minigrid_runs["dr"], "--json")
    assert code == 1 and stdout == "" and "no probe columns" in err and len(err.strip().splitlines()) == 1
    code, _, err = run_cli("score-analysis", "--buffers", tiny_minigrid_runs["dr"], "--levels", "x.parquet")
    assert code == 1 and "--levels does not apply to --buffers" in err
    (tmp_path / "config.json").write_text((tiny_minigrid_runs["dr"] / "config.json").read_text())
    code, _, err = run_cli("score-analysis", "--buffers", tmp_path)
    assert code == 1 and "has no metrics.parquet yet" in err


@pytest.mark.parametrize("extra,named", [
    (["--seed", 0], "--seed does not apply"),
    (["--bins", 10], "--bins does not apply"),  # refused when given, even at its default value
    (["--copies", 3, "--steps", 64], "--copies, --steps do not apply"),
    (["--per-bin", 5, "--collect-steps", 9, "--collect-batch", 4, "--max-batches", 2, "--sample-seed", 1],
     "--per-bin, --collect-steps, --collect-batch, --max-batches, --sample-seed do not apply"),
])
def test_buffers_refuse_the_options_of_the_level_analysis(run_cli, tiny_minigrid_runs, tmp_path, extra, named):
    out = tmp_path / "out"
    code, stdout, err = run_cli("score-analysis", "--buffers", tiny_minigrid_runs["dr"], *extra, "--plot", "--out", out)
    assert code == 1 and stdout == "" and len(err.strip().splitlines()) == 1
    assert f"{named} to --buffers" in err and "it takes --out, --json and --plot" in err
    assert not out.exists()
