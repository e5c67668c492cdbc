"""`sfl sweep`: a spec's grid expanded into named runs (hand-worked), run by the local executor (against a stand-in
for `sfl train`, tests/fake_train.py: idempotent, resuming a killed run, snapshots at each budget), a changed spec
refused, bad input refused before anything starts, and (slow tier) a job array on a real one-node SLURM with a
preempted run resumed. Real training through `sfl sweep` is the laptop pipeline's test (tests/test_plots_readme.py)."""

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
from sfl_cli.errors import SflError

FAKE = [sys.executable, str(Path(__file__).with_name("fake_train.py"))]
# `sfl sweep SPEC` in a process of its own, with the stand-in trainer: python -c DRIVER SPEC *FAKE
DRIVER = ("import sys; from sfl_cli import sweep; sweep.RunJob.program = sys.argv[2:]; "
          "from sfl_cli.cli import main; sys.argv = ['sfl', 'sweep', sys.argv[1]]; main()")

GRID = """\
[sweep]
out = "{out}"
concurrent = 2

[grid]
envs = ["minigrid"]
methods = ["dr", "sfl"]
preset = "cpu"
seeds = [0, 1]
updates = 5
step_budget = 1e6
set = { "eval.every" = 0 }
exclude = [{ method = "sfl", seed = 1 }]

[[grid.cells]]
match = { method = "sfl" }
updates = 7
set = { "sfl.buffer_size" = 4 }
"""


def write(tmp_path, text):
    path = tmp_path / "spec.toml"
    path.write_text(text.replace("{out}", str(tmp_path / "exp")))
    return path


@pytest.fixture
def fake_train(monkeypatch):
    monkeypatch.setattr(sweeps.RunJob, "program", FAKE)


def test_the_grid_expands_into_named_runs_with_their_commands(tmp_path):
    sweep = sweeps.load(write(tmp_path, GRID))
    assert [run.name for run in sweep.runs] == ["minigrid-dr-s0", "minigrid-dr-s1", "minigrid-sfl-s0"]
    sfl = sweep.runs[2]
    assert (sfl.updates, sfl.step_budget, sfl.seed, sfl.seeds) == (7, 1_000_000, 0, 1)
    assert sfl.train_args("D") == ["train", "--env", "minigrid", "--method", "sfl", "--preset", "cpu", "--seed", "0",
                                   "--seeds", "1", "--out", "D", "--updates", "7", "--step-budget", "1000000",
                                   "--set", "eval.every=0", "--set", "sfl.buffer_size=4"]
    assert sweep.runs[1].train_args("D")[7:11] == ["--seed", "1", "--seeds", "1"]
    assert [run.name for run in sweeps.select(sweep, ["name=minigrid-dr-*"])] == ["minigrid-dr-s0", "minigrid-dr-s1"]
    assert [run.name for run in sweeps.select(sweep, ["name=*-s0", "method=sfl"])] == ["minigrid-sfl-s0"]
    with pytest.raises(SflError, match="no run of .* matches --only name=jaxnav-\\*"):
        sweeps.select(sweep, ["name=jaxnav-*"])
    # seed groups: one program per group; variants and budgets name their runs; a template renames them
    text = """[sweep]\nout = "x"\n[grid]\nenvs = ["jaxnav"]\nmethods = ["plr"]\nscore = "learnability"
seed_groups = [[0, 1, 2], [3, 4, 5]]\nvariants = { fast = { "ppo.lr" = 1e-3 }, slow = { ppo = { lr = 1e-4 } } }
budgets = [{ name = "1M", step_budget = 1e6 }, { name = "30s", time_budget = "30s" }]\n"""
    runs = sweeps.load(write(tmp_path, text)).runs
    assert [run.name for run in runs][:3] == ["jaxnav-plr-learnability-fast-1M-s0-2",
                                              "jaxnav-plr-learnability-fast-30s-s0-2",
                                              "jaxnav-plr-learnability-slow-1M-s0-2"]
    assert len(runs) == 8 and {(run.seed, run.seeds) for run in runs} == {(0, 3), (3, 3)}
    assert runs[2].sets == (("ppo.lr", "0.0001"),) and (runs[1].time_budget, runs[1].step_budget) == ("30s", None)
    named = sweeps.load(write(tmp_path, text.replace("[grid]", "[grid]\nname = \"{method}-{variant}-{budget}-{seed}\"")
                              .replace("[[0, 1, 2], [3, 4, 5]]", "[[0, 1, 2]]"))).runs
    assert named[0].name == "plr-fast-1M-0-2"


