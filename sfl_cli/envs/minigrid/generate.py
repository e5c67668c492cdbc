"""Random Minigrid levels, solvability and shortest paths, and ACCEL's mutator (paper Appendix B; JaxUED's maze)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from sfl_cli.envs import grid
from sfl_cli.envs.minigrid.level import DIR_TO_VEC, Level, Params

NO_OP, FLIP_WALL, MOVE_GOAL = 0, 1, 2


def sample_level(key, params: Params) -> Level:
    """`n_walls` cell indices drawn with replacement, then the agent (uniform direction) and the goal
    on distinct free cells: the distribution of JaxUED's `make_level_generator`."""
    cells = params.height * params.width
    key_walls, key_agent, key_dir, key_goal = jax.random.split(key, 4)
    wall_idx = jax.random.randint(key_walls, (params.n_walls,), 0, cells)
    walls = jnp.zeros(cells, jnp.bool_).at[wall_idx].set(True)
    agent_idx = grid.uniform_index(key_agent, ~walls)
    goal_idx = grid.uniform_index(key_goal, ~walls.at[agent_idx].set(True))
    return Level(
        wall_map=walls.reshape(params.height, params.width),
        agent_pos=_xy(agent_idx, params),
        agent_dir=jax.random.randint(key_dir, (), 0, 4, dtype=jnp.int32),
        goal_pos=_xy(goal_idx, params),
    )


def _xy(index, params: Params):
    return jnp.stack([index % params.width, index // params.width]).astype(jnp.int32)


def _goal_mask(level: Level, params: Params):
    return grid.one_hot_cell(params.height, params.width, level.goal_pos[0], level.goal_pos[1])


def is_solvable(level: Level, params: Params):
    """The goal is 4-connected to the agent through free cells (flood fill)."""
    goal = _goal_mask(level, params)
    start = grid.one_hot_cell(params.height, params.width, level.agent_pos[0], level.agent_pos[1])
    return jnp.any(grid.reachable(~level.wall_map | goal, start) & goal)


def shortest_path(level: Level, params: Params):
    """Fewest actions (turns count) that end the episode at the goal; -1 if unsolvable.

    Breadth-first search over (direction, cell) states, one layer per action, all as boolean planes.
    """
    goal = _goal_mask(level, params)
    standable = ~level.wall_map & ~goal
    # facing_goal[d] marks cells from which moving forward in direction d bumps into the goal.
    facing_goal = jnp.stack([grid.shift(goal, -int(dx), -int(dy)) for dx, dy in DIR_TO_VEC])
    start = jnp.zeros((4, params.height, params.width), jnp.bool_)
    start = start.at[level.agent_dir, level.agent_pos[1], level.agent_pos[0]].set(True)

    def unfinished(carry):
        frontier, _, depth, found = carry
        return ~found & jnp.any(frontier)

    def expand(carry):
        frontier, visited, depth, _ = carry
        turned = jnp.roll(frontier, 1, axis=0) | jnp.roll(frontier, -1, axis=0)
        moved = jnp.stack([grid.shift(frontier[d], int(dx), int(dy)) for d, (dx, dy) in enumerate(DIR_TO_VEC)])
        nxt = (turned | (moved & standable)) & ~visited
        return nxt, visited | nxt, depth + 1, jnp.any(nxt & facing_goal)

    found = jnp.any(start & facing_goal)
    _, _, depth, found = jax.lax.while_loop(unfinished, expand, (start, start, jnp.int32(0), found))
    return jnp.where(found, depth + 1, -1).astype(jnp.int32)


def mutate(key, level: Level, params: Params, n_edits) -> Level:
    """`n_edits` edits, each uniformly a no-op, a wall flip (any cell but the agent's and the goal's),
    or a goal move to a free cell (the minimax editor the paper's ACCEL used)."""
    cells = params.height * params.width

    def edit(i, level):
        key_kind, key_cell = jax.random.split(jax.random.fold_in(key, i))
        kind = jax.random.randint(key_kind, (), 0, 3)
        walls = level.wall_map.reshape(-1)
        agent_idx = level.agent_pos[1] * params.width + level.agent_pos[0]
        goal_idx = level.goal_pos[1] * params.width + level.goal_pos[0]
        taken = jnp.zeros(cells, jnp.bool_).at[agent_idx].set(True).at[goal_idx].set(True)
        mask = jnp.where(kind == FLIP_WALL, ~taken, ~taken & ~walls)
        kind = jnp.where(jnp.any(mask), kind, NO_OP)
        cell = grid.uniform_index(key_cell, mask)
        flipped = walls.at[cell].set(~walls[cell])
        walls = jnp.where(kind == FLIP_WALL, flipped, walls)
        goal_pos = jnp.where(kind == MOVE_GOAL, _xy(cell, params), level.goal_pos)
        return level.replace(wall_map=walls.reshape(params.height, params.width), goal_pos=goal_pos)

    return jax.lax.fori_loop(0, n_edits, edit, level)
