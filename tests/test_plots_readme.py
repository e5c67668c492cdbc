"""plots/README.md's tables are the committed `--json` files under plots/*/data/ (experiments/laptop/tables.py
makes them), and the laptop pipeline runs end to end in its --quick form (slow tier)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from script_support import ROOT, load_script

README = ROOT / "plots" / "README.md"
tables = load_script("experiments/laptop/tables.py", "laptop_tables")
training_state = load_script("experiments/laptop/state.py", "laptop_state")
hardest_levels = load_script("experiments/laptop/hardest_levels.py", "laptop_hardest_levels")


# The tables plots/README.md shows of each group whose pipeline has finished (its time table's report.json).
STEP_KINDS = ("distribution", "ledger", "cvar", "cvar-difference", "budgets", "claims", "dominate", "test-set",
              "buffers", "score-analysis")
TIME_KINDS = ("ledger", "cvar", "cvar-difference", "budgets", "claims", "dominate", "test-set", "buffers")


def test_every_table_in_plots_readme_is_its_data():
    names = set(match["name"] for match in tables.MARKER.finditer(README.read_text()))
    groups = [path.name.removeprefix("laptop-").removesuffix("-time") for path in sorted(README.parent.glob("laptop-*-time"))
              if (path / "data" / "report.json").exists()]
    assert groups, "no laptop group has finished: run experiments/laptop/run.sh --only GROUP"
    for group in groups:
        assert {f"laptop-{group}-steps/{kind}" for kind in STEP_KINDS} <= names, group
        assert {f"laptop-{group}-time/{kind}" for kind in TIME_KINDS} <= names, group
    assert tables.differing(README) == []


def write(directory: Path, name: str, data) -> None:
    (directory / "data").mkdir(parents=True, exist_ok=True)
    (directory / "data" / name).write_text(json.dumps(data))


def test_tables_by_hand(tmp_path):
    """Two runs' files, and the rows worked out by hand."""
    figures = tmp_path / "laptop-toy-steps"
    runs = [{"run": "out/steps/toy-sfl", "cvar": {"10": {"mean": 0.25, "ci": [0.1, 0.4]}, "100": {"mean": 0.5}},
             "mean_success": {"mean": 0.5, "ci": [0.45, 0.55]},
             "levels": [{"success": {"mean": 1.0, "ci": [1.0, 1.0]}}]},
            {"run": "out/steps/toy-dr", "cvar": {"10": {"mean": 0.0, "ci": [0.0, 0.05]}, "100": {"mean": 0.125}},
             "mean_success": {"mean": 0.2}, "levels": [{"success": {"mean": 0.0}}]}]
    differences = [{"run": "out/steps/toy-dr", "reference": "out/steps/toy-sfl",
                    "cvar": {"10": {"value": -0.25, "ci": [-0.4, -0.1]}, "100": {"value": -0.375, "ci": None}}}]
    write(figures, "steps-toy-cvar.json", {"runs": runs, "differences": differences})
    write(figures, "steps-toy-test-set.json", {"runs": runs, "levels": ["Blank"]})
    for name, updates in (("toy-sfl", 3), ("toy-dr", 7)):
        write(figures, f"train-steps-{name}.json", {
            "updates_done": updates, "train_env_steps": 1_500_000, "scoring_env_steps": 0, "eval_env_steps": 250_000,
            "total_env_steps": 1_750_000, "wall_seconds": 12.4, "compile_seconds": 3.6})
    write(figures, "steps-toy-dominate.json", {"reference": "out/steps/toy-sfl", "comparisons": [
        {"run": "out/steps/toy-dr", "better": 0.5, "equal": 0.25, "worse": 0.25,
         "probability_of_improvement": {"value": 0.625, "ci": [0.5, 0.75]}}]})
    make = lambda kind: tables.make(f"laptop-toy-steps/{kind}", tmp_path).splitlines()
    assert make("cvar") == ["| method | α=10% | α=100% |", "| --- | --- | --- |",
                            "| sfl | 0.250 [0.100, 0.400] | 0.500 |", "| dr | 0.000 [0.000, 0.050] | 0.125 |"]
    assert make("cvar-difference")[2] == "| dr − sfl | -0.250 [-0.400, -0.100] | -0.375 |"
    assert make("ledger")[2:] == ["| sfl | 3 | 1.50 M | 0.00 M | 0.25 M | 1.75 M | 12 | 4 |",
                                  "| dr | 7 | 1.50 M | 0.00 M | 0.25 M | 1.75 M | 12 | 4 |"]
    assert make("dominate") == ["| against | sfl better | equal | worse | P(sfl > it) |",
                                "| --- | --- | --- | --- | --- |", "| dr | 50.0% | 25.0% | 25.0% | 0.62 [0.50, 0.75] |"]
    assert make("test-set")[2:] == ["| sfl | 0.50 [0.45, 0.55] | 1.00 [1.00, 1.00] |", "| dr | 0.20 | 0.00 |"]
    readme = tmp_path / "README.md"
    readme.write_text("text\n<!-- table: laptop-toy-steps/dominate -->\n| stale |\n<!-- end table -->\nmore\n")
    assert tables.differing(readme, tmp_path) == ["laptop-toy-steps/dominate"]
    tables.write(readme, tmp_path)
    assert tables.differing(readme, tmp_path) == [] and readme.read_text().endswith("<!-- end table -->\nmore\n")


