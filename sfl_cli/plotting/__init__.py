"""Every figure sfl draws: helpers and level renders here, one module per topic beside it (cvar, scores, ...).
Figures are written atomically (a temporary file, then a rename)."""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from sfl_cli.atomic import atomic_path  # noqa: E402


def save(figure, path) -> Path:
    path = Path(path)
    with atomic_path(path) as temporary:
        figure.savefig(temporary, format=path.suffix.lstrip(".") or "png", dpi=150, bbox_inches="tight")
    plt.close(figure)
    return path


def level_grid(images, captions, path, columns: int | None = None, title: str | None = None) -> Path:
    """A grid of level images (uint8 RGB), each with a caption underneath."""
    count = len(images)
    columns = columns or min(count, 4 if count <= 8 else 8)
    rows = math.ceil(count / columns)
    figure, axes = plt.subplots(rows, columns, figsize=(2.4 * columns, 2.9 * rows), squeeze=False,
                                layout="constrained")
    for index, axis in enumerate(axes.flat):
        axis.axis("off")
        if index < count:
            axis.imshow(images[index], interpolation="nearest")
            axis.set_title(captions[index], fontsize=8)
    if title:
        figure.suptitle(title, fontsize=10)
    return save(figure, path)


def render_level_set(level_set_path, output, indices=None, first: int | None = None,
                     columns: int | None = None) -> dict:
    """Render chosen rows of a level set into one captioned grid; returns what was drawn."""
    import jax
    import numpy as np

    from sfl_cli import levelsets
    from sfl_cli.errors import SflError

    level_set = levelsets.read(level_set_path)
    total = len(level_set)
    if indices is None:
        indices = list(range(min(first or 16, total)))
    bad = [i for i in indices if not 0 <= i < total]
    if bad:
        raise SflError(f"index {bad[0]} is out of range: {level_set_path} holds {total} levels (0..{total - 1})")
    if not indices:
        raise SflError("nothing to render: give --first N with N > 0 or --index")
    env, params = level_set.env, level_set.params
    chosen = jax.tree.map(lambda x: np.asarray(x)[np.asarray(indices)], level_set.levels)
    images = list(np.asarray(jax.jit(jax.vmap(lambda level: env.render(level, params)))(chosen)))
    extent = env.render_extent(chosen, params)
    if extent is not None:  # crop maps padded to a common shape back to their real size
        images = [image[:rows, :columns] for image, (rows, columns) in zip(images, extent)]
    table = level_set.table.take(indices)
    names = table.column("name").to_pylist() if "name" in table.column_names else None
    ids = table.column("level_id").to_pylist()
    captions = [f"{names[row] if names else f'level {level_id}'}\n{detail}"
                for row, (level_id, detail) in enumerate(zip(ids, _caption_details(table)))]
    level_grid(images, captions, output, columns=columns, title=f"{Path(level_set_path).name} ({env.name})")
    return {"output": str(output), "levels": indices, "captions": captions}


def _caption_details(table) -> list[str]:
    """A caption's second line per level: solvability and shortest path for mazes and maps, the size
    of the rule chain for XLand rulesets (which have no path)."""
    column = lambda name: table.column(name).to_pylist()
    if "num_rules" in table.column_names:
        return [f"{rules} rules · chain depth {depth}" for rules, depth in zip(column("num_rules"), column("chain_depth"))]
    paths = column("shortest_path") if "shortest_path" in table.column_names else [None] * table.num_rows
    return [f"{'solvable' if solvable else 'unsolvable'} · {'no path' if path is None else f'path {path:.4g}'}"
            for solvable, path in zip(column("solvable"), paths)]
