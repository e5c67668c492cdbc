"""The one run-directory format, written by `sfl train` and read by every evaluation command.

    config.json          resolved config, env, method, seeds; `versions` and `device`: the packages and the
                         device it was started with (`provenance`; each --resume's `history` entry has its own)
    status.json          updates done of total, the ledger's counters, state: running, finished, stopped (a
                         budget), interrupted (a signal: `signal` names it)
    params/seed-S.msgpack  network parameters of seed S (flax msgpack; no pickle)
    metrics.parquet      one row per update and seed
    buffer-seed-S.parquet  the curriculum's final buffer of seed S as a level set (with scores), if any
    checkpoint.msgpack   everything `--resume` needs (train states, curriculum states, keys, update)
    train.lock           the one-writer lock, and who holds it (pid, host, since); empty when nobody trains it

Every file but the lock is written atomically (temporary file, then rename), so a kill leaves the last
complete checkpoint in place. docs/runs.md describes the format, the lock, signals and resuming.
"""

from __future__ import annotations

import contextlib
import datetime
import errno
import json
import math
import os
import socket
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from flax import serialization

from sfl_cli import atomic, provenance
from sfl_cli.errors import SflError

CONFIG, STATUS, METRICS, BUFFER, CHECKPOINT = "config.json", "status.json", "metrics.parquet", "buffer.parquet", "checkpoint.msgpack"
LOCK = "train.lock"
ENVIRONMENT = ("versions", "device")  # what config.json records of the session, not of the run's configuration


def without_environment(config: dict) -> dict:
    """The run's configuration: its config.json without the recorded versions and device."""
    return {key: value for key, value in config.items() if key not in ENVIRONMENT}


def write_json(path: Path, data) -> None:
    atomic.write_bytes(path, (json.dumps(data, indent=2) + "\n").encode())


def read_json(path: Path):
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise SflError(f"{path} is missing: is {Path(path).parent} a run directory written by `sfl train`?")
    except json.JSONDecodeError:
        raise SflError(f"{path} is corrupt (not JSON)")


def create(run_dir, config: dict) -> Path:
    """A new run directory holding config.json; refuses to overwrite an existing run."""
    run_dir = Path(run_dir)
    if (run_dir / CONFIG).exists():
        raise SflError(f"{run_dir} already holds a run; continue it with `sfl train --resume {run_dir}` or pick another --out")
    if run_dir.exists() and not run_dir.is_dir():
        raise SflError(f"{run_dir} exists and is not a directory")
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise SflError(f"cannot create run directory {run_dir}: {error.strerror}")
    write_json(run_dir / CONFIG, {**without_environment(config), **provenance.environment()})
    return run_dir


def read_config(run_dir) -> dict:
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise SflError(f"{run_dir} is not a directory; give a run directory written by `sfl train`")
    return read_json(run_dir / CONFIG)


# --- one writer per run directory ------------------------------------------------------------------
# A POSIX record lock (fcntl F_SETLK, Python's `fcntl.lockf`) on RUN/train.lock, held while a run trains.
# POSIX locks are the kind network and cluster filesystems forward to their lock manager (NFSv3 through
# NLM, NFSv4 in the protocol, Lustre mounted with `flock`, GPFS, CephFS): docs/runs.md says where they
# do not hold. The kernel (or the NFS server, once the client's lease ends) frees the lock when its
# process dies, so a dead holder never blocks; what it leaves is its line in the file (taken over and
# named). POSIX locks belong to the process, not to the open file: they never conflict within one process,
# and closing ANY descriptor of the file drops them. So this process keeps its own registry (`_HELD`)
# and never opens a lock file it holds a second time.

class RunLocked(SflError):
    """The run directory is being trained by another process."""

    exit_code = 75  # EX_TEMPFAIL (sysexits.h): try again later


def parse_duration(text: str) -> float | None:
    """A time budget: '90s', '30m', '2h', '1h30m' or plain seconds -> seconds; '' -> None."""
    text = (text or "").strip().lower()
    if not text:
        return None
    total, number = 0.0, ""
    for char in text:
        if char.isdigit() or char == ".":
            number += char
        elif char in "smh" and number:
            total += float(number) * {"s": 1, "m": 60, "h": 3600}[char]
            number = ""
        else:
            raise SflError(f"cannot read the duration {text!r}; write e.g. 90s, 30m, 2h or 1h30m")
    if number:
        total += float(number)
    if not math.isfinite(total) or total <= 0:
        raise SflError(f"the duration {text!r} must be positive")
    return total


