"""What the evaluation commands are given: runs (a run directory, or some of its seeds; or an
imported-results directory, `imported.ImportedRun`) and a level set, checked against each other before any
rollout."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from sfl_cli import envs, levelsets, runs as run_files, train
from sfl_cli.errors import SflError
from sfl_cli.evaluate import imported as imported_results
from sfl_cli.evaluate import results as results_cache

SEED_SUFFIX = ":seed="
STATUS_KEYS = ("updates_done", "updates_total", "state", "total_env_steps", "wall_seconds")
STOPPED_BY = "stopped_by"  # beside them: why its training ended (`runs.stopped_by`: finished, step budget, ...)
# Beside them, in each run's report row: `params_update` (the update its parameters are from: the last
# complete checkpoint's, unless finished), `params_from` ("params" or "checkpoint") and `trained_by` (the
# process training it right now: {pid, host, since}; None when none is).
READ_KEYS = ("params_update", "params_from", "trained_by")
STEPS_TOLERANCE = 0.10  # runs whose total_env_steps differ by more are not compute-matched (nor by time, wall_seconds)
BUDGETS = ("step budget", "time budget")  # `runs.stopped_by`'s budgets: a run stopped by one ended as planned


@dataclasses.dataclass
class EvalRun:
    label: str  # how tables, JSON and figures name the run
    trained: train.TrainedRun
    status: dict = dataclasses.field(default_factory=dict)  # STATUS_KEYS, None where unknown
    imported = False
    _digest: tuple = dataclasses.field(default=(None, None), repr=False)  # (level set, its digest), last asked

    @property
    def seeds(self) -> list[int]:
        return sorted(self.trained.params)

    @property
    def env_name(self) -> str:
        return self.trained.env_name

    @property
    def method(self) -> str:
        return self.trained.method

    def results(self, seed: int, level_set, episodes: int) -> results_cache.SeedResults:
        """One seed's per-level results on `level_set` (from the cache; `ensure` rolls out the rest)."""
        if self._digest[0] is not level_set:
            self._digest = (level_set, results_cache.levels_digest(level_set))
        return results_cache.SeedResults(self, seed, level_set, self._digest[1], episodes)


def parse_run(text: str) -> tuple[Path, list[int] | None]:
    """'RUN' (every seed) or 'RUN:seed=1' / 'RUN:seed=0,2' (those seeds) -> (run directory, seeds)."""
    path, sep, seeds = str(text).rpartition(SEED_SUFFIX)
    if not sep:
        return Path(text), None
    try:
        chosen = [int(part) for part in seeds.split(",") if part.strip()]
    except ValueError:
        chosen = []
    if not chosen:
        raise SflError(f"cannot read the seeds in {text!r}; write RUN:seed=1 or RUN:seed=0,2")
    return Path(path), sorted(set(chosen))


def run_index(texts: list[str], text: str) -> int:
    """Which of the RUN arguments `texts` names the same run and seeds as `text` (for --compare)."""
    identity = lambda given: (lambda path, seeds: (path.resolve(), tuple(seeds or ())))(*parse_run(given))
    for index, given in enumerate(texts):
        if identity(given) == identity(text):
            return index
    raise SflError(f"--compare {text} is not one of the runs given; name it among the RUN arguments too")


def load_runs(texts: list[str], warn=lambda text: None) -> list[EvalRun]:
    """The runs named on the command line, labelled by directory name (plus `:seed=…` when chosen). Two
    runs whose names clash are labelled by as much of their paths as tells them apart (with a warning);
    the same run and seeds given twice is an error."""
    parsed = [parse_run(text) for text in texts]
    seen = {}
    for text, (path, seeds) in zip(texts, parsed):
        identity = (path.resolve(), tuple(seeds or ()))
        if identity in seen:
            raise SflError(f"{text} is given twice (as {seen[identity]} too); name each run once")
        seen[identity] = text
    suffix = lambda seeds: f"{SEED_SUFFIX}{','.join(map(str, seeds))}" if seeds else ""
    depth, labels = 1, None
    while True:
        labels = ["/".join(path.resolve().parts[-depth:]) + suffix(seeds) for path, seeds in parsed]
        if len(set(labels)) == len(labels) or depth > max(len(path.resolve().parts) for path, _ in parsed):
            break
        depth += 1
    if depth > 1:
        warn(f"runs share a directory name; labelled by their paths: {', '.join(labels)}")
    return [imported_results.load_imported(path, seeds, label) if imported_results.is_imported(path)
            else _trained_run(label, train.load_run(path, seeds)) for label, (path, seeds) in zip(labels, parsed)]


def _trained_run(label: str, trained: train.TrainedRun) -> EvalRun:
    return EvalRun(label=label, trained=trained, status=run_status(trained.path, trained))


def trained_only(runs: list, command: str) -> None:
    """SflError if any of `runs` is imported results (which have no policy to roll out)."""
    for run in runs:
        if run.imported:
            raise SflError(f"{run.label} holds imported results, which have no policy to roll out; {command} needs "
                           f"runs trained by `sfl train`")


