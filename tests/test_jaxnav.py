"""JaxNav episodes and levels against hand-worked answers: dynamics, rewards, termination and team
mixing, observations, sampling, solvability, the mutator, test maps and the Arrow round trip."""

import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pyarrow as pa
import pytest

from sfl_cli import envs, levelsets
from sfl_cli.envs import jaxnav
from sfl_cli.errors import SflError

from jaxnav_support import open_map

TEST_MAPS = Path(__file__).resolve().parents[1] / "levelsets" / "sources" / "jaxnav_test_maps.json"


class Compiled:
    """An env with its methods jitted once for its default params."""

    def __init__(self, name, **params):
        self.env = envs.make(name, **params)
        self.params = p = self.env.default_params
        self.reset = jax.jit(lambda level: self.env.reset_to_level(jax.random.PRNGKey(0), level, p))
        self.step = jax.jit(lambda state, action: self.env.step(jax.random.PRNGKey(0), state, action, p))
        self.sample = jax.jit(jax.vmap(lambda key: self.env.sample_level(key, p)))
        self.sample_solvable = jax.jit(jax.vmap(lambda key: self.env.sample_solvable_level(key, p)))
        self.solvable = jax.jit(jax.vmap(lambda level: self.env.is_solvable(level, p)))
        self.metrics = jax.jit(jax.vmap(lambda level: self.env.level_metrics(level, p)))
        self.mutate = jax.jit(jax.vmap(lambda key, level, n: self.env.mutate(key, level, p, n), (0, 0, None)))

    def level(self, starts, goals, walls=()):
        """starts: (x, y, heading) per agent; goals: (x, y)."""
        starts = np.asarray(starts, np.float32)
        return jaxnav.make_level(open_map(self.params.height, walls), starts[:, :2], starts[:, 2], goals, self.params)

    def start(self, starts, goals, walls=(), vel=None):
        obs, state = self.reset(self.level(starts, goals, walls))
        if vel is not None:
            state = state.replace(vel=jnp.asarray(np.resize(np.asarray(vel, np.float32), state.vel.shape)))
        return state

    def keys(self, n, seed=0):
        return jax.random.split(jax.random.PRNGKey(seed), n)


@pytest.fixture(scope="module")
def single():
    return Compiled("jaxnav")


@pytest.fixture(scope="module")
def multi():
    """jaxnav-multi with its default 4 slots; hand-made levels use 2 of them (2 inactive slots)."""
    return Compiled("jaxnav-multi")


def test_registry_and_published_preset():
    env, multi_env = envs.make("jaxnav"), envs.make("jaxnav-multi")
    p = env.default_params
    assert (p.height, p.width, p.fill, p.num_beams, p.max_range, p.range_resolution) == (11, 11, 0.6, 200, 6.0, 0.05)
    assert (p.dt, p.max_steps, p.max_v, p.max_w, p.max_v_acc, p.max_w_acc) == (0.1, 500, 1.0, 0.6, 1.0, 1.0)
    assert (p.goal_radius, p.robot_side, p.team_lambda) == (0.3, 0.5, 0.5)
    assert (p.progress_weight, p.goal_reward, p.collision_reward, p.time_reward, p.lidar_reward, p.lidar_threshold) == (
        0.25, 4.0, -4.0, -0.01, -0.1, 0.4)
    assert jaxnav.max_walls(p) == 48  # obstacle counts uniform in {0..47}
    assert env.num_agents == 1 and multi_env.num_agents == 4
    assert envs.make("jaxnav-multi", num_agents="6").num_agents == 6
    with pytest.raises(SflError):
        envs.make("jaxnav", num_agents=2)
    with pytest.raises(SflError):
        envs.make("jaxnav-multi", num_agents=40)  # cannot fit 40 starts next to 47 walls


