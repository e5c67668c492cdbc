"""A line-by-line pure-Python port of xminigrid's benchmark generator (upstream scripts/ruleset_generator.py,
which the wheel does not ship): the reference that tests compare our JAX sampler's statistics with, and
that benchmarks/bench_xland.py times it against.

`sample_ruleset` follows upstream's `sample_ruleset` with plain tuples for tiles and xminigrid ids for
goal and rule kinds; `upstream_loop` adds what upstream's main loop does per ruleset (build xminigrid's
goal and rule objects from jnp arrays, encode them once for the duplicate check and once for storage),
which is where upstream spends its time.
"""

from __future__ import annotations

import random
from itertools import product

import jax.numpy as jnp
import numpy as np
from xminigrid.core import goals as xgoals
from xminigrid.core import rules as xrules
from xminigrid.core.constants import Colors, Tiles

from sfl_cli.envs.xland.generate import GOAL_IDS, RULE_IDS
from sfl_cli.envs.xland.level import GOAL_LEN, RULE_LEN, Params

COLORS = [Colors.RED, Colors.GREEN, Colors.BLUE, Colors.PURPLE, Colors.YELLOW, Colors.GREY, Colors.WHITE,
          Colors.BROWN, Colors.PINK, Colors.ORANGE]
NEAR_TILES_LHS = list(product([Tiles.BALL, Tiles.SQUARE, Tiles.PYRAMID, Tiles.KEY, Tiles.STAR, Tiles.HEX, Tiles.GOAL],
                              COLORS))
NEAR_TILES_RHS = list(product([Tiles.BALL, Tiles.SQUARE, Tiles.PYRAMID, Tiles.KEY, Tiles.STAR, Tiles.HEX], COLORS))
HOLD_TILES = NEAR_TILES_RHS
PROD_TILES = NEAR_TILES_RHS + [(Tiles.FLOOR, Colors.BLACK)]


def diff(first, second):
    return sorted(set(first) - set(second))  # upstream: list(set(...)); sorted only fixes the order


def sample_goal(rng: random.Random):
    kind = rng.randint(0, 10)
    if kind == 0:
        tiles = (rng.choice(HOLD_TILES),)
    elif kind <= 5:
        tiles = (rng.choice(NEAR_TILES_LHS),)
    else:
        tiles = (rng.choice(NEAR_TILES_LHS), rng.choice(NEAR_TILES_RHS))
    return (int(GOAL_IDS[kind]), tiles), tiles


def sample_rule(rng: random.Random, prod_tile, used_tiles):
    kind = rng.randint(0, 10)
    if kind <= 5:
        tiles = (rng.choice(diff(HOLD_TILES, used_tiles)),)
    else:
        tiles = (rng.choice(diff(NEAR_TILES_LHS, used_tiles)), rng.choice(diff(NEAR_TILES_RHS, used_tiles)))
    return (int(RULE_IDS[kind]), tiles, prod_tile), tiles


def sample_ruleset(rng: random.Random, params: Params) -> dict:
    """{"goal": (id, tiles), "rules": [(id, input tiles, product)], "init_tiles": [tile]}."""
    used_tiles, chain_tiles, rules, init_tiles = [], [], [], []
    goal, goal_tiles = sample_goal(rng)
    used_tiles.extend(goal_tiles)
    chain_tiles.extend(goal_tiles)
    num_levels = params.chain_depth
    if num_levels == 0:
        init_tiles.extend(goal_tiles)
    for level in range(num_levels):
        next_chain_tiles = []
        while chain_tiles:
            prod_tile = chain_tiles.pop()
            if rng.random() < params.prune_prob:
                init_tiles.append(prod_tile)
                continue
            rule, rule_tiles = sample_rule(rng, prod_tile, used_tiles)
            used_tiles.extend(rule_tiles)
            next_chain_tiles.extend(rule_tiles)
            rules.append(rule)
            if level == num_levels - 1:
                init_tiles.extend(rule_tiles)
        chain_tiles = next_chain_tiles
    init_tiles.extend(rng.choices(diff(NEAR_TILES_LHS, used_tiles), k=params.num_distractor_objects))
    num_distractor_rules = params.num_distractor_rules
    if params.sample_distractor_rules:
        num_distractor_rules = rng.randint(0, num_distractor_rules)
    for _ in range(num_distractor_rules):
        prod_tile = rng.choice(diff(PROD_TILES, used_tiles))
        rule, rule_tiles = sample_rule(rng, prod_tile, used_tiles=[])
        rules.append(rule)
        init_tiles.extend(rule_tiles)
    return {"goal": goal, "rules": rules, "init_tiles": init_tiles, "num_distractor_rules": num_distractor_rules}


