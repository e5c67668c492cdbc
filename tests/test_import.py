"""Per-level results made elsewhere (docs/import.md): `sfl import-results` on small files the tests write in
both layouts, CVaR and P(A > B) on them worked by hand, every bad input as one line with nothing written,
the one-pass seed warning, level sets that differ, and the round trip export -> import -> `sfl cvar`."""

import json

import pytest
from minigrid_support import write_solvable_levels

from sfl_cli.evaluate import imported

# Two training seeds on four levels (env-id 0..3): pass A ranks, pass B measures.
PASS_A = {0: [1.0, 0.0, 0.5, 0.25], 1: [0.0, 1.0, 1.0, 0.5]}
PASS_B = {0: [0.9, 0.2, 0.6, 0.3], 1: [0.1, 0.8, 1.0, 0.4]}
RETURNS = [2.0, -1.0, 0.5, 0.25]
# Ranked by pass A (ties in env-id order): seed 0 -> 1, 3, 2, 0; seed 1 -> 0, 3, 1, 2.
CVAR = {"25": (0.2 + 0.1) / 2,                                # the single worst level
        "50": ((0.2 + 0.3) / 2 + (0.1 + 0.4) / 2) / 2,
        "75": ((0.2 + 0.3 + 0.6) / 3 + (0.1 + 0.4 + 0.8) / 3) / 2,  # seed 1: the tie at 1.0 takes env-id 1
        "100": (1.75 / 4 + 2.5 / 4) / 2}                      # the mean pass-A success
ALPHAS = ("--alpha", 25, "--alpha", 50, "--alpha", 75, "--alpha", 100)


def write_csv(path, header, rows):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(",".join(header) + "\n" + "".join(",".join(map(str, row)) + "\n" for row in rows))
    return path


def sfl_layout(root, groups=None, count=4):
    """The SFL repository's layout: root/eval_4_envs_seed_<P>/<group>/<seed>.csv (env-id, win-rates, returns)."""
    groups = groups or {"rsim_learnability_single_v4": (PASS_A, PASS_B), "my_method": (PASS_B, PASS_A)}
    for group, passes in groups.items():
        for pass_index, per_seed in enumerate(passes):
            for seed, values in per_seed.items():
                write_csv(root / f"eval_{count}_envs_seed_{pass_index}" / group / f"{seed}.csv",
                          ("env-id", "win-rates", "returns"),
                          [(level, value, RETURNS[level]) for level, value in enumerate(values)])
    return root


def long_rows(run="ours", passes=(PASS_A, PASS_B), pass_names=("A", "B")):
    return [(run, seed, pass_name, level, value, RETURNS[level])
            for pass_name, per_seed in zip(pass_names, passes) for seed, values in per_seed.items()
            for level, value in enumerate(values)]


LONG = ("run", "seed", "pass", "level_id", "success", "return")


def cvar_means(report, run=0):
    return {alpha: stats["mean"] for alpha, stats in report["runs"][run]["cvar"].items()}


def test_sfl_layout_by_hand(run_cli, tmp_path):
    code, out, err = run_cli("import-results", sfl_layout(tmp_path / "src"), "--env", "jaxnav", "--out",
                             tmp_path / "out", "--label", "my_method=mine", "--json")
    assert code == 0, err
    summary = json.loads(out)
    assert summary["level_set"] == "jaxnav/eval_4_envs" and summary["num_levels"] == 4
    assert {run["run"]: run["group"] for run in summary["runs"]} == {"sfl": "rsim_learnability_single_v4",
                                                                     "mine": "my_method"}
    info = json.loads((tmp_path / "out" / "sfl" / "imported.json").read_text())
    assert info["env"] == "jaxnav" and info["seeds"] == [0, 1] and info["method"] == "sfl"
    code, out, err = run_cli("cvar", tmp_path / "out" / "sfl", tmp_path / "out" / "mine", *ALPHAS, "--json",
                             "--compare", tmp_path / "out" / "sfl", "--ci", 95, "--bootstrap-samples", 200)
    assert code == 0, err
    report = json.loads(out)
    assert report["num_levels"] == 4 and report["levels"] == "jaxnav/eval_4_envs" and report["episodes"] is None
    assert cvar_means(report) == pytest.approx(CVAR)
    assert report["runs"][0]["cvar"]["25"]["per_seed"] == pytest.approx([0.2, 0.1])
    assert report["runs"][0]["state"] == "imported" and report["runs"][0]["ci_over"] == "seeds and levels"
    # the other group swaps the passes: ranked by PASS_B, measured by PASS_A
    swapped = {"25": (0.0 + 0.0) / 2, "100": (2.0 / 4 + 2.3 / 4) / 2}
    assert {alpha: cvar_means(report, 1)[alpha] for alpha in swapped} == pytest.approx(swapped)
    difference = report["differences"][0]["cvar"]["100"]
    assert difference["value"] == pytest.approx(swapped["100"] - CVAR["100"])
    low, high = difference["ci"]
    assert low <= difference["value"] <= high


