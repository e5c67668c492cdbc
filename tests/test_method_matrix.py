"""Every method on every trainable env, end to end with tiny settings: a run directory whose buffer
level set holds the scores. Fifteen training programs at ~30 s of compilation each do not fit the
10-minute suite, so this is the `slow` tier: `python -m pytest -m slow` (about 8 minutes on 2 cores).
The default suite trains DR and SFL on every env (test_train.py) and Robust ACCEL on multi-agent
JaxNav (test_plr.py)."""

import numpy as np
import pytest

from sfl_cli import config as configuration, host_loop, levelsets, runs
from test_plr import tiny_overrides


@pytest.mark.slow
@pytest.mark.parametrize("env", ["minigrid", "jaxnav", "jaxnav-multi"])
@pytest.mark.parametrize("method", ["plr", "robust-plr", "accel", "robust-accel", "perfect-regret"])
def test_every_method_trains_and_saves_its_scored_buffer(tmp_path, env, method):
    config = configuration.resolve(env, method, "cpu", None, tiny_overrides(env, method))
    runs.create(tmp_path, config)
    status = host_loop.run(config, tmp_path, log=lambda text: None)
    assert status["state"] == "finished"
    metrics = runs.read_metrics(tmp_path)
    assert [row["update"] for row in metrics] == [0, 1, 2, 3]
    robust = method.startswith("robust-")  # a withheld step (not a replay) is not computed and logs no losses
    assert all(np.isfinite(row["loss"]) == (not robust or row["replay_fraction"] == 1) for row in metrics)
    buffer = levelsets.read(tmp_path / "buffer-seed-0.parquet", expected_env=env)
    assert len(buffer) > 0 and np.all(np.isfinite(buffer.column("score")))
    if method == "perfect-regret":
        assert np.all(buffer.column("solvable"))  # the oracle samples solvable levels only
    else:
        assert {"max_return", "success_rate", "timestamp"} <= set(buffer.table.column_names)
