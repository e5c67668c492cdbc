"""Exact 2-D LiDAR geometry in float64 numpy, for checking implementations against (paper §3 and Appendix A).

Brute force, no grid traversal: every beam is intersected with every occupied cell (a unit box) and
with every other robot (a square in that robot's frame) by the slab test, and the nearest entry wins.
"""

from __future__ import annotations

import numpy as np


def _slab(origins, directions, lo, hi):
    """Entry distances t >= 0 of rays into axis-aligned boxes: origins/directions [..., 2] broadcast
    against lo/hi [..., 2]; inf on a miss, 0 when the origin is inside."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (lo - origins) / directions, (hi - origins) / directions
    # A zero direction component gives ±inf (origin outside that slab: a miss) or nan (on its edge).
    near = np.nanmax(np.minimum(t1, t2), axis=-1)
    far = np.nanmin(np.maximum(t1, t2), axis=-1)
    near = np.maximum(near, 0.0)
    return np.where(far >= near, near, np.inf)


def exact_ranges(occupancy, pos, theta, relative_angles, half: float, max_range: float, active=None):
    """float64 [A, B]: the distance from each robot's centre along theta_i + relative_angles[b] to the
    first occupied cell or other active robot (a square of half-side `half`), capped at max_range.

    occupancy: bool [H, W] indexed [y, x], 1 m cells with the origin at cell (0, 0)'s outer corner;
    pos [A, 2] (x, y) metres; theta [A] radians."""
    pos = np.asarray(pos, np.float64).reshape(-1, 2)
    theta = np.asarray(theta, np.float64).reshape(-1)
    relative_angles = np.asarray(relative_angles, np.float64)
    n = len(pos)
    active = np.ones(n, bool) if active is None else np.asarray(active, bool)
    ys, xs = np.nonzero(np.asarray(occupancy, bool))
    lo = np.stack([xs, ys], axis=1).astype(np.float64)  # [C, 2]
    out = np.empty((n, len(relative_angles)))
    for i in range(n):
        angles = theta[i] + relative_angles
        directions = np.stack([np.cos(angles), np.sin(angles)], axis=-1)  # [B, 2]
        best = _slab(pos[i], directions[:, None, :], lo[None], lo[None] + 1.0).min(axis=1)  # [B]
        for j in range(n):
            if j == i or not active[j]:
                continue
            c, s = np.cos(theta[j]), np.sin(theta[j])
            frame = np.array([[c, s], [-s, c]])  # world -> robot j's frame
            origin = frame @ (pos[i] - pos[j])
            box = _slab(origin, directions @ frame.T, np.full(2, -half), np.full(2, half))
            best = np.minimum(best, box)
        out[i] = np.minimum(best, max_range)
    return out
