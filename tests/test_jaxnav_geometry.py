"""JaxNav geometry against hand-worked answers and a brute-force numpy reference: LiDAR ranges
(walls, wall corners, other robots) and square collisions."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfl_cli import envs
from sfl_cli.envs.jaxnav import dynamics, lidar

from jaxnav_support import open_map

AHEAD, BEHIND, LEFT_OF_Y, RIGHT_OF_Y = 100, 0, 50, 150  # beams at 0, -π, -π/2 (towards -y), +π/2 (+y)


@pytest.fixture(scope="module")
def scan():
    """Exact ranges (resolution 0) and published quantised ranges, for 2 robots, compiled once."""
    params = envs.make("jaxnav-multi", num_agents=2).default_params
    exact = params.replace(range_resolution=0.0)
    fns = {name: jax.jit(lambda occ, pos, th, act, p=p: lidar.scan(occ, pos, th, act, p)) for name, p in
           (("exact", exact), ("published", params))}

    def run(occupancy, pos, theta, active=(True, False), kind="exact"):
        pos = np.asarray(pos, np.float32).reshape(-1, 2)
        pos = np.concatenate([pos, np.full((2 - len(pos), 2), 5.5, np.float32)])
        theta = np.resize(np.asarray(theta, np.float32), 2)
        return np.asarray(fns[kind](occupancy, pos, theta, np.asarray(active)))

    return run


def test_beams_cover_the_circle_once():
    angles = lidar.beam_angles(200)
    assert angles[0] == pytest.approx(-math.pi) and angles[AHEAD] == 0.0
    assert np.allclose(np.diff(angles), 2 * math.pi / 200)


def test_ranges_to_walls_in_an_open_room(scan):
    # robot at (1.5, 5.5) facing +x, one wall cell at (5, 5): its left face is 3.5 m ahead
    ranges = scan(open_map(walls=[(5, 5)]), [1.5, 5.5], 0.0)[0]
    assert ranges[AHEAD] == pytest.approx(3.5, abs=1e-5)
    assert ranges[BEHIND] == pytest.approx(0.5, abs=1e-5)  # the border cell x = 0 ends at x = 1
    assert ranges[LEFT_OF_Y] == pytest.approx(4.5, abs=1e-5)  # border row y = 0 ends at y = 1
    assert ranges[RIGHT_OF_Y] == pytest.approx(4.5, abs=1e-5)  # border row y = 10 starts at y = 10
    # the same beams when the robot faces -y: the map rotates with the heading
    turned = scan(open_map(walls=[(5, 5)]), [1.5, 5.5], -math.pi / 2)[0]
    assert turned[AHEAD] == pytest.approx(4.5, abs=1e-5) and turned[RIGHT_OF_Y] == pytest.approx(3.5, abs=1e-5)


def test_range_is_capped_and_quantised(scan):
    ranges = scan(open_map(), [1.5, 5.5], 0.0, kind="published")[0]
    assert ranges[AHEAD] == pytest.approx(6.0)  # 8.5 m to the far wall, capped at max_range
    near = scan(open_map(walls=[(3, 5)]), [1.52, 5.5], 0.0, kind="published")[0]
    assert near[AHEAD] == pytest.approx(1.50, abs=1e-5)  # 1.48 m rounds to the 0.05 m grid


def test_beam_that_clips_a_wall_corner(scan):
    # A beam from (1.5, 1.5) towards (3, 2.99) enters wall cell (3, 2) through its left edge at
    # y = 2.99 and would leave through its top edge at x ≈ 3.010: a 0.014 m chord, which the published
    # 120-sample march steps over, reading the far border wall instead.
    angle = math.atan2(1.49, 1.5)
    ranges = scan(open_map(walls=[(3, 2)]), [1.5, 1.5], angle)[0]
    assert ranges[AHEAD] == pytest.approx(math.hypot(1.5, 1.49), abs=1e-5)
    assert ranges[AHEAD] < 2.2  # a march missing the corner reads ≥ 6 m (capped)


def test_ranges_to_other_robots(scan):
    occupancy = open_map()
    # robot 1 at (4.5, 5.5) axis-aligned: its near face is at x = 4.25, 2.75 m ahead of robot 0
    ranges = scan(occupancy, [[1.5, 5.5], [4.5, 5.5]], [0.0, 0.0], active=(True, True))
    assert ranges[0, AHEAD] == pytest.approx(2.75, abs=1e-5)
    # robot 1 looks back (its beam BEHIND points at -x) and sees robot 0's face at x = 1.75
    assert ranges[1, BEHIND] == pytest.approx(4.5 - 1.75, abs=1e-5)
    # rotated by 45°: its corner points at robot 0, at x = 4.5 - 0.25·√2
    ranges = scan(occupancy, [[1.5, 5.5], [4.5, 5.5]], [0.0, math.pi / 4], active=(True, True))
    assert ranges[0, AHEAD] == pytest.approx(3.0 - 0.25 * math.sqrt(2), abs=1e-5)
    # an inactive robot is invisible
    assert scan(occupancy, [[1.5, 5.5], [4.5, 5.5]], [0.0, 0.0], active=(True, False))[0, AHEAD] == pytest.approx(6.0)


def _slab(origin, direction, lo, hi):
    """Entry distance of the ray into each axis-aligned box [lo, hi] (rows), inf on a miss."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - origin) / direction, (hi - origin) / direction
    near = np.nanmax(np.minimum(t1, t2), axis=-1)
    far = np.nanmin(np.maximum(t1, t2), axis=-1)
    return np.where(far >= np.maximum(near, 0.0), np.maximum(near, 0.0), np.inf)


