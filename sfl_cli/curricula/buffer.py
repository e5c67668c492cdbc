"""The PLR level buffer (SPEC §2: the semantics of JaxUED's `LevelSampler`) as a pytree and pure functions.

Slots 0 .. size-1 are filled (an insert goes to slot `size` while the buffer is not full, so the filled
slots are always a prefix). Empty slots score -inf, so a level scoring -inf is never inserted and never
displaces anything. `episode_count` counts draws and insert attempts; a slot's `timestamp` is the count
at which it was last drawn or written, and its staleness is episode_count - timestamp.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

PRIORITIZATIONS = ("rank", "topk")


@dataclasses.dataclass(frozen=True)
class BufferSettings:
    capacity: int
    replay_prob: float
    staleness_coeff: float
    minimum_fill_ratio: float
    prioritization: str  # rank | topk
    temperature: float  # rank: w ∝ (1/rank)^(1/temperature)
    topk_k: int  # topk: softmax of the raw scores of the best min(size, k) levels
    duplicate_check: bool

    @classmethod
    def from_config(cls, plr: dict) -> "BufferSettings":
        return cls(**{field.name: plr[field.name] for field in dataclasses.fields(cls)})


@struct.dataclass
class LevelBuffer:
    levels: object  # [C, ...]
    scores: jax.Array  # [C] float32, -inf in empty slots
    timestamps: jax.Array  # [C] int32
    extras: dict  # per-slot data kept with each level, [C, ...] (e.g. MaxMC's highest return)
    size: jax.Array  # int32
    episode_count: jax.Array  # int32


def _repeat(tree, capacity: int):
    return jax.tree.map(lambda x: jnp.repeat(jnp.asarray(x)[None], capacity, axis=0), tree)


def _select(pred, on_true, on_false):
    return jax.tree.map(lambda a, b: jnp.where(pred, a, b), on_true, on_false)


def _write(tree, slot, value):
    return jax.tree.map(lambda x, y: x.at[slot].set(y), tree, value)


def empty(settings: BufferSettings, placeholder_level, placeholder_extras: dict) -> LevelBuffer:
    """An empty buffer whose slots hold copies of the placeholders (for shapes only)."""
    capacity = settings.capacity
    return LevelBuffer(levels=_repeat(placeholder_level, capacity), scores=jnp.full(capacity, -jnp.inf, jnp.float32),
                       timestamps=jnp.zeros(capacity, jnp.int32), extras=_repeat(placeholder_extras, capacity),
                       size=jnp.int32(0), episode_count=jnp.int32(0))


def filled(buffer: LevelBuffer):
    return jnp.arange(buffer.scores.shape[0]) < buffer.size


def score_weights(settings: BufferSettings, buffer: LevelBuffer):
    """[C] score-based replay distribution over the filled slots (zeros on an empty buffer).

    Ties in score rank the lower slot first."""
    mask = filled(buffer)
    capacity = settings.capacity
    order = jnp.argsort(-jnp.where(mask, buffer.scores, -jnp.inf), stable=True)
    if settings.prioritization == "rank":
        ranks = jnp.empty_like(order).at[order].set(jnp.arange(capacity) + 1)
        weights = jnp.where(mask, (1.0 / ranks) ** (1.0 / settings.temperature), 0.0)
    else:
        top = jnp.zeros(capacity, bool).at[order].set(jnp.arange(capacity) < jnp.minimum(buffer.size, settings.topk_k))
        logits = jnp.where(top, buffer.scores, -jnp.inf)
        best = jnp.max(logits)
        weights = jnp.where(top, jnp.exp(logits - jnp.where(jnp.isfinite(best), best, 0.0)), 0.0)
        weights = jnp.where(jnp.sum(weights) > 0, weights, top.astype(jnp.float32))  # all -inf: uniform on the top
    total = jnp.sum(weights)
    return jnp.where(total > 0, weights / jnp.where(total > 0, total, 1.0), 0.0)


def staleness_weights(settings: BufferSettings, buffer: LevelBuffer):
    """[C] ∝ episode_count - timestamp over the filled slots; uniform over them if all are zero."""
    mask = filled(buffer)
    staleness = jnp.where(mask, buffer.episode_count - buffer.timestamps, 0).astype(jnp.float32)
    total = jnp.sum(staleness)
    uniform = mask / jnp.maximum(buffer.size, 1)
    return jnp.where(total > 0, staleness / jnp.where(total > 0, total, 1.0), uniform)


def replay_weights(settings: BufferSettings, buffer: LevelBuffer):
    """P = (1 - staleness_coeff)·P_score + staleness_coeff·P_staleness."""
    coeff = settings.staleness_coeff
    return (1 - coeff) * score_weights(settings, buffer) + coeff * staleness_weights(settings, buffer)


def replay_decision(settings: BufferSettings, buffer: LevelBuffer, key):
    """Replay iff size/capacity >= minimum_fill_ratio and U(0,1) < replay_prob (never from an empty buffer)."""
    full_enough = buffer.size / settings.capacity >= settings.minimum_fill_ratio
    return (buffer.size > 0) & full_enough & (jax.random.uniform(key) < settings.replay_prob)


def sample(settings: BufferSettings, buffer: LevelBuffer, key, count: int):
    """`count` draws with replacement, one at a time: before each draw the weights are recomputed, and
    each draw increments episode_count and stamps the drawn slot -> (buffer, slots [count])."""

    def draw(buffer, key):
        slot = jax.random.choice(key, settings.capacity, p=replay_weights(settings, buffer))
        count = buffer.episode_count + 1
        return buffer.replace(timestamps=buffer.timestamps.at[slot].set(count), episode_count=count), slot

    return jax.lax.scan(draw, buffer, jax.random.split(key, count))


def find(buffer: LevelBuffer, level):
    """The filled slot holding exactly `level` (the lowest if several), or -1."""
    capacity = buffer.scores.shape[0]
    same = [jnp.all((stored == value).reshape(capacity, -1), axis=-1)
            for stored, value in zip(jax.tree.leaves(buffer.levels), jax.tree.leaves(level))]
    match = jnp.all(jnp.stack(same), axis=0) & filled(buffer)
    return jnp.where(jnp.any(match), jnp.argmax(match), -1)


def insert(settings: BufferSettings, buffer: LevelBuffer, level, score, extras: dict):
    """One insert attempt -> (buffer, slot written or -1). Goes to slot `size` while not full, else to the
    slot of lowest replay probability, and is written only if `score` is strictly greater than that
    slot's. Every attempt increments episode_count. With duplicate_check, a level already in the
    buffer updates its slot (score, extras, timestamp) instead."""
    count = buffer.episode_count + 1
    slot = jnp.where(buffer.size < settings.capacity, buffer.size, jnp.argmin(replay_weights(settings, buffer)))
    better = score > buffer.scores[slot]
    written = buffer.replace(levels=_write(buffer.levels, slot, level), scores=buffer.scores.at[slot].set(score),
                             timestamps=buffer.timestamps.at[slot].set(count),
                             extras=_write(buffer.extras, slot, extras),
                             size=jnp.minimum(buffer.size + 1, settings.capacity))
    result = _select(better, written, buffer).replace(episode_count=count)
    result_slot = jnp.where(better, slot, -1)
    if settings.duplicate_check:
        existing = find(buffer, level)
        updated = buffer.replace(scores=buffer.scores.at[existing].set(score),
                                 timestamps=buffer.timestamps.at[existing].set(count),
                                 extras=_write(buffer.extras, existing, extras), episode_count=count)
        result = _select(existing >= 0, updated, result)
        result_slot = jnp.where(existing >= 0, existing, result_slot)
    return result, result_slot


def insert_batch(settings: BufferSettings, buffer: LevelBuffer, levels, scores, extras: dict):
    """Insert attempts one level at a time, in order -> (buffer, slots [N], -1 where not written)."""
    return jax.lax.scan(lambda buffer, item: insert(settings, buffer, *item), buffer, (levels, scores, extras))


def update(buffer: LevelBuffer, slots, scores, extras: dict) -> LevelBuffer:
    """Set the scores and extras of `slots` (in order: a slot drawn twice keeps its last values)."""

    def one(buffer, item):
        slot, score, extra = item
        return buffer.replace(scores=buffer.scores.at[slot].set(score), extras=_write(buffer.extras, slot, extra)), None

    return jax.lax.scan(one, buffer, (slots, scores, extras))[0]
