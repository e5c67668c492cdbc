"""Minigrid levels (paper Appendix B; JaxUED's maze) against answers worked out by hand: solvability and shortest paths,
random levels, the mutator, the renderer and the text format.

Levels are written in the text format: `#` wall, `.` empty, `G` goal, `>` `v` `<` `^` the agent facing
right (+x), down (+y), left, up. Rows are y (top first), columns x. Most hand-made levels are small
patterns padded with walls to 13x13 (`pad13`): the border is implicit wall, so padding changes nothing.
"""

from collections import deque

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfl_cli.envs.minigrid import level_from_text, level_to_text, parse_named_levels
from sfl_cli.errors import SflError

from minigrid_support import (  # noqa: E402
    DIRS, FORWARD, HOLDOUT, LEFT, RIGHT, as_np, expected_reward, pad13, play, take,
)


# --------------------------------------------------------------------------------------------------
# 5. Solvability and shortest paths
# --------------------------------------------------------------------------------------------------

SHORTEST = {
    # facing the adjacent goal: one forward
    "adjacent_facing": (pad13(">G"), 1),
    # adjacent behind: two turns and a forward
    "adjacent_behind": (pad13("G>"), 3),
    # adjacent to the side: one turn and a forward
    "adjacent_side": (pad13(">", "G"), 2),
    # straight corridor: 4 forwards to (4, 0), then the bump
    "corridor_straight": (pad13(">....G"), 5),
    # bent corridor: 4 F to (4,0), turn, 2 F to (4,2), turn, 3 F to (1,2), bump = 4+1+2+1+3+1
    "corridor_bent": (pad13(">....", "####.", "G...."), 12),
    # Two routes from (0, 0) facing down to the goal at (4, 3):
    #  staircase east (6 cells): L F F R F L F R F L F R F = 13 actions;
    #  down column 0 and along row 4 (8 cells): F F F F L F F F F L F = 11 actions: fewer turns wins.
    "fewer_turns_longer": (pad13("v..###", ".#..##", ".##..#", ".###G#", ".....#"), 11),
    # the goal walled off
    "walled_off": (pad13(">..#G"), -1),
    # only diagonally adjacent to the agent's region: not 4-connected
    "diagonal_only": (pad13(">#", "#G"), -1),
    # the agent boxed in
    "agent_boxed": (pad13(">#.G"), -1),
}

FEWER_TURNS_ROUTE = [FORWARD] * 4 + [LEFT] + [FORWARD] * 4 + [LEFT, FORWARD]
STAIRCASE_ROUTE = [LEFT, FORWARD, FORWARD, RIGHT, FORWARD, LEFT, FORWARD, RIGHT, FORWARD, LEFT, FORWARD, RIGHT, FORWARD]


@pytest.mark.parametrize("name", list(SHORTEST))
def test_shortest_path_by_hand(minigrid, fns, name):
    _, params = minigrid
    text, length = SHORTEST[name]
    level = level_from_text(text)
    metrics = fns["metrics"](level, params)
    assert int(metrics["shortest_path"]) == length
    assert bool(fns["solvable"](level, params)) == (length >= 0)
    assert int(metrics["n_walls"]) == text.count("#")


def test_hand_routes_reach_the_goal(minigrid, fns):
    """The two routes of `fewer_turns_longer`, played out: the goal is bumped on their last action."""
    _, params = minigrid
    level = level_from_text(SHORTEST["fewer_turns_longer"][0])
    for route in (FEWER_TURNS_ROUTE, STAIRCASE_ROUTE):
        _, steps = play(fns, params, level, route)
        assert [bool(s[3]) for s in steps] == [False] * (len(route) - 1) + [True]
        assert bool(steps[-1][4]["success"])
        assert float(steps[-1][2]) == pytest.approx(expected_reward(len(route) - 1), abs=1e-6)