def test_acceleration_limits_then_clipping(single):
    state = single.start([(1.5, 5.5, 0.0)], [(9.5, 5.5)])
    v, w, x, theta = [], [], [], []
    for _ in range(8):
        _, state, _, _, _ = single.step(state, jnp.array([[5.0, -5.0]]))
        v.append(float(state.vel[0, 0])), w.append(float(state.vel[0, 1]))
        x.append(float(state.pos[0, 0])), theta.append(float(state.theta[0]))
    assert v == pytest.approx([0.1 * k for k in range(1, 9)], abs=1e-6)  # |Δv| ≤ 1.0 m/s² · 0.1 s
    assert w == pytest.approx([-0.1, -0.2, -0.3, -0.4, -0.5, -0.6, -0.6, -0.6], abs=1e-6)  # then |w| ≤ 0.6
    # unicycle with the old heading: the first step moves straight along θ = 0
    assert x[0] == pytest.approx(1.5 + 0.1 * 0.1, abs=1e-6)
    assert float(state.pos[0, 1]) < 5.5  # and then curves towards -y
    assert theta[:2] == pytest.approx([-0.01, -0.03], abs=1e-6)
    # v never goes below 0 and never above max_v
    fast = single.start([(1.5, 5.5, 0.0)], [(9.5, 5.5)], vel=[0.95, 0.0])
    _, fast, _, _, _ = single.step(fast, jnp.array([[3.0, 0.0]]))
    assert float(fast.vel[0, 0]) == pytest.approx(1.0)
    slow = single.start([(1.5, 5.5, 0.0)], [(9.5, 5.5)], vel=[0.05, 0.0])
    _, slow, _, _, _ = single.step(slow, jnp.array([[-1.0, 0.0]]))
    assert float(slow.vel[0, 0]) == 0.0 and float(slow.pos[0, 0]) == pytest.approx(1.5)


def test_progress_reward(single):
    # from rest towards a goal straight ahead: v = 0.1, 0.01 m closer; no beam within 0.4 m
    state = single.start([(1.5, 5.5, 0.0)], [(5.5, 5.5)])
    _, state, reward, done, info = single.step(state, jnp.array([[1.0, 0.0]]))
    assert reward.shape == (1,) and float(reward[0]) == pytest.approx(0.25 * 0.01 - 0.01, abs=1e-6)
    assert not bool(done) and not bool(info["success"][0])


def test_arrival_reward_and_end(single):
    state = single.start([(5.15, 5.5, 0.0)], [(5.5, 5.5)], vel=[1.0, 0.0])
    _, state, reward, done, info = single.step(state, jnp.array([[1.0, 0.0]]))  # 0.25 m from the goal
    assert float(reward[0]) == pytest.approx(4.0 - 0.01, abs=1e-6)  # +4 replaces progress; time still counts
    assert bool(done) and info["success"].tolist() == [True] and info["collision"].tolist() == [False]
    near = single.start([(5.05, 5.5, 0.0)], [(5.5, 5.5)], vel=[1.0, 0.0])
    _, _, reward, done, _ = single.step(near, jnp.array([[1.0, 0.0]]))  # 0.35 m: not yet
    assert not bool(done) and float(reward[0]) == pytest.approx(0.25 * 0.1 - 0.01, abs=1e-6)


def test_collision_reward_and_lidar_penalty(single):
    # backing into the border wall x < 1: at x = 1.24 the square's back edge is at 0.99
    state = single.start([(1.34, 5.5, math.pi)], [(5.5, 5.5)], vel=[1.0, 0.0])
    _, state, reward, done, info = single.step(state, jnp.array([[1.0, 0.0]]))
    # -4 collision, 0.1 m further from the goal, -0.01 time, -0.1 for the 0.24 m beam
    assert float(reward[0]) == pytest.approx(-4.0 - 0.25 * 0.1 - 0.01 - 0.1, abs=1e-5)
    assert bool(done) and info["collision"].tolist() == [True] and info["success"].tolist() == [False]
    # standing still 0.35 m from the wall: only the time and LiDAR terms
    still = single.start([(1.35, 5.5, 0.0)], [(5.5, 5.5)])
    _, _, reward, done, _ = single.step(still, jnp.zeros((1, 2)))
    assert float(reward[0]) == pytest.approx(-0.01 - 0.1, abs=1e-6) and not bool(done)


