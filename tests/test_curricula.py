"""Score functions and SFL's selection and mixing, against answers worked out by hand."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfl_cli import config as configuration
from sfl_cli.curricula import scores
from sfl_cli.curricula.sfl import SFL, mix, select_top
from sfl_cli.errors import SflError

P = np.array([0.0, 0.1, 0.15, 0.3, 0.5, 0.65, 0.8, 1.0], np.float32)


@pytest.mark.parametrize("name,expected", [
    ("learnability", [0, 0.09, 0.1275, 0.21, 0.25, 0.2275, 0.16, 0]),
    # peak at 0.3: 0.25·(1 − ((p−0.3)/0.3)²) below, 0.25·(1 − ((p−0.3)/0.7)²) above
    ("peak:0.3", [0, 0.25 * (1 - (0.2 / 0.3) ** 2), 0.1875, 0.25, 0.25 * (1 - (0.2 / 0.7) ** 2), 0.1875,
                  0.25 * (1 - (0.5 / 0.7) ** 2), 0]),
    ("uniform", [0, 1, 1, 1, 1, 1, 1, 0]),
    ("linear0", [0, 0.9, 0.85, 0.7, 0.5, 0.35, 0.2, 0]),
    ("linear1", [0, 0.1, 0.15, 0.3, 0.5, 0.65, 0.8, 0]),
])
def test_score_functions(name, expected):
    np.testing.assert_allclose(scores.get(name)(jnp.asarray(P)), expected, atol=1e-6)


@pytest.mark.parametrize("name", ["peak", "peak:0", "peak:1.5", "regret"])
def test_bad_score_names(name):
    with pytest.raises(SflError):
        scores.get(name)


def test_level_scores_count_completed_episodes_and_sum_agents():
    # level 0: 3 of 4 episodes won (p=.75); level 1: none completed; level 2: two agents, p = .5 and 1.
    successes = jnp.array([[3, 0], [0, 0], [2, 4]])
    completed = jnp.array([4, 0, 4])
    values, rate = scores.level_scores(scores.learnability, successes[:, :1], completed)
    np.testing.assert_allclose(values, [0.1875, 0.0, 0.25])
    values, rate = scores.level_scores(scores.learnability, successes, completed)
    np.testing.assert_allclose(values, [0.1875 + 0.0, 0.0, 0.25 + 0.0])  # agent 2 of level 0 has p=0
    np.testing.assert_allclose(rate, [[0.75, 0], [0, 0], [0.5, 1.0]])


def test_select_top_keeps_the_k_best_in_order():
    values = jnp.array([0.1, 0.25, 0.0, 0.21, 0.25, 0.09])
    np.testing.assert_array_equal(select_top(values, 3), [1, 4, 3])


@pytest.fixture(scope="module")
def sfl_curriculum(minigrid):
    env, params = minigrid
    config = configuration.resolve("minigrid", "sfl", "cpu", overrides={
        "sfl.num_levels": "10", "sfl.buffer_size": "3", "sfl.score_batch": "10"})
    return SFL(env, params, config)


@pytest.mark.parametrize("score,expected_rates", [
    ("learnability", [0.5, 0.4, 0.6]),  # p(1-p): .25, .24, .24 (ties keep the lower index)
    ("linear0", [0.1, 0.2, 0.3]),  # 1-p, p in (0, 1)
    ("linear1", [0.9, 0.8, 0.7]),
])
def test_refresh_keeps_the_top_k_of_a_constructed_success_matrix(sfl_curriculum, score, expected_rates):
    rates = np.array([0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9])  # level i has success i/10 over 10 episodes
    curriculum = SFL(sfl_curriculum.env, sfl_curriculum.env_params,
                     {**sfl_curriculum.config, "sfl": {**sfl_curriculum.settings, "score": score}})
    captured = {}

    def evaluate(levels, key, regret):
        captured["levels"], captured["regret"] = levels, regret
        return scores.EpisodeStats(completed=jnp.full(10, 10), successes=jnp.asarray(rates * 10)[:, None])

    state = curriculum.refresh(curriculum.init(jax.random.PRNGKey(0)), jax.random.PRNGKey(1), evaluate)
    assert captured["regret"] is False  # the counts are all a success-rate score asks for
    np.testing.assert_allclose(state.success_rate, expected_rates, atol=1e-6)
    chosen = [int(round(r * 10)) for r in expected_rates]
    np.testing.assert_array_equal(state.levels.wall_map, np.asarray(captured["levels"].wall_map)[chosen])


def test_mix_puts_rho_of_the_batch_on_buffer_levels(minigrid):
    env, params = minigrid
    levels = jax.vmap(env.sample_level, (0, None))(jax.random.split(jax.random.PRNGKey(0), 20), params)
    buffer = jax.tree.map(lambda x: x[:4], levels.replace(agent_dir=jnp.full(20, 7)))  # marked: dir 7
    fresh = jax.tree.map(lambda x: x[4:], levels)
    mixed = mix(jax.random.PRNGKey(1), buffer, fresh, num_from_buffer=6)
    assert np.sum(np.asarray(mixed.agent_dir) == 7) == 6 and len(mixed.agent_dir) == 16
    ordered = mix(jax.random.PRNGKey(1), buffer, fresh, num_from_buffer=6, order=jnp.array([0, 1, 2, 3, 0, 1]))
    np.testing.assert_array_equal(ordered.goal_pos[:6], np.asarray(buffer.goal_pos)[[0, 1, 2, 3, 0, 1]])
    np.testing.assert_array_equal(ordered.goal_pos[6:], np.asarray(fresh.goal_pos)[6:])


def test_levels_for_update_mixes_buffer_and_fresh(sfl_curriculum):
    state = sfl_curriculum.init(jax.random.PRNGKey(0))
    state = state.replace(levels=state.levels.replace(agent_dir=jnp.full(3, 9)))
    levels, _ = sfl_curriculum.levels_for_update(state, jax.random.PRNGKey(2), 32)
    assert np.sum(np.asarray(levels.agent_dir) == 9) == 16  # rho = 0.5 of 32 envs


def _stats(advantages, values, rewards, dones, success, masks=None):
    as_tba = lambda x: jnp.asarray(x, jnp.float32).T[..., None] if np.ndim(x) == 2 else jnp.asarray(x, jnp.float32)
    advantages, values, rewards = as_tba(advantages), as_tba(values), as_tba(rewards)
    masks = jnp.ones_like(values) if masks is None else jnp.asarray(masks, jnp.float32)
    success = (as_tba(success) > 0) if np.ndim(success) == 2 else jnp.asarray(success, bool)
    return scores.episode_stats(values, advantages, rewards, jnp.asarray(dones, bool).T, masks, success)


def test_regret_scores_by_hand():
    # env 0: episodes [0..2] and [3..5]; env 1: one episode [0..3], the trailing [4, 5] is still running;
    # env 2: no completed episode.
    dones = [[0, 0, 1, 0, 0, 1], [0, 0, 0, 1, 0, 0], [0] * 6]
    advantages = [[1, -2, 3, 0.5, -0.5, 1.5], [2, 2, 2, 2, 100, 100], [1] * 6]
    values = [[1, 2, 3, 4, 5, 6], [0, 0, 0, 0, 9, 9], [0] * 6]
    rewards = [[0, 0, 1, 0, 0, 0.5], [0, 0, 0, 0.25, 7, 7], [0] * 6]
    success = [[0, 0, 1, 0, 0, 0], [0, 0, 0, 1, 1, 1], [0] * 6]
    stats = _stats(advantages, values, rewards, dones, success)
    np.testing.assert_array_equal(stats.completed, [2, 1, 0])
    np.testing.assert_array_equal(stats.successes[:, 0], [1, 1, 0])
    # PVL: episode means of max(A, 0): (1+0+3)/3 and (0.5+0+1.5)/3 -> mean 1; env 1: 2.
    np.testing.assert_allclose(scores.pvl(stats), [1.0, 2.0, -np.inf], rtol=1e-6)
    # L1: (1+2+3)/3 = 2 and (0.5+0.5+1.5)/3 -> mean 17/12; env 1: 2.
    np.testing.assert_allclose(scores.l1_value_loss(stats), [17 / 12, 2.0, -np.inf], rtol=1e-6)
    # returns: env 0 episodes 1 and 0.5; env 1: 0.25 (the 14 of the running episode does not count).
    np.testing.assert_allclose(stats.max_return[:2, 0], [1.0, 0.25])
    np.testing.assert_allclose(stats.mean_return[:2, 0], [0.75, 0.25])
    assert stats.max_return[2, 0] == -np.inf
    # MaxMC with R_max = 1 on every level: 1 − mean V over episodes (2 and 5 -> 3.5; env 1: 0).
    np.testing.assert_allclose(scores.max_mc(stats, jnp.ones((3, 1))), [-2.5, 1.0, -np.inf], rtol=1e-6)
    np.testing.assert_allclose(scores.learnability_from_stats(stats), [0.25, 0.0, 0.0])


def test_regret_scores_average_agents_over_their_active_steps():
    # one env, two agents, one episode of 4 steps; agent 1 arrives after step 1 (masked afterwards).
    advantages = jnp.array([[[1.0, 2.0]], [[1.0, 2.0]], [[1.0, 9.0]], [[1.0, 9.0]]])
    masks = jnp.array([[[1, 1]], [[1, 1]], [[1, 0]], [[1, 0]]])
    success = jnp.array([[[0, 1]]] * 4, bool)
    stats = scores.episode_stats(jnp.zeros((4, 1, 2)), advantages, jnp.zeros((4, 1, 2)),
                                 jnp.array([[0], [0], [0], [1]], bool), masks, success)
    np.testing.assert_allclose(scores.pvl(stats), [1.5])
    np.testing.assert_array_equal(stats.successes, [[0, 1]])
