"""Sweeps: a declarative grid of `sfl train` runs (a TOML spec) under one experiment directory, run by a local
pool of processes or by SLURM through submitit (docs/sweeps.md).

    EXP/sweep.json     the resolved runs (what each one is); a later spec may add runs, not change these
    EXP/runs/NAME/     each run's directory (the one run-directory format, `sfl_cli.runs`)
    EXP/logs/NAME.log  the stdout and stderr of every `sfl train` of the run
    EXP/steps/NAME/, EXP/time/NAME/  with `snapshots = true`: a copy of the run at each budget it reached
    EXP/slurm/         submitit's job files (slurm executor)

Every run is a plain `sfl train` process: a new run is started with `--out`, an unfinished one (killed,
preempted, interrupted) continued with `--resume`, a finished one (or one stopped by its budget) skipped.
"""

from __future__ import annotations

import contextlib
import dataclasses
import difflib
import itertools
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path
from typing import Any, Callable

from sfl_cli import config as configuration, runs
from sfl_cli.errors import SflError

SWEEP_FILE = "sweep.json"
EXECUTORS = ("local", "slurm")
SWEEP_KEYS = {"out": "the experiment directory", "executor": "local or slurm", "concurrent": "local runs at once",
              "snapshots": "copy each run at each budget it reaches", "compilation_cache": "JAX's cache directory"}
SELECT_KEYS = ("env", "method", "score", "name")  # what --only selects runs by
GRID_KEYS = {"envs", "methods", "score", "preset", "seeds", "seed_groups", "updates", "step_budget", "time_budget",
             "set", "variants", "budgets", "exclude", "cells", "name", "snapshots"}
RUN_KEYS = ("score", "preset", "updates", "step_budget", "time_budget", "set")  # what a cell may override
BUDGET_KEYS = {"name", "updates", "step_budget", "time_budget"}
MATCH_KEYS = {"env", "method", "seed", "variant", "budget", "name"}
SLURM_KEYS = {"partition": "slurm_partition", "time": "timeout_min", "gpus": "gpus_per_node",
              "cpus": "cpus_per_task", "mem_gb": "mem_gb", "parallel": "slurm_array_parallelism",
              "account": "slurm_account", "qos": "slurm_qos", "constraint": "slurm_constraint",
              "signal_delay_s": "slurm_signal_delay_s", "setup": "slurm_setup"}
BUDGET_KINDS = ("steps", "time")  # the snapshot directories, by the budget that stopped the run


@dataclasses.dataclass(frozen=True)
class Run:
    """One run of the sweep: what `sfl train` is given (sets as --set strings, in order)."""

    name: str
    env: str
    method: str
    seed: int
    seeds: int
    preset: str = "paper"
    score: str | None = None
    updates: int | None = None
    step_budget: int | None = None
    time_budget: str | None = None
    sets: tuple[tuple[str, str], ...] = ()
    snapshots: bool = False

    def record(self) -> dict:
        data = dataclasses.asdict(self)
        data["sets"] = dict(self.sets)
        return data

    def kinds(self) -> tuple[str, ...]:
        """The budgets the run has, as snapshot directories: "steps", "time"."""
        return tuple(kind for kind, budget in zip(BUDGET_KINDS, (self.step_budget, self.time_budget)) if budget)

    def train_args(self, run_dir) -> list[str]:
        """`sfl train` arguments that start this run in `run_dir`."""
        args = ["train", "--env", self.env, "--method", self.method, "--preset", self.preset,
                "--seed", str(self.seed), "--seeds", str(self.seeds), "--out", str(run_dir)]
        if self.score is not None:
            args += ["--score", self.score]
        if self.updates is not None:
            args += ["--updates", str(self.updates)]
        if self.step_budget is not None:
            args += ["--step-budget", str(self.step_budget)]
        if self.time_budget:
            args += ["--time-budget", self.time_budget]
        for key, value in self.sets:
            args += ["--set", f"{key}={value}"]
        return args


