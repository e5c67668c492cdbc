"""Domination heatmaps (SPEC §5): per-level success of run A (x) against each other run (y), averaged
over each run's seeds, on pass A of the CVaR protocol (the same cached results `sfl cvar` writes)."""

from __future__ import annotations

import numpy as np

from sfl_cli.evaluate.results import SeedResults, levels_digest

BINS = 10
EQUAL_TOLERANCE = 1e-9


def histogram(x, y, bins: int = BINS) -> np.ndarray:
    """counts[i, j]: levels with x in bin i and y in bin j of [0, 1] (fixed range; 1.0 is in the last bin)."""
    counts, _, _ = np.histogram2d(np.asarray(x, float), np.asarray(y, float), bins=bins, range=[[0, 1], [0, 1]])
    return counts.astype(np.int64)


def fractions(a, b) -> dict[str, float]:
    """Fractions of levels where A's success is above, equal to (within 1e-9) or below B's."""
    difference = np.asarray(a, float) - np.asarray(b, float)
    equal = np.abs(difference) <= EQUAL_TOLERANCE
    return {"better": float(np.mean(~equal & (difference > 0))), "equal": float(np.mean(equal)),
            "worse": float(np.mean(~equal & (difference < 0)))}


def mean_success(run, level_set, digest: str, episodes: int, track=None) -> np.ndarray:
    """Pass-A success per level, averaged over the run's seeds (rolled out only where not cached)."""
    per_seed = []
    for seed in run.seeds:
        results = SeedResults(run, seed, level_set, digest, episodes)
        results.ensure("A", np.arange(len(level_set)), track)
        per_seed.append(results.success["A"])
    return np.mean(per_seed, axis=0)


def compare(runs, level_set, episodes: int, track=None) -> dict:
    """Run A = runs[0] against each of runs[1:] -> {"levels", "num_levels", "episodes", "reference", "comparisons": [
    {"run", "better", "equal", "worse", "counts": counts[x bin][y bin] with A on x}]}."""
    digest = levels_digest(level_set)
    success = [mean_success(run, level_set, digest, episodes, track) for run in runs]
    comparisons = [{"run": run.label, **fractions(success[0], other), "counts": histogram(success[0], other).tolist()}
                   for run, other in zip(runs[1:], success[1:])]
    return {"levels": str(level_set.path), "num_levels": len(level_set), "episodes": episodes,
            "reference": runs[0].label, "comparisons": comparisons}
