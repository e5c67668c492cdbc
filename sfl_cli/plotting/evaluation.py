"""Figures of the evaluation commands: CVaR against α with mean success, domination heatmaps, and
success on the hand-designed test levels."""

from __future__ import annotations

import math

import numpy as np

from sfl_cli.plotting import plt, save


def _missing(value) -> bool:
    return value is None or math.isnan(value)


def _band(values: dict) -> tuple[float, float, float]:
    """(mean, distance down, distance up): the bootstrap interval when there is one, else ± SE (0 if none).

    A distance is never below 0: a mean summed in another order than its interval's bounds can lie a rounding
    error outside them (0.6999999999999998 in [0.7, 0.7]), and matplotlib refuses negative error bars."""
    mean = values["mean"]
    if "ci" in values:
        low, high = values["ci"]
        return (mean, 0.0 if _missing(low) else max(0.0, mean - low),
                0.0 if _missing(high) else max(0.0, high - mean))
    se = 0.0 if _missing(values["se"]) else values["se"]
    return mean, se, se


def _spread(values: dict) -> str:
    """How a figure names its bands: "95 % bootstrap CI" or "mean ± SE over seeds"."""
    return f"{values['ci_level']:g} % bootstrap CI" if "ci" in values else "mean ± SE over seeds"


def cvar_figure(report: dict, path):
    """Left: CVaR of success against α (log x), mean ± SE over seeds (or the bootstrap interval), one line
    per run. Right: mean success over all levels per run, with the same error bars."""
    figure, (curve, bars) = plt.subplots(1, 2, figsize=(11, 4), width_ratios=[2, 1], layout="constrained")
    labels = []
    for index, run in enumerate(report["runs"]):
        alphas = [float(alpha) for alpha in run["cvar"]]
        mean, down, up = np.array([_band(values) for values in run["cvar"].values()]).T
        colour = f"C{index}"
        curve.plot(alphas, mean, marker="o", color=colour, label=run["run"])
        curve.fill_between(alphas, mean - down, mean + up, color=colour, alpha=0.2, linewidth=0)
        run_mean, run_down, run_up = _band(run["mean_success"])
        bars.bar(index, run_mean, yerr=[[run_down], [run_up]], color=colour, capsize=4)
        labels.append(run["run"])
    curve.set_xscale("log")
    ticks = sorted({float(alpha) for run in report["runs"] for alpha in run["cvar"]})
    curve.set_xticks(ticks, [f"{alpha:g}" for alpha in ticks], fontsize=8)
    curve.minorticks_off()
    curve.set_xlabel("α (% worst levels)")
    curve.set_ylabel("CVaR of success")
    curve.set_ylim(-0.02, 1.02)
    curve.grid(True, which="both", alpha=0.3)
    curve.legend(fontsize=8)
    counted = ("CVaR, episodes per level not recorded" if report["episodes"] is None
               else f"CVaR over {report['episodes']} episodes per level")
    curve.set_title(f"{counted} "
                    f"({_spread(report['runs'][0]['mean_success'])})", fontsize=9)
    bars.set_xticks(range(len(labels)), labels, rotation=20, ha="right", fontsize=8)
    bars.set_ylabel("mean success")
    bars.set_ylim(0, 1.02)
    bars.set_title("mean success over all levels", fontsize=9)
    return save(figure, path)


def domination_figure(report: dict, path):
    """One heatmap per compared run: levels binned by A's success (x) and the other run's (y) on
    [0, 1]², colour log(count + 1), the count written in each cell, and the y = x line; the title gives
    the fractions of levels and the probability of improvement P(A > B) (with its interval, if any)."""
    comparisons = report["comparisons"]
    figure, axes = plt.subplots(1, len(comparisons), figsize=(4.6 * len(comparisons), 4.4), squeeze=False,
                                layout="constrained")
    for axis, comparison in zip(axes[0], comparisons):
        counts = np.asarray(comparison["counts"])
        bins = counts.shape[0]
        image = axis.imshow(np.log(counts.T + 1), origin="lower", extent=(0, 1, 0, 1), cmap="viridis",
                            aspect="equal", interpolation="nearest")
        peak = np.log(counts.max() + 1)
        for i in range(bins):
            for j in range(bins):
                shade = "black" if np.log(counts[i, j] + 1) > 0.6 * peak and peak > 0 else "white"
                axis.text((i + 0.5) / bins, (j + 0.5) / bins, str(counts[i, j]), ha="center", va="center",
                          fontsize=6, color=shade)
        axis.plot([0, 1], [0, 1], color="white", linestyle="--", linewidth=1)
        axis.set_xlim(0, 1)
        axis.set_ylim(0, 1)
        axis.set_xlabel(f"{report['reference']} success")
        axis.set_ylabel(f"{comparison['run']} success")
        improvement = comparison["probability_of_improvement"]
        interval = improvement.get("ci")
        shown = f"{improvement['value']:.3f}" + ("" if interval is None else
                                                  f" [{interval[0]:.3f}, {interval[1]:.3f}], "
                                                  f"{improvement['ci_level']:g} % bootstrap CI")
        axis.set_title(f"better {comparison['better']:.1%} · equal {comparison['equal']:.1%} · "
                       f"worse {comparison['worse']:.1%}\nP({report['reference']} > {comparison['run']}) = {shown}",
                       fontsize=8)
        figure.colorbar(image, ax=axis, label="log(count + 1)", shrink=0.8)
    return save(figure, path)


def hand_designed_figure(report: dict, path):
    """Success (top) and mean return (bottom) on each named test level: grouped bars, one colour per run,
    SE error bars (or the bootstrap intervals)."""
    names, runs = report["levels"], report["runs"]
    width = 0.8 / len(runs)
    figure, (success_axis, return_axis) = plt.subplots(2, 1, figsize=(max(6.0, 0.5 * len(names) * len(runs) + 2), 6),
                                                       sharex=True, layout="constrained")
    for index, run in enumerate(runs):
        positions = np.arange(len(names)) + (index - (len(runs) - 1) / 2) * width
        for axis, statistic in ((success_axis, "success"), (return_axis, "mean_return")):
            mean, down, up = np.array([_band(level[statistic]) for level in run["levels"]]).T
            axis.bar(positions, mean, width, yerr=[down, up], capsize=2, color=f"C{index}", label=run["run"])
    return_axis.set_xticks(range(len(names)), names, rotation=45, ha="right", fontsize=8)
    success_axis.set_ylabel("success")
    success_axis.set_ylim(0, 1.05)
    return_axis.set_ylabel("mean return")
    return_axis.axhline(0, color="black", linewidth=0.5)
    success_axis.set_title(f"{report['test_set']}: per level, {report['episodes']} episodes each "
                           f"({_spread(runs[0]['mean_success'])})", fontsize=9)
    success_axis.legend(fontsize=8)
    return save(figure, path)
