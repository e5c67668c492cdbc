"""JaxNav episodes: differential-drive robots, exact square collisions, rewards and observations
(paper §3 and Appendix A). One code path serves one robot and many: every per-agent quantity has a leading [A] axis.

Per-agent termination as in the published multi-agent code: a robot that collides freezes (and stays
an obstacle), a robot that arrives keeps moving (and can still collide), and the episode ends when
every robot has arrived or collided, or at `max_steps`.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct

from sfl_cli.envs.jaxnav import lidar
from sfl_cli.envs.jaxnav.level import Level, Params, active_mask

OBS_EXTRA = 5  # v, w, goal distance, goal bearing, λ after the ranges


@struct.dataclass
class State:
    occupancy: jax.Array  # bool [H, W]
    num_agents: jax.Array  # int32 [], active agents
    pos: jax.Array  # float32 [A, 2]
    theta: jax.Array  # float32 [A]
    vel: jax.Array  # float32 [A, 2], (v, w)
    goal_pos: jax.Array  # float32 [A, 2]
    arrived: jax.Array  # bool [A], reached its goal at some step
    collided: jax.Array  # bool [A], hit a wall or a robot at some step (frozen since)
    time: jax.Array  # int32 [], steps taken
    done: jax.Array  # bool [], the episode is over


def wrap(angle):
    """An angle in [-π, π)."""
    return (angle + jnp.pi) % (2 * jnp.pi) - jnp.pi


def obs_size(params: Params) -> int:
    return params.num_beams + OBS_EXTRA


def reset_to_level(key, level: Level, params: Params):
    del key  # deterministic given the level
    n = params.num_agents
    state = State(
        occupancy=level.occupancy,
        num_agents=level.num_agents,
        pos=level.start_pos,
        theta=level.start_theta,
        vel=jnp.zeros((n, 2), jnp.float32),
        goal_pos=level.goal_pos,
        arrived=jnp.zeros(n, jnp.bool_),
        collided=jnp.zeros(n, jnp.bool_),
        time=jnp.zeros((), jnp.int32),
        done=jnp.zeros((), jnp.bool_),
    )
    return observe(state, params), state


def observe(state: State, params: Params, ranges=None):
    """float32 [A, num_beams + 5]: ranges/max_range - 0.5, v/max_v - 0.5, w/max_w, clipped goal
    distance/max_range - 0.5, goal bearing relative to the heading/π, λ - 0.5."""
    if ranges is None:
        ranges = lidar.scan(state.occupancy, state.pos, state.theta, active_mask(state, params), params)
    to_goal = state.goal_pos - state.pos
    distance = jnp.clip(jnp.linalg.norm(to_goal, axis=-1), 0.0, params.max_range)
    bearing = wrap(jnp.arctan2(to_goal[:, 1], to_goal[:, 0]) - state.theta)
    extra = jnp.stack([
        state.vel[:, 0] / params.max_v - 0.5,
        state.vel[:, 1] / params.max_w,
        distance / params.max_range - 0.5,
        bearing / jnp.pi,
        jnp.full_like(distance, params.team_lambda - 0.5),
    ], axis=-1)
    return jnp.concatenate([ranges / params.max_range - 0.5, extra], axis=-1).astype(jnp.float32)


def squares_overlap(c1, theta1, half1, c2, theta2, half2):
    """Whether two squares (centre, rotation, half-side) intersect: the separating-axis test over the
    four edge normals; touching counts as overlapping. The 2-vector dot products are written out: as
    matrix products they compile to separate tiny dot ops."""
    def edges(theta):
        cos, sin = jnp.cos(theta), jnp.sin(theta)
        return (cos, sin), (-sin, cos)

    def dot(a, b):
        return a[0] * b[0] + a[1] * b[1]

    def radius(axis, u, v, half):  # the square's half-extent along `axis`
        return half * (jnp.abs(dot(axis, u)) + jnp.abs(dot(axis, v)))

    (u1, v1), (u2, v2) = edges(theta1), edges(theta2)
    offset = (c2[0] - c1[0], c2[1] - c1[1])
    overlap = True
    for axis in (u1, v1, u2, v2):
        overlap = overlap & (jnp.abs(dot(axis, offset)) <= radius(axis, u1, v1, half1) + radius(axis, u2, v2, half2))
    return overlap


def wall_collision(occupancy, pos, theta, params: Params):
    """Whether the robot square overlaps an occupied cell (off-grid cells count as occupied). Only the
    cells within the square's circumradius of its centre's cell are tested."""
    occupancy = jnp.asarray(occupancy)
    height, width = occupancy.shape
    reach = math.ceil(params.robot_side / math.sqrt(2))
    offsets = jnp.arange(-reach, reach + 1)
    cx = (jnp.floor(pos[0]).astype(jnp.int32) + offsets)[None, :]
    cy = (jnp.floor(pos[1]).astype(jnp.int32) + offsets)[:, None]
    cx, cy = jnp.broadcast_to(cx, (len(offsets),) * 2).ravel(), jnp.broadcast_to(cy, (len(offsets),) * 2).ravel()
    inside = (cx >= 0) & (cx < width) & (cy >= 0) & (cy < height)
    wall = ~inside | occupancy[jnp.clip(cy, 0, height - 1), jnp.clip(cx, 0, width - 1)]
    centres = jnp.stack([cx, cy], axis=-1) + 0.5
    overlap = jax.vmap(squares_overlap, in_axes=(None, None, None, 0, None, None))(
        pos, theta, params.robot_side / 2, centres, 0.0, 0.5
    )
    return jnp.any(wall & overlap)


def robot_collisions(pos, theta, active, params: Params):
    """bool [A]: robot i overlaps another active robot."""
    half = params.robot_side / 2
    pair = jax.vmap(jax.vmap(squares_overlap, in_axes=(None, None, None, 0, 0, None)), in_axes=(0, 0, None, None, None, None))
    overlap = pair(pos, theta, half, pos, theta, half)
    others = active[None, :] & ~jnp.eye(pos.shape[0], dtype=bool)
    return jnp.any(overlap & others, axis=1)


def near_obstacle(occupancy, pos, theta, active, params: Params):
    """bool [A]: some beam reads at most lidar_threshold. XLA fuses a scan into each of its consumers,
    so testing the observation's ranges would trace every beam twice; this traces walls only to the
    first whole metre beyond threshold + resolution, past which no reading can drop to the threshold
    (a wall in a row k rows away is at least k - 1 m off), and so matches the full scan's test exactly."""
    reach = min(float(math.floor(params.lidar_threshold + params.range_resolution) + 1), params.max_range)
    return jnp.any(lidar.scan(occupancy, pos, theta, active, params, reach) <= params.lidar_threshold, axis=-1)


