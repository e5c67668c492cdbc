"""`sfl sweep`: a spec's grid expanded into named runs (hand-worked), run by the local executor (against a stand-in
for `sfl train`, tests/fake_train.py: idempotent, resuming a killed run, snapshots at each budget), a changed spec
or configuration refused, and bad input refused before anything starts. Budgets that grow and matched stops:
tests/test_sweep_budgets.py; stopped, killed and preempted sweeps (a real one-node SLURM in the slow tier):
tests/test_sweep_stopping.py. Real training through `sfl sweep` is the laptop pipeline's test
(tests/test_plots_readme.py)."""

import json
import os
import shutil

import pytest

from sfl_cli import sweep as sweeps
from sfl_cli.errors import SflError
from sweep_support import GRID, fake_train, updates_done, write  # noqa: F401  (fake_train: a fixture)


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
        assert updates_done(exp / "steps" / name) == 3
        assert updates_done(exp / "time" / name) == 5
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
    assert updates_done(exp / "time" / "minigrid-dr") == 5
    assert (exp / "time" / "minigrid-dr" / sweeps.SNAPSHOT_FILE).exists()


def test_snapshots_at_fractions_of_each_budget(tmp_path, run_cli, fake_train):
    # 100 env steps and 1 s per update: half the step budget (400) is reached at update 2, half the time budget
    # (6 s) at 3, the step budget at 4, the time budget at 6; each is a stop, so each copy is taken exactly there
    text = """[sweep]\nout = "{out}"\nsnapshots = [0.5]\n[grid]\nenvs = ["minigrid"]\nmethods = ["dr"]
updates = 10\nstep_budget = 400\ntime_budget = "6s"\n"""
    spec = write(tmp_path, text)
    assert run_cli("sweep", spec)[0] == 0
    exp = tmp_path / "exp"
    done = {label: updates_done(exp / label / "minigrid-dr")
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
