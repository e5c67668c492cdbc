"""The peer's side of benchmarks/bench_peers.py: runs in the peers' own environment (benchmarks/peers/setup.sh),
never imports sfl_cli.

    PEERS_DIR/.venv/bin/python benchmarks/peers/peer_side.py SPEC_JSON

SPEC_JSON (written by bench_peers.py): {"script": path of the peer's training script, "argv": its command line,
"cwd": the checkout, "kind": "jaxued" | "sfl" | "xland", "refresh_every": K (sfl), "seed": int}.

The peer's script runs as `python SCRIPT ARGV...` would run it (runpy, `__main__`), with wandb replaced by a
no-op stand-in, until it first calls its compiled training function (`train_and_eval_step`, or for xland-minigrid
the pmapped `train`): there the call is stopped and the arguments it was given are kept. The unit timed is
then the peer's own code:
- jaxued (maze_dr.py, maze_plr.py): one `train_step` (the function its `train_and_eval_step` scans), jitted on
  its own: one update (or spec["refresh_every"] of them in a scan, as its `train_and_eval_step` runs them); the
  evaluation its `train_and_eval_step` runs after the scan is left out.
- sfl (the paper's jaxnav_sfl.py, minigrid_sfl.py): one refresh period, as its `train_and_eval_step` runs it
  without the evaluation: `get_learnability_set` (the scoring rollouts) then K `train_step`s in a scan (its
  test-set runners, `sfl.runners.EvalSingletonsRunner.run` and `EvalSampledRunner.run`, return nothing).
- xland (xland-minigrid's training/train_meta_task.py): its pmapped `train` compiled for one meta-update
  (`--total_timesteps` = num_envs x num_steps_per_env), the state fed from call to call; the evaluation
  rollouts inside each meta-update (`utils.rollout`) are replaced by zeros, and its benchmark
  (`xminigrid.load_benchmark`, a download) by the rulesets in spec["rulesets"] (an .npz of goals, rules,
  init_tiles, num_rules).

On a JAX without `jax.tree_map` (0.6 and later: the `setup.sh --jax` environments) it is set to `jax.tree.map`,
its replacement, so that the paper's code runs unchanged.

Protocol on stdin/stdout, one JSON object a line: after compiling (not timed) it prints {"ready": ...}; then
for each line "go" it runs one unit, blocks until it is done and prints {"seconds": s}; "quit" ends it.
"""

from __future__ import annotations

import json
import runpy
import sys
import time
import types
from pathlib import Path


class Captured(BaseException):
    """Stops the peer's script at its first compiled training call (BaseException: hydra reports Exceptions)."""


def stub_wandb():
    wandb = types.ModuleType("wandb")

    class Run(types.SimpleNamespace):
        def finish(self, *a, **k):
            pass

    def init(*args, config=None, **kwargs):
        wandb.config = config if config is not None else {}
        return Run(name="bench", summary={})

    for name in ("log", "define_metric", "login", "finish", "save"):
        setattr(wandb, name, lambda *a, **k: None)
    wandb.init, wandb.config = init, {}
    wandb.Image = wandb.Video = wandb.Artifact = lambda *a, **k: None
    sys.modules["wandb"] = wandb


