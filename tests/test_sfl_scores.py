"""SFL with a regret score (MaxMC, PVL, L1: the paper's "PVL as SFL's score" cross-over), against answers
worked out by hand, and end to end."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pyarrow.parquet as pq
import pytest

from sfl_cli import config as configuration, levelsets, train
from sfl_cli.curricula import scores
from sfl_cli.curricula.sfl import SFL
from train_support import tiny, tiny_cli_sets

# Six levels, four steps each (time-major below: row = level). Level 2's episode never ends; level 3 plays
# two episodes, steps [0, 1] (lost) and [2, 3] (won); the others one episode of four steps.
DONES = [[0, 0, 0, 1], [0, 0, 0, 1], [0, 0, 0, 0], [0, 1, 0, 1], [0, 0, 0, 1], [0, 0, 0, 1]]
ADVANTAGES = [[1, -1, 1, -1], [2, 2, 2, 2], [9, 9, 9, 9], [3, -3, 1, 0], [-3, -3, -3, -3], [0.5, 4, -2, 1.5]]
VALUES = [[0, 0, 0, 0], [1, 1, 1, 1], [0, 0, 0, 0], [0.5, 0.5, 0, 0], [-2, -2, -2, -2], [0, 0, 0, 0]]
REWARDS = [[0, 0, 0, 1], [0, 0, 0, 1], [0, 0, 0, 0], [0, 0, 0, 1], [0, 0, 0, 0], [0, 0, 0, 0]]
WON = REWARDS


def hand_made_stats():
    as_tba = lambda rows, dtype=jnp.float32: jnp.asarray(rows, dtype).T[..., None]
    return scores.episode_stats(as_tba(VALUES), as_tba(ADVANTAGES), as_tba(REWARDS), jnp.asarray(DONES, bool).T,
                                jnp.ones((4, 6, 1)), as_tba(WON, bool))


@pytest.mark.parametrize("score,levels,values", [
    # PVL, mean over episodes of mean_t max(A, 0): 0.5, 2, -inf (no episode), (1.5 + 0.5)/2 = 1, 0, 1.5
    ("pvl", [1, 5, 3], [2.0, 1.5, 1.0]),
    # L1, of mean_t |A|: 1, 2, -inf, (3 + 0.5)/2 = 1.75, 3, 2 (the tie keeps the lower index)
    ("l1", [4, 1, 5], [3.0, 2.0, 2.0]),
    # MaxMC, R_max = the level's best return in this rollout: 1 - 0, 1 - 1, -inf, ((1 - .5) + (1 - 0))/2, 0 + 2, 0
    ("maxmc", [4, 0, 3], [2.0, 1.0, 0.75]),
    # the same rollout by learnability: p = 1, 1, none, 1/2, 0, 0 -> .25 for level 3, 0 for the rest
    ("learnability", [3, 0, 1], [0.25, 0.0, 0.0]),
])
def test_refresh_keeps_the_top_k_by_the_chosen_score(minigrid, score, levels, values):
    env, params = minigrid
    config = configuration.resolve("minigrid", "sfl", "cpu", overrides={
        "sfl.num_levels": "6", "sfl.buffer_size": "3", "sfl.score_batch": "6", "sfl.score": score})
    curriculum = SFL(env, params, config)
    captured = {}

    def evaluate(candidates, key, regret):
        captured["levels"], captured["regret"] = candidates, regret
        return hand_made_stats()

    state = curriculum.refresh(curriculum.init(jax.random.PRNGKey(0)), jax.random.PRNGKey(1), evaluate)
    assert captured["regret"] is (score != "learnability")  # the values and advantages only where read
    np.testing.assert_allclose(state.scores, values, rtol=1e-6)
    np.testing.assert_array_equal(state.levels.wall_map, np.asarray(captured["levels"].wall_map)[levels])
    np.testing.assert_allclose(state.success_rate, np.array([1, 1, 0, 0.5, 0, 0])[levels])


def test_a_level_without_an_episode_is_kept_last_and_left_out_of_the_diagnostics(minigrid):
    env, params = minigrid
    config = configuration.resolve("minigrid", "sfl", "cpu", overrides={
        "sfl.num_levels": "6", "sfl.buffer_size": "6", "sfl.score_batch": "6", "sfl.score": "pvl"})
    curriculum = SFL(env, params, config)
    state = curriculum.refresh(curriculum.init(jax.random.PRNGKey(0)), jax.random.PRNGKey(1),
                               lambda candidates, key, regret: hand_made_stats())
    np.testing.assert_allclose(state.scores, [2.0, 1.5, 1.0, 0.5, 0.0, -np.inf])
    diagnostics = curriculum.diagnostics(state)
    np.testing.assert_allclose(diagnostics["buffer_score_mean"], 1.0)  # (2 + 1.5 + 1 + .5 + 0) / 5
    np.testing.assert_allclose(diagnostics["buffer_score_median"], 1.0)


def test_config_accepts_the_regret_scores_for_sfl():
    for name in scores.REGRET_SCORES:
        assert configuration.resolve("jaxnav", "sfl", "paper", overrides={"sfl.score": name})["sfl"]["score"] == name


def test_the_regret_refresh_rolls_the_learnability_refresh_episodes():
    """`rollout_stats` plays the very episodes `outcomes` counts (same key), capped at max_episodes alike;
    with 5-step episodes in 24 steps every level completes 4."""
    config = tiny("minigrid", "sfl", **{"env.params.max_steps": 5})
    trainer = train.trainer_for(config)
    params = jax.tree.map(lambda x: x[0], trainer.init(train.seed_keys(config)).train_state.params)
    levels = trainer.curriculum.sample_levels(jax.random.PRNGKey(4), 8)
    key = jax.random.PRNGKey(5)

    @jax.jit
    def both(params):
        return (trainer.outcomes(params, key, levels, 24, 3)[:2], trainer.rollout_stats(params, key, levels, 24, 3),
                trainer.rollout_stats(params, key, levels, 24, 10))

    (successes, completed), capped, uncapped = jax.device_get(both(params))
    np.testing.assert_array_equal(capped.completed, completed)
    np.testing.assert_array_equal(capped.successes, successes)
    np.testing.assert_array_equal(completed, 3)
    np.testing.assert_array_equal(uncapped.completed, 4)
    assert np.all(np.isfinite(scores.max_mc(capped, capped.max_return)))
    pvl = np.asarray(scores.pvl(capped))
    assert np.all(np.isfinite(pvl)) and np.all(pvl >= 0)


# Slow tier: a program of its own (SFL with another score); the default tier checks PVL's refresh by hand
# (test_refresh_keeps_the_top_k_by_the_chosen_score) and trains SFL end to end (tests/test_train.py).
@pytest.mark.slow
def test_cli_trains_sfl_with_pvl(run_cli, tmp_path):
    # 6-step episodes in the 12-step scoring rollouts: every candidate completes one, so every level has a PVL
    code, _, err = run_cli("train", "--env", "minigrid", "--method", "sfl", "--score", "pvl", "--preset", "cpu",
                           *tiny_cli_sets("minigrid", "sfl"), "--set", "env.params.max_steps=6",
                           "--out", tmp_path / "run")
    assert code == 0, err
    assert json.loads((tmp_path / "run" / "config.json").read_text())["sfl"]["score"] == "pvl"
    buffer = levelsets.read(tmp_path / "run" / "buffer-seed-0.parquet", expected_env="minigrid")
    score = np.asarray(buffer.column("score"))
    assert len(score) == 2 and np.all(np.isfinite(score)) and np.all(score >= 0) and np.all(np.diff(score) <= 0)
    rate = np.asarray(buffer.column("success_rate"))
    assert not np.allclose(score, rate * (1 - rate))  # PVL, not the learnability of the same levels
    metrics = pq.read_table(tmp_path / "run" / "metrics.parquet").to_pylist()
    assert np.isfinite(metrics[-1]["buffer_score_mean"]) and metrics[-1]["buffer_score_mean"] >= 0
