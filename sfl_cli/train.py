"""The one trainer: recurrent PPO on the levels a curriculum chooses, several seeds in one compiled
program (every function below is vmapped over a leading seed axis).

Each update: the curriculum picks `num_envs` levels, every env starts a fresh episode on its level
(recurrent state zeroed), the current policy acts for `num_steps` steps with auto-replay, and PPO
updates on the rollout (unless the curriculum withholds the step: the robust methods); the curriculum
may score the levels from the rollout's episode statistics (PLR, ACCEL). With `ppo.chunk_steps` (meta-RL,
XLand) an update is a meta-update: its `num_steps`-step rollout (one trial per env) is cut into chunks,
PPO steps on each chunk, and the next chunk goes on from where it ended, with the new parameters. A
curriculum's periodic phase (SFL's learnable-level collection) runs between updates with the current
parameters and no gradients.
The host loop (`run`) times each phase, logs, evaluates on the hand-designed test set, checkpoints and
resumes.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from flax.training.train_state import TrainState

from sfl_cli import curricula, distributed, envs, levelsets, rollout
from sfl_cli import ledger as compute
from sfl_cli.plan import env_steps_per_update, schedule_plans
from sfl_cli.runs import parse_duration
from sfl_cli.stopping import GracefulStop
from sfl_cli.agents import policy, ppo
from sfl_cli.curricula import scores
from sfl_cli.evaluate import testsets

@struct.dataclass
class SeedState:
    train_state: TrainState
    curriculum: object
    key: jax.Array


def _may_withhold(curriculum) -> bool:
    """Whether `curriculum.takes_gradient` is a traced choice (the robust methods) rather than always True."""
    static = []

    def check(key):
        taken = curriculum.takes_gradient(curriculum.init(key))
        static.append(taken is True)
        return jnp.asarray(taken)

    jax.eval_shape(check, jax.random.PRNGKey(0))
    return not static[0]


def agent_advantages(trajectory: rollout.Trajectory, final: rollout.RolloutState, last_value, gamma, lam,
                     trial_return: bool = False):
    """GAE per agent of a rollout, bootstrapped from `last_value` (V after the last step) ->
    (agent_done, advantages, targets), each [T, B, A]. A robot that finishes before the episode ends is
    done for its own return (no bootstrap past it). With `trial_return` (meta-RL) the return runs on
    across the episodes of a trial, as in xland-minigrid's meta-RL baseline: an episode's end does not
    cut it."""
    steps, batch, agents = trajectory.values.shape
    next_masks = jnp.concatenate([trajectory.masks[1:], ~final.finished[None]])
    episode_end = jnp.zeros_like(trajectory.dones) if trial_return else trajectory.dones
    agent_done = episode_end[..., None] | (trajectory.masks & ~next_masks)
    flat = lambda x: x.reshape(steps, batch * agents)
    advantages, targets = ppo.gae(flat(trajectory.rewards), flat(trajectory.values), flat(agent_done),
                                  last_value.reshape(-1), gamma, lam)
    return agent_done, advantages.reshape(steps, batch, agents), targets.reshape(steps, batch, agents)


def seed_keys(config: dict) -> jax.Array:
    """Seed i of a run is PRNGKey(seed + i): an S-seed run holds the 1-seed runs of those seeds."""
    return jnp.stack([jax.random.PRNGKey(config["seed"] + i) for i in range(config["seeds"])])


class Trainer:
    def __init__(self, config: dict):
        self.config = config
        self.env = envs.make(config["env"]["name"], **config["env"]["params"])
        self.env_params = self.env.default_params
        self.env_sharding = distributed.env_batch_sharding(config)
        self.num_agents = self.env.num_agents
        self.module = self.env.network(**config["network"])  # the env's actor-critic, of these sizes
        self.policy = policy.make_policy(self.env, self.module, self.num_agents)
        self.curriculum = curricula.make(config["method"], self.env, self.env_params, config)
        settings = config["ppo"]
        self.chunk_steps = settings.get("chunk_steps") or settings["num_steps"]  # runs written before chunks: absent
        self.chunks = settings["num_steps"] // self.chunk_steps
        self.anneal_on = settings.get("anneal_on", "optimizer_steps")
        self.tx = ppo.make_optimizer(settings["lr"], settings["adam_eps"], settings["max_grad_norm"],
                                     settings["anneal_lr"], settings["updates"] * self.chunks, settings["epochs"],
                                     settings["minibatches"],
                                     [(start * self.chunks, total * self.chunks) for start, total in schedule_plans(config)])
        self._init_seed = jax.jit(self._init_one)
        self.withholds = _may_withhold(self.curriculum)
        self.update = jax.jit(self._update_all)
        self.refresh = jax.jit(jax.vmap(self._refresh_one))
        self.probe = jax.jit(jax.vmap(self._probe_one, in_axes=(0, 0, None)))
        self.test_set = testsets.standard(self.env.name)
        if self.test_set is not None:
            self.evaluate_test_set = jax.jit(jax.vmap(self._evaluate_test_set))

    def init(self, keys):
        """States of every seed, stacked. Initialised seed by seed: on XLA:CPU a vmapped orthogonal
        initialiser (a batched QR) can deadlock (seen with jax 0.10.2, LSTM 64, two seeds)."""
        return jax.tree.map(lambda *xs: jnp.stack(xs), *[self._init_seed(key) for key in keys])

    def initial_hidden(self, batch: int, num_agents: int | None = None):
        return self.module.initial_hidden(batch * (num_agents or self.num_agents))

    # --- one seed ---------------------------------------------------------------------------------
    def _init_one(self, key):
        key_net, key_level, key_curriculum, key = jax.random.split(key, 4)
        level = self.env.sample_level(key_level, self.env_params)
        obs, _ = self.env.reset_to_level(key_level, level, self.env_params)
        obs = rollout.policy_obs(self.env, jax.tree.map(lambda x: x[None], obs))  # a batch of one env
        actor_obs = jax.tree.map(lambda x: x[None], policy.flatten_agents(self.env, obs, 1))
        resets = jnp.ones((1, self.num_agents), bool)
        params = self.module.init(key_net, self.initial_hidden(1), actor_obs, resets)
        train_state = TrainState.create(apply_fn=self.module.apply, params=params, tx=self.tx)
        # A strongly typed step: a checkpoint restores it as int32, and a weak type would recompile on resume.
        train_state = train_state.replace(step=jnp.int32(0))
        return SeedState(train_state=train_state, curriculum=self.curriculum.init(key_curriculum), key=key)

    def _update_all(self, states: SeedState):
        """One update of every seed. A robust curriculum's withheld PPO step is not computed at all when no
        seed takes it (a `cond` outside the seed vmap: with one seed, every withheld update skips it)."""
        if self.chunks > 1:
            return jax.vmap(self._update_meta_one)(states)
        begun = jax.vmap(self._begin_one)(states)
        collected = jax.vmap(self._collect_chunk)(states.train_state, begun["start"], begun["keys"])
        step = jax.vmap(self._ppo_step)
        arguments = (states.train_state, begun["start"].hidden, collected["batch"], begun["key_ppo"], begun["gradient"])
        if self.withholds:
            shapes = jax.eval_shape(step, *arguments)[1]
            skipped = lambda: (states.train_state, jax.tree.map(lambda s: jnp.full(s.shape, jnp.nan, s.dtype), shapes))
            train_state, losses = jax.lax.cond(jnp.any(begun["gradient"]), lambda: step(*arguments), skipped)
        else:
            train_state, losses = step(*arguments)
        return jax.vmap(self._finish_one)(states, begun, train_state, collected["trajectory"],
                                          collected["advantages"], losses)

    def _begin_one(self, state: SeedState) -> dict:
        """A seed's levels for the update, the rollout's start, and whether the curriculum takes the step."""
        num_envs, agents = self.config["ppo"]["num_envs"], self.num_agents
        key, key_levels, key_begin, key_collect, key_value, key_ppo = jax.random.split(state.key, 6)
        levels, curriculum_state = self.curriculum.levels_for_update(state.curriculum, key_levels, num_envs)
        levels = distributed.constrain(levels, self.env_sharding)
        start = rollout.begin(self.env, self.env_params, key_begin, levels, self.initial_hidden, agents)
        gradient = jnp.asarray(self.curriculum.takes_gradient(curriculum_state), bool)
        return {"key": key, "keys": (key_collect, key_value), "key_ppo": key_ppo, "levels": levels,
                "curriculum": curriculum_state, "start": start, "gradient": gradient}

    def _finish_one(self, state: SeedState, begun: dict, train_state, trajectory, advantages, losses):
        curriculum_state, levels = begun["curriculum"], begun["levels"]
        if self.curriculum.observes_rollout:
            stats = scores.episode_stats(trajectory.values, advantages, trajectory.rewards, trajectory.dones,
                                         trajectory.masks, trajectory.success)
            curriculum_state = self.curriculum.observe(curriculum_state, levels, stats)
        losses = jax.tree.map(lambda loss: jnp.where(begun["gradient"], loss, jnp.nan), losses)  # none: no step
        metrics = {**losses, **self._rollout_metrics(trajectory, levels), **self.curriculum.diagnostics(curriculum_state)}
        return SeedState(train_state=train_state, curriculum=curriculum_state, key=begun["key"]), metrics

    def _update_meta_one(self, state: SeedState):
        """A meta-update (`ppo.chunk_steps`): one meta-rollout in chunks, PPO on each. What the metrics and the
        curriculum read of each chunk is kept (concatenated along time: the statistics are those of the whole
        meta-rollout, with advantages bootstrapped at the end of each chunk, as PPO saw them); observations and
        actions are not."""
        begun = self._begin_one(state)

        def chunk(carry, keys):
            train_state, chunk_start = carry
            key_collect, key_value, key_ppo = keys
            collected = self._collect_chunk(train_state, chunk_start, (key_collect, key_value))
            train_state, losses = self._ppo_step(train_state, chunk_start.hidden, collected["batch"], key_ppo,
                                                 begun["gradient"])
            kept = collected["trajectory"].replace(obs=None, actions=None, log_probs=None, resets=None)
            return (train_state, collected["final"]), (kept, collected["advantages"], losses)

        keys = jax.tree.map(lambda k: jax.random.split(k, self.chunks), (*begun["keys"], begun["key_ppo"]))
        (train_state, _), (trajectory, advantages, losses) = jax.lax.scan(chunk, (state.train_state, begun["start"]),
                                                                          keys)
        trajectory, advantages = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), (trajectory, advantages))
        return self._finish_one(state, begun, train_state, trajectory, advantages, jax.tree.map(jnp.mean, losses))

    def _collect_chunk(self, train_state: TrainState, start: rollout.RolloutState, keys) -> dict:
        """Roll the current policy `chunk_steps` steps on from `start` -> {final RolloutState, trajectory,
        advantages [T, B, A], batch: PPO's (transitions, advantages, targets) over actors}."""
        settings = self.config["ppo"]
        key_collect, key_value = keys
        num_steps, num_envs, agents = self.chunk_steps, settings["num_envs"], self.num_agents
        params = train_state.params
        final, trajectory = rollout.collect(self.env, self.env_params, self.policy, params, key_collect, start, num_steps)
        agent_done, advantages, targets = self._advantages(params, final, trajectory, key_value)
        actors = lambda x: x.reshape((num_steps, num_envs * agents) + x.shape[3:])
        transitions = ppo.Transition(
            obs=jax.tree.map(actors, trajectory.obs) if self.env.agent_axis else trajectory.obs,
            action=actors(trajectory.actions) if self.env.agent_axis else trajectory.actions,
            log_prob=actors(trajectory.log_probs), value=actors(trajectory.values),
            reward=actors(trajectory.rewards), done=actors(agent_done),
            reset=jnp.repeat(trajectory.resets, agents, axis=1), mask=actors(trajectory.masks).astype(jnp.float32),
        )
        return {"final": final, "trajectory": trajectory, "advantages": advantages,
                "batch": (transitions, actors(advantages), actors(targets))}

    def _advantages(self, params, final: rollout.RolloutState, trajectory: rollout.Trajectory, key):
        """`agent_advantages` with PPO's γ and λ, bootstrapped from V after the last step (the action drawn
        with it, by `key`, is not used); over the whole trial on meta-RL envs."""
        settings = self.config["ppo"]
        _, _, _, last_value = self.policy(params, final.hidden, final.obs, final.resets, key)
        return agent_advantages(trajectory, final, last_value, settings["gamma"], settings["gae_lambda"],
                                trial_return=self.env.meta_rl)

    def _ppo_step(self, train_state: TrainState, hidden, batch, key, gradient):
        """PPO on a collected chunk from the hidden state at its start; the old state is kept where the
        curriculum withholds the step -> (train_state, losses)."""
        settings = self.config["ppo"]
        transitions, advantages, targets = batch
        updated, losses = ppo.update(key, train_state, hidden, transitions, advantages, targets, settings["epochs"],
                                     settings["minibatches"], settings["clip_eps"], settings["vf_coef"],
                                     settings["ent_coef"])
        if self.withholds:  # a traced choice per seed (robust methods): keep the old state where False
            restored = jax.tree.map(lambda new, old: jnp.where(gradient, new, old), updated, train_state)
            if self.anneal_on == "gradient_steps":  # ... but the anneal goes on (see config.ANNEAL_ON)
                restored = restored.replace(opt_state=ppo.keep_schedule_count(restored.opt_state, updated.opt_state))
            updated = restored
        return updated, losses

    def _rollout_metrics(self, trajectory: rollout.Trajectory, levels):
        """Returns and success of the episodes completed in the training rollout, and what the levels
        trained on are like: their learnability under the current policy, and the mean of each of the env's
        level metrics (walls and shortest path; XLand: rules, chain depth, ...) over the levels where it is
        defined (not negative: -1 is "no path")."""
        tally, ended, returns = rollout.tally_episodes(trajectory.rewards.mean(axis=-1), trajectory.dones,
                                                       trajectory.success)
        completed = jnp.sum(tally.completed)
        episode_success = jnp.where(ended, trajectory.success.mean(axis=-1), 0.0)  # the fraction of agents
        per_level = rollout.success_rate(jnp.sum(episode_success, axis=0), tally.completed)
        seen = tally.completed > 0
        level_learnability = jnp.where(seen, scores.learnability(per_level), jnp.nan)
        described = jax.vmap(lambda level: self.env.level_metrics(level, self.env_params))(levels)
        solvable = jax.vmap(lambda level: self.env.is_solvable(level, self.env_params))(levels)

        def defined_mean(value):
            value = value.astype(jnp.float32)
            return jnp.sum(jnp.where(value >= 0, value, 0)) / jnp.maximum(jnp.sum(value >= 0), 1)

        return {
            "episodes": completed,
            "mean_return": jnp.sum(returns) / jnp.maximum(completed, 1),
            "success_rate": rollout.success_rate(jnp.sum(episode_success), completed),
            "levels_learnability_mean": jnp.nanmean(level_learnability),
            "levels_learnability_median": jnp.nanmedian(level_learnability),
            "levels_success_mean": jnp.nanmean(jnp.where(seen, per_level, jnp.nan)),
            "levels_success_median": jnp.nanmedian(jnp.where(seen, per_level, jnp.nan)),
            **{f"levels_{name}": defined_mean(value) for name, value in described.items()},
            "levels_solvable": jnp.mean(solvable.astype(jnp.float32)),
        }

    def outcomes(self, params, key, levels, num_steps: int, max_episodes: int):
        """Success counts per level and agent and completed episodes of the current stochastic policy."""
        return rollout.episode_outcomes(self.env, self.env_params, self.policy, params, key, levels,
                                        self.initial_hidden, self.num_agents, num_steps, max_episodes)

    def rollout_stats(self, params, key, levels, num_steps: int, max_episodes: int) -> scores.EpisodeStats:
        """`scores.EpisodeStats` of the current stochastic policy on each level: the rollout of `outcomes`
        (same key, same episodes, so the same counts), its GAE with PPO's γ and λ (over the trial on meta-RL
        envs, as training does), over the first `max_episodes` completed episodes of each level. Only what
        the scores read of each step is kept, not the observations."""
        key_begin, key_run = jax.random.split(key)
        start = rollout.begin(self.env, self.env_params, key_begin, levels, self.initial_hidden, self.num_agents)
        final, trajectory = rollout.collect(self.env, self.env_params, self.policy, params, key_run, start, num_steps,
                                            keep=rollout.outcomes_only)
        _, advantages, _ = self._advantages(params, final, trajectory, jax.random.fold_in(key_run, num_steps))
        return scores.episode_stats(trajectory.values, advantages, trajectory.rewards, trajectory.dones,
                                    trajectory.masks, trajectory.success, max_episodes)

    def _refresh_one(self, state: SeedState):
        if self.curriculum.refresh_every is None:
            return state
        settings = self.curriculum.refresh_settings
        key, key_refresh = jax.random.split(state.key)
        params = state.train_state.params
        batch = min(settings["score_batch"], settings["num_levels"])

        def evaluate(levels, key, regret=False):
            chunks = jax.tree.map(lambda x: x.reshape((-1, batch) + x.shape[1:]), levels)
            keys = jax.random.split(key, settings["num_levels"] // batch)

            def one(args):
                chunk, chunk_key = args
                chunk = distributed.constrain(chunk, self.env_sharding if batch % len(jax.devices()) == 0 else None)
                if regret:
                    return self.rollout_stats(params, chunk_key, chunk, settings["rollout_steps"],
                                              settings["max_episodes"])
                successes, completed, _ = self.outcomes(params, chunk_key, chunk, settings["rollout_steps"],
                                                        settings["max_episodes"])
                return scores.EpisodeStats(completed=completed, successes=successes)

            stats = jax.lax.map(one, (chunks, keys))
            return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), stats)

        curriculum_state = self.curriculum.refresh(state.curriculum, key_refresh, evaluate)
        return state.replace(curriculum=curriculum_state, key=key)

    def _evaluate_test_set(self, state: SeedState, seed):
        """Success rate per test level: `eval.episodes` episodes each, run at once to completion, as the
        fraction of the level's active robots that arrived, keyed as `sfl eval` keys them (`test_set_key`),
        so the same parameters give the same numbers there -> (success [levels], mean team return [levels],
        env steps)."""
        test = self.test_set
        acting = policy.make_policy(test.env, self.module, test.num_agents)
        outcomes = rollout.level_outcomes(
            test.env, test.env_params, acting, state.train_state.params, test_set_key(seed), test.levels,
            jnp.arange(len(test.names)), lambda batch: self.initial_hidden(batch, test.num_agents), test.num_agents,
            self.config["eval"]["episodes"])
        return outcomes.success(), outcomes.returns.mean(axis=1), outcomes.env_steps

    def probe_statistics(self, params, key, levels, valid, prefix: str = "probe"):
        """Success and learnability (paper §4.1–4.3: summed over agents) of the policy `params` on `levels`, each
        played `probe.episodes` episodes to completion, mean and median over the `valid` levels ->
        ({prefix}_success_mean, _median, {prefix}_learnability_mean, _median; env steps)."""
        outcomes = rollout.level_outcomes(self.env, self.env_params, self.policy, params, key, levels,
                                          jnp.arange(valid.shape[0]), self.initial_hidden, self.num_agents,
                                          self.config["probe"]["episodes"])
        learnability = jnp.sum(scores.learnability(outcomes.agent_success()), axis=-1)
        metrics = {}
        for name, value in (("success", outcomes.success()), ("learnability", learnability)):
            value = jnp.where(valid, value, jnp.nan)
            metrics.update({f"{prefix}_{name}_mean": jnp.nanmean(value), f"{prefix}_{name}_median": jnp.nanmedian(value)})
        return metrics, outcomes.env_steps

    def _probe_one(self, state: SeedState, seed, update):
        """The probe: one measurement of what any curriculum trains on. `probe.levels` levels drawn as the
        curriculum draws its next update's (`Curriculum.probe_levels`), and a uniform sample of its buffer
        (`buffer_sample`: probe_buffer_*), measured by `probe_statistics` with keys of their own
        (`probe_key`: training draws nothing from them) -> (metrics, env steps)."""
        key_levels, key_episodes, key_buffer, key_buffer_episodes = jax.random.split(probe_key(seed, update), 4)
        count, params = self.config["probe"]["levels"], state.train_state.params
        levels = self.curriculum.probe_levels(state.curriculum, key_levels, count)
        metrics, steps = self.probe_statistics(params, key_episodes, levels, jnp.ones(count, bool))
        sample = self.curriculum.buffer_sample(state.curriculum, key_buffer, count)
        if sample is not None:
            buffer_metrics, buffer_steps = self.probe_statistics(params, key_buffer_episodes, *sample, "probe_buffer")
            metrics, steps = {**metrics, **buffer_metrics}, steps + buffer_steps
        return metrics, steps