@dataclasses.dataclass
class Sweep:
    spec_path: Path
    out: Path
    executor: str
    concurrent: int | None
    compilation_cache: str | None
    runs: list[Run]
    slurm: dict


# --- the spec ------------------------------------------------------------------------------------------------


def spec_line(text: str, key: str, after: str | None = None) -> int | None:
    """The line (1-based) of `key = ...` (or of the table [key]) in a TOML text, first after the line holding
    `after` when given: tomllib reports no positions for valid TOML, so errors find their line by scanning."""
    lines = text.splitlines()
    start = 0
    if after is not None:
        found = spec_line(text, after)
        start = found - 1 if found else 0
    quoted = re.escape(key)
    pattern = re.compile(rf'(^|[{{,\s])("{quoted}"|\'{quoted}\'|{quoted})\s*=|^\s*\[\[?\s*([\w.]+\.)?{quoted}\s*\]')
    for number, line in enumerate(lines[start:], start + 1):
        if pattern.search(line.split("#")[0]):
            return number
    return None


class _Where:
    """Names the spec line of a problem: `FILE:LINE: problem`."""

    def __init__(self, path: Path, text: str):
        self.path, self.text = path, text

    def error(self, message: str, key: str | tuple | None = None, after: str | None = None) -> SflError:
        keys = (key,) if isinstance(key, str) else key or ()
        line = next(filter(None, (spec_line(self.text, name, after) for name in keys)), None)
        return SflError(f"{self.path}{f':{line}' if line else ''}: {message}")


def _as_list(value, where: _Where, key: str, kind=None) -> list:
    value = value if isinstance(value, list) else [value]
    if kind is not None and not all(isinstance(item, kind) and not isinstance(item, bool) for item in value):
        raise where.error(f"{key} must be a list of {getattr(kind, '__name__', 'values')}s, got {value!r}", key)
    return value


def _check_keys(table: dict, valid, where: _Where, section: str, after: str | None = None) -> None:
    for key in table:
        if key not in valid:
            close = difflib.get_close_matches(key, list(valid), n=1, cutoff=0.5)
            hint = f"; did you mean {close[0]}?" if close else f"; valid keys: {', '.join(sorted(valid))}"
            raise where.error(f"unknown key {key!r} in {section}{hint}", key, after)


def _step_budget(value, where: _Where, key: str = "step_budget") -> int | None:
    if value is None or value == 0:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value < 0 or not float(value).is_integer():
        raise where.error(f"{key} must be a positive whole number of env steps (e.g. 5e6), got {value!r}", key)
    return int(value)


def _time_budget(value, where: _Where, key: str = "time_budget") -> str | None:
    if value is None or value == "":
        return None
    if not isinstance(value, str):
        raise where.error(f"{key} must be a duration string (e.g. \"30m\", \"2h\"), got {value!r}", key)
    try:
        runs.parse_duration(value)
    except SflError as error:
        raise where.error(str(error), key) from None
    return value


def _set_strings(table, where: _Where, key: str = "set") -> list[tuple[str, str]]:
    if not isinstance(table, dict):
        raise where.error(f"{key} must be a table of config keys, e.g. {key} = {{ \"ppo.lr\" = 1e-4 }}", key)
    pairs = []
    for name, value in configuration.flatten(table).items():
        if isinstance(value, bool):
            value = str(value).lower()
        pairs.append((name, "null" if value is None else str(value)))
    return pairs


