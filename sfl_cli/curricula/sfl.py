"""Sampling For Learnability (paper §4.3, Alg. 1-2).

Every `refresh_every` updates: sample `num_levels` fresh random levels, roll the current stochastic
policy on each for `rollout_steps` steps (auto-replay, at most `max_episodes` completed episodes
counted), score each by the score function of its success rate, or by a regret score (MaxMC, PVL, L1:
the paper's "PVL as SFL's score" cross-over) from the rollout's values and advantages, and replace the
buffer with the top `buffer_size`. Each update trains on round(buffer_fraction·num_envs) buffer levels
(uniformly with replacement, or in decreasing order of score) and fresh random levels for the rest.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from sfl_cli import rollout
from sfl_cli.curricula import scores
from sfl_cli.curricula.base import ALL_SCORES, Curriculum
from sfl_cli.errors import SflError


@struct.dataclass
class SFLState:
    levels: object  # the buffer, [K]
    scores: jax.Array  # [K], decreasing (a regret score: -inf on a level without a completed episode)
    success_rate: jax.Array  # [K], mean over agents
    cursor: jax.Array  # int32: next buffer slot in decreasing-order sampling


def select_top(score_values, k: int):
    """Indices of the k highest scores, highest first (ties: lower index first)."""
    return jax.lax.top_k(score_values, k)[1]


def mix(key, buffer_levels, fresh_levels, num_from_buffer: int, order=None):
    """num_from_buffer buffer levels (uniform with replacement, or the given `order` of slots) followed
    by fresh levels for the remaining envs."""
    size = jax.tree.leaves(buffer_levels)[0].shape[0]
    slots = jax.random.randint(key, (num_from_buffer,), 0, size) if order is None else order
    chosen = jax.tree.map(lambda x: x[slots], buffer_levels)
    return jax.tree.map(lambda a, b: jnp.concatenate([a, b[num_from_buffer:]]), chosen, fresh_levels)


class SFL(Curriculum):
    name = "sfl"
    sections = ("sfl",)  # every setting is the env's (paper §4.1–4.3: they differ by env)
    score_key = "sfl.score"
    accepted_scores = ALL_SCORES

    @classmethod
    def validate_config(cls, config):
        sfl = config["sfl"]
        if not 0 <= sfl["buffer_fraction"] <= 1:
            raise SflError(f"sfl.buffer_fraction must be in [0, 1], got {sfl['buffer_fraction']}")
        if not 1 <= sfl["buffer_size"] <= sfl["num_levels"]:
            raise SflError(f"sfl.buffer_size must be in [1, sfl.num_levels={sfl['num_levels']}], got {sfl['buffer_size']}")
        if sfl["num_levels"] % min(sfl["score_batch"], sfl["num_levels"]):
            raise SflError(f"sfl.num_levels ({sfl['num_levels']}) must be a multiple of sfl.score_batch ({sfl['score_batch']})")
        scores.validate_name(sfl["score"])
        if sfl["sample_order"] not in ("uniform", "ordered"):
            raise SflError(f"sfl.sample_order must be 'uniform' or 'ordered', got {sfl['sample_order']!r}")

    def __init__(self, env, env_params, config):
        super().__init__(env, env_params, config)
        self.settings = self.refresh_settings = config["sfl"]
        self.refresh_every = self.settings["refresh_every"]
        self.score_name = self.settings["score"]
        self.regret = self.score_name in scores.REGRET_SCORES
        self.score_fn = None if self.regret else scores.get(self.score_name)
        self.scoring_env_steps = self.settings["num_levels"] * self.settings["rollout_steps"]

    def init(self, key):
        size = self.settings["buffer_size"]
        return SFLState(levels=self.sample_levels(key, size), scores=jnp.zeros(size), success_rate=jnp.zeros(size),
                        cursor=jnp.int32(0))

    def refresh(self, state, key, evaluate):
        key_levels, key_eval = jax.random.split(key)
        candidates = self.sample_levels(key_levels, self.settings["num_levels"])
        stats = evaluate(candidates, key_eval, self.regret)
        if self.regret:  # MaxMC's R_max of a fresh level: the highest return of its own scoring rollout
            values = scores.from_stats(self.score_name, stats, stats.max_return)
            rate = rollout.success_rate(stats.successes, stats.completed[:, None])
        else:
            values, rate = scores.level_scores(self.score_fn, stats.successes, stats.completed)
        top = select_top(values, self.settings["buffer_size"])
        return SFLState(levels=jax.tree.map(lambda x: x[top], candidates), scores=values[top],
                        success_rate=rate.mean(axis=-1)[top], cursor=jnp.int32(0))

    def levels_for_update(self, state, key, num_envs):
        key_buffer, key_fresh = jax.random.split(key)
        from_buffer = int(round(self.settings["buffer_fraction"] * num_envs))
        fresh = self.sample_levels(key_fresh, num_envs)
        order = None
        if self.settings["sample_order"] == "ordered":
            order = (state.cursor + jnp.arange(from_buffer)) % self.settings["buffer_size"]
            state = state.replace(cursor=(state.cursor + from_buffer) % self.settings["buffer_size"])
        return mix(key_buffer, state.levels, fresh, from_buffer, order), state

    def diagnostics(self, state):
        if self.regret:  # over the levels with a score
            score = jnp.where(jnp.isfinite(state.scores), state.scores, jnp.nan)
            score_mean, score_median = jnp.nanmean(score), jnp.nanmedian(score)
        else:
            score_mean, score_median = jnp.mean(state.scores), jnp.median(state.scores)
        return {"buffer_score_mean": score_mean, "buffer_score_median": score_median,
                "buffer_success_mean": jnp.mean(state.success_rate),
                "buffer_success_median": jnp.median(state.success_rate)}

    def buffer(self, state):
        return state.levels, {"score": state.scores, "success_rate": state.success_rate}

    def buffer_sample(self, state, key, count):
        slots = jax.random.permutation(key, self.settings["buffer_size"])[:count]
        return jax.tree.map(lambda x: x[slots], state.levels), jnp.ones(slots.shape[0], bool)
