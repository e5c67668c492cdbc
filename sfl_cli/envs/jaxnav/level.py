"""JaxNav levels: the pytree, the published parameters, the hand-designed test maps and the Arrow
columns (paper §3 and Appendix A; docs/python-api.md).

Geometry: 1 m cells, positions in metres with the origin at the outer corner of cell (0, 0), so the
centre of cell (x, y) is (x + 0.5, y + 0.5); the occupancy grid is indexed [y, x].

A `Level` has a fixed shape set by the params: an occupancy grid of `height` x `width` and
`num_agents` agent slots. Smaller maps are padded with walls (the real size is kept in
`map_height`/`map_width`); levels with fewer agents than slots (the test maps have 1 to 10) keep
their real count in `num_agents` and the remaining slots are inactive: they never move, are
invisible to LiDAR and collisions, get reward 0 and count as done.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pyarrow as pa
from flax import struct

from sfl_cli.envs import base
from sfl_cli.errors import SflError


@struct.dataclass
class Params:
    """The published JaxNav settings (paper §3 and Appendix A). All static: they fix shapes or are constants."""

    height: int = struct.field(pytree_node=False, default=11)  # grid cells, wall border included
    width: int = struct.field(pytree_node=False, default=11)
    num_agents: int = struct.field(pytree_node=False, default=1)
    fill: float = struct.field(pytree_node=False, default=0.6)  # maximum wall fill of the interior cells
    num_beams: int = struct.field(pytree_node=False, default=200)  # over the full 360 degrees
    max_range: float = struct.field(pytree_node=False, default=6.0)  # metres
    min_range: float = struct.field(pytree_node=False, default=0.0)
    range_resolution: float = struct.field(pytree_node=False, default=0.05)  # readings are multiples
    dt: float = struct.field(pytree_node=False, default=0.1)  # seconds per step
    max_steps: int = struct.field(pytree_node=False, default=500)
    max_v: float = struct.field(pytree_node=False, default=1.0)  # m/s; v is clipped to [0, max_v]
    max_w: float = struct.field(pytree_node=False, default=0.6)  # rad/s; w to [-max_w, max_w]
    max_v_acc: float = struct.field(pytree_node=False, default=1.0)  # m/s^2
    max_w_acc: float = struct.field(pytree_node=False, default=1.0)  # rad/s^2
    robot_side: float = struct.field(pytree_node=False, default=0.5)  # metres, a square robot
    goal_radius: float = struct.field(pytree_node=False, default=0.3)
    progress_weight: float = struct.field(pytree_node=False, default=0.25)
    goal_reward: float = struct.field(pytree_node=False, default=4.0)
    collision_reward: float = struct.field(pytree_node=False, default=-4.0)
    time_reward: float = struct.field(pytree_node=False, default=-0.01)
    lidar_reward: float = struct.field(pytree_node=False, default=-0.1)
    lidar_threshold: float = struct.field(pytree_node=False, default=0.4)  # any beam <= this
    team_lambda: float = struct.field(pytree_node=False, default=0.5)  # r_i <- λ r_i + (1-λ) mean r


@struct.dataclass
class MultiParams(Params):
    """The multi-agent preset: 4 robots, everything else as the single-agent one."""

    num_agents: int = struct.field(pytree_node=False, default=4)


def max_walls(params: Params) -> int:
    """Random levels have uniformly {0, ..., max_walls - 1} obstacle cells (0 if the fill allows none)."""
    return math.floor(params.fill * (params.height - 2) * (params.width - 2))


@struct.dataclass
class Level:
    occupancy: jax.Array  # bool [height, width], [y, x]; True = wall (padding included)
    map_height: jax.Array  # int32 [], the real map's size inside the padding
    map_width: jax.Array  # int32 []
    num_agents: jax.Array  # int32 [], agents 0..num_agents-1 are active
    start_pos: jax.Array  # float32 [A, 2], (x, y) metres
    start_theta: jax.Array  # float32 [A], radians
    goal_pos: jax.Array  # float32 [A, 2]


def active_mask(level_or_state, params: Params) -> jax.Array:
    return jnp.arange(params.num_agents) < level_or_state.num_agents


def make_level(occupancy, start_pos, start_theta, goal_pos, params: Params) -> Level:
    """A level from numpy inputs of its real size, padded to the params' shape (walls, inactive agents)."""
    occupancy = np.asarray(occupancy, dtype=bool)
    start_pos = np.asarray(start_pos, dtype=np.float32).reshape(-1, 2)
    start_theta = np.asarray(start_theta, dtype=np.float32).reshape(-1)
    goal_pos = np.asarray(goal_pos, dtype=np.float32).reshape(-1, 2)
    height, width = occupancy.shape
    n = len(start_pos)
    if height > params.height or width > params.width:
        raise SflError(f"a {height}x{width} map does not fit the {params.height}x{params.width} grid of the params")
    if not 1 <= n <= params.num_agents or len(start_theta) != n or len(goal_pos) != n:
        raise SflError(f"a level needs 1 to {params.num_agents} agents with one start, heading and goal each, got {n}")
    padded = np.ones((params.height, params.width), dtype=bool)
    padded[:height, :width] = occupancy
    slots = params.num_agents
    return Level(
        occupancy=jnp.asarray(padded),
        map_height=jnp.int32(height),
        map_width=jnp.int32(width),
        num_agents=jnp.int32(n),
        start_pos=jnp.asarray(np.pad(start_pos, ((0, slots - n), (0, 0)))),
        start_theta=jnp.asarray(np.pad(start_theta, (0, slots - n))),
        goal_pos=jnp.asarray(np.pad(goal_pos, ((0, slots - n), (0, 0)))),
    )


