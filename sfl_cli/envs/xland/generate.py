"""Rulesets drawn with the recipe of xminigrid's benchmark generator (upstream scripts/ruleset_generator.py,
paper §7.4 and Appendix B), in JAX: one ruleset per key, jit- and vmap-able, so training can draw fresh rulesets.

The recipe: a goal, then a chain of `chain_depth` levels of rules grown as a binary tree from the goal's
tiles (each tile is pruned, i.e. placed as an initial object, with probability `prune_prob`, or else
produced by a new rule whose inputs are the tiles of the next level; the inputs of the last level are
initial objects), then `num_distractor_objects` objects no chain rule uses, then distractor rules (their
number uniform in 0..`num_distractor_rules`), whose inputs are initial objects and whose products are
tiles the chain does not use. Tiles in a chain are new: each rule's inputs avoid every tile used so far.

The upstream script walks this tree with Python lists; here every list has its full-tree size (level
l of the chain holds at most 2^(l+1) tiles) and a count, the walk is one scan over those slots, and
"a uniform choice from the allowed tiles minus the used ones" is one uniform number and a cumulative
sum over a mask of the recipe's 71 tiles. The visiting order (last tile first, as upstream pops its
list), and so the order of rules and objects, is upstream's. (Upstream's rejection of duplicate rulesets never fires, its
loop condition being inverted, so there is none here either.)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from xminigrid.core.constants import NUM_COLORS, NUM_TILES, Colors, Tiles

from sfl_cli.envs.xland.level import (
    RULE_LEN,
    TILE_NEAR_RULES,
    Level,
    Params,
    tile_index,
)

NUM_REGISTRY = NUM_TILES * NUM_COLORS  # 156 (tile, colour) pairs in xminigrid's registry
RECIPE_COLORS = (Colors.RED, Colors.GREEN, Colors.BLUE, Colors.PURPLE, Colors.YELLOW, Colors.GREY, Colors.WHITE,
                 Colors.BROWN, Colors.PINK, Colors.ORANGE)
PICKABLE_OBJECTS = (Tiles.BALL, Tiles.SQUARE, Tiles.PYRAMID, Tiles.KEY, Tiles.STAR, Tiles.HEX)
# The 71 tiles the recipe uses, numbered compactly (choices scan masks over these, not the registry):
# 0..59 pickable objects, 60..69 goal tiles (each in the 10 recipe colours), 70 the black floor.
RECIPE_TILES = np.array([(tile, color) for tile in PICKABLE_OBJECTS + (Tiles.GOAL,) for color in RECIPE_COLORS]
                        + [(Tiles.FLOOR, Colors.BLACK)], dtype=np.uint8)
NUM_RECIPE_TILES = len(RECIPE_TILES)
_numbers = np.arange(NUM_RECIPE_TILES)
# Upstream's tile lists: HOLD_TILES = NEAR_TILES_RHS (pickable objects), NEAR_TILES_LHS (those and goal
# tiles), PROD_TILES (pickable objects and the black floor, i.e. "the tile disappears").
HOLD = _numbers < 60
NEAR_LHS = _numbers < 70
NEAR_RHS = HOLD
PRODUCTS = HOLD | (_numbers == 70)

# Upstream draws a goal (and a rule) kind uniformly from 11: hold, agent-near and its 4 directions,
# tile-near and its 4 directions; these are the xminigrid ids of those kinds, in upstream's order.
GOAL_IDS = np.array([1, 3, 11, 13, 14, 12, 4, 7, 9, 10, 8], dtype=np.int32)
RULE_IDS = np.array([1, 2, 8, 10, 11, 9, 3, 4, 6, 7, 5], dtype=np.int32)
NUM_KINDS = 11
FIRST_TWO_TILE_KIND = 6  # kinds 6..10 take two tiles


def _pair(number):
    """Recipe tile number -> uint8 [2] (tile, colour)."""
    return jnp.asarray(RECIPE_TILES)[number]


def _one_hot(number, on=True, size=NUM_RECIPE_TILES):
    return (jnp.arange(size) == number) & on


def _put(array, position, value, on):
    """array[position] = value where `on` (a select, not a scatter: cheap under vmap)."""
    hit = (jnp.arange(array.shape[0]) == position) & on
    return jnp.where(hit.reshape(hit.shape + (1,) * (array.ndim - 1)), value, array)


def _append(array, count, value, on):
    """array[count] = value where `on`; -> (array, count + on)."""
    return _put(array, count, value, on), count + on.astype(jnp.int32)


def _choice(u, mask):
    """The index of a uniformly random True entry of `mask`, from one uniform draw u in [0, 1)."""
    count = jnp.sum(mask, dtype=jnp.int32)
    k = jnp.minimum((u * count).astype(jnp.int32), count - 1)
    return jnp.argmax(jnp.cumsum(mask, dtype=jnp.int32) > k).astype(jnp.int32)


def _kind(u):
    return jnp.minimum((u * NUM_KINDS).astype(jnp.int32), NUM_KINDS - 1)


def _sample_goal(u):
    """u: 3 uniforms (kind, tile a, tile b)."""
    kind = _kind(u[0])
    two = kind >= FIRST_TWO_TILE_KIND
    tile_a = _choice(u[1], jnp.where(kind == 0, jnp.asarray(HOLD), jnp.asarray(NEAR_LHS)))
    tile_b = _choice(u[2], jnp.asarray(NEAR_RHS))
    b = jnp.where(two, _pair(tile_b), jnp.zeros(2, jnp.uint8))
    encoding = jnp.concatenate([jnp.asarray(GOAL_IDS)[kind][None].astype(jnp.uint8), _pair(tile_a), b])
    return encoding, tile_a, tile_b, two


def _sample_rule(u, product, used):
    """u: 3 uniforms (kind, tile a, tile b). A rule producing `product` whose inputs avoid `used`
    -> (encoding uint8 [7], input a, input b, two inputs)."""
    kind = _kind(u[0])
    two = kind >= FIRST_TWO_TILE_KIND
    tile_a = _choice(u[1], jnp.where(two, jnp.asarray(NEAR_LHS), jnp.asarray(HOLD)) & ~used)
    tile_b = _choice(u[2], jnp.asarray(NEAR_RHS) & ~used)
    rule_id = jnp.asarray(RULE_IDS)[kind][None].astype(jnp.uint8)
    zeros = jnp.zeros(2, jnp.uint8)
    one_input = jnp.concatenate([rule_id, _pair(tile_a), _pair(product), zeros])
    two_inputs = jnp.concatenate([rule_id, _pair(tile_a), _pair(tile_b), _pair(product)])
    return jnp.where(two, two_inputs, one_input), tile_a, tile_b, two


def _chain_schedule(depth: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per slot of the chain walk: its place k in its level, whether it opens a level, whether that
    level is the last."""
    levels = [(level, k) for level in range(depth) for k in range(2 ** (level + 1))]
    place = np.array([k for _, k in levels], dtype=np.int32)
    return place, place == 0, np.array([level == depth - 1 for level, _ in levels], dtype=bool)


