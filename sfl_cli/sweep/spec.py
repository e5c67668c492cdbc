"""A sweep's spec: the TOML grid of `sfl train` runs, checked and resolved into `Run`s (docs/sweeps.md)."""

from __future__ import annotations

import dataclasses
import difflib
import itertools
import os
import re
import shlex
import tomllib
from pathlib import Path

from sfl_cli import config as configuration, runs
from sfl_cli.errors import SflError


SWEEP_FILE = "sweep.json"
EXECUTORS = ("local", "slurm")
SWEEP_KEYS = {"out": "the experiment directory", "executor": "local or slurm", "concurrent": "local runs at once",
              "snapshots": "copy each run at (fractions of) each budget", "compilation_cache": "JAX's cache directory"}
SELECT_KEYS = ("env", "method", "score", "name")  # what --only selects runs by
GRID_KEYS = {"envs", "methods", "score", "preset", "seeds", "seed_groups", "updates", "step_budget", "time_budget",
             "set", "variants", "budgets", "exclude", "cells", "name", "snapshots", "match_steps"}
RUN_KEYS = ("score", "preset", "updates", "step_budget", "time_budget", "set", "match_steps")  # what a cell may override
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
    snapshots: tuple[float, ...] = ()  # the fractions of each budget at which the run is copied (1: the whole)
    # The run whose step spends are this run's step stops (`match_steps`): at each fraction, the total env steps
    # of that run's copy there, rather than the fraction of the step budget.
    match_steps: str | None = None

    def record(self) -> dict:
        data = dataclasses.asdict(self)
        data["sets"] = dict(self.sets)
        data["snapshots"] = list(self.snapshots)
        if self.match_steps is None:  # as runs were recorded before match_steps
            del data["match_steps"]
        return data

    @classmethod
    def from_record(cls, data: dict) -> "Run":
        """The run a sweep.json record describes (`record`'s inverse); runs recorded before snapshots took
        fractions stored them as true or false."""
        snapshots = data.get("snapshots")
        snapshots = (1.0,) if snapshots is True else tuple(snapshots or ())
        fields = {field.name for field in dataclasses.fields(cls)}
        return cls(**{**{key: value for key, value in data.items() if key in fields},
                      "sets": tuple((data.get("sets") or {}).items()), "snapshots": snapshots})

    def budget(self, kind: str) -> float | None:
        """The whole of a budget kind: env steps ("steps") or seconds ("time"); None when the run has none."""
        return self.step_budget if kind == "steps" else runs.parse_duration(self.time_budget or "")

    def kinds(self) -> tuple[str, ...]:
        """The budgets the run has, as snapshot directories: "steps", "time"."""
        return tuple(kind for kind, budget in zip(BUDGET_KINDS, (self.step_budget, self.time_budget)) if budget)

    def stops(self) -> list[tuple[str, str, float]]:
        """[(snapshot directory, budget kind, fraction)], each kind's in increasing fraction: "steps-0.25" for
        a quarter of the step budget, "steps" for the whole of it."""
        return [(snapshot_label(kind, fraction), kind, fraction) for kind in self.kinds() for fraction in self.snapshots]

    def budget_args(self, steps: float | None, seconds: float | None) -> list[str]:
        """--step-budget / --time-budget of these amounts, env steps and seconds (None: no such budget; the
        whole time budget as the spec wrote it)."""
        args = []
        if self.step_budget is not None and steps is not None:
            args += ["--step-budget", str(round(steps))]
        if self.time_budget and seconds is not None:
            args += ["--time-budget", self.time_budget if seconds == self.budget("time") else f"{seconds:g}s"]
        return args

    def config(self) -> dict:
        """The configuration `sfl train` resolves for this run: its preset, then its score, updates and --sets."""
        overrides = {**dict(self.sets), "seeds": str(self.seeds), "seed": str(self.seed)}
        if self.updates is not None:
            overrides["ppo.updates"] = str(self.updates)
        if self.score is not None:
            overrides[configuration.score_key(self.method)] = self.score
        return configuration.resolve(self.env, self.method, self.preset, None, overrides)

    def train_args(self, run_dir, steps: float | None = None) -> list[str]:
        """`sfl train` arguments that start this run in `run_dir` (with snapshots, to its first stops; `steps`:
        its first step stop, when not the fraction of its step budget)."""
        args = ["train", "--env", self.env, "--method", self.method, "--preset", self.preset,
                "--seed", str(self.seed), "--seeds", str(self.seeds), "--out", str(run_dir)]
        if self.score is not None:
            args += ["--score", self.score]
        if self.updates is not None:
            args += ["--updates", str(self.updates)]
        first = self.snapshots[0] if self.snapshots else 1
        time = self.budget("time")
        args += self.budget_args(steps if steps is not None else self.step_budget and self.step_budget * first,
                                 time and time * first)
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


def snapshot_label(kind: str, fraction: float) -> str:
    """The snapshot directory of a budget kind at a fraction of it: "steps", "time-0.25"."""
    return kind if fraction == 1 else f"{kind}-{fraction:g}"


