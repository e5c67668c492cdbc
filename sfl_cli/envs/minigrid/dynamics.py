"""Episode dynamics of the Minigrid maze, with exactly the semantics of JaxUED's `Maze` (paper Appendix B; JaxUED's maze).

The state keeps the level as a grid of cell codes padded with VIEW-1 cells of wall, so a move is one
lookup (off the map reads as wall, as in JaxUED, where the agent is clamped to the map) and the
egocentric view is one 25-cell gather with precomputed offsets per direction.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from sfl_cli.envs.minigrid.level import DIR_TO_VEC, Level, Params

VIEW = 5  # the agent sees VIEW cells ahead (its own row included) and VIEW // 2 to each side
PAD = VIEW - 1
EMPTY_CODE, WALL_CODE, GOAL_CODE = 0, 1, 2
# MiniGrid's encoding (object index, colour index, state) of each cell code:
# empty (1, 0, 0), wall (2, grey 5, 0), goal (8, green 1, 0).
ENCODING = np.array([[1, 0, 0], [2, 5, 0], [8, 1, 0]], dtype=np.uint8)
LEFT, RIGHT, FORWARD = 0, 1, 2
NUM_ACTIONS = 7  # left, right, forward, pickup, drop, toggle, done: only the first three act


def _view_offsets() -> np.ndarray:
    """[4, VIEW, VIEW, 2] (dx, dy): image[i, j] shows cell pos + (i - VIEW//2)·right + (VIEW-1-j)·forward."""
    offsets = np.zeros((4, VIEW, VIEW, 2), dtype=np.int32)
    for direction in range(4):
        forward, right = DIR_TO_VEC[direction], DIR_TO_VEC[(direction + 1) % 4]
        for i in range(VIEW):
            for j in range(VIEW):
                offsets[direction, i, j] = (i - VIEW // 2) * right + (VIEW - 1 - j) * forward
    return offsets


VIEW_OFFSETS = _view_offsets()


@struct.dataclass
class State:
    grid: jax.Array  # uint8 [H + 2·PAD, W + 2·PAD] cell codes, walls all round
    goal_pos: jax.Array  # int32 [2]
    agent_pos: jax.Array  # int32 [2]
    agent_dir: jax.Array  # int32 []
    time: jax.Array  # int32 [], steps taken
    done: jax.Array  # bool []

    @property
    def wall_map(self) -> jax.Array:
        return self.grid[PAD:-PAD, PAD:-PAD] == WALL_CODE


@struct.dataclass
class Observation:
    image: jax.Array  # uint8 [VIEW, VIEW, 3]
    agent_dir: jax.Array  # int32 []


def reset_to_level(key, level: Level, params: Params):
    del key  # deterministic given the level
    codes = jnp.where(level.wall_map, WALL_CODE, EMPTY_CODE).astype(jnp.uint8)
    codes = codes.at[level.goal_pos[1], level.goal_pos[0]].set(GOAL_CODE)  # the goal wins, as in JaxUED
    state = State(
        grid=jnp.pad(codes, PAD, constant_values=WALL_CODE),
        goal_pos=level.goal_pos,
        agent_pos=level.agent_pos,
        agent_dir=level.agent_dir,
        time=jnp.zeros((), jnp.int32),
        done=jnp.zeros((), jnp.bool_),
    )
    return observe(state, params), state


def observe(state: State, params: Params) -> Observation:
    cells = state.agent_pos + PAD + jnp.asarray(VIEW_OFFSETS)[state.agent_dir]  # [VIEW, VIEW, (x, y)]
    codes = state.grid[cells[..., 1], cells[..., 0]]
    return Observation(image=jnp.asarray(ENCODING)[codes], agent_dir=state.agent_dir)


def step(key, state: State, action, params: Params):
    del key  # deterministic dynamics
    moves = action == FORWARD
    target = state.agent_pos + moves * jnp.asarray(DIR_TO_VEC)[state.agent_dir]
    code = state.grid[target[1] + PAD, target[0] + PAD]
    into_goal = code == GOAL_CODE  # the goal is never entered: bumping it ends the episode
    agent_pos = jnp.where(code == EMPTY_CODE, target, state.agent_pos)
    agent_dir = (state.agent_dir + (action == RIGHT) - (action == LEFT)) % 4
    reward = jnp.where(into_goal, 1.0 - 0.9 * ((state.time + 1) / params.max_steps), 0.0).astype(jnp.float32)
    time = state.time + 1
    timeout = time >= params.max_steps
    done = into_goal | timeout
    state = state.replace(agent_pos=agent_pos, agent_dir=agent_dir.astype(jnp.int32), time=time, done=done)
    info = {"success": into_goal, "timeout": timeout & ~into_goal}
    return observe(state, params), state, reward, done, info
