"""XLand-Minigrid levels: a level is a ruleset in xminigrid's own encoding (paper §7.4 and Appendix B).

A `Level` is `xminigrid.types.RuleSet`, so it is fed to xminigrid's environment as it is:
- `goal` uint8 [5]: goal id, then its arguments (tiles as (tile id, colour id) pairs), zero-padded;
- `rules` uint8 [max_rules, 7]: rule id, input tile(s), produced tile; id 0 (all zeros) is the empty
  rule that pads every ruleset to the same number of rules;
- `init_tiles` uint8 [max_init_tiles, 2]: the objects placed at reset; (0, 0) (xminigrid's EMPTY) pads.

`Params` hold the generator recipe (defaults: the `high-3m` benchmark's) and the episode limit; the
padded shapes follow from the recipe.
"""

from __future__ import annotations

import numpy as np
from flax import struct
from xminigrid.core.constants import NUM_COLORS, Colors, Tiles
from xminigrid.core.goals import MAX_GOAL_ENCODING_LEN
from xminigrid.core.rules import MAX_RULE_ENCODING_LEN
from xminigrid.types import RuleSet

from sfl_cli.errors import SflError

Level = RuleSet
GOAL_LEN, RULE_LEN = MAX_GOAL_ENCODING_LEN, MAX_RULE_ENCODING_LEN  # 5, 7
MAX_CHAIN_DEPTH = 4


@struct.dataclass
class Params:
    """The `high-3m` recipe (chain depth 3, prune probability 0.1, up to 4 distractor rules, 1
    distractor object) and xminigrid's episode limit for 13x13 (3·13·13 steps). All static."""

    chain_depth: int = struct.field(pytree_node=False, default=3)
    prune_prob: float = struct.field(pytree_node=False, default=0.1)
    num_distractor_rules: int = struct.field(pytree_node=False, default=4)
    sample_distractor_rules: bool = struct.field(pytree_node=False, default=True)  # count uniform in 0..N
    num_distractor_objects: int = struct.field(pytree_node=False, default=1)
    max_steps: int = struct.field(pytree_node=False, default=3 * 13 * 13)

    @property
    def max_rules(self) -> int:
        """A full binary chain (2 + 4 + ... rules) plus every distractor rule; at least one slot."""
        return max(1, 2 ** (self.chain_depth + 1) - 2 + self.num_distractor_rules)

    @property
    def max_init_tiles(self) -> int:
        """The inputs of a full chain's last level, the distractor objects, two inputs per distractor rule."""
        return 2 ** (self.chain_depth + 1) + self.num_distractor_objects + 2 * self.num_distractor_rules


def validate(params: Params) -> None:
    if not 0 <= params.chain_depth <= MAX_CHAIN_DEPTH:
        raise SflError(f"chain_depth must be in 0..{MAX_CHAIN_DEPTH}, got {params.chain_depth}")
    if not 0.0 <= params.prune_prob <= 1.0:
        raise SflError(f"prune_prob must be in [0, 1], got {params.prune_prob}")
    if params.num_distractor_rules < 0 or params.num_distractor_objects < 0:
        raise SflError("num_distractor_rules and num_distractor_objects must be non-negative")
    if params.max_steps < 1:
        raise SflError(f"max_steps must be at least 1, got {params.max_steps}")


# --- tile and colour names, and the ruleset in words ----------------------------------------------
TILE_NAMES = {
    Tiles.EMPTY: "empty", Tiles.FLOOR: "floor", Tiles.WALL: "wall", Tiles.BALL: "ball", Tiles.SQUARE: "square",
    Tiles.PYRAMID: "pyramid", Tiles.GOAL: "goal", Tiles.KEY: "key", Tiles.DOOR_LOCKED: "locked door",
    Tiles.DOOR_CLOSED: "closed door", Tiles.DOOR_OPEN: "open door", Tiles.HEX: "hex", Tiles.STAR: "star",
}
COLOR_NAMES = {
    Colors.EMPTY: "", Colors.RED: "red", Colors.GREEN: "green", Colors.BLUE: "blue", Colors.PURPLE: "purple",
    Colors.YELLOW: "yellow", Colors.GREY: "grey", Colors.BLACK: "black", Colors.ORANGE: "orange",
    Colors.WHITE: "white", Colors.BROWN: "brown", Colors.PINK: "pink",
}
DIRECTION_WORDS = ("above", "right of", "below", "left of")  # xminigrid's Up, Right, Down, Left variants

