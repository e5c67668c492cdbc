"""The compute ledger, the budgets, the probe, resume/extend and --dry-run (tiny configurations: the
programs of tests/test_train.py, so most compile once)."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from sfl_cli import curricula, host_loop, plan, runs, train
from sfl_cli.agents import ppo
from train_support import tiny, tiny_cli_sets

TRAIN_STEPS = 4 * 8  # tiny: ppo.num_envs × ppo.num_steps
SCORING_STEPS = 8 * 12  # tiny SFL: sfl.num_levels × sfl.rollout_steps, every 2 updates


def test_ledger_arithmetic_by_method(tiny_minigrid_runs):
    """SFL's scoring steps after its first refresh are num_levels × rollout_steps (refreshes at updates 0
    and 2); DR's are 0; nothing is evaluated (eval.every = probe.every = 0); the counters are cumulative."""
    for method, scoring in (("sfl", [1, 1, 2, 2]), ("dr", [0, 0, 0, 0])):
        rows = runs.read_metrics(tiny_minigrid_runs[method])
        for seed in {row["seed"] for row in rows}:
            mine = [row for row in rows if row["seed"] == seed]
            assert [row["train_env_steps"] for row in mine] == [TRAIN_STEPS * (u + 1) for u in range(4)]
            assert [row["env_steps"] for row in mine] == [row["train_env_steps"] for row in mine]
            assert [row["scoring_env_steps"] for row in mine] == [SCORING_STEPS * n for n in scoring]
            assert [row["eval_env_steps"] for row in mine] == [0] * 4
            assert all(row["total_env_steps"] == row["train_env_steps"] + row["scoring_env_steps"] for row in mine)
            walls = [row["wall_seconds"] for row in mine]
            assert walls == sorted(walls) and mine[-1]["compile_seconds"] >= 0  # 0: compiled by an earlier test
        status = runs.read_json(tiny_minigrid_runs[method] / runs.STATUS)
        assert status["total_env_steps"] == rows[-1]["total_env_steps"]
        assert status["wall_seconds"] == pytest.approx(rows[-1]["wall_seconds"], abs=1.0)


def test_resumed_counters_continue_and_budgets_count_no_compilation(tmp_path):
    config = tiny("minigrid", "dr", **{"ppo.epochs": 2})  # a program of its own: this run compiles it
    # 1 ms of training wall time is far less than the compilation: the run still trains, then stops.
    stopped = {**config, "run": {**config["run"], "time_budget": "0.001s"}}
    runs.create(tmp_path / "parts", stopped)
    status = host_loop.run(stopped, tmp_path / "parts", log=lambda text: None)
    assert status["state"] == "stopped" and status["updates_done"] == 1 and status["compile_seconds"] > 0.001
    first_wall = status["wall_seconds"]
    # The same budget on resume: the run has used it up, so it trains nothing more.
    status = host_loop.run(stopped, tmp_path / "parts", resume=True, log=lambda text: None)
    assert status["updates_done"] == 1 and status["wall_seconds"] >= first_wall
    status = host_loop.run(config, tmp_path / "parts", resume=True, log=lambda text: None)
    assert status["state"] == "finished" and status["wall_seconds"] >= first_wall
    parts, whole = runs.read_metrics(tmp_path / "parts"), runs.read_metrics(train_tiny_once(tmp_path / "whole", config))
    for key in ("train_env_steps", "scoring_env_steps", "eval_env_steps", "total_env_steps", "loss"):
        assert [row[key] for row in parts] == [row[key] for row in whole], key
    assert [row["wall_seconds"] for row in parts] == sorted(row["wall_seconds"] for row in parts)


def test_a_restored_ledger_counts_on():
    """A checkpoint's counters come back as read-only arrays; the restored ledger's evaluations still add up."""
    from flax import serialization

    from sfl_cli import ledger

    saved = serialization.msgpack_restore(serialization.msgpack_serialize(ledger.Ledger(2, 32, 0, [3, 4]).saved()))
    restored = ledger.Ledger.restore(saved, 2, 1, 32, 0, 0)
    restored.eval_env_steps += np.array([10, 20])
    assert [restored.counters(i)["total_env_steps"] for i in (0, 1)] == [32 + 13, 32 + 24]


def train_tiny_once(run_dir, config):
    runs.create(run_dir, config)
    host_loop.run(config, run_dir, log=lambda text: None)
    return run_dir