def test_removing_the_wall_makes_it_solvable(minigrid, fns):
    _, params = minigrid
    level = level_from_text(pad13(">...G"))
    assert bool(fns["solvable"](level, params))
    assert int(fns["metrics"](level, params)["shortest_path"]) == 4


def python_shortest_path(wall_map, agent_pos, agent_dir, goal_pos):
    """BFS over (x, y, dir): fewest actions until a forward bumps the goal; -1 if never."""
    height, width = wall_map.shape
    goal = (int(goal_pos[0]), int(goal_pos[1]))
    start = (int(agent_pos[0]), int(agent_pos[1]), int(agent_dir))
    dist = {start: 0}
    queue = deque([start])
    while queue:
        x, y, d = queue.popleft()
        n = dist[(x, y, d)]
        nx, ny = x + DIRS[d][0], y + DIRS[d][1]
        if (nx, ny) == goal:
            return n + 1
        successors = [(x, y, (d + 1) % 4), (x, y, (d - 1) % 4)]
        if 0 <= nx < width and 0 <= ny < height and not wall_map[ny, nx]:
            successors.append((nx, ny, d))
        for s in successors:
            if s not in dist:
                dist[s] = n + 1
                queue.append(s)
    return -1


def python_solvable(wall_map, agent_pos, goal_pos):
    height, width = wall_map.shape
    seen = {(int(agent_pos[0]), int(agent_pos[1]))}
    queue = deque(seen)
    while queue:
        x, y = queue.popleft()
        for dx, dy in DIRS:
            nx, ny = x + dx, y + dy
            if (nx, ny) == (int(goal_pos[0]), int(goal_pos[1])):
                return True
            if 0 <= nx < width and 0 <= ny < height and not wall_map[ny, nx] and (nx, ny) not in seen:
                seen.add((nx, ny))
                queue.append((nx, ny))
    return False


def test_shortest_path_matches_python_bfs(minigrid, minigrid_levels, fns):
    _, params = minigrid
    solvable = np.asarray(fns["solvable_batch"](minigrid_levels, params))
    metrics = as_np(fns["metrics_batch"](minigrid_levels, params))
    levels = as_np(minigrid_levels)
    np.testing.assert_array_equal(solvable, metrics["shortest_path"] >= 0)
    np.testing.assert_array_equal(metrics["n_walls"], levels.wall_map.sum(axis=(1, 2)))
    assert 0 < solvable.sum() < len(solvable)  # both kinds occur, so the comparison means something
    for i in range(len(solvable)):
        args = levels.wall_map[i], levels.agent_pos[i], levels.agent_dir[i], levels.goal_pos[i]
        assert int(metrics["shortest_path"][i]) == python_shortest_path(*args), f"level {i}"
        assert bool(solvable[i]) == python_solvable(levels.wall_map[i], levels.agent_pos[i], levels.goal_pos[i])


# --------------------------------------------------------------------------------------------------
# 6. Random levels
# --------------------------------------------------------------------------------------------------


def test_random_levels(minigrid, minigrid_levels):
    _, params = minigrid
    levels = as_np(minigrid_levels)
    n = len(levels.agent_dir)
    assert levels.wall_map.shape == (n, 13, 13) and levels.wall_map.dtype == bool
    rows = np.arange(n)
    for pos in (levels.agent_pos, levels.goal_pos):
        assert ((pos >= 0) & (pos < 13)).all()
        assert not levels.wall_map[rows, pos[:, 1], pos[:, 0]].any()  # on a free cell
    assert (levels.agent_pos != levels.goal_pos).any(axis=1).all()  # distinct cells
    assert set(levels.agent_dir.tolist()) <= {0, 1, 2, 3}
    assert np.bincount(levels.agent_dir, minlength=4).min() > 35  # ~64 each: the direction is random
    walls = levels.wall_map.sum(axis=(1, 2))
    assert walls.max() <= params.n_walls == 60
    expected = 169 * (1 - (168 / 169) ** 60)  # 50.63: 60 draws with replacement over 169 cells
    assert abs(walls.mean() - expected) <= 1.5
    assert len({tuple(p) for p in levels.agent_pos}) > 50 and len({tuple(p) for p in levels.goal_pos}) > 50