# Goal ids (xminigrid.core.goals.check_goal's order) -> a phrase of its arguments: tiles t0, t1 (pairs
# of values from the first), or raw values v0, v1, ... (positions are (row, column)). Tile-near-direction
# goals hold when tile_b lies in that direction of tile_a.
GOAL_PHRASES = {
    1: "hold {t0}", 2: "stand on {t0}", 3: "agent next to {t0}", 4: "{t0} next to {t1}",
    5: "{t0} at row {v2}, column {v3}", 6: "agent at row {v0}, column {v1}",
    **{7 + i: "{t1} " + word + " {t0}" for i, word in enumerate(DIRECTION_WORDS)},
    **{11 + i: "{t0} " + word + " agent" for i, word in enumerate(DIRECTION_WORDS)},
}
# Rule ids (xminigrid.core.rules.check_rule's order) -> the condition; the produced tile follows "→".
RULE_PHRASES = {
    1: "hold {t0}", 2: "agent next to {t0}", 3: "{t0} next to {t1}",
    **{4 + i: "{t1} " + word + " {t0}" for i, word in enumerate(DIRECTION_WORDS)},
    **{8 + i: "{t0} " + word + " agent" for i, word in enumerate(DIRECTION_WORDS)},
}
TILE_NEAR_RULES = frozenset(range(3, 8))  # rules with two input tiles (the rest have one)


def tile_name(tile: int, color: int) -> str:
    if tile == Tiles.FLOOR:
        return "nothing" if color == Colors.BLACK else f"{COLOR_NAMES[color]} floor"
    return f"{COLOR_NAMES.get(color, f'colour {color}')} {TILE_NAMES.get(tile, f'tile {tile}')}".strip()


def _args(encoding) -> dict:
    values = [int(v) for v in encoding[1:]]
    tiles = {f"t{i}": tile_name(values[2 * i], values[2 * i + 1]) for i in range(len(values) // 2)}
    return {**tiles, **{f"v{i}": value for i, value in enumerate(values)}}


def goal_text(goal) -> str:
    goal_id = int(goal[0])
    if goal_id not in GOAL_PHRASES:
        return "no goal" if goal_id == 0 else f"unknown goal {goal_id}"
    return GOAL_PHRASES[goal_id].format(**_args(goal))


def rule_text(rule) -> str:
    rule_id = int(rule[0])
    if rule_id not in RULE_PHRASES:
        return f"unknown rule {rule_id}"
    produced = rule[5:7] if rule_id in TILE_NEAR_RULES else rule[3:5]
    return f"{RULE_PHRASES[rule_id].format(**_args(rule))} → {tile_name(int(produced[0]), int(produced[1]))}"


def level_to_text(level: Level) -> str:
    """The ruleset in words: the goal, each non-empty rule, and the objects placed at reset."""
    goal, rules, tiles = (np.asarray(x) for x in (level.goal, level.rules, level.init_tiles))
    lines = [f"goal: {goal_text(goal)}"]
    active = [rule for rule in rules if rule[0] != 0]
    lines.append("rules:" if active else "rules: none")
    lines += [f"  {i}. {rule_text(rule)}" for i, rule in enumerate(active, 1)]
    objects = [tile_name(int(t), int(c)) for t, c in tiles if t != Tiles.EMPTY]
    lines.append(f"objects: {', '.join(objects) if objects else 'none'}")
    return "\n".join(lines)


def tile_index(tile, color):
    """The tile's index in xminigrid's TILES_REGISTRY layout, tile * NUM_COLORS + colour."""
    return tile * NUM_COLORS + color
