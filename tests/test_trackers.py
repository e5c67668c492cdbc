"""`sfl train --log` and `sfl export`, read back with the trackers' own readers: TensorBoard's EventAccumulator
and wandb's record protobufs from the offline run files. No test reaches the network: wandb runs offline, its
server address is a closed local port and its error reporting is off."""

import json
import struct
import sys
import textwrap

import numpy as np
import pytest

from sfl_cli import runs, trackers
from sfl_cli.errors import SflError
from train_support import tiny_cli_sets

PROJECT = "sfl-test"


@pytest.fixture(scope="module")
def logged(tmp_path_factory):
    """A tiny 2-seed Minigrid DR run (the program of the shared tiny runs) logged to both trackers over two
    sessions: stopped by its step budget after update 1 (its test-set evaluation passes the budget), then
    resumed to the end. WANDB_MODE is unset: the trackers run wandb offline themselves."""
    from sfl_cli.cli import main

    root = tmp_path_factory.mktemp("trackers")
    run_dir = root / "run"
    with pytest.MonkeyPatch.context() as patch:
        patch.delenv("WANDB_MODE", raising=False)
        patch.delenv("WANDB_API_KEY", raising=False)
        for name in ("DIR", "CONFIG_DIR", "CACHE_DIR", "DATA_DIR", "ARTIFACT_DIR"):
            patch.setenv(f"WANDB_{name}", str(root / f"wandb-{name.lower()}"))
        patch.setenv("WANDB_BASE_URL", "http://127.0.0.1:9")
        patch.setenv("WANDB_SILENT", "true")
        patch.setenv("WANDB_ERROR_REPORTING", "false")
        sessions = [["--env", "minigrid", "--method", "dr", "--preset", "cpu", "--seeds", "2",
                     *tiny_cli_sets("minigrid"), "--set", "eval.every=2", "--step-budget", "100", "--out", run_dir,
                     "--log", "tensorboard", "--log", "wandb", "--log-project", PROJECT, "--json"],
                    ["--resume", run_dir, "--step-budget", "1e6", "--json"]]
        states = []
        for arguments in sessions:
            with pytest.raises(SystemExit) as exit_:
                main(["train", *map(str, arguments)])
            assert exit_.value.code == 0
            states.append(json.loads((run_dir / "status.json").read_text())["state"])
        assert states == ["stopped", "finished"]
        yield {"run": run_dir, "patch": patch}


def rows_of(run_dir, seed):
    return [row for row in runs.read_metrics(run_dir) if row["seed"] == seed]


def tensorboard_series(log_dir) -> dict:
    """{tag: [(step, value)]} of a TensorBoard log directory, by TensorBoard's own reader."""
    from tensorboard.backend.event_processing import event_accumulator
    from tensorboard.util import tensor_util

    accumulator = event_accumulator.EventAccumulator(str(log_dir), size_guidance={event_accumulator.TENSORS: 0})
    accumulator.Reload()
    return {tag: [(event.step, tensor_util.make_ndarray(event.tensor_proto).item())
                  for event in accumulator.Tensors(tag)] for tag in accumulator.Tags()["tensors"]}


def wandb_records(path) -> list:
    """The records of a .wandb file, decoded with wandb's own protobuf: the file is a 7-byte header, then
    LevelDB-log framing (32 KiB blocks; records of 7-byte header + payload, maybe split over blocks)."""
    from wandb.proto import wandb_internal_pb2

    data, block, position, payload, records = path.read_bytes(), 32768, 7, b"", []
    assert data[:4] == b":W&B"
    while position + 7 <= len(data):
        left = block - position % block
        _, length, kind = struct.unpack("<IHB", data[position:position + 7])
        if left < 7 or (length == 0 and kind == 0):  # block trailer
            position += left
            continue
        payload += data[position + 7:position + 7 + length]
        position += 7 + length
        if kind in (1, 4):  # a whole record, or a split one's last piece
            record = wandb_internal_pb2.Record()
            record.ParseFromString(payload)
            records.append(record)
            payload = b""
    return records


def of_type(records, kind):
    return [getattr(record, kind) for record in records if record.WhichOneof("record_type") == kind]


def test_tensorboard_holds_every_row_of_each_seed(logged):
    run_dir = logged["run"]
    assert sorted(path.name for path in (run_dir / "tensorboard").iterdir()) == ["seed-0", "seed-1"]
    config = runs.without_environment(runs.read_config(run_dir))
    for seed in (0, 1):
        log_dir = run_dir / "tensorboard" / f"seed-{seed}"
        assert len(list(log_dir.glob("events.out.tfevents.*"))) == 2  # one event file per session
        series = tensorboard_series(log_dir)
        logged_config = [json.loads(textwrap.dedent(text.decode())) for _, text in series.pop("config")]
        assert logged_config[1] == {**config, "seed": seed}  # each session's config, at step 0
        assert logged_config[0]["run"]["step_budget"] == 100  # the first session's
        rows = rows_of(run_dir, seed)
        assert [row["update"] for row in rows] == [0, 1, 2, 3]
        assert set(series) == {key for key in rows[0] if key != "seed"}
        for tag, points in series.items():
            expected = [(row["total_env_steps"], np.float32(row[tag])) for row in rows if row[tag] is not None]
            np.testing.assert_array_equal(np.array(points), np.array(expected), err_msg=tag)
        levels = [tag for tag in series if tag.startswith("test_success/")]
        assert len(levels) == 8  # the Minigrid holdout set, one curve per level, at the 2 evaluations
        assert all([step for step, _ in series[tag]] == [rows[1]["total_env_steps"], rows[3]["total_env_steps"]]
                   for tag in levels)