def stopped_by(status: dict) -> str:
    """Why a run's training ended, from its status.json: "finished" (all its updates), "imported" (results
    trained elsewhere), "step budget", "time budget", "stopped" (another reason, e.g. a kill caught in time),
    "unfinished" (no final status: killed, or still running) or "unknown" (no state at all)."""
    state = status.get("state")
    if state in ("finished", "imported"):  # imported results: trained elsewhere, not known here
        return state
    if state != "stopped":
        return "unfinished" if state is not None else "unknown"
    met = budgets_met(status)
    return "step budget" if "steps" in met else "time budget" if "time" in met else "stopped"


def budgets_met(status: dict) -> set[str]:
    """The budgets ("steps", "time") a run's status.json has met: reached, or named in its `budgets_met` (a stop
    at the update boundary nearest them, which may be just short)."""
    marked, met = set(status.get("budgets_met") or []), set()
    step_budget = status.get("step_budget")
    if step_budget is not None and ("steps" in marked or (status.get("total_env_steps") or 0) >= step_budget):
        met.add("steps")
    time_budget = parse_duration(status.get("time_budget") or "")
    if time_budget is not None and ("time" in marked or (status.get("wall_seconds") or 0) >= time_budget):
        met.add("time")
    return met


_HELD: dict[Path, dict] = {}  # resolved lock path -> this process's holder record
LOCK_TRIES, LOCK_PAUSE = 10, 0.05  # a reader's probe holds a shared lock for microseconds: try a few times


def _lock_path(run_dir) -> Path:
    return Path(run_dir).resolve() / LOCK


def _read_holder(descriptor: int) -> dict | None:
    """The holder record in an open lock file: {pid, host, since}, or None when empty or unreadable."""
    try:
        text = os.pread(descriptor, 4096, 0).decode()
        record = json.loads(text) if text.strip() else None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None  # being written this instant, or not ours
    return record if isinstance(record, dict) else None


def describe_holder(record: dict | None) -> str:
    if not record:
        return "another process (it has not written its pid yet)"
    return f"pid {record.get('pid', '?')} on host {record.get('host', '?')} since {record.get('since', '?')}"


