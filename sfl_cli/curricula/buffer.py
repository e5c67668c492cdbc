"""The PLR level buffer (paper §2.2 and JaxUED: the semantics of JaxUED's `LevelSampler`) as a pytree and pure functions.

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


def _ranked_scores(buffer: LevelBuffer):
    return jnp.where(filled(buffer), buffer.scores, -jnp.inf)


def score_ranks(buffer: LevelBuffer):
    """[C] int32: each slot's 1-based rank by score, best first, over every slot (empty ones score -inf);
    ties rank the lower slot first. Sorts (argsort orders NaN after -inf)."""
    capacity = buffer.scores.shape[0]
    order = jnp.argsort(-_ranked_scores(buffer), stable=True)
    return jnp.empty_like(order).at[order].set(jnp.arange(capacity, dtype=order.dtype) + 1)


def _ahead(scores, slots, score, slot):
    """Whether each of `slots` (scoring `scores`) ranks ahead of `slot` scoring `score`: the sort's order
    (higher first, NaN last, -0.0 ties 0.0, then the lower slot)."""
    higher = (scores > score) | (~jnp.isnan(scores) & jnp.isnan(score))
    tie = (scores == score) | (jnp.isnan(scores) & jnp.isnan(score))
    return higher | (tie & (slots < slot))


def _rerank(ranks, before: LevelBuffer, after: LevelBuffer, slot):
    """`score_ranks(after)` from `ranks` = `score_ranks(before)` when only `slot`'s score (or filled state)
    differs between them, in O(C): the slots it passes move down one, those that pass it move up one."""
    ranked = _ranked_scores(after)
    slots = jnp.arange(ranked.shape[0])
    old, new = _ranked_scores(before)[slot], ranked[slot]
    others = slots != slot
    ahead_of_old = _ahead(ranked, slots, old, slot) & others
    ahead_of_new = _ahead(ranked, slots, new, slot) & others
    moved = ranks + ahead_of_old.astype(ranks.dtype) - ahead_of_new.astype(ranks.dtype)
    return moved.at[slot].set(1 + jnp.sum(ahead_of_new, dtype=ranks.dtype))


def score_weights(settings: BufferSettings, buffer: LevelBuffer, ranks=None):
    """[C] score-based replay distribution over the filled slots (zeros on an empty buffer), from
    `ranks` (`score_ranks(buffer)`, computed here if not given). Ties in score rank the lower slot first."""
    mask = filled(buffer)
    ranks = score_ranks(buffer) if ranks is None else ranks
    if settings.prioritization == "rank":
        weights = jnp.where(mask, (1.0 / ranks) ** (1.0 / settings.temperature), 0.0)
    else:
        top = ranks <= jnp.minimum(buffer.size, settings.topk_k)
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


def replay_weights(settings: BufferSettings, buffer: LevelBuffer, score_probs=None):
    """P = (1 - staleness_coeff)·P_score + staleness_coeff·P_staleness; `score_probs` is P_score
    (`score_weights(settings, buffer)`, computed here if not given)."""
    coeff = settings.staleness_coeff
    score_probs = score_weights(settings, buffer) if score_probs is None else score_probs
    return (1 - coeff) * score_probs + coeff * staleness_weights(settings, buffer)


def replay_decision(settings: BufferSettings, buffer: LevelBuffer, key):
    """Replay iff size/capacity >= minimum_fill_ratio and U(0,1) < replay_prob (never from an empty buffer)."""
    full_enough = buffer.size / settings.capacity >= settings.minimum_fill_ratio
    return (buffer.size > 0) & full_enough & (jax.random.uniform(key) < settings.replay_prob)


def sample(settings: BufferSettings, buffer: LevelBuffer, key, count: int):
    """`count` draws with replacement, one at a time: before each draw the weights are recomputed, and
    each draw increments episode_count and stamps the drawn slot -> (buffer, slots [count]). Draws
    change no score, so P_score is computed once and each draw costs O(C)."""
    score_probs = score_weights(settings, buffer)

    def draw(buffer, key):
        slot = jax.random.choice(key, settings.capacity, p=replay_weights(settings, buffer, score_probs))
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
    buffer, _, slot = _insert_ranked(settings, buffer, score_ranks(buffer), level, score, extras)
    return buffer, slot


def _argmin(x):
    """jnp.argmin of a vector (the first minimum; a NaN counts as the minimum) as two plain reductions,
    which XLA's CPU backend runs ~10x faster than argmin's (value, index) reduction."""
    low = jnp.min(x)
    at_low = (x == low) | (jnp.isnan(x) & jnp.isnan(low))
    return jnp.min(jnp.where(at_low, jnp.arange(x.shape[0]), x.shape[0]))


def _put(tree, slot, value, write):
    """tree[slot] = value where `write`, else unchanged (one slot is touched either way)."""
    return jax.tree.map(lambda x, y: x.at[slot].set(jnp.where(write, y, x[slot])), tree, value)


def _insert_ranked(settings: BufferSettings, buffer: LevelBuffer, ranks, level, score, extras: dict):
    """`insert` given `ranks` = `score_ranks(buffer)` -> (buffer, its ranks, slot written or -1), in O(C)."""
    count = buffer.episode_count + 1
    full = buffer.size >= settings.capacity
    lowest = _argmin(replay_weights(settings, buffer, score_weights(settings, buffer, ranks)))
    slot = jnp.where(full, lowest, buffer.size)
    new_level = score > buffer.scores[slot]
    updates = jnp.bool_(False)
    if settings.duplicate_check:
        existing = find(buffer, level)
        updates = existing >= 0
        slot = jnp.where(updates, existing, slot)
        new_level = new_level & ~updates
    written = new_level | updates
    result = buffer.replace(levels=_put(buffer.levels, slot, level, new_level),
                            scores=_put(buffer.scores, slot, score, written),
                            timestamps=_put(buffer.timestamps, slot, count, written),
                            extras=_put(buffer.extras, slot, extras, written),
                            size=jnp.where(new_level, jnp.minimum(buffer.size + 1, settings.capacity), buffer.size),
                            episode_count=count)
    return result, _rerank(ranks, buffer, result, slot), jnp.where(written, slot, -1)


def insert_batch(settings: BufferSettings, buffer: LevelBuffer, levels, scores, extras: dict):
    """Insert attempts one level at a time, in order -> (buffer, slots [N], -1 where not written). The
    score ranks are sorted once and then kept up to date in O(C) per attempt."""

    def one(carry, item):
        buffer, ranks, slot = _insert_ranked(settings, *carry, *item)
        return (buffer, ranks), slot

    (buffer, _), slots = jax.lax.scan(one, (buffer, score_ranks(buffer)), (levels, scores, extras))
    return buffer, slots


def update(buffer: LevelBuffer, slots, scores, extras: dict) -> LevelBuffer:
    """Set the scores and extras of `slots` (in order: a slot drawn twice keeps its last values)."""

    def one(buffer, item):
        slot, score, extra = item
        return buffer.replace(scores=buffer.scores.at[slot].set(score), extras=_write(buffer.extras, slot, extra)), None

    return jax.lax.scan(one, buffer, (slots, scores, extras))[0]