def test_budget_table_and_figure_by_hand(tmp_path):
    """SFL − DR and SFL − PLR by budget fraction: --compare gives B − SFL, the table and figure SFL − B."""
    group = "toy-60walls"
    for fraction, dr, plr in (("0.25", -0.1, 0.05), ("1", -0.3, 0.0)):
        label = "steps" if fraction == "1" else f"steps-{fraction}"
        differences = [{"run": f"out/{label}/{group}-{method}", "reference": f"out/{label}/{group}-sfl",
                        "cvar": {"10": {"value": value, "ci": [value - 0.1, value + 0.05]}},
                        "mean_success": {"value": value / 2, "ci": None}}
                       for method, value in (("dr", dr), ("plr", plr), ("accel", 0.9))]
        spent = {"sfl": 6_258_192, "dr": 6_260_000} if fraction == "0.25" else {}  # the 1× copies say nothing
        write(tmp_path / f"laptop-{group}-steps", f"{label}-{group}-cvar.json",
              {"reference": f"out/{label}/{group}-sfl", "differences": differences,
               "runs": [{"run": f"{group}-{method}", "total_env_steps": steps} for method, steps in spent.items()]})
    assert tables.make(f"laptop-{group}-steps/budgets", tmp_path).splitlines()[0::2] == [
        "| budget fraction | difference | spent (total env steps: sfl / it) | CVaR@10% | mean success |",
        "| 0.25 | sfl − dr | 6.26 M / 6.26 M | +0.100 [+0.050, +0.200] | +0.050 |",
        "| 1 | sfl − dr | — / — | +0.300 [+0.250, +0.400] | +0.150 |"]
    assert tables.make(f"laptop-{group}-steps/budgets", tmp_path).splitlines()[3::2] == [
        "| 0.25 | sfl − plr | 6.26 M / — | -0.050 [-0.100, +0.050] | -0.025 |",
        "| 1 | sfl − plr | — / — | +0.000 [-0.050, +0.100] | +0.000 |"]
    assert tables.budget_figure(tmp_path, group).stat().st_size > 10_000  # the time table has no data: its panels stay empty
    write(tmp_path / f"laptop-{group}-steps", "distribution.json", {"unsolvable_fraction": 0.25, "unsolvable_draws": 2000})
    write(tmp_path / f"laptop-{group}-steps", f"steps-{group}-curves-total_env_steps.json", {"runs": [
        {"run": f"out/steps/{group}-dr", "metrics": {
            "probe_learnability_mean": {"x": [10, 20, 40, 60, 80], "mean": [0.1, 0.05, 0.03, 0.025, 0.02]},
            "probe_success_mean": {"x": [10, 20, 40, 60, 80], "mean": [0.2, 0.5, 0.7, 0.74, 0.745]}}}]})
    assert tables.make(f"laptop-{group}-steps/distribution", tmp_path).splitlines()[2] == \
        "| 0.250 of 2,000 | 0.100 → 0.020 | 0.200 → 0.700 → 0.740 → 0.745 | +0.005: flat |"  # ½, ¾: the first x ≥ 40, ≥ 60
    # the plateau rule: the last quarter (from the first x at or past ¾ of the last) adds less than 0.01
    assert tables.plateau({"x": [10, 20, 30, 40], "mean": [0.1, 0.2, 0.3, 0.4]}) == (pytest.approx(0.1), False)
    assert tables.plateau({"x": [10, 20, 30, 40], "mean": [0.1, 0.2, 0.5, 0.508]}) == (pytest.approx(0.008), True)
    assert tables.plateau({"x": [10, 20, 30, 40], "mean": [0.1, 0.2, 0.5, 0.525]})[1] is False  # +0.025: rising
    assert tables.plateau({"x": [10, 20, 35, 40], "mean": [0.1, 0.2, 0.5, 0.55]})[1] is False  # ¾ of 40 is 30: x 35


