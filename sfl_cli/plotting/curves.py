"""Training curves (`sfl curves`): one panel per metric, one line per run (mean over seeds) with its band."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from matplotlib.ticker import EngFormatter

from sfl_cli.plotting import plt, save


def _line(curve: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x, mean and the band's (low, high) of one curve: its bootstrap CI where it has one, else mean ± SE (no
    band where it is undefined)."""
    as_array = lambda values: np.array([np.nan if value is None else value for value in values], np.float64)
    x, mean, se = as_array(curve["x"]), as_array(curve["mean"]), as_array(curve["se"])
    if "ci" in curve:
        return x, mean, (as_array(curve["ci"][0]), as_array(curve["ci"][1]))
    return x, mean, (mean - se, mean + se)


def curves_figure(report: dict, path, columns: int = 3):
    """The `sfl curves` report drawn: a grid of panels (at most `columns` wide), x the report's counter."""
    metrics = report["metrics"]
    columns = min(columns, len(metrics))
    rows = math.ceil(len(metrics) / columns)
    figure, axes = plt.subplots(rows, columns, figsize=(4.4 * columns, 3.4 * rows), squeeze=False,
                                layout="constrained")
    for axis, metric in zip(axes.flat, metrics):
        for index, run in enumerate(report["runs"]):
            x, mean, (low, high) = _line(run["metrics"][metric])
            colour = f"C{index}"
            axis.plot(x, mean, color=colour, marker="o" if len(x) == 1 else None,
                      label=f"{Path(run['run']).name} ({run['method']}, {len(run['seeds'])} seed(s))")
            axis.fill_between(x, low, high, color=colour, alpha=0.2, linewidth=0)
        if "success" in metric:
            axis.set_ylim(-0.02, 1.02)
        axis.set_title(metric, fontsize=9)
        axis.set_xlabel(report["x_label"], fontsize=8)
        axis.xaxis.set_major_formatter(EngFormatter(sep=""))  # 20M, not an offset "1e8" over the label
        axis.grid(True, alpha=0.3)
    for axis in axes.flat[len(metrics):]:
        axis.axis("off")
    axes.flat[0].legend(fontsize=8)
    smoothing = f", trailing moving average over {report['smooth']} points" if report["smooth"] > 1 else ""
    band = (f"mean, {report['ci_level']:g} % bootstrap CI over seeds" if report.get("band") == "ci"
            else "mean ± SE over seeds")
    figure.suptitle(f"{report['env']} against {report['x']}: {band}{smoothing}", fontsize=10)
    return save(figure, path)
