"""Level scores: learnability p(1-p) and the variants the paper studies, from success rates (paper §4.1–4.3),
and the regret approximations MaxMC, PVL and L1 value loss from a rollout (paper §2.2 and JaxUED).

Every learnability-family score is 0 at p = 0 and p = 1 (`perfect_regret`, 1 − p, is the Perfect Regret
oracle's score, not one of them); a level with no completed episode has no success rate and scores 0;
multi-agent levels sum the per-agent scores. Regret scores average over agents and are -inf on a level
without a completed episode.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from sfl_cli import rollout
from sfl_cli.errors import SflError


def learnability(p):
    return p * (1 - p)


def peak(p, p_star):
    """Piecewise quadratic with maximum 0.25 at p_star."""
    below = 0.25 * (1 - ((p - p_star) / p_star) ** 2)
    above = 0.25 * (1 - ((p - p_star) / (1 - p_star)) ** 2)
    return jnp.where(p <= p_star, below, above)


def _interior(p, value):
    return jnp.where((p > 0) & (p < 1), value, 0.0)


SCORES = {
    "learnability": learnability,
    "uniform": lambda p: _interior(p, jnp.ones_like(p)),
    "linear0": lambda p: _interior(p, 1 - p),
    "linear1": lambda p: _interior(p, p),
    "perfect_regret": lambda p: 1 - p,
}


def get(name: str):
    """The score function `name`: learnability, peak:P (0 < P < 1), uniform, linear0, linear1, perfect_regret."""
    if name.startswith("peak:"):
        try:
            p_star = float(name.split(":", 1)[1])
        except ValueError:
            p_star = -1.0
        if not 0 < p_star < 1:
            raise SflError(f"score {name!r}: peak:P needs 0 < P < 1, e.g. peak:0.3")
        return lambda p: peak(p, p_star)
    if name not in SCORES:
        raise SflError(f"unknown score {name!r}; choose one of: {', '.join(SCORES)}, peak:P")
    return SCORES[name]


def level_scores(score_fn, successes, completed):
    """successes [N, A] and completed [N] episode counts -> (scores [N], success_rate [N, A]).

    The rate is 0 (score 0) on levels without a completed episode."""
    completed = completed[:, None]
    rate = rollout.success_rate(successes, completed)
    per_agent = jnp.where(completed > 0, score_fn(rate), 0.0)
    return jnp.sum(per_agent, axis=-1), rate


# --- regret approximations (paper §2.2 and JaxUED), from one rollout's values, advantages, rewards and dones ----------

@struct.dataclass
class EpisodeStats:
    """Per env (and agent) over the *completed* episodes of a rollout: the mean of each episode's
    time-average (over the agent's active steps). A trailing episode still running is not counted.
    The counts alone (the rest None) are all a success-rate score needs."""

    completed: jax.Array  # [B] completed episodes
    successes: jax.Array  # [B, A] completed episodes in which the agent reached its goal
    positive_advantage: jax.Array = None  # [B, A] mean over episodes of mean_t max(A_t, 0)
    absolute_advantage: jax.Array = None  # [B, A] ... of mean_t |A_t|
    value: jax.Array = None  # [B, A] ... of mean_t V(o_t)
    mean_return: jax.Array = None  # [B, A] mean episodic return
    max_return: jax.Array = None  # [B, A] highest episodic return (-inf without a completed episode)


def episode_stats(values, advantages, rewards, dones, masks, success, max_episodes=None) -> EpisodeStats:
    """values, advantages, rewards, masks, success: time-major [T, B, A]; dones [T, B] (the episode
    ended at this step; success is read there). Only the first `max_episodes` completed episodes of each env
    count (None: all)."""
    tally, _, _ = rollout.tally_episodes(rewards, dones, success, max_episodes,
                                         (jnp.maximum(advantages, 0), jnp.abs(advantages), values),
                                         masks.astype(jnp.float32))
    positive, absolute, value = tally.step_means
    per_episode = lambda total: total / jnp.maximum(tally.completed, 1)[:, None]
    return EpisodeStats(completed=tally.completed, successes=tally.successes, positive_advantage=per_episode(positive),
                        absolute_advantage=per_episode(absolute), value=per_episode(value),
                        mean_return=per_episode(tally.total_return), max_return=tally.max_return)


def _scored(stats: EpisodeStats, per_agent):
    """Mean over agents; -inf on envs without a completed episode (they never displace a level)."""
    return jnp.where(stats.completed > 0, per_agent.mean(axis=-1), -jnp.inf)


def pvl(stats: EpisodeStats):
    """Positive value loss: mean over completed episodes of mean_t max(A_t, 0)."""
    return _scored(stats, stats.positive_advantage)


def l1_value_loss(stats: EpisodeStats):
    return _scored(stats, stats.absolute_advantage)


def max_mc(stats: EpisodeStats, max_return):
    """MaxMC: mean over completed episodes of mean_t (R_max − V(o_t)); `max_return` [B, A] is the highest
    return ever seen on the level (the caller keeps it, e.g. max(stored, stats.max_return))."""
    return _scored(stats, max_return - stats.value)


def learnability_from_stats(stats: EpisodeStats, score_fn=learnability):
    """The learnability family from the same rollout (summed over agents, 0 without an episode, paper §4.1–4.3)."""
    return level_scores(score_fn, stats.successes, stats.completed)[0]


REGRET_SCORES = ("maxmc", "pvl", "l1")


def from_stats(name: str, stats: EpisodeStats, max_return):
    """Score `name` (a regret score or any name `get` knows) of each env of a rollout, -inf on envs without
    a completed episode (for buffer insertion, paper §2.2 and JaxUED). `max_return` [B, A] is used by MaxMC only."""
    if name == "maxmc":
        return max_mc(stats, max_return)
    if name == "pvl":
        return pvl(stats)
    if name == "l1":
        return l1_value_loss(stats)
    return jnp.where(stats.completed > 0, learnability_from_stats(stats, get(name)), -jnp.inf)


def validate_name(name: str) -> None:
    """Raise SflError unless `name` is a regret score or a success-rate score."""
    if name in REGRET_SCORES:
        return
    if name not in SCORES and not name.startswith("peak:"):
        raise SflError(f"unknown score {name!r}; choose one of: {', '.join(REGRET_SCORES)}, {', '.join(SCORES)}, "
                       "peak:P")
    get(name)
