"""The trainer end to end on tiny configurations: run directories, seeds in one program, resume."""

import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pyarrow.parquet as pq
import pytest

from sfl_cli import config as configuration, levelsets, runs, stopping, train
from train_support import final_params, tiny, tiny_cli_sets

# Three of the six compile-heavy combinations run in the slow tier (`pytest -m slow`) to keep the suite
# within its 10 minutes: jaxnav's DR program is the SFL one without the refresh; multi-robot SFL adds nothing
# the multi-robot DR run and single-robot SFL run do not check; and the default tier trains multi-robot
# JaxNav end to end in tests/test_plr.py (Robust ACCEL through `sfl train`, its metrics and buffer checked).
@pytest.mark.parametrize("env,method", [
    ("minigrid", "dr"), ("minigrid", "sfl"), pytest.param("jaxnav", "dr", marks=pytest.mark.slow), ("jaxnav", "sfl"),
    pytest.param("jaxnav-multi", "dr", marks=pytest.mark.slow),
    pytest.param("jaxnav-multi", "sfl", marks=pytest.mark.slow)])
def test_run_directory(tmp_path, env, method):
    evaluates = method == "sfl" and env != "jaxnav-multi"  # one test-set evaluation per env suffices
    config = tiny(env, method, **({"eval.every": 2} if evaluates else {}))  # every: host-side, same program
    runs.create(tmp_path, config)
    status = train.run(config, tmp_path, log=lambda text: None)
    assert status["state"] == "finished" and status["updates_done"] == 4
    saved = json.loads((tmp_path / "config.json").read_text())
    assert saved["ppo"] == config["ppo"] and {"jax", "flax", "sfl"} <= set(saved["versions"])
    metrics = pq.read_table(tmp_path / "metrics.parquet").to_pylist()
    assert [row["update"] for row in metrics] == [0, 1, 2, 3]
    for key in ("loss", "entropy", "approx_kl", "clip_fraction", "mean_return", "success_rate", "steps_per_second",
                "time_update", "levels_n_walls", "levels_shortest_path", "levels_solvable"):
        assert np.isfinite(metrics[-1][key]), key
    assert metrics[-1]["env_steps"] == 4 * 4 * 8
    if evaluates:
        assert "test_success" in metrics[1] and 0 <= metrics[1]["test_success"] <= 1
    params = final_params(tmp_path, config, 0)
    assert all(np.all(np.isfinite(leaf)) for leaf in jax.tree.leaves(params))
    if method == "sfl":
        assert metrics[0]["time_refresh"] > 0 and metrics[1]["time_refresh"] == 0  # every 2 updates
        assert metrics[2]["time_refresh"] > 0
        buffer = levelsets.read(tmp_path / "buffer-seed-0.parquet", expected_env=env)
        assert len(buffer) == 2 and {"score", "success_rate"} <= set(buffer.table.column_names)
        assert np.all(np.diff(buffer.column("score")) <= 0)  # kept best first


def test_seeds_in_one_program_equal_single_seed_runs(tmp_path, tiny_minigrid_runs):
    together = tiny("minigrid", "dr", seeds=2)  # the shared run's config (tests/conftest.py)
    single = tiny("minigrid", "dr", seed=1)  # the program of test_run_directory
    runs.create(tmp_path / "single", single)
    train.run(single, tmp_path / "single", log=lambda text: None)
    a, b = final_params(tiny_minigrid_runs["dr"], together, 1), final_params(tmp_path / "single", single, 1)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
    other = final_params(tiny_minigrid_runs["dr"], together, 0)
    assert not np.allclose(jax.tree.leaves(other)[0], jax.tree.leaves(a)[0])


def test_resume_after_a_stop_equals_an_uninterrupted_run(tmp_path, tiny_minigrid_runs):
    config = tiny("minigrid", "sfl")  # the configuration of test_run_directory: compiled once
    whole_dir = tiny_minigrid_runs["sfl"]  # the uninterrupted run: this config, trained once (tests/conftest.py)
    stopped = {**config, "run": {**config["run"], "time_budget": "0.001s"}}  # stops after its first update
    runs.create(tmp_path / "parts", stopped)
    status = train.run(stopped, tmp_path / "parts", log=lambda text: None)
    assert status["state"] == "stopped" and status["updates_done"] == 1
    status = train.run(config, tmp_path / "parts", resume=True, log=lambda text: None)
    assert status["state"] == "finished"
    for x, y in zip(jax.tree.leaves(final_params(whole_dir, config, 0)),
                    jax.tree.leaves(final_params(tmp_path / "parts", config, 0))):
        np.testing.assert_array_equal(x, y)
    whole, parts = runs.read_metrics(whole_dir), runs.read_metrics(tmp_path / "parts")
    assert [r["update"] for r in parts] == [0, 1, 2, 3]
    assert [r["loss"] for r in parts] == [r["loss"] for r in whole]


