"""One writer per run directory: the lock on RUN/train.lock, its holder record, refusal and take-over."""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from sfl_cli import runs
from train_support import tiny_cli_sets

ROOT = Path(__file__).resolve().parents[1]
# Holds RUN's lock in another process: prints "held" once it does, then on a line "release" leaves the
# block (a clean release), on "die" ends without leaving it (as a kill would: its record stays behind).
HOLDER = """
import os, sys
sys.path.insert(0, sys.argv[2])
from sfl_cli import runs
with runs.writing(sys.argv[1]):
    print("held", flush=True)
    if sys.stdin.readline().strip() == "die":
        os._exit(0)
"""
# Exits 1 if RUN's lock is held by some process, 0 if not (a plain POSIX probe, no sfl code).
PROBE = """
import fcntl, os, sys
descriptor = os.open(sys.argv[1], os.O_RDONLY)
try:
    fcntl.lockf(descriptor, fcntl.LOCK_SH | fcntl.LOCK_NB)
except OSError:
    sys.exit(1)
"""


def locked_elsewhere(run_dir) -> bool:
    return subprocess.run([sys.executable, "-c", PROBE, str(run_dir / runs.LOCK)]).returncode == 1


@pytest.fixture
def holder_process(tmp_path):
    child = subprocess.Popen([sys.executable, "-c", HOLDER, str(tmp_path / "run"), str(ROOT)], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "held"
    yield child
    child.kill()
    child.wait()


def test_a_second_writer_is_refused_naming_the_holder(holder_process, tmp_path, run_cli):
    run_dir = tmp_path / "run"
    record = runs.holder(run_dir)
    assert record["pid"] == holder_process.pid and record["host"] == socket.gethostname() and record["since"]
    with pytest.raises(runs.RunLocked, match=f"being trained by pid {holder_process.pid} on host "):
        with runs.writing(run_dir):
            pass
    assert locked_elsewhere(run_dir)  # the refused attempt did not disturb the holder
    code, out, err = run_cli("train", "--env", "minigrid", "--method", "dr", "--preset", "cpu",
                             *tiny_cli_sets("minigrid"), "--out", run_dir)  # refused before anything compiles
    assert code == runs.RunLocked.exit_code == 75 and out == ""
    assert f"pid {holder_process.pid}" in err and record["since"] in err and len(err.strip().splitlines()) == 1
    assert not (run_dir / runs.CONFIG).exists()
    holder_process.communicate("release\n")
    assert runs.holder(run_dir) is None and (run_dir / runs.LOCK).read_text() == ""
    told = []
    with runs.writing(run_dir, told.append) as mine:
        assert mine["pid"] == os.getpid() and told == []  # a clean release leaves nothing to take over


def test_the_lock_of_a_dead_holder_is_taken_over(holder_process, tmp_path):
    run_dir = tmp_path / "run"
    dead = holder_process.pid
    holder_process.communicate("die\n")  # gone without releasing: the kernel freed its lock, its record stays
    assert json.loads((run_dir / runs.LOCK).read_text())["pid"] == dead
    assert runs.holder(run_dir) is None
    told = []
    with runs.writing(run_dir, told.append):
        assert len(told) == 1 and told[0].startswith(f"taking over {run_dir} from pid {dead} on host "
                                                     f"{socket.gethostname()} since ")
        assert runs.holder(run_dir)["pid"] == os.getpid()


def test_the_lock_holds_within_its_own_process(tmp_path):
    """POSIX locks drop when the process closes any descriptor of the file: asking who holds it, or entering
    the lock again, from the holding process must not release it."""
    run_dir = tmp_path / "run"
    assert runs.holder(run_dir) is None and not run_dir.exists()  # asking creates nothing
    with runs.writing(run_dir) as record:
        assert locked_elsewhere(run_dir)
        assert runs.holder(run_dir) == record
        with runs.writing(run_dir) as again:
            assert again == record
        assert locked_elsewhere(run_dir) and runs.holder(run_dir) == record
    assert not locked_elsewhere(run_dir) and runs.holder(run_dir) is None


def test_a_file_in_the_way_is_refused(tmp_path):
    (tmp_path / "file").write_text("")
    with pytest.raises(runs.SflError, match="exists and is not a directory"):
        with runs.writing(tmp_path / "file"):
            pass


def test_why_a_run_stopped():
    """One reading of status.json, for `sfl report` (its words) and `sfl sweep` (its budgets)."""
    from sfl_cli import sweep

    cases = [({"state": "finished"}, "finished", "updates"),
             ({"state": "stopped", "step_budget": 100, "total_env_steps": 104}, "step budget", "steps"),
             ({"state": "stopped", "step_budget": 100, "total_env_steps": 50, "time_budget": "2m",
               "wall_seconds": 121.0}, "time budget", "time"),
             ({"state": "stopped", "time_budget": "2m", "wall_seconds": 30.0}, "stopped", None),
             # met at the update boundary nearest the budget, just short of it
             ({"state": "stopped", "step_budget": 100, "total_env_steps": 96, "budgets_met": ["steps"]}, "step budget",
              "steps"),
             ({"state": "stopped", "time_budget": "2m", "wall_seconds": 110.0, "budgets_met": ["time"]}, "time budget",
              "time"),
             ({"state": "running"}, "unfinished", None), ({"state": "interrupted"}, "unfinished", None),
             ({"state": "imported"}, "imported", None), ({}, "unknown", None)]
    for status, words, budget in cases:
        assert (runs.stopped_by(status), sweep.stopped_by(status)) == (words, budget), status
