"""The Minigrid maze's episodes (paper Appendix B; JaxUED's maze) against answers worked out by hand: observations, actions,
the goal, the time limit, and auto-replay / auto-reset through the rollout engine.

Levels are written in the text format: `#` wall, `.` empty, `G` goal, `>` `v` `<` `^` the agent facing
right (+x), down (+y), left, up. Rows are y (top first), columns x. Most hand-made levels are small
patterns padded with walls to 13x13 (`pad13`): the border is implicit wall, so padding changes nothing.
"""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfl_cli import rollout
from sfl_cli.envs.minigrid import level_from_text

from minigrid_support import (  # noqa: E402
    FORWARD, LEFT, RIGHT, as_np, expected_reward, pad13, play, take,
)


# --------------------------------------------------------------------------------------------------
# 1. Observations
# --------------------------------------------------------------------------------------------------

# x:       0123456
OBS_ROWS = [
    ".#....#",  # y0
    "..#....",  # y1
    "#..A#.G",  # y2   agent at (3, 2); wall right next to it at (4, 2), goal at (6, 2)
    ".....#.",  # y3
    "#.#....",  # y4
]

# The agent's view drawn as a picture, worked out by hand from OBS_ROWS: the top row is 4 cells ahead,
# the bottom row is the agent's own row (the agent in its middle); left to right is the agent's left
# to its right. Out-of-map cells are walls. So picture[j][i] is image[i, j].
OBS_VIEWS = {
    0: [  # facing right (+x): the goal 3 ahead is seen through the wall 1 ahead; x = 7 is off the map
        "#####",
        "#.G..",
        "...#.",
        "..#..",
        ".....",
    ],
    1: [  # facing down (+y): its left is +x; y = 5, 6 are off the map
        "#####",
        "#####",
        "...#.",
        "#....",
        ".#...",
    ],
    2: [  # facing left (-x): its left is +y; x = -1 is off the map
        "#####",
        "#.#..",
        "....#",
        "#..#.",
        ".....",
    ],
    3: [  # facing up (-y): its left is -x; y = -1, -2 are off the map
        "#####",
        "#####",
        "#....",
        ".#...",
        "...#.",
    ],
}
CODES = {"#": (2, 5, 0), ".": (1, 0, 0), "G": (8, 1, 0)}  # (object, colour, state)


def obs_level(direction):
    return level_from_text("\n".join(row.replace("A", ">v<^"[direction]) for row in OBS_ROWS))


def image_from_picture(picture):
    image = np.zeros((5, 5, 3), np.uint8)
    for j, row in enumerate(picture):
        for i, char in enumerate(row):
            image[i, j] = CODES[char]
    return image


@pytest.mark.parametrize("direction", range(4))
def test_observation_by_hand(small, fns, direction):
    _, params = small
    obs, state = as_np(fns["reset"](obs_level(direction), params))
    assert obs.image.dtype == np.uint8 and obs.image.shape == (5, 5, 3)
    np.testing.assert_array_equal(obs.image, image_from_picture(OBS_VIEWS[direction]))
    assert int(obs.agent_dir) == direction
    assert obs.image[2, 4, 0] == 1  # the agent's own cell is empty
    assert not obs.image[..., 2].any()  # state channel


def test_observation_specific_cells(small, fns):
    """The same facts as single cells, facing right: no occlusion, off-map walls, colours."""
    _, params = small
    image = np.asarray(fns["reset"](obs_level(0), params)[0].image)
    assert tuple(image[2, 3]) == (2, 5, 0)  # the wall right in front
    assert tuple(image[2, 1]) == (8, 1, 0)  # the goal 3 ahead, behind that wall, is still seen
    assert tuple(image[2, 2]) == (1, 0, 0)  # the empty cell between wall and goal is seen as empty
    assert (image[:, 0, 0] == 2).all() and (image[:, 0, 1] == 5).all()  # x = 7: outside, wall
    assert tuple(image[0, 1]) == (2, 5, 0)  # (6, 0): a wall 2 to the left of the goal