@pytest.mark.slow
def test_the_quick_pipeline_runs_end_to_end(tmp_path):
    """experiments/laptop/run.sh --quick: every step, and a table of each kind made from what it wrote."""
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    out, state = tmp_path / "out", tmp_path / "state"
    pipeline = lambda out: subprocess.run(
        ["bash", str(ROOT / "experiments" / "laptop" / "run.sh"), "--quick", "--out", str(out), "--state", str(state),
         "--plots", str(plots)], cwd=ROOT, env=env, capture_output=True, text=True)
    plots = out / "plots"
    result = pipeline(out)
    assert result.returncode == 0, result.stderr[-3000:]
    group = "jaxnav-fill0.3"
    for table in ("steps", "time"):
        figures = plots / f"laptop-{group}-{table}"
        assert {"cvar.png", "dominate.png", "test-set.png", "curves-total_env_steps.png",
                "curves-wall_seconds.png"} <= {path.name for path in figures.iterdir()}
        # a row per method (DR, PLR, SFL), or per method against SFL
        for kind, rows in (("ledger", 3), ("cvar", 3), ("cvar-difference", 2), ("dominate", 2), ("test-set", 3),
                           ("buffers", 3), ("budgets", 4)):  # budgets: SFL − DR and − PLR at 2 fractions
            assert tables.make(f"laptop-{group}-{table}/{kind}", plots).count("\n") == 2 + rows, kind
        page = json.loads((figures / "data" / "report.json").read_text())  # what sfl report put on the page
        assert (plots / f"laptop-{group}-{table}-report.html").stat().st_size > 10_000
        assert [run["method"] for run in page["runs"]] == ["sfl", "dr", "plr"] and len(page["headline"]) == 2
        for name in ("sfl", "dr", "plr"):  # the ledger at each budget fraction, with the load when it was copied
            for label in (f"{table}-0.5", table):
                status = json.loads((figures / "data" / f"train-{label}-{group}-{name}.json").read_text())
                assert len(status["snapshot"]["load_average"]) == 3
    half = json.loads((plots / f"laptop-{group}-steps" / "data" / f"train-steps-0.5-{group}-dr.json").read_text())
    status = json.loads((out / "steps" / f"{group}-dr" / "status.json").read_text())
    # the quick step budget (and its half), met at an update boundary next to it, on either side
    from sfl_cli import runs as run_files

    for copy, budget in ((half, 150_000), (status, 300_000)):
        rows = run_files.read_metrics(out / "steps" / f"{group}-dr")
        totals = [max(row["total_env_steps"] for row in rows if row["update"] == update)
                  for update in sorted({row["update"] for row in rows})]
        largest_update = max(after - before for before, after in zip([0, *totals], totals))
        assert "steps" in copy["budgets_met"] and abs(copy["total_env_steps"] - budget) <= largest_update, copy
    assert tables.make(f"laptop-{group}-steps/distribution", plots).count("\n") == 3
    assert tables.make(f"laptop-{group}-steps/score-analysis", plots).startswith("| score |")
    spread = json.loads((plots / f"laptop-{group}-steps" / "data" / f"{group}-policy-spread.json").read_text())
    assert spread["num_levels"] == 40 and sorted(spread["seeds"]) == ["0", "1", "2"]
    assert all(len(row["log_std"]) == 2 and 0 <= row["success_mean_action"] <= 1 for row in spread["seeds"].values())
    assert tables.make(f"laptop-{group}-steps/policy-spread", plots).count("\n") == 2 + 3
    for table in ("steps", "time"):  # which levels bound success, at the whole budgets
        hardest = json.loads((plots / f"laptop-{group}-{table}" / "data" / f"{table}-{group}-hardest.json").read_text())
        assert sum(bin_["levels"] for bin_ in hardest["bins"]) == hardest["num_levels"] == 40
        assert [run["method"] for run in hardest["runs"]] == ["sfl", "dr", "plr"]  # SFL first, as every comparison
    assert (plots / f"laptop-{group}-budgets.png").stat().st_size > 10_000
    assert "jaxnav-fill0.3 wall" in (plots / "laptop-cpu-time.log").read_text()
    # The training state: every run and snapshot, only the runs' checkpoints. On a new experiment directory (a
    # new clone) the pipeline trains nothing again, and evaluates the restored snapshots.
    for name in ("sfl", "dr", "plr"):
        assert (state / "runs" / f"{group}-{name}" / "checkpoint.msgpack").exists()
        for label in ("steps-0.5", "steps", "time-0.5", "time"):
            assert (state / label / f"{group}-{name}" / "params" / "seed-2.msgpack").exists()
    checkpoints = list(state.glob("*/*/checkpoint.msgpack"))
    assert checkpoints and {path.parts[-3] for path in checkpoints} == {"runs"}
    (plots / f"laptop-{group}-time" / "data" / "report.json").unlink()
    again = tmp_path / "again"
    result = pipeline(again)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "run directories restored" in result.stderr and not (again / "logs").exists()  # no `sfl train` ran
    page = json.loads((plots / f"laptop-{group}-time" / "data" / "report.json").read_text())
    assert [run["method"] for run in page["runs"]] == ["sfl", "dr", "plr"]


