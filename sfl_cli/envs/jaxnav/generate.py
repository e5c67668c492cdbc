"""Random JaxNav levels, solvability, shortest paths and ACCEL's mutator (paper §3 and Appendix A)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from sfl_cli.envs import grid
from sfl_cli.envs.jaxnav import dynamics
from sfl_cli.envs.jaxnav.level import Level, Params, active_mask, max_walls

NO_OP, ADD_WALL, MOVE_GOAL = 0, 1, 2


def _cell_centre(index, width: int):
    return jnp.stack([index % width, index // width], axis=-1).astype(jnp.float32) + 0.5


def _cell_index(pos, width: int):
    cell = jnp.floor(pos).astype(jnp.int32)
    return cell[..., 1] * width + cell[..., 0]


def _pick(u, mask):
    """The index of the floor(u·count)-th True of `mask` (1-D), a uniform choice for u ~ U[0, 1); 0 if
    the mask is empty. Taking the uniforms from one draw per level keeps compilation cheap (every
    random call compiles its own hash)."""
    count = jnp.sum(mask, dtype=jnp.int32)
    k = jnp.minimum(jnp.floor(u * count).astype(jnp.int32), jnp.maximum(count - 1, 0))
    return jnp.argmax(jnp.cumsum(mask, dtype=jnp.int32) > k).astype(jnp.int32)


def _first_in_order(u, n):
    """bool mask of the `n` smallest of `u` (ties to the lower index): exactly argsort(argsort(u)) < n,
    the first n of the random permutation that `u` defines, with one sort instead of two."""
    threshold = jnp.sort(u)[n]
    below, tie = u < threshold, u == threshold
    return below | (tie & (jnp.cumsum(tie, dtype=jnp.int32) <= n - jnp.sum(below, dtype=jnp.int32)))


def sample_level(key, params: Params, solvable: bool = False) -> Level:
    """Uniformly {0..max_walls-1} obstacle cells on a random permutation of the interior; then, agent
    by agent, a start on a free cell no other start uses and a goal on a free cell other than its start
    and the other goals; headings uniform in [-π, π).

    With `solvable`, each goal is drawn from its start's 4-connected free component, and a start only
    from cells whose component still has a goal cell left, so no rejection loop is needed. If the walls
    leave no such cell at all (vanishingly rare), the level comes out unsolvable; `is_solvable` tells.
    """
    height, width, n = params.height, params.width, params.num_agents
    cells, n_interior = height * width, (height - 2) * (width - 2)
    u = jax.random.uniform(key, (1 + n_interior + 3 * n,))
    u_count, u_order, u_agents = u[0], u[1 : 1 + n_interior], u[1 + n_interior :].reshape(n, 3)
    n_walls = jnp.floor(u_count * max(max_walls(params), 1)).astype(jnp.int32)
    interior_walls = _first_in_order(u_order, n_walls)
    occupancy = jnp.ones((height, width), jnp.bool_).at[1:-1, 1:-1].set(interior_walls.reshape(height - 2, width - 2))
    free = ~occupancy.reshape(-1)
    if solvable:  # same[c, c'] = c' is in the free component of c
        seeds = jnp.eye(cells, dtype=jnp.bool_).reshape(cells, height, width)
        same = jax.vmap(grid.reachable, in_axes=(None, 0))(~occupancy, seeds).reshape(cells, cells)
        goals_in_component = lambda goal_free: same.astype(jnp.int32) @ goal_free.astype(jnp.int32)
        component = lambda cell: same[cell]
    else:  # one component, the free cells: O(cells) where the matrix product is O(cells²)
        goals_in_component = lambda goal_free: free * jnp.sum(goal_free, dtype=jnp.int32)
        component = lambda cell: free

    def place(carry, u):
        starts, goals = carry
        goal_free = free & ~goals
        left = goals_in_component(goal_free) - goal_free  # goal cells left there, the cell itself excluded
        start = _pick(u[0], free & ~starts & (left > 0))
        goal = _pick(u[1], component(start) & goal_free & (jnp.arange(cells) != start))
        return (starts.at[start].set(True), goals.at[goal].set(True)), (start, goal)

    empty = jnp.zeros(cells, jnp.bool_)
    _, (starts, goals) = jax.lax.scan(place, (empty, empty), u_agents)
    return Level(
        occupancy=occupancy,
        map_height=jnp.int32(height),
        map_width=jnp.int32(width),
        num_agents=jnp.int32(n),
        start_pos=_cell_centre(starts, width),
        start_theta=(u_agents[:, 2] * 2 * jnp.pi - jnp.pi).astype(jnp.float32),
        goal_pos=_cell_centre(goals, width),
    )


def _cell_masks(pos, height: int, width: int):
    """bool [A, H, W], the cell under each position."""
    return jax.vmap(lambda p: grid.one_hot_cell(height, width, *jnp.floor(p).astype(jnp.int32)))(pos)


def is_solvable(level: Level, params: Params):
    """Every active agent's goal cell is in its start cell's 4-connected free component."""
    height, width = params.height, params.width
    starts = _cell_masks(level.start_pos, height, width)
    goals = _cell_masks(level.goal_pos, height, width)
    region = jax.vmap(grid.reachable, in_axes=(None, 0))(~level.occupancy, starts)
    return jnp.all(jnp.any(region & goals, axis=(1, 2)) | ~active_mask(level, params))


def _path_length(free, start, goal):
    """Fewest 4-connected moves from the start cell to the goal cell; -1 if there is no path."""

    def unfinished(carry):
        frontier, _, _, found = carry
        return ~found & jnp.any(frontier)

    def expand(carry):
        frontier, visited, depth, _ = carry
        nxt = grid.dilate4(frontier) & free & ~visited
        return nxt, visited | nxt, depth + 1, jnp.any(nxt & goal)

    start = start & free
    carry = (start, start, jnp.int32(0), jnp.any(start & goal))
    _, _, depth, found = jax.lax.while_loop(unfinished, expand, carry)
    return jnp.where(found, depth, -1)


def shortest_path(level: Level, params: Params):
    """Mean over the active agents of the BFS cell path length start -> goal (float32); -1 if any
    active agent's goal is unreachable."""
    height, width = params.height, params.width
    lengths = jax.vmap(_path_length, in_axes=(None, 0, 0))(
        ~level.occupancy, _cell_masks(level.start_pos, height, width), _cell_masks(level.goal_pos, height, width)
    )
    active = active_mask(level, params)
    mean = jnp.sum(jnp.where(active, lengths, 0)) / jnp.maximum(jnp.sum(active), 1)
    return jnp.where(jnp.any(active & (lengths < 0)), -1.0, mean).astype(jnp.float32)


