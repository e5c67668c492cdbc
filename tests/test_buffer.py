"""The PLR level buffer against weights and insert outcomes worked out by hand (paper §2.2 and JaxUED)."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfl_cli.curricula import buffer

NEG = -math.inf
E = math.e
# One compiled program per function and settings (op-by-op dispatch compiles every primitive instead).
score_weights = jax.jit(buffer.score_weights, static_argnums=0)
staleness_weights = jax.jit(buffer.staleness_weights, static_argnums=0)
replay_weights = jax.jit(buffer.replay_weights, static_argnums=0)
replay_decision = jax.jit(buffer.replay_decision, static_argnums=0)
sample = jax.jit(buffer.sample, static_argnums=(0, 3))
insert_level = jax.jit(buffer.insert, static_argnums=0)


def settings(**changes):
    base = buffer.BufferSettings(capacity=4, replay_prob=1.0, staleness_coeff=0.0, minimum_fill_ratio=1.0,
                                 prioritization="rank", temperature=1.0, topk_k=1, duplicate_check=False)
    return dataclasses.replace(base, **changes)


def make(scores, size, timestamps=None, episode_count=0):
    """A buffer whose level in slot i is the integer 10 + i (empty slots hold -1)."""
    capacity = len(scores)
    ids = np.where(np.arange(capacity) < size, 10 + np.arange(capacity), -1)
    return buffer.LevelBuffer(levels={"id": jnp.asarray(ids, jnp.int32)}, scores=jnp.asarray(scores, jnp.float32),
                              timestamps=jnp.asarray(timestamps or [0] * capacity, jnp.int32),
                              extras={"max_return": jnp.zeros(capacity)}, size=jnp.int32(size),
                              episode_count=jnp.int32(episode_count))


def insert(config, stored, level_id, score, max_return=1.0):
    return insert_level(config, stored, {"id": jnp.int32(level_id)}, jnp.float32(score),
                         {"max_return": jnp.float32(max_return)})


@pytest.mark.parametrize("temperature,expected", [
    (1.0, [2 / 11, 6 / 11, 3 / 11, 0]),  # ranks 3, 1, 2: (1/3, 1, 1/2) / (11/6)
    (0.5, [4 / 49, 36 / 49, 9 / 49, 0]),  # squared: (1/9, 1, 1/4) / (49/36)
])
def test_rank_weights(temperature, expected):
    stored = make([0.5, 2.0, 1.0, NEG], size=3)
    np.testing.assert_allclose(score_weights(settings(temperature=temperature), stored), expected, rtol=1e-6)


def test_rank_ties_rank_the_lower_slot_first():
    stored = make([1.0, 1.0, 0.5, NEG], size=3)
    np.testing.assert_allclose(score_weights(settings(), stored), [6 / 11, 3 / 11, 2 / 11, 0], rtol=1e-6)


@pytest.mark.parametrize("k,expected", [
    (1, [0, 1, 0, 0]),
    (2, [0, E / (E + 1), 1 / (E + 1), 0]),  # softmax of the raw scores 2 and 1
    (10, np.array([E ** 0.5, E ** 2, E, 0]) / (E ** 0.5 + E ** 2 + E)),  # k > size: every filled slot
])
def test_topk_weights(k, expected):
    stored = make([0.5, 2.0, 1.0, NEG], size=3)
    np.testing.assert_allclose(score_weights(settings(prioritization="topk", topk_k=k), stored), expected,
                               rtol=1e-6)


def test_topk_of_levels_that_all_scored_minus_inf_is_uniform_not_nan():
    stored = make([NEG, NEG, NEG, NEG], size=3)  # every level replayed without a completed episode
    np.testing.assert_allclose(score_weights(settings(prioritization="topk", topk_k=2), stored),
                               [0.5, 0.5, 0, 0])


def test_staleness_weights_and_the_mix():
    stored = make([0.5, 2.0, 1.0, NEG], size=3, timestamps=[4, 9, 7, 0], episode_count=10)
    np.testing.assert_allclose(staleness_weights(settings(), stored), [0.6, 0.1, 0.3, 0], rtol=1e-6)
    mixed = replay_weights(settings(staleness_coeff=0.3), stored)
    np.testing.assert_allclose(mixed, 0.7 * np.array([2 / 11, 6 / 11, 3 / 11, 0]) + 0.3 * np.array([0.6, 0.1, 0.3, 0]),
                               rtol=1e-6)
    fresh = make([0.5, 2.0, 1.0, NEG], size=3, timestamps=[10, 10, 10, 0], episode_count=10)
    np.testing.assert_allclose(staleness_weights(settings(), fresh), [1 / 3, 1 / 3, 1 / 3, 0], rtol=1e-6)


def test_an_empty_buffer_is_never_replayed_and_fills_from_slot_zero():
    config = settings(minimum_fill_ratio=0.0, replay_prob=1.0, staleness_coeff=0.5)
    stored = make([NEG] * 4, size=0)
    np.testing.assert_array_equal(replay_weights(config, stored), [0, 0, 0, 0])
    assert not replay_decision(config, stored, jax.random.PRNGKey(0))
    stored, slot = insert(config, stored, 7, NEG)  # no completed episode: not even an empty slot takes it
    assert int(slot) == -1 and int(stored.size) == 0 and int(stored.episode_count) == 1
    stored, slot = insert(config, stored, 7, -3.0)
    assert int(slot) == 0 and int(stored.size) == 1 and int(stored.levels["id"][0]) == 7
    assert int(stored.timestamps[0]) == 2 and int(stored.episode_count) == 2
    assert float(stored.extras["max_return"][0]) == 1


def test_replay_decision_needs_the_fill_ratio():
    key = jax.random.PRNGKey(0)
    assert not replay_decision(settings(), make([1.0, 1.0, 1.0, NEG], size=3), key)  # 3/4 < 1
    assert replay_decision(settings(minimum_fill_ratio=0.75), make([1.0, 1.0, 1.0, NEG], size=3), key)
    assert not replay_decision(settings(replay_prob=0.0), make([1.0] * 4, size=4), key)
    keys = jax.random.split(key, 2000)
    rate = jax.vmap(lambda k: replay_decision(settings(replay_prob=0.3), make([1.0] * 4, size=4), k))(keys)
    assert abs(float(rate.mean()) - 0.3) < 0.04


def test_a_full_buffer_replaces_the_lowest_replay_probability_slot_only_if_strictly_better():
    # rank weights (3, 2, 6)/11; staleness (1, 10, 5)/16; P = (.168, .403, .429): slot 0 goes, although
    # slot 1 has the lowest score.
    config = settings(capacity=3, staleness_coeff=0.5)
    stored = make([0.5, 0.2, 1.0], size=3, timestamps=[9, 0, 5], episode_count=10)
    assert int(jnp.argmin(replay_weights(config, stored))) == 0
    for score in (0.4, 0.5):  # better than slot 1's 0.2 but not than slot 0's 0.5: nothing written
        after, slot = insert(config, stored, 99, score)
        assert int(slot) == -1 and int(after.episode_count) == 11
        np.testing.assert_array_equal(after.levels["id"], [10, 11, 12])
        np.testing.assert_array_equal(after.timestamps, [9, 0, 5])
    after, slot = insert(config, stored, 99, 0.6, max_return=4.0)
    assert int(slot) == 0 and int(after.size) == 3
    np.testing.assert_array_equal(after.levels["id"], [99, 11, 12])
    np.testing.assert_allclose(after.scores, [0.6, 0.2, 1.0])
    np.testing.assert_array_equal(after.timestamps, [11, 0, 5])
    np.testing.assert_allclose(after.extras["max_return"], [4.0, 0, 0])


def test_minus_inf_never_displaces():
    config = settings(capacity=3, prioritization="topk")
    stored = make([NEG, 1.0, 2.0], size=3)  # slot 0 was replayed without a completed episode
    after, slot = insert(config, stored, 99, NEG)
    assert int(slot) == -1 and int(after.levels["id"][0]) == 10
    after, slot = insert(config, stored, 99, -100.0)
    assert int(slot) == 0 and int(after.levels["id"][0]) == 99


def test_insert_batch_goes_one_level_at_a_time():
    config = settings(capacity=2, prioritization="topk")
    levels = {"id": jnp.arange(4, dtype=jnp.int32)}
    # 0 fills slot 0, 1 (-inf) is refused, 2 fills slot 1, then the buffer is full: 3 replaces the
    # lowest-probability slot (top-1 weight on the best, 2.0, so slot 0 at 0.5) since 0.7 > 0.5.
    stored, slots = buffer.insert_batch(config, make([NEG, NEG], size=0), levels, jnp.array([0.5, NEG, 2.0, 0.7]),
                                        {"max_return": jnp.zeros(4)})
    np.testing.assert_array_equal(slots, [0, -1, 1, 0])
    np.testing.assert_array_equal(stored.levels["id"], [3, 2])
    assert int(stored.episode_count) == 4 and int(stored.size) == 2


def test_duplicate_check_updates_the_existing_slot():
    stored = make([0.5, 2.0, 1.0, NEG], size=3, episode_count=5)
    after, slot = insert(settings(duplicate_check=True), stored, 11, 0.1, max_return=3.0)  # level 11 is in slot 1
    assert int(slot) == 1 and int(after.size) == 3 and int(after.episode_count) == 6
    np.testing.assert_allclose(after.scores, [0.5, 0.1, 1.0, NEG])
    assert int(after.timestamps[1]) == 6 and float(after.extras["max_return"][1]) == 3.0
    assert int(buffer.find(stored, {"id": jnp.int32(-1)})) == -1  # an empty slot's placeholder is not a match
    after, slot = insert(settings(), stored, 11, 0.1)  # without the check, a second copy goes in
    assert int(slot) == 3 and int(after.levels["id"][3]) == 11


def test_draws_recompute_the_staleness_before_each_draw():
    # Pure staleness over two slots: after the first draw only the other slot is stale, so draws alternate.
    config = settings(capacity=2, staleness_coeff=1.0)
    stored, slots = sample(config, make([1.0, 1.0], size=2), jax.random.PRNGKey(3), 6)
    first = int(slots[0])
    np.testing.assert_array_equal(slots, [first, 1 - first] * 3)
    assert int(stored.episode_count) == 6
    np.testing.assert_array_equal(stored.timestamps[jnp.array([first, 1 - first])], [5, 6])


def test_draws_follow_the_replay_distribution():
    config = settings()
    stored, slots = sample(config, make([0.5, 2.0, 1.0, NEG], size=3), jax.random.PRNGKey(0), 3000)
    frequency = np.bincount(np.asarray(slots), minlength=4) / 3000
    np.testing.assert_allclose(frequency, [2 / 11, 6 / 11, 3 / 11, 0], atol=0.03)
    assert int(stored.episode_count) == 3000


def test_update_sets_scores_and_extras_last_one_wins():
    stored = buffer.update(make([0.5, 2.0, 1.0, NEG], size=3), jnp.array([1, 0, 1]), jnp.array([5.0, 6.0, 7.0]),
                           {"max_return": jnp.array([1.0, 2.0, 3.0])})
    np.testing.assert_allclose(stored.scores, [6.0, 7.0, 1.0, NEG])
    np.testing.assert_allclose(stored.extras["max_return"], [2.0, 3.0, 0, 0])
    assert int(stored.episode_count) == 0


# --- the O(C) draws and inserts against today's semantics, recomputed from scratch (a sort) each time --

def reference_replay_weights(settings, stored):
    """P of paper §2.2 and JaxUED straight from its definition: sort the filled slots' scores (ties: lower slot first)."""
    capacity = settings.capacity
    mask = jnp.arange(capacity) < stored.size
    order = jnp.argsort(-jnp.where(mask, stored.scores, -jnp.inf), stable=True)
    ranks = jnp.empty_like(order).at[order].set(jnp.arange(capacity) + 1)
    if settings.prioritization == "rank":
        weights = jnp.where(mask, (1.0 / ranks) ** (1.0 / settings.temperature), 0.0)
    else:
        top = jnp.zeros(capacity, bool).at[order].set(jnp.arange(capacity) < jnp.minimum(stored.size, settings.topk_k))
        logits = jnp.where(top, stored.scores, -jnp.inf)
        best = jnp.max(logits)
        weights = jnp.where(top, jnp.exp(logits - jnp.where(jnp.isfinite(best), best, 0.0)), 0.0)
        weights = jnp.where(jnp.sum(weights) > 0, weights, top.astype(jnp.float32))
    total = jnp.sum(weights)
    score_probs = jnp.where(total > 0, weights / jnp.where(total > 0, total, 1.0), 0.0)
    staleness = jnp.where(mask, stored.episode_count - stored.timestamps, 0).astype(jnp.float32)
    total = jnp.sum(staleness)
    uniform = mask / jnp.maximum(stored.size, 1)
    staleness_probs = jnp.where(total > 0, staleness / jnp.where(total > 0, total, 1.0), uniform)
    coeff = settings.staleness_coeff
    return (1 - coeff) * score_probs + coeff * staleness_probs


