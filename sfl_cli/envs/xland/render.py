"""An RGB picture of an XLand grid in xminigrid's colours and shapes, computed in JAX (jit/vmap-able).

xminigrid's own renderer is numpy, one tile at a time (and drawing its 780 tile images takes about a
minute on a small CPU); here each (tile, colour) image is drawn once from vectorised shape masks into an
atlas, and a grid is one gather from it.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np
from xminigrid.core.constants import NUM_COLORS, NUM_TILES, Tiles
from xminigrid.rendering.rgb_render import COLORS_MAP

TILE = 16
GRID_LINE = np.array([100, 100, 100], dtype=np.uint8)
AGENT_COLOR = np.array([255, 0, 0], dtype=np.uint8)


def _coords():
    c = (np.arange(TILE) + 0.5) / TILE
    y, x = np.meshgrid(c, c, indexing="ij")
    return x, y


def _triangle(x, y, a, b, c):
    def side(p, q):
        return (x - q[0]) * (p[1] - q[1]) - (p[0] - q[0]) * (y - q[1])

    d1, d2, d3 = side(a, b), side(b, c), side(c, a)
    return ~(((d1 < 0) | (d2 < 0) | (d3 < 0)) & ((d1 > 0) | (d2 > 0) | (d3 > 0)))


def _rect(x, y, x0, x1, y0, y1):
    return (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)


def _shape_masks() -> dict[int, np.ndarray]:
    """Per tile kind, the pixels drawn in the tile's colour (upstream's geometry)."""
    x, y = _coords()
    circle = lambda cx, cy, r: (x - cx) ** 2 + (y - cy) ** 2 <= r**2
    radius = 0.35  # a flat-topped regular hexagon
    hexagon = (np.abs(y - 0.5) <= radius * np.sqrt(3) / 2) & (
        np.sqrt(3) * np.abs(x - 0.5) + np.abs(y - 0.5) <= np.sqrt(3) * radius)
    key = (_rect(x, y, 0.50, 0.63, 0.31, 0.88) | _rect(x, y, 0.38, 0.50, 0.59, 0.66)
           | _rect(x, y, 0.38, 0.50, 0.81, 0.88) | (circle(0.56, 0.28, 0.19) & ~circle(0.56, 0.28, 0.064)))
    return {
        Tiles.BALL: circle(0.5, 0.5, 0.31),
        Tiles.SQUARE: _rect(x, y, 0.25, 0.75, 0.25, 0.75),
        Tiles.PYRAMID: _triangle(x, y, (0.15, 0.8), (0.85, 0.8), (0.5, 0.2)),
        Tiles.HEX: hexagon,
        Tiles.STAR: _triangle(x, y, (0.15, 0.75), (0.85, 0.75), (0.5, 0.15))
        | _triangle(x, y, (0.15, 0.3), (0.85, 0.3), (0.5, 0.9)),
        Tiles.KEY: key,
        Tiles.DOOR_OPEN: _rect(x, y, 0.88, 1.0, 0.0, 1.0) & ~_rect(x, y, 0.92, 0.96, 0.04, 0.96),
    }


@functools.cache
def atlas() -> np.ndarray:
    """uint8 [NUM_TILES, NUM_COLORS, TILE, TILE, 3]."""
    x, y = _coords()
    lines = (x < 1 / TILE) | (y < 1 / TILE)
    shapes = _shape_masks()
    images = np.zeros((NUM_TILES, NUM_COLORS, TILE, TILE, 3), dtype=np.uint8)
    for color in range(NUM_COLORS):
        rgb = np.asarray(COLORS_MAP[color], dtype=np.float64)
        floor = np.where(lines[..., None], GRID_LINE, 0).astype(np.uint8)
        for tile in range(NUM_TILES):
            image = floor.copy()
            if tile == Tiles.FLOOR:
                image = np.where(lines[..., None], GRID_LINE, rgb / 2).astype(np.uint8)
            elif tile in (Tiles.WALL, Tiles.EMPTY):
                image[:] = rgb if tile == Tiles.WALL else 0
            elif tile == Tiles.GOAL:
                image = np.where(lines[..., None], GRID_LINE, rgb).astype(np.uint8)
            elif tile in (Tiles.DOOR_LOCKED, Tiles.DOOR_CLOSED):
                inner = _rect(x, y, 0.06, 0.94, 0.06, 0.94)
                fill = 0.45 * rgb if tile == Tiles.DOOR_LOCKED else np.zeros(3)
                image = np.where(inner[..., None], fill, rgb).astype(np.uint8)
                if tile == Tiles.DOOR_CLOSED:  # a handle
                    image[(x - 0.75) ** 2 + (y - 0.5) ** 2 <= 0.1**2] = rgb.astype(np.uint8)
            else:
                image[shapes[tile]] = rgb.astype(np.uint8)
            images[tile, color] = image
    return images


@functools.cache
def agent_masks() -> np.ndarray:
    """bool [4, TILE, TILE]: the agent's triangle facing xminigrid's directions up, right, down, left."""
    x, y = _coords()
    right = _triangle(x, y, (0.12, 0.19), (0.87, 0.50), (0.12, 0.81))
    return np.stack([np.rot90(right, 1 - k) for k in range(4)])


def render_grid(grid, agent_position, agent_direction) -> jnp.ndarray:
    """grid uint8 [H, W, 2] (tile, colour), agent (row, column) and direction -> uint8 [H·TILE, W·TILE, 3]."""
    height, width = grid.shape[:2]
    tiles = jnp.asarray(atlas())[grid[..., 0], grid[..., 1]]  # [H, W, TILE, TILE, 3]
    image = tiles.transpose(0, 2, 1, 3, 4).reshape(height * TILE, width * TILE, 3)
    rows = jnp.arange(height * TILE)[:, None]
    cols = jnp.arange(width * TILE)[None, :]
    inside = (rows // TILE == agent_position[0]) & (cols // TILE == agent_position[1])
    mask = jnp.asarray(agent_masks())[agent_direction][rows % TILE, cols % TILE] & inside
    return jnp.where(mask[..., None], jnp.asarray(AGENT_COLOR), image).astype(jnp.uint8)
