"""`sfl curves` on run directories written by hand (config.json + metrics.parquet of known values)."""

import json
import math
import re

import numpy as np
import pytest

from sfl_cli import runs
from sfl_cli.analysis import curves
from sfl_cli.errors import SflError

NAN = math.nan
# Run "dr", seeds 0 and 1, 4 updates, the test set evaluated after updates 1 and 3 (eval.every = 2).
RETURNS = {0: [1, 2, 3, 4], 1: [3, 4, 5, 8]}
TEST = {0: {1: {"a": 0.0, "b": 0.4}, 3: {"a": 0.4, "b": 0.8}}, 1: {1: {"a": 0.2, "b": 0.6}, 3: {"a": 1.0, "b": 1.0}}}
LEVELS_SUCCESS = {0: [NAN, 0.5, 0.5, 0.5], 1: [NAN, NAN, 0.3, 0.7]}  # no finite value at update 0
EVAL_STEPS = [0, 10, 10, 20]  # cumulative


def ledger(update):
    train = (update + 1) * 100
    return {"env_steps": train, "train_env_steps": train, "scoring_env_steps": 0, "eval_env_steps": EVAL_STEPS[update],
            "total_env_steps": train + EVAL_STEPS[update], "wall_seconds": (update + 1) * 1.5,
            "compile_seconds": 2.0}


def write_run(path, env="minigrid", method="dr", rows=()):
    path.mkdir()
    seeds = sorted({row["seed"] for row in rows})
    runs.write_json(path / runs.CONFIG, {"env": {"name": env, "params": {}}, "method": method, "preset": "cpu",
                                         "seed": seeds[0], "seeds": len(seeds)})
    runs.write_metrics(path, list(rows))
    return path


def dr_rows():
    rows = []
    for update in range(4):
        for seed in (0, 1):
            row = {"update": update, "seed": seed, **ledger(update), "mean_return": float(RETURNS[seed][update]),
                   "levels_success_mean": LEVELS_SUCCESS[seed][update]}
            if update in TEST[seed]:
                levels = TEST[seed][update]
                row["test_success"] = sum(levels.values()) / len(levels)
                row.update({f"test_success/{name}": value for name, value in levels.items()})
            rows.append(row)
    return rows


@pytest.fixture
def dr_run(tmp_path):
    return write_run(tmp_path / "dr", rows=dr_rows())


@pytest.fixture
def sfl_run(tmp_path):
    """One seed (seed 3): SE is undefined."""
    rows = [{"update": update, "seed": 3, **ledger(update), "mean_return": float(update),
             **({"test_success": 0.5, "test_success/a": 0.25, "test_success/b": 0.75} if update % 2 else {})}
            for update in range(4)]
    return write_run(tmp_path / "sfl", method="sfl", rows=rows)


@pytest.fixture
def old_run(tmp_path):
    """A run written before the compute ledger: env_steps only."""
    rows = [{"update": update, "seed": 0, "env_steps": (update + 1) * 100, "mean_return": 1.0} for update in range(3)]
    return write_run(tmp_path / "old", rows=rows)


def close(values):
    return pytest.approx(values, abs=1e-12)


def test_mean_se_and_per_seed_against_total_env_steps(dr_run):
    report = curves.curves([dr_run])
    assert report["x"] == "total_env_steps" and report["metrics"] == ["test_success", "mean_return"]
    run = report["runs"][0]
    assert (run["run"], run["method"], run["seeds"]) == (str(dr_run), "dr", [0, 1])
    returns = run["metrics"]["mean_return"]
    assert returns["x"] == [100, 210, 310, 420]  # train + eval steps, as ints
    assert returns["mean"] == close([2, 3, 4, 6])
    assert returns["se"] == close([1, 1, 1, 2])  # two seeds: SE = |a − b| / 2
    assert returns["per_seed"] == {"0": [1, 2, 3, 4], "1": [3, 4, 5, 8]}
    test = run["metrics"]["test_success"]  # only the updates where it was logged
    assert test["x"] == [210, 420]
    assert test["mean"] == close([0.3, 0.8])
    assert test["se"] == close([0.1, 0.2])
    assert test["per_seed"] == {"0": close([0.2, 0.6]), "1": close([0.4, 1.0])}


def test_the_x_counter_is_chosen(dr_run):
    by_x = {x: curves.curves([dr_run], ["test_success"], x)["runs"][0]["metrics"]["test_success"]["x"]
            for x in curves.X_AXES}
    assert by_x == {"updates": [2, 4], "train_env_steps": [200, 400], "total_env_steps": [210, 420],
                    "wall_seconds": [3.0, 6.0]}