def test_claims_table_by_hand(tmp_path):
    """Each claim's verdict from its interval: SFL − B from --compare's B − SFL, P(SFL > B) against 0.5, the
    buffers' seeds, and the score correlations (step table only)."""
    group, figures = "toy-60walls", tmp_path / "laptop-toy-60walls-steps"
    differences = [{"run": f"out/steps/{group}-dr", "reference": f"out/steps/{group}-sfl",
                    "cvar": {"10": {"value": -0.2, "ci": [-0.3, -0.1]}},
                    "mean_success": {"value": 0.05, "ci": [-0.01, 0.1]}}]
    write(figures, f"steps-{group}-cvar.json", {"reference": f"out/steps/{group}-sfl", "differences": differences})
    write(figures, f"steps-{group}-dominate.json", {"comparisons": [
        {"run": f"out/steps/{group}-dr", "probability_of_improvement": {"value": 0.4, "ci": [0.35, 0.45]}}]})
    write(figures, f"steps-{group}-buffers.json", {"runs": [
        {"run": f"out/steps/{group}-sfl", "learnability_mean": {"per_seed": [0.2, 0.3, 0.25]}},
        {"run": f"out/steps/{group}-dr", "learnability_mean": {"per_seed": [0.1, 0.15, 0.05]}}]})
    write(figures, f"{group}-score-analysis-plr.json", {"scores": {
        "maxmc": {"vs_success": {"r": 0.5, "p": 0.001}}, "pvl": {"vs_success": {"r": 0.1, "p": 0.2}}}})
    assert tables.make(f"laptop-{group}-steps/claims", tmp_path).splitlines()[2:] == [
        "| CVaR@10 % higher | dr | +0.200 [+0.100, +0.300] | SFL higher, resolved |",
        "| mean success higher | dr | -0.050 [-0.100, +0.010] | not resolved |",
        "| per level: P(SFL > B) above 0.5 | dr | 0.40 [0.35, 0.45] | SFL lower, resolved |",
        "| buffer learnability higher (probe) | dr | 0.250 vs 0.100 | SFL higher, every seed |",
        "| maxmc tracks success (PLR's levels) | — | r = 0.50, p = 0.001 | tracks success, resolved |",
        "| pvl tracks success (PLR's levels) | — | r = 0.10, p = 0.2 | not resolved |"]