def test_long_table_csv_and_parquet_give_the_same_numbers(run_cli, tmp_path):
    csv = write_csv(tmp_path / "mine.csv", LONG, long_rows("ours", pass_names=(0, 1)))
    code, _, err = run_cli("import-results", csv, "--env", "minigrid", "--out", tmp_path / "out", "--episodes", 10)
    assert code == 0, err
    code, out, err = run_cli("cvar", tmp_path / "out" / "ours", *ALPHAS, "--json")
    assert code == 0, err
    report = json.loads(out)
    assert cvar_means(report) == pytest.approx(CVAR) and report["episodes"] == 10 and report["levels"] == "mine"
    # the directory's own table is the long table: import it again (as Parquet) and get the same numbers
    code, _, err = run_cli("import-results", tmp_path / "out" / "ours" / "results.parquet", "--out", tmp_path / "again")
    assert code == 0, err
    code, out, _ = run_cli("cvar", tmp_path / "again" / "ours", *ALPHAS, "--json")
    assert cvar_means(json.loads(out)) == pytest.approx(CVAR)


def test_dominate_on_imported_results_by_hand(run_cli, tmp_path):
    """One seed each: A's pass A [1, 1, .5, 0] against B's [.5, .5, .5, .5]: A higher, higher, tied, lower."""
    rows = [("a", 0, pass_name, level, value, 0.0) for pass_name in "AB" for level, value in enumerate([1, 1, 0.5, 0])]
    rows += [("b", 0, pass_name, level, 0.5, 0.0) for pass_name in "AB" for level in range(4)]
    write_csv(tmp_path / "two.csv", LONG, rows)
    assert run_cli("import-results", tmp_path / "two.csv", "--env", "xland", "--out", tmp_path / "out")[0] == 0
    code, out, err = run_cli("dominate", tmp_path / "out" / "a", tmp_path / "out" / "b", "--json", "--ci", 90,
                             "--bootstrap-samples", 200)
    assert code == 0, err
    comparison = json.loads(out)["comparisons"][0]
    assert comparison["probability_of_improvement"]["value"] == pytest.approx((1 + 1 + 0.5 + 0) / 4)
    assert (comparison["better"], comparison["equal"], comparison["worse"]) == (0.5, 0.25, 0.25)


def test_one_pass_seed_is_left_out_with_a_warning(run_cli, tmp_path):
    root = sfl_layout(tmp_path / "src")
    write_csv(root / "eval_4_envs_seed_0" / "rsim_learnability_single_v4" / "4.csv", ("env-id", "win-rates", "returns"),
              [(level, 1.0, 0.0) for level in range(3)])  # pass 0 only, and fewer levels: left out before the check
    code, out, err = run_cli("import-results", root, "--env", "jaxnav", "--out", tmp_path / "out", "--json")
    assert code == 0, err
    assert "rsim_learnability_single_v4 seed 4 has pass 0 only" in err and "4.csv" in err
    assert {run["run"]: run["seeds"] for run in json.loads(out)["runs"]}["sfl"] == [0, 1]


def bad_long(tmp_path, header=LONG, edit=None):
    rows = [list(row) for row in long_rows()]
    if edit:
        edit(rows)
    return write_csv(tmp_path / "bad.csv", header, rows)


def set_cell(row, column, value):
    return lambda rows: rows[row].__setitem__(LONG.index(column), value)


def bad_sfl(tmp_path, edit):
    root = sfl_layout(tmp_path / "src")
    edit(root)
    return root


def wrong_count(root):
    write_csv(root / "eval_4_envs_seed_1" / "my_method" / "1.csv", ("env-id", "win-rates", "returns"),
              [(level, 0.5, 0.0) for level in range(3)])


def misnamed(root):
    path = root / "eval_4_envs_seed_0" / "my_method" / "0.csv"
    path.write_text(path.read_text().replace("win-rates", "win_rate"))


