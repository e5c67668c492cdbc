"""Random-action environment throughput: ours against the reference implementation, in the same run;
and JaxNav's LiDAR against exact geometry.

    python benchmarks/bench_envs.py [--envs minigrid,jaxnav,jaxnav-multi] [--batches 1,64,1024,4096]
                                    [--repeats 3] [--min-time 0.5] [--lidar | --no-lidar] [--poses 1000]

References (`pip install -e .[bench]`):
- minigrid: JaxUED's `Maze`, with auto-replay (the same level again) and auto-reset (a fresh random
  level, 60 walls).
- jaxnav (1 robot), jaxnav-multi (4 robots): JaxMARL's `JaxNav`, configured with every paper §3 and Appendix A
  constant explicitly (its defaults changed in 2025), with auto-reset (ours: `rollout.step(...,
  restart="reset")`, theirs: `step`, which resets to a fresh random level) and without restarts (ours:
  `env.step` vmapped, theirs: `step_env`). Actions: uniform in [0, max_v] x [-max_w, max_w] per robot,
  the same for both.

Steps per second count environment steps (one step of one environment, all its robots), best of
`repeats` timed runs of at least `min-time` seconds each, ours and theirs interleaved so that load from
other processes hits both alike.

The LiDAR comparison (jaxnav suites, or `--lidar`): random 11x11 maps from our level sampler, robots on
random free cells (at least half a robot side from the cell's edges) with random headings; each
implementation's readings are compared with the exact float64 ranges (benchmarks/lidar_reference.py)
at its own beam angles (ours: -π + 2πk/200; JaxMARL's: linspace(-π, π, 200)), against the 0.06 m
tolerance of paper §3 and Appendix A.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from sfl_cli import envs, rollout

jax.tree_map = getattr(jax, "tree_map", jax.tree_util.tree_map)  # jaxued and jaxmarl predate its removal
# jaxmarl's JaxNav scatters int32 into a bool array; JAX only warns about it so far
warnings.filterwarnings("ignore", message="scatter inputs have incompatible types", category=FutureWarning)
sys.path.insert(0, str(Path(__file__).resolve().parent))
from lidar_reference import exact_ranges

NO_RESTART = "none"
LIDAR_TOLERANCE = 0.06  # metres, paper §3 and Appendix A

# paper §3 and Appendix A, written out rather than read from our defaults, so that both implementations are pinned to
# the spec (and ours is checked against it below).
JAXNAV_PAPER = {
    "height": 11, "width": 11, "fill": 0.6, "num_beams": 200, "max_range": 6.0, "min_range": 0.0,
    "range_resolution": 0.05, "dt": 0.1, "max_steps": 500, "max_v": 1.0, "max_w": 0.6, "max_v_acc": 1.0,
    "max_w_acc": 1.0, "robot_side": 0.5, "goal_radius": 0.3, "progress_weight": 0.25, "goal_reward": 4.0,
    "collision_reward": -4.0, "time_reward": -0.01, "lidar_reward": -0.1, "lidar_threshold": 0.4, "team_lambda": 0.5,
}
JAXNAV_AGENTS = {"jaxnav": 1, "jaxnav-multi": 4}
SPAWN_RADIUS = 0.3  # JaxMARL's `rad`: spawn clearance, and the LiDAR penalty is at lidar_thresh + rad


# --- timing ----------------------------------------------------------------------------------------
def checksum(tree):
    """A float32 sum over every leaf: consuming the observations and rewards keeps XLA from removing
    the work that produces them (the LiDAR, for JaxNav) as dead code."""
    return sum(jnp.sum(leaf.astype(jnp.float32)) for leaf in jax.tree.leaves(tree))


class Runner:
    """A batched `step(key, carry, actions) -> (carry, done, outputs)` with random actions from
    `sample_actions(key, batch)`, run for a traced number of steps in one jitted loop; `outputs` (the
    observations and rewards) are reduced into a checksum so that they are really computed."""

    def __init__(self, init, step, sample_actions, batch: int):
        self.batch = batch
        self.carry = jax.block_until_ready(jax.jit(lambda key: init(key, batch))(jax.random.PRNGKey(0)))
        self.calls = 0

        @jax.jit
        def run(key, carry, n):
            def body(i, loop):
                carry, episodes, total = loop
                key_action, key_step = jax.random.split(jax.random.fold_in(key, i))
                carry, done, outputs = step(key_step, carry, sample_actions(key_action, batch))
                return carry, episodes + jnp.sum(done, dtype=jnp.int32), total + checksum(outputs)

            carry, episodes, total = jax.lax.fori_loop(0, n, body, (carry, jnp.int32(0), jnp.float32(0)))
            return carry, (episodes, total)

        self._run = run
        self.time(1)  # compile

    def time(self, n: int) -> float:
        """Seconds for n steps, continuing from the previous call's state (so episodes are mid-way)."""
        self.calls += 1
        start = time.perf_counter()
        self.carry, _ = jax.block_until_ready(self._run(jax.random.PRNGKey(self.calls), self.carry, jnp.int32(n)))
        return time.perf_counter() - start

    def calibrate(self, min_time: float) -> int:
        """The number of steps that takes about `min_time`."""
        n, elapsed = 1, self.time(1)
        while elapsed < min_time / 8 and n < 2**24:
            n *= 8
            elapsed = self.time(n)
        return max(1, math.ceil(n * min_time / max(elapsed, 1e-9)))