def test_dry_run_lists_every_command_and_writes_nothing(tmp_path, run_cli):
    spec = write(tmp_path, GRID)
    code, out, _ = run_cli("sweep", spec, "--dry-run", "--json")
    assert code == 0
    rows = json.loads(out)["runs"]
    assert [row["next"] for row in rows] == ["start"] * 3
    assert [(row["step_budget"], row["time_budget"]) for row in rows] == [(1000000, None)] * 3
    assert rows[0]["command"].startswith("sfl train --env minigrid --method dr --preset cpu --seed 0 --seeds 1 --out ")
    assert not (tmp_path / "exp").exists()


def test_local_runs_are_idempotent_and_a_killed_run_resumes(tmp_path, run_cli, fake_train, monkeypatch):
    spec = write(tmp_path, GRID)
    monkeypatch.setenv("FAKE_KILL", "minigrid-dr-s1")
    monkeypatch.setenv("FAKE_KILL_AT", "2")
    code, out, err = run_cli("sweep", spec, "--json")
    assert code == 1 and "1 of 3 runs failed (minigrid-dr-s1" in err
    rows = {row["name"]: row for row in json.loads(out)}
    assert rows["minigrid-dr-s0"]["state"] == "finished" and rows["minigrid-dr-s0"]["updates_done"] == 5
    assert rows["minigrid-sfl-s0"]["updates_done"] == 7 and rows["minigrid-sfl-s0"]["stopped_by"] == "updates"
    assert (rows["minigrid-dr-s1"]["state"], rows["minigrid-dr-s1"]["updates_done"]) == ("running", 2)
    code, out, _ = run_cli("sweep", spec, "--dry-run")
    assert "minigrid-dr-s0: done" in out and f"minigrid-dr-s1: sfl train --resume {tmp_path}/exp/runs/minigrid-dr-s1" in out
    logs = {name: sweeps.log_path(tmp_path / "exp", name).read_text() for name in rows}
    assert run_cli("sweep", spec)[0] == 0  # resumes the killed run only
    assert sweeps.log_path(tmp_path / "exp", "minigrid-dr-s0").read_text() == logs["minigrid-dr-s0"]
    assert "# resume (running): sfl train --resume" in sweeps.log_path(tmp_path / "exp", "minigrid-dr-s1").read_text()
    code, out, _ = run_cli("sweep", "status", tmp_path / "exp", "--json")
    assert [(row["state"], row["updates_done"]) for row in json.loads(out)] == [("finished", 5), ("finished", 5),
                                                                                ("finished", 7)]
    code, out, _ = run_cli("sweep", "status", tmp_path / "exp")
    assert code == 0 and "minigrid-sfl-s0" in out and "7/7" in out and "updates" in out


def test_a_changed_spec_is_refused_with_the_difference_and_new_runs_are_added(tmp_path, run_cli, fake_train):
    spec = write(tmp_path, GRID)
    assert run_cli("sweep", spec)[0] == 0
    spec.write_text(spec.read_text().replace("updates = 5", "updates = 6"))
    code, out, err = run_cli("sweep", spec)
    assert code == 1 and out == "" and "changes run minigrid-dr-s0" in err
    assert "(updates: 5 -> 6)" in err
    spec.write_text(spec.read_text().replace("updates = 6", "updates = 5").replace("seeds = [0, 1]", "seeds = [0, 1, 2]"))
    code, out, err = run_cli("sweep", spec, "--dry-run")
    assert "minigrid-dr-s2: sfl train --env" in out and "minigrid-dr-s0: done" in out
    assert run_cli("sweep", spec)[0] == 0
    assert set(json.loads((tmp_path / "exp" / "sweep.json").read_text())["runs"]) == {
        "minigrid-dr-s0", "minigrid-dr-s1", "minigrid-dr-s2", "minigrid-sfl-s0", "minigrid-sfl-s2"}


