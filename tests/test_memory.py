"""The device-memory estimate of `sfl train --dry-run` (sfl_cli/memory.py): hand-worked parts, and the
whole against XLA's own accounting of the compiled programs. The default cases are the programs of
tests/test_train.py and the shared run fixtures, so in a full run their compilation is already done."""

import json

import jax
import pytest
from train_support import tiny, tiny_cli_sets

from sfl_cli import memory, train

F32 = 4


def test_parameters_optimizer_state_and_rollout_buffer_by_hand():
    """JaxNav's network at width 8 on its 205-float observation: embed 205·8 + 8, GRU input 8·24 + 24 and
    recurrent 8·24 + 8 (only `hn` has a bias), actor 8·8 + 8 and 8·2 + 2 (+ 2 log-std), critic 8·8 + 8 and
    8·1 + 1: 2237 floats. Adam keeps two moments of each and a step count, the lr schedule a count of its
    own. Each rollout step of an env keeps the 205-float observation, a 2-float action, log-prob, value,
    reward (floats), done, reset, mask and success (bools), and PPO adds an advantage and a target."""
    config = tiny("jaxnav", "dr", seeds=2)
    parts = memory.estimate(config)
    params = 205 * 8 + 8 + (8 * 24 + 24) + (8 * 24 + 8) + (8 * 8 + 8) + (8 * 2 + 2) + 2 + (8 * 8 + 8) + (8 + 1)
    assert params == 2237
    assert parts["parameters"] == 2 * params * F32
    assert parts["optimizer_state"] == 2 * (2 * params * F32 + 4 + 4)
    per_step = (205 + 2 + 1 + 1 + 1) * F32 + 4 * 1 + 2 * F32
    assert parts["rollout_buffer"] == 2 * 4 * 8 * per_step  # 2 seeds × 4 envs × 8 steps
    assert parts["level_buffers"] == 0 and parts["score_collection"] == 0 and parts["evaluation"] == 0  # dr, eval off
    assert parts["training_state"] >= parts["parameters"] + parts["optimizer_state"]
    assert parts["update"] == parts["rollout_states"] + parts["rollout_buffer"] + parts["ppo_step"]
    assert parts["total"] == 2 * parts["training_state"] + parts["update"]


def _xla_bytes(function, states) -> int:
    """What XLA allocates for one call of a jitted trainer function: its arguments, outputs and temporaries."""
    analysis = function.lower(states).compile().memory_analysis()
    return analysis.argument_size_in_bytes + analysis.output_size_in_bytes + analysis.temp_size_in_bytes


LARGER = {"ppo.num_envs": 64, "ppo.num_steps": 64}  # the rollout and PPO step, not the parameters, dominate


@pytest.mark.parametrize("env, method, extra", [
    ("minigrid", "dr", {"seeds": 2}),
    ("minigrid", "sfl", {}),
    ("jaxnav", "sfl", {"eval.every": 2}),
    pytest.param("minigrid", "dr", {**LARGER, "network.lstm_size": 64}, marks=pytest.mark.slow),
    pytest.param("jaxnav", "sfl", {**LARGER, "sfl.score": "pvl", "sfl.num_levels": 256, "sfl.score_batch": 64,
                                   "sfl.rollout_steps": 200}, marks=pytest.mark.slow),
])
def test_estimate_is_within_a_factor_two_of_xla(env, method, extra):
    config = tiny(env, method, **extra)
    parts = memory.estimate(config)
    trainer = train.trainer_for(config)
    states = jax.eval_shape(trainer.init, train.seed_keys(config))
    phases = [(trainer.update, parts["update"])]
    if trainer.curriculum.refresh_every is not None:
        phases.append((trainer.refresh, parts["score_collection"]))
    for function, phase in phases:
        estimated, compiled = 2 * parts["training_state"] + phase, _xla_bytes(function, states)
        assert compiled / 2 <= estimated <= 2 * compiled, (estimated, compiled)


@pytest.mark.slow
def test_meta_rl_estimate_is_within_a_factor_two_of_xla():
    """XLand's meta-updates: the chunked rollout, what is kept of every chunk, and the SFL refresh."""
    from sfl_cli import config as configuration

    config = configuration.resolve("xland", "sfl", "cpu", None, {
        "ppo.num_envs": "16", "ppo.num_steps": "64", "ppo.chunk_steps": "16", "network.gru_size": "16",
        "network.head_size": "16", "sfl.num_levels": "32", "sfl.score_batch": "16", "sfl.rollout_steps": "64",
        "sfl.buffer_size": "8", "eval.every": "0", "probe.every": "0"})
    parts = memory.estimate(config)
    trainer = train.trainer_for(config)
    states = jax.eval_shape(trainer.init, train.seed_keys(config))
    for function, phase in ((trainer.update, parts["update"]), (trainer.refresh, parts["score_collection"])):
        estimated, compiled = 2 * parts["training_state"] + phase, _xla_bytes(function, states)
        assert compiled / 2 <= estimated <= 2 * compiled, (estimated, compiled)


def test_dry_run_prints_the_estimate_and_compiles_nothing(run_cli, tmp_path):
    extra = {"ppo.num_envs": 6}  # a program no other test compiles
    sets = tiny_cli_sets("minigrid", "sfl") + ["--set", "ppo.num_envs=6"]
    code, out, _ = run_cli("train", "--env", "minigrid", "--method", "sfl", "--preset", "cpu", *sets, "--dry-run",
                           "--json", "--out", tmp_path / "run")
    assert code == 0 and not (tmp_path / "run").exists()
    config = tiny("minigrid", "sfl", **extra)
    reported = json.loads(out)["device_memory"]
    assert reported == memory.estimate(config)
    assert reported["score_collection"] > 0 and reported["level_buffers"] > 0
    assert reported["total"] == 2 * reported["training_state"] + max(
        reported["update"], reported["score_collection"], reported["evaluation"])
    trainer = train.trainer_for(config)
    assert trainer.update._cache_size() == 0 and trainer.refresh._cache_size() == 0
    code, out, _ = run_cli("train", "--env", "minigrid", "--method", "sfl", "--preset", "cpu", *sets, "--dry-run",
                           "--out", tmp_path / "run")
    assert code == 0 and "device memory" in out and "total: 2 × training state" in out