def sample_level(key, params: Params) -> Level:
    """One ruleset of the recipe in `params`, from `key` alone. All its randomness is one vector of
    uniforms (one threefry call), consumed in a fixed layout: 3 for the goal, 4 per chain slot (prune,
    rule kind, two tiles), 1 per distractor object, 1 for the distractor count, 4 per distractor rule."""
    depth = params.chain_depth
    place, opens_level, last_level = _chain_schedule(depth)
    num_slots, num_objects_drawn, num_distractors = len(place), params.num_distractor_objects, params.num_distractor_rules
    sizes = [3, 4 * num_slots, num_objects_drawn, 1, 4 * num_distractors]
    u_goal, u_chain, u_objects, u_count, u_distractors = jnp.split(
        jax.random.uniform(key, (sum(sizes),)), np.cumsum(sizes)[:-1])
    rules = jnp.zeros((params.max_rules, RULE_LEN), jnp.uint8)
    objects = jnp.zeros((params.max_init_tiles, 2), jnp.uint8)
    num_rules, num_objects = jnp.int32(0), jnp.int32(0)

    goal, tile_a, tile_b, two = _sample_goal(u_goal)
    used = _one_hot(tile_a) | _one_hot(tile_b, two)
    if depth == 0:  # no rules: the goal's tiles are the objects
        objects, num_objects = _append(objects, num_objects, _pair(tile_a), jnp.bool_(True))
        objects, num_objects = _append(objects, num_objects, _pair(tile_b), two)
    else:
        capacity = 2 ** (depth + 1)  # the most tiles a level's list (or the next one) can hold
        goal_tiles = jnp.zeros(capacity, jnp.int32).at[0].set(tile_a).at[1].set(tile_b)

        def visit(carry, slot):
            """One tile of the current level, last first (upstream pops its list): prune it or add a rule."""
            used, rules, num_rules, objects, num_objects, chain, count, upcoming, upcoming_count = carry
            place, opens_level, last_level, u = slot
            chain, count = jnp.where(opens_level, upcoming, chain), jnp.where(opens_level, upcoming_count, count)
            upcoming, upcoming_count = jnp.where(opens_level, 0, upcoming), jnp.where(opens_level, 0, upcoming_count)
            active = place < count
            product = chain[jnp.maximum(count - 1 - place, 0)]
            expand = active & (u[0] >= params.prune_prob)  # upstream prunes when random() < prune_prob
            objects, num_objects = _append(objects, num_objects, _pair(product), active & ~expand)
            encoding, tile_a, tile_b, two = _sample_rule(u[1:], product, used)
            rules, num_rules = _append(rules, num_rules, encoding, expand)
            used = used | _one_hot(tile_a, expand) | _one_hot(tile_b, expand & two)
            upcoming, upcoming_count = _append(upcoming, upcoming_count, tile_a, expand)
            upcoming, upcoming_count = _append(upcoming, upcoming_count, tile_b, expand & two)
            objects, num_objects = _append(objects, num_objects, _pair(tile_a), expand & last_level)
            objects, num_objects = _append(objects, num_objects, _pair(tile_b), expand & two & last_level)
            return (used, rules, num_rules, objects, num_objects, chain, count, upcoming, upcoming_count), None

        slots = (place, opens_level, last_level, u_chain.reshape(num_slots, 4))
        carry = (used, rules, num_rules, objects, num_objects, goal_tiles, jnp.int32(0), goal_tiles,
                 1 + two.astype(jnp.int32))
        (used, rules, num_rules, objects, num_objects, *_), _ = jax.lax.scan(visit, carry, slots)

    # distractor objects: upstream's random.choices, i.e. with replacement, from tiles the chain does not use
    for u in u_objects:
        objects, num_objects = _append(objects, num_objects, _pair(_choice(u, jnp.asarray(NEAR_LHS) & ~used)),
                                       jnp.bool_(True))

    # distractor rules: dead ends, products the chain never needs, inputs from all tiles
    count = (jnp.minimum((u_count[0] * (num_distractors + 1)).astype(jnp.int32), num_distractors)
             if params.sample_distractor_rules else num_distractors)
    for j, u in enumerate(u_distractors.reshape(num_distractors, 4)):
        active = j < count
        product = _choice(u[0], jnp.asarray(PRODUCTS) & ~used)
        encoding, tile_a, tile_b, two = _sample_rule(u[1:], product, jnp.zeros(NUM_RECIPE_TILES, bool))
        rules, num_rules = _append(rules, num_rules, encoding, active)
        objects, num_objects = _append(objects, num_objects, _pair(tile_a), active)
        objects, num_objects = _append(objects, num_objects, _pair(tile_b), active & two)
    return Level(goal=goal, rules=rules, init_tiles=objects)


