"""Our trainers against the trainers a user would otherwise run, each peer at its published configuration scaled
identically for a CPU, timed in the same run: the paper's own SFL trainers (JaxNav, Minigrid), JaxUED's
examples (DR, PLR, ACCEL on Minigrid) and xland-minigrid's meta-RL baseline.

    benchmarks/peers/setup.sh PEERS_DIR          # once: the checkouts and their own environment, PEERS_DIR/.venv
    # and xland-minigrid's (Python 3.10, PEERS_DIR/.venv-jax-0.6.2): the command in setup.sh's header
    python benchmarks/bench_peers.py --peers-dir PEERS_DIR [--peer NAME|all] [--calls 5] [--json out.json]

Each side runs in its own process and environment: ours in this one (`python benchmarks/bench_peers.py --side
ours ...`), the peer in PEERS_DIR/.venv (`benchmarks/peers/peer_side.py`, which runs the peer's own script
from its checkout until its compiled training call and times that code). Both compile first (not timed),
run one untimed call, then the driver interleaves them, one call each in turn, `--calls` times. A call is one
update, or for SFL one refresh period: the scoring rollouts (num_levels x rollout_steps) and then
refresh_every updates, so SFL's scoring is inside the time on both sides. The table gives, per side, the
median seconds per call and the env steps trained on per second (num_envs x num_steps per update, the
scoring steps not counted as trained on), and the ratio ours / peer. No side evaluates on test levels
inside the timed calls (ours: eval and probe off; the peers' evaluation is left out, see peer_side.py).
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent

# The paper's Minigrid PPO settings (paper Appendix C), which both sides of every Minigrid peer run with.
MAZE_PPO = ["--epoch_ppo", "4", "--num_minibatches", "4", "--lr", "2.5e-4", "--clip_eps", "0.04",
            "--entropy_coeff", "0", "--critic_coeff", "0.5", "--gamma", "0.99", "--gae_lambda", "0.95",
            "--max_grad_norm", "0.5", "--n_walls", "60", "--agent_view_size", "5"]
MAZE = dict(num_envs=32, num_steps=256)
# PLR at the paper's settings (our `minigrid plr` preset) with the buffer scaled to the CPU batch: 64 levels, so
# that it is full after 2 updates (the untimed call and the first timed one) and replays start.
PLR_ARGS = ["--level_buffer_capacity", "64", "--replay_prob", "0.5", "--staleness_coeff", "0.3",
            "--minimum_fill_ratio", "1.0", "--prioritization", "topk", "--temperature", "1.0", "--topk_k", "1",
            "--no-buffer_duplicate_check", "--score_function", "MaxMC", "--exploratory_grad_updates"]
PLR_SET = {"plr.capacity": 64}
HYDRA = ["hydra.job.chdir=False", "hydra.output_subdir=null", "hydra.run.dir=.", "SAVE_PATH=null"]


def _jaxued(script, method, extra_args, extra_set):
    return dict(
        kind="jaxued", script=f"jaxued/examples/{script}", cwd="jaxued", method=method, env="minigrid", refresh_every=1,
        argv=["--num_train_envs", str(MAZE["num_envs"]), "--num_steps", str(MAZE["num_steps"]), *MAZE_PPO,
              "--num_updates", "1000", "--eval_freq", "10", "--checkpoint_save_interval", "0", "--seed", "0",
              *extra_args],
        ours={"ppo.num_envs": MAZE["num_envs"], "ppo.num_steps": MAZE["num_steps"], **extra_set},
        config=f"{MAZE['num_envs']} envs x {MAZE['num_steps']} steps, 4 epochs x 4 minibatches, conv 16 + LSTM 256")


def _sfl(env, script, num_envs, num_steps, levels, batch, rollout, buffer, every, extra):
    return dict(
        kind="sfl", script=f"sampling-for-learnability/sfl/train/{script}", cwd="sampling-for-learnability",
        method="sfl", env=env, refresh_every=every,
        argv=[f"learning.NUM_ENVS={num_envs}", f"learning.NUM_STEPS={num_steps}",
              f"learning.NUM_ENVS_FROM_SAMPLED={num_envs // 2}", f"learning.NUM_ENVS_TO_GENERATE={num_envs // 2}",
              f"learning.EVAL_FREQ={every}", f"BATCH_SIZE={batch}", f"NUM_BATCHES={levels // batch}",
              f"ROLLOUT_STEPS={rollout}", f"NUM_TO_SAVE={buffer}", "SEED=0", *extra, *HYDRA],
        ours={"ppo.num_envs": num_envs, "ppo.num_steps": num_steps, "sfl.num_levels": levels,
              "sfl.score_batch": batch, "sfl.rollout_steps": rollout, "sfl.buffer_size": buffer,
              "sfl.refresh_every": every, "sfl.buffer_fraction": 0.5},
        config=f"{num_envs} envs x {num_steps} steps, 4 epochs x 4 minibatches; every {every} updates "
               f"{levels} levels x {rollout} scoring steps, buffer {buffer}")


XLAND = dict(num_envs=32, num_steps=256, chunk=32, minibatches=16)
PEERS = {
    # JaxNav: JaxMARL's JaxNav takes minutes per refresh period at 32 x 128 on this CPU, so its batch is smaller
    "jaxnav-sfl": dict(_sfl("jaxnav", "jaxnav_sfl.py", 16, 64, 32, 16, 100, 8, 2, ["env.num_agents=1"]),
                       label="paper jaxnav_sfl.py"),
    # Minigrid: the peer's train_and_eval_step renders its top 20 levels, so its buffer holds at least 20
    "minigrid-sfl": dict(_sfl("minigrid", "minigrid_sfl.py", 32, 256, 64, 32, 256, 32, 4, []),
                         label="paper minigrid_sfl.py"),
    "jaxued-plr": dict(_jaxued("maze_plr.py", "plr", PLR_ARGS, PLR_SET), label="JaxUED maze_plr.py (PLR)"),
    "jaxued-accel": dict(_jaxued("maze_plr.py", "accel", [*PLR_ARGS, "--use_accel", "--num_edits", "20"],
                                 {**PLR_SET, "accel.num_edits": 20}), label="JaxUED maze_plr.py (ACCEL)"),
    "jaxued-dr": dict(_jaxued("maze_dr.py", "dr", [], {}), label="JaxUED maze_dr.py (DR)"),
    # diagnostic (not in `all`): the peer's updates 10 to a call, in a scan as its train_and_eval_step runs them
    # (ours: 10 calls of Trainer.update, as `sfl train` runs them)
    "jaxued-dr-scan10": dict(_jaxued("maze_dr.py", "dr", [], {}), refresh_every=10,
                             label="JaxUED maze_dr.py (DR), scan of 10"),
    "xland-dr": dict(
        # its training/utils.py does not import on Python 3.11 (RolloutStats, a flax struct, has jax-array
        # defaults, which 3.11's dataclasses refuse as mutable), so it runs on Python 3.10 with the JAX its
        # checkout's uv.lock resolves there: `setup.sh PEERS_DIR --jax 0.6.2 --python python3.10`
        venv=".venv-jax-0.6.2",
        kind="xland", script="xland-minigrid/training/train_meta_task.py", cwd="xland-minigrid", method="dr",
        env="xland", refresh_every=1,
        argv=["--env_id", "XLand-MiniGrid-R4-13x13", "--benchmark_id", "high-3m", "--num_envs", str(XLAND["num_envs"]),
              "--num_steps_per_env", str(XLAND["num_steps"]), "--num_steps_per_update", str(XLAND["chunk"]),
              "--update_epochs", "1", "--num_minibatches", str(XLAND["minibatches"]),
              "--total_timesteps", str(XLAND["num_envs"] * XLAND["num_steps"]), "--eval_num_envs", "1",
              "--train_seed", "0"],
        ours={"ppo.num_envs": XLAND["num_envs"], "ppo.num_steps": XLAND["num_steps"],
              "ppo.chunk_steps": XLAND["chunk"], "ppo.minibatches": XLAND["minibatches"]},
        config=f"{XLAND['num_envs']} envs x {XLAND['num_steps']} steps (chunks of {XLAND['chunk']}), 1 epoch x "
               f"{XLAND['minibatches']} minibatches, GRU 1024, R4-13x13",
        label="xland-minigrid train_meta_task.py"),
}

DIAGNOSTIC = ("jaxued-dr-scan10",)


def steps_per_call(peer: dict) -> int:
    ours = peer["ours"]
    return ours["ppo.num_envs"] * ours["ppo.num_steps"] * peer["refresh_every"]


def our_side(name: str):
    """Our trainer for peer `name`: `sfl train --env ENV --method METHOD --preset paper --set ...` with eval and
    probe off; one call = one `Trainer.update`, or for SFL `Trainer.refresh` then refresh_every updates."""
    import time

    import jax

    from sfl_cli import config as configuration, train

    peer = PEERS[name]
    start = time.perf_counter()
    overrides = {key: str(value) for key, value in {**peer["ours"], "eval.every": 0, "probe.every": 0}.items()}
    config = configuration.resolve(peer["env"], peer["method"], "paper", None, overrides)
    trainer = train.trainer_for(config)
    states = jax.block_until_ready(trainer.init(train.seed_keys(config)))
    update = trainer.update.lower(states).compile()
    refresh = trainer.refresh.lower(states).compile() if peer["kind"] == "sfl" else None

    def call(states):
        if refresh is not None:
            states = jax.block_until_ready(refresh(states))
        for _ in range(peer["refresh_every"]):
            states, metrics = update(states)
            jax.block_until_ready(metrics)
        return states

    sys.path.insert(0, str(HERE / "peers"))
    from peer_side import serve
    serve(call, states, start)


def write_rulesets(path: Path, count: int = 4096, seed: int = 0):
    """XLand rulesets from our generator (the `high-3m` benchmark's recipe) in xminigrid's Benchmark layout, for the
    peer (xminigrid would download its benchmark); our trainer draws its own from the same generator."""
    import jax
    import numpy as np

    from sfl_cli.envs.xland import generate
    from sfl_cli.envs.xland.level import Params

    levels = jax.vmap(lambda key: generate.sample_level(key, Params()))(jax.random.split(jax.random.PRNGKey(seed), count))
    rules = np.asarray(levels.rules)
    np.savez(path, goals=np.asarray(levels.goal), rules=rules, init_tiles=np.asarray(levels.init_tiles),
             num_rules=(rules != 0).any(-1).sum(-1).astype(np.int32))


class Side:
    """One side's process, driven line by line."""

    def __init__(self, command, cwd, log, env):
        self.process = subprocess.Popen(command, cwd=cwd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                        stderr=log, text=True, bufsize=1, env=env)
        self.info = self._read()

    def _read(self) -> dict:
        for line in self.process.stdout:
            line = line.strip()
            if line.startswith("{"):
                return json.loads(line)
        self.process.wait()
        raise RuntimeError(f"{self.process.args[:3]} ended (exit {self.process.returncode}) before answering")

    def call(self) -> float:
        self.process.stdin.write("go\n")
        return self._read()["seconds"]

    def close(self):
        if self.process.poll() is None:
            self.process.stdin.write("quit\n")
            self.process.stdin.close()
            self.process.wait(timeout=60)


def side_env(cache: Path | None) -> dict:
    """The sides' environment: JAX's persistent compilation cache in `cache` (both sides; compiling is not timed,
    a warm cache only shortens the setup), every program cached."""
    import os
    env = dict(os.environ)
    if cache is not None:
        env.update(JAX_COMPILATION_CACHE_DIR=str(cache), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
                   JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    return env


def measure(name: str, peers_dir: Path, python: str | None, calls: int, workdir: Path, cache: Path | None) -> dict:
    peer = PEERS[name]
    python = python or str(peers_dir / peer.get("venv", ".venv") / "bin" / "python")
    if not Path(python).exists():
        raise RuntimeError(f"{python} not found: run benchmarks/peers/setup.sh {peers_dir}"
                           + (f" --jax {peer['venv'].split('-')[-1]} (see PEERS)" if "venv" in peer else ""))
    spec = {"script": str(peers_dir / peer["script"]), "argv": peer["argv"], "cwd": str(peers_dir / peer["cwd"]),
            "kind": peer["kind"], "refresh_every": peer["refresh_every"]}
    if peer["kind"] == "xland":
        spec["rulesets"] = str(workdir / "rulesets.npz")
        if not Path(spec["rulesets"]).exists():
            write_rulesets(Path(spec["rulesets"]))
    log = open(workdir / f"{name}.log", "w")
    print(f"[{name}] compiling both sides (logs: {log.name})", file=sys.stderr, flush=True)
    sides = []
    times = {"ours": [], "peer": []}
    try:
        ours = Side([sys.executable, str(Path(__file__).resolve()), "--side", "ours", "--peer", name], ROOT, log,
                    side_env(cache))
        sides.append(ours)
        theirs = Side([python, str(HERE / "peers" / "peer_side.py"), json.dumps(spec)], ROOT, log, side_env(cache))
        sides.append(theirs)
        for index in range(calls):
            times["ours"].append(ours.call())
            times["peer"].append(theirs.call())
            print(f"[{name}] call {index + 1}/{calls}: ours {times['ours'][-1]:.2f} s, peer "
                  f"{times['peer'][-1]:.2f} s", file=sys.stderr, flush=True)
    finally:
        for side in sides:
            side.close()
        log.close()
    return row(name, times, ours.info, theirs.info)


def row(name: str, times: dict, ours_info: dict, peer_info: dict) -> dict:
    """One table row from the per-call seconds of both sides."""
    peer = PEERS[name]
    steps = steps_per_call(peer)
    medians = {side: statistics.median(seconds) for side, seconds in times.items()}
    rates = {side: steps / median for side, median in medians.items()}
    return {"peer": name, "label": peer["label"], "config": peer["config"], "steps_per_call": steps,
            "calls": len(times["ours"]), "seconds": times, "median_seconds": medians, "steps_per_second": rates,
            "ratio": rates["ours"] / rates["peer"], "ours_jax": ours_info.get("jax"), "peer_jax": peer_info.get("jax"),
            "setup_seconds": {"ours": ours_info.get("setup_seconds"), "peer": peer_info.get("setup_seconds")}}


def table(rows: list[dict]) -> str:
    lines = [f"{'peer':<34} {'peer jax':>8} {'ours s':>8} {'peer s':>8} {'ours steps/s':>13} {'peer steps/s':>13} "
             f"{'ratio':>7}  config"]
    for r in rows:
        lines.append(f"{r['label']:<34} {r['peer_jax'] or '?':>8} {r['median_seconds']['ours']:>8.3f} "
                     f"{r['median_seconds']['peer']:>8.3f} {r['steps_per_second']['ours']:>13,.0f} "
                     f"{r['steps_per_second']['peer']:>13,.0f} {r['ratio']:>6.2f}x  {r['config']}")
    return "\n".join(lines)


def parse(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--peer", default="all", help=f"one of {', '.join(PEERS)}, a comma list, or all (all but "
                        f"the diagnostic {', '.join(DIAGNOSTIC)})")
    parser.add_argument("--peers-dir", type=Path, default=Path("/work/peers"),
                        help="where benchmarks/peers/setup.sh put the checkouts and .venv")
    parser.add_argument("--python", help="the peers' interpreter (default PEERS_DIR/.venv/bin/python, for "
                        "xland-dr PEERS_DIR/.venv-jax-0.6.2/bin/python)")
    parser.add_argument("--calls", type=int, default=5, help="timed calls per side (median over them)")
    parser.add_argument("--json", type=Path, help="also write the rows (every call's seconds) here")
    parser.add_argument("--cache-dir", type=Path, help="JAX's persistent compilation cache for both sides "
                        "(default PEERS_DIR/.jax-cache; 'none': no cache)")
    parser.add_argument("--keep-logs", type=Path, help="copy each peer's log (both sides' stderr) into this folder")
    parser.add_argument("--side", choices=["ours"], help=argparse.SUPPRESS)  # internal: one side's process
    args = parser.parse_args(argv)
    names = [n for n in PEERS if n not in DIAGNOSTIC] if args.peer == "all" else args.peer.split(",")
    unknown = [n for n in names if n not in PEERS]
    if unknown:
        parser.error(f"unknown peer {unknown[0]!r}; choose from {', '.join(PEERS)} or all")
    if args.calls < 1:
        parser.error("--calls must be at least 1")
    args.names = names
    return args


def main(argv=None):
    args = parse(argv)
    if args.side == "ours":
        return our_side(args.names[0])
    python = args.python
    cache = None if str(args.cache_dir) == "none" else (args.cache_dir or args.peers_dir / ".jax-cache")
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-peers-") as tmp:
        for name in args.names:
            try:
                rows.append(measure(name, args.peers_dir, python, args.calls, Path(tmp), cache))
                print(table(rows[-1:]).splitlines()[-1], file=sys.stderr, flush=True)
                if args.json:  # after every peer, so that a run cut short keeps what it measured
                    from sfl_cli import atomic
                    atomic.write_bytes(args.json, json.dumps(rows, indent=1).encode())
            except RuntimeError as error:
                log_path = Path(tmp) / f"{name}.log"
                log = log_path.read_text()[-3000:] if log_path.exists() else ""
                print(f"[{name}] failed: {error}\n{log}", file=sys.stderr)
            if args.keep_logs and (Path(tmp) / f"{name}.log").exists():
                import shutil
                args.keep_logs.mkdir(parents=True, exist_ok=True)
                shutil.copy(Path(tmp) / f"{name}.log", args.keep_logs / f"{name}.log")
    print(table(rows))
    if rows:
        print(f"ours on jax {rows[0]['ours_jax']}; median of {args.calls} calls per side", file=sys.stderr)


if __name__ == "__main__":
    main()
