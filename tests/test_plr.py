"""PLR, Robust PLR, ACCEL, Robust ACCEL and Perfect Regret: presets, the curriculum steps against answers
worked out by hand, the trainer's gradient gating, and a tiny end-to-end run that saves the scored buffer.

A tiny training program costs ~30 s of compilation on a 2-core CPU, so one run (multi-agent JaxNav
Robust ACCEL through the CLI: new, replay and mutation updates, gradient gating) covers the trainer's
side; the curricula's steps are tested directly on Minigrid."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sfl_cli import config as configuration, curricula, envs, levelsets, runs, train
from sfl_cli.curricula import scores
from sfl_cli.curricula.accel import ACCEL
from sfl_cli.curricula.perfect_regret import PerfectRegret
from sfl_cli.curricula.plr import MUTATE, NEW, PLR, REPLAY
from sfl_cli.errors import SflError
from train_support import TINY, TINY_NETWORK

# A 4-level buffer that the first 4-env update fills: the episode limit equals the 8-step rollout, so
# every env completes an episode and gets a finite score.
TINY_PLR = {"plr.capacity": "4", "env.params.max_steps": "8"}
CLI_SCORE = "l1"


def tiny_overrides(env, method, **extra):
    sections = set(configuration.preset(env, method, "cpu"))
    overrides = {**TINY, **TINY_NETWORK[env], **TINY_PLR, **{k: str(v) for k, v in extra.items()}}
    return {k: v for k, v in overrides.items() if k.startswith("env.") or k.split(".")[0] in sections}


def tiny_config(env, method, **extra):
    return configuration.resolve(env, method, "cpu", None, tiny_overrides(env, method, **extra))


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    """A tiny multi-agent JaxNav Robust ACCEL run through `sfl train` with a chosen score."""
    from sfl_cli.cli import main

    run_dir = tmp_path_factory.mktemp("plr-runs") / "jaxnav-multi-robust-accel"
    sets = [arg for key, value in tiny_overrides("jaxnav-multi", "robust-accel").items()
            for arg in ("--set", f"{key}={value}")]
    with pytest.raises(SystemExit) as exit_:
        main(["train", "--env", "jaxnav-multi", "--method", "robust-accel", "--score", CLI_SCORE, "--preset", "cpu",
              *sets, "--out", str(run_dir), "--json"])
    assert exit_.value.code == 0
    return run_dir


def test_cli_trains_and_saves_the_scored_buffer(cli_run):
    saved = runs.read_config(cli_run)
    assert saved["plr"]["score"] == CLI_SCORE and saved["plr"]["capacity"] == 4 and saved["accel"]["num_edits"] == 20
    metrics = runs.read_metrics(cli_run)
    assert [row["update"] for row in metrics] == [0, 1, 2, 3]
    assert all(np.isfinite(row["mean_return"]) for row in metrics)
    assert all(np.isfinite(row["loss"]) == (row["replay_fraction"] == 1) for row in metrics)  # robust: replay only
    buffer = levelsets.read(cli_run / "buffer-seed-0.parquet", expected_env="jaxnav-multi")
    assert {"score", "max_return", "success_rate", "timestamp"} <= set(buffer.table.column_names)
    assert len(buffer) == 4 and np.all(np.isfinite(buffer.column("score")))  # the first update fills the 4 slots
    assert metrics[0]["buffer_size"] == 4 and metrics[0]["replay_fraction"] == 0  # nothing to replay at first
    for before, row in zip([None, *metrics], metrics):
        assert row["replay_fraction"] in (0, 1) and np.isfinite(row["buffer_score_mean"])
        assert row["buffer_score_max"] >= row["buffer_score_median"] and 0 <= row["buffer_success_mean"] <= 1
        assert 0 <= row["buffer_learnability_mean"] <= 0.25 * 4  # summed over the 4 robots
        if before is not None:  # the update after a replay edits its levels
            assert row["mutation_fraction"] == before["replay_fraction"]


def test_robust_accel_steps_only_on_replay_updates(cli_run):
    config = tiny_config("jaxnav-multi", "robust-accel", **{"plr.score": CLI_SCORE})  # the program of the run
    trainer = train.trainer_for(config)
    states = trainer.init(train.seed_keys(config))
    kinds = []
    for _ in range(8):
        before = states.train_state.params
        states, metrics = trainer.update(states)
        changed = any(not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(before),
                                                                jax.tree.leaves(states.train_state.params)))
        kind = "replay" if metrics["replay_fraction"][0] else "mutate" if metrics["mutation_fraction"][0] else "new"
        kinds.append(kind)
        assert changed == (kind == "replay"), kinds
        # a withheld step is not computed (one seed: the cond skips it) and logs no losses
        assert np.isfinite(metrics["loss"][0]) == (kind == "replay") and np.isnan(metrics["grad_norm"][0]) == (
            kind != "replay")
    assert {"new", "replay", "mutate"} <= set(kinds), kinds


def test_the_buffer_state_round_trips_through_a_checkpoint(cli_run, tmp_path):
    config = tiny_config("jaxnav-multi", "robust-accel", **{"plr.score": CLI_SCORE})  # the program of the run
    trainer = train.trainer_for(config)
    states = trainer.init(train.seed_keys(config))
    for _ in range(3):
        states, _ = trainer.update(states)
    runs.save_checkpoint(tmp_path, states, 3)
    restored, update, _ = runs.load_checkpoint(tmp_path, jax.device_get(trainer.init(train.seed_keys(config))))
    assert update == 3 and int(restored.curriculum.buffer.size[0]) == 4
    for a, b in zip(jax.tree.leaves(states.curriculum), jax.tree.leaves(restored.curriculum)):
        np.testing.assert_array_equal(a, b)  # -inf scores and R_max of empty slots included


@pytest.mark.parametrize("args,message", [
    (["--method", "dr", "--score", "pvl"], "--score does not apply to --method dr"),
    (["--method", "plr", "--score", "regret"], "unknown score 'regret'"),
    (["--method", "accel", "--set", "accel.num_edits=0"], "accel.num_edits must be at least 1"),
    (["--method", "plr", "--set", "plr.prioritization=best"], "plr.prioritization must be one of rank, topk"),
    (["--method", "plr", "--set", "plr.replay_prob=1.5"], "plr.replay_prob must be in [0, 1]"),
    (["--method", "robust-plr", "--set", "plr.temperature=0"], "plr.temperature must be positive"),
    (["--method", "dr", "--set", "plr.capacity=8"], "unknown config key 'plr.capacity'"),
])
def test_cli_rejects_bad_plr_settings(run_cli, tmp_path, args, message):
    code, out, err = run_cli("train", "--env", "minigrid", *args, "--out", tmp_path / "r")
    assert code == 1 and out == "" and message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "r").exists()


def test_presets_hold_the_published_and_the_paper_table_settings():
    published = dict(capacity=4000, replay_prob=0.5, staleness_coeff=0.3, minimum_fill_ratio=1.0,
                     prioritization="topk", temperature=1.0, topk_k=1, duplicate_check=False, score="maxmc")
    for env in [name for name in envs.names() if "accel" in curricula.supported(envs.env_class(name))]:
        for method in [name for name in curricula.names() if "plr" in curricula.curriculum_class(name).sections]:
            assert configuration.preset(env, method)["plr"] == published
        assert configuration.preset(env, "accel")["accel"] == {"num_edits": 20}
        cpu = configuration.preset(env, "accel", "cpu")
        assert cpu["plr"]["capacity"] == 256  # filled within the cpu run's first updates
        assert cpu["ppo"]["num_steps"] >= configuration.preset(env, "dr", "cpu")["ppo"]["num_steps"]
        assert cpu["ppo"]["num_steps"] >= envs.make(env, **cpu["env"]["params"]).default_params.max_steps
        assert "plr" not in configuration.preset(env, "dr") and "accel" not in configuration.preset(env, "plr")
    minigrid = configuration.preset("minigrid", "robust-accel", "paper-table")
    assert minigrid["plr"]["capacity"] == 8000 and minigrid["plr"]["prioritization"] == "rank"
    assert minigrid["plr"]["temperature"] == 1.0 and minigrid["accel"]["num_edits"] == 20
    for env in ("jaxnav", "jaxnav-multi"):
        table = configuration.preset(env, "accel", "paper-table")
        assert table["plr"]["capacity"] == 8000 and table["plr"]["prioritization"] == "rank" and table["accel"]["num_edits"] == 5
    oracle = configuration.preset("minigrid", "perfect-regret")
    assert oracle["sfl"] == {**envs.env_class("minigrid").defaults["sfl"], "score": "perfect_regret"}


def test_score_names():
    with pytest.raises(SflError, match="unknown score 'regret'"):
        scores.validate_name("regret")
    with pytest.raises(SflError, match="peak:P needs"):
        scores.validate_name("peak:2")
    scores.validate_name("peak:0.3")
    np.testing.assert_allclose(scores.get("perfect_regret")(jnp.array([0.0, 0.25, 1.0])), [1.0, 0.75, 0.0])


# --- the curriculum steps ---------------------------------------------------------------------------

def stats_of(completed, successes, value, max_return):
    """Per-env EpisodeStats of one-agent levels (the advantage statistics are unused by MaxMC)."""
    column = lambda x: jnp.asarray(x, jnp.float32)[:, None]
    zeros = jnp.zeros((len(completed), 1))
    return scores.EpisodeStats(completed=jnp.asarray(completed), successes=jnp.asarray(successes)[:, None],
                               positive_advantage=zeros, absolute_advantage=zeros, value=column(value),
                               mean_return=zeros, max_return=column(max_return))


def test_observe_a_replay_raises_max_return_and_rescores_the_slots(minigrid, minigrid_levels):
    env, params = minigrid
    curriculum = PLR(env, params, tiny_config("minigrid", "plr"))  # MaxMC, top-1, staleness 0.3, capacity 4
    state = curriculum.init(jax.random.PRNGKey(0))
    stored = state.buffer.replace(
        scores=jnp.array([1.0, 0.2, 0.5, -jnp.inf]), size=jnp.int32(3),
        extras={"max_return": jnp.array([[0.3], [0.0], [0.7], [-jnp.inf]]),
                "success_rate": jnp.array([[0.5], [0.1], [0.2], [0.0]])})
    levels = jax.tree.map(lambda x: x[:3], minigrid_levels)
    stats = stats_of(completed=[1, 1, 0], successes=[1, 0, 0], value=[0.2, 0.1, 0.0], max_return=[0.5, 0.9, -np.inf])
    observe = jax.jit(curriculum.observe)
    # Replay of slots 2, 2, 0: slot 2's R_max becomes max(0.7, 0.5, 0.9) = 0.9, so MaxMC = 0.9 - V: 0.7 then
    # 0.8 (the last draw wins); slot 0's env completed no episode: -inf, its success rate is kept.
    replayed = observe(state.replace(buffer=stored, kind=jnp.int32(REPLAY), slots=jnp.array([2, 2, 0])), levels, stats)
    np.testing.assert_allclose(replayed.buffer.scores, [-np.inf, 0.2, 0.8, -np.inf], rtol=1e-6)
    np.testing.assert_allclose(replayed.buffer.extras["max_return"][:3, 0], [0.3, 0.0, 0.9])
    np.testing.assert_allclose(replayed.buffer.extras["success_rate"][:3, 0], [0.5, 0.1, 0.0])
    assert int(replayed.buffer.size) == 3 and int(replayed.buffer.episode_count) == 0
    # The same rollout on new levels: MaxMC with the rollout's own R_max, 0.3 and 0.8. The first fills
    # slot 3; the buffer is then full and P = 0.7·top-1 + 0.3·staleness = (.8, .1, .1, 0): the second
    # replaces slot 3 (0.3 < 0.8); the third (-inf) is refused.
    new = observe(state.replace(buffer=stored, kind=jnp.int32(NEW), slots=jnp.zeros(3, jnp.int32)), levels, stats)
    np.testing.assert_allclose(new.buffer.scores, [1.0, 0.2, 0.5, 0.8], rtol=1e-6)
    np.testing.assert_array_equal(new.buffer.levels.wall_map[3], levels.wall_map[1])
    assert int(new.buffer.size) == 4 and int(new.buffer.episode_count) == 3
    np.testing.assert_allclose(new.buffer.extras["max_return"][3, 0], 0.9)
    diagnostics = curriculum.diagnostics(new)
    assert float(diagnostics["buffer_score_max"]) == pytest.approx(1.0) and int(diagnostics["buffer_size"]) == 4
    assert float(diagnostics["replay_fraction"]) == 0


def with_fresh_levels(curriculum, levels):
    """`curriculum` whose fresh random levels are rows of `levels` (drawn by key): no generator to compile."""
    count_all = jax.tree.leaves(levels)[0].shape[0]
    curriculum.sample_levels = lambda key, count: jax.tree.map(
        lambda x: x[jax.random.randint(key, (count,), 0, count_all)], levels)
    return curriculum


def full_buffer_of_empty_mazes(curriculum, levels):
    state = curriculum.init(jax.random.PRNGKey(0))
    capacity = curriculum.settings.capacity
    empty = jax.tree.map(lambda x: x[:capacity], levels.replace(wall_map=jnp.zeros_like(levels.wall_map)))
    return state.replace(buffer=state.buffer.replace(levels=empty, scores=jnp.ones(capacity), size=jnp.int32(capacity)))


def test_plr_with_replay_probability_zero_trains_only_on_fresh_levels(minigrid, minigrid_levels):
    env, params = minigrid
    curriculum = PLR(env, params, tiny_config("minigrid", "plr", **{"plr.replay_prob": 0.0}))
    state = full_buffer_of_empty_mazes(curriculum, minigrid_levels)
    with_fresh_levels(curriculum, minigrid_levels)  # every one of them has walls
    keys = jax.random.split(jax.random.PRNGKey(1), 16)
    levels, after = jax.jit(jax.vmap(lambda key: curriculum.levels_for_update(state, key, 32)))(keys)
    walls = np.asarray(levels.wall_map.sum(axis=(-1, -2)))  # a replayed (wall-free) level would show as 0
    assert np.all(after.kind == NEW) and np.all(walls > 0) and np.all(after.buffer.episode_count == 0)


def test_accel_edits_the_replayed_batch_on_the_next_update(minigrid, minigrid_levels):
    env, params = minigrid
    curriculum = ACCEL(env, params, tiny_config("minigrid", "accel", **{"accel.num_edits": 3}))
    state = full_buffer_of_empty_mazes(curriculum, minigrid_levels)
    with_fresh_levels(curriculum, minigrid_levels)
    parents = jax.tree.map(lambda x: x[:4], minigrid_levels)
    step = jax.jit(lambda state, key: curriculum.levels_for_update(state, key, 4))
    children, after = step(state.replace(kind=jnp.int32(REPLAY), parents=parents), jax.random.PRNGKey(2))
    assert int(after.kind) == MUTATE and int(after.buffer.episode_count) == 0  # no replay draw
    flips = np.asarray((children.wall_map != parents.wall_map).sum(axis=(-1, -2)))
    moved = np.asarray(np.any(children.goal_pos != parents.goal_pos, axis=-1))
    assert np.all(flips + moved <= 3) and np.any(flips + moved > 0)
    np.testing.assert_array_equal(after.parents.wall_map, children.wall_map)  # what a next mutation would edit
    seen = set()
    for key in jax.random.split(jax.random.PRNGKey(3), 4):  # after a new or mutated batch: no edit
        for kind in (NEW, MUTATE):
            _, again = step(state.replace(kind=jnp.int32(kind), parents=parents), key)
            seen.add(int(again.kind))
    assert seen == {NEW, REPLAY}


def test_perfect_regret_scores_one_minus_p_on_solvable_levels_only(fns, minigrid_levels):
    env = envs.make("minigrid")  # 60 walls: many random mazes are unsolvable
    params = env.default_params
    assert float(fns["solvable_batch"](minigrid_levels, params).mean()) < 0.9
    config = configuration.resolve("minigrid", "perfect-regret", "cpu", overrides={
        "sfl.num_levels": "64", "sfl.buffer_size": "3", "sfl.score_batch": "64"})
    curriculum = PerfectRegret(env, params, config)
    captured = {}

    def evaluate(levels, key, regret):  # level i succeeds in (i mod 5) of 4 episodes: p = 0, .25, .5, .75, 1
        captured["levels"] = levels
        return scores.EpisodeStats(completed=jnp.full(64, 4), successes=(jnp.arange(64) % 5)[:, None])

    state = curriculum.refresh(None, jax.random.PRNGKey(1), evaluate)  # the buffer is replaced wholesale
    assert float(fns["solvable_batch"](captured["levels"], params).mean()) == 1.0
    np.testing.assert_allclose(state.scores, [1.0, 1.0, 1.0])  # 1 - p, best first: p = 0 (levels 0, 5, 10)
    np.testing.assert_allclose(state.success_rate, [0.0, 0.0, 0.0])
    np.testing.assert_array_equal(state.levels.wall_map, np.asarray(captured["levels"].wall_map)[[0, 5, 10]])