def test_difficulty_table_by_hand(tmp_path):
    """A row per distribution of the env, from its groups' files; a group without a time table shows —."""
    for group, unsolvable, dr_cvar in (("toy-60walls", 0.15, -0.2), ("toy-25walls", 0.01, 0.1)):
        figures = tmp_path / f"laptop-{group}-steps"
        write(figures, "distribution.json", {"unsolvable_fraction": unsolvable, "unsolvable_draws": 10000})
        write(figures, f"steps-{group}-curves-total_env_steps.json", {"runs": [
            {"run": f"out/steps/{group}-dr", "metrics": {"probe_learnability_mean": {"x": [1, 2], "mean": [0.1, 0.04]}}}]})
        write(figures, f"steps-{group}-cvar.json", {"reference": f"out/steps/{group}-sfl", "differences": [
            {"run": f"out/steps/{group}-dr", "cvar": {"10": {"value": dr_cvar, "ci": [dr_cvar - 0.1, dr_cvar + 0.1]}},
             "mean_success": {"value": 0.0, "ci": None}}]})
    write(tmp_path / "laptop-other-60walls-steps", "distribution.json", {"unsolvable_fraction": 0.5})  # another env
    write(tmp_path / "laptop-toy-90walls-steps", "distribution.json", {"unsolvable_fraction": 0.5})  # not trained yet
    write(tmp_path / "laptop-toy-60walls-steps", "train-steps-toy-60walls-dr.json", {"step_budget": 20000000})
    write(tmp_path / "laptop-toy-60walls-time", "train-time-toy-60walls-dr.json", {"time_budget": "40m"})
    assert tables.make("laptop-toy/difficulty", tmp_path).splitlines()[2:] == [
        "| 25walls | —, — | 0.010 | 0.040 | -0.100 [-0.200, +0.000] | — | +0.000 | — |",
        "| 60walls | 20 M, 40m | 0.150 | 0.040 | +0.200 [+0.100, +0.300] | — | +0.000 | — |"]


