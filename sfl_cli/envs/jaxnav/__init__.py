"""JaxNav: LiDAR robot navigation on grid maps, single- and multi-agent (paper §3 and Appendix A).

Both envs share one code path with a leading agent axis A: observations float32 [A, 205], actions
float32 [A, 2] target (v, w), reward float32 [A], `done` one bool for the episode, and info["success"],
info["collision"], info["timeout"] bool [A]. The single-agent env `jaxnav` is the case A = 1.
"""

from __future__ import annotations

import numpy as np

from sfl_cli.agents.networks import JaxNavActorCritic
from sfl_cli.envs import base
from sfl_cli.envs.jaxnav import dynamics, generate, level, render
from sfl_cli.envs.jaxnav.dynamics import State, obs_size
from sfl_cli.envs.jaxnav.level import (
    Level, MultiParams, Params, TestMap, make_level, max_walls, read_test_maps, test_map_levels, test_map_params,
)
from sfl_cli.errors import SflError

__all__ = [
    "JaxNav", "JaxNavMulti", "Level", "Params", "MultiParams", "State", "TestMap", "make_level",
    "read_test_maps", "test_map_levels", "test_map_params", "obs_size",
]


class JaxNav(base.Environment):
    """`jaxnav`: one robot."""

    name = "jaxnav"
    num_agents = 1
    agent_axis = True
    Params = Params
    Level = Level

    # paper §4.1–4.3; paper Appendix C: the published settings (the SFL repository's JaxNav network).
    defaults = {
        "ppo": dict(num_steps=512, updates=2250),  # over the published PPO settings (`sfl_cli.config.PPO`)
        "network": dict(hidden_size=512, gru_size=512, head_size=512),
        "sfl": dict(num_levels=5000, rollout_steps=1000, refresh_every=50, buffer_size=100, buffer_fraction=0.5,
                    max_episodes=10, score="learnability", sample_order="uniform", score_batch=5000),
    }
    presets = {
        # Where the paper's table (tests/test_presets.py transcribes it) differs from the published code; it
        # lists ACCEL's level buffer apart from PLR's: 8000 levels, rank, β 1.0.
        "paper-table": {"ppo.lr": 2.4e-4, "sfl.rollout_steps": 2000, "sfl.buffer_fraction": 1.0,
                        "plr.capacity": 1000, "plr.topk_k": 32, "accel.num_edits": 5},
        "paper-table:accel": {"plr.capacity": 8000, "plr.prioritization": "rank", "plr.temperature": 1.0},
        # Not the paper's setting: a 2-core CPU in minutes, fill 0.3 (the paper's easy-level analysis), a larger
        # step size (lr 1e-3, clip 0.2) so that learning shows within the run. SFL's rollouts stay several
        # episode limits long (2000 steps for a 500-step limit, as the paper's table): from one episode per level
        # p is 0 or 1 and every learnability is 0. The probe: 64 levels.
        "cpu": {"env.params.fill": 0.3, "ppo.num_envs": 32, "ppo.num_steps": 256, "ppo.updates": 400,
                "ppo.lr": 1e-3, "ppo.clip_eps": 0.2, "network.hidden_size": 64, "network.gru_size": 64,
                "network.head_size": 64, "sfl.num_levels": 256, "sfl.rollout_steps": 2000, "sfl.refresh_every": 25,
                "sfl.buffer_size": 32, "sfl.score_batch": 256, "plr.capacity": 256, "eval.every": 25,
                "probe.levels": 64, "probe.every": 100},
        # PLR scores a level only from completed episodes (paper §2.2 and JaxUED): its cpu rollouts cover an episode limit.
        "cpu:plr": {"ppo.num_steps": 512},
        # The paper's regime at laptop scale (docs/train.md#laptop): the paper's levels (fill 0.6), the published
        # rollouts (512 steps, beyond the 500-step episode limit, so PLR scores every level), 1/8 of the published
        # envs, and every count of levels scaled by the same 1/8, so that SFL's scoring-to-training env steps per
        # update (625 levels x 1000 steps / 50 updates over 32 x 512: 0.76) and its buffer's share of the scored
        # levels (2 %) are the published ones. A small network, a larger step size and an entropy bonus: learning
        # per CPU second (with 1/8 of the envs and no bonus the policy's spread collapses before it reaches goals:
        # docs/train.md#laptop).
        "laptop": {"ppo.num_envs": 32, "ppo.lr": 1e-3, "ppo.clip_eps": 0.2, "ppo.ent_coef": 0.01, "network.hidden_size": 64,
                   "network.gru_size": 64, "network.head_size": 64, "sfl.num_levels": 625, "sfl.buffer_size": 12,
                   "sfl.score_batch": 625, "plr.capacity": 500, "eval.every": 50, "probe.levels": 32,
                   "probe.every": 50},
    }
    # JaxNav's maps (one file): the single-robot ones read as `jaxnav` levels, the multi-robot ones as the
    # file's `jaxnav-multi`; either serves a `jaxnav` or a `jaxnav-multi` policy (each robot is an actor).
    test_sets = {"single": ("jaxnav_test_maps.parquet", "single", "jaxnav"),
                 "multi": ("jaxnav_test_maps.parquet", "multi", None)}
    default_test_set = "single"
    alphas = (1, 2, 5, 10, 20, 50, 100)
    # The paper's fill 0.6 (the default) and the cpu preset's 0.3 (docs/levelsets.md).
    shipped_levels = ("jaxnav-10k.parquet", "jaxnav-fill0.3-10k.parquet")
    # What the level generator reads (a level's walls are uniform in 0 .. fill × interior cells, hence "up to");
    # robot_side is read by ACCEL's editor only, the dynamics and rewards not at all.
    level_params = {"height": "height {}", "width": "width {}", "num_agents": "{} robots",
                    "fill": "fill up to {}"}

    @classmethod
    def network(cls, **sizes):
        return JaxNavActorCritic(obs_dim=obs_size(cls.Params()), **sizes)

    @classmethod
    def test_levels(cls, level_set, rows):
        """Maps of another JaxNav env's file, read as this env's levels of the same grid size."""
        if level_set.env_name == cls.name:
            return super().test_levels(level_set, rows)
        from sfl_cli import envs

        env = envs.make(cls.name, height=level_set.params.height, width=level_set.params.width)
        return env, env.default_params, env.levels_from_columns(level_set.table.take(rows), env.default_params)

    def sample_level(self, key, params):
        return generate.sample_level(key, params)

    def sample_solvable_level(self, key, params):
        """A random level whose goals are drawn from their starts' free components (for evaluation sets)."""
        return generate.sample_level(key, params, solvable=True)

    def is_solvable(self, level, params):
        return generate.is_solvable(level, params)

    def level_metrics(self, level, params):
        """`n_walls`: occupied interior cells; `shortest_path`: mean BFS cell path over agents (-1: none)."""
        return {"n_walls": generate.n_walls(level, params), "shortest_path": generate.shortest_path(level, params)}

    def active_agents(self, level):
        return level.num_agents

    def mutate(self, key, level, params, n_edits):
        return generate.mutate(key, level, params, n_edits)

    def reset_to_level(self, key, level, params):
        return dynamics.reset_to_level(key, level, params)

    def step(self, key, state, action, params):
        return dynamics.step(key, state, action, params)

    def render(self, level_or_state, params):
        return render.render(level_or_state, params)

    def render_extent(self, levels, params):
        return np.stack([np.asarray(levels.map_height), np.asarray(levels.map_width)], axis=-1) * render.TILE

    def validate_params(self, params):
        _validate(params)
        if params.num_agents != 1:
            raise SflError(f"env 'jaxnav' has one agent; use 'jaxnav-multi' for {params.num_agents}")

    # --- Arrow -----------------------------------------------------------------------------------
    def level_columns(self):
        return list(level.LEVEL_COLUMNS)

    def levels_to_columns(self, levels):
        return level.levels_to_columns(levels)

    def levels_from_columns(self, table, params):
        return level.levels_from_columns(table, params)


