"""CVaR of success (paper §6), the paper's risk measure, by two independent passes per training seed.

Pass A rolls E episodes on every level; levels are ranked by pass-A success (ascending; ties keep the
level set's order); the worst α% are the first ceil(α·N/100) of that ranking (at least one level, so
α = 0.01 on 10,000 levels is the single worst); pass B rolls E fresh episodes, with keys independent of
pass A's, on those levels only, and CVaR(α) is the mean pass-B success there. Ranking and measuring on
the same episodes would bias CVaR low (the worst levels of pass A were partly unlucky). α = 100 needs
no second pass: CVaR(100) is the mean pass-A success over all levels, which is also the reported mean
success. Pass B covers only the levels that the largest α < 100 needs; a smaller α uses a prefix of them.

Over seeds: mean and standard error, SE = std(ddof=1) / sqrt(n); with one seed SE is undefined (NaN,
`null` in JSON, "—" in tables). With a `statistics.Bootstrap`, every statistic also gets a stratified
bootstrap interval: on each resample the seeds and the levels are drawn with replacement and the whole
two-pass statistic is recomputed (pass A ranks the resampled levels, pass B measures the same ones), so
the interval covers both the seed and the level-sampling variance (levels only for a one-seed run). A
resample may rank levels into its worst α% that the point estimate did not need: pass B is extended to
them (and cached) first.
"""

from __future__ import annotations

import math

import numpy as np

from sfl_cli import statistics
from sfl_cli.errors import SflError
from sfl_cli.evaluate.results import LevelResults

def default_alphas(env_name: str) -> tuple[float, ...]:
    """The α list of the paper's figures for the env (`Environment.alphas`)."""
    from sfl_cli import envs

    return envs.env_class(env_name).alphas


def validate_alphas(alphas) -> tuple[float, ...]:
    """Sorted, without repeats; SflError for an α outside (0, 100]."""
    for alpha in alphas:
        if not (0 < alpha <= 100):  # also rejects NaN
            raise SflError(f"--alpha {alpha:g} is outside (0, 100]: α is the percentage of worst levels")
    if not alphas:
        raise SflError("give at least one --alpha")
    return tuple(sorted({float(alpha) for alpha in alphas}))


def alpha_label(alpha: float) -> str:
    """α as written: 10 -> "10", 0.01 -> "0.01"."""
    return f"{alpha:g}"


def worst_count(alpha: float, count: int) -> int:
    """Levels in the worst α% of `count`: ceil(α·count/100), at least 1 (rounded first, so that
    float error in α·count/100 does not add a level)."""
    return max(1, math.ceil(round(alpha * count / 100, 9)))


def ranking(pass_a) -> np.ndarray:
    """Level indices from the lowest pass-A success up; ties in level-set order."""
    return np.argsort(np.asarray(pass_a), kind="stable")


def pass_b_rows(pass_a, alphas) -> np.ndarray:
    """The levels pass B must cover: the worst ceil(α·N/100) for the largest α < 100 (none if only 100)."""
    partial = [alpha for alpha in alphas if alpha < 100]
    if not partial:
        return np.zeros(0, np.int64)
    return ranking(pass_a)[: worst_count(max(partial), len(pass_a))]


def cvar_at(pass_a, pass_b, alphas) -> dict[float, float]:
    """CVaR per α from one seed's per-level success of pass A and pass B (pass B: NaN where not rolled)."""
    pass_a, pass_b = np.asarray(pass_a, float), np.asarray(pass_b, float)
    order = ranking(pass_a)
    values = {}
    for alpha in alphas:
        if alpha == 100:
            values[alpha] = float(pass_a.mean())
            continue
        worst = pass_b[order[: worst_count(alpha, len(pass_a))]]
        if np.isnan(worst).any():
            raise ValueError(f"pass B is missing levels that α = {alpha:g} needs")
        values[alpha] = float(worst.mean())
    return values


def over_seeds(values) -> dict:
    """{"mean", "se", "per_seed"}: SE = std(ddof=1)/sqrt(n), NaN for one seed."""
    values = np.asarray(values, float)
    se = float(values.std(ddof=1) / math.sqrt(len(values))) if len(values) > 1 else math.nan
    return {"mean": float(values.mean()), "se": se, "per_seed": values.tolist()}


def resampled_cvar(pass_a, pass_b, alphas, resampling: statistics.Stratified) -> tuple[np.ndarray, int]:
    """One seed's CVaR at each α on each resample's levels -> ([B, len(alphas)], depth): the resampled
    levels are ranked as the point estimate ranks them (by pass A, ties in level-set order) and measured
    by pass B; NaN where pass B lacks a level a resample reached: measure `ranking(pass_a)[:depth]` and
    ask again."""
    pass_a = np.asarray(pass_a, float)
    partial = [alpha for alpha in alphas if alpha < 100]
    columns, depth = {}, 0
    if partial:
        ks = [worst_count(alpha, len(pass_a)) for alpha in partial]
        means, depth = resampling.worst_means(ranking(pass_a), pass_b, ks)
        columns.update(zip(partial, means.T))
    if 100 in alphas:
        columns[100] = resampling.level_means(pass_a)
    return np.stack([columns[alpha] for alpha in alphas], axis=1), depth