def test_hardest_levels_by_hand(tmp_path):
    """Pass-A success per run (mean over seeds) in quantile bins of the shortest path, and the levels no seed of any
    run solved; pass B and levels without a path (unsolvable) are left out. Worked out by hand."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    results = tmp_path / "results"
    results.mkdir()
    pq.write_table(pa.table({"level_id": [0, 1, 2, 3, 4], "shortest_path": pa.array([1.0, 2.0, 3.0, 4.0, None])}),
                   tmp_path / "levels.parquet")
    rows = []
    for run, seed, successes in (("toy-sfl", 0, [1.0, 0.5, 0.0, 0.0, 0.0]),
                                 ("toy-sfl", 1, [1.0, 0.0, 0.5, 0.0, 0.0]),
                                 ("toy-dr", 0, [0.5, 0.5, 0.0, 0.0, 1.0])):
        rows += [(run, run.rsplit("-", 1)[1], seed, "A", level, success) for level, success in enumerate(successes)]
    # pass B measures the worst again (each seed has one, as `sfl cvar --out` writes): not a ranking
    rows += [("toy-sfl", "sfl", 0, "B", 3, 1.0), ("toy-sfl", "sfl", 1, "B", 3, 1.0),
             ("toy-dr", "dr", 0, "B", 2, 1.0)]
    columns = ["run", "method", "seed", "pass", "level_id", "success"]
    pq.write_table(pa.table({name: [row[i] for row in rows] for i, name in enumerate(columns)}),
                   results / "per_level.parquet")
    (results / "cvar.json").write_text(json.dumps({"levels": str(tmp_path / "levels.parquet")}))
    data = hardest_levels.hardest(results, bins=2)
    assert data["num_levels"] == 4
    assert [(b["low"], b["high"], b["levels"], b["unsolved_fraction"]) for b in data["bins"]] == [
        (1.0, 2.5, 2, 0.0), (2.5, 4.0, 2, 0.5)]
    assert [(run["method"], run["success"]) for run in data["runs"]] == [("sfl", [0.625, 0.125]), ("dr", [0.5, 0.0])]
    assert data["unsolved"] == {"levels": 1, "fraction": 0.25, "shortest_path_mean": 4.0, "shortest_path_mean_all": 2.5}
    write(tmp_path / "laptop-toy-steps", "steps-toy-hardest.json", data)
    assert tables.make("laptop-toy-steps/hardest", tmp_path).splitlines() == [
        "| shortest path | levels | solved by no run | sfl | dr |", "| --- | --- | --- | --- | --- |",
        "| [1, 2.5) | 2 | 0.000 | 0.625 | 0.500 |", "| [2.5, 4] | 2 | 0.500 | 0.125 | 0.000 |"]
    assert hardest_levels.main([str(tmp_path / "nowhere")]) == 2  # no results: one line, no traceback


def _files(root: Path) -> dict[str, str]:
    return {path.relative_to(root).as_posix(): path.read_text() for path in sorted(root.rglob("*")) if path.is_file()}


def test_training_state_saves_a_group_and_restores_what_a_new_experiment_lacks(tmp_path):
    """state.py: a group's runs and snapshots, the run's checkpoint but no snapshot's, the metrics and buffers of
    the copies at whole budgets only, no lock, no partial copy, nothing of another group or of the caches; a
    directory a grown budget moved leaves the state; restoring fills a new experiment directory and never
    replaces what it holds."""
    out, state = tmp_path / "out", tmp_path / "state"
    for relative, text in {
            "sweep.json": "{}", "runs/g-dr/checkpoint.msgpack": "c", "runs/g-dr/params/seed-0.msgpack": "p",
            "runs/g-dr/train.lock": "lock", "runs/g-dr/metrics.parquet": "m", "steps-0.25/g-dr/checkpoint.msgpack": "c1",
            "steps-0.25/g-dr/params/seed-0.msgpack": "p1", "steps-0.25/g-dr/eval/levels.parquet": "e",
            "steps-0.25/g-dr/metrics.parquet": "m1", "steps-0.25/g-dr/buffer-seed-0.parquet": "b1",
            "steps-0.25/g-dr/status.json": "s1", "steps/g-dr/checkpoint.msgpack": "c2", "steps/g-dr/metrics.parquet": "m2",
            "steps/g-dr/buffer-seed-0.parquet": "b2", "steps/g-dr/eval/levels.parquet": "e2",
            "steps/.g-dr.partial/status.json": "copying", "results/g-score-analysis-plr/analysis.json": "r",
            "results/steps-g-cvar/levels.parquet": "cvar", "runs/h-dr/checkpoint.msgpack": "h",
            "jax-cache/program": "j", "logs/g-dr.log": "log", "levels/g-draws.parquet": "d"}.items():
        (out / relative).parent.mkdir(parents=True, exist_ok=True)
        (out / relative).write_text(text)
    training_state.save(out, state, "h")
    assert training_state.save(out, state, "g") == [
        "results/g-score-analysis-plr", "runs/g-dr", "steps-0.25/g-dr", "steps/g-dr"]
    assert _files(state) == {
        "results/g-score-analysis-plr/analysis.json": "r", "runs/g-dr/checkpoint.msgpack": "c",
        "runs/g-dr/params/seed-0.msgpack": "p", "runs/g-dr/metrics.parquet": "m", "runs/h-dr/checkpoint.msgpack": "h",
        "steps-0.25/g-dr/params/seed-0.msgpack": "p1", "steps-0.25/g-dr/status.json": "s1",
        "steps/g-dr/metrics.parquet": "m2", "steps/g-dr/buffer-seed-0.parquet": "b2", "sweep.json": "{}"}
    # the budget grew: the quarter copy moved to earlier/, and the run went on
    (out / "earlier" / "steps-100").mkdir(parents=True)
    os.replace(out / "steps-0.25" / "g-dr", out / "earlier" / "steps-100" / "g-dr")
    (out / "runs" / "g-dr" / "checkpoint.msgpack").write_text("c2")
    training_state.save(out, state, "g")
    assert "steps-0.25/g-dr/params/seed-0.msgpack" not in _files(state)
    assert _files(state)["earlier/steps-100/g-dr/params/seed-0.msgpack"] == "p1"
    assert _files(state)["runs/g-dr/checkpoint.msgpack"] == "c2" and _files(state)["runs/h-dr/checkpoint.msgpack"] == "h"
    # a new experiment directory that already holds a newer g-dr
    fresh = tmp_path / "fresh"
    (fresh / "runs" / "g-dr").mkdir(parents=True)
    (fresh / "runs" / "g-dr" / "checkpoint.msgpack").write_text("newer")
    assert training_state.restore(state, fresh) == [
        "earlier/steps-100/g-dr", "results/g-score-analysis-plr", "runs/h-dr", "steps/g-dr"]
    assert _files(fresh) == {**{name: text for name, text in _files(state).items() if not name.startswith("runs/g-dr/")},
                             "runs/g-dr/checkpoint.msgpack": "newer"}
    assert training_state.restore(tmp_path / "no-state", fresh) == []
