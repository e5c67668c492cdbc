"""CVaR of success (SPEC §5), the paper's risk measure, by two independent passes per training seed.

Pass A rolls E episodes on every level; levels are ranked by pass-A success (ascending; ties keep the
level set's order); the worst α% are the first ceil(α·N/100) of that ranking (at least one level, so
α = 0.01 on 10,000 levels is the single worst); pass B rolls E fresh episodes, with keys independent of
pass A's, on those levels only, and CVaR(α) is the mean pass-B success there. Ranking and measuring on
the same episodes would bias CVaR low (the worst levels of pass A were partly unlucky). α = 100 needs
no second pass: CVaR(100) is the mean pass-A success over all levels, which is also the reported mean
success. Pass B covers only the levels that the largest α < 100 needs; a smaller α uses a prefix of them.

Over seeds: mean and standard error, SE = std(ddof=1) / sqrt(n); with one seed SE is undefined (NaN,
`null` in JSON, "—" in tables).
"""

from __future__ import annotations

import math

import numpy as np

from sfl_cli.errors import SflError
from sfl_cli.evaluate.results import SeedResults, levels_digest

ALPHAS = {
    "minigrid": (0.01, 0.1, 1, 2, 5, 10, 20, 50, 100),
    "jaxnav": (1, 2, 5, 10, 20, 50, 100),
    "jaxnav-multi": (0.1, 1, 2, 5, 10, 20, 50, 100),
    "xland": (1, 2, 5, 10, 20, 30, 40, 50, 60, 70, 80, 90, 95, 100),
}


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


def evaluate(runs, level_set, alphas, episodes: int, track=None) -> tuple[dict, list]:
    """The two-pass protocol for every run and seed -> (the SPEC §9 `cvar` object, the per-level
    result tables of every run seed). Results come from and go to each run's cache."""
    alphas = validate_alphas(alphas)
    digest = levels_digest(level_set)
    report = {"levels": str(level_set.path), "num_levels": len(level_set), "episodes": episodes, "runs": []}
    tables = []
    for run in runs:
        per_seed_cvar, per_seed_mean = [], []
        for seed in run.seeds:
            results = SeedResults(run, seed, level_set, digest, episodes)
            results.ensure("A", np.arange(len(level_set)), track)
            results.ensure("B", pass_b_rows(results.success["A"], alphas), track)
            per_seed_cvar.append(cvar_at(results.success["A"], results.success["B"], alphas))
            per_seed_mean.append(float(results.success["A"].mean()))
            tables.append(results.table(run.label))
        report["runs"].append({
            "run": run.label, "env": run.env_name, "method": run.trained.method, "seeds": run.seeds,
            "mean_success": over_seeds(per_seed_mean),
            "cvar": {alpha_label(alpha): over_seeds([values[alpha] for values in per_seed_cvar]) for alpha in alphas},
        })
    return report, tables
