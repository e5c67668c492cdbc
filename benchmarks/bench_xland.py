"""XLand-Minigrid: our wrapper's steps per second against raw xminigrid, and rulesets generated per
second against the upstream generator's loop, in the same run.

    python benchmarks/bench_xland.py [--batches 4096] [--repeats 3] [--min-time 0.5]
                                     [--generate-batch 4096] [--upstream-rulesets 50]

Steps: random actions on `XLand-MiniGrid-R4-13x13`, every environment on its own ruleset of the high-3m
recipe (18 rule slots, 25 object slots: benchmark-like shapes). Two modes:
- `replay`: episodes restart on the same ruleset; ours `rollout.step(..., restart="replay")`, theirs
  xminigrid's `GymAutoResetWrapper` (which resets with the same params, i.e. the same ruleset);
- `none`: no restarts; ours `env.step` vmapped, theirs xminigrid's `step` vmapped: the wrapper's own cost.
Timing as in bench_envs.py (best of `repeats` runs of at least `min-time` seconds, interleaved,
observations and rewards folded into a checksum).

Generation: ours `jit(vmap(sample_level))` at `--generate-batch` rulesets per call, best of `repeats`;
upstream's loop (`reference.upstream_loop`: sample with Python lists, build xminigrid's goal and rule
objects from jnp arrays, encode them for the duplicate check and for storage); and the pure-Python port
of upstream's sampling alone (`reference.sample_ruleset` + `to_arrays`, no jnp), for scale.
"""

from __future__ import annotations

import argparse
import random
import sys
import time
from pathlib import Path

import jax
from xminigrid.core.constants import NUM_ACTIONS
from xminigrid.wrappers import GymAutoResetWrapper

from sfl_cli import envs, rollout
from sfl_cli.envs.xland import reference, xminigrid_env, xminigrid_params

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_envs import NO_RESTART, compare_rates, ours_step_functions, randint_actions


def sample_rulesets(key, batch: int):
    env = envs.make("xland")
    return jax.vmap(env.sample_level, (0, None))(jax.random.split(key, batch), env.default_params)


def ours(restart: str):
    env = envs.make("xland")
    init, step = ours_step_functions(env, env.default_params, sample_rulesets, restart)
    return init, step, randint_actions(int(NUM_ACTIONS))


def raw_xminigrid(restart: str):
    """xminigrid itself, each environment's params carrying its ruleset (vmapped over params)."""
    base_env, _ = xminigrid_env()
    env = GymAutoResetWrapper(base_env) if restart == rollout.REPLAY else base_env
    base_params = xminigrid_params(envs.make("xland").default_params)

    def init(key, batch):
        params = jax.vmap(lambda ruleset: base_params.replace(ruleset=ruleset))(sample_rulesets(key, batch))
        return params, jax.vmap(env.reset)(params, jax.random.split(key, batch))

    def step(key, carry, actions):
        params, timestep = carry
        timestep = jax.vmap(env.step)(params, timestep, actions)
        return (params, timestep), timestep.last(), (timestep.observation, timestep.reward)

    return init, step, randint_actions(int(NUM_ACTIONS))


def generation_rates(batch: int, repeats: int, upstream_rulesets: int) -> dict[str, float]:
    env = envs.make("xland")
    params = env.default_params
    sample = jax.jit(lambda key: jax.vmap(env.sample_level, (0, None))(jax.random.split(key, batch), params))
    jax.block_until_ready(sample(jax.random.PRNGKey(0)))
    best = float("inf")
    for i in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(sample(jax.random.PRNGKey(i + 1)))
        best = min(best, time.perf_counter() - start)
    reference.upstream_loop(2, 0, params)  # warm up jnp's small op caches
    start = time.perf_counter()
    reference.upstream_loop(upstream_rulesets, 1, params)
    upstream = upstream_rulesets / (time.perf_counter() - start)
    rng, count, start = random.Random(0), 0, time.perf_counter()
    while time.perf_counter() - start < 2.0:
        reference.to_arrays(reference.sample_ruleset(rng, params), params)
        count += 1
    port = count / (time.perf_counter() - start)
    return {"ours": batch / best, "upstream loop": upstream, "python port": port}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batches", default="4096", help="comma-separated batch sizes for steps/s")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--min-time", type=float, default=0.5)
    parser.add_argument("--generate-batch", type=int, default=4096)
    parser.add_argument("--upstream-rulesets", type=int, default=50)
    args = parser.parse_args()
    print(f"JAX {jax.__version__} on {jax.devices()[0].platform}, {jax.device_count()} device(s)", flush=True)

    print("\nsteps/s, random actions, one high-3m-recipe ruleset per environment")
    print(f"{'restart':8} {'batch':>6} {'ours steps/s':>14} {'xminigrid steps/s':>18} {'overhead':>9}")
    for restart in (rollout.REPLAY, NO_RESTART):
        for batch in (int(b) for b in args.batches.split(",")):
            ours_rate, theirs_rate = compare_rates(ours(restart), raw_xminigrid(restart), batch, args.repeats,
                                                   args.min_time)
            print(f"{restart:8} {batch:6d} {ours_rate:14,.0f} {theirs_rate:18,.0f} "
                  f"{theirs_rate / ours_rate - 1:+9.1%}", flush=True)

    rates = generation_rates(args.generate_batch, args.repeats, args.upstream_rulesets)
    print(f"\nrulesets generated per second (high-3m recipe; ours at batch {args.generate_batch})")
    for name, rate in rates.items():
        ratio = "" if name == "ours" else f"   ours is {rates['ours'] / rate:,.0f}x"
        print(f"{name:14} {rate:12,.0f}{ratio}")


if __name__ == "__main__":
    main()