def test_snapshots_copy_the_run_at_each_budget(tmp_path, run_cli, fake_train):
    # the fake trains 100 env steps and 1 s per update: the step budget (300) stops it at 3, the time budget
    # (5 s) at 5, the updates (4) at 4 for the run whose time budget is removed by a cell
    text = """[sweep]\nout = "{out}"\nsnapshots = true\n[[grid]]\nenvs = ["minigrid"]\nmethods = ["dr", "sfl"]
updates = 10\nstep_budget = 300\ntime_budget = "5s"
[[grid]]\nenvs = ["minigrid"]\nmethods = ["plr"]\nscore = "learnability"\nupdates = 10\nstep_budget = 300\n"""
    spec = write(tmp_path, text)
    assert run_cli("sweep", spec)[0] == 0
    exp = tmp_path / "exp"
    for name in ("minigrid-dr", "minigrid-sfl"):
        assert json.loads((exp / "steps" / name / "status.json").read_text())["updates_done"] == 3
        assert json.loads((exp / "time" / name / "status.json").read_text())["updates_done"] == 5
    log = sweeps.log_path(exp, "minigrid-dr").read_text()
    assert f"# resume to the time budget: sfl train --resume {exp}/runs/minigrid-dr --time-budget 5s --step-budget 0" \
        in log
    code, out, _ = run_cli("sweep", "status", exp, "--json")
    assert [(row["stopped_by"], row["snapshots"]) for row in json.loads(out)] == [("time", ["steps", "time"])] * 2 + [
        ("steps", ["steps"])]  # a run with a step budget only is copied at it
    assert run_cli("sweep", spec, "--dry-run")[1].count(": done") == 3


def test_a_copy_the_driver_never_took_is_taken_by_the_next_sweep(tmp_path, run_cli, fake_train):
    """A driver that ends between its trainer's exit at a budget and the copy of that budget (as the laptop
    pipeline's 60-wall SFL run did, its sweep stopped by a signal): the run is done, and the next sweep takes
    the copy it is owed instead of counting it done without one."""
    text = """[sweep]\nout = "{out}"\nsnapshots = true\n[grid]\nenvs = ["minigrid"]\nmethods = ["dr"]
updates = 10\nstep_budget = 300\ntime_budget = "5s"\n"""
    spec = write(tmp_path, text)
    assert run_cli("sweep", spec)[0] == 0
    exp = tmp_path / "exp"
    shutil.rmtree(exp / "time" / "minigrid-dr")  # the copy of the last budget, never taken
    assert run_cli("sweep", spec, "--dry-run")[1].count(": done") == 1  # nothing left to train
    code, _, err = run_cli("sweep", spec)
    assert code == 0 and "0 runs to train" in err
    assert json.loads((exp / "time" / "minigrid-dr" / "status.json").read_text())["updates_done"] == 5
    assert (exp / "time" / "minigrid-dr" / sweeps.SNAPSHOT_FILE).exists()


def test_snapshots_at_fractions_of_each_budget(tmp_path, run_cli, fake_train):
    # 100 env steps and 1 s per update: half the step budget (400) is reached at update 2, half the time budget
    # (6 s) at 3, the step budget at 4, the time budget at 6; each is a stop, so each copy is taken exactly there
    text = """[sweep]\nout = "{out}"\nsnapshots = [0.5]\n[grid]\nenvs = ["minigrid"]\nmethods = ["dr"]
updates = 10\nstep_budget = 400\ntime_budget = "6s"\n"""
    spec = write(tmp_path, text)
    assert run_cli("sweep", spec)[0] == 0
    exp = tmp_path / "exp"
    done = {label: json.loads((exp / label / "minigrid-dr" / "status.json").read_text())["updates_done"]
            for label in ("steps-0.5", "time-0.5", "steps", "time")}
    assert done == {"steps-0.5": 2, "time-0.5": 3, "steps": 4, "time": 6}
    log = sweeps.log_path(exp, "minigrid-dr").read_text()
    assert f"--out {exp}/runs/minigrid-dr --updates 10 --step-budget 200 --time-budget 3s\n" in log  # the first stops
    assert f"# resume to the steps and time-0.5 budgets: sfl train --resume {exp}/runs/minigrid-dr --step-budget " \
           f"400 --time-budget 3s\n" in log
    taken = json.loads((exp / "time-0.5" / "minigrid-dr" / sweeps.SNAPSHOT_FILE).read_text())
    assert len(taken["load_average"]) == 3 and taken["cores"] >= 1 and taken["taken_at"].endswith("+00:00")
    row = json.loads(run_cli("sweep", "status", exp, "--json")[1])[0]
    assert row["snapshots"] == ["steps-0.5", "steps", "time-0.5", "time"]
    bad = write(tmp_path, text.replace("[0.5]", "[0, 0.5]"))
    code, _, err = run_cli("sweep", bad)
    assert code != 0 and "snapshots must be true, false or a list of fractions of each budget in (0, 1]" in err