def test_random_levels_deterministic_by_key(minigrid, fns):
    _, params = minigrid
    a = as_np(fns["sample"](jax.random.PRNGKey(7), params))
    b = as_np(fns["sample"](jax.random.PRNGKey(7), params))
    c = as_np(fns["sample"](jax.random.PRNGKey(8), params))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.wall_map, c.wall_map)


def test_random_levels_other_params(small, fns):
    _, params = small
    keys = jax.random.split(jax.random.PRNGKey(3), 32)
    levels = as_np(jax.vmap(lambda k: fns["sample"](k, params))(keys))
    assert levels.wall_map.shape == (32, 5, 7)
    assert (levels.wall_map.sum(axis=(1, 2)) <= 10).all()
    assert ((levels.agent_pos >= 0) & (levels.agent_pos < [7, 5])).all()
    assert ((levels.goal_pos >= 0) & (levels.goal_pos < [7, 5])).all()
    assert (levels.agent_pos != levels.goal_pos).any(axis=1).all()


# --------------------------------------------------------------------------------------------------
# 7. Mutator
# --------------------------------------------------------------------------------------------------


def mutate_batch(fns, levels, params, n_edits, seed):
    keys = jax.random.split(jax.random.PRNGKey(seed), len(levels.agent_dir))
    return as_np(fns["mutate_batch"](keys, levels, params, n_edits))


def check_mutation(before, after, n_edits):
    rows = np.arange(len(before.agent_dir))
    np.testing.assert_array_equal(after.agent_pos, before.agent_pos)
    np.testing.assert_array_equal(after.agent_dir, before.agent_dir)
    assert ((after.goal_pos >= 0) & (after.goal_pos < 13)).all()
    assert not after.wall_map[rows, after.goal_pos[:, 1], after.goal_pos[:, 0]].any()  # goal not on a wall
    assert not after.wall_map[rows, after.agent_pos[:, 1], after.agent_pos[:, 0]].any()  # agent not on a wall
    assert (after.goal_pos != after.agent_pos).any(axis=1).all()
    changed = (after.wall_map != before.wall_map).sum(axis=(1, 2))
    assert (changed <= n_edits).all()
    return changed


def test_mutate_zero_edits_is_identity(minigrid, minigrid_levels, fns):
    _, params = minigrid
    before = as_np(minigrid_levels)
    after = mutate_batch(fns, minigrid_levels, params, 0, seed=1)
    for x, y in zip(jax.tree.leaves(before), jax.tree.leaves(after)):
        np.testing.assert_array_equal(x, y)


def test_mutate_one_edit(minigrid, minigrid_levels, fns):
    _, params = minigrid
    before = as_np(minigrid_levels)
    after = mutate_batch(fns, minigrid_levels, params, 1, seed=2)
    changed = check_mutation(before, after, 1)
    moved = (after.goal_pos != before.goal_pos).any(axis=1)
    assert not (moved & (changed > 0)).any()  # one edit does one thing
    # each of no-op / flip / goal move with probability 1/3 (~85 of 256 each)
    for fraction in (np.mean(changed > 0), np.mean(moved), np.mean(~moved & (changed == 0))):
        assert 0.2 < fraction < 0.47


def test_mutate_many_edits(minigrid, minigrid_levels, fns):
    _, params = minigrid
    before = as_np(minigrid_levels)
    after = mutate_batch(fns, minigrid_levels, params, 20, seed=3)
    changed = check_mutation(before, after, 20)
    assert 5 < changed.mean() < 8.5  # ~20/3 wall flips per level
    assert (after.wall_map & ~before.wall_map).any() and (before.wall_map & ~after.wall_map).any()  # both ways
    assert (after.goal_pos != before.goal_pos).any(axis=1).mean() > 0.9


