"""XLand meta-RL (paper §7.4 and Appendix B; paper Appendix C): trials (the recurrent state and the previous action and reward carried
across a trial's episodes), chunked meta-updates, the XLand network and presets, and `sfl train` (dr, plr,
sfl) and `sfl cvar` end to end.

Trial semantics are checked on a toy meta-RL env with scripted policies (hand-worked answers, compiled in
a second). An xminigrid training program compiles for ~50 CPU-seconds, so the tiny runs are made once
(session fixture) and the other checks reuse their compiled trainer (`train.trainer_for`) and evaluator;
the default suite trains DR, and PLR and SFL are in the slow tier (`python -m pytest -m slow`)."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pyarrow.parquet as pq
import pytest
from flax import struct
from xminigrid.core import constants as xminigrid_constants

from sfl_cli import config as configuration
from sfl_cli import envs, levelsets, rollout, runs, train
from sfl_cli.agents import networks
from sfl_cli.envs import base
from sfl_cli.errors import SflError
from sfl_cli.evaluate import cvar, episodes


# --- a toy meta-RL env: episodes of `length` steps; the last step pays 1 and succeeds iff its action is 1 ---
@struct.dataclass
class ToyParams:
    max_steps: int = struct.field(pytree_node=False, default=16)


@struct.dataclass
class ToyLevel:
    length: jax.Array


@struct.dataclass
class ToyState:
    t: jax.Array
    length: jax.Array


class Toy(base.Environment):
    name = "toy"
    meta_rl = True
    Params = ToyParams
    Level = ToyLevel

    def reset_to_level(self, key, level, params):
        return jnp.float32(0), ToyState(t=jnp.int32(0), length=level.length)

    def step(self, key, state, action, params):
        t = state.t + 1
        done = t >= state.length
        success = done & (action == 1)
        return t.astype(jnp.float32), ToyState(t=t, length=state.length), success.astype(jnp.float32), done, {
            "success": success}


class ToyEpisodic(Toy):
    meta_rl = False


def scripted(choose):
    """A policy whose hidden state counts the steps since it was last zeroed; it acts
    `choose(hidden, obs, key)` and reports the count as its value."""

    def policy(net_params, hidden, obs, resets, key):
        hidden = jnp.where(resets, 0, hidden) + 1
        zeros = jnp.zeros(resets.shape + (1,))
        return hidden, choose(hidden, obs, key).astype(jnp.int32), zeros, hidden[:, None].astype(jnp.float32)

    return policy


ALTERNATE = scripted(lambda hidden, obs, key: hidden % 2)  # 1, 0, 1, ... since the last zeroing
ZEROS = lambda batch: jnp.zeros(batch, jnp.int32)


@pytest.mark.parametrize("env_class", [Toy, ToyEpisodic])
def test_a_trial_keeps_the_hidden_state_and_shows_the_last_action_and_reward(env_class):
    env = env_class()
    params = env.default_params
    levels = ToyLevel(length=jnp.array([3, 4], jnp.int32))
    start = rollout.begin(env, params, jax.random.PRNGKey(0), levels, ZEROS, 1)
    collect = jax.jit(lambda start: rollout.collect(env, params, ALTERNATE, None, jax.random.PRNGKey(1), start, 10))
    _, trajectory = collect(start)
    dones = np.asarray(trajectory.dones)
    np.testing.assert_array_equal(dones[:, 0], np.arange(1, 11) % 3 == 0)  # length 3: steps 3, 6, 9 end
    seen = np.asarray(trajectory.values[..., 0])
    if env.meta_rl:  # zeroed at the trial's start only: the count runs on across episode ends
        np.testing.assert_array_equal(np.asarray(trajectory.resets), np.arange(10)[:, None] == np.zeros((1, 2)))
        np.testing.assert_array_equal(seen, np.stack([np.arange(1, 11)] * 2, axis=1))
        obs, actions, rewards = trajectory.obs, np.asarray(trajectory.actions), np.asarray(trajectory.rewards[..., 0])
        np.testing.assert_array_equal(np.asarray(obs.prev_action), np.concatenate([[[0, 0]], actions[:-1]]))
        np.testing.assert_array_equal(np.asarray(obs.prev_reward), np.concatenate([[[0, 0]], rewards[:-1]]))
        # Env 0's first episode ends at step 3 with action 1 (count 3): the next episode's first observation
        # comes with reward 1, and env 0 then fails its second episode (count 6, action 0).
        assert rewards[2, 0] == 1 and obs.prev_reward[3, 0] == 1 and obs.obs[3, 0] == 0 and rewards[5, 0] == 0
    else:  # every episode starts afresh, and the policy sees the env's observation only
        np.testing.assert_array_equal(np.asarray(trajectory.resets[1:]), dones[:-1])
        np.testing.assert_array_equal(seen[:, 0], [1, 2, 3] * 3 + [1])
        assert not isinstance(trajectory.obs, rollout.TrialObs)


@pytest.mark.parametrize("choose,success", [
    (lambda hidden, obs, key: hidden > 3, [0, 1, 1]),  # acts 1 from its 4th step on: needs the count kept
    (lambda hidden, obs, key: 1 - obs.prev_action, [1, 0, 1]),  # alternates across restarts: 101|010|101
])
def test_evaluation_trials_run_every_episode_to_completion(choose, success):
    env = Toy()
    params = env.default_params
    levels = ToyLevel(length=jnp.array([3, 5], jnp.int32))
    run = jax.jit(lambda keys: rollout.complete_trials(env, params, scripted(choose), None, keys, levels, ZEROS, 3,
                                                       params.max_steps))
    won, returns, steps = run(jax.random.split(jax.random.PRNGKey(0), 2))
    np.testing.assert_array_equal(np.asarray(won[0]), np.array(success, bool))
    np.testing.assert_array_equal(np.asarray(returns[0]), success)  # reward 1 on a success, else 0
    assert int(steps) == 15  # the longer trial: 3 episodes of 5 steps


def test_a_levels_trial_does_not_depend_on_its_batch():
    env = Toy()
    params = env.default_params
    coin = scripted(lambda hidden, obs, key: jax.random.bernoulli(key, 0.5, hidden.shape))
    run = jax.jit(lambda levels, ids: rollout.level_trials(env, params, coin, None, jax.random.PRNGKey(3), levels, ids,
                                                           ZEROS, 8))
    lengths, ids = jnp.array([2, 3, 4], jnp.int32), jnp.array([10, 11, 12], jnp.uint32)
    arrived, active, _ = run(ToyLevel(length=lengths), ids)
    moved, _, _ = run(ToyLevel(length=lengths[::-1]), ids[::-1])
    np.testing.assert_array_equal(np.asarray(arrived), np.asarray(moved)[::-1])
    assert np.all(np.asarray(active) == 1) and 0 < np.asarray(arrived).mean() < 1


def test_a_trials_return_runs_on_across_its_episodes():
    """γ = 0.5, λ = 1, V = 0, rewards 0, 1, 0, the episode ends at step 2, V after the rollout = 2."""
    ones = jnp.ones((3, 1, 1), bool)
    trajectory = rollout.Trajectory(obs=None, actions=None, log_probs=None, values=jnp.zeros((3, 1, 1)),
                                    rewards=jnp.array([0.0, 1.0, 0.0]).reshape(3, 1, 1),
                                    dones=jnp.array([[False], [True], [False]]), resets=None, masks=ones, success=ones)
    final = rollout.RolloutState(obs=None, carry=None, hidden=None, resets=None, finished=jnp.zeros((1, 1), bool))
    last_value = jnp.full((1, 1), 2.0)
    _, episodic, _ = train.agent_advantages(trajectory, final, last_value, 0.5, 1.0)
    _, trial, _ = train.agent_advantages(trajectory, final, last_value, 0.5, 1.0, trial_return=True)
    np.testing.assert_allclose(np.asarray(episodic).ravel(), [0.5, 1.0, 1.0])
    np.testing.assert_allclose(np.asarray(trial).ravel(), [0.75, 1.5, 1.0])


def test_presets_hold_the_published_xland_settings():
    paper = configuration.resolve("xland", "sfl")
    assert paper["ppo"] == {"num_envs": 8192, "num_steps": 4096, "chunk_steps": 32, "updates": 298, "epochs": 1,
                            "minibatches": 16, "lr": 1e-3, "adam_eps": 1e-8, "anneal_lr": True,
                            "anneal_on": "optimizer_steps", "clip_eps": 0.2, "gamma": 0.99, "gae_lambda": 0.95, "ent_coef": 0.01, "vf_coef": 0.5, "max_grad_norm": 0.5}
    assert paper["network"] == {"embed_size": 16, "gru_size": 1024, "head_size": 256}
    assert (paper["sfl"]["num_levels"], paper["sfl"]["rollout_steps"], paper["sfl"]["refresh_every"],
            paper["sfl"]["buffer_size"], paper["sfl"]["buffer_fraction"]) == (40000, 5070, 1, 8192, 1.0)
    assert configuration.resolve("xland", "sfl", "paper-table")["sfl"]["refresh_every"] == 4
    plr = configuration.resolve("xland", "plr")["plr"]
    assert (plr["capacity"], plr["replay_prob"], plr["prioritization"], plr["temperature"], plr["score"]) == (
        40000, 0.95, "rank", 1.0, "maxmc")
    cpu = configuration.resolve("xland", "dr", "cpu")
    assert cpu["ppo"]["num_steps"] % cpu["ppo"]["chunk_steps"] == 0 and cpu["network"]["gru_size"] == 64
    assert configuration.resolve("minigrid", "dr")["ppo"]["chunk_steps"] is None
    assert configuration.resolve("minigrid", "dr", overrides={"ppo.chunk_steps": "64"})["ppo"]["chunk_steps"] == 64
    assert configuration.resolve("xland", "dr", overrides={"ppo.chunk_steps": "null"})["ppo"]["chunk_steps"] is None


@pytest.mark.parametrize("method,message", [("accel", "rulesets have no editor"),
                                            ("perfect-regret", "no solvability check"),
                                            ("robust-plr", "use dr, plr, sfl")])
def test_methods_without_xland_support_say_why(run_cli, tmp_path, method, message):
    code, out, err = run_cli("train", "--env", "xland", "--method", method, "--out", tmp_path / "r")
    assert code == 1 and out == "" and message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "r").exists()
    with pytest.raises(SflError, match="positive divisor of ppo.num_steps"):
        configuration.resolve("xland", "dr", overrides={"ppo.chunk_steps": "30"})


# --- end to end: tiny runs through `sfl train`, shared by the tests below --------------------------------------
# Meta-rollouts of 64 steps in 4 chunks of 16, with 24-step episodes: an episode spans chunks, so episodes
# complete only if the envs' state carries from chunk to chunk.
TINY = {"env.params.max_steps": "24", "ppo.num_envs": "8", "ppo.num_steps": "64", "ppo.chunk_steps": "16",
        "ppo.updates": "2", "ppo.minibatches": "2", "network.embed_size": "4", "network.gru_size": "16",
        "network.head_size": "16", "sfl.num_levels": "16", "sfl.score_batch": "16", "sfl.buffer_size": "8",
        "sfl.rollout_steps": "48", "plr.capacity": "16", "run.checkpoint_every": "1"}
CHUNKS, MINIBATCHES = 4, 2


def tiny(method):
    sections = set(configuration.preset("xland", method, "cpu"))
    return {k: v for k, v in TINY.items() if k.startswith("env.") or k.split(".")[0] in sections}


@pytest.fixture(scope="session")
def xland_runs(tmp_path_factory):
    """`run(method)`: the run directory of a tiny `sfl train --env xland --method METHOD`, trained on first use."""
    from sfl_cli.cli import main

    root, done = tmp_path_factory.mktemp("xland-runs"), {}

    def run(method):
        if method not in done:
            sets = [arg for key, value in tiny(method).items() for arg in ("--set", f"{key}={value}")]
            with pytest.raises(SystemExit) as exit_:
                main(["train", "--env", "xland", "--method", method, "--preset", "cpu", *sets, "--out",
                      str(root / method), "--json"])
            assert exit_.value.code == 0
            done[method] = root / method
        return done[method]

    return run


# The default suite trains (and evaluates) DR; PLR and SFL (update and refresh programs) are in the slow tier.
@pytest.mark.parametrize("method", ["dr", pytest.param("plr", marks=pytest.mark.slow),
                                    pytest.param("sfl", marks=pytest.mark.slow)])
def test_cli_trains_every_xland_method(xland_runs, method):
    run_dir = xland_runs(method)
    saved = runs.read_config(run_dir)
    assert saved["env"]["name"] == "xland" and saved["ppo"]["chunk_steps"] == 16
    metrics = runs.read_metrics(run_dir)
    assert [row["update"] for row in metrics] == [0, 1] and metrics[-1]["env_steps"] == 2 * 8 * 64
    for row in metrics:
        assert np.isfinite(row["loss"]) and np.isfinite(row["levels_num_rules"])
        assert row["episodes"] >= 8 * 2  # every env ends at least two 24-step episodes in its 64-step trial
    trained = train.load_run(run_dir)
    assert all(np.all(np.isfinite(leaf)) for leaf in jax.tree.leaves(trained.params[0]))
    if method != "dr":
        buffer = levelsets.read(run_dir / "buffer-seed-0.parquet", expected_env="xland")
        assert len(buffer) > 0 and {"score", "success_rate"} <= set(buffer.table.column_names)


def test_the_xland_network_sees_the_view_the_previous_action_and_the_reward(xland_runs):
    trained = train.load_run(xland_runs("dr"))  # trained parameters: an orthogonal initialiser compiles slowly
    module, params = trained.trainer.module, trained.params[0]
    view = jax.random.randint(jax.random.PRNGKey(0), (1, 2, 5, 5, 2), 0, 12).astype(jnp.uint8)
    obs = rollout.TrialObs(obs=view, prev_action=jnp.zeros((1, 2), jnp.int32), prev_reward=jnp.zeros((1, 2)))
    resets = jnp.ones((1, 2), bool)
    apply = jax.jit(lambda obs: module.apply(params, module.initial_hidden(2), obs, resets))
    hidden, pi, value = apply(obs)
    assert hidden.shape == (2, 16) and pi.logits.shape == (1, 2, 6) and value.shape == (1, 2)
    assert (networks.XLAND_ACTIONS, networks.XLAND_TILES, networks.XLAND_COLOURS) == (
        xminigrid_constants.NUM_ACTIONS, xminigrid_constants.NUM_TILES, xminigrid_constants.NUM_COLORS)
    for changed in (obs.replace(prev_action=jnp.full((1, 2), 3, jnp.int32)), obs.replace(prev_reward=jnp.ones((1, 2))),
                    obs.replace(obs=view.at[..., 0].set(2))):
        assert not np.allclose(apply(changed)[0], hidden)
    # convs 16·3·4·4 + 9·4·4·3 + 4·5·4·4 = 1520 (2×2 kernels on 4 embedded channels),
    # GRU 3·(4·5 + 2 + 1 + 6)·6 = 522, actor 6·4 + 4·6 = 48, critic 6·4 + 4 = 28 -> 2118 MACs
    network = envs.env_class("xland").network
    assert network(embed_size=2, conv_features=(3, 4, 5), gru_size=6, head_size=4).flops_per_step() == 2 * 2118
    cpu = configuration.preset("xland", "dr", "cpu")["network"]
    assert network(**cpu).flops_per_step() < network().flops_per_step()


def test_a_meta_update_steps_ppo_once_per_chunk_and_the_schedule_counts_them(xland_runs):
    config = configuration.resolve("xland", "dr", "cpu", None, tiny("dr"))
    trainer = train.trainer_for(config)  # the compiled trainer of the dr run
    states = trainer.init(train.seed_keys(config))
    params = []
    for _ in range(3):  # the run's 2 meta-updates, then one past the end of the learning-rate schedule
        states, _ = trainer.update(states)
        params.append(jax.tree.leaves(states.train_state.params))
    assert int(states.train_state.step[0]) == 3 * CHUNKS * MINIBATCHES
    for ours, saved in zip(params[1], jax.tree.leaves(train.load_run(xland_runs("dr")).params[0]), strict=True):
        np.testing.assert_array_equal(ours[0], saved)  # the run's own program and seed
    assert not all(np.array_equal(a, b) for a, b in zip(params[0], params[1]))  # the 2nd meta-update still learns
    assert all(np.array_equal(a, b) for a, b in zip(params[1], params[2]))  # lr 0 once all 2 × 4 chunks are done


def test_cvar_on_rulesets_rolls_one_trial_per_level(xland_runs, run_cli, tmp_path):
    """On 8 of 16 shipped rulesets with the run's 24-step episode limit (so each trial is short)."""
    run_dir = xland_runs("dr")
    shipped = levelsets.read(levelsets.shipped_path("xland-10k.parquet")).head(16)
    path = levelsets.write(tmp_path / "rulesets.parquet", "xland", shipped.levels,
                           params=train.load_run(run_dir).trainer.env_params)
    code, out, err = run_cli("cvar", run_dir, "--levels", path, "--num-levels", 8, "--episodes", 3, "--json")
    assert code == 0, err
    report = json.loads(out)
    assert report["num_levels"] == 8 and report["episodes"] == 3
    assert list(report["runs"][0]["cvar"]) == [cvar.alpha_label(alpha) for alpha in cvar.default_alphas("xland")]
    (cached,) = (run_dir / "eval").glob("*-e3-seed0.parquet")
    table = pq.read_table(cached).to_pandas()
    assert set(table["pass"]) == {"A", "B"} and (table["pass"] == "A").sum() == 8
    assert np.allclose(table["success"] * 3, np.round(table["success"] * 3))  # the mean over a trial's 3 episodes
    # A level's trial depends on its key and ruleset only, not on where it sits in the batch.
    level_set = levelsets.read(path).head(8)
    trained = train.load_run(run_dir)
    backwards = np.arange(8)[::-1]
    success, _ = episodes.evaluate_levels(
        trained.trainer.module, trained.params[0], "xland", level_set.params,
        jax.tree.map(lambda x: np.asarray(x)[backwards], level_set.levels), level_set.column("level_id")[backwards],
        episodes.pass_key(0, "A"), 3)
    np.testing.assert_array_equal(success[::-1], table[table["pass"] == "A"]["success"].to_numpy())