def test_observation_follows_turns(small, fns):
    """Turning in place shows the views of the other directions, and agent_dir follows."""
    _, params = small
    _, steps = play(fns, params, obs_level(0), [RIGHT, RIGHT, RIGHT, RIGHT, LEFT])
    for (obs, *_), direction in zip(steps, [1, 2, 3, 0, 3]):
        np.testing.assert_array_equal(obs.image, image_from_picture(OBS_VIEWS[direction]))
        assert int(obs.agent_dir) == direction


def test_observation_at_default_size_corner(minigrid, fns):
    """13x13, agent in the bottom-right corner facing up: the right two columns are off the map."""
    _, params = minigrid
    rows = ["." * 13] * 13
    rows[8] = "..........#.."  # (10, 8): 4 ahead, 2 to the left
    rows[10] = "...........G."  # (11, 10): 2 ahead, 1 to the left
    rows[12] = "............^"  # agent at (12, 12)
    obs = as_np(fns["reset"](level_from_text("\n".join(rows)), params)[0])
    picture = [
        "#..##",
        "...##",
        ".G.##",
        "...##",
        "...##",
    ]
    np.testing.assert_array_equal(obs.image, image_from_picture(picture))


# --------------------------------------------------------------------------------------------------
# 2. Actions
# --------------------------------------------------------------------------------------------------

ACTION_LEVEL = "\n".join([
    ".......",  # y0
    ".#.....",  # y1   wall at (1, 1)
    "...>...",  # y2   agent at (3, 2) facing right
    ".....#.",  # y3   wall at (5, 3)
    "G......",  # y4   goal at (0, 4), never reached below
])
# (action, expected position, expected direction) after each step, worked out by hand.
ACTION_SCRIPT = [
    (FORWARD, (4, 2), 0),
    (FORWARD, (5, 2), 0),
    (FORWARD, (6, 2), 0),
    (FORWARD, (6, 2), 0),  # right edge
    (RIGHT, (6, 2), 1),
    (FORWARD, (6, 3), 1),
    (FORWARD, (6, 4), 1),
    (FORWARD, (6, 4), 1),  # bottom edge
    (RIGHT, (6, 4), 2),
    (FORWARD, (5, 4), 2),
    (RIGHT, (5, 4), 3),
    (FORWARD, (5, 4), 3),  # wall at (5, 3)
    (LEFT, (5, 4), 2),
    (FORWARD, (4, 4), 2),
    (RIGHT, (4, 4), 3),
    (FORWARD, (4, 3), 3),
    (FORWARD, (4, 2), 3),
    (FORWARD, (4, 1), 3),
    (FORWARD, (4, 0), 3),
    (FORWARD, (4, 0), 3),  # top edge
    (LEFT, (4, 0), 2),
    (FORWARD, (3, 0), 2),
    (FORWARD, (2, 0), 2),
    (FORWARD, (1, 0), 2),
    (FORWARD, (0, 0), 2),
    (FORWARD, (0, 0), 2),  # left edge
    (LEFT, (0, 0), 1),
    (FORWARD, (0, 1), 1),
    (LEFT, (0, 1), 0),
    (FORWARD, (0, 1), 0),  # wall at (1, 1)
    (LEFT, (0, 1), 3),  # 0 - 1 wraps to 3; now facing the free cell (0, 0)
    (3, (0, 1), 3),  # pickup, drop, toggle, done: nothing happens
    (4, (0, 1), 3),
    (5, (0, 1), 3),
    (6, (0, 1), 3),
    (RIGHT, (0, 1), 0),  # 3 + 1 wraps to 0
    (RIGHT, (0, 1), 1),
    (FORWARD, (0, 2), 1),
]


def test_actions_by_hand(small, fns):
    _, params = small
    level = level_from_text(ACTION_LEVEL)
    _, steps = play(fns, params, level, [action for action, _, _ in ACTION_SCRIPT])
    for t, ((obs, state, reward, done, info), (action, pos, direction)) in enumerate(zip(steps, ACTION_SCRIPT)):
        where = f"step {t} (action {action})"
        assert tuple(state.agent_pos.tolist()) == pos, where
        assert int(state.agent_dir) == direction, where
        assert int(obs.agent_dir) == direction, where
        assert int(state.time) == t + 1, where
        assert float(reward) == 0.0 and not bool(done) and not bool(info["success"]), where
        np.testing.assert_array_equal(state.wall_map, np.asarray(level.wall_map))
        assert tuple(state.goal_pos.tolist()) == (0, 4)


