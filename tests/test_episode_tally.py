"""The one episode bookkeeping (`rollout.tally_step` / `tally_episodes`) and the one success rate
(`rollout.success_rate`), on hand-worked trajectories."""

import jax
import jax.numpy as jnp
import numpy as np

from sfl_cli import rollout

# Two envs, six steps, one agent. Env 0: episodes end at steps 1 (return 1 + 0, a success) and 4 (return
# 2 + 0 + 0, a failure); its last step (reward 3) starts an episode that does not end. Env 1: one episode
# of six steps ending at step 5 (return 6 × 0.5, a success).
REWARDS = np.array([[1, 0, 2, 0, 0, 3], [0.5] * 6], np.float32).T  # [T, B]
DONES = np.array([[0, 1, 0, 0, 1, 0], [0, 0, 0, 0, 0, 1]], bool).T
SUCCESS = np.array([[0, 1, 0, 1, 0, 1], [1, 0, 0, 0, 0, 1]], bool).T[..., None]  # [T, B, A]; read where done


def tally(*args, **kwargs):
    return jax.jit(rollout.tally_episodes, static_argnames="max_episodes")(*args, **kwargs)


def test_counts_returns_and_successes_of_completed_episodes():
    totals, counted, returns = tally(REWARDS, DONES, SUCCESS)
    np.testing.assert_array_equal(totals.completed, [2, 1])
    np.testing.assert_array_equal(totals.successes, [[1], [1]])
    np.testing.assert_array_equal(totals.total_return, [3.0, 3.0])
    np.testing.assert_array_equal(totals.max_return, [2.0, 3.0])
    np.testing.assert_array_equal(totals.running, [3.0, 0.0])  # env 0's unfinished episode so far
    np.testing.assert_array_equal(counted, DONES)
    np.testing.assert_array_equal(returns, np.array([[0, 1, 0, 0, 2, 0], [0, 0, 0, 0, 0, 3]], np.float32).T)
    np.testing.assert_array_equal(rollout.success_rate(totals.successes[:, 0], totals.completed), [0.5, 1.0])


def test_only_the_first_episodes_count_under_a_cap():
    totals, counted, returns = tally(REWARDS, DONES, SUCCESS, max_episodes=1)
    np.testing.assert_array_equal(totals.completed, [1, 1])
    np.testing.assert_array_equal(totals.successes, [[1], [1]])
    np.testing.assert_array_equal(totals.total_return, [1.0, 3.0])
    np.testing.assert_array_equal(counted[:, 0], [0, 1, 0, 0, 0, 0])
    np.testing.assert_array_equal(returns[:, 0], [0, 1, 0, 0, 0, 0])
    # The second episode of env 0 still restarted the running return: only the last step is running.
    np.testing.assert_array_equal(totals.running, [3.0, 0.0])


def test_per_agent_returns_successes_and_weighted_step_means():
    """One env, two agents, episodes ending at steps 1 and 3. Agent 1 is inactive (weight 0) at steps 0
    and 3, so its step means are over one step per episode."""
    rewards = np.array([[1, 1, 1, 1], [0, 2, 0, 4]], np.float32).T[:, None]  # [T, 1, A]
    dones = np.array([[0, 1, 0, 1]], bool).T
    success = np.array([[[0, 0], [1, 0], [0, 1], [1, 1]]], bool).transpose(1, 0, 2)
    quantity = np.array([[1, 2, 3, 4], [10, 20, 30, 40]], np.float32).T[:, None]
    weights = np.array([[1, 1, 1, 1], [0, 1, 1, 0]], np.float32).T[:, None]
    totals, _, returns = tally(rewards, dones, success, step_quantities=(quantity,), weights=weights)
    np.testing.assert_array_equal(totals.completed, [2])
    np.testing.assert_array_equal(totals.successes, [[2, 1]])
    np.testing.assert_array_equal(totals.total_return, [[4.0, 6.0]])  # episodes (2, 2) and (2, 4)
    np.testing.assert_array_equal(totals.max_return, [[2.0, 4.0]])
    np.testing.assert_array_equal(returns[:, 0], [[0, 0], [2, 2], [0, 0], [2, 4]])
    # agent 0: (1 + 2) / 2 + (3 + 4) / 2; agent 1: 20 / 1 + 30 / 1
    np.testing.assert_array_equal(totals.step_means[0], [[5.0, 50.0]])
    np.testing.assert_array_equal(rollout.success_rate(totals.successes, totals.completed[:, None]), [[1.0, 0.5]])


def test_no_completed_episode():
    totals, counted, returns = tally(REWARDS, np.zeros_like(DONES), SUCCESS)
    np.testing.assert_array_equal(totals.completed, [0, 0])
    np.testing.assert_array_equal(totals.successes, [[0], [0]])
    np.testing.assert_array_equal(totals.total_return, [0.0, 0.0])
    np.testing.assert_array_equal(totals.max_return, [-np.inf, -np.inf])
    assert not np.any(counted) and not np.any(returns)
    np.testing.assert_array_equal(rollout.success_rate(totals.successes[:, 0], totals.completed), [0.0, 0.0])
    assert np.all(np.isnan(rollout.success_rate(totals.successes[:, 0], totals.completed, jnp.nan)))


def test_one_step_of_a_single_environment():
    """Under vmap a tally has no batch axis (as in `complete_episodes`): done is a scalar, success [A]."""
    start = rollout.tally_start((), (2,))
    after, counted, episode_return = rollout.tally_step(start, jnp.float32(0.25), jnp.bool_(True),
                                                        jnp.array([True, False]), max_episodes=1)
    assert bool(counted) and float(episode_return) == 0.25 and int(after.completed) == 1
    np.testing.assert_array_equal(after.successes, [1, 0])
    again, counted, _ = rollout.tally_step(after, jnp.float32(1.0), jnp.bool_(True), jnp.array([True, True]), 1)
    assert not bool(counted) and int(again.completed) == 1 and float(again.total_return) == 0.25


def test_success_rate_keeps_numpy_counts_in_float64():
    rate = rollout.success_rate(np.array([1, 3, 0]), np.array([3, 0, 5]), np.nan)
    assert rate.dtype == np.float64 and rate[0] == 1 / 3 and np.isnan(rate[1]) and rate[2] == 0
    assert rollout.success_rate(jnp.array([1]), jnp.array([3])).dtype == jnp.float32
