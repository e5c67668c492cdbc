"""Training throughput of DR and SFL, SFL's refresh cost, and the fraction of the FLOP roofline reached.

    python benchmarks/bench_train.py [--envs minigrid,jaxnav,jaxnav-multi] [--presets paper,cpu]
                                     [--seeds 1] [--updates 3] [--refreshes 1]
                                     [--num-envs N] [--num-steps N] [--json] [--phases]

A quick check on a small CPU: `python benchmarks/bench_train.py --envs minigrid --presets cpu`.

For each env and preset, the DR and SFL trainers (`train.trainer_for`, the programs `sfl train` runs)
are compiled ahead of time (not timed), then `update` is run once untimed and `--updates` times timed,
and SFL's `refresh` `--refreshes` times timed; every time is the best of its calls, with
`block_until_ready`. Columns:

- steps/s: training env steps per second, `num_envs · num_steps · seeds / t_update` (an env step is
  one step of one environment, all its robots).
- T: `sfl.refresh_every`, the updates one refresh serves; refresh/T·upd: `t_refresh / (T · t_update)`
  (paper, Minigrid on an L40S: 2.2 s against 35 s, 0.063).
- SFL/DR: wall time of T updates with SFL against DR, `(T · t_update_sfl + t_refresh) / (T · t_update_dr)`
  (paper: 1.0 on Minigrid, 1.10 on JaxNav).
- GFLOP/s, %peak: the network's FLOPs per training env step times steps/s, against this machine's
  measured float32 matmul rate (a jitted `jnp.dot` of two 2048x2048 float32 matrices, 2n³ FLOPs, best
  of several, measured at the start and again before each env/preset pair, keeping the best so far; on
  a GPU at JAX's default matmul precision, as the network runs). On a loaded machine the measured
  rate can be low, and a fraction above 100% means exactly that. Per env step, with
  f = the network's `flops_per_step` (matrix products of one forward step of one actor), A robots, E
  epochs and S steps per rollout: `f · A · (1 + 3E + 1/S)`: one acting forward pass, E PPO passes of
  forward + backward (≈ 3 forward passes), and one bootstrap-value forward per env per update.
  Env dynamics, the recurrent cells' elementwise gating, the optimiser and the loss are not counted,
  so this is a lower bound on the work done. ref %peak: the same for the refresh, forward only,
  `f · A · num_levels · rollout_steps` per refresh.

The paper preset's network size is kept on every machine. On a GPU its batch is the published one.
On a CPU (`jax.default_backend() == "cpu"`) the published batch would take hours, so by default the
rollout is scaled to num_envs 32 × num_steps 64 (`--num-envs`, `--num-steps`; 0 = the published
value) and SFL's `num_levels`, `score_batch` and `buffer_size` by the same factor, keeping
`rollout_steps` and `refresh_every`, so that one refresh keeps the published ratio of refresh env steps
to the training env steps it serves, num_levels · rollout_steps : T · num_envs · num_steps. Such rows
are marked `paper/k` (k = the scale divisor) and are a scaled configuration, not the published one;
their refresh ratio and SFL/DR ratio estimate the published ones only as far as throughput scales
linearly with batch. The cpu preset always runs as defined in `sfl_cli/config.py`.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import jax
import jax.numpy as jnp

from sfl_cli import config as configuration
from sfl_cli import envs, plan, train
from sfl_cli.envs.jaxnav.dynamics import obs_size

ENVS = tuple(envs.names())
DEFAULT_ENVS = ("minigrid", "jaxnav", "jaxnav-multi")  # xland's meta-updates are slow on a CPU: ask for it
PRESETS = ("paper", "cpu")
CPU_SCALED = {"num_envs": 32, "num_steps": 64}  # the paper preset's rollout on a CPU
MATMUL_SIZE = 2048


def matmul_rate(n: int = MATMUL_SIZE, repeats: int = 5, min_time: float = 0.2) -> float:
    """float32 FLOP/s of a jitted n×n by n×n `jnp.dot`, best of `repeats` runs of back-to-back calls."""
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
    b = jax.random.normal(jax.random.PRNGKey(1), (n, n), jnp.float32)
    dot = jax.jit(jnp.dot)
    dot(a, b).block_until_ready()
    tick = time.perf_counter()
    dot(a, b).block_until_ready()
    calls = max(1, math.ceil(min_time / max(time.perf_counter() - tick, 1e-6)))
    best = float("inf")
    for _ in range(repeats):
        tick = time.perf_counter()
        for _ in range(calls):
            out = dot(a, b)
        out.block_until_ready()
        best = min(best, (time.perf_counter() - tick) / calls)
    return 2 * n**3 / best


def scaled_overrides(env: str, num_envs: int, num_steps: int) -> tuple[dict, float]:
    """Overrides shrinking the paper preset's rollout to num_envs × num_steps and SFL's refresh by the
    same factor (num_levels a multiple of score_batch) -> (overrides, scale)."""
    published = configuration.preset(env, "sfl")
    published_ppo, published_sfl = published["ppo"], published["sfl"]
    scale = num_envs * num_steps / (published_ppo["num_envs"] * published_ppo["num_steps"])
    if scale == 1:
        return {}, 1.0
    levels = published_sfl["num_levels"] * scale
    score_batch = max(1, min(round(published_sfl["score_batch"] * scale), round(levels)))
    num_levels = max(1, round(levels / score_batch)) * score_batch
    buffer_size = max(1, min(num_levels, round(published_sfl["buffer_size"] * scale)))
    return {"ppo.num_envs": str(num_envs), "ppo.num_steps": str(num_steps), "sfl.num_levels": str(num_levels),
            "sfl.score_batch": str(score_batch), "sfl.buffer_size": str(buffer_size)}, scale


def published_refresh_ratio(env: str) -> float:
    """num_levels · rollout_steps : T · num_envs · num_steps of the published settings."""
    published = configuration.preset(env, "sfl")
    ppo, sfl = published["ppo"], published["sfl"]
    return sfl["num_levels"] * sfl["rollout_steps"] / (sfl["refresh_every"] * ppo["num_envs"] * ppo["num_steps"])


def configs(env: str, preset: str, num_envs: int | None, num_steps: int | None, seeds: int):
    """-> (DR config, SFL config, label, scale) for one row pair."""
    overrides, scale = {}, 1.0
    if preset == "paper":
        on_cpu = jax.default_backend() == "cpu"
        published = configuration.preset(env, "dr")["ppo"]
        pick = lambda given, name: (published[name] if given == 0 else given if given is not None
                                    else CPU_SCALED[name] if on_cpu else published[name])
        overrides, scale = scaled_overrides(env, pick(num_envs, "num_envs"), pick(num_steps, "num_steps"))
    overrides["seeds"] = str(seeds)
    dr_overrides = {k: v for k, v in overrides.items() if not k.startswith("sfl.")}
    dr = configuration.resolve(env, "dr", preset, None, dr_overrides)
    sfl = configuration.resolve(env, "sfl", preset, None, overrides)
    label = preset if scale == 1 else f"{preset}/{1 / scale:g}"
    return dr, sfl, label, scale


def env_flops(trainer: train.Trainer) -> int:
    """Matrix-product FLOPs of one forward step of the whole env (all its robots)."""
    obs_dim = obs_size(trainer.env_params) if trainer.env.name.startswith("jaxnav") else None
    return trainer.module.flops_per_step(obs_dim) * trainer.num_agents


def best_time(fn, states, calls: int):
    best = float("inf")
    for _ in range(calls):
        tick = time.perf_counter()
        out = jax.block_until_ready(fn(states))
        best = min(best, time.perf_counter() - tick)
        states = out[0] if isinstance(out, tuple) else out
    return best, states


def measure(config: dict, updates: int, refreshes: int, peak: float) -> dict:
    trainer = train.trainer_for(config)
    tick = time.perf_counter()
    states = jax.block_until_ready(trainer.init(train.seed_keys(config)))
    update = trainer.update.lower(states).compile()
    refresh = trainer.refresh.lower(states).compile() if trainer.curriculum.refresh_every else None
    compile_s = time.perf_counter() - tick
    states, _ = jax.block_until_ready(update(states))  # warm-up, untimed
    t_update, states = best_time(update, states, updates)
    ppo, seeds = config["ppo"], config["seeds"]
    steps = plan.env_steps_per_update(config)
    forward = env_flops(trainer)
    per_step = forward * (1 + 3 * ppo["epochs"] + 1 / ppo["num_steps"])
    rate = steps * seeds / t_update
    row = {"env": config["env"]["name"], "preset": config["preset"], "method": config["method"],
           "num_envs": ppo["num_envs"], "num_steps": ppo["num_steps"], "num_agents": trainer.num_agents,
           "seeds": seeds, "network": config["network"], "compile_s": compile_s, "t_update_s": t_update,
           "env_steps_per_s": rate, "forward_flops_per_env_step": forward, "train_flops_per_env_step": per_step,
           "flops_per_s": per_step * rate, "peak_fraction": per_step * rate / peak}
    if refresh is not None:
        settings = config["sfl"]
        t_refresh, _ = best_time(refresh, states, refreshes)
        every = settings["refresh_every"]
        refresh_steps = settings["num_levels"] * settings["rollout_steps"]
        refresh_flops = forward * refresh_steps * seeds
        row.update({"sfl": settings, "T": every, "t_refresh_s": t_refresh,
                    "refresh_over_T_updates": t_refresh / (every * t_update),
                    "env_steps_per_s_with_refresh": steps * seeds * every / (every * t_update + t_refresh),
                    "refresh_env_steps_over_T_train_steps": refresh_steps / (every * steps),
                    "refresh_flops_per_s": refresh_flops / t_refresh,
                    "refresh_peak_fraction": refresh_flops / t_refresh / peak})
    return row


def measure_phases(config: dict, calls: int, peak: float) -> dict:
    """The update's two phases timed apart (the trainer's own pieces, each jitted): the rollout (levels,
    reset, `num_steps` acting steps and GAE: `Trainer._begin_one` + `_collect_chunk`) and the PPO step
    (`_ppo_step`), each against its FLOP time at the measured matmul rate: rollout f·A·(1 + 1/S) per env
    step (forward passes), PPO f·A·3E (forward + backward of E epochs)."""
    trainer = train.trainer_for(config)
    states = jax.block_until_ready(trainer.init(train.seed_keys(config)))

    def rollout_phase(states):
        begun = jax.vmap(trainer._begin_one)(states)
        return begun, jax.vmap(trainer._collect_chunk)(states.train_state, begun["start"], begun["keys"])

    def ppo_phase(states, begun, collected):
        return jax.vmap(trainer._ppo_step)(states.train_state, begun["start"].hidden, collected["batch"],
                                           begun["key_ppo"], begun["gradient"])

    tick = time.perf_counter()
    rollout_fn = jax.jit(rollout_phase).lower(states).compile()
    begun, collected = jax.block_until_ready(rollout_fn(states))
    ppo_fn = jax.jit(ppo_phase).lower(states, begun, collected).compile()
    compile_s = time.perf_counter() - tick
    jax.block_until_ready(ppo_fn(states, begun, collected))  # warm-up, untimed
    timed = lambda fn: min(_elapsed(fn) for _ in range(calls))
    t_rollout = timed(lambda: rollout_fn(states))
    t_ppo = timed(lambda: ppo_fn(states, begun, collected))
    ppo, seeds = config["ppo"], config["seeds"]
    steps = plan.env_steps_per_update(config) * seeds
    forward = env_flops(trainer)
    rollout_flops = forward * steps * (1 + 1 / ppo["num_steps"])
    ppo_flops = forward * steps * 3 * ppo["epochs"]
    return {"env": config["env"]["name"], "preset": config["preset"], "num_envs": ppo["num_envs"],
            "num_steps": ppo["num_steps"], "seeds": seeds, "network": config["network"], "compile_s": compile_s,
            "t_rollout_s": t_rollout, "t_ppo_s": t_ppo, "rollout_flop_time_s": rollout_flops / peak,
            "ppo_flop_time_s": ppo_flops / peak, "rollout_over_flop_time": t_rollout / (rollout_flops / peak),
            "ppo_peak_fraction": ppo_flops / t_ppo / peak, "matmul_flops_per_s": peak}


def _elapsed(fn) -> float:
    tick = time.perf_counter()
    jax.block_until_ready(fn())
    return time.perf_counter() - tick


HEADER = (f"{'env':<13} {'preset':<10} {'method':<6} {'envs×steps':>10} {'seeds':>5} {'upd s':>8} {'steps/s':>10} "
          f"{'T':>4} {'refresh s':>9} {'ref/T·upd':>9} {'SFL/DR':>7} {'GFLOP/s':>8} {'%peak':>6} {'ref %peak':>9}")


def format_row(row: dict, label: str) -> str:
    sfl = row["method"] == "sfl"
    blank = lambda width: " " * width
    return (f"{row['env']:<13} {label:<10} {row['method']:<6} {row['num_envs']:>4}×{row['num_steps']:<5} "
            f"{row['seeds']:>5} {row['t_update_s']:>8.3f} {row['env_steps_per_s']:>10,.0f} "
            + (f"{row['T']:>4} {row['t_refresh_s']:>9.3f} {row['refresh_over_T_updates']:>9.3f} "
               f"{row['sfl_over_dr']:>7.3f} " if sfl else f"{blank(4)} {blank(9)} {blank(9)} {blank(7)} ")
            + f"{row['flops_per_s'] / 1e9:>8.2f} {row['peak_fraction']:>6.1%} "
            + (f"{row['refresh_peak_fraction']:>9.1%}" if sfl else "")).rstrip()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--envs", default=",".join(DEFAULT_ENVS), help=f"comma-separated, of: {', '.join(ENVS)}")
    parser.add_argument("--presets", default=",".join(PRESETS), help=f"comma-separated, of: {', '.join(PRESETS)}")
    parser.add_argument("--seeds", type=int, default=1, help="seeds vmapped in one program")
    parser.add_argument("--updates", type=int, default=3, help="timed update calls (after one untimed)")
    parser.add_argument("--refreshes", type=int, default=1, help="timed SFL refresh calls")
    parser.add_argument("--num-envs", type=int, default=None,
                        help=f"paper preset's num_envs (0: published; default: published on a GPU, "
                             f"{CPU_SCALED['num_envs']} on a CPU)")
    parser.add_argument("--num-steps", type=int, default=None,
                        help=f"paper preset's num_steps (0: published; default: published on a GPU, "
                             f"{CPU_SCALED['num_steps']} on a CPU)")
    parser.add_argument("--json", action="store_true", help="print the rows as JSON (one object per line)")
    parser.add_argument("--phases", action="store_true", help="instead: time DR's rollout and PPO phases apart, "
                        "each against its FLOP time at the measured matmul rate (best of --updates calls)")
    args = parser.parse_args()
    names = [name for name in args.envs.split(",") if name]
    presets = [name for name in args.presets.split(",") if name]
    for given, known, what in ((names, ENVS, "env"), (presets, PRESETS, "preset")):
        unknown = [name for name in given if name not in known]
        if unknown:
            parser.error(f"unknown {what}(s) {', '.join(unknown)}; choose from {', '.join(known)}")
    if min(args.seeds, args.updates, args.refreshes) < 1:
        parser.error("--seeds, --updates and --refreshes must be at least 1")

    device = jax.devices()[0]
    peak = matmul_rate()
    if not args.json:
        print(f"jax {jax.__version__} on {device.platform} ({getattr(device, 'device_kind', '')}, "
              f"{jax.device_count()} device(s)); float32 matmul {MATMUL_SIZE}x{MATMUL_SIZE}: {peak / 1e9:,.1f} GFLOP/s",
              flush=True)
        print("" if args.phases else HEADER, flush=True)
    if args.phases:
        for name in names:
            for preset in presets:
                dr_config, _, label, _ = configs(name, preset, args.num_envs, args.num_steps, args.seeds)
                peak = max(peak, matmul_rate())
                row = measure_phases(dr_config, args.updates, peak)
                row.update(label=label, backend=device.platform)
                print(json.dumps(row) if args.json else
                      f"{name:<13} {label:<10} {row['num_envs']:>4}×{row['num_steps']:<5} rollout "
                      f"{row['t_rollout_s']:.2f} s ({row['rollout_over_flop_time']:.2f}× its FLOP time "
                      f"{row['rollout_flop_time_s']:.2f} s) · PPO {row['t_ppo_s']:.2f} s "
                      f"({row['ppo_peak_fraction']:.1%} of the matmul rate) · compile {row['compile_s']:.0f} s",
                      flush=True)
        return
    notes = []
    for name in names:
        for preset in presets:
            dr_config, sfl_config, label, scale = configs(name, preset, args.num_envs, args.num_steps, args.seeds)
            peak = max(peak, matmul_rate())  # the best rate seen so far: load from other processes lowers it
            dr = measure(dr_config, args.updates, args.refreshes, peak)
            sfl = measure(sfl_config, args.updates, args.refreshes, peak)
            sfl["sfl_over_dr"] = (sfl["T"] * sfl["t_update_s"] + sfl["t_refresh_s"]) / (sfl["T"] * dr["t_update_s"])
            for row in (dr, sfl):
                row.update(label=label, scale=scale, matmul_flops_per_s=peak, backend=device.platform)
                print(json.dumps(row) if args.json else format_row(row, label), flush=True)
            if scale != 1:
                s = sfl_config["sfl"]
                paper = configuration.preset(name, "sfl")
                published, published_ppo = paper["sfl"], paper["ppo"]
                notes.append(
                    f"{name} {label}: SCALED configuration, not the published one: rollout "
                    f"{dr_config['ppo']['num_envs']}×{dr_config['ppo']['num_steps']} (published "
                    f"{published_ppo['num_envs']}×{published_ppo['num_steps']}, scale "
                    f"1/{1 / scale:g}); SFL num_levels {s['num_levels']} (published {published['num_levels']}), "
                    f"score_batch {s['score_batch']}, buffer_size {s['buffer_size']}, rollout_steps "
                    f"{s['rollout_steps']}, T {s['refresh_every']}; refresh : T updates env steps "
                    f"{sfl['refresh_env_steps_over_T_train_steps']:.3f} (published "
                    f"{published_refresh_ratio(name):.3f}); "
                    f"network at the paper size")
    if not args.json:
        print("times: best of the timed calls, compile excluded; steps/s: training env steps (refresh excluded); "
              f"%peak: network matmul FLOPs against the best matmul rate measured before the row "
              f"(best over the run: {peak / 1e9:,.1f} GFLOP/s)")
        for note in notes:
            print("note: " + note)


if __name__ == "__main__":
    main()