@pytest.mark.parametrize("action", [3, 4, 5, 6])
def test_other_actions_do_nothing_facing_free_cell(small, fns, action):
    """From the start of ACTION_LEVEL (free cell ahead) actions 3..6 change nothing but the time."""
    _, params = small
    (obs0, state0), [(obs, state, reward, done, _)] = play(fns, params, level_from_text(ACTION_LEVEL), [action])
    assert tuple(state.agent_pos.tolist()) == (3, 2) and int(state.agent_dir) == 0
    np.testing.assert_array_equal(obs.image, np.asarray(obs0.image))
    assert int(state.time) == 1 and float(reward) == 0.0 and not bool(done)


# --------------------------------------------------------------------------------------------------
# 3. Goal
# --------------------------------------------------------------------------------------------------


def test_bump_goal_at_first_step(minigrid, fns):
    _, params = minigrid
    level = level_from_text(pad13("..>G"))
    _, [(obs, state, reward, done, info)] = play(fns, params, level, [FORWARD])
    assert float(reward) == pytest.approx(0.9964, abs=1e-6)
    assert bool(done) and bool(info["success"]) and not bool(info["timeout"])
    assert tuple(state.agent_pos.tolist()) == (2, 0)  # the goal is not entered
    assert tuple(obs.image[2, 3]) == (8, 1, 0)  # still right in front


def test_bump_goal_after_some_steps(minigrid, fns):
    _, params = minigrid
    level = level_from_text(pad13(">..G"))
    actions = [LEFT, RIGHT, 3, FORWARD, FORWARD, FORWARD]  # the last forward, at t = 5, bumps the goal
    _, steps = play(fns, params, level, actions)
    for obs, state, reward, done, info in steps[:-1]:
        assert float(reward) == 0.0 and not bool(done) and not bool(info["success"])
    obs, state, reward, done, info = steps[-1]
    assert float(reward) == pytest.approx(1 - 0.9 * 6 / 250, abs=1e-6)  # 0.9784
    assert float(reward) == pytest.approx(expected_reward(5), abs=1e-6)
    assert bool(done) and bool(info["success"]) and not bool(info["timeout"])
    assert tuple(state.agent_pos.tolist()) == (2, 0)


def test_goal_to_the_side_is_not_bumped(minigrid, fns):
    """Moving past the goal (it is beside, not ahead) ends nothing."""
    _, params = minigrid
    level = level_from_text(pad13(">...", ".G.."))
    _, steps = play(fns, params, level, [FORWARD, FORWARD])
    assert [tuple(s[1].agent_pos.tolist()) for s in steps] == [(1, 0), (2, 0)]
    assert not any(bool(s[3]) for s in steps) and all(float(s[2]) == 0 for s in steps)


# --------------------------------------------------------------------------------------------------
# 4. Time limit
# --------------------------------------------------------------------------------------------------


def test_time_limit_250(minigrid, fns):
    _, params = minigrid
    assert params.max_steps == 250
    level = level_from_text(pad13(">G"))  # the goal is right there, but the agent only turns
    _, steps = play(fns, params, level, [LEFT, LEFT, LEFT, LEFT, 3] * 50)
    dones = [bool(s[3]) for s in steps]
    assert dones == [False] * 249 + [True]
    assert all(float(s[2]) == 0.0 for s in steps)
    assert not any(bool(s[4]["success"]) for s in steps)
    assert [bool(s[4]["timeout"]) for s in steps] == [False] * 249 + [True]
    assert int(steps[-1][1].time) == 250


def test_time_limit_override(short, fns):
    _, params = short
    assert params.max_steps == 5
    _, steps = play(fns, params, level_from_text(pad13(">.G")), [LEFT] * 4 + [RIGHT])
    assert [bool(s[3]) for s in steps] == [False] * 4 + [True]
    assert [bool(s[4]["timeout"]) for s in steps] == [False] * 4 + [True]
    assert not any(bool(s[4]["success"]) for s in steps) and all(float(s[2]) == 0 for s in steps)