def compare_rates(ours, theirs, batch: int, repeats: int, min_time: float) -> tuple[float, float]:
    """Steps per second (best of `repeats`) of ours and theirs, timed alternately."""
    runners = [Runner(*ours, batch=batch), Runner(*theirs, batch=batch)]
    counts = [runner.calibrate(min_time) for runner in runners]
    best = [float("inf"), float("inf")]
    for _ in range(repeats):
        for i, (runner, n) in enumerate(zip(runners, counts)):
            best[i] = min(best[i], runner.time(n) / n)
    return batch / best[0], batch / best[1]


def randint_actions(num_actions: int):
    return lambda key, batch: jax.random.randint(key, (batch,), 0, num_actions)


def box_actions(num_agents: int, max_v: float, max_w: float):
    """float32 [batch, A, 2]: (v, w) uniform in [0, max_v] x [-max_w, max_w]."""
    low, high = jnp.array([0.0, -max_w]), jnp.array([max_v, max_w])
    return lambda key, batch: jax.random.uniform(key, (batch, num_agents, 2), minval=low, maxval=high)


# --- Minigrid -------------------------------------------------------------------------------------
def ours_minigrid(restart: str):
    env = envs.make("minigrid")
    params = env.default_params

    def init(key, batch):
        levels = jax.vmap(env.sample_level, (0, None))(jax.random.split(key, batch), params)
        return rollout.start(env, params, key, levels)[1]

    def step(key, carry, actions):
        obs, carry, reward, done, _ = rollout.step(env, params, key, carry, actions, restart)
        return carry, done, (obs, reward)

    return init, step, randint_actions(7)


def jaxued_minigrid(restart: str):
    from jaxued.environments.maze import Maze, make_level_generator
    from jaxued.wrappers import AutoReplayWrapper, AutoResetWrapper

    sample_level = make_level_generator(13, 13, 60)
    maze = Maze(max_height=13, max_width=13, agent_view_size=5, normalize_obs=False)
    env = AutoReplayWrapper(maze) if restart == rollout.REPLAY else AutoResetWrapper(maze, sample_level)
    params = env.default_params

    def init(key, batch):
        keys = jax.random.split(key, batch)
        return jax.vmap(lambda k: env.reset_to_level(k, sample_level(k), params)[1])(keys)

    def step(key, carry, actions):
        keys = jax.random.split(key, actions.shape[0])
        obs, carry, reward, done, _ = jax.vmap(lambda k, c, a: env.step(k, c, a, params))(keys, carry, actions)
        return carry, done, (obs, reward)

    return init, step, randint_actions(7)


# --- JaxNav ---------------------------------------------------------------------------------------
def ours_jaxnav_env(name: str):
    env = envs.make(name)
    params = env.default_params
    mismatch = {k: (getattr(params, k, "missing"), v) for k, v in JAXNAV_PAPER.items() if getattr(params, k, None) != v}
    if params.num_agents != JAXNAV_AGENTS[name] or mismatch:
        raise SystemExit(f"our {name} defaults differ from the paper §3 and Appendix A (ours, spec): {mismatch}")
    return env, params


