"""Exact LiDAR: ray-grid traversal against wall cells and ray-square intersection against robots.

The published code marched 120 samples per beam and so stepped through wall corners (paper §3 and Appendix A). Here
a beam's hit is the first point where it enters an occupied cell, found row by row: within a grid row
the beam covers one interval of x, and the first wall cell it meets there is the lowest set bit, at or
beyond the entry column, of that row's occupancy packed into integers. Only the ceil(max_range) + 1
rows from the robot's own row in the beam's y direction can be reached, and each is handled with the
same elementwise arithmetic, unrolled, with no per-beam gathers (which XLA's CPU backend does not
vectorise) and no [rows, beams] intermediates, so that a whole scan compiles to one fused loop.
"""

from __future__ import annotations

import math

import numpy as np

import jax
import jax.numpy as jnp

_EPS = 1e-9
_WORD = 31  # bits used per int32 word, so that words stay positive


def beam_angles(num_beams: int) -> np.ndarray:
    """Beam directions relative to the heading: evenly over the full circle from -π, without the
    duplicate backward beam that the published linspace(-π, π, n) had."""
    return (-np.pi + 2 * np.pi * np.arange(num_beams) / num_beams).astype(np.float32)


def _pack_rows(cells):
    """bool [R, N] -> int32 [words, R]: each row in words of _WORD bits, bit i of word k = cell 31k + i."""
    words = []
    for k in range(0, cells.shape[1], _WORD):
        chunk = cells[:, k : k + _WORD].astype(jnp.int32)
        words.append(jnp.sum(chunk << jnp.arange(chunk.shape[1]), axis=1))
    return jnp.stack(words)


def _lowest_bit(m):
    """Index of the lowest set bit of positive int32 `m`: the exponent of the float of its lowest power
    of two (exact below 2^31), which vectorises where a count-trailing-zeros may not."""
    low = (m & -m).astype(jnp.float32)
    return (jax.lax.bitcast_convert_type(low, jnp.int32) >> 23) - 127


def wall_ranges(occupancy, origin, cos, sin, max_range: float):
    """float32 [B]: distance from `origin` along each direction (cos, sin) [B] to the first occupied
    cell (cells off the grid count as occupied), capped at max_range; 0 if the origin's cell is occupied.

    Each beam is traced in the grid mirrored so that it runs towards +x and +y (x -> width - x when
    it points left, y -> height - y when down). Row k = 0, 1, .. is the k-th row the beam passes
    through; its bits are the row's cells in the beam's x order, behind an off-grid wall on either end
    (bit c + 1 = mirrored column c), and rows off the grid are all wall.
    """
    height, width = occupancy.shape
    rows = int(math.ceil(max_range)) + 1
    padded = jnp.pad(occupancy, ((rows, rows), (1, 1)), constant_values=True)
    packed = jnp.stack([_pack_rows(padded), _pack_rows(padded[:, ::-1])])  # [right/left, words, rows]
    px, py = origin[0], origin[1]
    # the robot's row going up, and going down (one lower when it is on a grid line)
    j_up = jnp.floor(py).astype(jnp.int32)
    j_down = height - 1 - jnp.floor(height - py).astype(jnp.int32)
    up_rows = jax.lax.dynamic_slice_in_dim(packed, j_up + rows, rows, axis=2)
    down_rows = jax.lax.dynamic_slice_in_dim(packed, j_down + 1, rows, axis=2)[:, :, ::-1]
    # a direction component of 0 becomes a tiny positive one: its crossings lie far beyond max_range
    dx, dy = jnp.where(jnp.abs(cos) > _EPS, cos, _EPS), jnp.where(jnp.abs(sin) > _EPS, sin, _EPS)
    left, down = dx < 0, dy < 0
    ax, inv_x, inv_y = jnp.abs(dx), 1.0 / jnp.abs(dx), 1.0 / jnp.abs(dy)
    qx, qy = jnp.where(left, width - px, px), jnp.where(down, height - py, py)  # mirrored origin
    first_line = (jnp.floor(qy) - qy) * inv_y  # t at the bottom edge of the robot's (mirrored) row
    t = jnp.full(cos.shape, max_range)
    t_in = jnp.zeros(cos.shape)
    for k in range(rows):
        t_out = first_line + (k + 1) * inv_y
        start = jnp.minimum(jnp.floor(qx + t_in * ax).astype(jnp.int32), width) + 1  # bit of the entry cell
        first, seen = None, None  # the lowest set bit at or after `start`, over the words
        for w in range(packed.shape[1]):
            bits = jnp.where(down, jnp.where(left, down_rows[1, w, k], down_rows[0, w, k]),
                             jnp.where(left, up_rows[1, w, k], up_rows[0, w, k]))
            shift = jnp.clip(start - _WORD * w, 0, _WORD)
            bits = (bits >> shift) << shift
            found = _WORD * w + _lowest_bit(bits)
            first = found if first is None else jnp.where(seen != 0, first, found)
            seen = bits if seen is None else seen | bits
        # the wall cell's near face, or the row's entry if the entry cell is the wall
        hit = jnp.maximum(t_in, ((first - 1).astype(jnp.float32) - qx) * inv_x)
        t = jnp.where(hit <= t_out, jnp.minimum(t, hit), t)
        t_in = t_out
    return t


