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
The host loop that drives a Trainer over a run directory (timing, budgets, checkpoints, resume) is
`host_loop.run`; `load_run` reads a trained run back for evaluation.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from flax.training.train_state import TrainState

from sfl_cli import curricula, distributed, envs, rollout
from sfl_cli.plan import schedule_plans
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