def test_wandb_runs_offline_one_per_seed_with_the_history(logged):
    run_dir = logged["run"]
    config = runs.read_config(run_dir)
    tracker_id = config["trackers"]["id"]
    offline = sorted((run_dir / "wandb").glob("offline-run-*"))
    assert len(offline) == 4  # offline by default; 2 seeds x 2 sessions
    for seed in (0, 1):
        sessions = [path for path in offline if path.name.endswith(f"-seed-{seed}") or f"-seed-{seed}-" in path.name]
        assert len(sessions) == 2
        history = []
        for session in sessions:
            (log,) = session.glob("*.wandb")
            records = wandb_records(log)
            (run,) = of_type(records, "run")
            assert (run.run_id, run.display_name, run.run_group, run.project) == (
                f"{tracker_id}-seed-{seed}", f"{run_dir.name}/seed-{seed}", run_dir.name, PROJECT)
            logged_config = {item.key: json.loads(item.value_json) for item in run.config.update}
            assert logged_config["seed"] == seed and logged_config["ppo"] == config["ppo"]
            history += [{item.key or "/".join(item.nested_key): json.loads(item.value_json) for item in entry.item}
                        for entry in of_type(records, "history")]
        rows = rows_of(run_dir, seed)
        assert [entry["total_env_steps"] for entry in history] == [row["total_env_steps"] for row in rows]
        for key in ("mean_return", "loss", "test_success/Labyrinth", "update"):
            assert [entry.get(key) for entry in history] == [row[key] for row in rows], key


def test_resume_refuses_other_trackers(logged, run_cli):
    code, _, err = run_cli("train", "--resume", logged["run"], "--log", "wandb")
    assert code == 1 and "--log cannot change" in err and "sfl export" in err


def test_export_replays_the_run(logged, run_cli, tmp_path):
    run_dir = logged["run"]
    before = sorted(run_dir.rglob("*"))
    code, _, err = run_cli("export", run_dir, "--to", "tensorboard")
    assert code == 1 and "already holds TensorBoard event files" in err and sorted(run_dir.rglob("*")) == before

    code, out, _ = run_cli("export", run_dir, "--to", "tensorboard", "--to", "wandb", "--log-group", "replayed",
                           "--out", tmp_path, "--json")
    summary = json.loads(out)
    assert code == 0 and summary["seeds"] == [0, 1] and summary["rows"] == 8 and len(summary["test_levels"]) == 8
    for seed in (0, 1):
        trained, exported = (tensorboard_series(root / "tensorboard" / f"seed-{seed}") for root in (run_dir, tmp_path))
        assert exported.pop("config") == trained.pop("config")[-1:]  # the run's config as it is now
        assert exported.keys() == trained.keys()
        for tag in trained:
            np.testing.assert_array_equal(np.array(exported[tag]), np.array(trained[tag]), tag)
        (log,) = tmp_path.glob(f"wandb/offline-run-*-seed-{seed}/*.wandb")
        (run,) = of_type(wandb_records(log), "run")
        assert (run.display_name, run.run_group, run.job_type) == (f"{run_dir.name}/seed-{seed}", "replayed", "export")


@pytest.mark.parametrize("backend", trackers.BACKENDS)
def test_a_missing_extra_is_one_line(monkeypatch, run_cli, tmp_path, backend):
    for name in [name for name in sys.modules if name == backend or name.startswith(backend + ".")] + [backend]:
        monkeypatch.setitem(sys.modules, name, None)  # as if not installed
    code, out, err = run_cli("train", "--env", "minigrid", "--method", "dr", "--log", backend, "--out", tmp_path / "run")
    assert code == 1 and out == "" and not (tmp_path / "run").exists()
    assert err.strip().splitlines() == [f"sfl: error: the {backend} tracker needs the {backend} package: pip install "
                                        f"\"sfl-cli[{backend}]\" (in a checkout: pip install -e \".[{backend}]\")"]


def test_unknown_tracker_and_project_without_wandb(run_cli, tmp_path):
    code, _, err = run_cli("train", "--env", "minigrid", "--log", "mlflow", "--out", tmp_path / "run")
    assert code == 1 and "unknown tracker 'mlflow'; choose wandb or tensorboard" in err
    code, _, err = run_cli("train", "--env", "minigrid", "--log-project", "p", "--out", tmp_path / "run")
    assert code == 1 and "add --log wandb" in err and not (tmp_path / "run").exists()


def test_user_wandb_mode_is_kept(logged, tmp_path):
    """WANDB_MODE set by the user wins over the trackers' offline default: disabled writes no run; online with
    no API key (and the closed local server) is one error line."""
    tracking = {"backends": ["wandb"], "project": PROJECT, "group": None, "id": "x"}
    try:
        logged["patch"].setenv("WANDB_MODE", "disabled")
        disabled = trackers.open_runs(tracking, {"seed": 0}, tmp_path, [0])
        disabled.log_rows([{"seed": 0, "total_env_steps": 5, "loss": 1.0}])
        disabled.close()
        assert not list(tmp_path.glob("wandb/offline-run-*"))
        logged["patch"].setenv("WANDB_MODE", "online")
        with pytest.raises(SflError, match=f"wandb could not start {tmp_path.name}/seed-0 \\(WANDB_MODE=online\\)"):
            trackers.open_runs(tracking, {"seed": 0}, tmp_path, [0])
    finally:
        logged["patch"].delenv("WANDB_MODE")
