"""The Minigrid maze of the paper's Minigrid experiments (JaxUED's `Maze` semantics, paper Appendix B, JaxUED's maze)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pyarrow as pa

from sfl_cli.agents.networks import MinigridActorCritic
from sfl_cli.envs import base
from sfl_cli.envs.minigrid import dynamics, generate, render
from sfl_cli.envs.minigrid.dynamics import NUM_ACTIONS, Observation, State
from sfl_cli.envs.minigrid.level import Level, Params, level_from_text, level_to_text, make_level, parse_named_levels
from sfl_cli.errors import SflError

__all__ = [
    "MinigridMaze", "Level", "Params", "State", "Observation", "NUM_ACTIONS",
    "level_from_text", "level_to_text", "make_level", "parse_named_levels",
]


class MinigridMaze(base.Environment):
    name = "minigrid"
    num_agents = 1
    num_actions = NUM_ACTIONS
    Params = Params
    Level = Level

    # paper §4.1–4.3; paper Appendix C: the published settings (JaxUED's maze PLR network; SFL's `score_batch` levels are rolled
    # out at once during collection).
    defaults = {
        "ppo": dict(num_steps=256, updates=4500),  # over the published PPO settings (`sfl_cli.config.PPO`)
        "network": dict(conv_features=16, dir_features=5, lstm_size=256, head_size=32),
        "sfl": dict(num_levels=25000, rollout_steps=2000, refresh_every=100, buffer_size=1000, buffer_fraction=0.5,
                    max_episodes=10, score="learnability", sample_order="uniform", score_batch=5000),
    }
    presets = {
        # Where the paper's table ("Learning Hyperparameters"; tests/test_presets.py transcribes it) differs from
        # the published code. A blank cell of the table repeats the cell to its left: Minigrid's PPO is JaxNav's
        # (lr 2.4e-4); the table lists ACCEL's level buffer apart from PLR's (Minigrid: as its PLR).
        "paper-table": {"ppo.lr": 2.4e-4, "plr.capacity": 8000, "plr.prioritization": "rank", "plr.temperature": 1.0},
        # Not the paper's setting: small enough to run on a 2-core CPU in minutes, on easier levels (25 walls).
        # SFL's rollouts stay several episode limits long: from one episode per level p is 0 or 1 and every
        # learnability is 0. The probe: 64 levels (the published 256 would cost several times the training steps).
        "cpu": {"env.params.n_walls": 25, "ppo.num_envs": 32, "ppo.num_steps": 128, "ppo.updates": 60,
                "network.lstm_size": 64, "sfl.num_levels": 256, "sfl.rollout_steps": 1000, "sfl.refresh_every": 10,
                "sfl.buffer_size": 64, "sfl.score_batch": 256, "plr.capacity": 256, "eval.every": 10,
                "probe.levels": 64, "probe.every": 20},
        # PLR scores a level only from completed episodes (paper §2.2 and JaxUED): like the published num_steps, the cpu
        # rollouts of the PLR methods cover a whole episode limit, so every new level gets a score.
        "cpu:plr": {"ppo.num_steps": 256},
        # The paper's regime at laptop scale (docs/train.md#laptop): the paper's levels (60 walls), the published
        # rollouts (256 steps, beyond the 250-step episode limit), 1/8 of the published envs and every count of
        # levels scaled by the same 1/8, so that SFL's scoring-to-training env steps per update (3125 levels x
        # 2000 steps / 100 updates over 32 x 256: 7.6) and its buffer's share of the scored levels (4 %) are the
        # published ones. A smaller LSTM and a larger step size (lr 1e-3, clip 0.2): learning per CPU second.
        "laptop": {"ppo.num_envs": 32, "ppo.lr": 1e-3, "ppo.clip_eps": 0.2, "network.lstm_size": 64, "sfl.num_levels": 3125, "sfl.buffer_size": 125,
                   "sfl.score_batch": 3125, "plr.capacity": 500, "eval.every": 50, "probe.levels": 32,
                   "probe.every": 50},
    }
    test_sets = {"holdout": ("minigrid_holdout.parquet", None, None)}
    default_test_set = "holdout"
    alphas = (0.01, 0.1, 1, 2, 5, 10, 20, 50, 100)
    # The paper's 60 walls (the default) and the cpu preset's 25 (docs/levelsets.md).
    shipped_levels = ("minigrid-10k.parquet", "minigrid-25walls-10k.parquet")
    level_params = {"height": "height {}", "width": "width {}", "n_walls": "n_walls {}"}

    @classmethod
    def network(cls, **sizes):
        return MinigridActorCritic(view=dynamics.VIEW, num_actions=NUM_ACTIONS, **sizes)

    def sample_level(self, key, params):
        return generate.sample_level(key, params)

    def is_solvable(self, level, params):
        return generate.is_solvable(level, params)

    def level_metrics(self, level, params):
        return {
            "n_walls": jnp.sum(level.wall_map, dtype=jnp.int32),
            "shortest_path": generate.shortest_path(level, params),
        }

    def mutate(self, key, level, params, n_edits):
        return generate.mutate(key, level, params, n_edits)

    def reset_to_level(self, key, level, params):
        return dynamics.reset_to_level(key, level, params)

    def step(self, key, state, action, params):
        return dynamics.step(key, state, action, params)

    def render(self, level_or_state, params):
        return render.render(level_or_state, params)

    def validate_params(self, params):
        if params.height < 1 or params.width < 1:
            raise SflError("height and width must be at least 1")
        if not 0 <= params.n_walls <= params.height * params.width:
            raise SflError(f"n_walls must be in [0, {params.height * params.width}], got {params.n_walls}")
        if params.max_steps < 1:
            raise SflError(f"max_steps must be at least 1, got {params.max_steps}")

    # --- Arrow -----------------------------------------------------------------------------------
    def level_columns(self):
        return ["wall_map", "agent_pos", "agent_dir", "goal_pos"]

    def levels_to_columns(self, levels):
        return {
            "wall_map": base.list_column(np.asarray(levels.wall_map, dtype=bool), pa.bool_()),
            "agent_pos": base.list_column(np.asarray(levels.agent_pos, dtype=np.int32), pa.int32()),
            "agent_dir": pa.array(np.asarray(levels.agent_dir, dtype=np.int32)),
            "goal_pos": base.list_column(np.asarray(levels.goal_pos, dtype=np.int32), pa.int32()),
        }

    def levels_from_columns(self, table, params):
        cells = params.height * params.width
        wall_map = base.read_list_column(table, "wall_map", cells, bool)
        return Level(
            wall_map=wall_map.reshape(-1, params.height, params.width),
            agent_pos=base.read_list_column(table, "agent_pos", 2, np.int32),
            agent_dir=base.read_scalar_column(table, "agent_dir", np.int32),
            goal_pos=base.read_list_column(table, "goal_pos", 2, np.int32),
        )
