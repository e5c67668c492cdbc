"""Prioritised Level Replay and Robust PLR (paper §2.2 and JaxUED) over the PLR level buffer.

Each update either trains on `num_envs` fresh random levels, scoring them and offering them to the
buffer (NEW), or, iff the buffer is full enough and U < replay_prob, on levels drawn from the buffer,
whose scores (and MaxMC's highest return R_max) the rollout then updates (REPLAY). Replay rollouts
auto-replay the same level (the trainer's rollout always does). Robust PLR applies the PPO step
only on replay updates.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from sfl_cli import rollout
from sfl_cli.curricula import buffer as level_buffer, scores
from sfl_cli.curricula.base import ALL_SCORES, Curriculum
from sfl_cli.errors import SflError

NEW, REPLAY, MUTATE = 0, 1, 2  # what an update trains on


@struct.dataclass
class PLRState:
    buffer: level_buffer.LevelBuffer
    kind: jax.Array  # int32: NEW, REPLAY or MUTATE, of the latest `levels_for_update`
    slots: jax.Array  # [num_envs] int32: the buffer slots a REPLAY update trains on
    parents: object = None  # ACCEL: the levels of the latest update ([num_envs]); mutated after a replay


class PLR(Curriculum):
    name = "plr"
    sections = ("plr",)
    # paper §2.2 and JaxUED, the published PLR/ACCEL baseline settings (the same for every env).
    defaults = {"plr": dict(capacity=4000, replay_prob=0.5, staleness_coeff=0.3, minimum_fill_ratio=1.0,
                            prioritization="topk", temperature=1.0, topk_k=1, duplicate_check=False, score="maxmc")}
    score_key = "plr.score"
    accepted_scores = ALL_SCORES

    @classmethod
    def validate_config(cls, config):
        plr = config["plr"]
        if plr["capacity"] < 1:
            raise SflError(f"plr.capacity must be at least 1, got {plr['capacity']}")
        for key in ("replay_prob", "staleness_coeff", "minimum_fill_ratio"):
            if not 0 <= plr[key] <= 1:
                raise SflError(f"plr.{key} must be in [0, 1], got {plr[key]}")
        if plr["prioritization"] not in level_buffer.PRIORITIZATIONS:
            raise SflError(f"plr.prioritization must be one of {', '.join(level_buffer.PRIORITIZATIONS)}, "
                           f"got {plr['prioritization']!r}")
        if plr["temperature"] <= 0:
            raise SflError(f"plr.temperature must be positive, got {plr['temperature']}")
        if plr["topk_k"] < 1:
            raise SflError(f"plr.topk_k must be at least 1, got {plr['topk_k']}")
        scores.validate_name(plr["score"])
    robust = False
    observes_rollout = True

    def __init__(self, env, env_params, config):
        super().__init__(env, env_params, config)
        self.settings = level_buffer.BufferSettings.from_config(config["plr"])
        self.score_name = config["plr"]["score"]
        self.num_envs = config["ppo"]["num_envs"]

    def init(self, key):
        shapes = jax.eval_shape(self.env.sample_level, key, self.env_params)  # slots start empty: shapes only
        placeholder = jax.tree.map(lambda shape: jnp.zeros(shape.shape, shape.dtype), shapes)
        agents = self.env.num_agents
        extras = {"max_return": jnp.full(agents, -jnp.inf), "success_rate": jnp.zeros(agents)}
        return PLRState(buffer=level_buffer.empty(self.settings, placeholder, extras), kind=jnp.int32(NEW),
                        slots=jnp.zeros(self.num_envs, jnp.int32))

    def levels_for_update(self, state, key, num_envs):
        key_decide, key_fresh, key_draw = jax.random.split(key, 3)
        replay = level_buffer.replay_decision(self.settings, state.buffer, key_decide)
        fresh = self.sample_levels(key_fresh, num_envs)
        drawn, slots = level_buffer.sample(self.settings, state.buffer, key_draw, num_envs)
        replayed = jax.tree.map(lambda x: x[slots], state.buffer.levels)
        levels = jax.tree.map(lambda a, b: jnp.where(replay, a, b), replayed, fresh)
        next_buffer = jax.tree.map(lambda a, b: jnp.where(replay, a, b), drawn, state.buffer)
        return levels, state.replace(buffer=next_buffer, kind=jnp.where(replay, REPLAY, NEW).astype(jnp.int32),
                                     slots=slots)

    def takes_gradient(self, state):
        return state.kind == REPLAY if self.robust else True

    def observe(self, state, levels, stats):
        """Score each env's level from the rollout; update the replayed slots, or offer the levels to the
        buffer (a level without a completed episode scores -inf and is never inserted)."""
        stored = state.buffer
        replay = state.kind == REPLAY
        seen = stats.completed > 0
        rate = rollout.success_rate(stats.successes, stats.completed[:, None])
        # R_max of a replayed slot: the highest return ever seen there (a slot drawn twice gets both rollouts').
        raised = stored.extras["max_return"].at[state.slots].max(stats.max_return)
        max_return = jnp.where(replay, raised[state.slots], stats.max_return)
        level_scores = scores.from_stats(self.score_name, stats, max_return)
        replay_rate = jnp.where(seen[:, None], rate, stored.extras["success_rate"][state.slots])
        replayed = level_buffer.update(stored.replace(extras={**stored.extras, "max_return": raised}), state.slots,
                                       level_scores, {"max_return": max_return, "success_rate": replay_rate})
        inserted, _ = level_buffer.insert_batch(self.settings, stored, levels, level_scores,
                                                {"max_return": max_return, "success_rate": rate})
        return state.replace(buffer=jax.tree.map(lambda a, b: jnp.where(replay, a, b), replayed, inserted))

    def diagnostics(self, state):
        stored = state.buffer
        mask = level_buffer.filled(stored)
        score = jnp.where(mask & jnp.isfinite(stored.scores), stored.scores, jnp.nan)
        rate = stored.extras["success_rate"]
        level_learnability = jnp.where(mask, scores.learnability(rate).sum(axis=-1), jnp.nan)
        success = jnp.where(mask, rate.mean(axis=-1), jnp.nan)
        return {"buffer_size": stored.size, "buffer_score_mean": jnp.nanmean(score),
                "buffer_score_median": jnp.nanmedian(score), "buffer_score_max": jnp.nanmax(score),
                "buffer_learnability_mean": jnp.nanmean(level_learnability),
                "buffer_learnability_median": jnp.nanmedian(level_learnability),
                "buffer_success_mean": jnp.nanmean(success), "buffer_success_median": jnp.nanmedian(success),
                "replay_fraction": (state.kind == REPLAY).astype(jnp.float32)}

    def probe_levels(self, state, key, count):
        """Each level from the replay distribution with probability replay_prob once the buffer is full enough
        to replay, else fresh: the distribution of the next update's levels (ACCEL's edits aside)."""
        key_choose, key_slots, key_fresh = jax.random.split(key, 3)
        stored = state.buffer
        ready = (stored.size > 0) & (stored.size / self.settings.capacity >= self.settings.minimum_fill_ratio)
        replay = ready & (jax.random.uniform(key_choose, (count,)) < self.settings.replay_prob)
        slots = jax.random.choice(key_slots, self.settings.capacity, (count,), p=level_buffer.replay_weights(
            self.settings, stored))
        fresh = self.sample_levels(key_fresh, count)
        pick = lambda a, b: jnp.where(replay.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)
        return jax.tree.map(lambda x, y: pick(x[slots], y), stored.levels, fresh)

    def buffer_sample(self, state, key, count):
        stored = state.buffer
        mask = level_buffer.filled(stored)
        count = min(count, self.settings.capacity)
        slots = jax.random.choice(key, self.settings.capacity, (count,), replace=False,
                                  p=mask / jnp.maximum(jnp.sum(mask), 1))
        return jax.tree.map(lambda x: x[slots], stored.levels), mask[slots]

    def buffer(self, state):
        stored = state.buffer
        size = int(stored.size)
        if size == 0:
            return None
        first = lambda x: np.asarray(x)[:size]
        return jax.tree.map(first, stored.levels), {
            "score": first(stored.scores), "max_return": first(np.asarray(stored.extras["max_return"]).mean(axis=-1)),
            "success_rate": first(np.asarray(stored.extras["success_rate"]).mean(axis=-1)),
            "timestamp": first(stored.timestamps)}


class RobustPLR(PLR):
    """PLR⊥: new random levels are only scored; the PPO step is applied on replay updates only."""

    name = "robust-plr"
    robust = True
