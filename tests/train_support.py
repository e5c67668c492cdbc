"""Tiny training configurations shared by the trainer, evaluation and analysis tests."""

import jax
import numpy as np

from sfl_cli import config as configuration, host_loop, runs, train

TINY = {"ppo.num_envs": "4", "ppo.num_steps": "8", "ppo.updates": "4", "ppo.epochs": "1", "ppo.minibatches": "2",
        "sfl.num_levels": "8", "sfl.score_batch": "8", "sfl.buffer_size": "2", "sfl.rollout_steps": "12",
        "sfl.refresh_every": "2", "eval.every": "0", "eval.episodes": "1", "probe.every": "0",
        "run.checkpoint_every": "1"}
TINY_NETWORK = {"minigrid": {"network.lstm_size": "8", "network.head_size": "8"},
                "jaxnav": {"network.hidden_size": "8", "network.gru_size": "8", "network.head_size": "8"}}
TINY_NETWORK["jaxnav-multi"] = TINY_NETWORK["jaxnav"]


def tiny(env, method, **extra):
    """The tiny config of (env, method); keys of other methods' sections are dropped."""
    overrides = {**TINY, **TINY_NETWORK[env], **{k: str(v) for k, v in extra.items()}}
    if method != "sfl":
        overrides = {k: v for k, v in overrides.items() if not k.startswith("sfl.")}
    return configuration.resolve(env, method, "cpu", None, overrides)


def tiny_cli_sets(env, method="dr"):
    """The tiny config as `--set KEY=VALUE` arguments for `sfl train`."""
    pairs = {**TINY, **TINY_NETWORK[env]}
    return [arg for key, value in pairs.items() if method == "sfl" or not key.startswith("sfl.")
            for arg in ("--set", f"{key}={value}")]


def train_tiny(run_dir, env, method, **extra):
    config = tiny(env, method, **extra)
    runs.create(run_dir, config)
    host_loop.run(config, run_dir, log=lambda text: None)
    return run_dir


def final_params(run_dir, config, seed):
    template = jax.tree.map(lambda x: np.asarray(x[0]), train.trainer_for(config).init(train.seed_keys(config)).train_state.params)
    return runs.load_params(run_dir, seed, template)
