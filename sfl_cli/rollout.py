"""The one place where episodes restart: auto-replay (the same level again) and auto-reset (a new
random level), over a batch of environments.

Every consumer (training, SFL's learnable-level collection, CVaR evaluation, score analysis,
benchmarks) steps its batch through `step`. Restarts are computed only for the environments whose
episode just ended, a chunk at a time (1/32 of the batch, at most `RESTART_CHUNK`) inside one
`while_loop`: a step on which nothing ends samples and resets nothing. (Sampling a level for every environment at every step, then selecting,
is what made the reference's auto-reset 30x slower than its auto-replay.) This stays efficient under
`vmap` across seeds: the loop runs as many chunks as the busiest seed needs.

Meta-RL envs (`env.meta_rl`, XLand): a rollout on a level is one trial. Its episodes restart on the same
level as usual, but the policy's recurrent state is zeroed only at the trial's start (`begin`), and the
policy also sees the previous step's action and reward (`TrialObs`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

REPLAY, RESET = "replay", "reset"
RESTART_CHUNK = 64


@struct.dataclass
class EnvCarry:
    state: object  # the env's State, batched
    level: object  # the level each environment's current episode is played on, batched


def _batch_size(tree) -> int:
    return jax.tree.leaves(tree)[0].shape[0]


def start(env, params, key, levels):
    """Reset a batch of environments to `levels` (leading batch axis) -> (obs, carry)."""
    keys = jax.random.split(key, _batch_size(levels))
    obs, state = jax.vmap(env.reset_to_level, (0, 0, None))(keys, levels, params)
    return obs, EnvCarry(state=state, level=levels)


def step(env, params, key, carry: EnvCarry, actions, restart: str = REPLAY):
    """Step every environment; those whose episode ends restart on the same level (`replay`) or a
    freshly sampled one (`reset`), and the returned obs/carry are then those of the new episode's
    start. reward, done and info describe the step just taken."""
    if restart not in (REPLAY, RESET):
        raise ValueError(f"restart must be {REPLAY!r} or {RESET!r}, got {restart!r}")
    batch = _batch_size(carry.level)
    key_step, key_restart = jax.random.split(key)
    step_keys = jax.random.split(key_step, batch)
    obs, state, reward, done, info = jax.vmap(env.step, (0, 0, 0, None))(step_keys, carry.state, actions, params)
    obs, carry = _restart_done(env, params, key_restart, done, obs, EnvCarry(state=state, level=carry.level), restart)
    return obs, carry, reward, done, info


def _restart_done(env, params, key, done, obs, carry: EnvCarry, restart: str, reset_keys=None):
    """`reset_keys` [B] (replay only): environment b restarts with reset_keys[b], so its new episode does
    not depend on which other environments ended with it (evaluation); otherwise the restarts are keyed
    by their order among this step's restarts."""
    if reset_keys is not None and restart != REPLAY:
        raise ValueError("per-environment reset keys apply to replay restarts only")
    batch = done.shape[0]
    chunk = min(RESTART_CHUNK, max(1, batch // 32))
    padded = -(-batch // chunk) * chunk
    # Indices of the finished environments first; the padding (index `batch`) is dropped on scatter.
    finished = jnp.nonzero(done, size=padded, fill_value=batch)[0]
    count = jnp.sum(done, dtype=jnp.int32)

    def restart_chunk(loop):
        index, obs, carry = loop
        slots = jax.lax.dynamic_slice(finished, (index * chunk,), (chunk,))
        rows = jnp.minimum(slots, batch - 1)
        if reset_keys is None:
            ordinals = index * chunk + jnp.arange(chunk)
            keys = jax.vmap(lambda ordinal: jax.random.split(jax.random.fold_in(key, ordinal)))(ordinals)
            sample_keys, episode_keys = keys[:, 0], keys[:, 1]
        else:
            episode_keys = reset_keys[rows]
        if restart == REPLAY:
            levels = jax.tree.map(lambda x: x[rows], carry.level)
        else:
            levels = jax.vmap(env.sample_level, (0, None))(sample_keys, params)
        new_obs, new_state = jax.vmap(env.reset_to_level, (0, 0, None))(episode_keys, levels, params)
        put = lambda full, part: jax.tree.map(lambda a, b: a.at[slots].set(b, mode="drop"), full, part)
        return index + 1, put(obs, new_obs), EnvCarry(state=put(carry.state, new_state), level=put(carry.level, levels))

    _, obs, carry = jax.lax.while_loop(lambda loop: loop[0] * chunk < count, restart_chunk, (jnp.int32(0), obs, carry))
    return obs, carry


# --- episode bookkeeping ---------------------------------------------------------------------------
# Every count of episodes, returns and successes (training metrics, level scores, evaluation) is this tally,
# fed one step at a time (`tally_step`, inside a rollout's own loop) or over a stored trajectory
# (`tally_episodes`).


@struct.dataclass
class EpisodeTally:
    """Running totals over the episodes a batch of environments completes ([B] leading, or none under `vmap`).
    A reward may carry trailing axes (per agent [B, A], or none for a team reward); totals take its shape."""

    running: jax.Array  # return of the episode in progress
    completed: jax.Array  # int32 [B]: counted episodes (completed, within the cap)
    successes: jax.Array  # int32 [B, A]: counted episodes in which the agent reached its goal
    total_return: jax.Array  # summed return of the counted episodes
    max_return: jax.Array  # highest return of a counted episode (-inf before one)
    step_sums: tuple = ()  # weighted sums over the episode in progress of each per-step quantity
    step_weights: jax.Array = None  # ... and of the weights (the agent's active steps)
    step_means: tuple = ()  # summed over counted episodes: each quantity's weighted mean over the episode


def tally_start(reward_shape, success_shape, quantity_shapes=()) -> EpisodeTally:
    """An empty tally for one step's reward shape ([B] or [B, A]), success [B, A] and per-step quantities."""
    zeros = lambda shape: jnp.zeros(shape, jnp.float32)
    return EpisodeTally(running=zeros(reward_shape), completed=jnp.zeros(success_shape[:-1], jnp.int32),
                        successes=jnp.zeros(success_shape, jnp.int32), total_return=zeros(reward_shape),
                        max_return=jnp.full(reward_shape, -jnp.inf),
                        step_sums=tuple(zeros(shape) for shape in quantity_shapes),
                        step_weights=zeros(quantity_shapes[0]) if quantity_shapes else None,
                        step_means=tuple(zeros(shape) for shape in quantity_shapes))


def tally_step(tally: EpisodeTally, reward, done, success, max_episodes=None, step_quantities=(), weights=None):
    """Add one step: `reward`, `done` (the episode ended at this step; `success` [B, A] is read there), and
    optional per-step quantities averaged over each episode's steps weighted by `weights` (e.g. value and
    advantage over the agent's active steps). An ended episode is counted while fewer than `max_episodes`
    are (None: every one); every ended episode restarts the running sums. -> (tally, counted [B]: this step
    ended a counted episode, episode_return: its return, 0 where none was counted)."""
    counted = done if max_episodes is None else done & (tally.completed < max_episodes)
    trailing = lambda mask, x: mask.reshape(mask.shape + (1,) * (jnp.ndim(x) - mask.ndim))
    ended = lambda x: trailing(counted, x)
    restart = lambda x: jnp.where(trailing(done, x), 0.0, x)
    running = tally.running + reward
    episode_return = jnp.where(ended(running), running, 0.0)
    step_sums, step_weights, step_means = tally.step_sums, tally.step_weights, tally.step_means
    if step_quantities:
        step_sums = tuple(total + weights * quantity for total, quantity in zip(step_sums, step_quantities))
        step_weights = step_weights + weights
        step_means = tuple(total + jnp.where(ended(sums), sums / jnp.maximum(step_weights, 1), 0.0)
                           for total, sums in zip(step_means, step_sums))
        step_sums, step_weights = tuple(restart(sums) for sums in step_sums), restart(step_weights)
    tally = EpisodeTally(
        running=restart(running), completed=tally.completed + counted,
        successes=tally.successes + (ended(success) & success), total_return=tally.total_return + episode_return,
        max_return=jnp.where(ended(running), jnp.maximum(tally.max_return, running), tally.max_return),
        step_sums=step_sums, step_weights=step_weights, step_means=step_means)
    return tally, counted, episode_return


def tally_episodes(rewards, dones, success, max_episodes=None, step_quantities=(), weights=None):
    """`tally_step` over a time-major trajectory (rewards [T, B, ...], dones [T, B], success [T, B, A],
    step quantities and weights [T, B, A]) -> (EpisodeTally, counted [T, B], episode_returns [T, B, ...])."""

    def one_step(tally, step):
        reward, done, won, step_weights, quantities = step
        tally, counted, episode_return = tally_step(tally, reward, done, won, max_episodes, quantities, step_weights)
        return tally, (counted, episode_return)

    start = tally_start(rewards.shape[1:], success.shape[1:], [quantity.shape[1:] for quantity in step_quantities])
    tally, (counted, episode_returns) = jax.lax.scan(one_step, start,
                                                     (rewards, dones, success, weights, tuple(step_quantities)))
    return tally, counted, episode_returns


def success_rate(successes, episodes, empty=0.0):
    """successes / episodes, `empty` where there is no episode. Numpy counts give float64 (a rate k/n is then
    the correctly rounded k/n, so it falls in the bin whose edge it is); jax counts give float32."""
    xp = jnp if isinstance(successes, jax.Array) or isinstance(episodes, jax.Array) else np
    return xp.where(episodes > 0, successes / xp.maximum(episodes, 1), empty)


# --- rolling out a policy ------------------------------------------------------------------------
# A policy is `policy(net_params, hidden, obs, resets, key) -> (hidden, actions, log_probs, values)`
# over what it sees, batched (the env's obs [B, ...], a `TrialObs` for meta-RL envs), and `resets` [B]
# (zero the recurrent state first: obs starts an episode, or a trial for meta-RL envs); actions are
# env-shaped, log_probs and values [B, A] (A = agents per env, 1 for single-agent envs).


@struct.dataclass
class TrialObs:
    """What a meta-RL policy sees: the env's observation and the previous step's action and reward in
    the trial: zeros at the trial's start; after an episode ends inside the trial, the new episode's
    first observation comes with the ended episode's last action and reward (so the agent sees that it
    reached the goal)."""

    obs: object  # the env's observation, batched
    prev_action: jax.Array  # int32 [B]
    prev_reward: jax.Array  # float32 [B]


def policy_obs(env, obs):
    """What the policy sees at the start of an episode (a trial for meta-RL envs) given the env's batched
    `obs`: `obs` itself, or a TrialObs with no previous action and reward."""
    if not env.meta_rl:
        return obs
    batch = _batch_size(obs)
    return TrialObs(obs=obs, prev_action=jnp.zeros(batch, jnp.int32), prev_reward=jnp.zeros(batch, jnp.float32))


@struct.dataclass
class RolloutState:
    obs: object  # what the policy sees next, batched (`policy_obs`)
    carry: EnvCarry
    hidden: object  # the policy's recurrent state
    resets: jax.Array  # bool [B]: zero the recurrent state before obs (an episode's first; meta-RL: a trial's)
    finished: jax.Array  # bool [B, A]: the agent already arrived or crashed in this episode


@struct.dataclass
class Trajectory:
    """Time-major [T, B, ...]; per-agent fields [T, B, A]."""

    obs: object  # what the policy saw (a TrialObs for meta-RL envs)
    actions: jax.Array
    log_probs: jax.Array
    values: jax.Array
    rewards: jax.Array
    dones: jax.Array  # [T, B]: the episode ended at this step
    resets: jax.Array  # [T, B]: the policy zeroed its recurrent state before obs
    masks: jax.Array  # [T, B, A]: the agent was still acting (finished robots in multi-agent do not count)
    success: jax.Array  # [T, B, A]: reached the goal (read it where dones)


def begin(env, params, key, levels, initial_hidden, num_agents: int) -> RolloutState:
    """Fresh episodes (trials, for meta-RL envs) on `levels` with a zeroed recurrent state."""
    obs, carry = start(env, params, key, levels)
    batch = _batch_size(levels)
    return RolloutState(obs=policy_obs(env, obs), carry=carry, hidden=initial_hidden(batch),
                        resets=jnp.ones(batch, bool), finished=jnp.zeros((batch, num_agents), bool))


def _agent_outcomes(info, batch: int):
    success = info["success"].reshape(batch, -1)
    finished = success | info["collision"].reshape(batch, -1) if "collision" in info else success
    return success, finished


def advance(env, params, policy, net_params, key, rollout: RolloutState, restart: str = REPLAY):
    """One step of `policy` on every env -> (next RolloutState, the step's Trajectory record)."""
    batch = rollout.resets.shape[0]
    key_policy, key_env = jax.random.split(key)
    hidden, actions, log_probs, values = policy(net_params, rollout.hidden, rollout.obs, rollout.resets, key_policy)
    obs, carry, reward, done, info = step(env, params, key_env, rollout.carry, actions, restart)
    success, finished = _agent_outcomes(info, batch)
    record = Trajectory(obs=rollout.obs, actions=actions, log_probs=log_probs, values=values,
                        rewards=reward.reshape(batch, -1), dones=done, resets=rollout.resets,
                        masks=~rollout.finished, success=success)
    resets = done
    if env.meta_rl:  # the trial goes on: the recurrent state is kept, and the step just taken is seen
        obs, resets = TrialObs(obs=obs, prev_action=actions, prev_reward=reward), jnp.zeros_like(done)
    rollout = RolloutState(obs=obs, carry=carry, hidden=hidden, resets=resets, finished=finished & ~done[:, None])
    return rollout, record


def collect(env, params, policy, net_params, key, rollout: RolloutState, num_steps: int, restart: str = REPLAY,
            keep=lambda record: record):
    """`num_steps` steps of `policy` -> (final RolloutState, Trajectory of what `keep` keeps of each step's
    record: e.g. `outcomes_only`, to roll long without storing observations)."""

    def one_step(rollout, key):
        rollout, record = advance(env, params, policy, net_params, key, rollout, restart)
        return rollout, keep(record)

    return jax.lax.scan(one_step, rollout, jax.random.split(key, num_steps))


def outcomes_only(record: Trajectory) -> Trajectory:
    """What scoring a rollout reads (values, rewards, dones, masks, success): no observations or actions."""
    return record.replace(obs=None, actions=None, log_probs=None, resets=None)


def episode_outcomes(env, params, policy, net_params, key, levels, initial_hidden, num_agents: int,
                     num_steps: int, max_episodes: int):
    """Roll `policy` for `num_steps` on each level with auto-replay and count completed episodes
    (at most `max_episodes` per level; an episode still running at the end does not count) and
    successes per agent -> (successes [N, A], completed [N], returns [N]: mean episodic team return).
    Only the counts are kept, not the trajectory."""
    key_begin, key_run = jax.random.split(key)
    rollout = begin(env, params, key_begin, levels, initial_hidden, num_agents)
    batch = rollout.resets.shape[0]
    start = tally_start((batch,), (batch, num_agents))

    def one_step(loop, key):
        rollout, tally = loop
        rollout, record = advance(env, params, policy, net_params, key, rollout, REPLAY)
        tally, _, _ = tally_step(tally, record.rewards.mean(axis=-1), record.dones, record.success, max_episodes)
        return (rollout, tally), None

    (_, tally), _ = jax.lax.scan(one_step, (rollout, start), jax.random.split(key_run, num_steps))
    return tally.successes, tally.completed, tally.total_return / jnp.maximum(tally.completed, 1)


# --- evaluation: one episode per environment, run to completion ------------------------------------
def complete_episodes(env, params, policy, net_params, keys, levels, initial_hidden, num_agents: int, max_steps: int,
                      per_agent: bool = False):
    """One episode on each of a batch of levels, without restarts: every env steps until all of them
    have ended (or `max_steps`, the env's time limit), so nothing is rolled out past the last finish.

    `keys` [B] are the episodes' own keys: each env draws its reset, its actions and its dynamics from
    its key alone (the policy is applied per env under `vmap`), so an episode's outcome depends on its
    key and level only, not on the batch it ran in. -> (arrived [B]: agents that reached their goal
    (`per_agent`: bool [B, A], which active agents did), active [B]: the level's active agents, team return
    [B]: summed over active agents / active agents, steps: the steps the batch ran)."""

    def start_one(key, level):
        key_reset, key_steps = jax.random.split(key)
        obs, state = env.reset_to_level(key_reset, level, params)
        return key_steps, obs, state

    def step_one(t, key, level, state, obs, hidden, tally):
        key_policy, key_env = jax.random.split(jax.random.fold_in(key, t))
        batch_of_one = lambda tree: jax.tree.map(lambda x: x[None], tree)
        hidden, action, _, _ = policy(net_params, hidden, batch_of_one(obs), jnp.full((1,), t == 0), key_policy)
        obs, state, reward, done, info = env.step(key_env, state, jax.tree.map(lambda x: x[0], action), params)
        agents = jnp.arange(num_agents) < env.active_agents(level)
        team_reward = jnp.sum(jnp.where(agents, reward.reshape(-1), 0.0)) / jnp.sum(agents)
        tally, _, _ = tally_step(tally, team_reward, done, info["success"].reshape(-1) & agents, max_episodes=1)
        return state, obs, hidden, tally

    keys, obs, state = jax.vmap(start_one)(keys, levels)
    batch = keys.shape[0]
    hidden = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), initial_hidden(1))
    step_all = jax.vmap(step_one, in_axes=(None, 0, 0, 0, 0, 0, 0))

    def body(loop):
        t, state, obs, hidden, tally = loop
        return (t + 1, *step_all(t, keys, levels, state, obs, hidden, tally))

    running = lambda loop: (loop[0] < max_steps) & ~jnp.all(loop[4].completed > 0)
    steps, _, _, _, tally = jax.lax.while_loop(running, body, (jnp.int32(0), state, obs, hidden,
                                                               tally_start((batch,), (batch, num_agents))))
    arrived = tally.successes > 0
    total = jnp.where(tally.completed > 0, tally.total_return, tally.running)  # an episode cut at max_steps: so far
    active = jax.vmap(lambda level: jnp.sum(jnp.arange(num_agents) < env.active_agents(level)))(levels)
    return (arrived if per_agent else jnp.sum(arrived, axis=-1, dtype=jnp.int32)), active, total, steps


def complete_trials(env, params, policy, net_params, keys, levels, initial_hidden, episodes: int, max_steps: int):
    """One trial of `episodes` consecutive episodes on each of a batch of levels (meta-RL envs): the
    recurrent state is zeroed at the trial's start only, the policy sees the previous action and reward
    (`TrialObs`), and an ended episode restarts on the same level; every env steps until all of them have
    ended their trial's episodes (at most `episodes` × `max_steps` steps).

    As in `complete_episodes`, each env draws its resets (episode e of the trial: fold_in(reset key, e)),
    actions and dynamics from its own key [B], so a trial's outcome depends on its key and level only.
    -> (success [B, E]: episode e reached the goal, return [B, E] of each episode, steps: the steps the
    batch ran)."""
    batch = keys.shape[0]
    reset_base, step_base = jnp.moveaxis(jax.vmap(jax.random.split)(keys), 1, 0)
    episode_keys = lambda episode: jax.vmap(jax.random.fold_in)(reset_base, episode)
    # Every episode, the first included, starts in the loop's restart (one reset in the compiled program).
    shapes = jax.eval_shape(jax.vmap(env.reset_to_level, (0, 0, None)), reset_base, levels, params)
    obs, state = jax.tree.map(lambda shape: jnp.zeros(shape.shape, shape.dtype), shapes)
    hidden = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), initial_hidden(1))

    def step_one(t, key, state, obs, hidden):
        key_policy, key_env = jax.random.split(jax.random.fold_in(key, t))
        batch_of_one = lambda tree: jax.tree.map(lambda x: x[None], tree)
        hidden, action, _, _ = policy(net_params, hidden, batch_of_one(obs), jnp.full((1,), t == 0), key_policy)
        obs, state, reward, done, info = env.step(key_env, state, action[0], params)
        return state, obs, hidden, action[0], reward, done, info["success"]

    step_all = jax.vmap(step_one, in_axes=(None, 0, 0, 0, 0))

    def body(loop):
        t, carry, seen, hidden, starting, tally, success, returns = loop
        env_obs, carry = _restart_done(env, params, None, starting, seen.obs, carry, REPLAY,
                                       episode_keys(tally.completed))
        state, env_obs, hidden, action, reward, done, won = step_all(t, step_base, carry.state,
                                                                     seen.replace(obs=env_obs), hidden)
        slot = jnp.arange(episodes) == tally.completed[:, None]  # the episode of the trial being played
        tally, ended, episode_return = tally_step(tally, reward, done, won[:, None], episodes)
        slot = ended[:, None] & slot
        success, returns = success | (slot & won[:, None]), jnp.where(slot, episode_return[:, None], returns)
        seen = TrialObs(obs=env_obs, prev_action=action, prev_reward=reward)
        return (t + 1, carry.replace(state=state), seen, hidden, ended & (tally.completed < episodes), tally, success,
                returns)

    loop = (jnp.int32(0), EnvCarry(state=state, level=levels), policy_obs(env, obs), hidden, jnp.ones(batch, bool),
            tally_start((batch,), (batch, 1)), jnp.zeros((batch, episodes), bool),
            jnp.zeros((batch, episodes), jnp.float32))
    steps, _, _, _, _, _, success, returns = jax.lax.while_loop(
        lambda loop: (loop[0] < episodes * max_steps) & jnp.any(loop[5].completed < episodes), body, loop)
    return success, returns, steps