def test_sigterm_stops_with_a_checkpoint_and_resume_equals_an_uninterrupted_run(tmp_path, tiny_minigrid_runs):
    """The signal arrives during update 2's callback (as from outside, between two updates): the run stops at
    that update boundary, checkpointed and "interrupted"; the signal handlers are put back; resuming gives
    the uninterrupted run's parameters and metrics bit for bit. (tests/test_train.py's slow tier sends it from
    outside, to `sfl train` itself.)"""
    config = tiny("minigrid", "sfl")  # compiled once, with test_run_directory
    whole_dir = tiny_minigrid_runs["sfl"]  # the uninterrupted run: this config, trained once (tests/conftest.py)
    runs.create(tmp_path / "parts", config)
    before = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    send = lambda done, total, row: os.kill(os.getpid(), signal.SIGTERM) if done == 2 else None
    told = []
    status = train.run(config, tmp_path / "parts", on_update=send, log=told.append)
    assert (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)) == before
    assert status["state"] == "interrupted" and status["signal"] == "SIGTERM" and status["updates_done"] == 2
    assert stopping.exit_code(status) == 128 + signal.SIGTERM == 143
    assert json.loads((tmp_path / "parts" / "status.json").read_text()) == status
    assert any("SIGTERM: stopped after 2 of 4 updates" in line and "--resume" in line for line in told), told
    assert [r["update"] for r in runs.read_metrics(tmp_path / "parts")] == [0, 1]
    assert (tmp_path / "parts" / runs.LOCK).read_text() == ""  # released
    status = train.run(config, tmp_path / "parts", resume=True, log=lambda text: None)
    assert status["state"] == "finished" and "signal" not in status and stopping.exit_code(status) == 0
    for x, y in zip(jax.tree.leaves(final_params(whole_dir, config, 0)),
                    jax.tree.leaves(final_params(tmp_path / "parts", config, 0))):
        np.testing.assert_array_equal(x, y)
    whole, parts = runs.read_metrics(whole_dir), runs.read_metrics(tmp_path / "parts")
    assert [r["loss"] for r in parts] == [r["loss"] for r in whole] and len(parts) == 4


def test_a_run_started_by_a_sweep_stops_once_the_sweep_has_ended(monkeypatch):
    """PARENT_ENV names the process that started the trainer (`sfl sweep` sets it): while that is the parent, no
    stop; once it is not (the sweep ended, the trainer was adopted), a stop as for SIGTERM (exit code 143)."""
    monkeypatch.setenv(stopping.PARENT_ENV, str(os.getppid()))
    with stopping.GracefulStop() as stopper:
        assert not stopper.requested() and stopper.signal is None
    monkeypatch.setenv(stopping.PARENT_ENV, str(os.getpid()))  # this process is not its own parent
    with stopping.GracefulStop() as stopper:
        assert stopper.requested() and stopper.signal == stopping.PARENT_ENDED
    monkeypatch.delenv(stopping.PARENT_ENV)
    with stopping.GracefulStop() as stopper:
        assert not stopper.requested()
    assert stopping.exit_code({"state": "interrupted", "signal": stopping.PARENT_ENDED}) == 143


def test_a_second_signal_is_left_to_the_system():
    """After the first SIGTERM or SIGINT both signals take the system's default action (the process ends at
    once: a test cannot let it happen in-process), and the previous handlers come back afterwards."""
    before = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    with stopping.GracefulStop() as stopper:
        assert stopper.signal is None and signal.getsignal(signal.SIGINT) == stopper._note
        os.kill(os.getpid(), signal.SIGINT)
        assert stopper.signal == "SIGINT"
        assert signal.getsignal(signal.SIGTERM) == signal.getsignal(signal.SIGINT) == signal.SIG_DFL
    assert (signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)) == before
    assert stopping.exit_code({"state": "interrupted", "signal": "SIGINT"}) == 130
    assert stopping.exit_code({"state": "stopped"}) == stopping.exit_code({"state": "finished"}) == 0