def run_status(run_dir, trained: train.TrainedRun | None = None) -> dict:
    """What a run did, from RUN/status.json: updates_done, updates_total, state (finished, stopped,
    interrupted, running), total_env_steps, wall_seconds; None for what it does not record (runs written
    before the compute ledger have no total_env_steps or wall_seconds). With the `trained` run read from
    it: what was read (READ_KEYS)."""
    path = Path(run_dir) / run_files.STATUS
    status = run_files.read_json(path) if path.exists() else {}
    read = {} if trained is None else {"params_update": trained.update, "params_from": trained.source,
                                       "trained_by": run_files.holder(run_dir)}
    return {**{key: status.get(key) for key in STATUS_KEYS}, STOPPED_BY: run_files.stopped_by(status), **read}


def status_warnings(runs: list[EvalRun]) -> list[str]:
    """One line per run that is not finished (nor stopped by its budget), and one if the runs' total_env_steps
    differ by more than 10 % (unless every run was stopped by a time budget within 10 % of the same wall time)."""
    lines = []
    for run in runs:
        status = run.status
        if run.imported:
            continue
        if status.get("trained_by") is not None:
            lines.append(f"warning: {run.label} is being trained now (by {run_files.describe_holder(status['trained_by'])})"
                         f": evaluating its last complete checkpoint, update {status['params_update']} of "
                         f"{status['updates_total']}")
        elif status["state"] is None:
            lines.append(f"warning: {run.label} has no status.json; cannot tell whether it finished training")
        elif status["state"] != "finished" and status.get("stopped_by") not in BUDGETS:  # a budget: a chosen end
            at = status["updates_done"] if status.get("params_update") is None else status["params_update"]
            if status["state"] == "running" and "trained_by" in status:  # read, and no process holds its lock
                lines.append(f"warning: {run.label} ended while training (killed?): evaluating its last complete "
                             f"checkpoint, update {at} of {status['updates_total']}")
            else:
                lines.append(f"warning: {run.label} is {status['state']} at {at} of "
                             f"{status['updates_total']} updates: it is compared before the end of its training")
    steps = {run.label: run.status["total_env_steps"] for run in runs if run.status["total_env_steps"] is not None}
    walls = [run.status["wall_seconds"] for run in runs if run.status.get("stopped_by") == "time budget"]
    time_matched = len(walls) == len(runs) > 1 and max(walls) <= (1 + STEPS_TOLERANCE) * min(walls)
    # every run stopped by the same time budget is matched by time, whatever its env steps
    if not time_matched and len(set(steps.values())) > 1 and max(steps.values()) > (1 + STEPS_TOLERANCE) * min(steps.values()):
        listed = ", ".join(f"{label} {value:,}" for label, value in steps.items())
        lines.append(f"warning: the runs' total_env_steps differ by more than {STEPS_TOLERANCE:.0%} ({listed}): "
                     f"the comparison is not compute-matched")
    return lines


def common_env(runs: list[EvalRun]) -> str:
    names = {run.env_name for run in runs}
    if len(names) > 1:
        listed = ", ".join(f"{run.label} ({run.env_name})" for run in runs)
        raise SflError(f"the runs are of different envs ({listed}); compare runs of one env on one level set")
    return names.pop()


def declared_levels(env_name: str) -> list[Path]:
    """The env's evaluation level sets (`Environment.shipped_levels`), the default first."""
    from sfl_cli.evaluate import testsets

    declared = envs.env_class(env_name).shipped_levels
    names = () if declared is None else (declared,) if isinstance(declared, str) else tuple(declared)
    return [testsets.declared_path(name) for name in names]


def training_params(run) -> dict:
    """The env params a trained run trained with (its resolved config's), as a plain dict; {} for imported
    results, which do not record them."""
    if run.imported:
        return {}
    trainer = run.trained.trainer
    return trainer.env.params_to_dict(trainer.env_params)


def _defines_levels(env_name: str, key: str) -> bool:
    """Whether env param `key` defines the level distribution (`Environment.level_params`; None: every one)."""
    declared = envs.env_class(env_name).level_params
    return declared is None or key in declared


def shipped_levels(env_name: str, runs: list | tuple = ()) -> Path:
    """The shipped level set to evaluate `runs` on: the env's set whose stored env params equal the trained
    runs' training params in every param that defines the level distribution; the default (the first,
    the paper's distribution) when none matches or the runs trained on different distributions. SflError
    if the env ships none."""
    paths = [path for path in declared_levels(env_name) if path.exists()]
    if not paths:
        declared = declared_levels(env_name)
        raise SflError(f"no shipped level set for {env_name}{f' ({declared[0].name})' if declared else ''}; "
                       f"give one with --levels")
    trained = [{key: value for key, value in training_params(run).items() if _defines_levels(env_name, key)}
               for run in runs if not run.imported]
    if trained and all(params == trained[0] for params in trained):
        for path in paths:
            stored = levelsets.read_metadata(path)[0]["env_params"]
            if all(stored.get(key) == value for key, value in trained[0].items()):
                return path
    return paths[0]