@pytest.mark.parametrize("text, expected", [
    ('[sweep]\nout = "x"\n[grid]\nenvs = ["minigrid"]\nmethods = ["dr"]\nupdate = 5\n',
     "spec.toml:6: unknown key 'update' in [grid]; did you mean updates?"),
    ('[sweep]\nout = "x"\n\n[grid]\nenvs = ["minigrid"]\nmethods = ["dr", "sfll"]\n',
     "spec.toml:6: unknown method 'sfll'; choose one of:"),
    ('[sweep]\nout = "x"\n[grid]\nenvs = ["minigrid"]\nmethods = ["dr"]\nexclude = [{ env = "minigrid" }]\n',
     "spec.toml:3: the grid is empty"),
    ('[sweep]\nout = "x"\n[grid]\nenvs = ["minigrid"]\nmethods = []\n', "spec.toml:3: the grid is empty"),
    ('[sweep]\nout = "x"\n[grid]\nenvs = ["minigrid"]\nmethods = ["dr"]\n\ntime_budget = "30 minutes"\n',
     "spec.toml:7: cannot read the duration '30 minutes'"),
    ('[sweep]\nout = "x"\n[grid]\nenvs = ["minigrid"]\nmethods = ["dr"]\nstep_budget = "5M"\n',
     "spec.toml:6: step_budget must be a positive whole number of env steps"),
    ('[sweep]\nout = "x"\n[grid]\nenvs = ["minigrid"]\nmethods = ["dr"]\nset = { "ppo.lrr" = 1 }\n',
     "spec.toml:6: run minigrid-dr: unknown config key 'ppo.lrr'; did you mean ppo.lr"),
    ('[sweep]\nout = "x"\nexecutor = "ray"\n[grid]\nenvs = ["minigrid"]\nmethods = ["dr"]\n',
     "spec.toml:3: unknown executor 'ray'"),
    ('[grid]\nenvs = ["minigrid"]\nmethods = ["dr"]\n[slurm]\npartition = "gpu"\ngpu = 1\n',
     "spec.toml:6: unknown key 'gpu' in [slurm]; did you mean gpus?"),
])
def test_bad_specs_name_their_line_and_start_nothing(tmp_path, run_cli, text, expected):
    spec = tmp_path / "spec.toml"
    spec.write_text(text)
    code, out, err = run_cli("sweep", spec, "--out", tmp_path / "exp")
    assert code == 1 and out == "" and err.startswith(f"sfl: error: {spec.parent}/{expected}"), err
    assert not (tmp_path / "exp").exists()


def test_slurm_without_sbatch_is_refused_before_anything_is_written(tmp_path, run_cli, monkeypatch):
    monkeypatch.setattr(sweeps.slurm.shutil, "which", lambda name: None)  # a machine without SLURM's commands
    code, out, err = run_cli("sweep", write(tmp_path, GRID), "--executor", "slurm")
    assert code == 1 and "the slurm executor needs sbatch on PATH" in err and not (tmp_path / "exp").exists()


def test_a_second_driver_on_one_experiment_is_refused(tmp_path):
    with sweeps.lock(tmp_path / "exp"):
        with pytest.raises(SflError, match=f"is being run by another `sfl sweep` \\(pid {os.getpid()} on "):
            with sweeps.lock(tmp_path / "exp"):
                pass
    with sweeps.lock(tmp_path / "exp"):  # released
        pass


def test_a_run_killed_before_its_first_checkpoint_starts_again(tmp_path):
    sweep = sweeps.load(write(tmp_path, GRID))
    run = sweep.runs[0]
    directory = sweeps.run_dir(sweep.out, run)
    directory.mkdir(parents=True)
    (directory / "config.json").write_text("{}")
    assert sweeps.next_step(run, sweep.out, act=False)[1].startswith("start again") and directory.exists()
    assert sweeps.next_step(run, sweep.out)[0] == run.train_args(directory) and not directory.exists()


def test_an_unreachable_slurm_is_refused_before_anything_is_written(tmp_path, run_cli, monkeypatch):
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for name, script in (("sbatch", "exit 0"), ("sinfo", "echo 'sinfo: error: Unable to contact slurm controller' >&2; exit 1")):
        (bin_dir / name).write_text(f"#!/bin/sh\n{script}\n")
        (bin_dir / name).chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")
    code, out, err = run_cli("sweep", write(tmp_path, GRID), "--executor", "slurm")
    assert code == 1 and "SLURM is not reachable from here (sinfo: sinfo: error: Unable to contact slurm controller)" in err
    assert not (tmp_path / "exp").exists()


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