BAD = {
    "missing column": (lambda tmp: bad_long(tmp, header=("run", "seed", "pass", "level_id", "succes", "return")),
                       "bad.csv: no column 'success'"),
    "no run or method": (lambda tmp: bad_long(tmp, header=("name", "seed", "pass", "level_id", "success", "return")),
                         "bad.csv: no column 'run' or 'method'"),
    "non-numeric success": (lambda tmp: bad_long(tmp, edit=set_cell(2, "success", "high")),
                            "bad.csv line 4: success 'high' is not a number"),
    "success above 1": (lambda tmp: bad_long(tmp, edit=set_cell(5, "success", 1.5)),
                        "bad.csv line 7: success 1.5 is outside [0, 1]"),
    "negative success": (lambda tmp: bad_long(tmp, edit=set_cell(0, "success", -0.2)),
                         "bad.csv line 2: success -0.2 is outside [0, 1]"),
    "duplicate level id": (lambda tmp: bad_long(tmp, edit=set_cell(1, "level_id", 0)),
                           "bad.csv line 3: level_id 0 appears twice for run ours seed 0 pass A"),
    "bad pass": (lambda tmp: bad_long(tmp, edit=set_cell(0, "pass", "C")), "bad.csv line 2: pass 'C' is not A, B, 0 or 1"),
    "seed missing a level": (lambda tmp: bad_long(tmp, edit=lambda rows: rows.pop(5)),
                             "seed 1 pass A has 3 levels, not the 4"),
    "sfl layout: misnamed column": (lambda tmp: bad_sfl(tmp, misnamed), "0.csv: no column 'win-rates'"),
    "sfl layout: level counts differ": (lambda tmp: bad_sfl(tmp, wrong_count), "1.csv has 3 levels but the other files have 4"),
    "sfl layout: out-of-range win rate": (
        lambda tmp: bad_sfl(tmp, lambda root: write_csv(root / "eval_4_envs_seed_0" / "my_method" / "1.csv",
                                                        ("env-id", "win-rates", "returns"),
                                                        [(0, 0.5, 0), (1, 2.0, 0), (2, 0.5, 0), (3, 0.5, 0)])),
        "1.csv line 3: success 2 is outside [0, 1]"),
    "sfl layout: duplicate env-id": (
        lambda tmp: bad_sfl(tmp, lambda root: write_csv(root / "eval_4_envs_seed_1" / "my_method" / "0.csv",
                                                        ("env-id", "win-rates", "returns"),
                                                        [(0, 0.5, 0), (1, 0.5, 0), (1, 0.5, 0), (3, 0.5, 0)])),
        "0.csv line 4: env-id 1 appears twice"),
}


@pytest.mark.parametrize("case", BAD)
def test_bad_input_is_one_line_and_writes_nothing(run_cli, tmp_path, case):
    make, message = BAD[case]
    source = make(tmp_path)
    code, out, err = run_cli("import-results", source, "--env", "jaxnav", "--out", tmp_path / "out")
    assert code == 1 and out == ""
    assert len(err.strip().splitlines()) == 1 and message in err, err
    assert not (tmp_path / "out").exists()


def test_results_on_different_level_sets_are_not_compared(run_cli, tmp_path):
    write_csv(tmp_path / "one.csv", LONG, long_rows("one"))
    write_csv(tmp_path / "two.csv", LONG, long_rows("two"))
    for name in ("one", "two"):
        assert run_cli("import-results", tmp_path / f"{name}.csv", "--env", "minigrid", "--out", tmp_path / "out")[0] == 0
    for command in ("cvar", "dominate"):
        code, out, err = run_cli(command, tmp_path / "out" / "one", tmp_path / "out" / "two")
        assert code == 1 and out == "" and len(err.strip().splitlines()) == 1
        assert "different level sets" in err and "one on one (4 levels)" in err and "two on two (4 levels)" in err
    code, _, err = run_cli("eval", tmp_path / "out" / "one")
    assert code == 1 and "imported results, which have no policy" in err


def test_default_labels_of_the_published_groups():
    assert imported.default_label("rsim_learnability_single_v4") == "sfl"
    assert imported.default_label("minigrid_learnability_single_v3_fixed") == "sfl"
    assert imported.default_label("MA-PLR-PVL") == "plr-pvl" and imported.default_label("high-13-plr-v1") == "plr"
    assert imported.default_label("learn-peak-0.6-v2") == "sfl-peak-0.6"
    assert imported.default_label("someone_elses_group") == "someone_elses_group"
    assert imported.parse_labels(["a=b", "c=d"]) == {"a": "b", "c": "d"}
    for bad in ("a", "=b", "a=", "a=b/c"):
        with pytest.raises(imported.SflError, match="--label"):
            imported.parse_labels([bad])


