"""`fixed-pool`: train on a pool of `pool.size` levels drawn once at the start, uniformly."""

from __future__ import annotations

import jax

from sfl_cli.curricula.base import Curriculum
from sfl_cli.errors import SflError


class FixedPool(Curriculum):
    name = "fixed-pool"
    sections = ("pool",)
    defaults = {"pool": {"size": 16}}

    @classmethod
    def validate_config(cls, config):
        if config["pool"]["size"] < 1:
            raise SflError(f"pool.size must be at least 1, got {config['pool']['size']}")

    def init(self, key):
        return self.sample_levels(key, self.config["pool"]["size"])

    def levels_for_update(self, state, key, num_envs):
        chosen = jax.random.randint(key, (num_envs,), 0, self.config["pool"]["size"])
        return jax.tree.map(lambda x: x[chosen], state), state