def test_timeout(single):
    state = single.start([(1.5, 5.5, 0.0)], [(9.5, 5.5)])
    state = state.replace(time=jnp.int32(single.params.max_steps - 2))
    _, state, _, done, info = single.step(state, jnp.zeros((1, 2)))
    assert not bool(done) and info["timeout"].tolist() == [False]
    _, state, _, done, info = single.step(state, jnp.zeros((1, 2)))  # the 500th step
    assert bool(done) and info["timeout"].tolist() == [True] and info["success"].tolist() == [False]


def test_multi_arrival_keeps_moving_and_team_mixing(multi):
    # agent 0 arrives on the first step; agent 1 stands still far from everything
    state = multi.start([(5.15, 5.5, 0.0), (5.5, 2.5, 0.0)], [(5.5, 5.5), (5.5, 8.5)], vel=[[1.0, 0.0], [0.0, 0.0]])
    action = jnp.array([[1.0, 0.0], [0.0, 0.0], [1.0, 1.0], [1.0, 1.0]])
    _, state, reward, done, info = multi.step(state, action)
    own = np.array([4.0 - 0.01, -0.01])
    mixed = 0.5 * own + 0.5 * own.mean()
    assert reward.shape == (4,) and np.asarray(reward) == pytest.approx([*mixed, 0.0, 0.0], abs=1e-6)
    assert not bool(done) and info["success"].tolist() == [True, False, False, False]
    # the arrived robot keeps moving and now earns nothing itself; the team term still mixes
    _, state, reward, done, info = multi.step(state, action)
    assert float(state.pos[0, 0]) == pytest.approx(5.35, abs=1e-5)
    own = np.array([0.0, -0.01])
    assert np.asarray(reward[:2]) == pytest.approx(0.5 * own + 0.5 * own.mean(), abs=1e-6)
    assert info["success"].tolist() == [True, False, False, False] and not bool(done)
    # inactive slots never move
    assert np.asarray(state.pos[2:]).tolist() == [[0.0, 0.0], [0.0, 0.0]]


def test_multi_collision_freezes_and_episode_ends_when_all_done(multi):
    # agent 0 drives at 1 m/s into agent 1 standing 0.25 m past its front face; both collide on step 3
    state = multi.start([(4.75, 5.5, 0.0), (5.5, 5.5, 0.0)], [(9.5, 5.5), (5.5, 8.5)], vel=[[1.0, 0.0], [0.0, 0.0]])
    action = jnp.zeros((4, 2)).at[0, 0].set(1.0)
    for _ in range(2):
        _, state, reward, done, info = multi.step(state, action)
        assert not bool(done) and info["collision"].tolist() == [False] * 4
    _, state, reward, done, info = multi.step(state, action)  # agent 0 at 5.05: its face at 5.30 > 5.25
    assert info["collision"].tolist() == [True, True, False, False] and bool(done)
    # each: -4 collision, -0.01 time, -0.1 for the other robot 0.2 m away; agent 0 also got 0.1 m closer
    own = np.array([-4.0 + 0.25 * 0.1 - 0.01 - 0.1, -4.0 - 0.01 - 0.1])
    assert np.asarray(reward) == pytest.approx([*(0.5 * own + 0.5 * own.mean()), 0.0, 0.0], abs=1e-5)
    # collided robots are frozen (were the episode to go on)
    frozen = multi.step(state.replace(done=jnp.bool_(False)), action)[1]
    assert np.asarray(frozen.pos[:2]) == pytest.approx(np.asarray(state.pos[:2]))
    assert np.asarray(frozen.vel[:2]).tolist() == [[0.0, 0.0], [0.0, 0.0]]