# --- what a ruleset holds -------------------------------------------------------------------------
GOAL_TWO_TILES = (4, 7, 8, 9, 10)  # tile-near goals
GOAL_NO_TILE = (0, 6)  # empty, agent-on-position


def metrics(level: Level, params: Params) -> dict:
    """num_rules (non-empty), chain_depth (levels of the rule chain leading to the goal: layer 0
    produces a goal tile, layer l+1 an input of layer l), num_distractor_rules (rules off that chain)
    and num_objects (non-empty initial tiles). Works on any ruleset, not only generated ones."""
    rules = level.rules.astype(jnp.int32)
    ids = rules[:, 0]
    two = jnp.isin(ids, jnp.asarray(sorted(TILE_NEAR_RULES)))
    inputs_a = tile_index(rules[:, 1], rules[:, 2])
    third_fourth = tile_index(rules[:, 3], rules[:, 4])  # a two-input rule's input b, else the product
    inputs_b = jnp.where(two, third_fourth, -1)
    products = jnp.where(two, tile_index(rules[:, 5], rules[:, 6]), third_fourth)
    goal = level.goal.astype(jnp.int32)
    has_tile = ~jnp.isin(goal[0], jnp.asarray(GOAL_NO_TILE))
    wanted = _one_hot(tile_index(goal[1], goal[2]), has_tile, NUM_REGISTRY)
    wanted = wanted | _one_hot(tile_index(goal[3], goal[4]), jnp.isin(goal[0], jnp.asarray(GOAL_TWO_TILES)),
                               NUM_REGISTRY)

    def layer(_, carry):
        wanted, on_chain, depth = carry
        producing = (ids != 0) & ~on_chain & wanted[products]
        registry = jnp.arange(NUM_REGISTRY)
        wanted = jnp.any(((registry == inputs_a[:, None]) | (registry == inputs_b[:, None])) & producing[:, None],
                         axis=0)
        return wanted, on_chain | producing, depth + jnp.any(producing)

    on_chain = jnp.zeros(ids.shape, bool)
    _, on_chain, depth = jax.lax.fori_loop(0, ids.shape[0], layer, (wanted, on_chain, jnp.int32(0)))
    num_rules = jnp.sum(ids != 0, dtype=jnp.int32)
    return {
        "num_rules": num_rules,
        "chain_depth": depth,
        "num_distractor_rules": num_rules - jnp.sum(on_chain, dtype=jnp.int32),
        "num_objects": jnp.sum(level.init_tiles[:, 0] != Tiles.EMPTY, dtype=jnp.int32),
    }