def load(spec_path, out: str | os.PathLike | None = None, executor: str | None = None,
         concurrent: int | None = None) -> Sweep:
    """The sweep a spec file describes, every run validated (config resolved, as `sfl train` would) before
    anything starts. `out`, `executor` and `concurrent` override the spec's [sweep] table."""
    from sfl_cli import curricula, envs

    spec_path = Path(spec_path)
    try:
        text = spec_path.read_text()
    except FileNotFoundError:
        raise SflError(f"sweep spec {spec_path} does not exist")
    except UnicodeDecodeError:
        raise SflError(f"sweep spec {spec_path} is not a text file")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise SflError(f"sweep spec {spec_path} is not valid TOML: {error}")
    where = _Where(spec_path, text)
    _check_keys(data, {"sweep", "grid", "slurm"}, where, "the spec (tables: [sweep], [grid] or [[grid]], [slurm])")
    settings = data.get("sweep", {})
    _check_keys(settings, SWEEP_KEYS, where, "[sweep]", "sweep")
    executor = executor or settings.get("executor", "local")
    if executor not in EXECUTORS:
        raise where.error(f"unknown executor {executor!r}; choose local or slurm", "executor")
    out = out if out is not None else settings.get("out")
    if out is None:
        raise where.error("no experiment directory: set out = \"DIR\" in [sweep], or give --out DIR", "sweep")
    concurrent = concurrent if concurrent is not None else settings.get("concurrent")
    if concurrent is not None and (isinstance(concurrent, bool) or not isinstance(concurrent, int) or concurrent < 1):
        raise where.error(f"concurrent must be a positive number of runs, got {concurrent!r}", "concurrent")
    snapshots = settings.get("snapshots", False)
    if not isinstance(snapshots, bool):
        raise where.error(f"snapshots must be true or false, got {snapshots!r}", "snapshots")
    slurm = data.get("slurm", {})
    _check_keys(slurm, SLURM_KEYS, where, "[slurm]", "slurm")
    grids = data.get("grid")
    if grids is None:
        raise where.error("the spec has no [grid]: give envs = [...] and methods = [...] in a [grid] table")
    grids = grids if isinstance(grids, list) else [grids]
    known_envs, known_methods = envs.names(), curricula.names()
    expanded: list[Run] = []
    for grid in grids:
        _check_keys(grid, GRID_KEYS, where, "[grid]", "grid")
        for key in ("envs", "methods"):
            if key not in grid:
                raise where.error(f"[grid] needs {key} = [...]", "grid")
        env_list = _as_list(grid["envs"], where, "envs", str)
        method_list = _as_list(grid["methods"], where, "methods", str)
        for name in env_list:
            if name not in known_envs:
                raise where.error(f"unknown env {name!r}; choose one of: {', '.join(known_envs)}", "envs")
        for name in method_list:
            if name not in known_methods:
                raise where.error(f"unknown method {name!r}; choose one of: {', '.join(known_methods)}", "methods")
        if "seeds" in grid and "seed_groups" in grid:
            raise where.error("give seeds (one run per seed) or seed_groups (one run per group), not both", "seed_groups")
        if "seed_groups" in grid:
            groups = _as_list(grid["seed_groups"], where, "seed_groups", list)
            for group in groups:
                if not group or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in group) \
                        or list(group) != list(range(group[0], group[0] + len(group))):
                    raise where.error(f"a seed group is consecutive seeds trained in one program, e.g. [0, 1, 2]; "
                                      f"got {group!r}", "seed_groups")
            groups = [list(group) for group in groups]
        else:
            seeds = _as_list(grid.get("seeds", [0]), where, "seeds", int)
            groups = [[seed] for seed in seeds]
        variants = grid.get("variants", {"": {}})
        if not isinstance(variants, dict) or not all(isinstance(v, dict) for v in variants.values()):
            raise where.error("variants is a table of named --set tables, e.g. variants = { low-lr = { \"ppo.lr\" = "
                              "1e-4 } }", "variants")
        budgets = grid.get("budgets", [{}])
        if not isinstance(budgets, list) or not all(isinstance(b, dict) for b in budgets):
            raise where.error("budgets is a list of tables, e.g. budgets = [{ name = \"5M\", step_budget = 5e6 }]",
                              "budgets")
        for budget in budgets:
            _check_keys(budget, BUDGET_KEYS, where, "budgets", "budgets")
            if len(budgets) > 1 and "name" not in budget:
                raise where.error("each of several budgets needs a name (it goes into the run names)", "budgets")
        exclude = grid.get("exclude", [])
        cells = grid.get("cells", [])
        for item in exclude:
            _check_keys(item, MATCH_KEYS, where, "exclude", "exclude")
        for cell in cells:
            _check_keys(cell, {"match", *RUN_KEYS}, where, "[[grid.cells]]", "cells")
            _check_keys(cell.get("match", {}), MATCH_KEYS, where, "a cell's match", "match")
        template = grid.get("name")
        grid_snapshots = grid.get("snapshots", snapshots)
        if not isinstance(grid_snapshots, bool):
            raise where.error(f"snapshots must be true or false, got {grid_snapshots!r}", "snapshots")
        grid_runs = []
        for env, method, group, (variant, variant_sets), budget in itertools.product(
                env_list, method_list, groups, variants.items(), budgets):
            keys = {"env": env, "method": method, "seed": group[0] if len(group) == 1 else group,
                    "variant": variant, "budget": budget.get("name", "")}
            values = {key: grid.get(key) for key in RUN_KEYS}
            values["set"] = _set_strings(grid.get("set", {}), where) + _set_strings(variant_sets, where, variant)
            values.update({key: budget[key] for key in ("updates", "step_budget", "time_budget") if key in budget})
            seed_text = str(group[0]) + (f"-{group[-1]}" if len(group) > 1 else "")
            name = template.format(**{**keys, "seed": seed_text}, score=values["score"] or "") if template else "-".join(
                part for part in (env, method, values["score"], variant, keys["budget"]) if part) + (
                f"-s{seed_text}" if len(groups) > 1 else "")
            keys["name"] = name
            if any(all(keys.get(key) == value for key, value in item.items()) for item in exclude):
                continue
            for cell in cells:
                if all(keys.get(key) == value for key, value in cell.get("match", {}).items()):
                    for key in RUN_KEYS:
                        if key == "set" and "set" in cell:
                            values["set"] = values["set"] + _set_strings(cell["set"], where)
                        elif key in cell:
                            values[key] = cell[key]
            updates = values["updates"]
            if updates is not None and (isinstance(updates, bool) or not isinstance(updates, int) or updates < 1):
                raise where.error(f"updates must be a positive whole number, got {updates!r}", "updates")
            sets = tuple(dict(values["set"]).items())  # a later --set of a key wins, as on the command line
            grid_runs.append(Run(name=name, env=env, method=method, seed=group[0], seeds=len(group),
                                 preset=values["preset"] or "paper", score=values["score"], updates=updates,
                                 step_budget=_step_budget(values["step_budget"], where),
                                 time_budget=_time_budget(values["time_budget"], where), sets=sets,
                                 snapshots=grid_snapshots))
        expanded += grid_runs
    if not expanded:
        raise where.error("the grid is empty: every cell is excluded (or a list is empty); nothing to run", "grid")
    names = [run.name for run in expanded]
    twice = sorted({name for name in names if names.count(name) > 1})
    if twice:
        raise where.error(f"two runs would be named {twice[0]!r}: give the grids a name = \"...\" template "
                          "({env}, {method}, {score}, {seed}, {variant}, {budget})", "name" if "name =" in text else "grid")
    for run in expanded:
        if run.snapshots and not run.kinds():
            raise where.error(f"snapshots = true copies a run at each of its budgets; run {run.name} has none "
                              "(give step_budget or time_budget)", "snapshots")
        overrides = {**dict(run.sets), "seeds": str(run.seeds), "seed": str(run.seed)}
        if run.score is not None:
            try:
                overrides[configuration.score_key(run.method)] = run.score
            except SflError as error:
                raise where.error(f"run {run.name}: {error}", "score") from None
        try:
            configuration.resolve(run.env, run.method, run.preset, None, overrides)
        except SflError as error:
            key = next((k for k, _ in run.sets if k in str(error)), None)
            raise where.error(f"run {run.name}: {error}", (key, key.split(".")[-1]) if key else "grid") from None
    cache = settings.get("compilation_cache", "jax-cache")
    return Sweep(spec_path=spec_path, out=Path(out), executor=executor, concurrent=concurrent,
                 compilation_cache=cache or None, runs=expanded, slurm=slurm)


