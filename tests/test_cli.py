"""The `sfl` command line end to end: real runs, `--json`, and bad input (one line, exit != 0, no file)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from sfl_cli import __version__, levelsets

SHIPPED = Path(__file__).resolve().parents[1] / "levelsets"



def test_version_and_help(run_cli):
    assert run_cli("--version")[:2] == (0, f"sfl {__version__}\n")
    code, out, _ = run_cli("sample-levels", "--help")
    assert code == 0 and "--solvable-only" in out and "--set" in out


def test_progress_is_logged_as_lines_when_stderr_is_not_a_terminal(capsys, monkeypatch):
    from sfl_cli.cli import common

    for every, expected in ((0.0, ["collect: 2/4", "collect: 4/4"]), (1e9, ["collect: 4/4"])):
        monkeypatch.setattr(common, "LOG_EVERY", every)
        with common.progress_bar() as progress:
            task = progress.add_task("collect", total=4)
            progress.update(task, completed=2)
            progress.update(task, completed=4)
        lines = capsys.readouterr().err.strip().splitlines()
        assert [line.split(" · ")[0] for line in lines] == expected, lines
        assert "elapsed" in lines[-1] and "ETA" not in lines[-1]  # a finished task has no ETA


def test_render_captions_say_what_a_level_is():
    from sfl_cli import plotting

    rulesets = pq.read_table(SHIPPED / "xland-10k.parquet").slice(0, 3)
    assert plotting._caption_details(rulesets) == [
        f"{rules} rules · chain depth {depth}"
        for rules, depth in zip(rulesets["num_rules"].to_pylist(), rulesets["chain_depth"].to_pylist())]
    mazes = pq.read_table(SHIPPED / "minigrid_holdout.parquet")
    assert all(detail.startswith("solvable · path ") for detail in plotting._caption_details(mazes))


def test_sample_levels_json_and_determinism(run_cli, tmp_path):
    first, second = tmp_path / "a.parquet", tmp_path / "b.parquet"
    code, out, _ = run_cli("sample-levels", "--env", "minigrid", "-n", 64, "--seed", 5, "--solvable-only",
                       "--set", "n_walls=30", "--unsolvable-draws", 0, "-o", first, "--json")
    assert code == 0
    summary = json.loads(out)  # stdout is only the data
    assert summary["levels"] == 64 and summary["env_params"]["n_walls"] == 30
    assert summary["metrics"]["solvable"]["mean"] == 1.0 and 0 < summary["acceptance_rate"] <= 1
    assert summary["metrics"]["n_walls"]["max"] <= 30
    assert "unsolvable_fraction" not in summary  # --unsolvable-draws 0: not measured
    assert run_cli("sample-levels", "--env", "minigrid", "-n", 64, "--seed", 5, "--solvable-only",
               "--set", "n_walls=30", "--unsolvable-draws", 0, "-o", second)[0] == 0
    np.testing.assert_array_equal(levelsets.read(first).levels.wall_map, levelsets.read(second).levels.wall_map)


def test_sample_levels_table(run_cli, tmp_path):
    code, out, _ = run_cli("sample-levels", "--env", "minigrid", "-n", 20, "-o", tmp_path / "t.parquet")
    assert code == 0 and "solvable fraction" in out and "mean shortest_path" in out
    assert "unsolvable fraction" in out and "of 20 draws of the training sampler" in out


def test_sample_levels_unsolvable_fraction(run_cli, tmp_path):
    """Without walls every Minigrid level is solvable: the training sampler's unsolvable fraction is 0."""
    path = tmp_path / "open.parquet"
    code, out, err = run_cli("sample-levels", "--env", "minigrid", "-n", 16, "--solvable-only", "--set", "n_walls=0",
                             "--unsolvable-draws", 16, "-o", path, "--json")
    assert code == 0, err
    summary = json.loads(out)
    assert summary["unsolvable_fraction"] == 0.0 and summary["unsolvable_draws"] == 16
    code, out, _ = run_cli("info", path)
    assert code == 0 and "unsolvable fraction" in out and "0.000 of 16 draws" in out
    code, _, err = run_cli("sample-levels", "--env", "minigrid", "-n", 4, "--solvable-only", "--unsolvable-draws", -1,
                           "-o", tmp_path / "bad.parquet")
    assert code != 0 and "--unsolvable-draws must be 0 or more" in err and not (tmp_path / "bad.parquet").exists()


