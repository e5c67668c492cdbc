"""plots/paper-data/README.md's tables are the committed `--json` files under plots/paper-data/data/
(experiments/paper-data/tables.py makes them from the output of experiments/paper-data/run.sh), and the
tables and claim verdicts are worked out right on small hand-made reports."""

import json

from script_support import load_script

tables = load_script("experiments/paper-data/tables.py", "paper_tables")


def test_every_table_in_the_readme_is_its_data():
    names = [match["name"] for match in tables.MARKER.finditer(tables.README.read_text())]
    for env in tables.ENVS:
        assert {f"{env}/cvar", f"{env}/difference", f"{env}/dominate"} <= set(names), env
    assert "claims" in names
    assert tables.differing() == []


def stats(mean, low, high):
    return {"mean": mean, "se": 0.01, "per_seed": [mean], "ci": [low, high], "ci_level": 95, "bootstrap_samples": 10}


def difference(run, cvar):
    return {"run": run, "reference": "sfl", "mean_success": {"value": 0.0, "ci": [-0.1, 0.1]},
            "cvar": {alpha: {"value": value, "ci": [low, high]} for alpha, (value, low, high) in cvar.items()}}


def test_tables_and_verdicts_by_hand(tmp_path):
    report = {"reference": "sfl", "runs": [{"run": "sfl", "seeds": [0, 1], "cvar": {"10": stats(0.5, 0.4, 0.6), "100": stats(0.9, 0.85, 0.95)}},
                       {"run": "dr", "seeds": [0], "cvar": {"10": stats(0.2, 0.1, 0.3), "100": stats(0.88, 0.8, 0.9)}}],
              "differences": [difference("dr", {"10": (-0.3, -0.4, -0.2), "100": (-0.02, -0.05, 0.01)}),
                              difference("plr", {"10": (-0.1, -0.2, 0.05), "100": (0.03, 0.01, 0.05)})]}
    assert tables.cvar(report).splitlines()[2] == "| sfl | 2 | 0.500 [0.400, 0.600] | 0.900 [0.850, 0.950] |"
    assert tables.difference(report).splitlines()[2] == ("| dr − sfl | -0.300 [-0.400, -0.200] * | "
                                                         "-0.020 [-0.050, +0.010] |")
    assert tables.above_baselines(report) == "sfl above all 2 at no α; not resolved at α = 10 (plr)"
    assert tables.above_baselines(report, {"dr"}) == "sfl above all 1 at α = 10"
    assert tables.closest(report) == "nearest sfl: plr at every α < 100. " + tables.above_baselines(report)
    assert tables.best(report) == ("highest CVaR: sfl at every α < 100. " + tables.above_baselines(report))
    assert tables._grouped([("1", ["a", "b"]), ("2", ["a", "b"]), ("5", ["a"])], 2) == "α = 1, 2 (all 2); α = 5 (a)"
    assert tables.similar_at_100(report) == ("B − SFL at α=100 from -0.020 to +0.030; the interval excludes 0 for "
                                             "1 of 2 (plr)")
    domination = {"reference": "sfl", "comparisons": [
        {"run": "dr", "better": 0.5, "equal": 0.25, "worse": 0.25,
         "probability_of_improvement": {"value": 0.6, "ci": [0.55, 0.65]}},
        {"run": "plr", "better": 0.3, "equal": 0.4, "worse": 0.3,
         "probability_of_improvement": {"value": 0.5, "ci": [0.45, 0.55]}}]}
    assert tables.dominates(domination) == "P(SFL > B) above 1/2 (95 % CI) for dr; not for plr 0.500 [0.450, 0.550]"
    assert tables.dominate(domination).splitlines()[2] == "| dr | 50.0% | 25.0% | 25.0% | 0.600 [0.550, 0.650] |"
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "toy-cvar.json").write_text(json.dumps(report))
    assert tables.load("toy-cvar", tmp_path) == report