def test_step_budget_stops_at_the_update_boundary_nearest_it(tmp_path):
    """By hand, 32 training steps per update: a budget of 81 stops at 96 (15 past, where 64 is 17 short), one of 79
    at 64 (15 short). SFL's refresh adds 96 scoring steps at updates 0 and 2 (totals 128, 160, 288, 320): a budget
    of 200 stops at 160 (40 short; the refresh would take it 88 past), and the same budget resumed trains nothing;
    grown to 300 it goes on to 288 (12 short, where 320 is 20 past)."""
    for budget, updates, total in ((2 * TRAIN_STEPS + 17, 3, 96), (2 * TRAIN_STEPS + 15, 2, 64)):
        config = tiny("minigrid", "dr", **{"run.step_budget": budget})
        runs.create(tmp_path / str(budget), config)
        status = host_loop.run(config, tmp_path / str(budget), log=lambda text: None)
        assert (status["state"], status["updates_done"], status["total_env_steps"]) == ("stopped", updates, total)
        assert status["budgets_met"] == ["steps"] and runs.stopped_by(status) == "step budget"
        assert json.loads((tmp_path / str(budget) / runs.CONFIG).read_text())["run"]["step_budget"] == budget
    config = tiny("minigrid", "sfl", **{"run.step_budget": 200})
    runs.create(tmp_path / "sfl", config)
    status = host_loop.run(config, tmp_path / "sfl", log=lambda text: None)
    assert (status["updates_done"], status["total_env_steps"], status["budgets_met"]) == (2, 160, ["steps"])
    status = host_loop.run(config, tmp_path / "sfl", resume=True, log=lambda text: None)
    assert (status["state"], status["updates_done"], runs.stopped_by(status)) == ("stopped", 2, "step budget")
    grown = plan.resume_config(tmp_path / "sfl", step_budget=300)
    status = host_loop.run(grown, tmp_path / "sfl", resume=True, log=lambda text: None)
    assert (status["updates_done"], status["total_env_steps"], status["step_budget"]) == (3, 288, 300)


def test_resuming_can_move_or_remove_a_budget(tmp_path):
    """A budget stop continues to the other budget: a step budget of 0 (or a time budget of '') removes the
    run's own, and the history records what the resume changed."""
    config = tiny("minigrid", "dr", **{"run.step_budget": 2 * TRAIN_STEPS, "run.time_budget": "1h"})
    runs.create(tmp_path, config)
    assert plan.resume_config(tmp_path, step_budget=5 * TRAIN_STEPS)["run"]["step_budget"] == 5 * TRAIN_STEPS
    removed = plan.resume_config(tmp_path, step_budget=0)
    assert removed["run"]["step_budget"] is None and removed["run"]["time_budget"] == "1h"
    assert removed["history"][-1]["options"] == {"step_budget": 0}
    assert plan.resume_config(tmp_path, time_budget="")["run"] == {**config["run"], "time_budget": ""}


def test_only_a_resume_may_give_a_step_budget_of_0(run_cli, tmp_path):
    code, out, err = run_cli("train", "--env", "minigrid", "--step-budget", "0", "--out", tmp_path / "run")
    assert code != 0 and "--step-budget must be a positive whole number" in err and "Traceback" not in err
    assert not (tmp_path / "run").exists()


def test_the_probe_measures_every_curriculum_alike():
    """A DR and an SFL trainer with the same parameters, probed on the same fixed levels with the same key,
    give the same numbers; and those are the success and learnability of `rollout.level_outcomes`."""
    probe = {"probe.levels": 6, "probe.episodes": 3}
    dr, sfl = (train.trainer_for(tiny("minigrid", method, **probe)) for method in ("dr", "sfl"))
    params = jax.tree.map(lambda x: x[0], dr.init(jax.random.PRNGKey(0)[None]).train_state.params)
    levels = dr.curriculum.sample_levels(jax.random.PRNGKey(4), 6)
    valid = jnp.array([True] * 5 + [False])
    key = jax.random.PRNGKey(11)
    measured = [jax.jit(trainer.probe_statistics)(params, key, levels, valid)
                for trainer in (dr, sfl)]
    assert jax.tree.map(float, measured[0]) == jax.tree.map(float, measured[1])
    outcomes = rollout_outcomes(dr, params, key, levels, 3)
    success = np.asarray(outcomes.arrived[:, :, 0].mean(axis=1))[:5]
    metrics, steps = measured[0]
    assert float(metrics["probe_success_mean"]) == pytest.approx(success.mean())
    assert float(metrics["probe_learnability_median"]) == pytest.approx(np.median(success * (1 - success)))
    assert int(steps) == int(outcomes.env_steps) and int(steps) % (6 * 3) == 0  # 18 episodes × the loop's steps
    assert int(steps) <= 6 * 3 * dr.env_params.max_steps


def rollout_outcomes(trainer, params, key, levels, episodes):
    from sfl_cli import rollout

    return rollout.level_outcomes(trainer.env, trainer.env_params, trainer.policy, params, key, levels,
                                  jnp.arange(6), trainer.initial_hidden, 1, episodes)