def test_set_key(seed):
    """The key of the test-set episodes of training seed `seed` (`sfl eval` and the trainer's `test_success`)."""
    from sfl_cli.evaluate import episodes

    return episodes.pass_key(seed, "test")


def probe_key(seed, update):
    from sfl_cli.evaluate import episodes

    return jax.random.fold_in(episodes.pass_key(seed, "probe"), update)


_TRAINERS: dict[str, Trainer] = {}

def trainer_for(config: dict) -> Trainer:
    """One Trainer (and so one set of compiled functions) per compiled configuration: the seeds and
    the host-side `run` settings are not part of the program."""
    import json

    compiled = {k: v for k, v in config.items() if k not in ("seed", "seeds", "run", "history", "trackers")}
    compiled["shard_envs"] = distributed.env_batch_sharding(config) is not None
    compiled["eval"] = {k: v for k, v in config["eval"].items() if k != "every"}
    compiled["probe"] = {k: v for k, v in config.get("probe", {}).items() if k != "every"}
    compiled["schedule"] = schedule_plans(config)
    key = json.dumps(compiled, sort_keys=True)
    if key not in _TRAINERS:
        _TRAINERS[key] = Trainer(config)
    return _TRAINERS[key]


def run(config: dict, run_dir, resume: bool = False, on_update=None, log=print) -> dict:
    """Train (or continue) the run in `run_dir`; returns its final status.

    While it trains, host 0 holds the run directory's writer lock (`runs.writing`; RunLocked if another
    process holds it). SIGTERM or SIGINT stops it at the next update boundary (`stopping.GracefulStop`):
    it checkpoints and returns the state "interrupted" with the signal's name (`stopping.exit_code`);
    `resume` goes on from there as if nothing had happened. A budget stop ends in "stopped", the last update
    in "finished".

    The compute ledger: every metrics row (per update and seed) carries the cumulative `train_env_steps`
    (the rollouts PPO trains on, a robust method's withheld ones too), `scoring_env_steps` (rolled only to
    score or select levels: SFL's collection), `eval_env_steps` (the test set and the probe), their sum
    `total_env_steps`, `wall_seconds` (training wall time without compilation, over every session of
    the run) and `compile_seconds`; `env_steps` is `train_env_steps` (its name before the ledger).
    `run.time_budget` counts `wall_seconds`, `run.step_budget` the largest seed's `total_env_steps`.

    `on_update(update, total, row)` is called after every update (progress bars); `log(text)` gets
    the few lines worth telling a person (time estimate, checkpoints). The trackers of config["trackers"]
    (`trackers.settings`; absent: none) get every seed's row of every update as it is made."""
    import contextlib

    from sfl_cli import runs

    lock = runs.writing(run_dir, log) if distributed.is_writer() else contextlib.nullcontext()
    with lock, GracefulStop() as stopper:
        return _run(config, Path(run_dir), resume, on_update, log, stopper)


