"""Hand-made Minigrid levels and helpers shared by the Minigrid test modules."""

from pathlib import Path

import jax
import numpy as np


HOLDOUT = Path(__file__).resolve().parents[1] / "levelsets" / "sources" / "minigrid_holdout.txt"
LEFT, RIGHT, FORWARD = 0, 1, 2
DIRS = [(1, 0), (0, 1), (-1, 0), (0, -1)]  # written out here, not imported from the code under test


def pad13(*rows):
    """A 13x13 maze: `rows` at the top-left, walls everywhere else."""
    assert len(rows) <= 13 and all(len(row) <= 13 for row in rows)
    return "\n".join([row.ljust(13, "#") for row in rows] + ["#" * 13] * (13 - len(rows)))


def expected_reward(t, max_steps=250):
    """The reward for bumping the goal after t earlier steps."""
    return 1.0 - 0.9 * (t + 1) / max_steps


def as_np(tree):
    return jax.tree.map(np.asarray, tree)


def take(tree, i):
    return jax.tree.map(lambda x: x[i], tree)



def play(fns, params, level, actions):
    """Reset to `level` and take `actions`; returns the initial (obs, state) and per-step tuples."""
    obs, state = fns["reset"](level, params)
    first = (obs, state)
    steps = []
    for action in actions:
        obs, state, reward, done, info = fns["step"](state, action, params)
        steps.append(as_np((obs, state, reward, done, info)))
    return first, steps


def write_solvable_levels(path, count: int, seed: int, sampled: int):
    """A level-set file of the first `count` solvable of `sampled` random Minigrid levels (default settings)."""
    from sfl_cli import envs, levelsets

    env = envs.make("minigrid")
    levels = jax.vmap(env.sample_level, (0, None))(jax.random.split(jax.random.PRNGKey(seed), sampled), env.default_params)
    solvable = np.flatnonzero(np.asarray(jax.vmap(env.is_solvable, (0, None))(levels, env.default_params)))[:count]
    levelsets.write(path, "minigrid", jax.tree.map(lambda x: np.asarray(x)[solvable], levels))
    return path
