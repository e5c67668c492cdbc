"""ACCEL and Robust ACCEL (paper §2.2 and JaxUED): PLR whose update after each replay update trains on the replayed
batch edited by the env's mutator (`accel.num_edits` edits per level), scores the children and offers
them to the buffer. Robust ACCEL applies the PPO step on replay updates only (not on new or mutated
levels)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from sfl_cli.curricula.plr import MUTATE, PLR, REPLAY
from sfl_cli.envs.base import Environment
from sfl_cli.errors import SflError


class ACCEL(PLR):
    name = "accel"
    sections = ("plr", "accel")
    defaults = {**PLR.defaults, "accel": {"num_edits": 20}}  # paper §2.2 and JaxUED: 20 edits, as published

    @classmethod
    def validate_config(cls, config):
        super().validate_config(config)
        if config["accel"]["num_edits"] < 1:
            raise SflError(f"accel.num_edits must be at least 1, got {config['accel']['num_edits']}")

    @classmethod
    def unsupported(cls, env_cls):
        if env_cls.mutate is Environment.mutate:
            return f"{cls.name} needs a level mutator; env {env_cls.name!r} has none (use plr or robust-plr)"
        return None

    def __init__(self, env, env_params, config):
        super().__init__(env, env_params, config)
        self.num_edits = config["accel"]["num_edits"]

    def init(self, key):
        state = super().init(key)
        placeholder = jax.tree.map(lambda x: x[0], state.buffer.levels)
        return state.replace(parents=jax.tree.map(lambda x: jnp.repeat(x[None], self.num_envs, axis=0), placeholder))

    def levels_for_update(self, state, key, num_envs):
        key_plr, key_edit = jax.random.split(key)
        mutate = state.kind == REPLAY  # the previous update replayed: edit its levels now (no replay decision)
        levels, replayed = super().levels_for_update(state, key_plr, num_envs)
        edit = jax.vmap(self.env.mutate, (0, 0, None, None))
        children = edit(jax.random.split(key_edit, num_envs), state.parents, self.env_params, self.num_edits)
        levels = jax.tree.map(lambda a, b: jnp.where(mutate, a, b), children, levels)
        next_state = jax.tree.map(lambda a, b: jnp.where(mutate, a, b), state.replace(kind=jnp.int32(MUTATE)), replayed)
        return levels, next_state.replace(parents=levels)

    def diagnostics(self, state):
        return {**super().diagnostics(state), "mutation_fraction": (state.kind == MUTATE).astype(jnp.float32)}


class RobustACCEL(ACCEL):
    name = "robust-accel"
    robust = True
