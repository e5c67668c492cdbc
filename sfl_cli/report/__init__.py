"""`sfl report`: one self-contained HTML page per comparison (docs/report.md).

`build` gathers what the page shows into one JSON-ready object (what `sfl report --json` prints), every
number from the library functions the other commands call: the runs' status and ledger, the CVaR
protocol with the difference against a baseline (`evaluate.cvar`, as `sfl cvar --compare`), the
domination heatmaps (`evaluate.dominate`, as `sfl dominate BASELINE ...`), the hand-designed test set
(`evaluate.testsets`, as `sfl eval`), the training curves (`analysis.curves`, as `sfl curves`) and the
buffer and score analyses (`analysis.score_analysis`). Per-level results come from the runs' evaluation
caches (RUN/eval/), so a report after `sfl cvar` / `sfl dominate` with the same levels, episodes and
bootstrap options rolls nothing out for them. `page.render` turns the object into HTML.
"""

from __future__ import annotations

import datetime
import json
import math
import platform
import shlex
import sys
from pathlib import Path

from sfl_cli import config as configuration, provenance as provenance_of_installed, runs as run_files
from sfl_cli.errors import SflError

CURVE_METRICS = ("test_success", "mean_return")
CURVE_AXES = ("total_env_steps", "wall_seconds")
NOT_CONFIG = ("versions", "history")  # config.json's package versions (under provenance) and resume history
LEDGER_KEYS = ("train_env_steps", "scoring_env_steps", "eval_env_steps", "total_env_steps", "wall_seconds",
               "compile_seconds")
HEADLINE_ALPHA = 10.0  # the summary's CVaR: the α nearest to 10 % (log scale) among those below 100
REPORT_PACKAGES = ("matplotlib", "scipy", "pandas")  # besides runs.PACKAGES: what drew and computed the page


