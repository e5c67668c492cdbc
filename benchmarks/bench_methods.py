"""Training speed of every curriculum on the cpu preset, relative to DR in the same run.

    python benchmarks/bench_methods.py [--env jaxnav] [--updates 30] [--methods dr,sfl,plr,...] [--json]

Each method runs `sfl train`'s program (`host_loop.run`, the cpu preset, 1 seed, no test-set evaluation)
for `--updates` updates in a temporary run directory. Its rate is env steps per second of wall time
over the updates after the first two (compilation excluded), refreshes included: total env steps /
total (update + refresh) time. PLR-family cpu presets roll out longer (their env's `presets["cpu:plr"]`), so they
take more steps per update; steps/s is the comparable number. For the PLR family the last column is the
update time once the buffer is full (the robust methods take no PPO step while it fills).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time

import jax

from sfl_cli import config as configuration, curricula, host_loop, plan, runs, train


def measure(env: str, method: str, updates: int) -> dict:
    config = configuration.resolve(env, method, "cpu", None, {"ppo.updates": str(updates), "eval.every": "0",
                                                               "run.checkpoint_every": str(updates)})
    with tempfile.TemporaryDirectory() as run_dir:
        runs.create(run_dir, config)
        started = time.perf_counter()
        host_loop.run(config, run_dir, log=lambda text: None)
        wall = time.perf_counter() - started
        rows = runs.read_metrics(run_dir)[2:]
    seconds = sum(row["time_update"] + row["time_refresh"] for row in rows)
    steps = plan.env_steps_per_update(config) * len(rows)
    # PLR family: the buffer fills first (every update new levels: a robust method takes no step then)
    full = [row for row in rows if row.get("buffer_size", 0) >= config.get("plr", {}).get("capacity", 1)]
    return {"method": method, "steps_per_update": plan.env_steps_per_update(config), "steps_per_second": steps / seconds,
            "seconds_per_update": seconds / len(rows), "wall_seconds": wall,
            "seconds_per_update_buffer_full": (sum(row["time_update"] for row in full) / len(full)) if full else None}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="jaxnav")
    parser.add_argument("--updates", type=int, default=30)
    parser.add_argument("--methods", default=",".join(curricula.names()))
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    results = [measure(args.env, method, args.updates) for method in args.methods.split(",")]
    dr = next((r["steps_per_second"] for r in results if r["method"] == "dr"), None)
    for row in results:
        row["relative_to_dr"] = row["steps_per_second"] / dr if dr else None
    if args.json:
        print(json.dumps(results, indent=2))
        return
    print(f"{args.env}, cpu preset, {args.updates} updates, jax {jax.__version__} on {jax.default_backend()}")
    print(f"{'method':<15}{'steps/update':>13}{'s/update':>10}{'steps/s':>10}{'vs DR':>8}{'s/update, buffer full':>23}")
    for row in results:
        ratio = f"{row['relative_to_dr']:.2f}" if row["relative_to_dr"] else "-"
        full = row["seconds_per_update_buffer_full"]
        print(f"{row['method']:<15}{row['steps_per_update']:>13,}{row['seconds_per_update']:>10.2f}"
              f"{row['steps_per_second']:>10,.0f}{ratio:>8}{'-' if full is None else f'{full:.3f}':>23}")


if __name__ == "__main__":
    main()
