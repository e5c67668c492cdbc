"""Score-analysis figures: each level score against success (or return) with marginal histograms and a
linear fit (paper Appendix H), and the buffer diagnostics over training (paper Table 7's quantities)."""

from __future__ import annotations

import numpy as np

from sfl_cli.plotting import plt, save

LABELS = {"learnability": "learnability", "maxmc": "MaxMC", "pvl": "PVL", "l1_value_loss": "L1 value loss",
          "value_std": "std of V", "success": "success rate", "mean_return": "mean return",
          "learnability_mean": "learnability (mean)", "learnability_median": "learnability (median)",
          "success_mean": "success rate (mean)", "success_median": "success rate (median)"}


def scores_against(table: dict, against: str, score_names, correlations: dict, path, title: str | None = None):
    """One panel per score: the score (y) of every level against `table[against]` (x), histograms of both
    on the margins, the least-squares line, and Pearson r in the panel's title. `correlations[name]` is
    {r, p, n} (r None when undefined). Levels with a non-finite value are left out."""
    figure = plt.figure(figsize=(3.4 * len(score_names), 3.6), layout="constrained")
    grid = figure.add_gridspec(1, len(score_names))
    x_all = np.asarray(table[against], np.float64)
    for cell, name in zip(grid, score_names):
        parts = cell.subgridspec(2, 2, width_ratios=(4, 1), height_ratios=(1, 4))
        axis = figure.add_subplot(parts[1, 0])
        top = figure.add_subplot(parts[0, 0], sharex=axis)
        right = figure.add_subplot(parts[1, 1], sharey=axis)
        y = np.asarray(table[name], np.float64)
        keep = np.isfinite(x_all) & np.isfinite(y)
        x, y = x_all[keep], y[keep]
        axis.scatter(x, y, s=10, alpha=0.5, linewidths=0)
        if against == "success":
            axis.set_xlim(-0.03, 1.03)
        top.hist(x, bins=20, color="C0")
        right.hist(y, bins=20, orientation="horizontal", color="C0")
        top.tick_params(labelbottom=False)
        right.tick_params(labelleft=False)
        stats = correlations[name]
        if stats["r"] is None:
            top.set_title(f"{LABELS[name]}: r undefined (n = {stats['n']})", fontsize=9)
        else:
            slope, intercept = np.polyfit(x, y, 1)
            ends = np.array([x.min(), x.max()])
            axis.plot(ends, slope * ends + intercept, color="C3", linewidth=1.5)
            top.set_title(f"{LABELS[name]}: r = {stats['r']:.2f} (p = {stats['p']:.2g}, n = {stats['n']})", fontsize=9)
        axis.set_xlabel(LABELS[against])
        axis.set_ylabel(LABELS[name])
    if title:
        figure.suptitle(title, fontsize=10)
    return save(figure, path)


def buffer_curves(runs, quantities, path):
    """One panel per quantity over training: a line per run (mean over seeds, band ± std over seeds).
    `runs` is [(label, DataFrame with env_steps, each quantity and its `_std`)]."""
    figure, axes = plt.subplots(2, 2, figsize=(10, 7), sharex=True, layout="constrained")
    for axis, quantity in zip(axes.flat, quantities):
        for index, (label, curves) in enumerate(runs):
            steps, mean, std = (curves[column].to_numpy(np.float64) for column in
                                ("env_steps", quantity, f"{quantity}_std"))
            axis.plot(steps, mean, color=f"C{index}", label=label)
            axis.fill_between(steps, mean - std, mean + std, color=f"C{index}", alpha=0.2, linewidth=0)
        axis.set_title(LABELS[quantity], fontsize=10)
    for axis in axes[-1]:
        axis.set_xlabel("environment steps")
    axes.flat[0].legend(fontsize=8)
    figure.suptitle("levels the curriculum trains on, over training (mean ± std over seeds)", fontsize=10)
    return save(figure, path)
