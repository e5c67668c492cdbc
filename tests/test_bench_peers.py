"""benchmarks/bench_peers.py without the peers: its argument parsing, the rows and table it prints, and that each
peer's command line asks the peer for the same work as our side's overrides."""

import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_peers", ROOT / "benchmarks" / "bench_peers.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_parse_peers(bench):
    assert bench.parse([]).names == [name for name in bench.PEERS if name not in bench.DIAGNOSTIC]
    assert bench.parse(["--peer", "jaxued-dr-scan10"]).names == ["jaxued-dr-scan10"]
    assert bench.parse(["--peer", "jaxued-dr,xland-dr"]).names == ["jaxued-dr", "xland-dr"]
    with pytest.raises(SystemExit):
        bench.parse(["--peer", "jaxued-drr"])
    with pytest.raises(SystemExit):
        bench.parse(["--calls", "0"])


def test_row_and_table(bench):
    # jaxnav-sfl: 16 envs x 64 steps, 2 updates per refresh period = 2048 trained-on steps per call
    assert bench.steps_per_call(bench.PEERS["jaxnav-sfl"]) == 2048
    row = bench.row("jaxnav-sfl", {"ours": [1.0, 3.0, 2.0], "peer": [6.0, 4.0, 5.0]}, {"jax": "a"}, {"jax": "b"})
    assert row["median_seconds"] == {"ours": 2.0, "peer": 5.0}
    assert row["steps_per_second"] == {"ours": 1024.0, "peer": 409.6}
    assert row["ratio"] == pytest.approx(2.5)
    assert (row["ours_jax"], row["peer_jax"]) == ("a", "b")
    text = bench.table([row])
    assert "paper jaxnav_sfl.py" in text and "2.50x" in text and "1,024" in text


def _argv(peer):
    """The peer's `--key value` / `KEY=value` arguments as a dict."""
    out, argv = {}, peer["argv"]
    for index, item in enumerate(argv):
        if "=" in item:
            key, value = item.split("=", 1)
            out[key] = value
        elif item.startswith("--") and index + 1 < len(argv) and not argv[index + 1].startswith("--"):
            out[item] = argv[index + 1]
    return out


@pytest.mark.parametrize("name", ["jaxnav-sfl", "minigrid-sfl", "jaxued-plr", "jaxued-accel", "jaxued-dr", "xland-dr"])
def test_both_sides_get_the_same_batch(bench, name):
    peer = bench.PEERS[name]
    ours, theirs = peer["ours"], _argv(peer)
    if peer["kind"] == "sfl":
        assert int(theirs["learning.NUM_ENVS"]) == ours["ppo.num_envs"]
        assert int(theirs["learning.NUM_STEPS"]) == ours["ppo.num_steps"]
        assert int(theirs["learning.EVAL_FREQ"]) == ours["sfl.refresh_every"] == peer["refresh_every"]
        assert int(theirs["BATCH_SIZE"]) * int(theirs["NUM_BATCHES"]) == ours["sfl.num_levels"]
        assert int(theirs["ROLLOUT_STEPS"]) == ours["sfl.rollout_steps"]
        assert int(theirs["NUM_TO_SAVE"]) == ours["sfl.buffer_size"]
    elif peer["kind"] == "jaxued":
        assert int(theirs["--num_train_envs"]) == ours["ppo.num_envs"]
        assert int(theirs["--num_steps"]) == ours["ppo.num_steps"]
        assert (theirs["--epoch_ppo"], theirs["--num_minibatches"]) == ("4", "4")  # our paper preset's
    else:
        assert int(theirs["--num_envs"]) == ours["ppo.num_envs"]
        assert int(theirs["--num_steps_per_env"]) == ours["ppo.num_steps"]
        assert int(theirs["--num_steps_per_update"]) == ours["ppo.chunk_steps"]
        assert int(theirs["--num_minibatches"]) == ours["ppo.minibatches"]
        assert int(theirs["--total_timesteps"]) == ours["ppo.num_envs"] * ours["ppo.num_steps"]  # one meta-update