def test_goal_reward_scales_with_max_steps(short, fns):
    _, params = short
    level = level_from_text(pad13(">G"))
    _, [(_, _, reward, done, info)] = play(fns, params, level, [FORWARD])
    assert float(reward) == pytest.approx(1 - 0.9 / 5, abs=1e-6) and bool(done) and bool(info["success"])
    # bumping the goal on the very last allowed step is a success, not a time-out: reward 1 - 0.9 = 0.1
    _, steps = play(fns, params, level, [3, 3, 3, 3, FORWARD])
    _, _, reward, done, info = steps[-1]
    assert float(reward) == pytest.approx(0.1, abs=1e-6)
    assert bool(done) and bool(info["success"]) and not bool(info["timeout"])
    assert not any(bool(s[3]) for s in steps[:-1])



# --------------------------------------------------------------------------------------------------
# 10. Auto-replay and auto-reset (`sfl_cli.rollout`, batched: a leading batch axis on levels/actions)
# --------------------------------------------------------------------------------------------------


def stack(levels):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *levels)


@pytest.fixture(scope="module")
def restart_fns(minigrid, short):
    (env, params), (_, short_params) = minigrid, short

    def make(params, restart):
        return jax.jit(lambda key, carry, actions: rollout.step(env, params, key, carry, jnp.asarray(actions), restart))

    return {
        "replay": make(params, "replay"),
        "reset": make(params, "reset"),
        "replay_short": make(short_params, "replay"),
    }


RESTART_LEVELS = [
    pad13("v", ".", "G"),  # agent (0, 0) facing down, goal (0, 2): forward, then the bump
    pad13(">G"),  # the goal right ahead: the first forward ends the episode
    pad13("^...G"),  # the goal far away
]


def assert_trees_equal(a, b):
    a, b = as_np(a), as_np(b)
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)


def test_auto_replay(minigrid, restart_fns):
    env, params = minigrid
    levels = stack([level_from_text(t) for t in RESTART_LEVELS])
    obs0, carry = rollout.start(env, params, jax.random.PRNGKey(0), levels)
    start_state, step = carry.state, restart_fns["replay"]
    np.testing.assert_array_equal(np.asarray(carry.state.agent_pos), [[0, 0], [0, 0], [0, 0]])
    np.testing.assert_array_equal(np.asarray(carry.state.time), [0, 0, 0])

    obs, carry, reward, done, info = step(jax.random.PRNGKey(1), carry, [FORWARD, FORWARD, LEFT])
    np.testing.assert_array_equal(np.asarray(done), [False, True, False])
    np.testing.assert_allclose(np.asarray(reward), [0.0, 0.9964, 0.0], atol=1e-6)
    np.testing.assert_array_equal(np.asarray(info["success"]), [False, True, False])
    assert_trees_equal(take(carry.state, 1), take(start_state, 1))  # env 1 is back at its start
    assert_trees_equal(take(obs, 1), take(obs0, 1))
    np.testing.assert_array_equal(np.asarray(carry.state.agent_pos), [[0, 1], [0, 0], [0, 0]])  # others go on
    np.testing.assert_array_equal(np.asarray(carry.state.agent_dir), [1, 0, 2])
    np.testing.assert_array_equal(np.asarray(carry.state.time), [1, 0, 1])
    assert_trees_equal(carry.level, levels)

    obs, carry, reward, done, info = step(jax.random.PRNGKey(2), carry, [FORWARD, LEFT, RIGHT])
    np.testing.assert_array_equal(np.asarray(done), [True, False, False])  # env 0 bumps at t = 1
    np.testing.assert_allclose(np.asarray(reward), [expected_reward(1), 0.0, 0.0], atol=1e-6)
    assert_trees_equal(take(carry.state, 0), take(start_state, 0))
    assert_trees_equal(take(obs, 0), take(obs0, 0))
    np.testing.assert_array_equal(np.asarray(carry.state.time), [0, 1, 2])
    np.testing.assert_array_equal(np.asarray(carry.state.agent_dir), [1, 3, 3])
    assert_trees_equal(carry.level, levels)

    obs, carry, reward, done, info = step(jax.random.PRNGKey(3), carry, [FORWARD, 3, 3])  # a new episode
    assert not np.asarray(done).any()
    np.testing.assert_array_equal(np.asarray(carry.state.agent_pos)[0], [0, 1])
    np.testing.assert_array_equal(np.asarray(carry.state.time), [1, 2, 3])