def test_a_seed_without_a_value_is_left_out_of_that_point(dr_run):
    level = curves.curves([dr_run], ["levels_success_mean"])["runs"][0]["metrics"]["levels_success_mean"]
    assert level["x"] == [210, 310, 420]  # update 0: no seed has a finite value
    assert level["mean"] == close([0.5, 0.4, 0.6])
    assert level["se"][0] is None and level["se"][1:] == close([0.1, 0.1])  # one seed at update 1
    assert level["per_seed"] == {"0": [0.5, 0.5, 0.5], "1": [None, 0.3, 0.7]}


def test_moving_average_by_hand():
    values = np.array([[1.0, NAN, 3.0, 5.0, 9.0]])
    assert curves.moving_average(values, 1)[0][[0, 2, 3, 4]].tolist() == [1, 3, 5, 9]
    assert curves.moving_average(values, 2)[0].tolist() == [1, 1, 3, 4, 7]  # NaN skipped, fewer at the start
    assert curves.moving_average(values, 3)[0].tolist() == [1, 1, 2, 4, 17 / 3]
    assert curves.moving_average(values, 10)[0].tolist() == [1, 1, 2, 3, 4.5]
    assert np.isnan(curves.moving_average(np.array([NAN, NAN, 2.0]), 2)[:2]).all()


def test_smoothing_applies_to_each_seed_before_the_mean(dr_run):
    report = curves.curves([dr_run], ["mean_return"], "updates", smooth=2)
    returns = report["runs"][0]["metrics"]["mean_return"]
    assert report["smooth"] == 2 and returns["x"] == [1, 2, 3, 4]
    assert returns["per_seed"] == {"0": [1, 1.5, 2.5, 3.5], "1": [3, 3.5, 4.5, 6.5]}
    assert returns["mean"] == close([2, 2.5, 3.5, 5])
    assert returns["se"] == close([1, 1, 1, 1.5])


def test_per_level_replaces_test_success_by_its_levels(dr_run, sfl_run):
    report = curves.curves([dr_run, sfl_run], per_level=True)
    assert report["metrics"] == ["test_success/a", "test_success/b", "mean_return"]
    dr, sfl = report["runs"]
    assert dr["metrics"]["test_success/a"]["mean"] == close([0.1, 0.7])
    assert dr["metrics"]["test_success/b"]["mean"] == close([0.5, 0.9])
    assert sfl["metrics"]["test_success/b"] == {"x": [210, 420], "mean": [0.75, 0.75], "se": [None, None],
                                                "per_seed": {"3": [0.75, 0.75]}}


def test_errors_name_what_is_missing(dr_run, old_run, tmp_path):
    with pytest.raises(SflError, match=r"old predates the compute ledger .*no total_env_steps.*--x: updates$"):
        curves.curves([old_run], ["mean_return"])
    assert curves.curves([old_run], ["mean_return"], "updates")["runs"][0]["metrics"]["mean_return"]["x"] == [1, 2, 3]
    with pytest.raises(SflError, match=r"old has no metric test_success \(it logs: mean_return\)"):
        curves.curves([dr_run, old_run], x="updates")
    jaxnav = write_run(tmp_path / "nav", env="jaxnav", rows=dr_rows())
    with pytest.raises(SflError, match=r"different envs \(.*dr \(minigrid\), .*nav \(jaxnav\)\)"):
        curves.curves([dr_run, jaxnav])
    with pytest.raises(SflError, match="--per-level draws test_success"):
        curves.curves([dr_run], ["mean_return"], per_level=True)
    with pytest.raises(SflError, match="--smooth must be at least 1"):
        curves.curves([dr_run], smooth=0)


def test_rows_written_before_the_ledger_are_named(tmp_path):
    rows = dr_rows()
    for row in rows[:2]:  # update 0 of both seeds, as a resumed pre-ledger run would have
        del row["total_env_steps"]
    run = write_run(tmp_path / "resumed", rows=rows)
    with pytest.raises(SflError, match=r"predates the compute ledger at 1 of its logged updates \(from update 0"):
        curves.curves([run], ["mean_return"])


def test_cli_json_equals_the_library(dr_run, sfl_run, run_cli):
    code, out, err = run_cli("curves", dr_run, sfl_run, "--json", "--metric", "mean_return", "--x", "train_env_steps")
    assert code == 0, err
    report = json.loads(out)
    assert report == curves.curves([dr_run, sfl_run], ["mean_return"], "train_env_steps")
    assert report["runs"][1]["metrics"]["mean_return"]["se"] == [None] * 4


def test_cli_table_names_the_counter(dr_run, sfl_run, run_cli):
    code, out, err = run_cli("curves", dr_run, sfl_run, "--smooth", "2")
    assert code == 0, err
    assert "dr (dr on minigrid, 2 seed(s)) against total_env_steps" in out and "sfl (sfl on minigrid, 1 seed(s))" in out
    assert "moving average over 2 points" in out
    rows = [re.split(r"\s{2,}", line.strip()) for line in out.splitlines() if "mean_return" in line]
    assert rows == [["mean_return", "4", "420", "2.000 ± 1.000", "5.000 ± 1.500"],  # x reached, first, last (W = 2)
                    ["mean_return", "4", "420", "0.000 ± —", "2.500 ± —"]]  # one seed: no SE