class JaxNavMulti(JaxNav):
    """`jaxnav-multi`: `num_agents` robots (4 by default), rewards mixed with the team mean."""

    name = "jaxnav-multi"
    Params = MultiParams
    defaults = {**JaxNav.defaults, "ppo": {**JaxNav.defaults["ppo"], "updates": 22850}}
    presets = {**JaxNav.presets, "cpu": {**JaxNav.presets["cpu"], "ppo.num_envs": 16}}
    default_test_set = "multi"
    alphas = (0.1, 1, 2, 5, 10, 20, 50, 100)
    shipped_levels = ("jaxnav-multi-10k.parquet",)

    @property
    def num_agents(self) -> int:
        return self.default_params.num_agents

    def validate_params(self, params):
        _validate(params)


def _validate(params):
    if params.height < 3 or params.width < 3:
        raise SflError("height and width must be at least 3 (a wall border around the interior)")
    if not 0 <= params.fill < 1:
        raise SflError(f"fill must be in [0, 1), got {params.fill}")
    if params.num_agents < 1:
        raise SflError(f"num_agents must be at least 1, got {params.num_agents}")
    free = (params.height - 2) * (params.width - 2) - max(max_walls(params) - 1, 0)
    if free < params.num_agents + 1:
        raise SflError(
            f"{params.num_agents} agents need at least {params.num_agents + 1} free interior cells; "
            f"a {params.height}x{params.width} grid at fill {params.fill} may leave only {free}"
        )
    if not 0 < params.robot_side < 1:
        raise SflError(f"robot_side must be in (0, 1) metres (robots start at cell centres), got {params.robot_side}")
    for key in ("num_beams", "max_steps"):
        if getattr(params, key) < 1:
            raise SflError(f"{key} must be at least 1, got {getattr(params, key)}")
    for key in ("max_range", "dt", "max_v", "max_w", "max_v_acc", "max_w_acc", "goal_radius"):
        if getattr(params, key) <= 0:
            raise SflError(f"{key} must be positive, got {getattr(params, key)}")
    if not 0 <= params.min_range < params.max_range or params.range_resolution < 0:
        raise SflError("need 0 <= min_range < max_range and range_resolution >= 0")
    if not 0 <= params.team_lambda <= 1:
        raise SflError(f"team_lambda must be in [0, 1], got {params.team_lambda}")
