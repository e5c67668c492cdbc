"""Recurrent PPO (paper Appendix C): GAE, the clipped loss, and the epoch × minibatch update.

Everything is time-major, `[T, B, ...]`, with B the actors (for multi-agent envs, envs × agents
flattened into one axis). A minibatch is a set of whole actor sequences, so the network is re-run
over each sequence from the hidden state it had at the start of the rollout.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

ADV_EPS = 1e-8  # added to the advantage std before dividing


@struct.dataclass
class Transition:
    obs: Any  # what the network consumed at this step (a pytree for Minigrid), [T, B, ...]
    action: jax.Array  # [T, B] or [T, B, action_dim]
    log_prob: jax.Array  # [T, B], under the policy that acted
    value: jax.Array  # [T, B], that policy's value estimate
    reward: jax.Array  # [T, B]
    done: jax.Array  # bool [T, B]: the actor's episode ended at this step (no bootstrap past it)
    reset: jax.Array  # bool [T, B]: `obs` was the first of an episode (the network zeroed its state)
    mask: jax.Array  # [T, B], 1 where the step counts (0 for a robot that already finished)


def gae(rewards, values, dones, last_value, gamma, lam):
    """Generalised advantage estimates, time-major [T, B]. `last_value` [B] is V of the observation after
    the last step; a step with `done` does not bootstrap from the next value. -> (advantages, targets)."""

    def step(carry, x):
        advantage, next_value = carry
        reward, value, done = x
        live = 1.0 - done.astype(jnp.float32)
        delta = reward + gamma * next_value * live - value
        advantage = delta + gamma * lam * live * advantage
        return (advantage, value), advantage

    _, advantages = jax.lax.scan(step, (jnp.zeros_like(last_value), last_value), (rewards, values, dones), reverse=True)
    return advantages, advantages + values


def lr_schedule(lr: float, steps_per_update: int, plans):
    """The linear anneal to 0, as a function of the optimizer step count. `plans` [(from_update, total_updates)]:
    the run's first plan (0, U) and each change of its length at a resume (`--resume --updates N`): from
    that update on, lr falls linearly from its value there to 0 at the new total, so the finished part is
    unchanged. One plan is optax's linear schedule."""
    (_, total), *changes = plans
    if not changes:
        return optax.linear_schedule(lr, 0.0, total * steps_per_update)
    knots, values = [0.0, float(total * steps_per_update)], [lr, 0.0]
    for start, total in changes:
        at = float(start * steps_per_update)
        value = float(np.interp(at, knots, values))
        kept = [i for i, knot in enumerate(knots) if knot < at]
        knots = [knots[i] for i in kept] + [at, float(total * steps_per_update)]
        values = [values[i] for i in kept] + [value, 0.0]
    knots, values = jnp.asarray(knots), jnp.asarray(values)
    return lambda count: jnp.interp(count, knots, values)


def make_optimizer(lr, adam_eps, max_grad_norm, anneal_lr, total_updates, epochs, minibatches, plans=None):
    """Adam after global-norm clipping; with `anneal_lr`, lr falls linearly to 0 over every optimizer step
    of the run (total_updates × epochs × minibatches; `plans`: see `lr_schedule`)."""
    if anneal_lr:
        lr = lr_schedule(lr, epochs * minibatches, plans or [(0, total_updates)])
    return optax.chain(optax.clip_by_global_norm(max_grad_norm), optax.adam(lr, eps=adam_eps))


def keep_schedule_count(restored, stepped):
    """The optimizer state `restored` with the learning-rate schedule's step count of `stepped`
    (`ppo.anneal_on=gradient_steps`: a withheld update still advances the anneal)."""
    if isinstance(restored, optax.ScaleByScheduleState):
        return stepped
    if type(restored) is tuple:  # optax.chain's state; named tuples are states of their own
        return tuple(keep_schedule_count(a, b) for a, b in zip(restored, stepped))
    return restored


