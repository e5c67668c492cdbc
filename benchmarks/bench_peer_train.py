"""Minigrid DR training against JaxUED's own DR trainer (its `examples/maze_dr.py`), same network, PPO
and batch, in the same run.

    git clone https://github.com/DramaCow/jaxued /path/to/jaxued   # the examples are not in its pip package
    pip install distrax                                             # the example's distribution library
    python benchmarks/bench_peer_train.py --jaxued-repo /path/to/jaxued [--updates 8] [--num-envs 32] [--num-steps 256]

Ours: the program `sfl train --env minigrid --method dr --preset paper --set ppo.num_envs=32
--set ppo.num_steps=256` runs (`train.trainer_for`, one `Trainer.update` per call: rollout on fresh
random 60-wall levels, GAE, 4 epochs × 4 minibatches of PPO, the per-update metrics).
Theirs: the example's module and the checkout's `jaxued` package, imported from the checkout at run time
with wandb stubbed out if it is not installed (only its `main` logs): its `ActorCritic` (conv 16 + LSTM
256 + 32-unit heads, as ours), `TrainState`, `sample_trajectories_rnn`, `compute_gae` and
`update_actor_critic_rnn`, put together as its `main` puts them together (its `create_train_state` and
`train_step` are closures inside `main`, so this script repeats those few lines: the
`AutoResetWrapper`-ed `Maze` with normalised observations, the same optimiser chain, one train step =
sample, GAE, PPO update). Its PPO settings are set to ours (epochs, minibatches, clip, entropy and
critic coefficients; γ and λ do not change the work); its `train_and_eval_step` scans 250 train steps
per call and evaluates, here each call is one train step.

Each side is compiled ahead of time (not timed), then `--updates` calls are timed, ours and theirs
interleaved, each with `block_until_ready`; the table gives the median of updates 3-7 (issue 17's
protocol) and the ratio of env steps per second.
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import sys
import time
import types
from pathlib import Path

import jax
import jax.numpy as jnp
import optax

from sfl_cli import config as configuration, train
from sfl_cli.errors import SflError

TIMED = slice(3, 8)  # updates 3-7


def load_example(repo: Path):
    """JaxUED's examples/maze_dr.py as a module, with the checkout's own `jaxued` package (src/) ahead of
    any installed one (the pip release's `ResetRNN` calls `jax.tree_map`, gone from current JAX)."""
    path = repo / "examples" / "maze_dr.py"
    if not path.is_file() or not (repo / "src" / "jaxued").is_dir():
        raise SflError(f"{path} not found: --jaxued-repo must be a checkout of github.com/DramaCow/jaxued")
    sys.path.insert(0, str(repo / "src"))
    if importlib.util.find_spec("wandb") is None:  # wandb off: the example only logs from its main()
        sys.modules["wandb"] = types.ModuleType("wandb")
    spec = importlib.util.spec_from_file_location("jaxued_maze_dr", path)
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except ModuleNotFoundError as error:
        raise SflError(f"JaxUED's example needs the package {error.name!r}: pip install {error.name}") from None
    return module


def ours(num_envs: int, num_steps: int):
    """(compiled update, initial states, config) of `sfl train --env minigrid --method dr --preset paper`."""
    config = configuration.resolve("minigrid", "dr", "paper", None,
                                   {"ppo.num_envs": str(num_envs), "ppo.num_steps": str(num_steps)})
    trainer = train.trainer_for(config)
    states = jax.block_until_ready(trainer.init(train.seed_keys(config)))
    return trainer.update.lower(states).compile(), states, config


def theirs(example, config: dict):
    """(compiled train step, initial carry) of the example's DR trainer at our configuration."""
    from jaxued.environments.maze import Maze, make_level_generator
    from jaxued.wrappers import AutoResetWrapper

    ppo, params = config["ppo"], train.trainer_for(config).env_params
    num_envs, num_steps = ppo["num_envs"], ppo["num_steps"]
    maze = Maze(max_height=params.height, max_width=params.width, agent_view_size=5, normalize_obs=True)
    sample_random_level = make_level_generator(maze.max_height, maze.max_width, params.n_walls)
    env = AutoResetWrapper(maze, sample_random_level)
    env_params = env.default_params

    def create_train_state(rng):
        obs, _ = env.reset_to_level(rng, sample_random_level(rng), env_params)
        obs = jax.tree.map(lambda x: jnp.repeat(jnp.repeat(x[None], num_envs, axis=0)[None], num_steps, axis=0), obs)
        network = example.ActorCritic(env.action_space(env_params).n)
        rng, rng_init = jax.random.split(rng)
        network_params = network.init(rng_init, (obs, jnp.zeros((num_steps, num_envs))),
                                      example.ActorCritic.initialize_carry((num_envs,)))
        schedule = lambda count: ppo["lr"] * (1.0 - (count // (ppo["minibatches"] * ppo["epochs"])) / ppo["updates"])
        tx = optax.chain(optax.clip_by_global_norm(ppo["max_grad_norm"]), optax.adam(learning_rate=schedule, eps=1e-5))
        rng_levels, rng_reset = jax.random.split(rng)
        levels = jax.vmap(sample_random_level)(jax.random.split(rng_levels, num_envs))
        init_obs, init_env_state = jax.vmap(env.reset_to_level, in_axes=(0, 0, None))(
            jax.random.split(rng_reset, num_envs), levels, env_params)
        return example.TrainState.create(apply_fn=network.apply, params=network_params, tx=tx, update_count=0,
                                         last_hstate=example.ActorCritic.initialize_carry((num_envs,)),
                                         last_obs=init_obs, last_env_state=init_env_state)

    def train_step(carry):
        rng, train_state = carry
        (rng, train_state, hstate, last_obs, last_env_state, last_value), \
            (obs, actions, rewards, dones, log_probs, values, _) = example.sample_trajectories_rnn(
                rng, env, env_params, train_state, train_state.last_hstate, train_state.last_obs,
                train_state.last_env_state, num_envs, num_steps)
        advantages, targets = example.compute_gae(ppo["gamma"], ppo["gae_lambda"], last_value, values, rewards, dones)
        (rng, train_state), losses = example.update_actor_critic_rnn(
            rng, train_state, train_state.last_hstate, (obs, actions, dones, log_probs, values, targets, advantages),
            num_envs, num_steps, ppo["minibatches"], ppo["epochs"], ppo["clip_eps"], ppo["ent_coef"], ppo["vf_coef"],
            update_grad=True)
        train_state = train_state.replace(update_count=train_state.update_count + 1, last_hstate=hstate,
                                          last_env_state=last_env_state, last_obs=last_obs)
        return (rng, train_state), jax.tree.map(jnp.mean, losses)

    rng_init, rng_train = jax.random.split(jax.random.PRNGKey(config["seed"]))
    carry = jax.block_until_ready((rng_train, jax.jit(create_train_state)(rng_init)))
    return jax.jit(train_step).lower(carry).compile(), carry


def timed(fn, state):
    start = time.perf_counter()
    out = jax.block_until_ready(fn(state))
    return time.perf_counter() - start, out[0]


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--jaxued-repo", type=Path, required=True, help="a checkout of github.com/DramaCow/jaxued")
    parser.add_argument("--updates", type=int, default=8, help="timed updates per side (at least 8: median of 3-7)")
    parser.add_argument("--num-envs", type=int, default=32)
    parser.add_argument("--num-steps", type=int, default=256)
    args = parser.parse_args(argv)
    try:
        if args.updates < TIMED.stop:
            raise SflError(f"--updates must be at least {TIMED.stop}")
        example = load_example(args.jaxued_repo)
    except SflError as error:
        parser.exit(1, f"error: {error}\n")
    update_ours, state_ours, config = ours(args.num_envs, args.num_steps)
    update_theirs, state_theirs = theirs(example, config)
    times = {"ours": [], "JaxUED maze_dr.py": []}
    for _ in range(args.updates):
        seconds, state_ours = timed(update_ours, state_ours)
        times["ours"].append(seconds)
        seconds, state_theirs = timed(update_theirs, state_theirs)
        times["JaxUED maze_dr.py"].append(seconds)

    steps = args.num_envs * args.num_steps
    ppo = config["ppo"]
    print(f"Minigrid DR, paper network (conv 16 + LSTM 256), {args.num_envs} envs x {args.num_steps} steps, "
          f"{ppo['epochs']} epochs x {ppo['minibatches']} minibatches; median of updates 3-7", file=sys.stderr)
    print(f"{'trainer':<20} {'median s':>9} {'steps/s':>9}  per update (s)")
    rates = {}
    for name, seconds in times.items():
        median = statistics.median(seconds[TIMED])
        rates[name] = steps / median
        print(f"{name:<20} {median:>9.3f} {rates[name]:>9,.0f}  {' '.join(f'{s:.2f}' for s in seconds)}")
    print(f"ratio (ours / JaxUED): {rates['ours'] / rates['JaxUED maze_dr.py']:.2f}x")


if __name__ == "__main__":
    main()