def _run(config: dict, run_dir: Path, resume: bool, on_update, log, stopper: GracefulStop) -> dict:
    import time

    from sfl_cli import runs, trackers

    trainer = trainer_for(config)
    seeds = [config["seed"] + i for i in range(config["seeds"])]
    seed_array = jnp.array(seeds, jnp.int32)
    states = trainer.init(seed_keys(config))
    update, rows, saved_ledger = 0, [], None
    if resume:
        states, update, saved_ledger = runs.load_checkpoint(run_dir, jax.device_get(states))
    states = distributed.shard_seeds(states)
    if resume:
        rows = [row for row in runs.read_metrics(run_dir) if row["update"] < update]
        log(f"resuming {run_dir} at update {update}")
    steps = env_steps_per_update(config)
    every = trainer.curriculum.refresh_every
    ledger = compute.Ledger.restore(saved_ledger, len(seeds), update, steps, every, trainer.curriculum.scoring_env_steps)
    total = config["ppo"]["updates"]
    budget = parse_duration(config["run"]["time_budget"])
    step_budget = config["run"].get("step_budget")
    eval_every, checkpoint_every = config["eval"]["every"], config["run"]["checkpoint_every"]
    probe_every = config.get("probe", {}).get("every") or 0
    status = {"updates_done": update, "updates_total": total, "state": "running",
              "devices": [str(device) for device in jax.devices()], "sharding": distributed.sharding_mode(config)}
    tracking = trackers.open_runs(config.get("trackers") if distributed.is_writer() else None, config, run_dir, seeds)

    # A budget stops the run at the update boundary nearest it: the coming update's env steps and seconds (its
    # refresh, test set and probe included, as last measured) decide whether it is made, so that a long update
    # (SFL's refresh: a minute, or most of a step budget) takes the run no further past a budget, on average,
    # than it leaves it short of one. status.json's `budgets_met` names the budgets a stop met (reached, or
    # nearer than the next boundary); a resume with the same budget keeps it met.
    previous = runs.read_json(run_dir / runs.STATUS) if resume and (run_dir / runs.STATUS).exists() else {}
    unchanged = {"steps": previous.get("step_budget") == step_budget,
                 "time": previous.get("time_budget") == (config["run"]["time_budget"] or None)}
    met_before = {kind for kind in runs.budgets_met(previous) if unchanged[kind]}
    # the last measured seconds of each part of an update, and env steps of its test set and probe
    last_seconds = {"update": 0.0, "refresh": 0.0, "eval": 0.0, "probe": 0.0}
    last_steps = {"refresh": trainer.curriculum.scoring_env_steps, "eval": 0, "probe": 0}

    def due(update: int) -> list[str]:
        """What update `update` does besides its PPO step: a refresh before it, the test set and the probe after."""
        return [part for part, doing in (
            ("refresh", bool(every) and update % every == 0),
            ("eval", bool(eval_every) and trainer.test_set is not None and (update + 1) % eval_every == 0),
            ("probe", bool(probe_every) and (update + 1) % probe_every == 0)) if doing]

    def budgets_met() -> list[str]:
        coming = due(update)
        coming_steps = steps + sum(last_steps[part] for part in coming)
        coming_seconds = last_seconds["update"] + sum(last_seconds[part] for part in coming)
        met = set(met_before)
        if step_budget is not None and ledger.largest()["total_env_steps"] + coming_steps / 2 >= step_budget:
            met.add("steps")
        if budget is not None and ledger.wall_seconds + coming_seconds / 2 >= budget:
            met.add("time")
        return sorted(met)

    def save(state_name: str, met: list[str] | None = None):
        ledger.tick()
        status.update(updates_done=update, state=state_name, **ledger.largest(),
                      elapsed_seconds=ledger.wall_seconds + ledger.compile_seconds,
                      time_budget=config["run"]["time_budget"] or None, step_budget=step_budget,
                      budgets_met=met or [])
        host_states = distributed.to_host(states)  # every host takes part; host 0 writes
        if not distributed.is_writer():
            return
        # In this order, so that a kill between two writes leaves a run that resumes exactly: the metrics
        # first (a resume keeps the rows before the checkpoint's update), then the checkpoint, the params
        # (readers of an unfinished run take them from the checkpoint) and the status last.
        runs.write_metrics(run_dir, rows)
        runs.save_checkpoint(run_dir, host_states, update, ledger.saved())
        for index, seed in enumerate(seeds):
            runs.save_params(run_dir, seed, jax.tree.map(lambda x: x[index], host_states.train_state.params))
        runs.write_json(run_dir / runs.STATUS, status)

    def out_of_budget() -> bool:
        return bool(budgets_met())

    def interrupted() -> bool:
        return distributed.any_host(stopper.requested())

    # Only a resumed run can be out of budget here: nothing of this session counted yet.
    stop = distributed.agree(out_of_budget()) or interrupted()
    while update < total and not stop:
        timings, doing = {"time_refresh": 0.0}, due(update)
        if "refresh" in doing:
            tick = time.perf_counter()
            states = jax.block_until_ready(trainer.refresh(states))
            timings["time_refresh"] = last_seconds["refresh"] = time.perf_counter() - tick
            ledger.scoring_env_steps += trainer.curriculum.scoring_env_steps
        tick = time.perf_counter()
        states, metrics = jax.block_until_ready(trainer.update(states))
        timings["time_update"] = last_seconds["update"] = time.perf_counter() - tick
        ledger.train_env_steps += steps
        metrics = distributed.to_host(metrics)
        test = None
        if "eval" in doing:
            tick = time.perf_counter()
            test, test_return, test_steps = distributed.to_host(trainer.evaluate_test_set(states, seed_array))
            ledger.eval_env_steps += np.asarray(test_steps, np.int64)
            timings["time_eval"] = last_seconds["eval"] = time.perf_counter() - tick
            last_steps["eval"] = int(np.max(test_steps))
        if "probe" in doing:
            tick = time.perf_counter()
            probed, probe_steps = distributed.to_host(trainer.probe(states, seed_array, jnp.int32(update)))
            metrics = {**metrics, **probed}
            ledger.eval_env_steps += np.asarray(probe_steps, np.int64)
            timings["time_probe"] = last_seconds["probe"] = time.perf_counter() - tick
            last_steps["probe"] = int(np.max(probe_steps))
        ledger.tick()
        for index, seed in enumerate(seeds):
            row = {"update": update, "seed": seed, "env_steps": ledger.train_env_steps, **ledger.counters(index),
                   **{name: float(value[index]) for name, value in metrics.items()}, **timings,
                   "steps_per_second": steps * len(seeds) / (timings["time_update"] + timings["time_refresh"])}
            if test is not None:
                row["test_success"] = float(test[index].mean())
                row["test_return"] = float(test_return[index].mean())
                row.update({f"test_success/{name}": float(v) for name, v in zip(trainer.test_set.names, test[index])})
            rows.append(row)
        tracking.log_rows(rows[-len(seeds):])
        update += 1
        if update == 2 and config["preset"] != "cpu" and jax.default_backend() == "cpu":
            per_update = timings["time_update"] + (timings["time_refresh"] / every if every else 0)
            log(f"at the measured {per_update:.1f} s per update, {total} updates will take about "
                f"{per_update * total / 3600:.1f} h on this CPU (try --preset cpu)")
        if on_update is not None:
            on_update(update, total, rows[-len(seeds)])
        stop = distributed.agree(out_of_budget()) or interrupted()
        if update % checkpoint_every == 0 and update < total and not stop:
            save("running")
    met = budgets_met()
    finished, budget_spent = update >= total, distributed.agree(bool(met))
    if finished:
        state, met = "finished", []
    elif budget_spent:
        state = "stopped"
        spent = (f"{ledger.wall_seconds:.0f} s of training wall time" if "time" in met
                 else f"{ledger.largest()['total_env_steps']:,} env steps")
        log(f"budget reached ({spent}, the update boundary nearest it) after {update} of {total} updates; "
            f"continue with --resume")
    else:
        state = "interrupted"
        status["signal"] = stopper.signal or "on another host"
        log(f"{status['signal']}: stopped after {update} of {total} updates with a checkpoint; continue with "
            f"`sfl train --resume {run_dir}`")
    save(state, met if state == "stopped" else None)
    tracking.close()
    host_curricula = distributed.to_host(states.curriculum)
    for index, seed in enumerate(seeds if distributed.is_writer() else []):
        buffer = trainer.curriculum.buffer(jax.tree.map(lambda x: x[index], host_curricula))
        if buffer is not None:
            levels, columns = buffer
            levelsets.write(run_dir / f"buffer-seed-{seed}.parquet", trainer.env.name, levels,
                            params=trainer.env_params, extra_columns=columns,
                            generator={"kind": "curriculum-buffer", "method": config["method"], "update": update})
    return status


