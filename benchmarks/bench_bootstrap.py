"""Time of the stratified bootstrap behind `sfl cvar --ci` and `sfl dominate --ci` at the paper's size.

    python benchmarks/bench_bootstrap.py [--levels 10000] [--seeds 5] [--samples 2000] [--repeats 2] [--json]

Synthetic per-level results stand in for a run's cached ones (what `sfl cvar` holds after its rollouts):
per seed, pass A and pass B success on every level in multiples of 1/10 (10 episodes), Binomial(10, q)
with a per-level difficulty q shared by the seeds. Timed, best of `--repeats`, for one run of `--seeds`
seeds: the resampling (`statistics.Stratified`: `--samples` level draws), CVaR at Minigrid's nine α
(0.01 ... 100) of every seed on every resample (`cvar.resampled_cvar`), the mean over each resample's
seeds and the percentile intervals: the work `sfl cvar --ci 95` adds per run. Then, separately, the
probability of improvement of two such runs with its interval (`sfl dominate --ci 95`, one comparison).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from sfl_cli import statistics
from sfl_cli.evaluate import cvar, dominate

ALPHAS = cvar.default_alphas("minigrid")  # nine values


def per_level(seeds: int, levels: int, rng) -> tuple[np.ndarray, np.ndarray]:
    difficulty = rng.random(levels)
    draw = lambda: rng.binomial(10, np.broadcast_to(difficulty, (seeds, levels))) / 10
    return draw(), draw()


def time_cvar(pass_a, pass_b, bootstrap) -> tuple[float, np.ndarray]:
    start = time.perf_counter()
    resampling = statistics.Stratified(pass_a.shape[1], bootstrap)
    per_seed = np.array([cvar.resampled_cvar(a, b, ALPHAS, resampling)[0] for a, b in zip(pass_a, pass_b)])
    distribution = statistics.over_seeds(per_seed, resampling.seed_weights(len(pass_a)))
    interval = statistics.percentile_interval(distribution, bootstrap.level)
    return time.perf_counter() - start, np.array(interval)


def time_improvement(a, b, bootstrap) -> tuple[float, np.ndarray]:
    start = time.perf_counter()
    resampling = statistics.Stratified(a.shape[1], bootstrap)
    interval = statistics.percentile_interval(dominate.resampled_improvement(a, b, resampling), bootstrap.level)
    return time.perf_counter() - start, np.array(interval)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--levels", type=int, default=10_000)
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--samples", type=int, default=statistics.DEFAULT_SAMPLES)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    pass_a, pass_b = per_level(args.seeds, args.levels, rng)
    other, _ = per_level(args.seeds, args.levels, rng)
    bootstrap = statistics.Bootstrap(95, args.samples, 0)
    cvar_seconds = min(time_cvar(pass_a, pass_b, bootstrap)[0] for _ in range(args.repeats))
    improvement_seconds = min(time_improvement(pass_a, other, bootstrap)[0] for _ in range(args.repeats))
    result = {"levels": args.levels, "seeds": args.seeds, "samples": args.samples, "alphas": len(ALPHAS),
              "cvar_seconds": round(cvar_seconds, 2), "improvement_seconds": round(improvement_seconds, 2),
              "load_average": round(os.getloadavg()[0], 1)}
    if args.json:
        print(json.dumps(result))
        return
    print(f"{args.levels:,} levels × {args.seeds} seeds × {args.samples} resamples × {len(ALPHAS)} α: "
          f"CVaR intervals of one run {cvar_seconds:.2f} s; P(A > B) interval of one comparison "
          f"{improvement_seconds:.2f} s (best of {args.repeats}; load average {result['load_average']})")


if __name__ == "__main__":
    main()