# --- the experiment directory ---------------------------------------------------------------------------------


def run_dir(out: Path, run: Run | str) -> Path:
    return Path(out) / "runs" / (run if isinstance(run, str) else run.name)


def log_path(out: Path, run: Run | str) -> Path:
    return Path(out) / "logs" / f"{run if isinstance(run, str) else run.name}.log"


def record(sweep: Sweep, write: bool = True) -> list[Run]:
    """Checks the sweep against what its experiment directory was started with: runs it holds may not change
    (SflError, with the difference), new runs may be added. Writes EXP/sweep.json (all runs) when `write`."""
    path = sweep.out / SWEEP_FILE
    stored = runs.read_json(path)["runs"] if path.exists() else {}
    for run in sweep.runs:
        if run.name in stored and stored[run.name] != run.record():
            old, new = stored[run.name], run.record()
            changes = [f"{key}: {json.dumps(old.get(key))} -> {json.dumps(new.get(key))}"
                       for key in sorted({*old, *new}) if old.get(key) != new.get(key)]
            raise SflError(f"{sweep.spec_path} changes run {run.name} of {sweep.out} ({'; '.join(changes)}); a sweep "
                           f"continues the runs it started as they are: restore the spec, name the changed run "
                           f"differently, or give another --out")
    if write:
        merged = {**stored, **{run.name: run.record() for run in sweep.runs}}
        runs.write_json(path, {"spec": str(sweep.spec_path), "runs": merged})
    return sweep.runs


