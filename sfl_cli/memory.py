"""Device memory of a training run, estimated from shapes alone (`jax.eval_shape` of the trainer's own
functions: nothing is compiled or allocated), for `sfl train --dry-run`.

The compiled programs run one at a time, so the peak is the training state plus the largest phase. The
training state (parameters, optimizer state, the curriculum's level buffers) is held twice while a phase
runs: the jitted update and refresh take the states and return new ones without donating the old.
- update: the rollout's start and end (env states, levels, observations, recurrent states), the
  rollout buffer (a chunk's trajectory, its advantages and return targets; on meta-RL envs also what
  is kept of every chunk: values, rewards, dones, masks, success and advantages), and PPO's step: the
  epoch's shuffled copy of the batch, one minibatch's activations kept for the backward pass (the loss's
  VJP residuals) and the gradients;
- score collection (SFL's refresh): the `num_levels` candidate levels and their statistics, and one
  `score_batch` chunk's rollout state (a regret score also keeps the chunk's per-step values, rewards,
  dones, masks and success, and GAE's advantages and targets);
- evaluation: the test set's and the probe's episodes, run all at once (env states, levels, observations,
  recurrent states of levels × episodes envs).
Every part is for all seeds of the run together, on one device (seeds sharded over D devices: about 1/D
of it on each). XLA's fusion decisions and workspace are not modelled: tests/test_memory.py checks the
estimate against XLA's own `memory_analysis()` of the compiled update and refresh (within 2×).
"""

from __future__ import annotations

import math

import jax
import numpy as np

from sfl_cli import rollout, train
from sfl_cli.agents import ppo


def nbytes(tree) -> int:
    """Bytes of the arrays (or shapes) of a pytree."""
    return sum(math.prod(leaf.shape) * np.dtype(leaf.dtype).itemsize for leaf in jax.tree.leaves(tree))


def _shapes(tree, batch: int):
    """`tree`'s leaves with their leading axis set to `batch` (shapes only)."""
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct((batch,) + tuple(x.shape[1:]), x.dtype), tree)


def _episodes_state(env, env_params, initial_hidden, num_agents: int, levels) -> int:
    """Bytes of a batch of envs started on `levels` (shapes): env states, levels, observations, recurrent states."""
    start = jax.eval_shape(lambda key, levels: rollout.begin(env, env_params, key, levels, initial_hidden, num_agents),
                           jax.random.PRNGKey(0), levels)
    return nbytes(start)


def _update(trainer, seed) -> dict:
    """One seed's update (`Trainer._update_all`): rollout states, rollout buffer, PPO step."""
    settings = trainer.config["ppo"]
    begun = jax.eval_shape(trainer._begin_one, seed)
    collected = jax.eval_shape(trainer._collect_chunk, seed.train_state, begun["start"], begun["keys"])
    _, advantages, targets = collected["batch"]
    buffer = nbytes((collected["trajectory"], advantages, targets))
    if trainer.chunks > 1:
        kept = rollout.outcomes_only(collected["trajectory"])
        buffer += trainer.chunks * nbytes((kept, collected["advantages"]))
    actors = advantages.shape[1] // settings["minibatches"]
    minibatch = jax.tree.map(lambda x: jax.ShapeDtypeStruct((x.shape[0], actors) + x.shape[2:], x.dtype),
                             collected["batch"])  # time-major [T, actors, ...]
    hidden = _shapes(begun["start"].hidden, actors)

    def residuals(params, hidden, minibatch):
        loss = lambda params: ppo.loss_fn(params, trainer.module.apply, hidden, *minibatch, settings["clip_eps"],
                                          settings["vf_coef"], settings["ent_coef"])[0]
        return jax.vjp(loss, params)[1]

    activations = nbytes(jax.eval_shape(residuals, seed.train_state.params, hidden, minibatch))
    return {"rollout_states": nbytes((begun["start"], collected["final"])), "rollout_buffer": buffer,
            "ppo_step": nbytes(collected["batch"]) + activations + nbytes(seed.train_state.params)}


