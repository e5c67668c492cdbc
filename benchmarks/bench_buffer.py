"""The PLR level buffer at XLand's published size: a meta-update's draws and insert attempts, today's
semantics recomputed from scratch (a sort of the whole buffer before every draw and every insert, the
reference implementation in tests/test_buffer.py) against `sfl_cli.curricula.buffer` (ranks sorted
once per batch and kept up to date in O(C)), in the same run, interleaved.

    python benchmarks/bench_buffer.py [--capacity 40000] [--draws 8192] [--inserts 8192] [--repeats 2]

The buffer is full (XLand rulesets, random scores with ties, random timestamps), as PLR's is after its
first meta-updates; settings are XLand's PLR preset (rank prioritisation, temperature 1, staleness
0.3). Both programs are compiled ahead of time (not timed) and their results are checked to be
identical bit for bit; every time is the best of `repeats` calls with `block_until_ready`.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from sfl_cli import config as configuration, envs
from sfl_cli.curricula import buffer

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from test_buffer import assert_bitwise_equal, reference_insert_batch, reference_sample  # noqa: E402


def xland_settings(capacity: int) -> buffer.BufferSettings:
    plr = configuration.preset("xland", "plr")["plr"]
    return buffer.BufferSettings.from_config({**plr, "capacity": capacity})


def random_rulesets(key, count: int):
    env = envs.make("xland")
    return jax.jit(jax.vmap(env.sample_level, (0, None)))(jax.random.split(key, count), env.default_params)


def full_buffer(settings: buffer.BufferSettings, key):
    capacity = settings.capacity
    key_levels, key_scores, key_times = jax.random.split(key, 3)
    scores = jnp.round(jax.random.normal(key_scores, (capacity,)), 2)  # ties, as MaxMC scores have
    extras = {"max_return": jnp.zeros((capacity, 1)), "success_rate": jnp.zeros((capacity, 1))}
    return buffer.LevelBuffer(levels=random_rulesets(key_levels, capacity), scores=scores,
                              timestamps=jax.random.randint(key_times, (capacity,), 0, 10 * capacity),
                              extras=extras, size=jnp.int32(capacity), episode_count=jnp.int32(10 * capacity))


def programs(settings, draws: int, stored, offered):
    """Compiled (sample, insert_batch) of each implementation."""
    levels, scores, extras = offered
    key = jax.random.PRNGKey(0)
    compile_ = lambda f, *args: jax.jit(f, static_argnums=(0,)).lower(settings, *args).compile()
    return {
        "reference": (compile_(lambda s, b, k: reference_sample(s, b, k, draws), stored, key),
                      compile_(reference_insert_batch, stored, levels, scores, extras)),
        "ours": (compile_(lambda s, b, k: buffer.sample(s, b, k, draws), stored, key),
                 compile_(buffer.insert_batch, stored, levels, scores, extras)),
    }


def timed(fn, *args):
    start = time.perf_counter()
    result = jax.block_until_ready(fn(*args))
    return time.perf_counter() - start, result


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--capacity", type=int, default=configuration.PLR_ENV["xland"]["capacity"])
    parser.add_argument("--draws", type=int, default=8192, help="draws per meta-update (num_envs)")
    parser.add_argument("--inserts", type=int, default=8192, help="insert attempts per meta-update")
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args(argv)

    settings = xland_settings(args.capacity)
    key_buffer, key_offered, key_scores, key_draw = jax.random.split(jax.random.PRNGKey(0), 4)
    stored = full_buffer(settings, key_buffer)
    offered = (random_rulesets(key_offered, args.inserts),
               jnp.round(jax.random.normal(key_scores, (args.inserts,)) + 0.5, 2),
               {"max_return": jnp.ones((args.inserts, 1)), "success_rate": jnp.ones((args.inserts, 1))})
    compiled = programs(settings, args.draws, stored, offered)
    best = {(name, part): np.inf for name in compiled for part in ("draws", "inserts")}
    results = {}
    for _ in range(args.repeats):
        for name, (sample, insert_batch) in compiled.items():
            seconds, drawn = timed(sample, stored, key_draw)
            best[name, "draws"] = min(best[name, "draws"], seconds)
            seconds, inserted = timed(insert_batch, drawn[0], *offered)
            best[name, "inserts"] = min(best[name, "inserts"], seconds)
            results[name] = (drawn, inserted)
    assert_bitwise_equal(results["ours"], results["reference"])
    written = int(np.sum(np.asarray(results["ours"][1][1]) >= 0))

    print(f"PLR buffer, capacity {settings.capacity} (full), {settings.prioritization} prioritisation, "
          f"staleness {settings.staleness_coeff}; results identical bit for bit; {written} of "
          f"{args.inserts} insert attempts written", file=sys.stderr)
    print(f"{'part':<22} {'reference s':>12} {'ours s':>10} {'ours µs/op':>11} {'ratio':>8}")
    rows = [(f"{args.draws} draws", "draws", args.draws), (f"{args.inserts} inserts", "inserts", args.inserts)]
    for label, part, count in rows:
        reference, ours = best["reference", part], best["ours", part]
        print(f"{label:<22} {reference:>12.3f} {ours:>10.3f} {1e6 * ours / count:>11.1f} {reference / ours:>7.1f}x")
    reference = best["reference", "draws"] + best["reference", "inserts"]
    ours = best["ours", "draws"] + best["ours", "inserts"]
    print(f"{'meta-update total':<22} {reference:>12.3f} {ours:>10.3f} {'':>11} {reference / ours:>7.1f}x")


if __name__ == "__main__":
    main()