def test_multi_episode_runs_until_every_robot_is_done(multi):
    # agent 1 arrives at once; agent 0 stands still: the episode goes on
    state = multi.start([(1.5, 5.5, 0.0), (5.15, 2.5, 0.0)], [(9.5, 5.5), (5.5, 2.5)], vel=[[0.0, 0.0], [1.0, 0.0]])
    action = jnp.zeros((4, 2)).at[1, 0].set(1.0)
    _, state, _, done, info = multi.step(state, action)
    assert info["success"].tolist() == [False, True, False, False] and not bool(done)
    # agent 0 is put 0.05 m before a wall it is driving into: the last robot done ends the episode
    state = state.replace(pos=state.pos.at[0].set(jnp.array([1.3, 5.5])), theta=state.theta.at[0].set(math.pi),
                          vel=state.vel.at[0].set(jnp.array([1.0, 0.0])))
    _, state, reward, done, info = multi.step(state, jnp.zeros((4, 2)).at[0, 0].set(1.0))
    assert bool(done) and info["collision"].tolist() == [True, False, False, False]


def test_observation_layout(single):
    obs, state = single.reset(single.level([(1.5, 5.5, 0.0)], [(5.5, 9.5)]))
    assert obs.shape == (1, 205) and obs.dtype == np.float32
    obs = np.asarray(obs)[0]
    assert obs[100] == pytest.approx(6.0 / 6 - 0.5)  # ahead: 8.5 m of free floor, capped at 6 m
    assert obs[0] == pytest.approx(0.5 / 6 - 0.5)  # behind: the border wall 0.5 m away
    goal_distance = math.hypot(4, 4)
    assert obs[200:] == pytest.approx([-0.5, 0.0, goal_distance / 6 - 0.5, 0.25, 0.0], abs=1e-6)
    moving = single.start([(1.5, 5.5, math.pi / 2)], [(9.5, 5.5)], vel=[0.5, -0.3])
    obs = np.asarray(single.step(moving, jnp.array([[0.5, -0.3]]))[0])[0]
    # v = 0.5 -> 0, w = -0.3 -> -0.5; the goal ~8 m away reads as 6 m; it lies to the right (-π/2)
    assert obs[200:202] == pytest.approx([0.0, -0.5], abs=1e-6)
    # after the step: at (1.5, 5.55) heading π/2 - 0.03
    assert obs[202] == pytest.approx(0.5)
    assert obs[203] == pytest.approx((math.atan2(-0.05, 8.0) - (math.pi / 2 - 0.03)) / math.pi, abs=1e-5)


def test_sampling_distribution_and_determinism(multi):
    levels = jax.tree.map(np.asarray, multi.sample(multi.keys(64)))
    again = jax.tree.map(np.asarray, multi.sample(multi.keys(64)))
    other = jax.tree.map(np.asarray, multi.sample(multi.keys(64, seed=1)))
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(levels), jax.tree.leaves(again)))
    assert not np.array_equal(levels.occupancy, other.occupancy)
    walls = levels.occupancy[:, 1:-1, 1:-1].sum(axis=(1, 2))
    assert walls.min() >= 0 and walls.max() <= 47 and len(np.unique(walls)) > 20
    assert levels.occupancy[:, 0].all() and levels.occupancy[:, :, -1].all()  # the border
    assert (levels.num_agents == 4).all() and (levels.map_height == 11).all()
    for level in range(16):
        starts = levels.start_pos[level] - 0.5
        goals = levels.goal_pos[level] - 0.5
        assert np.array_equal(starts, np.round(starts)) and np.array_equal(goals, np.round(goals))  # cell centres
        s, g = starts.astype(int), goals.astype(int)
        assert not levels.occupancy[level][s[:, 1], s[:, 0]].any() and not levels.occupancy[level][g[:, 1], g[:, 0]].any()
        assert len({tuple(c) for c in s}) == 4 and len({tuple(c) for c in g}) == 4  # distinct starts, goals
        assert not (s == g).all(axis=1).any()  # a goal is never its own start
    assert (levels.start_theta >= -math.pi).all() and (levels.start_theta < math.pi).all()
    assert 0.0 < multi.solvable(levels).mean() < 1.0  # training levels are not filtered