@pytest.fixture(scope="module")
def eight_levels(tmp_path_factory):
    return write_solvable_levels(tmp_path_factory.mktemp("levels") / "levels8.parquet", 8, seed=7, sampled=48)


def test_round_trip_export_import_cvar(run_cli, tiny_minigrid_runs, eight_levels, tmp_path):
    run = tiny_minigrid_runs["dr"]
    options = ("--levels", eight_levels, "--episodes", 10)
    code, out, err = run_cli("cvar", run, *options, "--alpha", 25, "--alpha", 50, "--alpha", 100, "--json")
    assert code == 0, err
    trained = json.loads(out)
    code, _, err = run_cli("export-results", run, *options, "--out", tmp_path / "dr.csv")
    assert code == 0, err
    code, out, err = run_cli("import-results", tmp_path / "dr.csv", "--out", tmp_path / "imported", "--json")
    assert code == 0, err
    assert json.loads(out)["episodes"] == 10
    back = tmp_path / "imported" / run.name
    code, out, err = run_cli("cvar", back, "--alpha", 25, "--alpha", 50, "--alpha", 100, "--json")
    assert code == 0, err
    again = json.loads(out)
    assert again["runs"][0]["cvar"] == trained["runs"][0]["cvar"]
    assert again["runs"][0]["mean_success"] == trained["runs"][0]["mean_success"]
    assert again["num_levels"] == trained["num_levels"] and again["runs"][0]["method"] == "dr"
    # beside the run itself, on its level set: paired per level, so every difference is 0
    code, out, err = run_cli("cvar", run, back, *options, "--alpha", 25, "--alpha", 100, "--compare", run, "--json")
    assert code == 0, err
    differences = json.loads(out)["differences"][0]
    assert [entry["value"] for entry in differences["cvar"].values()] == [0.0, 0.0]
    # on another level set (its first 4 levels) they are not compared
    code, _, err = run_cli("cvar", run, back, *options, "--num-levels", 4)
    assert code == 1 and "different level sets" in err
    # a run that was never evaluated there has nothing to export
    code, _, err = run_cli("export-results", tiny_minigrid_runs["sfl"], *options, "--out", tmp_path / "none.csv")
    assert code == 1 and "run `sfl cvar` on them first" in err and not (tmp_path / "none.csv").exists()


def test_imported_results_of_other_episode_counts_are_compared_with_a_warning(run_cli, tmp_path):
    for name, episodes in (("ten", 10), ("five", 5)):
        write_csv(tmp_path / f"{name}.csv", LONG, long_rows(name))
        assert run_cli("import-results", tmp_path / f"{name}.csv", "--env", "minigrid", "--out", tmp_path / "out",
                       "--level-set", "shared", "--episodes", episodes)[0] == 0
    code, out, err = run_cli("cvar", tmp_path / "out" / "ten", tmp_path / "out" / "five", *ALPHAS, "--json")
    assert code == 0 and "ten 10, five 5" in err and "not episode-matched" in err
    assert cvar_means(json.loads(out), 1) == pytest.approx(CVAR)


def test_report_takes_imported_results_as_cvar_does(run_cli, tmp_path):
    """`sfl report` on imported results: the same CVaR and differences as `sfl cvar`, the runs marked
    imported (no ledger, no test set, no curves), and nothing rolled out."""
    out = tmp_path / "out"
    assert run_cli("import-results", sfl_layout(tmp_path / "src"), "--env", "jaxnav", "--out", out,
                   "--label", "my_method=mine")[0] == 0
    options = (*ALPHAS, "--ci", 95, "--bootstrap-samples", 200, "--json")
    code, out_cvar, err = run_cli("cvar", out / "sfl", out / "mine", "--compare", out / "sfl", *options)
    assert code == 0, err
    code, out_report, err = run_cli("report", out / "sfl", out / "mine", *options, "-o", tmp_path / "page.html")
    assert code == 0, err
    cvar, report = json.loads(out_cvar), json.loads(out_report)
    assert [cvar_means(report["cvar"], run) for run in (0, 1)] == [cvar_means(cvar, run) for run in (0, 1)]
    assert cvar_means(report["cvar"]) == pytest.approx(CVAR)
    assert report["cvar"]["differences"] == cvar["differences"]
    assert [row["stopped_by"] for row in report["runs"]] == ["imported", "imported"]
    assert report["test_set"] is None and report["curves"] == {} and report["episodes"] is None
    assert [line for line in report["warnings"] if line.startswith("imported results: sfl, mine record no compute")]
    page = (tmp_path / "page.html").read_text()
    assert "jaxnav/eval_4_envs" in page and "unrecorded episodes" in page