def stack_levels(levels: list[Level]) -> Level:
    return jax.tree.map(lambda *leaves: np.stack([np.asarray(leaf) for leaf in leaves]), *levels)


# --- the hand-designed test maps (levels/jaxnav_test_maps.json) ----------------------------------
@dataclasses.dataclass
class TestMap:
    name: str
    occupancy: np.ndarray  # bool [h, w]
    start: np.ndarray  # float32 [n, 3], (x, y, heading)
    goal: np.ndarray  # float32 [n, 2]
    collections: list[str]


def read_test_maps(path) -> list[TestMap]:
    """Every case of the JSON file, in file order, with the named collections it belongs to."""
    try:
        data = json.loads(Path(path).read_text())
        collections = data.get("collections", {})
        maps = []
        for name, case in data["cases"].items():
            occupancy = np.array([[int(cell) for cell in row.split()] for row in case["map"]], dtype=bool)
            start = np.asarray(case["start"], dtype=np.float32).reshape(-1, 3)
            goal = np.asarray(case["goal"], dtype=np.float32)[:, :2]  # a goal's heading is unused
            member = [c for c, names in collections.items() if name in names]
            maps.append(TestMap(name, occupancy, start, goal, member))
    except (OSError, ValueError, KeyError, TypeError, IndexError) as error:
        raise SflError(f"cannot read JaxNav test maps from {path}: {error}")
    return maps


def test_map_params(maps: list[TestMap], base_params: Params) -> Params:
    """`base_params` with the grid and agent slots grown to hold every one of `maps`."""
    return base_params.replace(
        height=max(base_params.height, *(m.occupancy.shape[0] for m in maps)),
        width=max(base_params.width, *(m.occupancy.shape[1] for m in maps)),
        num_agents=max(base_params.num_agents, *(len(m.start) for m in maps)),
    )


def test_map_levels(maps: list[TestMap], params: Params) -> Level:
    """The maps as one batched Level (numpy leaves) padded to the params' shape."""
    return stack_levels([make_level(m.occupancy, m.start[:, :2], m.start[:, 2], m.goal, params) for m in maps])


# --- Arrow columns (docs/python-api.md): the real map and the real agents only, so rows have varying lengths ----
LEVEL_COLUMNS = ["map", "map_height", "map_width", "num_agents", "start_pos", "start_theta", "goal_pos"]