def capture(spec: dict):
    """Run the peer's script until its compiled training call; return what was captured."""
    import jax

    found = {"jitted": {}, "scanned": {}}
    real_jit, real_pmap, real_scan = jax.jit, jax.pmap, jax.lax.scan
    target = "train" if spec["kind"] == "xland" else "train_and_eval_step"

    def spy_scan(f, *args, **kwargs):
        found["scanned"].setdefault(getattr(f, "__name__", ""), f)
        return real_scan(f, *args, **kwargs)

    def stopper(fun, wrapper, kwargs):
        def stop(*args):
            found.update(fun=fun, args=args, wrapper_kwargs=kwargs)
            jax.lax.scan = spy_scan
            try:
                if spec["kind"] != "xland":  # trace it once to find the scanned train_step
                    jax.eval_shape(fun, *args)
            finally:
                jax.lax.scan = real_scan
            raise Captured
        stop.lower = stop
        return stop

    def spy(real):
        def wrapper(fun=None, *args, **kwargs):
            if fun is None:
                return lambda f: wrapper(f, *args, **kwargs)
            name = getattr(fun, "__name__", "")
            if name == target:
                return stopper(fun, real, kwargs)
            compiled = real(fun, *args, **kwargs)
            found["jitted"][name] = compiled
            return compiled
        return wrapper

    jax.jit, jax.pmap = spy(real_jit), spy(real_pmap)
    old_argv, old_path = sys.argv, list(sys.path)
    sys.argv = [spec["script"], *spec["argv"]]
    sys.path.insert(0, str(Path(spec["script"]).parent))
    try:
        if spec["kind"] == "xland":  # evaluation rollouts off (see the module docstring)
            import utils
            utils.rollout = lambda *a, **k: utils.RolloutStats()
            import numpy as np
            import xminigrid
            from xminigrid.benchmarks import Benchmark
            arrays = dict(np.load(spec["rulesets"]))  # the rulesets bench_peers.py gives both sides
            xminigrid.load_benchmark = lambda name: Benchmark(**{k: jax.numpy.asarray(v) for k, v in arrays.items()})
        if spec["kind"] == "sfl":  # its test-set evaluations (before training and after each period) off
            import sfl.runners
            for runner in (sfl.runners.EvalSingletonsRunner, sfl.runners.EvalSampledRunner):
                runner.run = lambda self, *a, **k: {}
        runpy.run_path(spec["script"], run_name="__main__")
    except Captured:
        pass
    finally:
        jax.jit, jax.pmap = real_jit, real_pmap
        sys.argv, sys.path[:] = old_argv, old_path
    if "fun" not in found:
        raise SystemExit(f"{spec['script']} ended without calling its {target}")
    return found


def build(spec: dict, found: dict):
    """(compiled unit, initial state, step function state -> state)."""
    import jax

    kind = spec["kind"]
    if kind == "jaxued":
        train_step = found["scanned"]["train_step"]
        carry = found["args"][0]
        n = spec["refresh_every"]  # updates per call: 1, or n in a scan as its train_and_eval_step scans them
        one = (lambda c: train_step(c, None)) if n == 1 else (lambda c: jax.lax.scan(train_step, c, None, n))
        unit = jax.jit(one).lower(carry).compile()
        return unit, carry, lambda c: unit(c)[0]
    if kind == "sfl":
        train_step = found["scanned"]["train_step"]
        scoring = found["jitted"]["get_learnability_set"]
        runner_state, rng = found["args"]
        k = spec["refresh_every"]

        def period(runner_state, rng):
            scores, instances = scoring(rng, runner_state[0].params)
            (runner_state, _), metrics = jax.lax.scan(train_step, (runner_state, instances), None, k)
            return runner_state, (scores, metrics)

        unit = jax.jit(period).lower(runner_state, rng).compile()
        state = (runner_state, rng)

        def step(state):
            runner_state, rng = state
            rng, key = jax.random.split(rng)
            return unit(runner_state, key)[0], rng
        return unit, state, step
    if kind == "xland":
        rng, train_state, init_hstate = found["args"]
        unit = jax.pmap(found["fun"], **found["wrapper_kwargs"]).lower(rng, train_state, init_hstate).compile()

        def step(state):
            rng, train_state = state
            keys = jax.vmap(jax.random.split)(rng)
            return keys[:, 0], unit(keys[:, 1], train_state, init_hstate)["state"]
        return unit, (rng, train_state), step
    raise SystemExit(f"unknown kind {kind!r}")


def main():
    spec = json.loads(sys.argv[1])
    stub_wandb()
    import os
    os.chdir(spec["cwd"])
    import jax

    if not hasattr(jax, "tree_map"):  # removed in JAX 0.6; the paper's code calls it (jax.tree.map is the same)
        jax.tree_map = jax.tree.map
    start = time.perf_counter()
    found = capture(spec)
    _, state, step = build(spec, found)
    serve(step, state, start)


def serve(step, state, start: float):
    """The protocol (module docstring) around `step` (state -> state), after one untimed call; both sides use it."""
    import jax
    import jaxlib

    state = jax.block_until_ready(step(state))
    print(json.dumps({"ready": True, "setup_seconds": time.perf_counter() - start, "jax": jax.__version__,
                      "jaxlib": jaxlib.__version__}), flush=True)
    for line in sys.stdin:
        if line.strip() != "go":
            break
        tick = time.perf_counter()
        state = jax.block_until_ready(step(state))
        print(json.dumps({"seconds": time.perf_counter() - tick}), flush=True)


if __name__ == "__main__":
    main()