def _reference_ranges(occupancy, pos, theta, half, num_beams, max_range):
    """Brute force in float64: every beam against every wall cell (a unit box) and every other robot
    (a box in that robot's frame)."""
    ys, xs = np.nonzero(occupancy)
    lo = np.stack([xs, ys], axis=1).astype(np.float64)
    out = np.empty((len(pos), num_beams))
    for i in range(len(pos)):
        for b, angle in enumerate(theta[i] + lidar.beam_angles(num_beams).astype(np.float64)):
            direction = np.array([np.cos(angle), np.sin(angle)])
            best = _slab(pos[i], direction, lo, lo + 1).min()
            for j in range(len(pos)):
                if j != i:
                    c, s = np.cos(theta[j]), np.sin(theta[j])
                    frame = np.array([[c, s], [-s, c]])
                    box = _slab(frame @ (pos[i] - pos[j]), frame @ direction, np.full(2, -half), np.full(2, half))
                    best = min(best, float(box))
            out[i, b] = min(best, max_range)
    return out


def test_ranges_match_brute_force_on_random_poses(scan):
    params = envs.make("jaxnav-multi", num_agents=2).default_params
    rng = np.random.default_rng(0)
    for _ in range(12):
        occupancy = open_map() | (rng.random((11, 11)) < rng.uniform(0.0, 0.6))
        free = np.argwhere(~occupancy)
        cells = free[rng.choice(len(free), 2, replace=False)]
        pos = cells[:, ::-1] + rng.uniform(0.25, 0.75, (2, 2))
        theta = rng.uniform(-np.pi, np.pi, 2)
        reference = _reference_ranges(occupancy, pos, theta, params.robot_side / 2, params.num_beams, params.max_range)
        exact = scan(occupancy, pos, theta, active=(True, True))
        published = scan(occupancy, pos, theta, active=(True, True), kind="published")
        assert np.abs(exact - reference).max() < 1e-4
        assert np.abs(published - reference).max() <= 0.06  # paper Appendix A: within 0.06 m of the geometry


@pytest.fixture(scope="module")
def collide():
    params = envs.make("jaxnav").default_params
    wall = jax.jit(lambda occ, pos, th: dynamics.wall_collision(occ, pos, th, params))
    robots = jax.jit(lambda pos, th: dynamics.robot_collisions(pos, th, jnp.ones(2, bool), params))
    return wall, robots


@pytest.mark.parametrize("x, theta, expected", [
    (1.74, 0.0, False),  # right edge at 1.99, wall cell (2, 5) starts at x = 2
    (1.76, 0.0, True),  # right edge at 2.01
    (2.0 - 0.25 * math.sqrt(2) - 0.005, math.pi / 4, False),  # a corner 0.005 m short of the wall
    (2.0 - 0.25 * math.sqrt(2) + 0.005, math.pi / 4, True),
    (1.5, 0.3, False),  # at the cell centre: 0.25·(cos + sin) < 0.5 for any heading
])
def test_robot_against_a_wall_cell(collide, x, theta, expected):
    wall, _ = collide
    assert bool(wall(open_map(walls=[(2, 5)]), jnp.array([x, 5.5]), jnp.float32(theta))) is expected


def test_robot_touching_a_wall_only_diagonally(collide):
    wall, _ = collide
    occupancy = open_map(walls=[(2, 6)])  # the cell below-right of cell (1, 5)
    # at (1.76, 5.76) axis-aligned the square reaches (2.01, 6.01): inside the wall cell's corner
    assert bool(wall(occupancy, jnp.array([1.76, 5.76]), jnp.float32(0.0)))
    # rotated 45° at the same centre its corners point along the axes; along the diagonal towards
    # the wall corner (2, 6), 0.24·√2 ≈ 0.34 m away, the square reaches only 0.25 m (an edge midpoint)
    assert not bool(wall(occupancy, jnp.array([1.76, 5.76]), jnp.float32(math.pi / 4)))


@pytest.mark.parametrize("second, theta, expected", [
    ((5.99, 5.5), 0.0, True),  # faces 0.01 m apart overlap
    ((6.01, 5.5), 0.0, False),
    ((5.5 + 0.25 + 0.25 * math.sqrt(2) - 0.01, 5.5), math.pi / 4, True),  # a corner into a face
    ((5.5 + 0.25 + 0.25 * math.sqrt(2) + 0.01, 5.5), math.pi / 4, False),
    # diagonal neighbours: axis-aligned squares 0.49 apart in x and y overlap; offset (0.6, 0.6) and
    # rotated by 45°, the diagonal separates them (0.6·√2 ≈ 0.85 > 0.25·√2 + 0.25)
    ((5.99, 5.99), 0.0, True),
    ((6.1, 6.1), math.pi / 4, False),
])
def test_two_robots(collide, second, theta, expected):
    _, robots = collide
    pos = jnp.array([[5.5, 5.5], second], jnp.float32)
    hits = robots(pos, jnp.array([0.0, theta], jnp.float32))
    assert hits.tolist() == [expected, expected]
