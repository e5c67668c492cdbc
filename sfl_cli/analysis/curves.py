"""Training curves (issue 14): metrics of trained runs against one counter of the compute ledger, mean over
seeds with a band, read from each run's metrics.parquet (nothing is rolled out).

Points. A run's curve of a metric has one point per update at which the metric was logged (test-set
success only every `eval.every` updates) and at least one seed has a finite value (NaN, e.g. a level
statistic of an update without a completed episode, counts as not logged). x at a point is the chosen
counter at that update (`updates` is update + 1; the others are metrics.parquet's cumulative columns).
A run's seeds train in one program, so their counters agree; the mean over the seeds is taken.

Smoothing (`smooth` = W). Each seed's curve, before the statistics over seeds, is replaced by its trailing
moving average over W points: point i becomes the mean of that seed's finite values at points
max(0, i − W + 1) … i (fewer than W at the start, NaN where none is finite). x stays as it is; W = 1 leaves
the curve unchanged.

Over seeds, at each point: the mean and SE = std(ddof=1) / sqrt(n) over the n seeds with a finite value
there (`None` for n < 2), the definition of `sfl cvar`. `band_over_seeds` is the one place the band is
computed: a `--ci LEVEL` option would add `statistics.mean_interval` (bootstrap over seeds) there as
per-point `low` / `high`.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from sfl_cli import runs
from sfl_cli.errors import SflError

X_AXES = {
    "updates": "PPO updates done",
    "train_env_steps": "env steps trained on",
    "total_env_steps": "env steps of training, scoring and evaluation",
    "wall_seconds": "training seconds, compilation excluded",
}
DEFAULT_METRICS = ("test_success", "mean_return")
DEFAULT_X = "total_env_steps"
TEST_SUCCESS, PER_LEVEL = "test_success", "test_success/"
NOT_METRICS = ("update", "seed", "env_steps", "train_env_steps", "scoring_env_steps", "eval_env_steps",
               "total_env_steps", "wall_seconds", "compile_seconds")


def _check_options(x: str, smooth: int) -> None:
    if x not in X_AXES:
        raise SflError(f"--x must be one of {', '.join(X_AXES)}, got {x!r}")
    if smooth < 1:
        raise SflError(f"--smooth must be at least 1 (1: no smoothing), got {smooth}")


def _read(run_dir) -> tuple[dict, pa.Schema]:
    config = runs.read_config(run_dir)
    path = Path(run_dir) / runs.METRICS
    if not path.exists():
        raise SflError(f"{run_dir} has no {runs.METRICS} yet; train it first")
    return config, pq.read_schema(path)


def _check_one_env(run_dirs, configs) -> str:
    names = {config["env"]["name"] for config in configs}
    if len(names) > 1:
        listed = ", ".join(f"{run_dir} ({config['env']['name']})" for run_dir, config in zip(run_dirs, configs))
        raise SflError(f"the runs are of different envs ({listed}); draw curves of runs of one env")
    return names.pop()


def _logged_metrics(columns) -> str:
    """The metric columns of a run, for an error message (per-level test success summarised)."""
    levels = [name for name in columns if name.startswith(PER_LEVEL)]
    named = [name for name in columns if name not in NOT_METRICS and not name.startswith(("time_", PER_LEVEL))]
    return ", ".join(named + ([f"{PER_LEVEL}<name> for {len(levels)} levels"] if levels else []))


def _expand_per_level(metrics: list[str], schemas) -> list[str]:
    """`test_success` replaced by the per-level columns `test_success/<name>` of the runs (in order of first
    appearance)."""
    if TEST_SUCCESS not in metrics:
        raise SflError(f"--per-level draws {TEST_SUCCESS} per named test level; add --metric {TEST_SUCCESS}")
    levels = list(dict.fromkeys(name for schema in schemas for name in schema.names if name.startswith(PER_LEVEL)))
    if not levels:
        raise SflError(f"no run logged per-level test success ({PER_LEVEL}<name> columns): they were trained "
                       "without test-set evaluations (eval.every = 0, or no test set)")
    at = metrics.index(TEST_SUCCESS)
    return metrics[:at] + levels + [name for name in metrics[at + 1:] if name not in levels]


def _missing(run_dir, schema: pa.Schema, metrics, x: str) -> list[str]:
    """What of `metrics` and `x` the run's metrics lack (column names only; a column of nulls is found later)."""
    problems = []
    if x != "updates" and x not in schema.names:
        present = [name for name in X_AXES if name == "updates" or name in schema.names]
        problems.append(f"{run_dir} predates the compute ledger (its metrics have no {x}); available --x: "
                        f"{', '.join(present)}")
    lacking = [metric for metric in metrics if metric not in schema.names]
    if lacking:
        problems.append(f"{run_dir} has no metric {', '.join(lacking)} (it logs: {_logged_metrics(schema.names)})")
    return problems


def _grid(table: pa.Table, column: str, seed_index, update_index, shape) -> np.ndarray:
    """Column values as [seeds, updates] in float64, NaN where a row is missing or null."""
    grid = np.full(shape, np.nan)
    grid[seed_index, update_index] = table.column(column).cast(pa.float64()).to_numpy()
    return grid