@struct.dataclass
class LevelOutcomes:
    """E episodes of a policy on each of N levels (`level_outcomes`)."""

    arrived: jax.Array  # bool [N, E, A]: agent a reached its goal in episode e (meta-RL: episode e of the trial, A = 1)
    active: jax.Array  # bool [N, A]: the level's active agents
    returns: jax.Array  # [N, E]: team return of each episode
    env_steps: jax.Array  # int32: env steps simulated (every env of the batch on every step of its loop)

    def agent_success(self):
        """[N, A]: each agent's success rate over the episodes (0 for inactive agents)."""
        return jnp.mean(self.arrived, axis=1) * self.active

    def success(self):
        """[N]: the mean over episodes of the fraction of active agents that arrived."""
        return jnp.sum(self.agent_success(), axis=-1) / jnp.sum(self.active, axis=-1)


def level_outcomes(env, params, policy, net_params, key, levels, level_ids, initial_hidden, num_agents: int,
                   episodes: int) -> LevelOutcomes:
    """`episodes` episodes on each level, all at once, run to completion, each depending only on its key
    and level, not on the batch it ran in. Episode e of level i is keyed by fold_in(fold_in(key,
    level_ids[i]), e) (`complete_episodes`); for meta-RL envs the E episodes are one trial keyed by
    fold_in(key, level_ids[i]) (`complete_trials`)."""
    level_keys = jax.vmap(jax.random.fold_in, (None, 0))(key, level_ids)
    count = level_keys.shape[0]
    if env.meta_rl:
        success, returns, steps = complete_trials(env, params, policy, net_params, level_keys, levels, initial_hidden,
                                                  episodes, params.max_steps)
        return LevelOutcomes(arrived=success[..., None], active=jnp.ones((count, 1), bool), returns=returns,
                             env_steps=steps * count)
    keys = jax.vmap(lambda k: jax.vmap(jax.random.fold_in, (None, 0))(k, jnp.arange(episodes)))(level_keys)
    keys = keys.reshape((-1,) + keys.shape[2:])
    copies = jax.tree.map(lambda x: jnp.repeat(x, episodes, axis=0), levels)
    arrived, active, returns, steps = complete_episodes(env, params, policy, net_params, keys, copies, initial_hidden,
                                                        num_agents, params.max_steps, per_agent=True)
    active = jnp.arange(num_agents) < active.reshape(-1, episodes)[:, :1]
    return LevelOutcomes(arrived=arrived.reshape(count, episodes, num_agents), active=active,
                         returns=returns.reshape(count, episodes), env_steps=steps * count * episodes)


def level_trials(env, params, policy, net_params, key, levels, level_ids, initial_hidden, episodes: int):
    """One trial of `episodes` consecutive episodes on each level (meta-RL envs, `level_outcomes`) ->
    `level_episodes`' shapes: (arrived [N, E]: 1 where episode e reached the goal, active [N]: 1, return [N, E])."""
    outcomes = level_outcomes(env, params, policy, net_params, key, levels, level_ids, initial_hidden, 1, episodes)
    return outcomes.arrived[..., 0].astype(jnp.int32), jnp.ones(outcomes.active.shape[0], jnp.int32), outcomes.returns


def level_episodes(env, params, policy, net_params, key, levels, level_ids, initial_hidden, num_agents: int,
                   episodes: int):
    """`episodes` independent episodes on each level (`level_outcomes`) -> (arrived [N, E]: agents that
    arrived, active [N]: active agents, team return [N, E])."""
    outcomes = level_outcomes(env, params, policy, net_params, key, levels, level_ids, initial_hidden, num_agents,
                              episodes)
    return (jnp.sum(outcomes.arrived, axis=-1, dtype=jnp.int32), jnp.sum(outcomes.active, axis=-1, dtype=jnp.int32),
            outcomes.returns)