def test_grown_budgets_continue_the_run_and_move_its_snapshots_to_their_new_fractions(tmp_path, run_cli, fake_train):
    # 100 env steps and 1 s per update. Budgets 400 steps / 6 s with snapshots at ½: copies at updates 2, 3, 4, 6.
    # Doubled (800 / 12 s), the old whole copies are the new halves, the old halves sit at no fraction (earlier/),
    # and the run goes on from update 6 to the new stops, at 8 and 12.
    text = """[sweep]\nout = "{out}"\nsnapshots = [0.5]\n[grid]\nenvs = ["minigrid"]\nmethods = ["dr"]
updates = 20\nstep_budget = 400\ntime_budget = "6s"\n"""
    spec = write(tmp_path, text)
    assert run_cli("sweep", spec)[0] == 0
    exp = tmp_path / "exp"
    done = lambda path: json.loads((path / "minigrid-dr" / "status.json").read_text())["updates_done"]
    spec.write_text(spec.read_text().replace("step_budget = 400", "step_budget = 800").replace('"6s"', '"12s"'))
    code, out, err = run_cli("sweep", spec, "--dry-run")
    assert code == 0 and (exp / "steps").exists() and not (exp / sweeps.EARLIER).exists()  # a dry run moves nothing
    assert ("minigrid-dr: budgets grow (step_budget: 400 -> 800; time_budget: \"6s\" -> \"12s\"); snapshots "
            "steps-0.5 -> earlier/steps-200, steps -> steps-0.5, time-0.5 -> earlier/time-3s, time -> time-0.5") in err
    assert f"sfl train --resume {exp}/runs/minigrid-dr --step-budget 800 --time-budget 12s" in out
    assert run_cli("sweep", spec)[0] == 0
    assert {label: done(exp / label) for label in ("steps-0.5", "steps", "time-0.5", "time")} == {
        "steps-0.5": 4, "steps": 8, "time-0.5": 6, "time": 12}
    assert done(exp / "earlier" / "steps-200") == 2 and done(exp / "earlier" / "time-3s") == 3
    assert not (exp / sweeps.experiment.MOVES_FILE).exists() and not (exp / ".growth-staging").exists()
    assert json.loads((exp / "sweep.json").read_text())["runs"]["minigrid-dr"]["step_budget"] == 800
    assert run_cli("sweep", spec, "--dry-run")[1].count(": done") == 1
    # ×1.5 more (1200 / 18 s): the run (at update 12) is past the new stops at 600 steps and 9 s with no copy there,
    # so it goes back to its latest copy before both (update 4, 400 steps, now earlier/steps-400) and trains again
    spec.write_text(spec.read_text().replace("step_budget = 800", "step_budget = 1200").replace('"12s"', '"18s"'))
    code, out, err = run_cli("sweep", spec, "--dry-run")
    assert "trains again from its earlier/steps-400 copy" in err and f"sfl train --resume {exp}/runs/minigrid-dr " \
        f"--step-budget 600 --time-budget 9s" in out
    assert run_cli("sweep", spec)[0] == 0
    assert {label: done(exp / label) for label in ("steps-0.5", "steps", "time-0.5", "time")} == {
        "steps-0.5": 6, "steps": 12, "time-0.5": 9, "time": 18}
    assert done(exp / "earlier" / "steps-400") == 4 and done(exp / "earlier" / "time-12s") == 12
    shrunk = spec.read_text().replace("step_budget = 1200", "step_budget = 400")
    spec.write_text(shrunk)
    code, _, err = run_cli("sweep", spec)
    assert code == 1 and "(step_budget: 1200 -> 400" in err and "only their budgets may grow" in err


def test_a_run_that_finished_its_updates_cannot_grow_and_one_without_snapshots_goes_on_to_its_new_budget(
        tmp_path, run_cli, fake_train):
    spec = write(tmp_path, GRID)
    assert run_cli("sweep", spec)[0] == 0
    grown = spec.read_text().replace("step_budget = 1e6", "step_budget = 2e6")
    spec.write_text(grown)
    code, _, err = run_cli("sweep", spec)
    assert code == 1 and "finished its 5 updates before its budgets" in err
    text = """[sweep]\nout = "{out}"\n[grid]\nenvs = ["minigrid"]\nmethods = ["dr"]\nupdates = 20\nstep_budget = 300\n"""
    (tmp_path / "other").mkdir()
    spec = write(tmp_path / "other", text)
    assert run_cli("sweep", spec)[0] == 0
    spec.write_text(spec.read_text().replace("step_budget = 300", "step_budget = 500"))
    assert run_cli("sweep", spec)[0] == 0
    status = json.loads((tmp_path / "other" / "exp" / "runs" / "minigrid-dr" / "status.json").read_text())
    assert (status["updates_done"], status["step_budget"]) == (5, 500)