@pytest.mark.parametrize("problem", ["old", "env", "x"])
def test_cli_errors_are_one_line(problem, dr_run, old_run, tmp_path, run_cli):
    figure = tmp_path / "curves.png"
    args = {"old": [old_run], "env": [dr_run, write_run(tmp_path / "nav", env="jaxnav", rows=dr_rows())],
            "x": [dr_run, "--x", "env_steps"]}[problem]
    code, out, err = run_cli("curves", *args, "--plot", figure)
    assert code != 0 and out == "" and not figure.exists()
    assert len(err.strip().splitlines()) == 1 and err.startswith("sfl: error: ") and "Traceback" not in err


def test_cli_plot_writes_a_png(dr_run, sfl_run, run_cli, tmp_path):
    figure = tmp_path / "curves.png"
    code, out, err = run_cli("curves", dr_run, sfl_run, "--per-level", "--plot", figure)
    assert code == 0, err
    assert f"wrote {figure}" in err
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_table_counters_are_compact():
    from sfl_cli.cli.analysis import _count

    assert [_count(value) for value in (112_721_920, 13_107_200, 2_500, 420, 6.0, None)] == [
        "112.7M", "13.11M", "2.5k", "420", "6", "—"]


def test_json_of_a_trained_run_equals_the_parquet_means(tiny_minigrid_runs, run_cli):
    import pyarrow.parquet as pq

    run = tiny_minigrid_runs["dr"]  # 2 seeds, 4 updates
    code, out, err = run_cli("curves", run, "--metric", "mean_return", "--x", "updates", "--json")
    assert code == 0, err
    curve = json.loads(out)["runs"][0]["metrics"]["mean_return"]
    frame = pq.read_table(run / runs.METRICS).to_pandas()
    by_update = frame.groupby("update")["mean_return"]
    assert curve["x"] == [update + 1 for update in by_update.mean().index]
    assert curve["mean"] == close(by_update.mean().tolist())
    assert curve["se"] == close((by_update.std(ddof=1) / np.sqrt(2)).tolist())


def test_ci_band_over_two_seeds_by_hand(dr_run, run_cli):
    """Two seeds a, b: the resampled means are a, (a+b)/2 and b with probabilities 1/4, 1/2, 1/4, so the
    95 % percentile interval is [min(a, b), max(a, b)] at every point."""
    code, out, _ = run_cli("curves", dr_run, "--metric", "mean_return", "--x", "updates", "--ci", 95, "--json")
    report = json.loads(out)
    curve = report["runs"][0]["metrics"]["mean_return"]
    assert code == 0 and report["band"] == "ci" and report["ci_level"] == 95 and report["bootstrap_samples"] == 2000
    assert curve["ci"] == [[min(a, b) for a, b in zip(RETURNS[0], RETURNS[1])],
                           [max(a, b) for a, b in zip(RETURNS[0], RETURNS[1])]]
    again = json.loads(run_cli("curves", dr_run, "--metric", "mean_return", "--ci", 95, "--json")[1])
    assert again == json.loads(run_cli("curves", dr_run, "--metric", "mean_return", "--ci", 95, "--json")[1])
    code, out, err = run_cli("curves", dr_run, "--ci", 120)
    assert code == 1 and out == "" and "--ci 120" in err and len(err.strip().splitlines()) == 1


def test_a_run_being_trained_says_so(dr_run, run_cli):
    """`sfl curves` and `sfl info` on a run whose lock a process holds (here: this one) say so in one line on
    stderr and name the holder in the JSON; once it is released they say nothing."""
    runs.write_json(dr_run / runs.STATUS, {"state": "running", "updates_done": 3, "updates_total": 10})
    with runs.writing(dr_run) as holder:
        for command in (["curves", dr_run, "--metric", "mean_return"], ["info", dr_run]):
            code, out, err = run_cli(*command, "--json")
            lines = [line for line in err.splitlines() if "being trained now" in line]
            assert code == 0 and len(lines) == 1, err
            assert f"pid {holder['pid']}" in lines[0] and "(3 of 10 updates)" in lines[0]
            report = json.loads(out)
            if command[0] == "curves":
                assert report["runs"][0]["trained_by"] == holder and report["warnings"] == lines
            else:
                assert report["trained_by"] == holder and report["training_warning"] == lines[0]
    for command in (["curves", dr_run, "--metric", "mean_return"], ["info", dr_run]):
        code, out, err = run_cli(*command, "--json")
        assert code == 0 and "being trained" not in err
        report = json.loads(out)
        assert (report["runs"][0]["trained_by"], report["warnings"]) == (None, []) if command[0] == "curves" else (
            report["trained_by"] is None)