# Slow tier: `sfl train` in a process of its own compiles its program there (about a minute on 2 busy cores).
@pytest.mark.slow
def test_sfl_train_sigterm_then_resume_equals_an_uninterrupted_run(run_cli, tmp_path):
    """`sfl train`, TERMed from outside once status.json shows an update: while it trains a second writer is
    refused naming it, and an evaluation reads its last checkpoint and says so; it exits 143 with the state
    interrupted; `sfl train --resume` continues it to the uninterrupted run's parameters, bit for bit. Both
    stop at the same update through a step budget (the total of updates, and so the lr anneal, unchanged)."""
    import time

    from sfl_cli.evaluate import inputs

    run_dir, log = tmp_path / "run", tmp_path / "log"
    command = [Path(sys.executable).parent / "sfl", "train", "--env", "minigrid", "--method", "dr", "--preset", "cpu",
               *tiny_cli_sets("minigrid"), "--updates", "100000", "--out", run_dir]  # checkpoints every update
    with open(log, "w") as stderr:
        child = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=stderr)
    try:
        deadline = time.monotonic() + 900
        while not ((run_dir / "status.json").exists() and runs.read_json(run_dir / "status.json")["updates_done"]):
            assert child.poll() is None and time.monotonic() < deadline, log.read_text()
            time.sleep(0.05)
        code, out, err = run_cli("train", "--resume", run_dir)
        assert code == 75 and out == "" and f"is being trained by pid {child.pid} on host {socket.gethostname()}" in err
        [read] = inputs.load_runs([str(run_dir)])
        assert read.status["trained_by"]["pid"] == child.pid and read.status["params_from"] == "checkpoint"
        assert read.status["params_update"] >= 1
        [warning] = inputs.status_warnings([read])
        assert "is being trained now" in warning and "last complete checkpoint" in warning
        child.send_signal(signal.SIGTERM)
        assert child.wait(timeout=600) == 128 + signal.SIGTERM, log.read_text()
    finally:
        child.kill()
        child.wait()
    status = runs.read_json(run_dir / "status.json")
    assert status["state"] == "interrupted" and status["signal"] == "SIGTERM", status
    assert "SIGTERM: stopped after" in log.read_text() and runs.holder(run_dir) is None
    done, per_update = status["updates_done"], 4 * 8
    assert [row["update"] for row in runs.read_metrics(run_dir)] == list(range(done))
    code, out, err = run_cli("train", "--resume", run_dir, "--step-budget", (done + 2) * per_update, "--json")
    assert code == 0, err
    assert json.loads(out)["state"] == "stopped" and json.loads(out)["updates_done"] == done + 2

    config = tiny("minigrid", "dr", **{"ppo.updates": 100000, "run.step_budget": (done + 2) * per_update})
    runs.create(tmp_path / "whole", config)
    assert train.run(config, tmp_path / "whole", log=lambda text: None)["updates_done"] == done + 2
    for x, y in zip(jax.tree.leaves(final_params(tmp_path / "whole", config, 0)),
                    jax.tree.leaves(final_params(run_dir, config, 0))):
        np.testing.assert_array_equal(x, y)
    whole, parts = runs.read_metrics(tmp_path / "whole"), runs.read_metrics(run_dir)
    assert [r["loss"] for r in parts] == [r["loss"] for r in whole] and len(parts) == done + 2


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("localhost", 0))
        return probe.getsockname()[1]


