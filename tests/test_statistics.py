"""Bootstrap intervals (sfl_cli/statistics.py) on constructed per-level tables with known answers, and
their agreement with scipy.stats.bootstrap on the same draws."""

import numpy as np
import pytest
from scipy import stats

from sfl_cli import statistics
from sfl_cli.errors import SflError
from sfl_cli.evaluate import cvar, dominate


def stratified(levels, samples=1000, seed=0, level=95):
    return statistics.Stratified(levels, statistics.Bootstrap(level, samples, seed))


def table(seeds, levels, seed=0, episodes=10):
    """Per-seed per-level success in multiples of 1/episodes, as pass A and an independent pass B."""
    rng = np.random.default_rng(seed)
    quality = rng.random(levels)
    draw = lambda: rng.binomial(episodes, np.broadcast_to(quality, (seeds, levels))) / episodes
    return draw(), draw()


def resampled_run(pass_a, pass_b, alphas, resampling):
    """[B, α] of one run: each seed's resampled CVaR, then the mean over each resample's seeds."""
    per_seed = np.array([cvar.resampled_cvar(a, b, alphas, resampling)[0] for a, b in zip(pass_a, pass_b)])
    return statistics.over_seeds(per_seed, resampling.seed_weights(len(pass_a)))


def test_bad_options_get_one_clear_line():
    for level in (0, 100, 120, -5, float("nan")):
        with pytest.raises(SflError, match="outside \\(0, 100\\)"):
            statistics.validate_ci(level)
    for samples in (0, -3, 2.5):
        with pytest.raises(SflError, match="--bootstrap-samples must be a positive"):
            statistics.validate_samples(samples)
    with pytest.raises(SflError, match="not one of: percentile, bca"):
        statistics.validate_method("basic")
    assert statistics.Bootstrap.from_options(None, 2000, 0) is None
    assert statistics.Bootstrap.from_options(95, 100, 3) == statistics.Bootstrap(95.0, 100, 3, "percentile")


def test_mean_interval_agrees_with_scipy_for_every_trailing_position():
    values = np.random.default_rng(1).random((5, 3, 4))
    for method in ("percentile", "bca"):
        low, high = statistics.mean_interval(values, 90, 999, 7, method)
        expected = stats.bootstrap((values,), np.mean, axis=0, vectorized=True, n_resamples=999, confidence_level=0.9,
                                   method=method, rng=np.random.default_rng(7)).confidence_interval
        assert low.shape == high.shape == (3, 4)
        np.testing.assert_allclose(low, expected.low, rtol=1e-12)
        np.testing.assert_allclose(high, expected.high, rtol=1e-12)
        mean = values.mean(axis=0)
        assert np.all((low <= mean) & (mean <= high))
    constant = np.full((4, 2), 0.25)
    for method in ("percentile", "bca"):  # BCa is undefined on constant data; the interval is the point
        np.testing.assert_array_equal(statistics.mean_interval(constant, 95, 100, 0, method), [[0.25] * 2] * 2)
    one_seed = statistics.mean_interval(values[:1], 95, 100, 0)
    assert np.isnan(one_seed).all() and one_seed[0].shape == (3, 4)  # one seed: no interval over seeds


def test_two_seeds_of_constant_success_by_hand():
    """Seed 0 succeeds 0.2 on every level, seed 1 0.6: every level resample gives each seed its constant,
    so a resample's CVaR is 0.2, 0.4 or 0.6 with probabilities 1/4, 1/2, 1/4 (the seed draws) and the 95 %
    interval is [0.2, 0.6]; with one seed the interval (over levels only) is the point."""
    constant = np.array([[0.2] * 20, [0.6] * 20])
    resampling = stratified(20, samples=4000)
    distribution = resampled_run(constant, constant, (10, 50, 100), resampling)
    values, counts = np.unique(np.round(distribution, 12), return_counts=True)
    np.testing.assert_allclose(values, [0.2, 0.4, 0.6])
    np.testing.assert_allclose(counts / counts.sum(), [0.25, 0.5, 0.25], atol=0.03)
    low, high = statistics.percentile_interval(distribution, 95)
    np.testing.assert_allclose(low, 0.2)
    np.testing.assert_allclose(high, 0.6)
    single = resampled_run(constant[:1], constant[:1], (10, 100), stratified(20, samples=100))
    np.testing.assert_allclose(single, 0.2)