def test_auto_replay_after_time_out(short, restart_fns):
    env, params = short
    levels = stack([level_from_text(t) for t in RESTART_LEVELS[:2]])
    obs0, carry = rollout.start(env, params, jax.random.PRNGKey(0), levels)
    start_state = carry.state
    dones = []
    for action in [FORWARD, 3, 3, 3, 3]:  # 5 steps; env 0 never reaches its goal, env 1 only turns
        obs, carry, reward, done, info = restart_fns["replay_short"](jax.random.PRNGKey(2), carry, [action, LEFT])
        dones.append(np.asarray(done).tolist())
    assert dones == [[False, False]] * 4 + [[True, True]]
    assert np.asarray(info["timeout"]).all() and not np.asarray(info["success"]).any()
    assert not np.asarray(reward).any()
    assert_trees_equal(carry.state, start_state)
    assert_trees_equal(obs, obs0)


def test_auto_reset(minigrid, restart_fns):
    """Envs 0..2 are RESTART_LEVELS; the other 128 face their goal, so that more environments end at
    once than one restart chunk holds: every one that ends gets its own new random level."""
    env, params = minigrid
    extra = 2 * rollout.RESTART_CHUNK
    levels = stack([level_from_text(t) for t in RESTART_LEVELS] + [level_from_text(pad13(">G"))] * extra)
    _, carry = rollout.start(env, params, jax.random.PRNGKey(0), levels)
    step = restart_fns["reset"]
    actions = np.array([FORWARD, LEFT, LEFT] + [LEFT] * extra)
    _, carry, _, done, _ = step(jax.random.PRNGKey(1), carry, actions)  # nothing ends: levels kept
    assert not np.asarray(done).any()
    assert_trees_equal(carry.level, levels)
    np.testing.assert_array_equal(np.asarray(carry.state.agent_pos)[0], [0, 1])
    np.testing.assert_array_equal(np.asarray(carry.state.agent_dir)[3:], 3)
    carry = carry.replace(state=carry.state.replace(agent_dir=carry.state.agent_dir.at[3:].set(0)))  # face the goal again
    ends = np.array([True, False, False] + [True] * extra)
    new_levels = []
    for seed in (1, 2):
        actions = np.array([FORWARD, 3, 3] + [FORWARD] * extra)  # env 0 and envs 3.. bump their goals
        obs, new, reward, done, info = step(jax.random.PRNGKey(seed), carry, actions)
        np.testing.assert_array_equal(np.asarray(done), ends)
        np.testing.assert_array_equal(np.asarray(info["success"]), ends)
        assert float(reward[0]) == pytest.approx(expected_reward(1), abs=1e-6)
        np.testing.assert_allclose(np.asarray(reward)[3:], expected_reward(1), atol=1e-6)
        fresh = as_np(new.level)
        assert_trees_equal(take(new.level, slice(1, 3)), take(levels, slice(1, 3)))  # the others keep theirs
        np.testing.assert_array_equal(np.asarray(new.state.time)[1:3], [2, 2])
        walls = fresh.wall_map[ends]
        assert len({w.tobytes() for w in walls}) == ends.sum()  # all new, all different
        assert (walls.sum(axis=(1, 2)) > 20).all()  # from the training distribution (~50 walls), not hand-made
        # the ended envs' states and obs are the starts of episodes on their new levels
        ref_obs, ref_state = jax.vmap(env.reset_to_level, (None, 0, None))(jax.random.PRNGKey(0), new.level, params)
        assert_trees_equal(take(new.state, ends), take(ref_state, ends))
        assert_trees_equal(take(obs, ends), take(ref_obs, ends))
        new_levels.append(fresh)
    assert not np.array_equal(new_levels[0].wall_map[0], new_levels[1].wall_map[0])  # other key, other level