def ours_step_functions(env, params, sample_levels, restart: str):
    """(init, step) of our env for the timing loop: through `rollout.step` with `restart`, or the bare
    vmapped `env.step` when `restart` is NO_RESTART. `sample_levels(key, batch)` gives the levels."""

    def init(key, batch):
        carry = rollout.start(env, params, key, sample_levels(key, batch))[1]
        return carry if restart != NO_RESTART else carry.state

    if restart != NO_RESTART:
        def step(key, carry, actions):
            obs, carry, reward, done, _ = rollout.step(env, params, key, carry, actions, restart)
            return carry, done, (obs, reward)
    else:
        def step(key, state, actions):
            keys = jax.random.split(key, actions.shape[0])
            obs, state, reward, done, _ = jax.vmap(env.step, (0, 0, 0, None))(keys, state, actions, params)
            return state, done, (obs, reward)

    return init, step


def ours_jaxnav(name: str):
    def make(restart: str):
        env, params = ours_jaxnav_env(name)

        sample = lambda key, batch: jax.vmap(env.sample_level, (0, None))(jax.random.split(key, batch), params)
        init, step = ours_step_functions(env, params, sample, restart)
        return init, step, box_actions(params.num_agents, params.max_v, params.max_w)

    return make


def jaxmarl_config(num_agents: int) -> dict:
    """Every JaxMARL JaxNav constructor argument, set to paper §3 and Appendix A (the paper's configuration)."""
    s = JAXNAV_PAPER
    half = s["robot_side"] / 2
    return {
        "num_agents": num_agents,
        "act_type": "Continuous",
        "normalise_obs": True,
        "rad": SPAWN_RADIUS,
        "evaporating": False,  # collided robots freeze, arrived robots keep moving
        "map_id": "Grid-Rand-Poly",  # square (polygon) robots on a random grid
        "map_params": {
            "map_size": (s["width"], s["height"]),
            "fill": s["fill"],  # obstacle count uniform in {0 .. floor(fill * 81) - 1}
            "cell_size": 1.0,
            "sample_test_case_type": "grid",  # starts and goals on free cell centres
            "valid_path_check": False,  # training levels are not restricted to solvable ones
            "agent_coords": jnp.array([[-half, -half], [-half, half], [half, half], [half, -half]]),
        },
        "lidar_num_beams": s["num_beams"],
        "lidar_range_resolution": s["range_resolution"],
        "lidar_max_range": s["max_range"],
        "lidar_min_range": s["min_range"],
        "lidar_angle_factor": 1.0,  # beams over the full circle
        "min_v": 0.0,
        "max_v": s["max_v"],
        "max_v_acc": s["max_v_acc"],
        "max_w": s["max_w"],
        "max_w_acc": s["max_w_acc"],
        "max_steps": s["max_steps"],
        "dt": s["dt"],
        "fixed_lambda": True,
        "rew_lambda": s["team_lambda"],
        "lambda_range": [s["team_lambda"], s["team_lambda"]],  # unused with fixed_lambda
        "goal_radius": s["goal_radius"],
        "goal_rew": s["goal_reward"],
        "weight_g": s["progress_weight"],
        "lim_w": s["max_w"],  # the angular-speed penalty is off (weight_w 0)
        "weight_w": 0.0,
        "dt_rew": s["time_reward"],
        "coll_rew": s["collision_reward"],
        "lidar_thresh": round(s["lidar_threshold"] - SPAWN_RADIUS, 9),  # penalised at ranges <= lidar_thresh + rad
        "lidar_rew": s["lidar_reward"],
        "do_sep_reward": False,
        "share_only_sparse": False,
        "info_by_agent": True,
    }


_JAXMARL_ENVS: dict[int, object] = {}


def jaxmarl_env(num_agents: int):
    if num_agents not in _JAXMARL_ENVS:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            from jaxmarl.environments.jaxnav import JaxNav

            config = jaxmarl_config(num_agents)
            env = JaxNav(**config)
        m = env.map_obj
        print(f"JaxMARL JaxNav, {num_agents} agent(s): "
              + ", ".join(f"{k}={v}" for k, v in config.items() if k != "map_params")
              + ", map_params: " + ", ".join(f"{k}={np.asarray(v).tolist() if k == 'agent_coords' else v}"
                                             for k, v in config["map_params"].items()))
        clutter, robot = int(m.n_clutter), np.ptp(np.asarray(m.agent_coords), axis=0).tolist()
        first, last = float(env.lidar_angles[0]), float(env.lidar_angles[-1])
        print(f"  resolved: map {m.width}x{m.height}, n_clutter {clutter} (walls in 0..{clutter - 1}), "
              f"sampler {m.sample_test_case_type.name}, robot {robot} m, "
              f"{env.lidar_num_beams} beams over [{first:.4f}, {last:.4f}], "
              f"{len(env.lidar_ranges)} range samples per beam, goal radius {env.goal_radius}, "
              f"LiDAR penalty at <= {env.lidar_thresh + env.rad:.2f} m, λ {env.rew_lambda}", flush=True)
        _JAXMARL_ENVS[num_agents] = env
    return _JAXMARL_ENVS[num_agents]