def _json_safe(value):
    """NaN as null (strict JSON), tuples as lists."""
    if isinstance(value, float) and math.isnan(value):
        return None
    if isinstance(value, dict):
        return {str(key): _json_safe(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(item) for item in value]
    return value


def _run_dir(run) -> Path | None:
    """The trained run's directory (None for imported results, which hold no metrics, config or status)."""
    if run.imported:
        return None
    path = getattr(getattr(run, "trained", None), "path", None)
    return None if path is None else Path(path)


def _full_status(run) -> dict:
    directory = _run_dir(run)
    path = None if directory is None else directory / run_files.STATUS
    return run_files.read_json(path) if path is not None and path.exists() else dict(run.status)


def run_rows(runs) -> list[dict]:
    """The runs table: method, env, seeds, state, why it stopped, updates and the compute ledger."""
    rows = []
    for run in runs:
        status = _full_status(run)
        rows.append({"run": run.label, "path": str(_run_dir(run) or getattr(run, "path", "")), "method": run.method,
                     "env": run.env_name, "seeds": run.seeds, "state": status.get("state"),
                     "stopped_by": run_files.stopped_by(status), "updates_done": status.get("updates_done"),
                     "updates_total": status.get("updates_total"), "step_budget": status.get("step_budget"),
                     "time_budget": status.get("time_budget"),
                     **{key: status.get(key) for key in LEDGER_KEYS}})
    return rows


def config_differences(runs) -> list[dict]:
    """[{key, values: [one per run, None where a run lacks the key]}] for every config key whose value is
    not the same in all runs (package versions and the resume history aside); a list or mapping as compact
    JSON text."""
    flat = [configuration.flatten({key: value for key, value in _config(run).items() if key not in NOT_CONFIG},
                                 keep_empty=True) for run in runs]
    keys = list(dict.fromkeys(key for config in flat for key in config))
    differing = []
    for key in keys:
        values = [config.get(key) for config in flat]
        values = [json.dumps(value, sort_keys=True) if isinstance(value, (list, dict)) else value for value in values]
        if any(value != values[0] for value in values[1:]):
            differing.append({"key": key, "values": values})
    return differing


def level_set_params(level_set) -> dict:
    """The level set's env parameters ({} for imported results' level set, known by name only)."""
    return dict((getattr(level_set, "metadata", None) or {}).get("env_params") or {})


def _config(run) -> dict:
    return {} if run.imported else getattr(run.trained, "config", None) or {}


def imported_warnings(runs) -> list[str]:
    """One line when some runs are imported results: nothing here says what they were trained with."""
    imported = [run.label for run in runs if run.imported]
    if not imported:
        return []
    return [f"imported results: {', '.join(imported)} record no compute ledger, training config or level "
            f"distribution; equal compute and matching training levels cannot be checked here (see their source)"]


def one_seed_warnings(runs, bootstrap) -> list[str]:
    single = [run.label for run in runs if len(run.seeds) == 1]
    if not single:
        return []
    what = ("their CVaR intervals are over levels only, and the test set and curves have none"
            if bootstrap is not None else "they have no standard error")
    return [f"one seed: {', '.join(single)} ({what}); a difference of one seed says little about the method"]


def _curve_metrics(run_dirs) -> tuple[list[str], list[str]]:
    """The curve metrics every run logged a value of, and the counters every run has."""
    import pyarrow.parquet as pq

    tables = []
    for directory in run_dirs:
        path = directory / run_files.METRICS
        if not path.exists():
            return [], []
        tables.append(pq.read_table(path, columns=[name for name in (*CURVE_METRICS, *CURVE_AXES)
                                                   if name in pq.read_schema(path).names]))
    present = lambda name: all(name in table.column_names and table.column(name).null_count < table.num_rows
                               for table in tables)
    return [name for name in CURVE_METRICS if present(name)], [name for name in CURVE_AXES if present(name)]


def training_curves(runs, smooth: int, bootstrap) -> dict:
    """`analysis.curves` of the logged metrics against each counter the runs have -> {counter: report}; its
    warnings (a run being trained now) are the evaluation's too (`inputs.status_warnings`), so not repeated."""
    from sfl_cli.analysis import curves

    run_dirs = [_run_dir(run) for run in runs]
    if any(directory is None for directory in run_dirs):
        return {}
    metrics, axes = _curve_metrics(run_dirs)
    if not metrics:
        return {}
    reports = {}
    for x in axes:
        report = curves.curves(run_dirs, metrics, x, smooth, False, bootstrap)
        report.pop("warnings")
        for row, run in zip(report["runs"], runs):
            row["run"] = run.label
        reports[x] = report
    return reports


def buffer_table(runs) -> dict | None:
    """The buffer analysis (paper Table 7) of the runs that logged the probe; None if none did."""
    import pyarrow.parquet as pq

    from sfl_cli.analysis import score_analysis

    chosen = []
    for run in runs:
        directory = _run_dir(run)
        if directory is None or not (directory / run_files.METRICS).exists():
            continue
        try:
            score_analysis.buffer_columns(_config(run), pq.read_schema(directory / run_files.METRICS).names)
        except SflError:
            continue
        chosen.append(run)
    if not chosen:
        return None
    summary = score_analysis.run_buffer_analysis([_run_dir(run) for run in chosen])
    for row, run in zip(summary["runs"], chosen):
        row["run"] = run.label
    summary.pop("files")
    return summary


def score_analyses(runs, extra_dirs=()) -> list[dict]:
    """The summaries of `sfl score-analysis` found in the runs' default output (RUN/score-analysis/seed-S/)
    and in `extra_dirs` (its --out directories); read, not recomputed."""
    from sfl_cli.analysis import score_analysis

    found = []
    for run in runs:
        directory = _run_dir(run)
        if directory is not None:
            found += sorted((directory / "score-analysis").glob(f"seed-*/{score_analysis.SUMMARY_FILE}"))
    for directory in extra_dirs:
        path = Path(directory) / score_analysis.SUMMARY_FILE
        if not path.exists():
            raise SflError(f"--score-analysis {directory} holds no {score_analysis.SUMMARY_FILE}; give the --out "
                           f"directory of an `sfl score-analysis` run")
        found.append(path)
    summaries = []
    for path in dict.fromkeys(path.resolve() for path in found):
        summary = run_files.read_json(path)
        summaries.append({key: summary[key] for key in ("run", "seed", "env", "method", "levels", "copies", "steps",
                                                         "binned_by", "bins", "scores") if key in summary})
    return summaries


def headline(cvar_report: dict, dominate_report: dict | None) -> list[dict]:
    """Per run against the baseline: the differences of mean success and of CVaR at the α nearest 10 %, with
    their intervals, the probability of improvement, and a verdict from the intervals ("ahead" / "behind"
    where the mean-success interval excludes 0, "not distinguishable" where it does not, "no interval"
    without one)."""
    rows = []
    improvements = {comparison["run"]: comparison["probability_of_improvement"]
                    for comparison in (dominate_report or {}).get("comparisons", [])}
    for difference in cvar_report.get("differences", []):
        partial = [alpha for alpha in difference["cvar"] if float(alpha) < 100] or list(difference["cvar"])
        alpha = min(partial, key=lambda label: abs(math.log(float(label) / HEADLINE_ALPHA)))
        mean = difference["mean_success"]
        interval = mean.get("ci")
        if interval is None or any(bound is None for bound in interval):
            verdict = "no interval"
        elif interval[0] > 0:
            verdict = "ahead"
        elif interval[1] < 0:
            verdict = "behind"
        else:
            verdict = "not distinguishable"
        rows.append({"run": difference["run"], "baseline": difference["reference"], "mean_success": mean,
                     "alpha": alpha, "cvar": difference["cvar"][alpha], "verdict": verdict,
                     "probability_baseline_better": improvements.get(difference["run"])})
    return rows


def provenance(command: list[str] | None, runs) -> dict:
    from importlib import metadata

    packages = provenance_of_installed.versions()
    for name in REPORT_PACKAGES:
        try:
            packages[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return {"sfl_version": packages["sfl"], "command": shlex.join(command or sys.argv),
            "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
            "python": platform.python_version(), "packages": packages,
            "runs": [{"run": run.label, "preset": _config(run).get("preset"),
                      "versions": run_files.read_config(_run_dir(run)).get("versions", {}) if _run_dir(run) else {}}
                     for run in runs]}


def build(texts: list[str], levels=None, num_levels: int | None = None, episodes: int = 10, alphas=(),
          baseline: str | None = None, bootstrap=None, test_set: str | None = None, smooth: int = 1,
          score_analysis_dirs=(), command: list[str] | None = None, track=None, log=lambda text: None) -> dict:
    """What `sfl report` shows, as one JSON-ready object (docs/report.md lists its keys). `texts` are RUN
    arguments as `sfl cvar` takes them; `baseline` one of them (default the first); `test_set` "none"
    leaves the hand-designed test set out."""
    from sfl_cli import envs
    from sfl_cli.evaluate import cvar as risk
    from sfl_cli.evaluate import dominate as domination
    from sfl_cli.evaluate import inputs, testsets

    if episodes < 1:
        raise SflError(f"--episodes must be at least 1, got {episodes}")
    if smooth < 1:
        raise SflError(f"--smooth must be at least 1 (1: no smoothing), got {smooth}")
    risk.validate_alphas(alphas or [100])
    try:
        reference = 0 if baseline is None else inputs.run_index(texts, baseline)
    except SflError:
        raise SflError(f"--baseline {baseline} is not one of the runs given; name it among the RUN arguments too")
    warnings = []
    runs = inputs.load_runs(texts, warnings.append)
    env = inputs.common_env(runs)
    warnings += inputs.status_warnings(runs)
    level_set = inputs.load_levels(levels, runs, warnings.append, num_levels)
    episodes = inputs.episodes_of(runs, level_set, episodes, warnings.append)
    warnings += one_seed_warnings(runs, bootstrap) + imported_warnings(runs)
    chosen = risk.validate_alphas(alphas or risk.default_alphas(env))
    log(f"report on {len(runs)} run(s), {len(level_set):,} levels of {level_set.path}, {episodes or 'unrecorded'} episodes per level "
        f"(cached results reused)")
    cvar_report, _ = risk.evaluate(runs, level_set, chosen, episodes, track, bootstrap,
                                   reference if len(runs) > 1 else None)
    dominate_report = None
    if len(runs) > 1:
        ordered = [runs[reference]] + [run for index, run in enumerate(runs) if index != reference]
        dominate_report = domination.compare(ordered, level_set, episodes, track, bootstrap)
    test_report = None
    if any(run.imported for run in runs):  # no policy to roll out on the test levels
        test_set = "none"
    if test_set != "none" and (test_set is not None or envs.env_class(env).default_test_set is not None):
        name, test_levels = testsets.load(env, test_set)
        test_report = testsets.evaluate(runs, name, test_levels, episodes, track, bootstrap)
    report = {"title": f"{env}: {', '.join(run.label for run in runs)}", "env": env,
              "baseline": runs[reference].label, "levels": str(level_set.path), "num_levels": len(level_set),
              "level_params": level_set_params(level_set), "episodes": episodes,
              "interval": (f"{bootstrap.level:g} % stratified bootstrap CI, {bootstrap.samples} resamples"
                           if bootstrap is not None else "mean ± SE over seeds"),
              "warnings": [line.removeprefix("warning: ") for line in warnings], "runs": run_rows(runs),
              "config_differences": config_differences(runs), "cvar": cvar_report,
              "headline": headline(cvar_report, dominate_report), "dominate": dominate_report,
              "test_set": test_report, "curves": training_curves(runs, smooth, bootstrap),
              "buffers": buffer_table(runs), "score_analysis": score_analyses(runs, score_analysis_dirs),
              "provenance": provenance(command, runs)}
    return _json_safe(report)


def write(report: dict, path) -> dict:
    """Render `report` into the HTML file `path` (atomically) -> {"path", "bytes", "figures"}."""
    from sfl_cli import atomic
    from sfl_cli.report import page

    html = page.render(report)
    data = html.encode()
    atomic.write_bytes(path, data)
    return {"path": str(path), "bytes": len(data), "figures": html.count("<img ")}