def test_mutate_deterministic_by_key_and_vmap_matches(minigrid, minigrid_levels, fns):
    _, params = minigrid
    levels = take(minigrid_levels, slice(0, 8))
    a = mutate_batch(fns, levels, params, 10, seed=4)
    b = mutate_batch(fns, levels, params, 10, seed=4)
    c = mutate_batch(fns, levels, params, 10, seed=5)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.wall_map, c.wall_map) or not np.array_equal(a.goal_pos, c.goal_pos)
    keys = jax.random.split(jax.random.PRNGKey(4), 8)
    for i in range(8):
        single = as_np(fns["mutate"](keys[i], take(levels, i), params, 10))
        for x, y in zip(jax.tree.leaves(single), jax.tree.leaves(take(a, i))):
            np.testing.assert_array_equal(x, y)


def test_mutate_hand_level(minigrid, fns):
    """On a level with no walls, flips only add walls, never on the agent's or goal's cell."""
    _, params = minigrid
    level = level_from_text(pad13(*["." * 13] * 5, "......>......", *["." * 13] * 6, "G" + "." * 12))
    for seed in range(8):
        after = as_np(fns["mutate"](jax.random.PRNGKey(seed), level, params, 6))
        assert after.wall_map.sum() <= 6
        assert tuple(after.agent_pos.tolist()) == (6, 5) and int(after.agent_dir) == 0
        assert not after.wall_map[5, 6] and not after.wall_map[after.goal_pos[1], after.goal_pos[0]]
        assert tuple(after.goal_pos.tolist()) != (6, 5)


# --------------------------------------------------------------------------------------------------
# 8. Render
# --------------------------------------------------------------------------------------------------


def tile(image, x, y):
    return image[8 + 16 * y : 8 + 16 * (y + 1), 8 + 16 * x : 8 + 16 * (x + 1)]


def red(pixels):
    return (pixels[..., 0] >= 200) & (pixels[..., 1] <= 60) & (pixels[..., 2] <= 60)


def green(pixels):
    return (pixels[..., 1] >= 150) & (pixels[..., 0] <= 60) & (pixels[..., 2] <= 60)


RENDER_ROWS = [
    "." * 13,
    "." * 13,
    "." * 13,
    "..........G..",  # goal at (10, 3)
    "." * 13,
    "..^..........",  # agent at (2, 5) facing up
    "......#......",  # wall at (6, 6)
] + ["." * 13] * 6


def test_render(minigrid, fns):
    _, params = minigrid
    level = level_from_text("\n".join(RENDER_ROWS))
    image = np.asarray(fns["render"](level, params))
    assert image.dtype == np.uint8 and image.shape == ((13 + 1) * 16, (13 + 1) * 16, 3)
    assert red(tile(image, 2, 5)).any() and green(tile(image, 10, 3)).any()
    mask = np.ones(image.shape[:2], bool)
    mask[8 + 16 * 5 : 8 + 16 * 6, 8 + 16 * 2 : 8 + 16 * 3] = False
    assert not red(image[mask]).any()  # red only in the agent's tile
    mask = np.ones(image.shape[:2], bool)
    mask[8 + 16 * 3 : 8 + 16 * 4, 8 + 16 * 10 : 8 + 16 * 11] = False
    assert not green(image[mask]).any()  # green only in the goal's tile
    wall, empty = tile(image, 6, 6)[8, 8], tile(image, 7, 6)[8, 8]
    assert not np.array_equal(wall, empty)
    np.testing.assert_array_equal(image[0, 0], wall)  # the frame is drawn as wall


