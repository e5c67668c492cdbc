"""`sfl sweep` when a spec's budgets grow: the run goes on from where it stopped (or from its latest copy before a
new stop it has passed), its snapshots move to their new fractions, a move killed part way finishes, only the
chosen runs grow; and `match_steps`, a run stopping where the run it names stopped. Against the stand-in trainer
(tests/fake_train.py)."""

import json
import os
import shutil
from pathlib import Path

from sfl_cli import sweep as sweeps
from sweep_support import GRID, fake_train, updates_done, write  # noqa: F401  (fake_train: a fixture)


# One DR run, 100 env steps and 1 s per update (the stand-in), budgets 400 steps / 6 s with snapshots at ½:
# copies at updates 2 (200 steps), 3 (3 s), 4 (400 steps) and 6 (6 s).
HALVES = """[sweep]\nout = "{out}"\nsnapshots = [0.5]\n[grid]\nenvs = ["minigrid"]\nmethods = ["dr"]
updates = 20\nstep_budget = 400\ntime_budget = "6s"\n"""


def test_grown_budgets_continue_the_run_and_move_its_snapshots_to_their_new_fractions(tmp_path, run_cli, fake_train):
    # HALVES doubled (800 / 12 s): the old whole copies are the new halves, the old halves sit at no fraction
    # (earlier/), and the run goes on from update 6 to the new stops, at 8 and 12.
    spec = write(tmp_path, HALVES)
    assert run_cli("sweep", spec)[0] == 0
    exp = tmp_path / "exp"
    done = lambda path: updates_done(path / "minigrid-dr")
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


def test_a_grown_run_whose_copies_hold_no_checkpoint_trains_again_from_the_start(tmp_path, run_cli, fake_train):
    # HALVES grown x1.5 (600 / 9 s): the run is past the new stops at 300 steps and 4.5 s with no copy there; its
    # copy before both (update 2) is kept without its checkpoint, as experiments/laptop/state.py keeps copies, so
    # there is nothing to train on from: it starts again.
    spec = write(tmp_path, HALVES)
    assert run_cli("sweep", spec)[0] == 0
    exp = tmp_path / "exp"
    for label in ("steps-0.5", "steps", "time-0.5", "time"):
        (exp / label / "minigrid-dr" / "checkpoint.msgpack").unlink()
    spec.write_text(spec.read_text().replace("step_budget = 400", "step_budget = 600").replace('"6s"', '"9s"'))
    code, out, err = run_cli("sweep", spec, "--dry-run")
    assert code == 0 and ("trains again from the start (its copies before that stop hold no checkpoint to train on "
                          "from)") in err
    assert "sfl train --env minigrid --method dr" in out and "--resume" not in out
    assert run_cli("sweep", spec)[0] == 0
    assert {label: updates_done(exp / label / "minigrid-dr") for label in ("steps-0.5", "steps", "time")} == {
        "steps-0.5": 3, "steps": 6, "time": 9}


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
    assert (updates_done(exp / "steps" / "minigrid-dr"), updates_done(exp / "steps" / "minigrid-sfl")) == (6, 3)
    assert updates_done(exp / "earlier" / "steps-300" / "minigrid-dr") == 3
    assert not (exp / "earlier" / "steps-300" / "minigrid-sfl").exists()
    assert run_cli("sweep", spec)[0] == 0  # now the other one
    assert updates_done(exp / "steps" / "minigrid-sfl") == 6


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
    assert (updates_done(exp / "steps" / "minigrid-dr"), updates_done(exp / "steps" / "minigrid-sfl")) == (6, 6)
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