def test_stratified_cvar_matches_the_point_estimate_and_scipy_on_one_seed():
    """One seed: the resampling is over levels only, and scipy's paired bootstrap of the two-pass
    statistic (rank the resampled levels by pass A, ties in level-set order, mean pass B of the worst k)
    with the same seed draws the same resamples and gives the same interval."""
    pass_a, pass_b = table(1, 200, seed=2)
    alphas = (5, 20, 50, 100)
    resampling = stratified(200, samples=500, seed=11)
    distribution = resampled_run(pass_a, pass_b, alphas, resampling)
    ids = np.arange(200)
    for column, alpha in enumerate(alphas):
        k = cvar.worst_count(alpha, 200)

        def statistic(a, b, index, axis=-1, k=k, alpha=alpha):
            if alpha == 100:
                return a.mean(axis=-1)
            order = np.lexsort((index, a), axis=-1)
            return np.take_along_axis(b, order, axis=-1)[..., :k].mean(axis=-1)

        expected = stats.bootstrap((pass_a[0], pass_b[0], ids), statistic, paired=True, vectorized=True,
                                   n_resamples=500, method="percentile", rng=np.random.default_rng(11))
        np.testing.assert_allclose(statistics.percentile_interval(distribution[:, column], 95),
                                   expected.confidence_interval, rtol=1e-12)
        point = cvar.cvar_at(pass_a[0], pass_b[0], alphas)[alpha]
        low, high = statistics.percentile_interval(distribution[:, column], 95)
        assert low <= point <= high
    identity = statistics.Stratified(200, resampling.bootstrap, np.ones((1, 200)))  # every level once
    point = cvar.cvar_at(pass_a[0], pass_b[0], alphas)
    np.testing.assert_allclose(cvar.resampled_cvar(pass_a[0], pass_b[0], alphas, identity)[0][0],
                               [point[alpha] for alpha in alphas])


def test_pass_b_is_asked_for_the_levels_a_resample_reaches():
    pass_a, pass_b = table(1, 30, seed=3)
    alphas = (50,)
    covered = np.where(np.isin(np.arange(30), cvar.pass_b_rows(pass_a[0], alphas)), pass_b[0], np.nan)
    resampling = stratified(30, samples=300)
    values, depth = cvar.resampled_cvar(pass_a[0], covered, alphas, resampling)
    assert np.isnan(values).any() and 15 < depth <= 30  # some resample drew fewer than 15 of the worst 15
    measured = np.where(np.isin(np.arange(30), cvar.ranking(pass_a[0])[:depth]), pass_b[0], np.nan)
    again, _ = cvar.resampled_cvar(pass_a[0], measured, alphas, resampling)
    np.testing.assert_allclose(again, cvar.resampled_cvar(pass_a[0], pass_b[0], alphas, resampling)[0])


def test_probability_of_improvement_known_answers():
    a, _ = table(3, 100, seed=4)
    assert dominate.probability_of_improvement(a, a) == 0.5  # identical runs: exactly one half
    better, worse = a * 0.4 + 0.5, a * 0.4  # better by a constant, beyond the spread over seeds
    assert dominate.probability_of_improvement(better, worse) == 1.0
    by_hand = dominate.probability_of_improvement(np.array([[1.0, 0.0], [0.5, 0.5]]), np.array([[0.5, 0.5]]))
    assert by_hand == pytest.approx(((1 + 0) + (0.5 + 0.5)) / 4)  # pairs (A seed 0 | 1) × levels 0, 1
    resampling = stratified(100, samples=500)
    same = dominate.resampled_improvement(a, a, resampling)
    assert statistics.percentile_interval(same, 95)[0] < 0.5 < statistics.percentile_interval(same, 95)[1]
    np.testing.assert_allclose(dominate.resampled_improvement(better, worse, resampling), 1.0, rtol=1e-12)
    one_seed = dominate.resampled_improvement(a[:1], a[:1], resampling)
    np.testing.assert_allclose(one_seed, 0.5)  # one seed each, the same levels drawn for both


def test_difference_of_identical_runs_contains_zero():
    pass_a, pass_b = table(3, 300, seed=5)
    alphas = (10, 100)
    resampling = stratified(300, samples=500)
    reference = resampled_run(pass_a, pass_b, alphas, resampling)
    other = resampled_run(pass_a, pass_b, alphas, resampling)  # the same run, its seeds drawn anew
    low, high = statistics.percentile_interval(other - reference, 95)
    assert np.all(low < 0) and np.all(high > 0)
    one = resampled_run(pass_a[:1], pass_b[:1], alphas, resampling)
    np.testing.assert_array_equal(one - resampled_run(pass_a[:1], pass_b[:1], alphas, resampling), 0)  # paired


def test_determinism_containment_and_stability_in_samples():
    pass_a, pass_b = table(5, 1000, seed=6)
    alphas = (1, 10, 50, 100)
    interval = lambda samples, seed: statistics.percentile_interval(
        resampled_run(pass_a, pass_b, alphas, stratified(1000, samples, seed)), 95)
    first = interval(2000, 1)
    np.testing.assert_array_equal(first, interval(2000, 1))  # same seed, same numbers
    assert not np.array_equal(first, interval(2000, 2))
    assert np.abs(np.subtract(interval(8000, 1), first)).max() < 0.02  # 4× the resamples: bounds move little
    point = np.mean([[cvar.cvar_at(a, b, alphas)[alpha] for alpha in alphas] for a, b in zip(pass_a, pass_b)], axis=0)
    assert np.all((first[0] <= point) & (point <= first[1]))