def levels_to_columns(levels: Level) -> dict[str, pa.Array]:
    levels = jax.tree.map(np.asarray, levels)
    heights, widths, counts = levels.map_height, levels.map_width, levels.num_agents
    rows = range(len(heights))
    return {
        "map": _ragged([levels.occupancy[i, : heights[i], : widths[i]] for i in rows], pa.bool_()),
        "map_height": pa.array(heights.astype(np.int32)),
        "map_width": pa.array(widths.astype(np.int32)),
        "num_agents": pa.array(counts.astype(np.int32)),
        "start_pos": _ragged([levels.start_pos[i, : counts[i]] for i in rows], pa.float32()),
        "start_theta": _ragged([levels.start_theta[i, : counts[i]] for i in rows], pa.float32()),
        "goal_pos": _ragged([levels.goal_pos[i, : counts[i]] for i in rows], pa.float32()),
    }


def levels_from_columns(table: pa.Table, params: Params) -> Level:
    """Inverse of `levels_to_columns`, padded to the params' shape; SflError on a bad column or a
    level that does not fit the params."""
    heights = base.read_scalar_column(table, "map_height", np.int32)
    widths = base.read_scalar_column(table, "map_width", np.int32)
    counts = base.read_scalar_column(table, "num_agents", np.int32)
    for name, values, limit in (("map_height", heights, params.height), ("map_width", widths, params.width),
                                ("num_agents", counts, params.num_agents)):
        bad = np.flatnonzero((values < 1) | (values > limit))
        if len(bad):
            raise SflError(f"column {name!r}: row {bad[0]} has {values[bad[0]]}, outside [1, {limit}] of the params")
    maps = _read_ragged(table, "map", heights * widths, bool)
    start_pos = _read_ragged(table, "start_pos", 2 * counts, np.float32)
    start_theta = _read_ragged(table, "start_theta", counts, np.float32)
    goal_pos = _read_ragged(table, "goal_pos", 2 * counts, np.float32)
    n, slots = len(heights), params.num_agents
    occupancy = np.ones((n, params.height, params.width), dtype=bool)
    start = np.zeros((n, slots, 2), dtype=np.float32)
    theta = np.zeros((n, slots), dtype=np.float32)
    goal = np.zeros((n, slots, 2), dtype=np.float32)
    for i in range(n):
        occupancy[i, : heights[i], : widths[i]] = maps[i].reshape(heights[i], widths[i])
        start[i, : counts[i]] = start_pos[i].reshape(-1, 2)
        theta[i, : counts[i]] = start_theta[i]
        goal[i, : counts[i]] = goal_pos[i].reshape(-1, 2)
    return Level(occupancy=occupancy, map_height=heights, map_width=widths, num_agents=counts,
                 start_pos=start, start_theta=theta, goal_pos=goal)


def _ragged(rows: list[np.ndarray], value_type: pa.DataType) -> pa.Array:
    """One list<value_type> row per array (flattened row-major)."""
    lengths = np.array([row.size for row in rows], dtype=np.int32)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32)
    values = np.concatenate([row.reshape(-1) for row in rows]) if rows else np.zeros(0)
    return pa.ListArray.from_arrays(pa.array(offsets), pa.array(values, type=value_type))


def _read_ragged(table: pa.Table, name: str, lengths: np.ndarray, dtype) -> list[np.ndarray]:
    """A list column whose row i has lengths[i] values -> list of 1-D arrays; SflError otherwise."""
    if name not in table.column_names:
        raise SflError(f"level set has no column {name!r} (columns: {', '.join(table.column_names)})")
    column = table.column(name).combine_chunks()
    if not (pa.types.is_list(column.type) or pa.types.is_large_list(column.type)):
        raise SflError(f"column {name!r} should be a list column, found {column.type}")
    if column.null_count:
        raise SflError(f"column {name!r} has {column.null_count} missing values")
    found = column.value_lengths().to_numpy(zero_copy_only=False)
    bad = np.flatnonzero(found != lengths)
    if len(bad):
        raise SflError(f"column {name!r}: row {bad[0]} has {found[bad[0]]} values, expected {lengths[bad[0]]}")
    values = column.flatten().to_numpy(zero_copy_only=False).astype(dtype)
    return np.split(values, np.cumsum(lengths)[:-1])
