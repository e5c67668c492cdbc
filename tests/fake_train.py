"""A stand-in for `sfl train` in the sweep tests: the run-directory files a sweep reads (config.json,
checkpoint.msgpack, status.json), 100 env steps and 1 s of wall time per update, without JAX.

    fake_train.py train --env E --method M ... --out DIR [--updates N] [--step-budget S] [--time-budget T]
    fake_train.py train --resume DIR [--step-budget 0] [--time-budget '']

FAKE_SLEEP=S: S seconds per update. FAKE_REFRESH=METHOD:EVERY:STEPS: a run of METHOD takes STEPS more env steps at
updates 1, 1 + EVERY, ... (SFL's refresh). SIGTERM or SIGINT (counted in the status's `signals`), or the process
SFL_STOP_WITH_PARENT names no longer its parent: stop after the update with status "interrupted", as `sfl train` does,
and exit 75 (a non-zero code; `sfl train`'s is 143 or 130).
FAKE_KILL_AT=U: die (exit 137) at update U of a run whose name is in FAKE_KILL (comma-separated), leaving a
checkpoint and status "running", as a kill does."""

import json
import os
import signal
import sys
import time
from pathlib import Path

args = sys.argv[2:]
options = {}
while args:
    key = args.pop(0)
    value = args.pop(0)
    options.setdefault(key, []).append(value)
if "--resume" in options:
    run = Path(options["--resume"][0])
    status = json.loads((run / "status.json").read_text())
    argv = json.loads((run / "config.json").read_text())["argv"]
    method = argv[argv.index("--method") + 1]
    if "--step-budget" in options:
        status["step_budget"] = int(float(options["--step-budget"][0])) or None
    if "--time-budget" in options:
        status["time_budget"] = options["--time-budget"][0] or None
else:
    run = Path(options["--out"][0])
    assert not (run / "config.json").exists(), "a new run into an existing one"
    run.mkdir(parents=True)
    method = options["--method"][0]
    (run / "config.json").write_text(json.dumps({"argv": sys.argv[1:]}))
    step = options.get("--step-budget", [None])[0]
    status = {"updates_done": 0, "updates_total": int(options.get("--updates", ["10"])[0]),
              "step_budget": None if step is None else int(float(step)),
              "time_budget": options.get("--time-budget", [None])[0], "total_env_steps": 0, "wall_seconds": 0.0}
kill = os.environ.get("FAKE_KILL_AT") if run.name in os.environ.get("FAKE_KILL", "").split(",") else None
seconds = lambda text: float(text.rstrip("s")) if text else None
refresh = os.environ.get("FAKE_REFRESH", "::").split(":")
refresh_every, refresh_steps = (int(refresh[1]), int(refresh[2])) if refresh[0] == method else (1, 0)


def save(state):
    status["state"] = state
    (run / "checkpoint.msgpack").write_bytes(b"x")
    (run / ".status.tmp").write_text(json.dumps(status))
    os.replace(run / ".status.tmp", run / "status.json")  # atomic, as `sfl train` writes it


stop = []  # the signals received, counted in the status (`signals`)


def note_signal(*_):
    stop.append(True)
    status["signals"] = len(stop)


for number in (signal.SIGTERM, signal.SIGINT):
    signal.signal(number, note_signal)
parent = os.environ.get("SFL_STOP_WITH_PARENT")
while True:
    if stop or (parent is not None and os.getppid() != int(parent)):
        save("interrupted")
        sys.exit(75)
    budget, limit = status["step_budget"], seconds(status["time_budget"])
    if status["updates_done"] >= status["updates_total"]:
        save("finished")
        break
    if (budget is not None and status["total_env_steps"] >= budget) or (limit is not None and status["wall_seconds"] >= limit):
        save("stopped")
        break
    status["updates_done"] += 1
    status["total_env_steps"] += 100 + refresh_steps * ((status["updates_done"] - 1) % refresh_every == 0)
    status["wall_seconds"] += 1.0
    time.sleep(float(os.environ.get("FAKE_SLEEP", "0")))
    save("running")  # a checkpoint every update
    if kill is not None and status["updates_done"] == int(kill) and not (run / "killed").exists():
        (run / "killed").write_text("")
        save("running")
        sys.exit(137)