def test_jaxnav_multi_solvable_for_every_agent(run_cli, tmp_path):
    path = tmp_path / "multi.parquet"
    code, out, _ = run_cli("sample-levels", "--env", "jaxnav-multi", "-n", 200, "--solvable-only", "--unsolvable-draws",
                           0, "-o", path, "--json")
    assert code == 0 and json.loads(out)["metrics"]["solvable"]["mean"] == 1.0
    level_set = levelsets.read(path)
    assert level_set.levels.start_pos.shape == (200, 4, 2)


def test_info(run_cli):
    code, out, _ = run_cli("info", SHIPPED / "minigrid_holdout.parquet", "--json")
    info = json.loads(out)
    assert code == 0 and info["env"] == "minigrid" and info["levels"] == 8 and "name" in info["columns"]
    code, out, _ = run_cli("info", SHIPPED / "minigrid-10k.parquet")
    assert code == 0 and "10,000" in out and "unsolvable fraction" in out and "of 2,000 draws" in out  # stored


def test_render(run_cli, tmp_path):
    output = tmp_path / "holdout.png"
    code, _, err = run_cli("render", SHIPPED / "minigrid_holdout.parquet", "--first", 8, "-o", output)
    assert code == 0 and output.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and "8 levels" in err
    code, _, _ = run_cli("render", SHIPPED / "jaxnav_test_maps.parquet", "--index", "0,3,17", "-o", tmp_path / "n.png")
    assert code == 0 and (tmp_path / "n.png").exists()


BAD_INPUTS = [
    (["sample-levels", "--env", "chess", "-n", 5], "unknown env 'chess'; choose one of: minigrid, jaxnav"),
    (["sample-levels", "--env", "minigrid", "-n", 0], "-n must be positive"),
    (["sample-levels", "--env", "minigrid", "-n", 5, "--set", "walls=3"], "valid keys: height, max_steps, n_walls, width"),
    (["sample-levels", "--env", "minigrid", "-n", 5, "--set", "n_walls=many"], "not a valid int"),
    (["sample-levels", "--env", "minigrid", "-n", 5, "--set", "n_walls"], "--set expects KEY=VALUE"),
    (["sample-levels", "--env", "jaxnav", "-n", 5, "--set", "fill=1.5"], "fill must be in [0, 1)"),
    (["sample-levels", "--env", "jaxnav-multi", "-n", 5, "--set", "num_agents=90"], "free interior cells"),
    (["sample-levels", "--env", "minigrid"], "Missing option"),
]


@pytest.mark.parametrize("args,message", BAD_INPUTS)
def test_bad_sample_arguments(run_cli, tmp_path, args, message):
    output = tmp_path / "never.parquet"
    code, out, err = run_cli(*args, "-o", output)
    assert code != 0 and out == ""
    assert message in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


def test_bad_files(run_cli, tmp_path):
    (tmp_path / "notes.txt").write_text("hello")
    cases = [
        (["info", tmp_path / "missing.parquet"], "no such file"),
        (["info", tmp_path / "notes.txt"], "is not a Parquet file"),
        (["render", tmp_path / "notes.txt", "-o", tmp_path / "x.png"], "is not a Parquet file"),
        (["render", SHIPPED / "minigrid_holdout.parquet", "--index", "3,8", "-o", tmp_path / "x.png"], "index 8 is out of range"),
        (["render", SHIPPED / "minigrid_holdout.parquet", "--index", "a", "-o", tmp_path / "x.png"], "comma-separated integers"),
        (["sample-levels", "--env", "minigrid", "-n", 3, "-o", tmp_path / "no" / "x.parquet"], "does not exist"),
        (["sample-levels", "--env", "minigrid", "-n", 3, "-o", tmp_path / "notes.txt"], "already exists; pass --force"),
    ]
    for args, message in cases:
        code, out, err = run_cli(*args)
        assert code != 0 and out == "" and message in err and len(err.strip().splitlines()) == 1, (args, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]
    assert (tmp_path / "notes.txt").read_text() == "hello"


def test_installed_entry_point_has_no_traceback(tmp_path):
    """The real console script: an error is one line on stderr and exit code 1."""
    result = subprocess.run([Path(sys.executable).parent / "sfl", "info", tmp_path / "nothing.parquet"],
                            capture_output=True, text=True)
    assert result.returncode == 1 and result.stdout == ""
    assert result.stderr.strip().splitlines() == [f"sfl: error: {tmp_path / 'nothing.parquet'}: no such file"]