def _masked_mean(x, mask, count):
    return jnp.sum(jnp.where(mask, x, 0.0)) / count


def loss_fn(params, apply_fn, hidden0, batch: Transition, advantages, targets, clip_eps, vf_coef, ent_coef):
    """PPO's loss on one minibatch of sequences. `apply_fn(params, hidden, obs, resets) -> (hidden, pi, value)`.
    Advantages are normalised over this minibatch's counted steps; every mean is over counted steps.
    -> (total, metrics)."""
    _, pi, values = apply_fn(params, hidden0, batch.obs, batch.reset)
    mask = batch.mask.astype(bool)
    count = jnp.maximum(jnp.sum(mask), 1)

    def mean(x):
        return _masked_mean(x, mask, count)

    adv_mean = mean(advantages)
    adv_std = jnp.sqrt(mean((advantages - adv_mean) ** 2))
    advantages = (advantages - adv_mean) / (adv_std + ADV_EPS)

    log_ratio = pi.log_prob(batch.action) - batch.log_prob
    ratio = jnp.exp(log_ratio)
    surrogate = jnp.minimum(ratio * advantages, jnp.clip(ratio, 1 - clip_eps, 1 + clip_eps) * advantages)
    policy_loss = -mean(surrogate)

    values_clipped = batch.value + jnp.clip(values - batch.value, -clip_eps, clip_eps)
    value_loss = 0.5 * mean(jnp.maximum((values - targets) ** 2, (values_clipped - targets) ** 2))

    entropy = mean(pi.entropy())
    total = policy_loss + vf_coef * value_loss - ent_coef * entropy
    metrics = {
        "loss": total,
        "policy_loss": policy_loss,
        "value_loss": value_loss,
        "entropy": entropy,
        "approx_kl": mean((ratio - 1) - log_ratio),
        "clip_fraction": mean((jnp.abs(ratio - 1) > clip_eps).astype(jnp.float32)),
    }
    return total, metrics


def update(rng, train_state, hidden0, transitions: Transition, advantages, targets, epochs, minibatches,
           clip_eps, vf_coef, ent_coef):
    """`epochs` passes over the rollout, each split into `minibatches` random sets of whole actor sequences
    (the actor axis B is permuted each epoch). `hidden0` [B, ...] is the state before the rollout's first
    step. `epochs` and `minibatches` must be static under jit. -> (train_state, metrics averaged over all
    minibatches, plus `grad_norm`)."""
    num_actors = transitions.reward.shape[1]
    if num_actors % minibatches:
        raise ValueError(f"{num_actors} actors do not split into {minibatches} minibatches")

    def minibatch_step(train_state, minibatch):
        hidden, batch, adv, tgt = minibatch
        grads, metrics = jax.grad(loss_fn, has_aux=True)(
            train_state.params, train_state.apply_fn, hidden, batch, adv, tgt, clip_eps, vf_coef, ent_coef
        )
        metrics["grad_norm"] = optax.tree.norm(grads)
        return train_state.apply_gradients(grads=grads), metrics

    def epoch_step(carry, _):
        rng, train_state = carry
        rng, key = jax.random.split(rng)
        order = jax.random.permutation(key, num_actors)

        def split_actors(x, axis):
            x = jnp.take(x, order, axis=axis)
            x = x.reshape(*x.shape[:axis], minibatches, -1, *x.shape[axis + 1:])
            return jnp.moveaxis(x, axis, 0)

        hidden = jax.tree.map(lambda x: split_actors(x, 0), hidden0)
        sequences = jax.tree.map(lambda x: split_actors(x, 1), (transitions, advantages, targets))
        train_state, metrics = jax.lax.scan(minibatch_step, train_state, (hidden, *sequences))
        return (rng, train_state), metrics

    (_, train_state), metrics = jax.lax.scan(epoch_step, (rng, train_state), None, length=epochs)
    return train_state, jax.tree.map(jnp.mean, metrics)
