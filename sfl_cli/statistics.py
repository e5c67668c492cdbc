"""Bootstrap confidence intervals (Agarwal et al., NeurIPS 2021, "Deep RL at the Edge of the Statistical
Precipice"): over training seeds for a mean (`mean_interval`), and stratified over seeds and levels for
the per-level evaluation statistics (`Stratified`): in every resample the levels are drawn with
replacement once and shared by every run (comparisons stay paired per level), and each run's seeds are
drawn with replacement, independently of the levels and of the other runs' seeds. See docs/statistics.md.

The draws are scipy's: resample b of n observations is row b of `rng.integers(0, n, (B, n))` with
`rng = numpy.random.default_rng(seed)`, so `scipy.stats.bootstrap(..., rng=default_rng(seed))` on the
same data draws the same resamples. Intervals are percentile intervals (linear quantiles of the bootstrap
distribution, as scipy's); `mean_interval` also offers scipy's BCa.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np

from sfl_cli.errors import SflError

DEFAULT_SAMPLES = 2000
METHODS = ("percentile", "bca")
CHUNK_ELEMENTS = 2_000_000  # resamples × levels handled at once (bounds the memory of the level loop)


def validate_ci(level) -> float:
    """The confidence level in percent, strictly between 0 and 100."""
    if not (0 < float(level) < 100):  # also rejects NaN
        raise SflError(f"--ci {float(level):g} is outside (0, 100): give the confidence level in percent, e.g. --ci 95")
    return float(level)


def validate_samples(samples) -> int:
    if int(samples) != samples or samples < 1:
        raise SflError(f"--bootstrap-samples must be a positive number of resamples (e.g. 2000), got {samples}")
    return int(samples)


def validate_method(method: str) -> str:
    if method not in METHODS:
        raise SflError(f"--ci-method {method!r} is not one of: {', '.join(METHODS)}")
    return method


@dataclasses.dataclass(frozen=True)
class Bootstrap:
    """What the user asked for: a `level` % interval from `samples` resamples drawn from `seed`."""

    level: float
    samples: int = DEFAULT_SAMPLES
    seed: int = 0
    method: str = "percentile"

    @classmethod
    def from_options(cls, level, samples, seed, method="percentile") -> "Bootstrap | None":
        """None when --ci was not given (the other options are still checked)."""
        samples, method = validate_samples(samples), validate_method(method)
        return None if level is None else cls(validate_ci(level), samples, int(seed), method)

    def fields(self, interval) -> dict:
        """The keys a {mean, se, per_seed} object gains: ci [low, high], ci_level, bootstrap_samples."""
        return {"ci": [float(interval[0]), float(interval[1])], "ci_level": self.level,
                "bootstrap_samples": self.samples}


def percentile_interval(distribution, level: float, axis: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The central `level` % of `distribution` along `axis` (linear quantiles, as scipy's percentile)."""
    tail = (1 - level / 100) / 2
    low, high = np.quantile(np.asarray(distribution, float), [tail, 1 - tail], axis=axis)
    return low, high


def _counts(draws: np.ndarray, count: int) -> np.ndarray:
    """[B, count]: how often each observation is drawn in each row of `draws` (indices in [0, count))."""
    rows = draws.shape[0]
    flat = (draws + (np.arange(rows) * count)[:, None]).ravel()
    return np.bincount(flat, minlength=rows * count).reshape(rows, count)


def _weights(draws: np.ndarray, count: int) -> np.ndarray:
    """[B, count]: the fraction of each observation among each row of `draws`."""
    return _counts(draws, count) / draws.shape[1]


def mean_interval(values, level: float, samples: int, seed: int, method: str = "percentile"):
    """Bootstrap interval of the mean over seeds: `values` [seeds, ...]; every trailing position is
    resampled with the same seed draws, independently of the others' outcome -> (low, high), arrays of
    the trailing shape (NaN with one seed: one seed gives no interval over seeds)."""
    values = np.asarray(values, float)
    level, samples, method = validate_ci(level), validate_samples(samples), validate_method(method)
    count, trailing = values.shape[0], values.shape[1:]
    if count < 2:
        return np.full(trailing, np.nan), np.full(trailing, np.nan)
    if method == "bca":
        from scipy import stats

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a constant position: BCa is undefined there, set below
            result = stats.bootstrap((values,), np.mean, axis=0, vectorized=True, n_resamples=samples,
                                     confidence_level=level / 100, method="BCa", rng=np.random.default_rng(seed))
        low, high = np.asarray(result.confidence_interval.low), np.asarray(result.confidence_interval.high)
        constant = np.all(values == values[:1], axis=0)
        return np.where(constant, values[0], low), np.where(constant, values[0], high)
    draws = np.random.default_rng(seed).integers(0, count, (samples, count))
    distribution = (_weights(draws, count) @ values.reshape(count, -1)).reshape((samples, *trailing))
    return percentile_interval(distribution, level)