def holder(run_dir) -> dict | None:
    """Who trains `run_dir` now: its lock holder's {pid, host, since} ({} if it has not written them yet),
    or None when no process holds the lock (or the filesystem cannot tell). Takes no lock a writer would
    notice for longer than the probe itself."""
    path = _lock_path(run_dir)
    if path in _HELD:
        return dict(_HELD[path])
    try:
        import fcntl

        descriptor = os.open(path, os.O_RDONLY)
    except (ImportError, OSError):  # no POSIX locks here (Windows), or no lock file: nobody holds it
        return None
    try:
        try:
            fcntl.lockf(descriptor, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except OSError as error:
            return (_read_holder(descriptor) or {}) if error.errno in (errno.EACCES, errno.EAGAIN) else None
        fcntl.lockf(descriptor, fcntl.LOCK_UN)
        return None
    finally:
        os.close(descriptor)


def training_now(run_dir) -> tuple[dict | None, str | None]:
    """(the holder's record, a one-line warning) when a process trains `run_dir` now (its lock is held), so
    that what the run directory shows is partial; (None, None) when nobody does."""
    record = holder(run_dir)
    if record is None:
        return None, None
    path = Path(run_dir) / STATUS
    status = read_json(path) if path.exists() else {}
    done = "no update yet" if status.get("updates_done") is None else (
        f"{status['updates_done']} of {status.get('updates_total', '?')} updates")
    return record, (f"warning: {run_dir} is being trained now (by {describe_holder(record)}): showing what it has "
                    f"written so far ({done})")


@contextlib.contextmanager
def writing(run_dir, log=lambda text: None):
    """Hold `run_dir`'s writer lock for the block (creating the directory), or raise RunLocked naming the
    holder. Re-entrant within a process. A record left by a holder that died is taken over, and `log` told
    whose it was; where the filesystem (or the system) has no locks `log` is warned and the block runs
    unlocked."""
    run_dir = Path(run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise SflError(f"{run_dir} exists and is not a directory")
    refused = lambda record: RunLocked(
        f"{run_dir} is being trained by {describe_holder(record)}; wait for it to end, or stop it (kill -TERM "
        f"PID on that host: it checkpoints) and continue with `sfl train --resume {run_dir}`")
    with holding(_lock_path(run_dir), run_dir, refused, "a second writer", log) as record:
        yield record


@contextlib.contextmanager
def holding(path, name, refused, second: str, log=lambda text: None, reentrant: bool = True):
    """The one lock primitive: hold the POSIX record lock on the file `path` (created, with its folder) for
    the block, its holder record {pid, host, since} written in it; or raise `refused(the holder's record)`.
    Re-entrant within the process (POSIX locks never conflict within one), or, with reentrant=False,
    refused there too. `name` is what the lock guards and `second` what it keeps out (a second writer), for
    the warnings: where there are no locks, and on taking over a dead holder's record."""
    path = Path(path).resolve()
    if path in _HELD:
        if not reentrant:
            raise refused(dict(_HELD[path]))
        yield dict(_HELD[path])
        return
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        descriptor = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as error:
        raise SflError(f"cannot create the lock file {path}: {error.strerror}")
    try:
        import fcntl
    except ImportError:
        os.close(descriptor)
        log(f"warning: this system has no POSIX file locks; {second} of {name} would not be refused")
        yield {}
        return
    locked = True
    try:
        for attempt in range(LOCK_TRIES):
            try:
                fcntl.lockf(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except OSError as error:
                if error.errno not in (errno.EACCES, errno.EAGAIN):  # ENOLCK, EOPNOTSUPP, ENOSYS: no locks here
                    log(f"warning: cannot lock {path} ({error.strerror}); {second} of {name} would not be refused "
                        f"(see docs/runs.md)")
                    locked = False
                    break
                if attempt == LOCK_TRIES - 1:
                    raise refused(_read_holder(descriptor))
                time.sleep(LOCK_PAUSE)
        previous = _read_holder(descriptor)
        if previous and locked:
            log(f"taking over {name} from {describe_holder(previous)}, which ended without releasing it")
        record = {"pid": os.getpid(), "host": socket.gethostname(),
                  "since": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}
        os.ftruncate(descriptor, 0)
        os.pwrite(descriptor, (json.dumps(record) + "\n").encode(), 0)
        _HELD[path] = record
        try:
            yield dict(record)
        finally:
            del _HELD[path]
            os.ftruncate(descriptor, 0)  # released cleanly: no record left to take over
    finally:
        os.close(descriptor)  # closing it releases the lock


def params_path(run_dir, seed: int) -> Path:
    return Path(run_dir) / "params" / f"seed-{seed}.msgpack"


def save_params(run_dir, seed: int, params) -> None:
    atomic.write_bytes(params_path(run_dir, seed), serialization.to_bytes(params))


def load_params(run_dir, seed: int, template):
    path = params_path(run_dir, seed)
    if not path.exists():
        raise SflError(f"{path} is missing: the run has no parameters for seed {seed}")
    try:
        return serialization.from_bytes(template, path.read_bytes())
    except Exception as error:  # msgpack raises several types for truncated or foreign files
        raise SflError(f"{path} does not hold parameters of this network ({type(error).__name__})")


def save_checkpoint(run_dir, states, update: int, ledger: dict | None = None) -> None:
    """The train states at `update`, with the compute ledger's counters at that point (`host_loop.run`)."""
    data = {"update": update, "states": states}
    if ledger is not None:
        data["ledger"] = {key: np.asarray(value) for key, value in ledger.items()}
    atomic.write_bytes(Path(run_dir) / CHECKPOINT, serialization.msgpack_serialize(serialization.to_state_dict(data)),
                       durable=True)


def load_checkpoint(run_dir, template):
    """-> (states, update, ledger or None: a checkpoint written before the ledger) from the last complete
    checkpoint."""
    path = Path(run_dir) / CHECKPOINT
    if not path.exists():
        raise SflError(f"{run_dir} has no checkpoint yet; start it again without --resume")
    try:
        raw = serialization.msgpack_restore(path.read_bytes())
        states = serialization.from_state_dict(template, raw["states"])
        update = int(raw["update"])
    except Exception as error:
        raise SflError(f"{path} is corrupt or from another configuration ({type(error).__name__})")
    return states, update, raw.get("ledger")


def load_checkpoint_params(run_dir, indices: dict[int, int], template) -> tuple[dict, int]:
    """The network parameters of the seeds `indices` ({seed: its index in the run}) in the last complete
    checkpoint, one file written at once: every seed of one update, even while the run trains on ->
    ({seed: params}, update)."""
    path = Path(run_dir) / CHECKPOINT
    try:
        raw = serialization.msgpack_restore(path.read_bytes())
        stacked = raw["states"]["train_state"]["params"]
        params = {seed: serialization.from_state_dict(template, _index(stacked, index)) for seed, index in indices.items()}
        return params, int(raw["update"])
    except Exception as error:
        raise SflError(f"{path} is corrupt or from another configuration ({type(error).__name__})")


def _index(tree, index: int):
    return {key: _index(value, index) for key, value in tree.items()} if isinstance(tree, dict) else tree[index]


def write_metrics(run_dir, rows: list[dict]) -> None:
    if rows:
        columns = list(dict.fromkeys(key for row in rows for key in row))  # evaluations add columns now and then
        sink = pa.BufferOutputStream()
        pq.write_table(pa.Table.from_pylist([{key: row.get(key) for key in columns} for row in rows]), sink)
        atomic.write_bytes(Path(run_dir) / METRICS, sink.getvalue().to_pybytes())


def read_metrics(run_dir) -> list[dict]:
    path = Path(run_dir) / METRICS
    return pq.read_table(path).to_pylist() if path.exists() else []


def sessions(config: dict) -> list[dict]:
    """The environment of each training session that recorded one: [{from_update, versions, device}], the
    first session (from update 0, config.json's own `versions` and `device`) and every `--resume` since."""
    found = [{"from_update": 0, **{key: config[key] for key in ENVIRONMENT if key in config}}]
    found += [{"from_update": entry["from_update"], **{key: entry[key] for key in ENVIRONMENT if key in entry}}
              for entry in config.get("history", []) if any(key in entry for key in ENVIRONMENT)]
    return [session for session in found if len(session) > 1]


def version_warning(run_dirs, labels: list[str] | None = None) -> str | None:
    """One warning line naming the runs (labelled by `labels`, default their paths) that were started with
    other versions of sfl, jax, jaxlib, flax or optax than the installed ones, or None: what `sfl train
    --resume` and the evaluation commands print (`provenance.mismatch_line`)."""
    labels = labels or [str(run_dir) for run_dir in run_dirs]
    return provenance.mismatch_line([(label, read_config(run_dir).get("versions"))
                                     for label, run_dir in zip(labels, run_dirs)])


def summarize(run_dir) -> dict:
    """What `sfl info RUN_DIR` prints: the run, its status, `versions` and `device` (those it was started
    with), `sessions` (`sessions`), `version_warning` (`version_warning`, or None), `trained_by` and
    `training_warning` (`training_now`: None unless a process trains it now), its last update's metrics and
    its files."""
    config = read_config(run_dir)
    status = read_json(Path(run_dir) / STATUS) if (Path(run_dir) / STATUS).exists() else {}
    summary = {"path": str(run_dir), "env": config["env"]["name"], "method": config["method"],
               "preset": config["preset"], "seeds": config["seeds"], "status": status,
               "versions": config.get("versions"), "device": config.get("device"), "sessions": sessions(config),
               "version_warning": version_warning([run_dir])}
    summary["trained_by"], summary["training_warning"] = training_now(run_dir)
    metrics_path = Path(run_dir) / METRICS
    if metrics_path.exists():
        table = pq.read_table(metrics_path)
        last = table.filter(pa.compute.equal(table["update"], pa.compute.max(table["update"]))).to_pylist()
        summary["last_update"] = {key: sum(row[key] for row in last) / len(last)
                                  for key in last[0] if isinstance(last[0][key], (int, float))} if last else {}
    summary["files"] = sorted(str(p.relative_to(run_dir)) for p in Path(run_dir).rglob("*") if p.is_file())
    return summary