def stored_runs(out) -> dict[str, dict]:
    """{name: run record} of the experiment directory, in the order they were added."""
    path = Path(out) / SWEEP_FILE
    if not path.exists():
        raise SflError(f"{out} is not a sweep's experiment directory (no {SWEEP_FILE}); start one with `sfl sweep SWEEP.toml`")
    return runs.read_json(path)["runs"]


# The budget (and snapshot directory) of each of `runs.stopped_by`'s reasons a sweep stops for.
STOPPED_BY = {"finished": "updates", "step budget": "steps", "time budget": "time"}


def stopped_by(status: dict) -> str | None:
    """Which limit ended the run: "updates" (finished), "steps" or "time" (a budget), or None
    (`runs.stopped_by` in the sweep's words)."""
    return STOPPED_BY.get(runs.stopped_by(status))


def snapshot_path(out: Path, kind: str, name: str) -> Path:
    return Path(out) / kind / name


def next_step(run: Run, out: Path, act: bool = True) -> tuple[list[str], str] | None:
    """The `sfl train` arguments the run needs next (and why), or None when it is done. Acting, it first
    removes a run killed before its first checkpoint and takes the snapshot of a budget just reached
    (`snapshots`); with act=False it only says what it would do."""
    directory = run_dir(out, run)
    if not (directory / runs.CONFIG).exists():
        return run.train_args(directory), "start"
    if not (directory / runs.CHECKPOINT).exists():  # killed before its first checkpoint: nothing to keep
        if act:
            shutil.rmtree(directory)
        return run.train_args(directory), "start again (killed before its first checkpoint)"
    status = runs.read_json(directory / runs.STATUS) if (directory / runs.STATUS).exists() else {}
    reason = stopped_by(status)
    if reason is None:
        return ["train", "--resume", str(directory)], f"resume ({status.get('state', 'killed')})"
    if not run.snapshots:
        return None
    reached = set(run.kinds() if reason == "updates" else (reason,))
    for kind in reached:
        if act and not snapshot_path(out, kind, run.name).exists():
            snapshot(directory, snapshot_path(out, kind, run.name))
    missing = [kind for kind in run.kinds() if kind not in reached and not snapshot_path(out, kind, run.name).exists()]
    if not missing:
        return None
    remove = ["--step-budget", "0"] if missing[0] == "time" else ["--time-budget", ""]
    return ["train", "--resume", str(directory), *remove], f"resume to the {missing[0]} budget"