class Stratified:
    """`samples` stratified resamples of `num_levels` levels: the levels' multiplicities (drawn first,
    shared by every run) and, on demand, each run's seed weights (drawn next, in the order asked)."""

    def __init__(self, num_levels: int, bootstrap: Bootstrap, level_counts=None):
        """`level_counts` [B, N]: given multiplicities instead of drawn ones (all ones: the point estimate)."""
        self.bootstrap, self.num_levels = bootstrap, num_levels
        self.rng = np.random.default_rng(bootstrap.seed)
        if level_counts is None:
            draws = self.rng.integers(0, num_levels, (bootstrap.samples, num_levels))
            rows = self.chunk_rows()
            level_counts = np.concatenate([_counts(draws[start:start + rows], num_levels).astype(np.int32)
                                           for start in range(0, bootstrap.samples, rows)])
        self.level_counts = np.asarray(level_counts, np.int32)  # [B, N]
        self.samples = len(self.level_counts)

    def chunk_rows(self) -> int:
        return max(1, CHUNK_ELEMENTS // self.num_levels)

    def chunks(self):
        rows = self.chunk_rows()
        for start in range(0, self.samples, rows):
            yield self.level_counts[start:start + rows]

    def seed_weights(self, num_seeds: int) -> np.ndarray:
        """[B, seeds]: the fraction of each of a run's seeds in each resample (a new, independent draw)."""
        return _weights(self.rng.integers(0, num_seeds, (self.samples, num_seeds)), num_seeds)

    def level_means(self, values) -> np.ndarray:
        """values [N, ...] per level -> [B, ...]: their mean over each resample's levels."""
        values = np.asarray(values, float)
        flat = values.reshape(self.num_levels, -1)
        means = np.concatenate([counts @ flat for counts in self.chunks()]) / self.num_levels
        return means.reshape((self.samples, *values.shape[1:]))

    def worst_means(self, order, measured, worst_counts) -> tuple[np.ndarray, int]:
        """The mean of `measured` over the worst k levels of every resample, for each k of `worst_counts`:
        a resample's levels are ranked by their place in `order` (a level drawn m times is m consecutive
        entries; the k-th entry may cut a level's copies) -> (means [B, len(worst_counts)], depth), depth
        = how many of `order`'s first levels the resamples reached (`measured` is read there only; NaN
        in it there gives NaN means: the caller measures those levels and asks again)."""
        order = np.asarray(order)
        ranked = np.asarray(measured, float)[order]
        ks = np.asarray(worst_counts, np.int64)
        n, means, depth = self.num_levels, [], 0
        for counts in self.chunks():
            rows = counts.shape[0]
            in_order = np.take(counts, order, axis=1)
            drawn = np.cumsum(in_order, axis=1, dtype=np.int64)  # levels drawn up to each rank
            sums = np.cumsum(in_order * ranked, axis=1)
            # first rank where `drawn` reaches k: rows are offset so that the flat array is sorted
            offsets = np.arange(rows) * (n + 1)
            flat = (drawn + offsets[:, None]).ravel()
            at = np.searchsorted(flat, (offsets[:, None] + ks[None, :]).ravel(), side="left").reshape(rows, -1)
            at -= (np.arange(rows) * n)[:, None]
            picked = np.take_along_axis(drawn, at, axis=1)
            total = np.take_along_axis(sums, at, axis=1) - (picked - ks[None, :]) * ranked[at]  # drop the cut copies
            means.append(total / ks[None, :])
            depth = max(depth, int(at.max()) + 1)
        return np.concatenate(means), depth


def over_seeds(per_seed: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """per_seed [seeds, B, ...] statistics of each seed on each resample's levels, weights [B, seeds]
    -> [B, ...]: the mean over each resample's seeds."""
    return np.einsum("bs,sb...->b...", weights, per_seed)


def improvement_scores(a, b, tolerance: float) -> np.ndarray:
    """[seeds of A, seeds of B, levels]: 1 where A's success is above B's, 1/2 where equal (within
    `tolerance`), 0 below."""
    difference = np.asarray(a, float)[:, None, :] - np.asarray(b, float)[None, :, :]
    return np.where(np.abs(difference) <= tolerance, 0.5, (difference > 0).astype(float))