def distribution_warnings(runs: list, level_set) -> list[str]:
    """One line per trained run whose training env params differ from the level set's: the params that
    define the level distribution (the evaluation is then not on the distribution trained on), and the
    others (the rollouts use the level set's params, e.g. JaxNav's robot dynamics), with the command that
    samples a set of the run's params."""
    env = envs.env_class(level_set.env_name)
    stored = level_set.metadata["env_params"]
    lines = []
    for run in runs:
        trained = training_params(run)
        differing = [key for key in trained if key in stored and trained[key] != stored[key]]
        if not differing:
            continue
        distribution = [key for key in differing if _defines_levels(level_set.env_name, key)]
        others = [key for key in differing if key not in distribution]
        said = []
        if distribution:
            words = env.level_params or {}
            said.append(f"trained at {', '.join(f'{key} {trained[key]}' for key in distribution)}, evaluating levels "
                        f"of {', '.join(words.get(key, key + ' {}').format(stored[key]) for key in distribution)}")
        if others:
            said.append(f"is evaluated with the level set's {', '.join(f'{key} {stored[key]}' for key in others)} "
                        f"(trained at {', '.join(f'{key} {trained[key]}' for key in others)}; the rollouts use the "
                        f"level set's params)")
        sets = " ".join(f"--set {key}={trained[key]}" for key in differing)
        lines.append(f"warning: {run.label} {'; and '.join(said)} (give --levels with a set of the trained "
                     f"{'distribution' if distribution else 'params'}: sfl sample-levels --env {level_set.env_name} "
                     f"{sets} -n {len(level_set)} --solvable-only -o levels.parquet)")
    return lines


def load_levels(path, runs: list[EvalRun], warn=lambda text: None, count: int | None = None) -> levelsets.LevelSet:
    """The level set to evaluate on (default: the env's shipped 10,000 solvable levels of the runs'
    training distribution, `shipped_levels`), checked against the runs' env, with a warning for each
    trained run whose training params differ from the set's (`distribution_warnings`); only its first
    `count` levels when given. Imported results alone are evaluated on their own level set
    (`imported.ImportedLevels`); beside trained runs, on the trained runs' level set, which must be theirs
    (the same digest). Results on different level sets are an error."""
    if count is not None and count < 1:
        raise SflError(f"--num-levels must be at least 1, got {count}")
    env_name = common_env(runs)
    imported = [run for run in runs if run.imported]
    if imported and len(imported) == len(runs) and path is None:
        if count is not None:
            raise SflError("--num-levels applies to trained runs; imported results are evaluated on all their levels")
        imported_results.same_level_set(runs)
        return imported[0].levels()
    if path is None:
        path = shipped_levels(env_name, runs)
    level_set = levelsets.read(path)
    if level_set.env_name != env_name:
        raise SflError(f"{runs[0].label} is a {env_name} run but {path} holds {level_set.env_name} levels; "
                       f"give --levels with {env_name} levels")
    if len(level_set) == 0:
        raise SflError(f"{path} holds no levels")
    if count is not None:
        if count > len(level_set):
            warn(f"warning: --num-levels {count} is more than the {len(level_set)} levels of {path}; "
                 f"evaluating all {len(level_set)}")
        level_set = level_set.head(count)
    ids = level_set.column("level_id")
    if len(np.unique(ids)) != len(ids):
        raise SflError(f"{path} has repeated level_id values; every level needs its own id")
    if ids.min() < 0 or ids.max() >= 2**32:
        raise SflError(f"{path} has level_id values outside [0, 2^32)")
    if imported:
        imported_results.same_level_set(runs, level_set, results_cache.levels_digest(level_set))
    for line in distribution_warnings(runs, level_set):
        warn(line)
    unsolvable = int(np.sum(~level_set.column("solvable").astype(bool)))
    if unsolvable:
        warn(f"warning: {unsolvable} of {len(level_set)} levels in {path} are unsolvable; they count as failures "
             f"(write solvable sets with `sfl sample-levels --solvable-only`)")
    return level_set


def episodes_of(runs: list, level_set, episodes: int, warn=lambda text: None) -> int | None:
    """The episodes per level the statistics count: imported results alone count theirs (None where not
    recorded); beside trained runs, the trained runs' `episodes`, with a warning for imported results of
    another count."""
    if isinstance(level_set, imported_results.ImportedLevels):
        counts = {run.label: run.info.get("episodes") for run in runs}
        if len(set(counts.values())) > 1:
            listed = ", ".join(f"{label} {count or 'unrecorded'}" for label, count in counts.items())
            warn(f"warning: the imported results count different episodes per level ({listed}): the comparison is "
                 f"not episode-matched")
        return level_set.episodes
    for run in runs:
        if run.imported and run.info.get("episodes") != episodes:
            warn(f"warning: {run.label} counts {run.info.get('episodes') or 'unrecorded'} episodes per level, the "
                 f"trained runs {episodes}: the comparison is not episode-matched")
    return episodes