def test_snapshot_moves_finish_after_a_kill_part_way(tmp_path):
    # two moves that chain (a -> b while b -> c): staged first, so a kill after the first staging loses nothing
    for name in ("a", "b"):
        (tmp_path / name / "run").mkdir(parents=True)
        (tmp_path / name / "run" / "what").write_text(name)
    # and a rewound run: its directory staged, then replaced by a copy of a snapshot (b/run after the moves)
    (tmp_path / "runs" / "run").mkdir(parents=True)
    (tmp_path / "runs" / "run" / "what").write_text("ahead")
    (tmp_path / sweeps.experiment.MOVES_FILE).write_text(json.dumps(
        {"moves": [["a/run", "b/run"], ["b/run", "c/run"]], "rewinds": [["b/run", "runs/run"]]}))
    (tmp_path / ".growth-staging").mkdir()
    os.replace(tmp_path / "a" / "run", tmp_path / ".growth-staging" / "0")  # killed here
    sweeps.experiment._finish_moves(tmp_path)
    assert (tmp_path / "b" / "run" / "what").read_text() == "a" and (tmp_path / "c" / "run" / "what").read_text() == "b"
    assert (tmp_path / "runs" / "run" / "what").read_text() == "a" and (tmp_path / "b" / "run" / "what").exists()
    assert not (tmp_path / "a" / "run").exists() and not (tmp_path / sweeps.experiment.MOVES_FILE).exists()
    assert not (tmp_path / ".growth-staging").exists()


def test_only_the_chosen_runs_grow(tmp_path, run_cli, fake_train):
    text = """[sweep]\nout = "{out}"\nsnapshots = true\n[grid]\nenvs = ["minigrid"]\nmethods = ["dr", "sfl"]
updates = 20\nstep_budget = 300\n"""
    spec = write(tmp_path, text)
    assert run_cli("sweep", spec)[0] == 0
    spec.write_text(spec.read_text().replace("step_budget = 300", "step_budget = 600"))
    code, _, err = run_cli("sweep", spec, "--only", "method=dr")
    assert code == 0 and "minigrid-dr: budgets grow" in err and "minigrid-sfl" not in err
    exp = tmp_path / "exp"
    stored = json.loads((exp / "sweep.json").read_text())["runs"]
    assert (stored["minigrid-dr"]["step_budget"], stored["minigrid-sfl"]["step_budget"]) == (600, 300)
    done = lambda path: json.loads((path / "status.json").read_text())["updates_done"]
    assert (done(exp / "steps" / "minigrid-dr"), done(exp / "steps" / "minigrid-sfl")) == (6, 3)
    assert done(exp / "earlier" / "steps-300" / "minigrid-dr") == 3 and not (exp / "earlier" / "steps-300" / "minigrid-sfl").exists()
    assert run_cli("sweep", spec)[0] == 0  # now the other one
    assert done(exp / "steps" / "minigrid-sfl") == 6


def test_a_run_that_never_started_takes_new_budgets_without_a_growth(tmp_path, run_cli, fake_train):
    """Budgets raised before a run's first start: the run that trained grows (and says so), the one that never
    started is recorded with the new budgets in silence, and trains to them."""
    text = """[sweep]\nout = "{out}"\nsnapshots = true\n[grid]\nenvs = ["minigrid"]\nmethods = ["dr", "sfl"]
updates = 20\nstep_budget = 300\n"""
    spec = write(tmp_path, text)
    assert run_cli("sweep", spec, "--only", "method=dr")[0] == 0
    exp = tmp_path / "exp"
    assert not sweeps.run_dir(exp, "minigrid-sfl").exists()
    spec.write_text(spec.read_text().replace("step_budget = 300", "step_budget = 600"))
    code, out, err = run_cli("sweep", spec, "--dry-run")
    assert code == 0 and "minigrid-dr: budgets grow (step_budget: 300 -> 600)" in err and "minigrid-sfl" not in err
    assert run_cli("sweep", spec)[0] == 0
    stored = json.loads((exp / "sweep.json").read_text())["runs"]
    assert (stored["minigrid-dr"]["step_budget"], stored["minigrid-sfl"]["step_budget"]) == (600, 600)
    done = lambda path: json.loads((path / "status.json").read_text())["updates_done"]
    assert (done(exp / "steps" / "minigrid-dr"), done(exp / "steps" / "minigrid-sfl")) == (6, 6)
    assert not (exp / "earlier" / "steps-300" / "minigrid-sfl").exists()