def snapshot(directory: Path, target: Path) -> None:
    """A copy of a run directory, appearing whole or not at all."""
    partial = target.with_name(f".{target.name}.partial")
    shutil.rmtree(partial, ignore_errors=True)
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copytree(directory, partial)
    os.replace(partial, target)


def command_line(args: list[str]) -> str:
    return shlex.join(["sfl", *args])


def select(sweep: Sweep, only: list[str]) -> list[Run]:
    """The runs matching every KEY=VALUE of `only` (env, method, score or name); SflError when none does."""
    chosen = sweep.runs
    for pair in only:
        key, sep, value = pair.partition("=")
        if not sep or key not in SELECT_KEYS:
            raise SflError(f"--only expects KEY=VALUE with KEY one of {', '.join(SELECT_KEYS)}, got {pair!r}")
        chosen = [run for run in chosen if str(getattr(run, key)) == value]
    if not chosen:
        raise SflError(f"no run of {sweep.spec_path} matches --only {' '.join(only)}")
    return chosen


def plan(sweep: Sweep, chosen: list[Run] | None = None) -> list[tuple[Run, tuple[list[str], str] | None]]:
    """[(run, its next `sfl train` arguments and why, or None when done)] of `chosen` (default all), writing
    nothing."""
    return [(run, next_step(run, sweep.out, act=False)) for run in (sweep.runs if chosen is None else chosen)]


@contextlib.contextmanager
def lock(out: Path):
    """One driver per experiment directory: the run directories' lock (`runs.holding`) on EXP/.sweep.lock,
    held while the sweep runs or submits; a second `sfl sweep` on it is refused, in this process too."""
    refused = lambda record: SflError(
        f"{out} is being run by another `sfl sweep` ({runs.describe_holder(record)}); wait for it, or watch it "
        f"with `sfl sweep status {out}`")
    with runs.holding(Path(out) / ".sweep.lock", out, refused, "a second `sfl sweep`", reentrant=False):
        yield


def environment(sweep: Sweep) -> dict:
    """The runs' environment: JAX's persistent compilation cache in EXP/jax-cache (or the spec's) unless
    JAX_COMPILATION_CACHE_DIR is set, caching every program, so that every run after the first of a kind,
    and every resume, loads its programs instead of compiling them."""
    env = dict(os.environ)
    if sweep.compilation_cache and "JAX_COMPILATION_CACHE_DIR" not in env:
        env["JAX_COMPILATION_CACHE_DIR"] = str((sweep.out / sweep.compilation_cache).absolute())
    env.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    return env


