"""Minigrid maze levels: the pytree, the published parameters, and the text format (paper Appendix B; JaxUED's maze)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from sfl_cli.errors import SflError

# Directions: 0 right (+x), 1 down (+y), 2 left, 3 up.
DIR_TO_VEC = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]], dtype=np.int32)
DIR_CHARS = ">v<^"


@struct.dataclass
class Params:
    """Published settings of JaxUED's Maze as the paper used it. All static (they fix shapes)."""

    height: int = struct.field(pytree_node=False, default=13)
    width: int = struct.field(pytree_node=False, default=13)
    n_walls: int = struct.field(pytree_node=False, default=60)  # indices drawn with replacement
    max_steps: int = struct.field(pytree_node=False, default=250)


@struct.dataclass
class Level:
    wall_map: jax.Array  # bool [height, width], indexed [y, x]
    agent_pos: jax.Array  # int32 [2], (x, y)
    agent_dir: jax.Array  # int32 [], see DIR_TO_VEC
    goal_pos: jax.Array  # int32 [2], (x, y)


def make_level(wall_map, agent_pos, agent_dir, goal_pos) -> Level:
    return Level(
        wall_map=jnp.asarray(wall_map, dtype=jnp.bool_),
        agent_pos=jnp.asarray(agent_pos, dtype=jnp.int32),
        agent_dir=jnp.asarray(agent_dir, dtype=jnp.int32),
        goal_pos=jnp.asarray(goal_pos, dtype=jnp.int32),
    )


def level_from_text(text: str) -> Level:
    """`#` wall, `.` empty, `G` goal, `>` `v` `<` `^` the agent facing right, down, left, up."""
    rows = [row.strip() for row in text.strip().splitlines() if row.strip()]
    if not rows or any(len(row) != len(rows[0]) for row in rows):
        raise SflError("maze text must be non-empty rows of equal length")
    wall_map = np.zeros((len(rows), len(rows[0])), dtype=bool)
    agents, goals = [], []
    for y, row in enumerate(rows):
        for x, char in enumerate(row):
            if char == "#":
                wall_map[y, x] = True
            elif char == "G":
                goals.append((x, y))
            elif char in DIR_CHARS:
                agents.append((x, y, DIR_CHARS.index(char)))
            elif char != ".":
                raise SflError(f"unexpected character {char!r} at row {y}, column {x} of a maze")
    if len(agents) != 1 or len(goals) != 1:
        raise SflError(f"a maze needs exactly one agent and one goal, found {len(agents)} and {len(goals)}")
    (agent_x, agent_y, agent_dir), goal = agents[0], goals[0]
    return make_level(wall_map, (agent_x, agent_y), agent_dir, goal)


def level_to_text(level: Level) -> str:
    wall_map = np.asarray(level.wall_map)
    grid = np.where(wall_map, "#", ".").astype("<U1")
    goal_x, goal_y = np.asarray(level.goal_pos)
    agent_x, agent_y = np.asarray(level.agent_pos)
    grid[goal_y, goal_x] = "G"
    grid[agent_y, agent_x] = DIR_CHARS[int(level.agent_dir)]
    return "\n".join("".join(row) for row in grid)


def parse_named_levels(text: str) -> tuple[list[str], list[Level]]:
    """The hold-out file format: `name: NAME` lines, each followed by its maze rows; `#`-comment
    lines before the first name are skipped."""
    names, blocks, current = [], [], None
    for line in text.splitlines():
        stripped = line.strip()
        if stripped.startswith("name:"):
            names.append(stripped[len("name:") :].strip())
            current = []
            blocks.append(current)
        elif current is not None and stripped:
            current.append(stripped)
    if not names:
        raise SflError("no 'name: ...' blocks found in the maze file")
    return names, [level_from_text("\n".join(block)) for block in blocks]