def reference_sample(settings, stored, key, count):
    def draw(stored, key):
        slot = jax.random.choice(key, settings.capacity, p=reference_replay_weights(settings, stored))
        count = stored.episode_count + 1
        return stored.replace(timestamps=stored.timestamps.at[slot].set(count), episode_count=count), slot

    return jax.lax.scan(draw, stored, jax.random.split(key, count))


def reference_insert_batch(settings, stored, levels, level_scores, extras):
    select = lambda pred, a, b: jax.tree.map(lambda x, y: jnp.where(pred, x, y), a, b)
    write = lambda tree, slot, value: jax.tree.map(lambda x, y: x.at[slot].set(y), tree, value)

    def insert_one(stored, item):
        level, score, extra = item
        count = stored.episode_count + 1
        slot = jnp.where(stored.size < settings.capacity, stored.size,
                         jnp.argmin(reference_replay_weights(settings, stored)))
        better = score > stored.scores[slot]
        written = stored.replace(levels=write(stored.levels, slot, level), scores=stored.scores.at[slot].set(score),
                                 timestamps=stored.timestamps.at[slot].set(count),
                                 extras=write(stored.extras, slot, extra),
                                 size=jnp.minimum(stored.size + 1, settings.capacity))
        result, result_slot = select(better, written, stored).replace(episode_count=count), jnp.where(better, slot, -1)
        if settings.duplicate_check:
            match = jnp.all(stored.levels["id"] == level["id"], axis=-1) & (jnp.arange(settings.capacity) < stored.size)
            existing = jnp.where(jnp.any(match), jnp.argmax(match), -1)
            updated = stored.replace(scores=stored.scores.at[existing].set(score),
                                     timestamps=stored.timestamps.at[existing].set(count),
                                     extras=write(stored.extras, existing, extra), episode_count=count)
            result = select(existing >= 0, updated, result)
            result_slot = jnp.where(existing >= 0, existing, result_slot)
        return result, result_slot

    return jax.lax.scan(insert_one, stored, (levels, level_scores, extras))