def test_probe_levels_are_drawn_as_each_curriculum_draws():
    from sfl_cli.curricula import buffer as level_buffer

    config = tiny("minigrid", "sfl", **{"sfl.buffer_fraction": 0.5})
    sfl = train.trainer_for(config).curriculum
    state = sfl.init(jax.random.PRNGKey(0))
    levels = sfl.probe_levels(state, jax.random.PRNGKey(1), 8)
    in_buffer = [any(np.array_equal(levels.wall_map[i], state.levels.wall_map[k]) for k in range(2)) for i in range(8)]
    assert in_buffer[:4] == [True] * 4  # round(0.5 × 8) from the buffer, then fresh levels
    sample, valid = sfl.buffer_sample(state, jax.random.PRNGKey(2), 8)
    assert valid.shape == (2,) and bool(valid.all())  # the whole buffer (2 levels) when it holds fewer

    plr_config = tiny("minigrid", "plr", **{"plr.capacity": 4, "plr.replay_prob": 1.0})
    plr = curricula.make("plr", sfl.env, sfl.env_params, plr_config)
    plr_state = plr.init(jax.random.PRNGKey(0))
    stored = sfl.sample_levels(jax.random.PRNGKey(5), 3)
    buffer = level_buffer.insert_batch(plr.settings, plr_state.buffer, stored, jnp.array([1.0, 2.0, 3.0]),
                                       {"max_return": jnp.zeros((3, 1)), "success_rate": jnp.zeros((3, 1))})[0]
    # 3 of 4 slots filled: below minimum_fill_ratio 1.0, so no replay: fresh levels only.
    fresh = plr.probe_levels(plr_state.replace(buffer=buffer), jax.random.PRNGKey(6), 8)
    stored_maps = np.asarray(stored.wall_map)
    assert not any((np.asarray(fresh.wall_map)[i] == stored_maps).all(axis=(1, 2)).any() for i in range(8))
    _, valid = plr.buffer_sample(plr_state.replace(buffer=buffer), jax.random.PRNGKey(7), 8)
    assert valid.shape == (4,) and int(valid.sum()) == 3  # every filled slot, the empty one masked
    full = level_buffer.insert_batch(plr.settings, buffer, jax.tree.map(lambda x: x[:1], stored), jnp.array([4.0]),
                                     {"max_return": jnp.zeros((1, 1)), "success_rate": jnp.zeros((1, 1))})[0]
    replayed = plr.probe_levels(plr_state.replace(buffer=full), jax.random.PRNGKey(6), 8)
    assert all((np.asarray(replayed.wall_map)[i] == stored_maps).all(axis=(1, 2)).any() for i in range(8))


def test_lr_schedule_extension_by_hand():
    """Planned 4 updates (1 optimizer step each) from lr 1: 1, 0.75, 0.5 ... Extended at update 2 to 6
    updates: from 0.5 at step 2 linearly to 0 at step 6, so 0.25 at step 4; the steps before are unchanged."""
    schedule = ppo.lr_schedule(1.0, 1, [(0, 4), (2, 6)])
    assert [float(schedule(step)) for step in (0, 1, 2, 4, 6, 7)] == pytest.approx([1, 0.75, 0.5, 0.25, 0, 0])
    twice = ppo.lr_schedule(1.0, 1, [(0, 4), (2, 6), (4, 8)])
    assert [float(twice(step)) for step in (3, 4, 6, 8)] == pytest.approx([0.375, 0.25, 0.125, 0])
    plain = ppo.lr_schedule(1.0, 2, [(0, 4)])
    assert float(plain(4)) == 0.5


def test_anneal_on_gradient_steps_keeps_the_schedule_going():
    tx = ppo.make_optimizer(1.0, 1e-5, 0.5, True, 4, 1, 1)
    params = {"w": jnp.ones(2)}
    state = tx.init(params)
    _, stepped = tx.update({"w": jnp.ones(2)}, state, params)
    kept = ppo.keep_schedule_count(state, stepped)
    states = (optax.ScaleByAdamState, optax.ScaleByScheduleState)
    counts = lambda s: [int(leaf.count) for leaf in jax.tree.leaves(s, is_leaf=lambda x: isinstance(x, states))
                        if isinstance(leaf, states)]
    assert counts(state) == [0, 0] and counts(stepped) == [1, 1] and counts(kept) == [0, 1]  # adam's, schedule's