def test_render_direction_and_state(minigrid, fns):
    _, params = minigrid
    tiles = []
    for char in ">v<^":
        level = level_from_text("\n".join(RENDER_ROWS).replace("^", char))
        tiles.append(np.asarray(fns["render"](level, params))[8 + 80 : 8 + 96, 8 + 32 : 8 + 48])
    for i in range(4):
        for j in range(i):
            assert not np.array_equal(tiles[i], tiles[j])  # the agent's picture shows its direction
    # a State renders too, with the agent where it now stands
    _, [(_, state, *_)] = play(fns, params, level_from_text("\n".join(RENDER_ROWS)), [FORWARD])
    assert tuple(state.agent_pos.tolist()) == (2, 4)
    image = np.asarray(fns["render"](jax.tree.map(jnp.asarray, state), params))
    assert red(tile(image, 2, 4)).any() and not red(tile(image, 2, 5)).any()


def test_render_vmap(minigrid, minigrid_levels, fns):
    _, params = minigrid
    levels = take(minigrid_levels, slice(0, 4))
    batch = np.asarray(fns["render_batch"](levels, params))
    assert batch.shape == (4, 224, 224, 3) and batch.dtype == np.uint8
    for i in range(4):
        np.testing.assert_array_equal(batch[i], np.asarray(fns["render"](take(levels, i), params)))
        level = as_np(take(levels, i))
        assert red(tile(batch[i], *level.agent_pos)).any() and green(tile(batch[i], *level.goal_pos)).any()


# --------------------------------------------------------------------------------------------------
# 9. Text format
# --------------------------------------------------------------------------------------------------


def holdout_blocks():
    """The raw maze texts of the hold-out file, read without the code under test."""
    blocks, current = [], None
    for line in HOLDOUT.read_text().splitlines():
        if line.startswith("name:"):
            current = []
            blocks.append((line[len("name:") :].strip(), current))
        elif current is not None and line.strip():
            current.append(line.strip())
    return [(name, "\n".join(rows)) for name, rows in blocks]


def test_holdout_round_trip():
    blocks = holdout_blocks()
    names, levels = parse_named_levels(HOLDOUT.read_text())
    assert len(blocks) == 8 and names == [name for name, _ in blocks]
    for (name, text), level in zip(blocks, levels):
        assert level.wall_map.shape == (13, 13), name
        assert level_to_text(level_from_text(text)) == text, name
        assert level_to_text(level) == text, name


def test_holdout_first_maze_read_by_hand():
    _, levels = parse_named_levels(HOLDOUT.read_text())
    level = levels[0]  # SixteenRooms: ".>.......#..." is row 1, the goal is in row 11, column 11
    assert tuple(np.asarray(level.agent_pos).tolist()) == (1, 1) and int(level.agent_dir) == 0
    assert tuple(np.asarray(level.goal_pos).tolist()) == (11, 11)
    assert bool(level.wall_map[0, 3]) and not bool(level.wall_map[0, 2])  # row 0 is "...#..#..#..."


def test_text_parse_by_hand():
    level = level_from_text("\n  #.G\n  .^.\n")  # surrounding whitespace and blank lines are ignored
    np.testing.assert_array_equal(np.asarray(level.wall_map), [[True, False, False], [False, False, False]])
    assert tuple(np.asarray(level.agent_pos).tolist()) == (1, 1) and int(level.agent_dir) == 3
    assert tuple(np.asarray(level.goal_pos).tolist()) == (2, 0)
    assert level_to_text(level) == "#.G\n.^."
    for char, direction in zip(">v<^", range(4)):
        assert int(level_from_text(f"{char}G").agent_dir) == direction


@pytest.mark.parametrize(
    "text",
    [
        "",  # empty
        "   \n\n",  # blank
        ">.G\n..",  # ragged rows
        "...\n..G",  # no agent
        ">..\n...",  # no goal
        ">.<\n..G",  # two agents
        ">GG",  # two goals
        ">.G\n.x.",  # unknown character
        ">.G\n. .",  # a space inside a row
    ],
)
def test_bad_text_raises(text):
    with pytest.raises(SflError):
        level_from_text(text)


def test_bad_named_file_raises():
    with pytest.raises(SflError):
        parse_named_levels("# only a comment\n>.G\n")
    with pytest.raises(SflError):
        parse_named_levels("name: broken\n>.G\n..\n")


