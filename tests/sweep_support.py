"""What the `sfl sweep` tests share: the stand-in for `sfl train` (tests/fake_train.py), a driver that runs
`sfl sweep` in a process of its own with it, a small grid spec, and the fixture that puts the stand-in in place."""

import json
import sys
from pathlib import Path

import pytest

from sfl_cli import sweep as sweeps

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


def updates_done(run_directory):
    """The updates a run (or a copy of one) had made, from its status.json."""
    return json.loads((run_directory / "status.json").read_text())["updates_done"]