def jaxmarl_jaxnav(name: str):
    num_agents = JAXNAV_AGENTS[name]

    def make(restart: str):
        env = jaxmarl_env(num_agents)
        step_fn = env.step if restart == rollout.RESET else env.step_env  # step auto-resets, step_env not

        def init(key, batch):
            return jax.vmap(env.reset)(jax.random.split(key, batch))[1]

        def step(key, state, actions):
            keys = jax.random.split(key, actions.shape[0])
            per_agent = {agent: actions[:, i] for i, agent in enumerate(env.agents)}
            obs, state, reward, dones, _ = jax.vmap(step_fn)(keys, state, per_agent)
            return state, dones["__all__"], (obs, reward)

        return init, step, box_actions(num_agents, JAXNAV_PAPER["max_v"], JAXNAV_PAPER["max_w"])

    return make


# --- LiDAR against exact geometry -------------------------------------------------------------------
def random_poses(num_poses: int, num_agents: int, seed: int = 0):
    """Maps from our sampler; robots on distinct free cells, at least half a side from the cell's
    edges and with disjoint circumcircles (so no robot is inside another); headings in [-π, π)."""
    env, params = ours_jaxnav_env("jaxnav")
    keys = jax.random.split(jax.random.PRNGKey(seed), num_poses)
    occupancy = np.asarray(jax.vmap(env.sample_level, (0, None))(keys, params).occupancy)
    rng = np.random.default_rng(seed)
    half = params.robot_side / 2
    maps, positions, headings = [], [], []
    for occ in occupancy:
        free = np.argwhere(~occ)[:, ::-1]  # (x, y)
        if len(free) < num_agents:
            continue
        for _ in range(100):
            cells = free[rng.choice(len(free), num_agents, replace=False)]
            pos = cells + rng.uniform(half, 1 - half, (num_agents, 2))
            gaps = np.linalg.norm(pos[:, None] - pos[None], axis=-1) + np.eye(num_agents) * 9
            if gaps.min() > 2 * half * math.sqrt(2):
                break
        else:
            continue
        maps.append(occ)
        positions.append(pos)
        headings.append(rng.uniform(-np.pi, np.pi, num_agents))
    return np.stack(maps), np.stack(positions), np.stack(headings)


def our_scans(occupancy, pos, theta):
    from sfl_cli.envs.jaxnav import lidar

    _, params = ours_jaxnav_env("jaxnav")
    params = params.replace(num_agents=pos.shape[1])
    active = jnp.ones(pos.shape[1], bool)
    scan = jax.jit(jax.vmap(lambda o, p, t: lidar.scan(o, p, t, active, params)))
    return np.asarray(scan(jnp.asarray(occupancy), jnp.asarray(pos, jnp.float32), jnp.asarray(theta, jnp.float32)))


def jaxmarl_scans(occupancy, pos, theta):
    from jaxmarl.environments.jaxnav.jaxnav_env import State

    env = jaxmarl_env(pos.shape[1])
    n, a = pos.shape[:2]
    states = State(
        pos=jnp.asarray(pos, jnp.float32), theta=jnp.asarray(theta, jnp.float32), vel=jnp.zeros((n, a, 2)),
        done=jnp.zeros((n, a), bool), term=jnp.zeros((n, a), bool), goal_reached=jnp.zeros((n, a), bool),
        move_term=jnp.zeros((n, a), bool), step=jnp.zeros(n, jnp.int32), ep_done=jnp.zeros(n, bool),
        goal=jnp.asarray(pos, jnp.float32), map_data=jnp.asarray(occupancy, jnp.int32),
        rew_lambda=jnp.full(n, env.rew_lambda),
    )
    obs = jax.jit(jax.vmap(env._get_obs))(states)  # [n, A, 205], normalised
    return np.asarray(env.unnormalise_lidar(obs[..., : env.lidar_num_beams]))


