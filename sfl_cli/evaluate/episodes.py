"""E independent episodes of a trained policy on each level of a set, a chunk of levels at a time.

Every episode has its own key, `fold_in(fold_in(pass_key, level_id), episode)`, and its outcome
depends on that key and its level only (`rollout.complete_episodes`), so a level's result is the
same whichever chunk, subset or batch size it is evaluated in: pass B of the worst 10% can later be
extended to the worst 50% by evaluating only the new levels, and cached results stay valid.

Meta-RL envs (XLand): the E episodes of a level are ONE trial of E consecutive episodes (the policy's
recurrent state kept, the previous action and reward fed; `rollout.complete_trials`), keyed by
`fold_in(pass_key, level_id)`; a level's success is the mean over the trial's episodes of "the goal was
achieved", and pass B is an independent trial.
"""

from __future__ import annotations

import functools

import jax
import numpy as np

from sfl_cli import rollout
from sfl_cli.agents import policy as policies

ACTORS_PER_CHUNK = 4096  # actors (episode copies × agents) stepped together in one compiled call
EVALUATION_STREAM = 0x5E7  # evaluation keys never coincide with a training seed's stream
PASSES = {"A": 1, "B": 2, "test": 3, "probe": 4}


def pass_key(seed: int, pass_name: str) -> jax.Array:
    """The key of one evaluation pass of training seed `seed`; passes A and B are independent."""
    base = jax.random.fold_in(jax.random.PRNGKey(seed), EVALUATION_STREAM)
    return jax.random.fold_in(base, PASSES[pass_name])


def num_agents_of(env_params) -> int:
    """Agent slots of the env's levels (JaxNav test maps pad them; `active_agents` says how many act)."""
    return int(getattr(env_params, "num_agents", 1))


def chunk_size(count: int, episodes: int, num_agents: int) -> int:
    """Levels per compiled call: at most ACTORS_PER_CHUNK actors (`episodes` copies × agents per level;
    1 × 1 for a meta-RL trial), and chunks of equal size, so the last one is hardly padded; a set smaller
    than one chunk is padded up to the next power of two (a few shapes then serve every small subset)."""
    largest = max(1, ACTORS_PER_CHUNK // (episodes * num_agents))
    if count <= largest:
        return min(largest, 1 << max(count - 1, 0).bit_length())
    return -(-count // -(-count // largest))


@functools.cache
def _chunk_fn(module, env_name: str, env_params, episodes: int, deterministic: bool = False):
    """One jitted function per (network, env, params, episodes, way of acting), shared by every run with that
    network; jit compiles it once per chunk shape."""
    from sfl_cli import envs

    env = envs.make(env_name)
    agents = num_agents_of(env_params)
    acting = policies.make_policy(env, module, agents, deterministic)
    hidden = lambda batch: module.initial_hidden(batch * agents)

    def run(net_params, key, levels, level_ids):
        if env.meta_rl:
            return rollout.level_trials(env, env_params, acting, net_params, key, levels, level_ids, hidden, episodes)
        return rollout.level_episodes(env, env_params, acting, net_params, key, levels, level_ids, hidden, agents,
                                      episodes)

    return jax.jit(run)


def evaluate_levels(module, net_params, env_name: str, env_params, levels, level_ids, key, episodes: int,
                    on_chunk=None, deterministic: bool = False):
    """Success (mean over episodes of the fraction of active agents that arrived) and mean team return
    per level of `levels` with policy `module`(`net_params`) -> (success [N], mean_return [N]), float64
    numpy. `on_chunk(levels_done)` after each compiled call. The policy samples its actions, as in training
    and in every evaluation of the protocol; `deterministic` takes the distribution's mode instead."""
    from sfl_cli import envs

    level_ids = np.asarray(level_ids, np.uint32)
    count = len(level_ids)
    copies = 1 if envs.make(env_name).meta_rl else episodes
    size = chunk_size(count, copies, num_agents_of(env_params))
    run = _chunk_fn(module, env_name, env_params, episodes, deterministic)
    success, returns = np.zeros(count), np.zeros(count)
    for start in range(0, count, size):
        rows = np.minimum(np.arange(start, start + size), count - 1)  # the last chunk padded with its last level
        chunk = jax.tree.map(lambda x, rows=rows: np.asarray(x)[rows], levels)
        arrived, active, chunk_returns = jax.device_get(run(net_params, key, chunk, level_ids[rows]))
        real = min(start + size, count) - start
        success[start:start + real] = rollout.success_rate(arrived, active[:, None]).mean(axis=1)[:real]
        returns[start:start + real] = chunk_returns.astype(np.float64).mean(axis=1)[:real]
        if on_chunk is not None:
            on_chunk(start + real)
    return success, returns
