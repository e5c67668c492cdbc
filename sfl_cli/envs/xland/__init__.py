"""XLand-Minigrid (paper §7.4 and Appendix B): xminigrid's `XLand-MiniGrid-R4-13x13` behind the one env interface.

A level is a ruleset (goal, rules, initial objects) in xminigrid's encoding; the dynamics are
xminigrid's own. The four-room layout (door places and colours), the objects' places and the agent's
pose are drawn by xminigrid at every reset from the reset key, so a level fixes the task, not the map.
Observations are xminigrid's symbolic 5x5 view, uint8 [5, 5, 2] (tile, colour); image observations
are off. Success = the goal is achieved. Every ruleset counts as solvable (paper §7.4 and Appendix B).

XLand is a meta-RL env (`meta_rl`): training and evaluation roll one trial of consecutive episodes per
ruleset, with the policy's recurrent state kept and the previous action and reward fed (`sfl_cli.rollout`).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pyarrow as pa
import xminigrid
from xminigrid.core.constants import NUM_ACTIONS
from xminigrid.types import State, StepType, TimeStep

from sfl_cli.agents.networks import XLandActorCritic
from sfl_cli.envs import base
from sfl_cli.envs.xland import generate, render
from sfl_cli.envs.xland.level import (
    GOAL_LEN,
    RULE_LEN,
    Level,
    Params,
    level_to_text,
    validate,
)
from sfl_cli.errors import SflError

__all__ = ["NUM_ACTIONS", "XMINIGRID_ENV", "Level", "Params", "State", "XLand", "level_to_text"]

XMINIGRID_ENV = "XLand-MiniGrid-R4-13x13"
VIEW = 5
RENDER_KEY = 0  # the reset key of the initial grid that `render(level)` shows


@functools.cache
def xminigrid_env():
    """xminigrid's environment and its default params (image observations off, 5x5 view)."""
    env, env_params = xminigrid.make(XMINIGRID_ENV)
    return env, env_params.replace(view_size=VIEW)


def xminigrid_params(params: Params, ruleset: Level | None = None):
    env_params = xminigrid_env()[1].replace(max_steps=params.max_steps)
    return env_params if ruleset is None else env_params.replace(ruleset=ruleset)