def test_solvable_sampling_is_solvable(multi):
    levels = multi.sample_solvable(multi.keys(64))
    assert bool(multi.solvable(levels).all())
    assert (np.asarray(multi.metrics(levels)["shortest_path"]) >= 1).all()


def test_solvability_and_metrics_by_hand(single):
    # a wall column x = 5 cuts the room in two
    walls = [(5, y) for y in range(1, 10)]
    blocked = jax.tree.map(lambda x: x[None], single.level([(1.5, 1.5, 0.0)], [(9.5, 9.5)], walls))
    gap = jax.tree.map(lambda x: x[None], single.level([(1.5, 1.5, 0.0)], [(9.5, 9.5)], walls[1:]))  # (5, 1) open
    assert single.solvable(blocked).tolist() == [False] and single.solvable(gap).tolist() == [True]
    metrics = single.metrics(blocked)
    assert int(metrics["n_walls"][0]) == 9 and float(metrics["shortest_path"][0]) == -1
    # through the gap at (5, 1): 8 moves along y = 1, then 8 down x = 9
    assert float(single.metrics(gap)["shortest_path"][0]) == 16


def test_mutator_invariants(multi):
    levels = multi.sample(multi.keys(64, seed=5))
    mutated = jax.tree.map(np.asarray, multi.mutate(multi.keys(64, seed=6), levels, 12))
    levels = jax.tree.map(np.asarray, levels)
    assert (mutated.occupancy >= levels.occupancy).all()  # walls are only added
    assert (mutated.occupancy != levels.occupancy).any() and (mutated.goal_pos != levels.goal_pos).any()
    assert np.array_equal(mutated.start_pos, levels.start_pos) and np.array_equal(mutated.start_theta, levels.start_theta)
    for i in range(64):
        s = (mutated.start_pos[i] - 0.5).astype(int)
        g = mutated.goal_pos[i] - 0.5
        assert np.array_equal(g, np.round(g))
        g = g.astype(int)
        assert not mutated.occupancy[i][s[:, 1], s[:, 0]].any() and not mutated.occupancy[i][g[:, 1], g[:, 0]].any()
        assert len({tuple(c) for c in g}) == 4 and not (s == g).all(axis=1).any()
    unchanged = jax.tree.map(np.asarray, multi.mutate(multi.keys(64, seed=6), jax.tree.map(jnp.asarray, levels), 0))
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(unchanged), jax.tree.leaves(levels)))


def test_test_maps_load_pad_and_store(tmp_path, multi):
    maps = jaxnav.read_test_maps(TEST_MAPS)
    by_name = {m.name: m for m in maps}
    assert {"BlankTest", "CircleCross", "SingleNav1"} <= set(by_name)
    assert "single" in by_name["SingleNav1"].collections and "multi" in by_name["SingleNav1"].collections
    params = jaxnav.test_map_params(maps, multi.params)
    assert (params.height, params.width, params.num_agents) == (18, 18, 10)
    levels = jaxnav.test_map_levels(maps, params)
    i = [m.name for m in maps].index("BlankCross4")
    assert int(levels.num_agents[i]) == 4 and (int(levels.map_height[i]), int(levels.map_width[i])) == (7, 7)
    assert levels.occupancy[i, 7:, :].all() and levels.occupancy[i, :, 7:].all()  # padded with walls
    assert np.asarray(levels.start_pos[i, 4:]).tolist() == [[0.0, 0.0]] * 6
    # one Parquet level set holds every size and agent count; rows keep their real sizes
    path = levelsets.write(tmp_path / "maps.parquet", "jaxnav-multi", levels, params=params,
                           extra_columns={"name": [m.name for m in maps]})
    read = levelsets.read(path)
    assert read.params == params and read.column("solvable").all()
    assert read.table.column("map_height").to_pylist()[:2] == [7, 7]
    assert len(read.table.column("map")[0].as_py()) == 49 and len(read.table.column("start_theta")[-1].as_py()) == 10
    for a, b in zip(jax.tree.leaves(levels), jax.tree.leaves(read.levels)):
        assert np.array_equal(a, b)
    with pytest.raises(SflError, match="num_agents"):
        multi.env.levels_from_columns(read.table, params.replace(num_agents=4))  # 10 agents in 4 slots