def _score_collection(trainer, seed) -> int:
    """One seed's SFL refresh (`Trainer._refresh_one`): 0 for a curriculum without one."""
    if trainer.curriculum.refresh_every is None:
        return 0
    settings = trainer.config["sfl"]
    key, params = jax.random.PRNGKey(0), seed.train_state.params
    batch = min(settings["score_batch"], settings["num_levels"])
    candidates = jax.eval_shape(lambda key: trainer.curriculum.sample_levels(key, settings["num_levels"]), key)
    chunk = _shapes(candidates, batch)

    def chunk_stats(params, levels):  # what `evaluate` keeps of each level (the shapes do not depend on the steps)
        if trainer.curriculum.regret:
            return trainer.rollout_stats(params, key, levels, 1, settings["max_episodes"])
        return trainer.outcomes(params, key, levels, 1, settings["max_episodes"])[:2]

    stats = jax.eval_shape(chunk_stats, params, chunk)
    total = nbytes(candidates) + nbytes(stats) * (settings["num_levels"] // batch)
    total += _episodes_state(trainer.env, trainer.env_params, trainer.initial_hidden, trainer.num_agents, chunk)
    if trainer.curriculum.regret:
        def per_step(p, levels):
            start = rollout.begin(trainer.env, trainer.env_params, key, levels, trainer.initial_hidden, trainer.num_agents)
            return rollout.collect(trainer.env, trainer.env_params, trainer.policy, p, key, start,
                                   settings["rollout_steps"], keep=rollout.outcomes_only)[1]

        trajectory = jax.eval_shape(per_step, params, chunk)
        # ... and what GAE and the statistics make of it, each [T, B, A]: the advantages, the return
        # targets, the float mask and the count of completed episodes (`Trainer.rollout_stats`)
        total += nbytes(trajectory) + 4 * nbytes(trajectory.values)
    return total


def _evaluation(trainer) -> int:
    """One seed's largest evaluation: the test set's or the probe's episodes, all at once."""
    config, largest = trainer.config, 0
    test = trainer.test_set
    if test is not None and config["eval"]["every"]:
        envs = len(test.names) * (1 if test.env.meta_rl else config["eval"]["episodes"])
        hidden = lambda batch: trainer.initial_hidden(batch, test.num_agents)
        largest = _episodes_state(test.env, test.env_params, hidden, test.num_agents, _shapes(test.levels, envs))
    probe = config.get("probe", {})
    if probe.get("every"):
        levels = jax.eval_shape(lambda key: trainer.curriculum.sample_levels(key, 1), jax.random.PRNGKey(0))
        envs = probe["levels"] * (1 if trainer.env.meta_rl else probe["episodes"])
        largest = max(largest, _episodes_state(trainer.env, trainer.env_params, trainer.initial_hidden,
                                               trainer.num_agents, _shapes(levels, envs)))
    return largest


def estimate(config: dict) -> dict:
    """Estimated device memory in bytes of training `config` -> {part: bytes}: the training state's parts
    (parameters, optimizer_state, level_buffers) and their sum (training_state, with the keys and step
    counts); the update's parts (rollout_states, rollout_buffer, ppo_step) and their sum (update);
    score_collection; evaluation; and total = 2 × training_state + the largest of update,
    score_collection and evaluation."""
    trainer = train.trainer_for(config)
    seed = jax.eval_shape(trainer._init_one, jax.random.PRNGKey(0))
    seeds = config["seeds"]
    parts = {"parameters": nbytes(seed.train_state.params), "optimizer_state": nbytes(seed.train_state.opt_state),
             "level_buffers": nbytes(seed.curriculum)}
    parts = {name: value * seeds for name, value in parts.items()}
    parts["training_state"] = nbytes(seed) * seeds
    update = {name: value * seeds for name, value in _update(trainer, seed).items()}
    parts.update(update, update=sum(update.values()))
    parts["score_collection"] = _score_collection(trainer, seed) * seeds
    parts["evaluation"] = _evaluation(trainer) * seeds
    parts["total"] = 2 * parts["training_state"] + max(parts["update"], parts["score_collection"], parts["evaluation"])
    return parts
