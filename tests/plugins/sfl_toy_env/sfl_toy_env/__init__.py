"""`toy-line`: a corridor of `length` cells with walls; the agent steps left or right to reach the goal.

A level is the walls, the start and the goal; it is solvable when no wall stands between them. The
observation is a flat vector (the agent's cell, the goal's cell and the walls, one-hot over the cells),
so sfl's `VectorActorCritic` is its network."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pyarrow as pa
from flax import struct

from sfl_cli.envs import base
from sfl_cli.errors import SflError

NUM_ACTIONS = 2  # 0: left, 1: right


@struct.dataclass
class Params:
    length: int = struct.field(pytree_node=False, default=8)
    wall_prob: float = struct.field(pytree_node=False, default=0.3)
    max_steps: int = struct.field(pytree_node=False, default=16)


@struct.dataclass
class Level:
    walls: jax.Array  # bool [length]
    start: jax.Array  # int32 []
    goal: jax.Array  # int32 []


@struct.dataclass
class State:
    level: Level
    pos: jax.Array  # int32 []
    time: jax.Array  # int32 []


class ToyLine(base.Environment):
    name = "toy-line"
    Params = Params
    Level = Level

    # The settings a run starts from (`sfl train --preset paper`) and a smaller `cpu` preset.
    defaults = {
        # PPO: num_steps and updates, and where it differs from sfl's published settings (`sfl_cli.config.PPO`).
        "ppo": dict(num_envs=16, num_steps=32, updates=50, epochs=2, minibatches=2, lr=1e-3, clip_eps=0.2,
                    ent_coef=0.01),
        "network": dict(hidden_size=32, gru_size=32, head_size=32),
        "sfl": dict(num_levels=64, rollout_steps=64, refresh_every=5, buffer_size=8, buffer_fraction=0.5,
                    max_episodes=10, score="learnability", sample_order="uniform", score_batch=64),
        "plr": dict(capacity=64),  # over PLR's published defaults
    }
    presets = {"cpu": {"ppo.updates": 20}}
    alphas = (10, 50, 100)

    @classmethod
    def network(cls, **sizes):
        from sfl_cli.agents.networks import VectorActorCritic

        return VectorActorCritic(num_actions=NUM_ACTIONS, **sizes)

    # --- levels ------------------------------------------------------------------------------------
    def sample_level(self, key, params):
        key_walls, key_start, key_goal = jax.random.split(key, 3)
        start = jax.random.randint(key_start, (), 0, params.length)
        goal = (start + jax.random.randint(key_goal, (), 1, params.length)) % params.length  # never the start
        walls = jax.random.bernoulli(key_walls, params.wall_prob, (params.length,))
        cells = jnp.arange(params.length)
        walls = walls & (cells != start) & (cells != goal)
        return Level(walls=walls, start=start.astype(jnp.int32), goal=goal.astype(jnp.int32))

    def is_solvable(self, level, params):
        cells = jnp.arange(params.length)
        between = (cells > jnp.minimum(level.start, level.goal)) & (cells < jnp.maximum(level.start, level.goal))
        return ~jnp.any(level.walls & between)

    def level_metrics(self, level, params):
        distance = jnp.abs(level.goal - level.start)
        return {"n_walls": jnp.sum(level.walls, dtype=jnp.int32),
                "shortest_path": jnp.where(self.is_solvable(level, params), distance, -1).astype(jnp.int32)}

    # --- episodes ----------------------------------------------------------------------------------
    def _obs(self, state, params):
        one_hot = lambda cell: jax.nn.one_hot(cell, params.length)
        return jnp.concatenate([one_hot(state.pos), one_hot(state.level.goal), state.level.walls.astype(jnp.float32)])

    def reset_to_level(self, key, level, params):
        state = State(level=level, pos=level.start, time=jnp.int32(0))
        return self._obs(state, params), state

    def step(self, key, state, action, params):
        target = jnp.clip(state.pos + jnp.where(action == 1, 1, -1), 0, params.length - 1)
        pos = jnp.where(state.level.walls[target], state.pos, target).astype(jnp.int32)
        state = State(level=state.level, pos=pos, time=state.time + 1)
        success = pos == state.level.goal
        done = success | (state.time >= params.max_steps)
        return self._obs(state, params), state, success.astype(jnp.float32), done, {"success": success}

    def render(self, level_or_state, params):
        level = level_or_state.level if isinstance(level_or_state, State) else level_or_state
        row = jnp.where(level.walls[:, None], jnp.array([60, 60, 60]), jnp.array([240, 240, 240]))
        row = row.at[level.goal].set(jnp.array([40, 180, 40])).at[level.start].set(jnp.array([200, 40, 40]))
        return jnp.repeat(jnp.repeat(row[None], 8, axis=0), 8, axis=1).astype(jnp.uint8)

    def validate_params(self, params):
        if params.length < 2:
            raise SflError(f"length must be at least 2 (a start and a goal), got {params.length}")
        if not 0 <= params.wall_prob < 1:
            raise SflError(f"wall_prob must be in [0, 1), got {params.wall_prob}")
        if params.max_steps < 1:
            raise SflError(f"max_steps must be at least 1, got {params.max_steps}")

    # --- Arrow -------------------------------------------------------------------------------------
    def level_columns(self):
        return ["walls", "start", "goal"]

    def levels_to_columns(self, levels):
        return {"walls": base.list_column(np.asarray(levels.walls, dtype=bool), pa.bool_()),
                "start": pa.array(np.asarray(levels.start, dtype=np.int32)),
                "goal": pa.array(np.asarray(levels.goal, dtype=np.int32))}

    def levels_from_columns(self, table, params):
        return Level(walls=base.read_list_column(table, "walls", params.length, bool),
                     start=base.read_scalar_column(table, "start", np.int32),
                     goal=base.read_scalar_column(table, "goal", np.int32))