def to_arrays(ruleset: dict, params: Params) -> dict:
    """xminigrid's encoding, padded to `params`' shapes (numpy uint8)."""
    goal_id, goal_tiles = ruleset["goal"]
    goal = np.zeros(GOAL_LEN, np.uint8)
    goal[: 1 + 2 * len(goal_tiles)] = [goal_id, *[v for tile in goal_tiles for v in tile]]
    rules = np.zeros((params.max_rules, RULE_LEN), np.uint8)
    for row, (rule_id, tiles, prod) in enumerate(ruleset["rules"]):
        values = [rule_id, *[v for tile in (*tiles, prod) for v in tile]]
        rules[row, : len(values)] = values
    init_tiles = np.zeros((params.max_init_tiles, 2), np.uint8)
    init_tiles[: len(ruleset["init_tiles"])] = ruleset["init_tiles"]
    return {"goal": goal, "rules": rules, "init_tiles": init_tiles}


GOAL_CLASSES = {1: xgoals.AgentHoldGoal, 3: xgoals.AgentNearGoal, 11: xgoals.AgentNearUpGoal,
                12: xgoals.AgentNearRightGoal, 13: xgoals.AgentNearDownGoal, 14: xgoals.AgentNearLeftGoal,
                4: xgoals.TileNearGoal, 7: xgoals.TileNearUpGoal, 8: xgoals.TileNearRightGoal,
                9: xgoals.TileNearDownGoal, 10: xgoals.TileNearLeftGoal}
RULE_CLASSES = {1: xrules.AgentHoldRule, 2: xrules.AgentNearRule, 8: xrules.AgentNearUpRule,
                9: xrules.AgentNearRightRule, 10: xrules.AgentNearDownRule, 11: xrules.AgentNearLeftRule,
                3: xrules.TileNearRule, 4: xrules.TileNearUpRule, 5: xrules.TileNearRightRule,
                6: xrules.TileNearDownRule, 7: xrules.TileNearLeftRule}


def xminigrid_objects(ruleset: dict):
    """The goal and rule objects of xminigrid that upstream builds while sampling."""
    goal_id, tiles = ruleset["goal"]
    names = ("tile",) if len(tiles) == 1 else ("tile_a", "tile_b")
    goal = GOAL_CLASSES[goal_id](**{n: jnp.array(t) for n, t in zip(names, tiles)})
    rules = []
    for rule_id, tiles, prod in ruleset["rules"]:
        names = ("tile",) if len(tiles) == 1 else ("tile_a", "tile_b")
        rules.append(RULE_CLASSES[rule_id](**{n: jnp.array(t) for n, t in zip(names, tiles)}, prod_tile=jnp.array(prod)))
    return goal, rules or [xrules.EmptyRule()]


def upstream_loop(num_rulesets: int, seed: int, params: Params) -> list[dict]:
    """Upstream's main loop: sample, build xminigrid objects, encode for the duplicate check and for storage."""
    rng = random.Random(seed)
    seen, stored = set(), []
    for _ in range(num_rulesets):
        ruleset = sample_ruleset(rng, params)
        goal, rules = xminigrid_objects(ruleset)
        seen.add(tuple(jnp.concatenate([goal.encode(), *[r.encode() for r in rules]]).tolist()))
        stored.append({"goal": goal.encode(), "rules": jnp.vstack([r.encode() for r in rules]),
                       "init_tiles": jnp.array(ruleset["init_tiles"], dtype=jnp.uint8)})
    return stored