# Slow tier: two multi-device programs of their own compile for about a minute.
@pytest.mark.slow
def test_devices_and_hosts_equal_one_device(tmp_path, tiny_minigrid_runs):
    """On two (forced host) devices two seeds spread one per device; on two processes joined by
    jax.distributed (one device each) one seed, which cannot spread, splits its env batch across the hosts.
    Both give the one-device result, and only host 0 writes and prints."""
    config = tiny("minigrid", "dr", seeds=2)
    one = tiny_minigrid_runs["dr"]  # this config on one device (tests/conftest.py)
    command = [Path(sys.executable).parent / "sfl", "train", "--env", "minigrid", "--method", "dr", "--preset", "cpu",
               *tiny_cli_sets("minigrid")]
    devices = {**os.environ, "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2",
               "JAX_PLATFORMS": "cpu"}
    hosts = {**os.environ, "JAX_PLATFORMS": "cpu", "JAX_COORDINATOR_ADDRESS": f"localhost:{_free_port()}",
             "SFL_NUM_PROCESSES": "2"}
    launch = lambda args, environment: subprocess.Popen([*command, *args], stdout=subprocess.PIPE,
                                                        stderr=subprocess.PIPE, text=True, env=environment)
    children = [launch(["--seeds", "2", "--out", tmp_path / "seeds"], devices),
                *[launch(["--seeds", "1", "--out", tmp_path / "hosts", "--distributed", "--json"],
                         {**hosts, "SFL_PROCESS_ID": str(index)}) for index in (0, 1)]]  # all compile at once
    outputs = [child.communicate() for child in children]
    for child, (_, stderr) in zip(children, outputs):
        assert child.returncode == 0, stderr
    assert json.loads(outputs[1][0])["state"] == "finished" and outputs[2][0] == ""  # host 1 prints nothing
    for name, mode, seeds in (("seeds", "seeds", (0, 1)), ("hosts", "envs", (0,))):
        status = json.loads((tmp_path / name / "status.json").read_text())
        assert len(status["devices"]) == 2 and status["sharding"] == mode, name
        for seed in seeds:
            for x, y in zip(jax.tree.leaves(final_params(one, config, seed)),
                            jax.tree.leaves(final_params(tmp_path / name, config, seed))):
                np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)


def test_cli_train_and_info(run_cli, tmp_path):
    sets = tiny_cli_sets("minigrid")
    code, out, err = run_cli("train", "--env", "minigrid", "--method", "dr", "--preset", "cpu", *sets,
                         "--updates", 4, "--out", tmp_path / "run", "--json")
    assert code == 0 and json.loads(out)["state"] == "finished"
    code, out, _ = run_cli("info", tmp_path / "run", "--json")
    summary = json.loads(out)
    assert code == 0 and summary["method"] == "dr" and summary["status"]["updates_done"] == 4
    assert "params/seed-0.msgpack" in summary["files"]
    code, _, err = run_cli("train", "--env", "minigrid", "--out", tmp_path / "run")
    assert code == 1 and "already holds a run" in err and "--resume" in err


@pytest.mark.parametrize("args,message", [
    (["train"], "give --env"),
    (["train", "--env", "minigrid", "--set", "ppo.lr=fast"], "expected a float"),
    (["train", "--env", "minigrid", "--set", "ppo.adam_epsilon=1"], "did you mean ppo.adam_eps"),
    (["train", "--env", "minigrid", "--method", "regret"], "unknown method 'regret'"),
    (["train", "--env", "minigrid", "--time-budget", "soon"], "cannot read the duration"),
    (["train", "--resume", "/nonexistent/run"], "is not a directory"),
])
def test_cli_train_bad_input(run_cli, tmp_path, args, message):
    code, out, err = run_cli(*args, *([] if "--resume" in args else ["--out", tmp_path / "r"]))
    assert code == 1 and out == "" and message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "r").exists()


def test_ppo_learns_an_easy_maze():
    """Empty 13x13 mazes with a 64-step limit: a random policy reaches the goal in ~4% of episodes;
    80 small PPO updates (a few CPU seconds once compiled) clearly raise that."""
    config = configuration.resolve("minigrid", "dr", "cpu", None, {
        "env.params.n_walls": "0", "env.params.max_steps": "64", "ppo.num_envs": "32", "ppo.num_steps": "64",
        "ppo.updates": "80", "ppo.lr": "3e-3", "ppo.clip_eps": "0.2", "ppo.ent_coef": "0.01", "ppo.epochs": "2",
        "ppo.minibatches": "2", "network.lstm_size": "16", "network.head_size": "16", "eval.every": "0"})
    trainer = train.trainer_for(config)
    states = trainer.init(train.seed_keys(config))
    levels = jax.vmap(trainer.env.sample_level, (0, None))(jax.random.split(jax.random.PRNGKey(9), 128),
                                                           trainer.env_params)
    evaluate = jax.jit(lambda params: trainer.outcomes(params, jax.random.PRNGKey(3), levels, 64, 1)[0].mean())
    before = float(evaluate(jax.tree.map(lambda x: x[0], states.train_state.params)))
    for _ in range(80):
        states, _ = trainer.update(states)
    after = float(evaluate(jax.tree.map(lambda x: x[0], states.train_state.params)))
    assert before < 0.08 and after > 0.12 and after > 2.5 * before, (before, after)