class RunJob:
    """One run, to its end: every `sfl train` it needs in turn (start or resume, then the next budget with
    `snapshots`), each a child process logging to EXP/logs/NAME.log. The callable of both executors; on
    SLURM, submitit calls `checkpoint` at preemption and at the time limit: the child is sent SIGTERM (it
    checkpoints at its next update boundary) and the same job is requeued, to resume."""

    program: list[str] | None = None  # the `sfl` to run (default this Python's `-m sfl_cli`; tests swap it)

    def __init__(self, run: Run, out: Path, env: dict | None = None):
        self.run, self.out, self.env = run, Path(out).absolute(), env
        self.program = self.program  # the class's, as the instance's: it travels to a SLURM node with the job
        self._child = None

    def __getstate__(self):  # what submitit sends to the node: the run, not the child process
        return {"run": self.run, "out": self.out, "env": self.env, "program": self.program, "_child": None}

    def __call__(self) -> dict:
        log = log_path(self.out, self.run)
        log.parent.mkdir(parents=True, exist_ok=True)
        while (step := next_step(self.run, self.out)) is not None:
            args, why = step
            with open(log, "a") as handle:
                handle.write(f"# {why}: {command_line(args)}\n")
                handle.flush()
                program = self.program or [sys.executable, "-m", "sfl_cli"]
                # SLURM signals every process of the job at its time limit (submitit's USR2): only this
                # process acts on it (`checkpoint`), so the child ignores it (and is sent SIGTERM instead).
                # (A job on SLURM runs in one thread; the local executor's threads start no preexec_fn.)
                on_slurm = "SLURM_JOB_ID" in os.environ
                self._child = subprocess.Popen([*program, *args], stdout=handle, stderr=subprocess.STDOUT,
                                               env=self.env, preexec_fn=_ignore_usr2 if on_slurm else None)
                code = self._child.wait()
                self._child = None
            if code != 0:
                tail = log.read_text().strip().splitlines()[-1:] or [""]
                raise SflError(f"run {self.run.name}: `{command_line(args)}` exited with {code} ({tail[0][:200]}); "
                               f"log in {log}")
        return runs.read_json(run_dir(self.out, self.run) / runs.STATUS)

    def stop(self, timeout: float = 60.0) -> None:
        """SIGTERM to the running `sfl train`, and wait for it to checkpoint and exit. Called from submitit's
        signal handler while `__call__` waits on the child (holding Popen's wait lock), so this waits with
        waitpid itself."""
        child = self._child
        if child is None or child.poll() is not None:
            return
        child.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                if os.waitpid(child.pid, os.WNOHANG)[0]:
                    return
            except ChildProcessError:
                return
            time.sleep(0.1)
        child.kill()

    def checkpoint(self, *args, **kwargs):
        import submitit

        self.stop()
        job = RunJob(self.run, self.out, self.env)
        job.program = self.program
        return submitit.helpers.DelayedSubmission(job)


def _ignore_usr2() -> None:
    signal.signal(signal.SIGUSR2, signal.SIG_IGN)


# --- executors ------------------------------------------------------------------------------------------------