def random_buffers(rng, capacity, count):
    """`count` buffers of random fill (empty, partial, full), scores from a few values (ties), -inf,
    NaN and -0.0 among them, random timestamps, and levels from a small set (duplicates)."""
    values = np.array([NEG, -0.0, 0.0, 0.25, 0.5, 0.5, 1.0, 2.0, np.nan], np.float32)
    sizes = rng.choice([0, 1, capacity // 2, capacity - 1, capacity, capacity], count)
    filled_slots = np.arange(capacity)[None] < sizes[:, None]
    scores = np.where(filled_slots, rng.choice(values, (count, capacity)), NEG).astype(np.float32)
    scores = np.where(filled_slots & (rng.random((count, capacity)) < 0.5), rng.normal(size=(count, capacity)), scores)
    episode_count = rng.integers(0, 500, count)
    timestamps = np.where(filled_slots, rng.integers(0, 500, (count, capacity)) % (episode_count[:, None] + 1), 0)
    ids = np.where(filled_slots[..., None], rng.integers(0, 3, (count, capacity, 2)), 0)
    return buffer.LevelBuffer(levels={"id": jnp.asarray(ids, jnp.int32)}, scores=jnp.asarray(scores, jnp.float32),
                              timestamps=jnp.asarray(timestamps, jnp.int32),
                              extras={"max_return": jnp.asarray(rng.normal(size=(count, capacity)), jnp.float32)},
                              size=jnp.asarray(sizes, jnp.int32), episode_count=jnp.asarray(episode_count, jnp.int32))


def assert_bitwise_equal(ours, reference):
    for a, b in zip(jax.tree.leaves(ours), jax.tree.leaves(reference), strict=True):
        a, b = np.asarray(a), np.asarray(b)
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


@pytest.mark.parametrize("config", [
    settings(capacity=24, staleness_coeff=0.3),
    settings(capacity=24, staleness_coeff=0.0, temperature=0.5),
    settings(capacity=24, staleness_coeff=0.5, prioritization="topk", topk_k=3, duplicate_check=True),
    settings(capacity=24, staleness_coeff=1.0, prioritization="topk", topk_k=1),
], ids=["rank", "rank-t0.5-no-staleness", "topk3-duplicates", "topk1-staleness-only"])
def test_draws_and_inserts_match_recomputing_everything_bit_for_bit(config):
    rng = np.random.default_rng(config.topk_k + int(10 * config.staleness_coeff))
    count, draws, inserts = 32, 40, 40
    stored = random_buffers(rng, config.capacity, count)
    keys = jax.random.split(jax.random.PRNGKey(config.topk_k), count)
    levels = {"id": jnp.asarray(rng.integers(0, 3, (count, inserts, 2)), jnp.int32)}
    new_scores = np.where(rng.random((count, inserts)) < 0.5, rng.normal(size=(count, inserts)),
                          rng.choice(np.array([NEG, -0.0, 0.5, 1.0, 2.0, np.nan]), (count, inserts)))
    new_scores = jnp.asarray(new_scores, jnp.float32)
    extras = {"max_return": jnp.asarray(rng.normal(size=(count, inserts)), jnp.float32)}

    def run(sample_fn, insert_fn):
        def one(stored, key, levels, new_scores, extras):
            drawn, slots = sample_fn(config, stored, key, draws)
            inserted, written = insert_fn(config, drawn, levels, new_scores, extras)
            return drawn, slots, inserted, written
        return jax.jit(jax.vmap(one))(stored, keys, levels, new_scores, extras)

    ours = run(buffer.sample, buffer.insert_batch)
    reference = run(reference_sample, reference_insert_batch)
    assert_bitwise_equal(ours, reference)
    written = np.asarray(ours[3])
    assert (written >= 0).any() and (written == -1).any()  # both outcomes occur
