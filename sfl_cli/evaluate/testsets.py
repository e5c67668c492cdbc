"""Hand-designed test levels (paper §6): success and mean return on each named level, E episodes each.

The one test-set loader. Named sets are the env's declaration `Environment.test_sets` (Minigrid's
`holdout` mazes; JaxNav's `single` and `multi` maps, either serving a `jaxnav` or a `jaxnav-multi`
policy, since every robot is an actor of one shared network), its `default_test_set` the one training
evaluates on; or the path of a level set of the run's env (levels named by its `name` column, else by
level_id). JaxNav maps pad their robots to a common count: success and return are over each map's
active robots.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from flax import struct

from sfl_cli import envs, levelsets, statistics
from sfl_cli.errors import SflError
from sfl_cli.evaluate import episodes as episode_runner
from sfl_cli.evaluate.cvar import over_seeds


@struct.dataclass
class TestSet:
    names: list = struct.field(pytree_node=False)
    env: object = struct.field(pytree_node=False)
    env_params: object = struct.field(pytree_node=False)
    num_agents: int = struct.field(pytree_node=False)
    levels: object = None


def declared_path(name) -> Path:
    """A level-set file an env declares: a file shipped with sfl by name, or a plug-in's own by absolute path."""
    path = Path(name)
    return path if path.is_absolute() else levelsets.shipped_path(str(name))


def named(env_name: str, name: str) -> TestSet:
    """The test set `name` of `env_name`'s declaration (`Environment.test_sets`)."""
    file_name, collection, reader = envs.env_class(env_name).test_sets[name]
    level_set = levelsets.read(declared_path(file_name))
    rows = np.arange(len(level_set))
    if collection is not None:
        rows = np.array([i for i, c in enumerate(level_set.column("collections")) if collection in list(c)])
    env, params, levels = envs.env_class(reader or level_set.env_name).test_levels(level_set, rows)
    names = [level_set.column("name")[i] for i in rows]
    return TestSet(names=names, env=env, env_params=params, num_agents=episode_runner.num_agents_of(params),
                   levels=levels)


def standard(env_name: str) -> TestSet | None:
    """The test set training evaluates `env_name` on (its `default_test_set`); None if it has none."""
    default = envs.env_class(env_name).default_test_set
    return None if default is None else named(env_name, default)


def load(env_name: str, name: str | None) -> tuple[str, TestSet]:
    """-> (the set's name, its levels) for a run of `env_name`; `name` None is the env's standard set."""
    env_cls = envs.env_class(env_name)
    name = name or env_cls.default_test_set
    if name is None:
        raise SflError(f"{env_name} has no standard test set; give --test-set with a level-set file")
    if name in env_cls.test_sets:
        return name, named(env_name, name)
    path = Path(name)
    if path.suffix != ".parquet" and not path.exists():
        choices = ", ".join(env_cls.test_sets) or "none"
        raise SflError(f"unknown test set {name!r} for {env_name}; choose one of: {choices}, or give a level-set file")
    level_set = levelsets.read(path)
    if level_set.env_name != env_name:
        raise SflError(f"{path} holds {level_set.env_name} levels, but the run is a {env_name} run")
    if len(level_set) == 0:
        raise SflError(f"{path} holds no levels")
    names = ([str(n) for n in level_set.column("name")] if "name" in level_set.table.column_names
             else [f"level {i}" for i in level_set.column("level_id")])
    env = level_set.env
    return str(path), TestSet(names=names, env=env, env_params=level_set.params,
                              num_agents=episode_runner.num_agents_of(level_set.params), levels=level_set.levels)


def evaluate(runs, test_set_name: str, test_set: TestSet, episodes: int, track=None,
             bootstrap: statistics.Bootstrap | None = None) -> dict:
    """-> {"test_set", "episodes", "levels": names, "runs": [{"run", "env", "method", "seeds", status...,
    "mean_success", "levels": [{"name", "success", "mean_return"}]}]} (each statistic {"mean", "se",
    "per_seed"} over seeds). With `bootstrap`, each statistic gains its bootstrap interval over seeds
    (the hand-designed levels are a fixed set, not a sample: they are not resampled; NaN for one seed)."""
    count = len(test_set.names)
    ids = np.arange(count)
    report = {"test_set": test_set_name, "episodes": episodes, "levels": list(test_set.names), "runs": []}
    for run in runs:
        success, returns = [], []
        for seed in run.seeds:
            advance = track(f"{run.label} seed {seed} on {test_set_name}", count) if track else None
            seed_success, seed_returns = episode_runner.evaluate_levels(
                run.trained.trainer.module, run.trained.params[seed], test_set.env.name, test_set.env_params, test_set.levels,
                ids, episode_runner.pass_key(seed, "test"), episodes, advance)
            success.append(seed_success)
            returns.append(seed_returns)
        success, returns = np.array(success), np.array(returns)
        row = {"run": run.label, "env": run.env_name, "method": run.trained.method, "seeds": run.seeds, **run.status,
               "mean_success": over_seeds(success.mean(axis=1)),
               "levels": [{"name": name, "success": over_seeds(success[:, i]), "mean_return": over_seeds(returns[:, i])}
                          for i, name in enumerate(test_set.names)]}
        if bootstrap is not None:
            interval = lambda values: statistics.mean_interval(values, bootstrap.level, bootstrap.samples,
                                                               bootstrap.seed, bootstrap.method)
            row["mean_success"].update(bootstrap.fields(interval(success.mean(axis=1))))
            for statistic, values in (("success", success), ("mean_return", returns)):
                low, high = interval(values)
                for index, level in enumerate(row["levels"]):
                    level[statistic].update(bootstrap.fields((low[index], high[index])))
            row["ci_over"] = "seeds"
        report["runs"].append(row)
    return report
