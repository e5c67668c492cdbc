"""A stopped `sfl sweep`: a signal reaches its trainer once and the sweep waits for the checkpoint, a sweep killed
outright leaves no trainer running, `RunJob.stop` (SLURM's checkpoint) starts no further call, and (slow tier) a
job array on a real one-node SLURM with a preempted run resumed. Against the stand-in trainer
(tests/fake_train.py)."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sfl_cli import sweep as sweeps
from sweep_support import DRIVER, FAKE, fake_train, write  # noqa: F401  (fake_train: a fixture)


def slurm_or_skip():
    if shutil.which("sbatch") is None:
        pytest.skip("no sbatch on PATH: `.ci/slurm-setup.sh` (as root) starts a one-node SLURM for this test")
    answer = subprocess.run(["sinfo", "-h", "-o", "%T"], capture_output=True, text=True)
    if answer.returncode != 0 or not answer.stdout.strip():
        pytest.skip(f"SLURM does not answer (sinfo: {answer.stderr.strip()[:200]}): run `.ci/slurm-setup.sh` as root")


@pytest.mark.slow
def test_a_sweep_on_slurm_runs_as_a_job_array_and_a_preempted_run_resumes(tmp_path, monkeypatch):
    """Two runs as one submitit job array on a real one-node SLURM; one is sent the time-limit signal (USR2)
    mid-run: submitit calls RunJob.checkpoint, the trainer is stopped with SIGTERM (state interrupted), the job
    requeued, and the run resumed to its end. The trainer is the stand-in (real training is the laptop
    pipeline's test)."""
    slurm_or_skip()
    monkeypatch.setattr(sweeps.RunJob, "program", FAKE)
    monkeypatch.setenv("FAKE_SLEEP", "0.25")
    text = """[sweep]\nout = "{out}"\nexecutor = "slurm"\n[grid]\nenvs = ["minigrid"]\nmethods = ["dr", "sfl"]
updates = 40\n[slurm]\ncpus = 1\nmem_gb = 1\ntime = "5m"\n"""
    sweep = sweeps.load(write(tmp_path, text))
    sweeps.record(sweep)
    submitted = sweeps.submit_slurm(sweep, sweep.runs)
    assert [job["name"] for job in submitted] == ["minigrid-dr", "minigrid-sfl"]
    assert submitted[0]["job_id"].endswith("_0") and submitted[1]["job_id"].endswith("_1")  # one array
    assert sweeps.submit_slurm(sweep, sweep.runs) == []  # runs with a job in the queue are not submitted again
    status = sweeps.run_dir(sweep.out, "minigrid-dr") / "status.json"
    deadline = time.monotonic() + 60
    while not (status.exists() and json.loads(status.read_text())["updates_done"] >= 1):
        assert time.monotonic() < deadline, "the first job did not start within 60 s"
        time.sleep(0.2)
    subprocess.run(["scancel", "--signal=USR2", submitted[0]["job_id"]], check=True)
    deadline = time.monotonic() + 90
    rows = []
    while time.monotonic() < deadline:
        rows = sweeps.status(sweep.out)
        if all(row["state"] == "finished" for row in rows):
            break
        # SLURM holds a requeued job for two minutes: let it start now
        subprocess.run(["scontrol", "update", f"jobid={submitted[0]['job_id']}", "StartTime=now"], capture_output=True)
        time.sleep(1)
    assert [(row["state"], row["updates_done"]) for row in rows] == [("finished", 40), ("finished", 40)], rows
    log = sweeps.log_path(sweep.out, "minigrid-dr").read_text()
    assert "# start: sfl train --env minigrid --method dr" in log and "# resume (interrupted): sfl train --resume" in log
    assert "# resume" not in sweeps.log_path(sweep.out, "minigrid-sfl").read_text()
    assert [row["job_id"] for row in rows] == [job["job_id"] for job in submitted]


def test_runjob_stop_checkpoints_the_trainer_and_starts_no_further_call(tmp_path, fake_train, monkeypatch):
    """`RunJob.stop`, what submitit's checkpoint calls at a preemption or time limit: the running `sfl train` gets
    one SIGTERM and checkpoints (interrupted), and the job starts no further `sfl train` (here the resume to
    its next budget stop) before SLURM requeues it."""
    import threading

    monkeypatch.setenv("FAKE_SLEEP", "0.1")
    sweep = sweeps.load(write(tmp_path, """[sweep]\nout = "{out}"\nsnapshots = [0.5]\n[grid]\nenvs = ["minigrid"]
methods = ["dr"]\nupdates = 40\nstep_budget = 4000\n"""))
    sweeps.record(sweep)
    job = sweeps.RunJob(sweep.runs[0], sweep.out)
    answer = {}
    worker = threading.Thread(target=lambda: answer.update(result=job()))
    worker.start()
    status = sweeps.run_dir(sweep.out, "minigrid-dr") / "status.json"
    deadline = time.monotonic() + 60
    while not (status.exists() and json.loads(status.read_text())["updates_done"] >= 2):
        assert time.monotonic() < deadline and worker.is_alive(), "the run did not start"
        time.sleep(0.05)
    job.stop()
    worker.join(60)
    state = json.loads(status.read_text())
    assert not worker.is_alive() and answer["result"] == {}
    assert state["state"] == "interrupted" and state["signals"] == 1 and 2 <= state["updates_done"] < 20
    log = sweeps.log_path(sweep.out, "minigrid-dr").read_text()
    assert log.count("\n# ") + log.startswith("# ") == 1 and log.startswith("# start: sfl train")


def test_a_killed_sweep_leaves_no_trainer_running_and_the_next_sweep_resumes_the_run(tmp_path, run_cli, fake_train,
                                                                                   monkeypatch):
    """`sfl sweep` killed on its own (SIGKILL: no handler runs): the `sfl train` it started sees its parent gone
    (stopping.PARENT_ENV) and stops at its next update boundary with a checkpoint, state interrupted, instead of
    training on unwatched; the next sweep resumes the run to its end."""
    monkeypatch.setenv("FAKE_SLEEP", "0.1")
    spec = write(tmp_path, """[sweep]\nout = "{out}"\n[grid]\nenvs = ["minigrid"]\nmethods = ["dr"]\nupdates = 30\n""")
    sweeping = subprocess.Popen([sys.executable, "-c", DRIVER, str(spec), *FAKE], cwd=Path(__file__).parents[1],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    status = tmp_path / "exp" / "runs" / "minigrid-dr" / "status.json"
    deadline = time.monotonic() + 60
    while not (status.exists() and json.loads(status.read_text())["updates_done"] >= 2):
        assert time.monotonic() < deadline and sweeping.poll() is None, "the sweep did not start its run"
        time.sleep(0.05)
    sweeping.kill()
    sweeping.wait()
    deadline = time.monotonic() + 30
    while json.loads(status.read_text())["state"] != "interrupted":
        assert time.monotonic() < deadline, "the trainer went on after its sweep was killed"
        time.sleep(0.05)
    stopped_at = json.loads(status.read_text())["updates_done"]
    time.sleep(0.5)
    assert 2 <= stopped_at < 30 and json.loads(status.read_text())["updates_done"] == stopped_at  # it has ended
    assert run_cli("sweep", spec)[0] == 0
    assert json.loads(status.read_text())["state"] == "finished"
    assert "# resume (interrupted): sfl train --resume" in sweeps.log_path(tmp_path / "exp", "minigrid-dr").read_text()


@pytest.mark.parametrize("name, to_group, code", [("SIGTERM", True, 143), ("SIGINT", False, 130)])
def test_a_stopped_sweep_waits_for_its_trainer_to_checkpoint_and_starts_no_other_run(tmp_path, run_cli, fake_train,
                                                                                  monkeypatch, name, to_group, code):
    """A signal to `sfl sweep` (to its process group, as a terminal's Ctrl-C or `kill -- -PGID` sends it, or to
    its pid alone) reaches the running `sfl train` exactly once: the trainer checkpoints (interrupted) and the
    sweep waits for it, starts none of the runs still queued, and exits 128 + the signal's number with one line
    on stderr. Waiting matters to a caller that counts its children's CPU time (experiments/laptop/run.sh)."""
    monkeypatch.setenv("FAKE_SLEEP", "0.1")
    spec = write(tmp_path, """[sweep]\nout = "{out}"\nconcurrent = 1\n[grid]\nenvs = ["minigrid"]\n"""
                           """methods = ["dr", "sfl"]\nupdates = 30\n""")
    sweeping = subprocess.Popen([sys.executable, "-c", DRIVER, str(spec), *FAKE], cwd=Path(__file__).parents[1],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    runs_dir = tmp_path / "exp" / "runs"
    started = [path for path in (runs_dir / "minigrid-dr", runs_dir / "minigrid-sfl")]
    deadline = time.monotonic() + 60
    while not any((path / "status.json").exists() and json.loads((path / "status.json").read_text())["updates_done"] >= 2
                  for path in started):
        assert time.monotonic() < deadline and sweeping.poll() is None, "the sweep did not start its run"
        time.sleep(0.05)
    first = next(path for path in started if (path / "status.json").exists())
    number = getattr(signal, name)
    os.killpg(sweeping.pid, number) if to_group else sweeping.send_signal(number)
    out, err = sweeping.communicate(timeout=60)
    status = json.loads((first / "status.json").read_text())  # read as the sweep ends: the trainer has ended
    assert sweeping.returncode == code
    assert status["state"] == "interrupted" and status["signals"] == 1 and 2 <= status["updates_done"] < 30
    assert [path for path in started if path.exists()] == [first]  # the queued run never started
    assert err.strip().splitlines()[-1] == (f"sfl: error: sweep interrupted by {name} ({first.name} checkpointed); "
                                            "run the sweep again to resume")
    assert "interrupted" in out  # the status table
    assert run_cli("sweep", spec)[0] == 0  # and the next sweep resumes it and trains the other
    assert {json.loads((path / "status.json").read_text())["state"] for path in started} == {"finished"}