def _snapshots(value, where: _Where) -> tuple[float, ...]:
    """`snapshots`: false (none), true (at each whole budget) or fractions of each budget, e.g. [0.25, 0.5, 1]
    (the whole budget is always among them)."""
    if isinstance(value, bool):
        return (1.0,) if value else ()
    if not isinstance(value, list) or not value or not all(
            isinstance(f, (int, float)) and not isinstance(f, bool) and 0 < f <= 1 for f in value):
        raise where.error(f"snapshots must be true, false or a list of fractions of each budget in (0, 1], e.g. "
                          f"[0.25, 0.5, 1]; got {value!r}", "snapshots")
    return tuple(sorted({float(f) for f in value} | {1.0}))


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
    snapshots = _snapshots(settings.get("snapshots", False), where)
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
        grid_snapshots = _snapshots(grid["snapshots"], where) if "snapshots" in grid else snapshots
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
            match = values["match_steps"]
            if match is not None and not isinstance(match, str):
                raise where.error(f"match_steps is the name of the run whose step spends the run stops at, a "
                                  f"template as name is (e.g. \"{{env}}-{{variant}}-sfl\"); got {match!r}", "match_steps")
            leader = match and match.format(**{**keys, "seed": seed_text}, score=values["score"] or "")
            updates = values["updates"]
            if updates is not None and (isinstance(updates, bool) or not isinstance(updates, int) or updates < 1):
                raise where.error(f"updates must be a positive whole number, got {updates!r}", "updates")
            sets = tuple(dict(values["set"]).items())  # a later --set of a key wins, as on the command line
            grid_runs.append(Run(name=name, env=env, method=method, seed=group[0], seeds=len(group),
                                 preset=values["preset"] or "paper", score=values["score"], updates=updates,
                                 step_budget=_step_budget(values["step_budget"], where),
                                 time_budget=_time_budget(values["time_budget"], where), sets=sets,
                                 snapshots=grid_snapshots, match_steps=None if leader == name else leader or None))
        expanded += grid_runs
    if not expanded:
        raise where.error("the grid is empty: every cell is excluded (or a list is empty); nothing to run", "grid")
    names = [run.name for run in expanded]
    twice = sorted({name for name in names if names.count(name) > 1})
    if twice:
        raise where.error(f"two runs would be named {twice[0]!r}: give the grids a name = \"...\" template "
                          "({env}, {method}, {score}, {seed}, {variant}, {budget})", "name" if "name =" in text else "grid")
    expanded = _leaders_first(expanded, where)
    for run in expanded:
        if run.snapshots and not run.kinds():
            raise where.error(f"snapshots = true copies a run at each of its budgets; run {run.name} has none "
                              "(give step_budget or time_budget)", "snapshots")
        if run.score is not None:
            try:
                configuration.score_key(run.method)
            except SflError as error:
                raise where.error(f"run {run.name}: {error}", "score") from None
        try:
            run.config()
        except SflError as error:
            key = next((k for k, _ in run.sets if k in str(error)), None)
            raise where.error(f"run {run.name}: {error}", (key, key.split(".")[-1]) if key else "grid") from None
    cache = settings.get("compilation_cache", "jax-cache")
    return Sweep(spec_path=spec_path, out=Path(out), executor=executor, concurrent=concurrent,
                 compilation_cache=cache or None, runs=expanded, slurm=slurm)


def _leaders_first(expanded: list[Run], where: _Where) -> list[Run]:
    """The runs with each `match_steps` run before the runs that match it (otherwise in the spec's order), each
    such pair checked: the same step budget and snapshots, and a leader that matches no other run."""
    by_name = {run.name: run for run in expanded}
    for run in expanded:
        if run.match_steps is None:
            continue
        leader = by_name.get(run.match_steps)
        problem = (f"names no run of the sweep (runs: {', '.join(sorted(by_name))})" if leader is None else
                   f"matches another run itself ({leader.match_steps})" if leader.match_steps else
                   "has another step budget" if leader.step_budget != run.step_budget or run.step_budget is None else
                   "has other snapshots" if leader.snapshots != run.snapshots or not run.snapshots else None)
        if problem:
            raise where.error(f"run {run.name}: match_steps = {run.match_steps!r} {problem}; the run it names takes the "
                              f"same step budget and snapshots and follows no other run", "match_steps")
    leaders = {run.match_steps for run in expanded}
    return sorted(expanded, key=lambda run: run.name not in leaders)


def select(sweep: Sweep, only: list[str]) -> list[Run]:
    """The runs matching every KEY=VALUE of `only` (env, method, score or name; VALUE may be a shell pattern,
    e.g. name=minigrid-60walls-*); SflError when none does."""
    import fnmatch

    chosen = sweep.runs
    for pair in only:
        key, sep, value = pair.partition("=")
        if not sep or key not in SELECT_KEYS:
            raise SflError(f"--only expects KEY=VALUE with KEY one of {', '.join(SELECT_KEYS)}, got {pair!r}")
        chosen = [run for run in chosen if fnmatch.fnmatchcase(str(getattr(run, key)), value)]
    if not chosen:
        raise SflError(f"no run of {sweep.spec_path} matches --only {' '.join(only)}")
    return chosen


def command_line(args: list[str]) -> str:
    return shlex.join(["sfl", *args])