def lidar_comparison(num_poses: int) -> None:
    from sfl_cli.envs.jaxnav import lidar

    s = JAXNAV_PAPER
    for num_agents in (1, 4):
        jaxmarl_env(num_agents)  # its configuration, printed once, before the table
    print(f"\nLiDAR vs exact geometry (float64 brute force), {s['num_beams']} beams, max range {s['max_range']} m, "
          f"tolerance {LIDAR_TOLERANCE} m; a pose is one robot's scan")
    print(f"{'robots':>6} {'implementation':<16} {'poses':>6} {'poses off':>10} {'beams off':>10} {'max error':>10} "
          f"{'mean |error|':>12} {'worst too long':>14}")
    angle_sets = {
        "ours": (our_scans, lidar.beam_angles(s["num_beams"]).astype(np.float64)),
        "JaxMARL": (jaxmarl_scans, np.linspace(-np.pi, np.pi, s["num_beams"])),
    }
    for num_agents in (1, 4):
        occupancy, pos, theta = random_poses(num_poses, num_agents)
        for name, (scans, angles) in angle_sets.items():
            readings = scans(occupancy, pos, theta).astype(np.float64)
            exact = np.stack([exact_ranges(o, p, t, angles, s["robot_side"] / 2, s["max_range"])
                              for o, p, t in zip(occupancy, pos, theta)])
            error = readings - exact  # [maps, A, B]
            off = np.abs(error) > LIDAR_TOLERANCE
            print(f"{num_agents:>6} {name:<16} {off.shape[0] * num_agents:>6} {off.any(-1).mean():>10.2%} "
                  f"{off.mean():>10.3%} {np.abs(error).max():>9.3f}m {np.abs(error).mean():>11.4f}m "
                  f"{max(error.max(), 0.0):>13.3f}m", flush=True)


# --- main -----------------------------------------------------------------------------------------
SUITES = {  # name -> (ours, reference, reference name, restart modes)
    "minigrid": (ours_minigrid, jaxued_minigrid, "JaxUED Maze", (rollout.REPLAY, rollout.RESET)),
    "jaxnav": (ours_jaxnav("jaxnav"), jaxmarl_jaxnav("jaxnav"), "JaxMARL JaxNav (1 agent)",
               (rollout.RESET, NO_RESTART)),
    "jaxnav-multi": (ours_jaxnav("jaxnav-multi"), jaxmarl_jaxnav("jaxnav-multi"), "JaxMARL JaxNav (4 agents)",
                     (rollout.RESET, NO_RESTART)),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batches", default="1,64,1024,4096")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--min-time", type=float, default=0.5, help="seconds per timed run (at least one step)")
    parser.add_argument("--envs", default=",".join(SUITES), help=f"comma-separated, of: {', '.join(SUITES)}")
    parser.add_argument("--lidar", action=argparse.BooleanOptionalAction, default=None,
                        help="compare JaxNav LiDAR readings with exact geometry (default: with a jaxnav suite)")
    parser.add_argument("--poses", type=int, default=1000, help="random maps for the LiDAR comparison")
    args = parser.parse_args()
    batches = [int(b) for b in args.batches.split(",")]
    names = [name for name in args.envs.split(",") if name]
    unknown = [name for name in names if name not in SUITES]
    if unknown:
        parser.error(f"unknown env(s) {', '.join(unknown)}; choose from {', '.join(SUITES)}")
    print(f"jax {jax.__version__} on {jax.devices()[0].platform} ({jax.device_count()} device(s))")
    for name in names:
        if name.startswith("jaxnav"):
            jaxmarl_env(JAXNAV_AGENTS[name])  # prints its configuration before the table
    print(f"{'env':<13} {'restart':<8} {'batch':>6} {'ours steps/s':>14} {'reference steps/s':>18} {'ratio':>8}")
    references = []
    for name in names:
        ours, reference, reference_name, restarts = SUITES[name]
        references.append(f"{name}: {reference_name}")
        for restart in restarts:
            for batch in batches:
                our_rate, their_rate = compare_rates(ours(restart), reference(restart), batch, args.repeats,
                                                     args.min_time)
                print(f"{name:<13} {restart:<8} {batch:>6} {our_rate:>14,.0f} {their_rate:>18,.0f} "
                      f"{our_rate / their_rate:>7.2f}x", flush=True)
    print("reference: " + "; ".join(references))
    if args.lidar or (args.lidar is None and any(name.startswith("jaxnav") for name in names)):
        lidar_comparison(args.poses)


if __name__ == "__main__":
    main()
