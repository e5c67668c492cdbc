"""A run records the versions and the device it trained with; resuming or evaluating it under other versions
warns in one line (on stderr, and in --json's `warnings`); `sfl info` shows them."""

import json
import re
import shutil

import jax
import pytest

from sfl_cli import __version__, provenance, runs
from train_support import tiny_cli_sets

INSTALLED = {"sfl": "0.1.0", "jax": "0.10.2", "jaxlib": "0.10.2", "flax": "0.12.8", "optax": "0.2.9",
             "numpy": "2.4.6", "pyarrow": "26.0.1"}


def test_matching_versions_give_no_line():
    assert provenance.mismatch_line([("a", dict(INSTALLED)), ("b", dict(INSTALLED))], INSTALLED) is None
    # numpy and pyarrow are recorded, not warned about; a package the record lacks is not compared
    assert provenance.mismatch_line([("a", {**INSTALLED, "numpy": "1.26.0", "pyarrow": "15.0.0"})], INSTALLED) is None
    assert provenance.mismatch_line([("a", {"sfl": "0.1.0"}), ("b", None)], INSTALLED) is None


def test_the_line_names_each_run_and_what_differs():
    one = provenance.mismatch_line([("runs/a", {**INSTALLED, "jax": "0.9.0", "jaxlib": "0.9.0"})], INSTALLED)
    assert one == ("warning: runs/a was trained with jax 0.9.0, jaxlib 0.9.0 (installed: jax 0.10.2, jaxlib 0.10.2): "
                   "results may differ in the last bits, and timings more")
    two = provenance.mismatch_line([("a", {**INSTALLED, "flax": "0.12.0"}), ("same", INSTALLED),
                                    ("b", {**INSTALLED, "sfl": "0.0.9", "flax": "0.11.0"})], INSTALLED)
    assert two == ("warning: a was trained with flax 0.12.0 and b with sfl 0.0.9, flax 0.11.0 (installed: sfl 0.1.0, "
                   "flax 0.12.8): results may differ in the last bits, and timings more")
    missing = provenance.mismatch_line([("a", INSTALLED)], {key: v for key, v in INSTALLED.items() if key != "optax"})
    assert missing.startswith("warning: a was trained with optax 0.2.9 (installed: optax none)")


def test_this_machine_is_recorded():
    versions = provenance.versions()
    assert versions["jax"] == jax.__version__ and versions["sfl"] == __version__
    device = provenance.device()
    assert device["platform"] == jax.devices()[0].platform and device["count"] == len(jax.devices())
    assert device["kind"] == jax.devices()[0].device_kind and device["cores"] >= 1 and device["cpu"]
    with open("/proc/cpuinfo") as info:  # the suite runs on Linux
        names = [line.partition(":")[2].split() for line in info if line.startswith("model name")]
    assert device["cpu"].split() in names
    assert provenance.describe({"platform": "cpu", "kind": "cpu", "count": 1, "processes": 1, "cpu": "AMD EPYC",
                                "cores": 2}) == "CPU AMD EPYC (2 cores)"
    assert provenance.describe({"platform": "gpu", "kind": "NVIDIA H100 80GB HBM3", "count": 8, "processes": 2,
                                "cpu": "x", "cores": 16}) == "8 × NVIDIA H100 80GB HBM3 over 2 hosts"


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny Minigrid DR run trained by the CLI for 2 updates (test_ledger's, so the programs are shared)."""
    from sfl_cli.cli import main

    run = tmp_path_factory.mktemp("provenance") / "run"
    with pytest.raises(SystemExit) as exit_:
        main(["train", "--env", "minigrid", "--method", "dr", "--preset", "cpu", *tiny_cli_sets("minigrid"),
              "--updates", "2", "--out", str(run)])
    assert exit_.value.code == 0
    return run


def fake_versions(run, **versions):
    config = runs.read_config(run)
    config["versions"].update(versions)
    runs.write_json(run / runs.CONFIG, config)


def test_info_shows_the_versions_and_the_device(run_cli, trained):
    config = runs.read_config(trained)
    assert config["versions"] == provenance.versions() and config["device"] == provenance.device()
    code, out, err = run_cli("info", trained)
    assert code == 0 and err == ""
    text = " ".join(out.replace("│", " ").split())
    assert f"versions sfl {config['versions']['sfl']}, jax {jax.__version__}," in text
    device = provenance.describe(config["device"])
    assert f"device {device}" in text and re.search(rf"\(no compilation\) \d+ s on {re.escape(device)}", text)
    summary = json.loads(run_cli("info", trained, "--json")[1])
    assert summary["versions"] == config["versions"] and summary["version_warning"] is None
    assert summary["sessions"] == [{"from_update": 0, "versions": config["versions"], "device": config["device"]}]


def test_resume_and_eval_under_other_versions_warn_in_one_line(run_cli, trained, tmp_path):
    run = tmp_path / "old"
    shutil.copytree(trained, run)
    fake_versions(run, jax="0.4.30", flax="0.8.0")
    expected = (f"warning: {run} was trained with jax 0.4.30, flax 0.8.0 (installed: jax {jax.__version__}, "
                f"flax {provenance.versions()['flax']}): results may differ in the last bits, and timings more")
    code, out, err = run_cli("info", run)
    assert code == 0 and " ".join(err.split()) == expected
    code, out, err = run_cli("train", "--resume", run, "--updates", 3, "--json")
    assert code == 0, err
    assert [line for line in err.splitlines() if line.startswith("warning")] == [expected]
    assert json.loads(out)["warnings"] == [expected]
    resumed = runs.read_config(run)
    assert resumed["versions"]["jax"] == "0.4.30"  # the run's first session's, kept
    assert resumed["history"][-1]["versions"] == provenance.versions()
    assert resumed["history"][-1]["device"] == provenance.device()
    text = " ".join(run_cli("info", run)[1].replace("│", " ").split())
    assert f"resumed at update 2 with jax {jax.__version__}, flax" in text
    # an evaluation command labels the run by its directory name
    code, out, err = run_cli("eval", run, "--episodes", 1, "--json")
    assert code == 0, err
    line = expected.replace(str(run), "old")
    assert [text for text in err.splitlines() if text.startswith("warning")] == [line]
    assert json.loads(out)["warnings"] == [line]


def test_matching_versions_resume_without_a_warning(run_cli, trained, tmp_path):
    run = tmp_path / "same"
    shutil.copytree(trained, run)
    code, out, err = run_cli("train", "--resume", run, "--updates", 3, "--json")
    assert code == 0 and "warning" not in err and json.loads(out)["warnings"] == []
    code, out, err = run_cli("eval", run, "--episodes", 1, "--json")
    assert code == 0 and "warning" not in err and json.loads(out)["warnings"] == []