def test_match_steps_stops_a_run_where_the_run_it_names_stopped(tmp_path, run_cli, fake_train, monkeypatch):
    """SFL's refresh (450 more env steps at updates 1, 5, 9, ...) stops it at 550 env steps for the 500 stop and
    at 1,400 for the 1,000 one; DR (100 per update), matching it, stops at the first update past 550 and at
    1,400, not at 500 and 1,000. Two at once: DR waits for SFL's copies."""
    monkeypatch.setenv("FAKE_REFRESH", "sfl:4:450")
    monkeypatch.setenv("FAKE_SLEEP", "0.02")
    monkeypatch.setattr(sweeps.RunJob, "poll_seconds", 0.05)
    text = """[sweep]\nout = "{out}"\nconcurrent = 2\nsnapshots = [0.5]\n[grid]\nenvs = ["minigrid"]
methods = ["dr", "sfl"]\nupdates = 40\nstep_budget = 1000\nmatch_steps = "{env}-sfl"\n"""
    spec = write(tmp_path, text)
    assert [(run.name, run.match_steps) for run in sweeps.load(spec).runs] == [("minigrid-sfl", None),
                                                                             ("minigrid-dr", "minigrid-sfl")]
    code, out, _ = run_cli("sweep", spec, "--dry-run")
    assert code == 0 and "minigrid-dr: waits for minigrid-sfl's steps-0.5 copy (match_steps)" in out
    code, _, err = run_cli("sweep", spec, "--only", "method=dr")
    assert code == 1 and "run minigrid-dr stops where minigrid-sfl stopped, and it waits for" in err
    assert "--only name=minigrid-sfl" in err and not (tmp_path / "exp" / "runs" / "minigrid-dr").exists()
    assert run_cli("sweep", spec)[0] == 0
    exp = tmp_path / "exp"
    spent = lambda label, name: (lambda status: (status["step_budget"], status["total_env_steps"]))(
        json.loads((exp / label / name / "status.json").read_text()))
    assert spent("steps-0.5", "minigrid-sfl") == (500, 550) and spent("steps", "minigrid-sfl") == (1000, 1400)
    assert spent("steps-0.5", "minigrid-dr") == (550, 600) and spent("steps", "minigrid-dr") == (1400, 1400)
    assert run_cli("sweep", spec, "--dry-run")[1].count(": done") == 2
    # Doubled, both grow: their copies move (the old wholes are the new halves) and DR waits for SFL's new whole,
    # 2,250 (SFL's update 9 refreshes), to stop at the first update past it. DR alone cannot grow: its stops are SFL's.
    grown = spec.read_text().replace("step_budget = 1000", "step_budget = 2000")
    spec.write_text(grown)
    code, _, err = run_cli("sweep", spec, "--only", "method=dr", "--dry-run")
    assert code == 1 and "run minigrid-dr of" in err and "its budgets grow with minigrid-sfl's: grow both" in err
    code, out, err = run_cli("sweep", spec, "--dry-run")
    assert code == 0 and "minigrid-dr: waits for minigrid-sfl's steps copy (match_steps)" in out
    assert "minigrid-dr: budgets grow (step_budget: 1000 -> 2000); snapshots steps-0.5 -> earlier/steps-500, " \
        "steps -> steps-0.5" in err
    assert run_cli("sweep", spec)[0] == 0
    assert spent("steps-0.5", "minigrid-sfl") == (1000, 1400) and spent("steps", "minigrid-sfl") == (2000, 2250)
    assert spent("steps-0.5", "minigrid-dr") == (1400, 1400) and spent("steps", "minigrid-dr") == (2250, 2300)
    assert spent("earlier/steps-500", "minigrid-dr") == (550, 600)
    # x1.5 more: DR is past the new half (1,500) where it holds no copy, and where that stop lies is SFL's to say
    spec.write_text(grown.replace("step_budget = 2000", "step_budget = 3000"))
    code, _, err = run_cli("sweep", spec)
    assert code == 1 and "minigrid-dr" in err and "has trained past the new steps stop at 1500 where it holds no copy" in err
    assert spent("steps", "minigrid-sfl") == (2000, 2250)  # refused before anything moved
    # DR found past a stop it takes from SFL without having stopped there (its copy gone, its last stop another one)
    spec.write_text(grown)
    shutil.rmtree(exp / "steps" / "minigrid-dr")
    status_path = exp / "runs" / "minigrid-dr" / "status.json"
    status_path.write_text(json.dumps({**json.loads(status_path.read_text()), "step_budget": 1400}))
    code, out, err = run_cli("sweep", spec, "--dry-run")
    assert code == 1 and "minigrid-dr" in err and "is at 2300 env steps, past the steps stop it takes from minigrid-sfl " \
        "(2250, match_steps) without having stopped there" in err.replace("\n", "")
    for wrong, problem in (('"{env}-ppo"', "names no run of the sweep"), ('"{env}-{method}"', None)):
        spec.write_text(text.replace('"{env}-sfl"', wrong).replace("{out}", str(tmp_path / "other")))
        if problem is None:  # every run its own: nothing to match
            assert all(run.match_steps is None for run in sweeps.load(spec).runs)
            continue
        code, _, err = run_cli("sweep", spec, "--dry-run")
        assert code == 1 and f"spec.toml:10: run minigrid-dr: match_steps = 'minigrid-ppo' {problem}" in err