def default_concurrency(todo: list[Run]) -> int:
    """Runs at once on this machine: one per core, at most as many as fit in the available memory
    (each run's estimated memory, `sfl_cli.memory`, plus 1 GiB for the process and its compiler)."""
    from sfl_cli import memory

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    try:
        available = next(int(line.split()[1]) * 1024 for line in open("/proc/meminfo")
                         if line.startswith("MemAvailable:"))
    except (OSError, StopIteration):
        available = None
    need = 2**30
    for run in todo:
        overrides = {**dict(run.sets), "seeds": str(run.seeds), "seed": str(run.seed)}
        config = configuration.resolve(run.env, run.method, run.preset, None, overrides)
        need = max(need, 2**30 + memory.estimate(config)["total"])
    fit = cores if available is None else max(1, available // need)
    return max(1, min(cores, fit, len(todo) or 1))


def run_local(sweep: Sweep, todo: list[Run], concurrent: int, on_event: Callable[[str, Run, Any], None]) -> dict:
    """Runs `todo`, `concurrent` at a time, each as its RunJob; -> {name: status or the error's text}."""
    from concurrent.futures import ThreadPoolExecutor, as_completed

    env = environment(sweep)
    results = {}
    with ThreadPoolExecutor(max_workers=concurrent) as pool:
        futures = {}
        for run in todo:
            futures[pool.submit(_local_job, RunJob(run, sweep.out, env), on_event)] = run
        for future in as_completed(futures):
            run = futures[future]
            try:
                results[run.name] = future.result()
                on_event("done", run, results[run.name])
            except SflError as error:
                results[run.name] = str(error)
                on_event("failed", run, str(error))
    return results


def _local_job(job: RunJob, on_event) -> dict:
    on_event("start", job.run, None)
    return job()


def slurm_executor(sweep: Sweep):
    """submitit's SLURM executor with the spec's [slurm] settings; SflError when submitit is not installed or
    sbatch is not on PATH (a machine that cannot submit to SLURM)."""
    if shutil.which("sbatch") is None:
        raise SflError("the slurm executor needs sbatch on PATH (run the sweep on a SLURM login node), or use "
                       "--executor local")
    try:
        reached = subprocess.run(["sinfo", "-h", "-o", "%P"], capture_output=True, text=True, timeout=30)
        problem = None if reached.returncode == 0 else (reached.stderr.strip().splitlines() or ["no answer"])[-1]
    except (OSError, subprocess.TimeoutExpired) as error:
        problem = str(error)
    if problem is not None:
        raise SflError(f"SLURM is not reachable from here (sinfo: {problem}); check that slurmctld runs and "
                       "slurm.conf is found, or use --executor local")
    try:
        import submitit
    except ImportError:
        raise SflError("the slurm executor needs submitit: pip install \"sfl-cli[cluster]\"") from None
    executor = submitit.AutoExecutor(folder=str(sweep.out.absolute() / "slurm" / "%j"), cluster="slurm")
    parameters = {"name": f"sfl-{sweep.out.absolute().name}", "nodes": 1, "tasks_per_node": 1}
    for key, value in sweep.slurm.items():
        if key == "time":
            value = max(1, round(runs.parse_duration(str(value)) / 60))
        parameters[SLURM_KEYS[key]] = value
    executor.update_parameters(**parameters)
    return executor


def queued(out: Path) -> dict[str, str]:
    """{run name: job id} of the experiment's jobs still in SLURM's queue (pending, running or requeued)."""
    path = Path(out) / "jobs.json"
    jobs = {job["name"]: job["job_id"] for job in (runs.read_json(path) if path.exists() else [])}
    if not jobs:
        return {}
    listed = subprocess.run(["squeue", "-h", "-r", "-o", "%i", "-j", ",".join(sorted(set(jobs.values())))],
                            capture_output=True, text=True)
    waiting = set(listed.stdout.split()) if listed.returncode == 0 else set()
    return {name: job for name, job in jobs.items() if job in waiting}


def submit_slurm(sweep: Sweep, todo: list[Run]) -> list[dict]:
    """One SLURM job array of the runs of `todo` that have no job in the queue already, one task per run;
    -> [{name, job_id}] (also in EXP/jobs.json)."""
    executor = slurm_executor(sweep)
    waiting = queued(sweep.out)
    todo = [run for run in todo if run.name not in waiting]
    if not todo:
        return []
    env = environment(sweep)
    with executor.batch():
        jobs = [executor.submit(RunJob(run, sweep.out, env)) for run in todo]
    submitted = [{"name": run.name, "job_id": job.job_id} for run, job in zip(todo, jobs)]
    path = sweep.out / "jobs.json"
    earlier = runs.read_json(path) if path.exists() else []
    runs.write_json(path, earlier + submitted)
    return submitted


# --- status -----------------------------------------------------------------------------------------------------


def status(out) -> list[dict]:
    """A row per run of the experiment: name, state, updates, total_env_steps, wall_seconds, stopped_by,
    snapshots and the last SLURM job id."""
    out = Path(out)
    stored = stored_runs(out)
    jobs = {}
    if (out / "jobs.json").exists():
        jobs = {job["name"]: job["job_id"] for job in runs.read_json(out / "jobs.json")}
    rows = []
    for name in stored:
        directory = run_dir(out, name)
        data = runs.read_json(directory / runs.STATUS) if (directory / runs.STATUS).exists() else {}
        state = data.get("state") or ("started" if directory.exists() else "not started")
        rows.append({"name": name, "state": state, "updates_done": data.get("updates_done"),
                     "updates_total": data.get("updates_total"), "total_env_steps": data.get("total_env_steps"),
                     "wall_seconds": data.get("wall_seconds"), "stopped_by": stopped_by(data),
                     "snapshots": [kind for kind in BUDGET_KINDS if snapshot_path(out, kind, name).exists()],
                     "env": stored[name]["env"], "method": stored[name]["method"],
                     "job_id": jobs.get(name), "log": str(log_path(out, name))})
    return rows


def wait_slurm(out: Path, poll: float = 5.0) -> None:
    """Until none of the experiment's jobs is in SLURM's queue any more (a requeued job stays in it)."""
    while queued(out):
        time.sleep(poll)