def test_resume_extends_and_refuses_what_would_change_the_run(run_cli, tmp_path):
    run = tmp_path / "run"
    sets = tiny_cli_sets("minigrid")  # its 4 updates: the program of test_step_budget_stops_at_..., compiled once
    assert run_cli("train", "--env", "minigrid", "--method", "dr", "--preset", "cpu", *sets, "--out", run)[0] == 0
    before = (run / runs.CONFIG).read_bytes()
    for option in (["--set", "ppo.lr=1"], ["--seeds", 2], ["--method", "dr"], ["--preset", "cpu"], ["--score", "pvl"]):
        code, out, err = run_cli("train", "--resume", run, *option)
        assert code == 1 and out == "" and option[0] in err and len(err.strip().splitlines()) == 1
    code, _, err = run_cli("train", "--resume", run, "--updates", 4)
    assert code == 1 and "--updates 4" in err and "4 updates" in err
    assert (run / runs.CONFIG).read_bytes() == before
    code, out, _ = run_cli("train", "--resume", run, "--updates", 5, "--json")
    status = json.loads(out)
    assert code == 0 and status["updates_done"] == 5 and status["state"] == "finished"
    saved = json.loads((run / runs.CONFIG).read_text())
    assert saved["ppo"]["updates"] == 5 and saved["history"][-1]["from_update"] == 4
    assert saved["history"][-1]["updates_before"] == 4 and saved["history"][-1]["options"] == {"updates": 5}
    rows = runs.read_metrics(run)
    assert [row["update"] for row in rows] == [0, 1, 2, 3, 4] and rows[-1]["train_env_steps"] == 5 * TRAIN_STEPS


def test_dry_run_writes_and_compiles_nothing(run_cli, tmp_path):
    sets = tiny_cli_sets("minigrid", "sfl")
    code, out, _ = run_cli("train", "--env", "minigrid", "--method", "sfl", "--preset", "cpu", *sets,
                           "--set", "probe.every=4", "--set", "probe.levels=3", "--dry-run", "--json",
                           "--out", tmp_path / "run")
    assert code == 0 and not (tmp_path / "run").exists()
    report = json.loads(out)
    cost = report["cost_per_update"]
    assert report["config"]["sfl"]["num_levels"] == 8
    assert cost["train_env_steps"] == TRAIN_STEPS and cost["scoring_env_steps"] == SCORING_STEPS / 2
    # the probe: 3 levels + the whole 2-level buffer, 10 episodes of at most 250 steps, every 4 updates
    assert cost["eval_env_steps_at_most"] == (3 + 2) * 10 * 250 / 4
    code, out, _ = run_cli("train", "--env", "minigrid", "--method", "sfl", "--preset", "cpu", *sets, "--dry-run",
                           "--out", tmp_path / "run")
    assert code == 0 and "scoring_env_steps" in out and not (tmp_path / "run").exists()


def test_trainer_test_success_equals_sfl_eval(run_cli, tmp_path):
    """The trainer's periodic test-set evaluation and `sfl eval` key their episodes alike
    (`train.test_set_key`): the same parameters on the same test set give the same numbers (JaxNav's dense
    rewards make the returns depend on every episode's key)."""
    config = tiny("jaxnav", "sfl", **{"eval.every": 2})  # test_run_directory's program
    train_tiny_once(tmp_path, config)
    last = runs.read_metrics(tmp_path)[-1]
    code, out, _ = run_cli("eval", tmp_path, "--episodes", 1, "--json")
    report = json.loads(out)
    levels = report["runs"][0]["levels"]
    assert code == 0 and report["runs"][0]["mean_success"]["per_seed"] == [last["test_success"]]
    assert [level["success"]["per_seed"][0] for level in levels] == [
        last[f"test_success/{name}"] for name in report["levels"]]
    returns = [level["mean_return"]["per_seed"][0] for level in levels]
    assert np.mean(returns) == pytest.approx(last["test_return"], rel=1e-5) and len(set(returns)) > 1


def test_a_checkpoint_from_before_the_ledger_restores_its_step_counts():
    """Training and scoring steps follow from the update count: 5 updates of 32 steps; SFL refreshing every
    2 updates has refreshed at updates 0, 2 and 4."""
    from sfl_cli.ledger import Ledger

    ledger = Ledger.restore(None, 2, 5, TRAIN_STEPS, 2, SCORING_STEPS)
    assert ledger.counters(1) == {"train_env_steps": 5 * TRAIN_STEPS, "scoring_env_steps": 3 * SCORING_STEPS,
                                  "eval_env_steps": 0, "total_env_steps": 5 * TRAIN_STEPS + 3 * SCORING_STEPS,
                                  "wall_seconds": 0.0, "compile_seconds": 0.0}
    assert Ledger.restore(None, 1, 4, TRAIN_STEPS, None, 0).counters(0)["scoring_env_steps"] == 0
    saved = Ledger(2, 10, 20, [3, 7], 1.5, 2.5).saved()
    restored = Ledger.restore(saved, 2, 5, TRAIN_STEPS, 2, SCORING_STEPS)
    assert restored.largest() == {"train_env_steps": 10, "scoring_env_steps": 20, "eval_env_steps": 7,
                                  "total_env_steps": 37, "wall_seconds": 1.5, "compile_seconds": 2.5}
