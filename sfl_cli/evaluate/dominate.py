"""Domination heatmaps (paper §6): per-level success of run A (x) against each other run (y), averaged
over each run's seeds, on pass A of the CVaR protocol (the same cached results `sfl cvar` writes); and
the probability of improvement P(A > B) (Agarwal et al., 2021): for each level, the fraction of (seed of
A, seed of B) pairs where A's pass-A success is higher, ties counting one half, averaged over levels,
with its stratified bootstrap interval (levels drawn once per resample for both runs, each run's seeds
drawn independently)."""

from __future__ import annotations

import numpy as np

from sfl_cli import statistics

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


def per_seed_success(run, level_set, episodes: int, track=None) -> np.ndarray:
    """[seeds, levels]: pass-A success (rolled out only where not cached)."""
    per_seed = []
    for seed in run.seeds:
        results = run.results(seed, level_set, episodes)
        results.ensure("A", np.arange(len(level_set)), track)
        per_seed.append(results.success["A"])
    return np.array(per_seed)


def probability_of_improvement(a, b) -> float:
    """P(A > B) from per-seed per-level success a [seeds of A, levels], b [seeds of B, levels]."""
    return float(statistics.improvement_scores(a, b, EQUAL_TOLERANCE).mean())


def resampled_improvement(a, b, resampling: statistics.Stratified) -> np.ndarray:
    """[B]: P(A > B) on each resample (its levels, A's seeds and B's seeds)."""
    scores = statistics.improvement_scores(a, b, EQUAL_TOLERANCE)  # [seeds A, seeds B, levels]
    pairs = resampling.level_means(scores.reshape(-1, scores.shape[-1]).T).reshape(-1, *scores.shape[:2])
    weights_a, weights_b = resampling.seed_weights(len(a)), resampling.seed_weights(len(b))
    return np.einsum("bi,bj,bij->b", weights_a, weights_b, pairs)


def compare(runs, level_set, episodes: int, track=None, bootstrap: statistics.Bootstrap | None = None) -> dict:
    """Run A = runs[0] against each of runs[1:] -> {"levels", "num_levels", "episodes", "reference", "runs":
    [each run's status], "comparisons": [{"run", "better", "equal", "worse", "probability_of_improvement":
    {"value", "ci"}, "counts": counts[x bin][y bin] with A on x}]}; "ci" is null without `bootstrap`."""
    success = [per_seed_success(run, level_set, episodes, track) for run in runs]
    resampling = statistics.Stratified(len(level_set), bootstrap) if bootstrap else None
    comparisons = []
    for run, other in zip(runs[1:], success[1:]):
        improvement = {"value": probability_of_improvement(success[0], other), "ci": None}
        if resampling is not None:
            improvement.update(bootstrap.fields(statistics.percentile_interval(
                resampled_improvement(success[0], other, resampling), bootstrap.level)))
        reference_mean, other_mean = success[0].mean(axis=0), other.mean(axis=0)
        comparisons.append({"run": run.label, **fractions(reference_mean, other_mean),
                            "probability_of_improvement": improvement,
                            "counts": histogram(reference_mean, other_mean).tolist()})
    return {"levels": str(level_set.path), "num_levels": len(level_set), "episodes": episodes,
            "reference": runs[0].label, "runs": [{"run": run.label, "method": run.method, "seeds": run.seeds,
                                                  **run.status} for run in runs],
            "comparisons": comparisons}
