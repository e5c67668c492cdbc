"""Does the policy's spread bound JaxNav's success? A run's Gaussian policy (state-independent log-std) under the
laptop preset's entropy bonus: its log-std per action dimension, and its mean success on the first N levels
of the shipped set of the distribution it trained on, acting as the protocol does (sampled actions) and on the
Gaussian's mean instead, E episodes per level, every seed of the run. JSON on stdout (plots/README.md).

    python experiments/laptop/policy_spread.py RUN [-n 1000] [--episodes 10]
"""

from __future__ import annotations

import argparse
import json
import sys

import jax
import numpy as np

from sfl_cli import levelsets
from sfl_cli.evaluate import episodes, inputs


def log_std(params) -> list[float]:
    """The network's state-independent log-std parameter (one per action dimension)."""
    found = [np.asarray(leaf) for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]
             if "log_std" in jax.tree_util.keystr(path)]
    if len(found) != 1:
        raise SystemExit(f"policy_spread.py: the network has {len(found)} log-std parameters, not one: a Gaussian "
                         f"policy (JaxNav) is needed")
    return [round(float(value), 4) for value in found[0].ravel()]


def spread(run_dir: str, count: int, episode_count: int) -> dict:
    (run,) = inputs.load_runs([run_dir])
    path = inputs.shipped_levels(run.env_name, [run])
    level_set = levelsets.read(path, run.env_name)
    first = jax.tree.map(lambda x: np.asarray(x)[:count], level_set.levels)
    ids = np.asarray(level_set.column("level_id"))[:count]
    result = {"run": run.label, "levels": str(path.name), "num_levels": len(ids), "episodes": episode_count,
              "seeds": {}}
    for seed in run.seeds:
        params = run.trained.params[seed]
        row = {"log_std": log_std(params), "update": run.trained.update}
        for name, deterministic in (("sampled", False), ("mean_action", True)):
            success, _ = episodes.evaluate_levels(run.trained.trainer.module, params, run.env_name, level_set.params,
                                                  first, ids, episodes.pass_key(seed, "A"), episode_count,
                                                  deterministic=deterministic)
            row[f"success_{name}"] = round(float(success.mean()), 4)
        result["seeds"][str(seed)] = row
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", help="a run directory of a JaxNav run")
    parser.add_argument("-n", "--num-levels", type=int, default=1000)
    parser.add_argument("--episodes", type=int, default=10)
    args = parser.parse_args(argv)
    print(json.dumps(spread(args.run, args.num_levels, args.episodes), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