@struct.dataclass
class TrainedRun:
    """A run directory read back for evaluation: its config, the trainer that compiles its policy, and the
    final parameters of each seed."""

    path: Path = struct.field(pytree_node=False)
    config: dict = struct.field(pytree_node=False)
    trainer: Trainer = struct.field(pytree_node=False)
    params: dict = struct.field(pytree_node=False)  # seed -> network parameters
    update: int | None = struct.field(pytree_node=False, default=None)  # the update they are from (None: unknown)
    source: str = struct.field(pytree_node=False, default="params")  # "params" (params/) or "checkpoint"

    @property
    def env_name(self) -> str:
        return self.config["env"]["name"]

    @property
    def method(self) -> str:
        return self.config["method"]


def load_run(run_dir, seeds: list[int] | None = None) -> TrainedRun:
    """The run in `run_dir` with the parameters of `seeds` (default: every seed of the run): of a finished
    run from params/, of any other (being trained, stopped, interrupted, killed) from its last complete
    checkpoint, the one file that holds every seed at one update (params/ may be a save ahead)."""
    from sfl_cli import runs
    from sfl_cli.errors import SflError

    config = runs.without_environment(runs.read_config(run_dir))
    trainer = trainer_for(config)
    all_seeds = [config["seed"] + i for i in range(config["seeds"])]
    for seed in seeds or []:
        if seed not in all_seeds:
            raise SflError(f"{run_dir} has seeds {', '.join(map(str, all_seeds))}, not {seed}")
    shapes = jax.eval_shape(trainer._init_one, jax.random.PRNGKey(0)).train_state.params
    template = jax.tree.map(lambda shape: np.zeros(shape.shape, shape.dtype), shapes)
    status_path = Path(run_dir) / runs.STATUS
    status = runs.read_json(status_path) if status_path.exists() else {}
    if status.get("state") != "finished" and (Path(run_dir) / runs.CHECKPOINT).exists():
        indices = {seed: all_seeds.index(seed) for seed in (seeds or all_seeds)}
        params, update = runs.load_checkpoint_params(run_dir, indices, template)
        return TrainedRun(path=Path(run_dir), config=config, trainer=trainer, params=params, update=update,
                          source="checkpoint")
    params = {seed: runs.load_params(run_dir, seed, template) for seed in (seeds or all_seeds)}
    return TrainedRun(path=Path(run_dir), config=config, trainer=trainer, params=params,
                      update=status.get("updates_done"))