def step(key, state: State, action, params: Params):
    """`action` float32 [A, 2] target (v, w). -> (obs [A, 205], state, reward [A], done [], info) with
    info["success"|"collision"|"timeout"] bool [A]: the agent's outcome so far (read them at `done`)."""
    del key  # deterministic dynamics
    active = active_mask(state, params)
    frozen = state.collided | state.done | ~active
    dv, dw = params.max_v_acc * params.dt, params.max_w_acc * params.dt
    v = jnp.clip(state.vel[:, 0] + jnp.clip(action[:, 0] - state.vel[:, 0], -dv, dv), 0.0, params.max_v)
    w = jnp.clip(state.vel[:, 1] + jnp.clip(action[:, 1] - state.vel[:, 1], -dw, dw), -params.max_w, params.max_w)
    v, w = jnp.where(frozen, 0.0, v), jnp.where(frozen, 0.0, w)
    heading = jnp.stack([jnp.cos(state.theta), jnp.sin(state.theta)], axis=-1)  # the old heading
    pos = state.pos + (v * params.dt)[:, None] * heading
    theta = jnp.where(frozen, state.theta, wrap(state.theta + w * params.dt))

    hits = jax.vmap(wall_collision, in_axes=(None, 0, 0, None))(state.occupancy, pos, theta, params)
    hits = (hits | robot_collisions(pos, theta, active, params)) & active & ~state.done
    new_collision = hits & ~state.collided
    collided = state.collided | hits
    distance_before = jnp.linalg.norm(state.pos - state.goal_pos, axis=-1)
    distance = jnp.linalg.norm(pos - state.goal_pos, axis=-1)
    was_done = state.arrived | state.collided | ~active
    arrival = ~was_done & ~state.done & (distance < params.goal_radius)
    arrived = state.arrived | arrival

    next_state = state.replace(
        pos=pos, theta=theta, vel=jnp.stack([v, w], axis=-1), arrived=arrived, collided=collided,
        time=state.time + 1,
    )
    ranges = lidar.scan(state.occupancy, pos, theta, active, params)
    reward = jnp.where(arrival, params.goal_reward, params.progress_weight * (distance_before - distance))
    reward = jnp.where(was_done, 0.0, reward + params.time_reward)
    reward += params.collision_reward * new_collision
    reward += params.lidar_reward * near_obstacle(state.occupancy, pos, theta, active, params)
    reward = jnp.where(active & ~state.done, reward, 0.0)
    team = jnp.sum(reward) / jnp.maximum(jnp.sum(active), 1)
    reward = jnp.where(active, params.team_lambda * reward + (1 - params.team_lambda) * team, 0.0)

    timeout = next_state.time >= params.max_steps
    done = state.done | jnp.all(arrived | collided | ~active) | timeout
    next_state = next_state.replace(done=done)
    info = {
        "success": arrived & active,
        "collision": collided & active,
        "timeout": timeout & ~arrived & ~collided & active,
    }
    return observe(next_state, params, ranges), next_state, reward.astype(jnp.float32), done, info