class XLand(base.Environment):
    name = "xland"
    num_agents = 1
    meta_rl = True
    num_actions = int(NUM_ACTIONS)  # forward, turn right, turn left, pick up, put down, toggle
    Params = Params
    Level = Level

    # paper §4.1–4.3; paper Appendix C and the paper's table: 298 meta-updates of 8192 envs × 4096 steps, each 128 PPO steps of
    # 1 epoch × 16 minibatches on 32 steps; network [16, 256] dense, 1024 hidden. SFL: L = 10 episode limits
    # (10 × 507), refreshed every meta-update, every env trained on the buffer (ρ = 1). PLR: the paper's
    # table (no other published setting), rank prioritisation.
    defaults = {
        "ppo": dict(num_envs=8192, num_steps=4096, chunk_steps=32, updates=298, epochs=1, minibatches=16, lr=1e-3,
                    adam_eps=1e-8, clip_eps=0.2, ent_coef=0.01),  # the rest: `sfl_cli.config.PPO`
        "network": dict(embed_size=16, gru_size=1024, head_size=256),
        "sfl": dict(num_levels=40000, rollout_steps=5070, refresh_every=1, buffer_size=8192, buffer_fraction=1.0,
                    max_episodes=10, score="learnability", sample_order="uniform", score_batch=8000),
        "plr": dict(capacity=40000, replay_prob=0.95, prioritization="rank", temperature=1.0),
    }
    presets = {
        "paper-table": {"sfl.refresh_every": 4},  # PPO and PLR: as published
        # Meta-rollouts of 512 steps (one episode limit, so PLR scores every ruleset) in 16 chunks of 32; SFL
        # scores 256 rulesets over two episode limits every 2 meta-updates. The probe: 64 levels.
        "cpu": {"ppo.num_envs": 64, "ppo.num_steps": 512, "ppo.chunk_steps": 32, "ppo.updates": 30,
                "ppo.minibatches": 4, "network.gru_size": 64, "network.head_size": 64, "sfl.num_levels": 256,
                "sfl.rollout_steps": 1014, "sfl.refresh_every": 2, "sfl.buffer_size": 64, "sfl.score_batch": 256,
                "plr.capacity": 256, "probe.levels": 64, "probe.every": 10},
    }
    # paper §2.2 and JaxUED; paper §7.4 and Appendix B: ACCEL has no ruleset editor, Perfect Regret no solvability check; the paper trains these.
    curricula = ("dr", "plr", "sfl")
    alphas = (1, 2, 5, 10, 20, 30, 40, 50, 60, 70, 80, 90, 95, 100)
    shipped_levels = ("xland-10k.parquet",)

    @classmethod
    def network(cls, **sizes):
        return XLandActorCritic(view=VIEW, **sizes)

    @classmethod
    def why_not(cls, method):
        return {"accel": "rulesets have no editor", "robust-accel": "rulesets have no editor",
                "perfect-regret": "XLand has no solvability check"}.get(method, "the paper trains dr, plr and sfl")

    def __init__(self, **params):
        super().__init__(**params)
        xminigrid_env()  # import xminigrid's env module now: it makes jnp constants, which must not happen under a trace

    # Stateless: two instances with the same params are interchangeable, so compiled functions cached
    # per env (e.g. generate's sampler) are shared between them.
    def __eq__(self, other):
        return type(other) is type(self) and other.default_params == self.default_params

    def __hash__(self):
        return hash((type(self), self.default_params))

    def sample_level(self, key, params):
        return generate.sample_level(key, params)

    def is_solvable(self, level, params):
        return jnp.bool_(True)

    def level_metrics(self, level, params):
        return generate.metrics(level, params)

    def mutate(self, key, level, params, n_edits):
        raise SflError("ACCEL is not applicable to XLand: rulesets have no editor; use dr, plr or sfl")

    def reset_to_level(self, key, level, params):
        timestep = xminigrid_env()[0].reset(xminigrid_params(params, level), key)
        return timestep.observation, timestep.state

    def step(self, key, state, action, params):
        del key  # xminigrid's steps are deterministic
        env, _ = xminigrid_env()
        current = TimeStep(state=state, step_type=StepType.MID, reward=jnp.float32(0.0),
                           discount=jnp.float32(1.0), observation=None)
        timestep = env.step(xminigrid_params(params), current, action)
        success = timestep.discount == 0.0  # terminated: the goal was achieved
        done = timestep.step_type == StepType.LAST
        info = {"success": success, "timeout": done & ~success}
        return timestep.observation, timestep.state, timestep.reward.astype(jnp.float32), done, info

    def render(self, level_or_state, params):
        """The grid of a state, or of a level's reset with key RENDER_KEY; uint8 [13·16, 13·16, 3]."""
        state = level_or_state
        if isinstance(level_or_state, Level):
            _, state = self.reset_to_level(jax.random.PRNGKey(RENDER_KEY), level_or_state, params)
        return render.render_grid(state.grid, state.agent.position, state.agent.direction)

    def level_text(self, level, params) -> str:
        """The ruleset in words (goal, rules, objects); `level` is one unbatched ruleset."""
        return level_to_text(level)

    def validate_params(self, params):
        validate(params)

    # --- Arrow: flat uint8 lists, row-major, zero-padded to the recipe's shapes -------------------
    def level_columns(self):
        return ["goal", "rules", "init_tiles"]

    def levels_to_columns(self, levels):
        return {
            "goal": base.list_column(np.asarray(levels.goal, dtype=np.uint8), pa.uint8()),
            "rules": base.list_column(np.asarray(levels.rules, dtype=np.uint8), pa.uint8()),
            "init_tiles": base.list_column(np.asarray(levels.init_tiles, dtype=np.uint8), pa.uint8()),
        }

    def levels_from_columns(self, table, params):
        rules = base.read_list_column(table, "rules", params.max_rules * RULE_LEN, np.uint8)
        tiles = base.read_list_column(table, "init_tiles", params.max_init_tiles * 2, np.uint8)
        return Level(
            goal=base.read_list_column(table, "goal", GOAL_LEN, np.uint8),
            rules=rules.reshape(-1, params.max_rules, RULE_LEN),
            init_tiles=tiles.reshape(-1, params.max_init_tiles, 2),
        )