def test_the_laptop_artifacts_minigrid_runs_stop_where_sfl_stopped():
    """experiments/laptop/sweep.toml: on 60 walls every method but SFL (and SFL ranked by PVL, whose refresh is
    SFL's) takes SFL's step stops, and SFL trains first; the runs trained before match_steps keep their own."""
    sweep = sweeps.load(Path(__file__).parents[1] / "experiments" / "laptop" / "sweep.toml")
    matched = {run.name: run.match_steps for run in sweep.runs if run.match_steps}
    assert matched == {f"minigrid-60walls-{method}": "minigrid-60walls-sfl"
                       for method in ("dr", "plr", "accel", "plr-learnability")}
    assert sweep.runs[0].name == "minigrid-60walls-sfl"


def test_a_run_trained_with_another_configuration_than_its_spec_resolves_to_is_refused(tmp_path, run_cli, fake_train):
    """A preset changed under a started run (the same spec, another ppo.ent_coef): the sweep names the setting and
    refuses, rather than continuing the run with the configuration it started with."""
    spec = write(tmp_path, GRID)
    assert run_cli("sweep", spec)[0] == 0
    run = next(run for run in sweeps.load(spec).runs if run.name == "minigrid-dr-s0")
    config = run.config()
    trained = tmp_path / "exp" / "runs" / run.name / "config.json"
    trained.write_text(json.dumps({**config, "run": {"step_budget": 1}, "versions": {"jax": "0"}}))
    assert run_cli("sweep", spec, "--dry-run")[0] == 0  # the same settings (budgets and versions are not the spec's)
    config["ppo"]["ent_coef"] += 0.01
    del config["network"]  # a section the run's config.json lacks: added later, not a change
    trained.write_text(json.dumps(config))
    code, out, err = run_cli("sweep", spec, "--dry-run")
    assert code == 1 and out == "" and f"run minigrid-dr-s0 of {tmp_path / 'exp'} trained with another configuration" in err
    assert f"(ppo.ent_coef: {config['ppo']['ent_coef']:.2f} -> {config['ppo']['ent_coef'] - 0.01}):" in err.replace("\n", "")


def test_a_stop_just_short_of_its_budget_is_that_budget_met(tmp_path):
    """`sfl train` stops at the update boundary nearest a budget, which may be just short of it (status.json's
    `budgets_met`): the sweep copies that stop and resumes the run to the next; without the mark, a stop short of
    its budget is one it did not meet."""
    text = '[sweep]\nout = "{out}"\nsnapshots = [0.5]\n[grid]\nenvs = ["minigrid"]\nmethods = ["dr"]\nupdates = 10\n' \
           'time_budget = "6s"\n'
    sweep = sweeps.load(write(tmp_path, text))
    run = sweep.runs[0]
    directory = sweeps.run_dir(sweep.out, run)
    directory.mkdir(parents=True)
    (directory / "config.json").write_text("{}")
    (directory / "checkpoint.msgpack").write_bytes(b"x")
    status = {"state": "stopped", "updates_done": 3, "updates_total": 10, "time_budget": "3s", "wall_seconds": 2.8}
    (directory / "status.json").write_text(json.dumps(status))
    assert sweeps.next_step(run, sweep.out, act=False) == (["train", "--resume", str(directory)], "resume (stopped)")
    (directory / "status.json").write_text(json.dumps({**status, "budgets_met": ["time"]}))
    assert sweeps.next_step(run, sweep.out) == (["train", "--resume", str(directory), "--time-budget", "6s"],
                                                "resume to the time budget")
    assert json.loads((sweep.out / "time-0.5" / run.name / "status.json").read_text())["wall_seconds"] == 2.8