def test_inactive_slots_do_nothing(multi):
    blank = [m for m in jaxnav.read_test_maps(TEST_MAPS) if m.name == "BlankTest"]  # 1 agent, 7x7
    level = jax.tree.map(lambda x: jnp.asarray(x[0]), jaxnav.test_map_levels(blank, multi.params))
    obs, state = multi.reset(level)
    _, state, reward, done, info = multi.step(state, jnp.ones((4, 2)))
    assert np.asarray(reward[1:]).tolist() == [0.0] * 3 and not bool(done)
    # the one robot's own reward (mixing with a team of one changes nothing)
    assert float(reward[0]) == pytest.approx(0.25 * (math.hypot(4, 4) - math.hypot(3.99, 4)) - 0.01, abs=1e-5)
    assert info["success"].tolist() == [False] * 4 and info["collision"].tolist() == [False] * 4


def test_arrow_round_trip_is_bit_identical(multi):
    levels = jax.tree.map(np.asarray, multi.mutate(multi.keys(64, seed=2), multi.sample(multi.keys(64, seed=3)), 3))
    columns = multi.env.levels_to_columns(levels)
    assert list(columns) == multi.env.level_columns()
    table = pa.table(columns)
    assert table.schema.field("map").type == pa.list_(pa.bool_()) and table.schema.field("start_pos").type == pa.list_(pa.float32())
    assert table.column("map")[0].as_py() == levels.occupancy[0].reshape(-1).tolist()  # row-major [y][x]
    assert table.column("start_pos")[0].as_py() == levels.start_pos[0].reshape(-1).tolist()  # x, y per agent
    back = multi.env.levels_from_columns(table, multi.params)
    for a, b in zip(jax.tree.leaves(levels), jax.tree.leaves(back)):
        assert a.dtype == b.dtype and np.array_equal(a, b)


def test_render(multi):
    level = multi.level([(1.5, 1.5, 0.0), (5.5, 5.5, math.pi / 2)], [(9.5, 9.5), (1.5, 9.5)], walls=[(3, 3)])
    image = np.asarray(multi.env.render(level, multi.params))
    tile = jaxnav.render.TILE
    assert image.shape == (11 * tile, 11 * tile, 3) and image.dtype == np.uint8
    assert (image[int(3.5 * tile), int(3.5 * tile)] == jaxnav.render.WALL).all()
    assert (image[int(7.5 * tile), int(7.5 * tile)] == jaxnav.render.FLOOR).all()
    assert (image[int(1.5 * tile), int(1.5 * tile)] == jaxnav.render.AGENT_COLOURS[0]).all()  # robot 0's body
    assert not (image[int(9.5 * tile), int(9.5 * tile)] == jaxnav.render.FLOOR).all()  # its goal
    _, state = multi.reset(level)
    drawn = np.asarray(jax.jit(multi.env.render, static_argnums=1)(state, multi.params))
    assert drawn.shape == image.shape and (drawn != image).any()  # LiDAR hits on the walls