def n_walls(level: Level, params: Params):
    """Occupied cells inside the real map's border."""
    y = jnp.arange(params.height)[:, None]
    x = jnp.arange(params.width)[None, :]
    inner = (y >= 1) & (y < level.map_height - 1) & (x >= 1) & (x < level.map_width - 1)
    return jnp.sum(level.occupancy & inner, dtype=jnp.int32)


def _under_robots(level: Level, params: Params):
    """bool [H*W]: cells that an active robot's square overlaps at its start pose."""
    height, width = params.height, params.width
    centres = _cell_centre(jnp.arange(height * width), width)
    overlap = jax.vmap(
        jax.vmap(dynamics.squares_overlap, in_axes=(None, None, None, 0, None, None)),
        in_axes=(0, 0, None, None, None, None),
    )(level.start_pos, level.start_theta, params.robot_side / 2, centres, 0.0, 0.5)
    return jnp.any(overlap & active_mask(level, params)[:, None], axis=0)


def mutate(key, level: Level, params: Params, n_edits) -> Level:
    """`n_edits` edits, each uniformly a no-op, a wall on an interior free cell that no robot stands
    on and no goal is in, or a random active agent's goal moved to the centre of a free interior cell
    that is not its start cell nor another goal's cell. An edit with no valid cell is a no-op."""
    height, width, n = params.height, params.width, params.num_agents
    y = jnp.arange(height)[:, None]
    x = jnp.arange(width)[None, :]
    interior = ((y >= 1) & (y < level.map_height - 1) & (x >= 1) & (x < level.map_width - 1)).reshape(-1)
    under_robots = _under_robots(level, params)
    start_cells = _cell_index(level.start_pos, width)
    active = active_mask(level, params)

    def edit(i, level):
        u = jax.random.uniform(jax.random.fold_in(key, i), (3,))
        kind = jnp.minimum(jnp.floor(u[0] * 3).astype(jnp.int32), 2)
        agent = _pick(u[1], active)
        free = interior & ~level.occupancy.reshape(-1)
        goal_cells = _cell_index(level.goal_pos, width)
        goal_taken = jnp.zeros(height * width, jnp.bool_).at[goal_cells].max(active)
        wall_ok = free & ~under_robots & ~goal_taken
        other_goals = jnp.zeros(height * width, jnp.bool_).at[goal_cells].max(active & (jnp.arange(n) != agent))
        goal_ok = free & ~other_goals & (jnp.arange(height * width) != start_cells[agent])
        mask = jnp.where(kind == ADD_WALL, wall_ok, goal_ok)
        kind = jnp.where(jnp.any(mask), kind, NO_OP)
        cell = _pick(u[2], mask)
        occupancy = level.occupancy.reshape(-1)
        occupancy = jnp.where(kind == ADD_WALL, occupancy.at[cell].set(True), occupancy).reshape(height, width)
        moved = level.goal_pos.at[agent].set(_cell_centre(cell, width))
        goal_pos = jnp.where(kind == MOVE_GOAL, moved, level.goal_pos)
        return level.replace(occupancy=occupancy, goal_pos=goal_pos)

    return jax.lax.fori_loop(0, n_edits, edit, level)