def square_ranges(origin, cos, sin, centre, theta, half: float):
    """float32 [B]: distance from `origin` along each direction (cos, sin) [B] to the square of
    half-side `half` at `centre` rotated by `theta` (slab test in the square's frame); inf or more than
    1e8 on a miss, 0 if the origin is inside."""
    c, s = jnp.cos(theta), jnp.sin(theta)
    rel = origin - centre
    near, far = [], []
    for o, d in ((c * rel[0] + s * rel[1], c * cos + s * sin), (c * rel[1] - s * rel[0], c * sin - s * cos)):
        # a component of 0 becomes a tiny one: both slab crossings are then huge, of one sign if the
        # origin is outside the slab (a miss within range) and of both if it is inside (no limit)
        inv = 1.0 / jnp.where(jnp.abs(d) > _EPS, d, _EPS)
        t1, t2 = (-half - o) * inv, (half - o) * inv
        near.append(jnp.minimum(t1, t2))
        far.append(jnp.maximum(t1, t2))
    t_near, t_far = jnp.maximum(*near), jnp.minimum(*far)
    return jnp.where(t_far >= jnp.maximum(t_near, 0.0), jnp.maximum(t_near, 0.0), jnp.inf)


def scan(occupancy, pos, theta, active, params, reach=None):
    """Ranges [A, num_beams] seen by every robot: walls and the other active robots, capped at
    max_range, rounded to the range resolution and clipped to [min_range, max_range].

    `reach` (metres, at most max_range) traces walls only that far, as if max_range were `reach`:
    readings below `reach` (less the rounding) are those of the full scan, at a fraction of the rows."""
    beams = beam_angles(params.num_beams).astype(np.float64)
    beam_cos, beam_sin = jnp.asarray(np.cos(beams), jnp.float32), jnp.asarray(np.sin(beams), jnp.float32)
    heading_cos, heading_sin = jnp.cos(theta)[:, None], jnp.sin(theta)[:, None]
    cos = heading_cos * beam_cos - heading_sin * beam_sin  # [A, B], by angle addition
    sin = heading_sin * beam_cos + heading_cos * beam_sin
    reach = params.max_range if reach is None else reach
    ranges = jax.vmap(wall_ranges, in_axes=(None, 0, 0, 0, None))(occupancy, pos, cos, sin, reach)
    n = pos.shape[0]
    if n > 1:
        others = (np.arange(n)[:, None] + np.arange(1, n)[None, :]) % n  # [A, A-1], every robot but i
        per_robot = jax.vmap(square_ranges, in_axes=(0, 0, 0, 0, 0, None))
        for k in range(n - 1):  # a running minimum, so that no [A, A-1, B] array is materialised
            seen = others[:, k]
            robots = per_robot(pos, cos, sin, pos[seen], theta[seen], params.robot_side / 2)
            ranges = jnp.where(active[seen][:, None], jnp.minimum(ranges, robots), ranges)
    if params.range_resolution > 0:
        ranges = jnp.round(ranges / params.range_resolution) * params.range_resolution
    return jnp.clip(ranges, params.min_range, params.max_range).astype(jnp.float32)
