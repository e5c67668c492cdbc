"""What a sweep costs beyond training: per-run overhead and the wall time of a small sweep at N runs at once.

    python benchmarks/bench_sweep.py [--updates 20] [--out DIR] [--json]

Every run is a tiny Minigrid DR run of the cpu preset with a small network (TINY below, --updates
updates, no evaluation), so that the overhead is visible against its training. Rows:

- imports: `python -c "import sfl_cli.cli, sfl_cli.train"` (process start and imports, no JAX
  program), the best of 3.
- run, no cache / cold cache / warm cache: one `sfl train` process: its wall time, the status's
  compile_seconds (tracing and compiling its programs) and wall_seconds (training, without
  compilation). No cache: JAX's persistent compilation cache off; cold: on, in an empty directory;
  warm: the same directory again, for a second run of the same kind (what every run after the first
  of a kind in a sweep sees: `sfl sweep` turns the cache on in EXP/jax-cache).
- sweep N=1, N=2: `sfl sweep` of a spec of 2 such runs (seeds 0 and 1, separate runs) with
  --concurrent N, on a warm cache: its wall time.

Each row records the 1-minute load average before it: on a machine shared with other work, times
scale with the load, and only rows at similar load compare.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TINY = {"ppo.num_envs": 4, "ppo.num_steps": 8, "ppo.epochs": 1, "ppo.minibatches": 2, "network.lstm_size": 8,
        "network.head_size": 8, "eval.every": 0, "probe.every": 0}
SFL = [sys.executable, "-m", "sfl_cli"]


def load() -> float:
    return os.getloadavg()[0]


def timed(command: list[str], env: dict) -> float:
    tick = time.perf_counter()
    subprocess.run(command, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - tick


def train(run_dir: Path, updates: int, env: dict) -> dict:
    sets = [arg for key, value in TINY.items() for arg in ("--set", f"{key}={value}")]
    before = load()
    wall = timed([*SFL, "train", "--env", "minigrid", "--method", "dr", "--preset", "cpu", "--updates", str(updates),
                  "--out", str(run_dir), *sets], env)
    status = json.loads((run_dir / "status.json").read_text())
    return {"process_seconds": wall, "compile_seconds": status["compile_seconds"],
            "train_seconds": status["wall_seconds"], "load": before}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=20)
    parser.add_argument("--out", type=Path, default=None, help="working directory (default a temporary one)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    root = args.out or Path(tempfile.mkdtemp(prefix="bench-sweep-"))
    root.mkdir(parents=True, exist_ok=True)
    base = {key: value for key, value in os.environ.items() if not key.startswith("JAX_COMPILATION_CACHE")}
    cached = {**base, "JAX_COMPILATION_CACHE_DIR": str(root / "jax-cache"), "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0"}
    rows = {}
    before = load()
    rows["imports"] = {"process_seconds": min(timed([sys.executable, "-c", "import sfl_cli.cli, sfl_cli.train"], base)
                                              for _ in range(3)), "load": before}
    rows["run, no cache"] = train(root / "no-cache", args.updates, base)
    rows["run, cold cache"] = train(root / "cold", args.updates, cached)
    rows["run, warm cache"] = train(root / "warm", args.updates, cached)
    spec = root / "sweep.toml"
    sets = ", ".join(f'"{key}" = {value}' for key, value in TINY.items())
    spec.write_text(f'[sweep]\nout = "{root / "sweep"}"\n[grid]\nenvs = ["minigrid"]\nmethods = ["dr"]\npreset = "cpu"\n'
                    f'seeds = [0, 1]\nupdates = {args.updates}\nset = {{ {sets} }}\n')
    for concurrent in (1, 2):
        before = load()
        wall = timed([*SFL, "sweep", str(spec), "--out", str(root / f"sweep-{concurrent}"), "--concurrent",
                      str(concurrent)], cached)
        rows[f"sweep of 2 runs, N={concurrent}"] = {"process_seconds": wall, "load": before}
    if args.json:
        print(json.dumps({"updates": args.updates, "tiny": TINY, "cpus": os.cpu_count(), "rows": rows}, indent=2))
        return
    print(f"{'':28} {'process s':>10} {'compile s':>10} {'train s':>8} {'load':>6}")
    for name, row in rows.items():
        cells = [f"{row[key]:10.1f}" if key in row else f"{'—':>10}" for key in ("process_seconds", "compile_seconds")]
        train_cell = f"{row['train_seconds']:8.1f}" if "train_seconds" in row else f"{'—':>8}"
        print(f"{name:28} {cells[0]} {cells[1]} {train_cell} {row['load']:6.1f}")


if __name__ == "__main__":
    main()