def _resampled_seed(results: LevelResults, alphas, resampling: statistics.Stratified, track=None) -> np.ndarray:
    """`resampled_cvar` of a cached seed, pass B first extended to the levels the resamples reach."""
    values, depth = resampled_cvar(results.success["A"], results.success["B"], alphas, resampling)
    if np.isnan(values).any():
        results.ensure("B", ranking(results.success["A"])[:depth], track)
        values, _ = resampled_cvar(results.success["A"], results.success["B"], alphas, resampling)
    return values


def evaluate(runs, level_set, alphas, episodes: int, track=None, bootstrap: statistics.Bootstrap | None = None,
             reference: int | None = None) -> tuple[dict, list]:
    """The two-pass protocol for every run and seed -> (the docs/python-api.md `cvar` object, the per-level
    result tables of every run seed). Results come from and go to each run's cache. With `bootstrap`,
    every {mean, se, per_seed} gains its interval (`statistics.Bootstrap.fields`) and each run says what
    its interval resamples (`ci_over`); with `reference` (an index into `runs`), `differences` holds every
    other run's CVaR minus the reference's at each α (paired on the same resampled levels)."""
    alphas = validate_alphas(alphas)
    report = {"levels": str(level_set.path), "num_levels": len(level_set), "episodes": episodes, "runs": []}
    resampling = statistics.Stratified(len(level_set), bootstrap) if bootstrap else None
    with_mean = alphas if 100 in alphas else (*alphas, 100)  # α = 100 is the mean success
    tables, distributions = [], []
    for run in runs:
        per_seed_cvar, per_seed_mean, per_seed_resampled = [], [], []
        for seed in run.seeds:
            results = run.results(seed, level_set, episodes)
            results.ensure("A", np.arange(len(level_set)), track)
            results.ensure("B", pass_b_rows(results.success["A"], alphas), track)
            if resampling is not None:
                per_seed_resampled.append(_resampled_seed(results, with_mean, resampling, track))
            per_seed_cvar.append(cvar_at(results.success["A"], results.success["B"], alphas))
            per_seed_mean.append(float(results.success["A"].mean()))
            tables.append(results.table(run.label))
        row = {"run": run.label, "env": run.env_name, "method": run.method, "seeds": run.seeds,
               **run.status, "mean_success": over_seeds(per_seed_mean),
               "cvar": {alpha_label(alpha): over_seeds([values[alpha] for values in per_seed_cvar]) for alpha in alphas}}
        if resampling is not None:
            distribution = statistics.over_seeds(np.array(per_seed_resampled), resampling.seed_weights(len(run.seeds)))
            distributions.append(distribution)
            low, high = statistics.percentile_interval(distribution, bootstrap.level)
            for index, alpha in enumerate(alphas):
                row["cvar"][alpha_label(alpha)].update(bootstrap.fields((low[index], high[index])))
            row["mean_success"].update(bootstrap.fields((low[-1], high[-1])))  # the last column is α = 100
            row["ci_over"] = "seeds and levels" if len(run.seeds) > 1 else "levels"
        report["runs"].append(row)
    if reference is not None:
        report["reference"] = runs[reference].label
        report["differences"] = [
            differences(report["runs"][reference], report["runs"][index], alphas, bootstrap,
                        distributions[index] - distributions[reference] if distributions else None)
            for index in range(len(runs)) if index != reference]
    return report, tables


def differences(reference: dict, row: dict, alphas, bootstrap=None, distribution=None) -> dict:
    """`row`'s mean success and CVaR minus `reference`'s (report rows): {"run", "reference", "mean_success",
    "cvar": {α: ...}}, each {"value"} plus its interval from `distribution` [B, α (then 100)], the
    resampled differences."""
    def entry(pick, column):
        value = {"value": pick(row)["mean"] - pick(reference)["mean"]}
        if distribution is not None:
            value.update(bootstrap.fields(statistics.percentile_interval(distribution[:, column], bootstrap.level)))
        return value

    return {"run": row["run"], "reference": reference["run"],
            "mean_success": entry(lambda report_row: report_row["mean_success"], -1),
            "cvar": {alpha_label(alpha): entry(lambda report_row, label=alpha_label(alpha): report_row["cvar"][label],
                                               index) for index, alpha in enumerate(alphas)}}
