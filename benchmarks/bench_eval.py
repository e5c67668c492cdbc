"""Evaluation throughput of the CVaR protocol (`sfl cvar`) at the paper's network size.

    python benchmarks/bench_eval.py [--envs minigrid,jaxnav,jaxnav-multi] [--levels 512] [--episodes 10]
                                    [--actors 4096] [--repeats 2] [--json]

For each env: the DR trainer of the paper preset (`config.resolve(env, "dr", "paper")`,
`train.trainer_for`: Minigrid LSTM 256, JaxNav GRU 512) with freshly initialised (untrained) parameters,
the first `--levels` levels of the env's shipped 10,000-level set, and `episodes.evaluate_levels`, the
function `sfl cvar` runs for each pass: `--episodes` episodes per level, run to completion in
parallel, in chunks of `--actors` actors. A first call on the same shapes compiles (not timed); the
best of `--repeats` timed calls is reported as level-episodes per second (one episode on one level).

The full protocol per training seed is pass A on 10,000 levels plus pass B on the worst 50% (the
largest α < 100 in paper §6's lists): 1.5 × 10,000 × episodes level-episodes; its estimated time is that
count over the measured rate. An untrained policy's episodes are not a trained one's: in Minigrid it
rarely finds the goal and most episodes run to the 250-step limit (close to the worst case); in JaxNav
it crashes early, so a trained policy's longer episodes will be slower. Read the estimate as an order
of magnitude.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np

from sfl_cli import config as configuration
from sfl_cli import levelsets, train
from sfl_cli.evaluate import episodes, inputs

FULL_LEVELS = 10_000
PASS_B_FRACTION = 0.5


def measure(env_name: str, count: int, episode_count: int, repeats: int) -> dict:
    config = configuration.resolve(env_name, "dr", "paper")
    trainer = train.trainer_for(config)
    net_params = jax.tree.map(lambda x: x[0], trainer.init(train.seed_keys(config)).train_state.params)
    level_set = levelsets.read(inputs.shipped_levels(env_name))
    levels = jax.tree.map(lambda x: np.asarray(x)[:count], level_set.levels)
    ids = level_set.column("level_id")[:count]
    key = episodes.pass_key(0, "A")
    run = lambda: episodes.evaluate_levels(trainer.module, net_params, env_name, level_set.params, levels, ids, key,
                                           episode_count)
    tick = time.perf_counter()
    success, _ = run()  # compiles
    first = time.perf_counter() - tick
    best = min(_timed(run) for _ in range(repeats))
    rate = count * episode_count / best
    full = (1 + PASS_B_FRACTION) * FULL_LEVELS * episode_count
    agents = episodes.num_agents_of(level_set.params)
    return {"env": env_name, "network": config["network"], "levels": count, "episodes": episode_count,
            "actors_per_chunk": episodes.ACTORS_PER_CHUNK,
            "chunk_levels": episodes.chunk_size(count, episode_count, agents), "first_call_s": first,
            "best_s": best, "level_episodes_per_s": rate, "mean_success": float(success.mean()),
            "full_protocol_level_episodes": full, "full_protocol_hours_per_seed": full / rate / 3600}


def _timed(fn) -> float:
    tick = time.perf_counter()
    fn()
    return time.perf_counter() - tick


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", default="minigrid,jaxnav,jaxnav-multi", help="comma-separated env names")
    parser.add_argument("--levels", type=int, default=512, help="levels evaluated (the first of the shipped set)")
    parser.add_argument("--episodes", type=int, default=10, help="episodes per level")
    parser.add_argument("--actors", type=int, default=episodes.ACTORS_PER_CHUNK, help="actors per compiled call")
    parser.add_argument("--repeats", type=int, default=2, help="timed calls (after one compiling call)")
    parser.add_argument("--json", action="store_true", help="print one JSON object per env")
    args = parser.parse_args()
    if min(args.levels, args.episodes, args.actors, args.repeats) < 1:
        parser.error("--levels, --episodes, --actors and --repeats must be at least 1")
    episodes.ACTORS_PER_CHUNK = args.actors
    device = jax.devices()[0]
    if not args.json:
        print(f"jax {jax.__version__} on {device.platform} ({getattr(device, 'device_kind', '')}); "
              f"{args.levels} levels × {args.episodes} episodes, {args.actors} actors per chunk, untrained paper-size "
              f"networks", flush=True)
        print(f"{'env':<13} {'network':<14} {'chunk':>5} {'compile+run s':>13} {'best s':>8} "
              f"{'lvl-ep/s':>9} {'success':>7} {'10k×E+B h/seed':>14}", flush=True)
    for name in [name for name in args.envs.split(",") if name]:
        row = measure(name, args.levels, args.episodes, args.repeats)
        if args.json:
            print(json.dumps(row), flush=True)
        else:
            network = " ".join(f"{k}={v}" for k, v in row["network"].items() if k in ("lstm_size", "gru_size"))
            print(f"{name:<13} {network:<14} {row['chunk_levels']:>5} {row['first_call_s']:>13.1f} "
                  f"{row['best_s']:>8.2f} {row['level_episodes_per_s']:>9,.0f} {row['mean_success']:>7.3f} "
                  f"{row['full_protocol_hours_per_seed']:>14.2f}", flush=True)


if __name__ == "__main__":
    main()