def moving_average(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing moving average along the last axis over `window` points, of the finite values only (see
    the module docstring); NaN where a window holds none."""
    finite = np.isfinite(values)
    running = lambda counts: np.concatenate([np.zeros_like(counts[..., :1]), np.cumsum(counts, axis=-1)], axis=-1)
    sums, counts = running(np.where(finite, values, 0.0)), running(finite.astype(np.float64))
    ends = np.arange(1, values.shape[-1] + 1)
    starts = np.maximum(ends - window, 0)
    window_sums, window_counts = sums[..., ends] - sums[..., starts], counts[..., ends] - counts[..., starts]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(window_counts > 0, window_sums / window_counts, np.nan)


def band_over_seeds(values: np.ndarray) -> dict:
    """Per point (column) of values [seeds, points]: mean and SE over the seeds with a finite value."""
    finite = np.isfinite(values)
    count = finite.sum(axis=0)
    total = np.where(finite, values, 0.0).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = total / count
        squares = np.where(finite, (values - mean) ** 2, 0.0).sum(axis=0)
        se = np.where(count > 1, np.sqrt(squares / (count - 1)) / np.sqrt(count), np.nan)
    return {"mean": mean, "se": se}


def _numbers(values, integral: bool = False) -> list:
    """JSON-ready: NaN as None, integral counters as int."""
    return [None if not math.isfinite(value) else int(round(value)) if integral else float(value)
            for value in np.asarray(values, np.float64)]


def run_curves(run_dir, config: dict, metrics, x: str, smooth: int = 1, bootstrap=None) -> dict:
    """One run's {run, env, method, seeds, metrics: {M: {x, mean, se, per_seed: {seed: [...]}}}}; with
    `bootstrap` (a statistics.Bootstrap) each curve also has ci: [low [...], high [...]], the bootstrap
    interval over seeds of the mean at each point (null where a seed has no value or there is one seed)."""
    columns = ["update", "seed"] + ([] if x == "updates" else [x]) + list(metrics)
    table = pq.read_table(Path(run_dir) / runs.METRICS, columns=list(dict.fromkeys(columns)))
    seeds, seed_index = np.unique(table.column("seed").to_numpy(), return_inverse=True)
    updates, update_index = np.unique(table.column("update").to_numpy(), return_inverse=True)
    shape = (len(seeds), len(updates))
    counter = (np.broadcast_to(updates + 1.0, shape) if x == "updates"
               else _grid(table, x, seed_index, update_index, shape))
    integral = x == "updates" or pa.types.is_integer(table.schema.field(x).type)
    curves, empty = {}, []
    for metric in metrics:
        values = _grid(table, metric, seed_index, update_index, shape)
        points = np.isfinite(values).any(axis=0)
        if not points.any():
            empty.append(metric)
            continue
        values, at = values[:, points], counter[:, points]
        logged = np.isfinite(values)
        without = (logged & ~np.isfinite(at)).any(axis=0)
        if without.any():
            first = int(updates[points][without][0])
            raise SflError(f"{run_dir} predates the compute ledger at {int(without.sum())} of its logged updates "
                           f"(from update {first}, {x} is missing); draw it with --x updates")
        x_values = np.where(logged, at, 0.0).sum(axis=0) / logged.sum(axis=0)
        smoothed = moving_average(values, smooth)
        band = band_over_seeds(smoothed)
        curves[metric] = {"x": _numbers(x_values, integral), "mean": _numbers(band["mean"]), "se": _numbers(band["se"]),
                          "per_seed": {str(int(seed)): _numbers(row) for seed, row in zip(seeds, smoothed)}}
        if bootstrap is not None:
            from sfl_cli import statistics

            low, high = statistics.mean_interval(smoothed, bootstrap.level, bootstrap.samples, bootstrap.seed,
                                                 bootstrap.method)
            curves[metric]["ci"] = [_numbers(low), _numbers(high)]
    if empty:
        raise SflError(f"{run_dir} has no value of {', '.join(empty)} in any row (never logged, or NaN throughout)")
    return {"run": str(run_dir), "env": config["env"]["name"], "method": config["method"],
            "seeds": [int(seed) for seed in seeds], "metrics": curves}


def curves(run_dirs, metrics=DEFAULT_METRICS, x: str = DEFAULT_X, smooth: int = 1, per_level: bool = False,
           bootstrap=None) -> dict:
    """Curves of every run -> {x, x_label, env, smooth, band ("se", or "ci" with `bootstrap`: then also
    ci_level, bootstrap_samples), metrics, runs: [run_curves(...) and trained_by: the process training it now,
    or None], warnings: [a line per run being trained now]}. SflError, one line naming every run's
    missing metric or counter, when any is missing or the runs' envs differ."""
    _check_options(x, smooth)
    metrics = list(dict.fromkeys(metrics or DEFAULT_METRICS))
    configs, schemas = zip(*[_read(run_dir) for run_dir in run_dirs])
    env = _check_one_env(run_dirs, configs)
    if per_level:
        metrics = _expand_per_level(metrics, schemas)
    problems = [problem for run_dir, schema in zip(run_dirs, schemas)
                for problem in _missing(run_dir, schema, metrics, x)]
    if problems:
        raise SflError("; ".join(problems))
    curves_of_runs, warnings = [], []
    for run_dir, config in zip(run_dirs, configs):
        trained_by, warning = runs.training_now(run_dir)  # read while it trains: its curves end early
        warnings += [warning] if warning else []
        try:
            curves_of_runs.append({**run_curves(run_dir, config, metrics, x, smooth, bootstrap),
                                   "trained_by": trained_by})
        except SflError as error:
            problems.append(str(error))
    if problems:
        raise SflError("; ".join(problems))
    band = {"band": "se"} if bootstrap is None else {"band": "ci", "ci_level": bootstrap.level,
                                                    "bootstrap_samples": bootstrap.samples}
    return {"x": x, "x_label": f"{x} ({X_AXES[x]})", "env": env, "smooth": smooth, **band, "metrics": metrics,
            "runs": curves_of_runs, "warnings": warnings}
