"""The tables of plots/README.md, made from the `--json` files the pipeline (run.sh) leaves in
plots/*/data/; tests/test_plots_readme.py checks that the README's tables are these.

    python experiments/laptop/tables.py            # print every table
    python experiments/laptop/tables.py --write    # rewrite the tables between the markers in plots/README.md
    python experiments/laptop/tables.py --check    # exit 1 naming each table that differs

A table in the README sits between `<!-- table: DIR/KIND -->` and `<!-- end table -->`, where DIR is a
figure directory under plots/ (laptop-ENV-steps or laptop-ENV-time) and KIND one of `KINDS`.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

PLOTS = Path(__file__).resolve().parents[2] / "plots"
MARKER = re.compile(r"<!-- table: (?P<name>[\w./-]+) -->\n(?P<body>.*?)<!-- end table -->\n", re.S)


def _load(directory: Path, file_name: str):
    path = directory / "data" / file_name
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing: run experiments/laptop/run.sh (see plots/README.md)")
    return json.loads(path.read_text())


def _parts(directory: Path) -> tuple[str, str]:
    """laptop-minigrid-60walls-steps -> ("minigrid-60walls", "steps"): the group (an env, or an env on one
    level distribution) and the table (the budget the runs were stopped by)."""
    group, table = directory.name.removeprefix("laptop-").rsplit("-", 1)
    return group, table


def _method(run: str, env: str) -> str:
    return Path(run).name.removeprefix(f"{env}-")


def _row(cells) -> str:
    return "| " + " | ".join(str(cell) for cell in cells) + " |"


def _table(header, rows) -> str:
    return "\n".join([_row(header), _row(["---"] * len(header)), *(_row(row) for row in rows)]) + "\n"


def _interval(stats: dict, digits: int = 3, signed: bool = False) -> str:
    """A statistic with its bootstrap interval: `0.340 [0.200, 0.450]`."""
    value = (stats["value"] if "value" in stats else stats["mean"]) + 0.0  # + 0.0: no "-0.000" from a negated zero
    sign = "+" if signed else ""
    text = f"{value:{sign}.{digits}f}"
    if stats.get("ci") is not None:
        low, high = (bound + 0.0 for bound in stats["ci"])
        text += f" [{low:{sign}.{digits}f}, {high:{sign}.{digits}f}]"
    return text


def _millions(steps: int) -> str:
    return f"{steps / 1e6:.2f} M"


def ledger(directory: Path) -> str:
    """Each run's ledger at its checkpoint for this table (per seed; the largest seed's evaluation steps)."""
    env, table = _parts(directory)
    report = _load(directory, f"{table}-{env}-cvar.json")
    rows = []
    for run in report["runs"]:
        name = Path(run["run"]).name
        status = _load(directory, f"train-{table}-{name}.json")
        rows.append([_method(name, env), status["updates_done"], _millions(status["train_env_steps"]),
                     _millions(status["scoring_env_steps"]), _millions(status["eval_env_steps"]),
                     _millions(status["total_env_steps"]), f"{status['wall_seconds']:.0f}",
                     f"{status['compile_seconds']:.0f}"])
    return _table(["method", "updates", "train env steps", "scoring", "eval", "total", "wall s (no compile)",
                   "compile s"], rows)


def _alphas(report: dict) -> list[str]:
    return list(report["runs"][0]["cvar"])


def _cvar(directory: Path, prefix: str) -> str:
    env, table = _parts(directory)
    report = _load(directory, f"{table}-{env}-{prefix}cvar.json")
    alphas = _alphas(report)
    rows = [[_method(run["run"], env), *(_interval(run["cvar"][alpha]) for alpha in alphas)] for run in report["runs"]]
    return _table(["method", *(f"α={alpha}%" for alpha in alphas)], rows)


def _cvar_difference(directory: Path, prefix: str) -> str:
    env, table = _parts(directory)
    report = _load(directory, f"{table}-{env}-{prefix}cvar.json")
    alphas = _alphas(report)
    rows = [[f"{_method(row['run'], env)} − {_method(row['reference'], env)}",
             *(_interval(row["cvar"][alpha], signed=True) for alpha in alphas)] for row in report["differences"]]
    return _table(["difference", *(f"α={alpha}%" for alpha in alphas)], rows)


def cvar(directory: Path) -> str:
    """CVaR of success at every α with its 95 % interval (α = 100: the mean success)."""
    return _cvar(directory, "")


def cvar_difference(directory: Path) -> str:
    """Every run's CVaR minus the first run's, with the paired bootstrap interval of the difference."""
    return _cvar_difference(directory, "")


def easy_cvar(directory: Path) -> str:
    return _cvar(directory, "easy-")


def easy_cvar_difference(directory: Path) -> str:
    return _cvar_difference(directory, "easy-")


def dominate(directory: Path) -> str:
    env, table = _parts(directory)
    report = _load(directory, f"{table}-{env}-dominate.json")
    reference = _method(report["reference"], env)
    rows = [[_method(comparison["run"], env), f"{comparison['better']:.1%}", f"{comparison['equal']:.1%}",
             f"{comparison['worse']:.1%}", _interval(comparison["probability_of_improvement"], digits=2)]
            for comparison in report["comparisons"]]
    return _table(["against", f"{reference} better", "equal", "worse", f"P({reference} > it)"], rows)


def test_set(directory: Path) -> str:
    env, table = _parts(directory)
    report = _load(directory, f"{table}-{env}-test-set.json")
    rows = [[_method(run["run"], env), _interval(run["mean_success"], digits=2),
             *(_interval(level["success"], digits=2) for level in run["levels"])] for run in report["runs"]]
    return _table(["method", "mean", *report["levels"]], rows)


def buffers(directory: Path) -> str:
    """The probe's statistics of the levels each curriculum trains on: mean ± std over seeds."""
    env, table = _parts(directory)
    report = _load(directory, f"{table}-{env}-buffers.json")
    quantities = ("learnability_mean", "learnability_median", "success_mean", "success_median")
    rows = [[_method(run["run"], env), run["updates"],
             *(f"{run[quantity]['mean']:.3f} ± {run[quantity]['std']:.3f}" for quantity in quantities)]
            for run in report["runs"]]
    return _table(["method", "updates", "learnability mean", "median", "success mean", "median"], rows)


def _number(value, spec: str) -> str:
    return "—" if value is None else f"{value:{spec}}"  # None: a correlation with a constant


def score_analysis(directory: Path) -> str:
    """Pearson r (and p) of each score against success and return on the PLR checkpoint's binned levels."""
    env, _ = _parts(directory)
    report = _load(directory, f"{env}-score-analysis-plr.json")
    rows = [[score, *(_number(stats[against][key], spec) for against in ("vs_success", "vs_return")
                      for key, spec in (("r", ".2f"), ("p", ".2g"))), stats["vs_success"]["n"]]
            for score, stats in report["scores"].items()]
    return _table(["score", "r vs success", "p", "r vs return", "p", "n"], rows)


FRACTIONS = ("0.25", "0.5", "1")  # the budget fractions the pipeline evaluates (sweep.toml's snapshots)
AGAINST = ("dr", "plr")  # SFL minus each of these, by budget


def _flip(stats: dict) -> dict:
    """B − SFL (what --compare gives, SFL the reference) -> SFL − B, its interval mirrored."""
    ci = stats.get("ci")
    return {"value": -stats["value"], "ci": None if ci is None else [-ci[1], -ci[0]]}


def by_budget(plots: Path, group: str, table: str, against=AGAINST) -> list[dict]:
    """[{fraction, method, cvar10, mean, spent}] of SFL − method (each of `against`; None: every run compared) at
    each budget fraction the data has; `spent`: what SFL and the method spent of the table's budget (total env
    steps, or training seconds; None where the data does not say)."""
    rows = []
    for fraction in FRACTIONS:
        label = table if fraction == "1" else f"{table}-{fraction}"
        path = plots / f"laptop-{group}-{table}" / "data" / f"{label}-{group}-cvar.json"
        if not path.exists():
            continue
        report = json.loads(path.read_text())
        if _method(report["reference"], group) != "sfl":
            raise ValueError(f"{path}: the reference of --compare is {report['reference']}, not the SFL run")
        counted = {Path(run["run"]).name: run.get("total_env_steps" if table == "steps" else "wall_seconds")
                   for run in report.get("runs", [])}
        spent = lambda run: counted.get(Path(run).name)
        for difference in report["differences"]:
            method = _method(difference["run"], group)
            if against is None or method in against:
                rows.append({"fraction": float(fraction), "method": method,
                             "cvar10": _flip(difference["cvar"]["10"]), "mean": _flip(difference["mean_success"]),
                             "spent": (spent(report["reference"]), spent(difference["run"]))})
    return rows


def budgets(directory: Path) -> str:
    """SFL − DR and SFL − PLR at CVaR@10 % and at the mean success, with 95 % intervals, at each budget fraction."""
    group, table = _parts(directory)
    amount = (lambda value: _millions(value)) if table == "steps" else (lambda value: f"{value / 60:.1f} min")
    spent = lambda pair: " / ".join("—" if value is None else amount(value) for value in pair)
    rows = [[f"{row['fraction']:g}", f"sfl − {row['method']}", spent(row["spent"]), _interval(row["cvar10"], signed=True),
             _interval(row["mean"], signed=True)] for row in by_budget(directory.parent, group, table)]
    if not rows:
        raise FileNotFoundError(f"{directory}/data has no {table}-*-{group}-cvar.json: run experiments/laptop/run.sh")
    counted = "total env steps" if table == "steps" else "training wall time"
    return _table(["budget fraction", "difference", f"spent ({counted}: sfl / it)", "CVaR@10%", "mean success"], rows)


def _dr_curves(steps_directory: Path, group: str) -> dict:
    """DR's smoothed probe curves against total_env_steps in the group's step table: {metric: {x, mean, se}}."""
    curves = _load(steps_directory, f"steps-{group}-curves-total_env_steps.json")
    return next(run for run in curves["runs"] if _method(run["run"], group) == "dr")["metrics"]


# The plateau rule (plots/README.md, "When a budget is enough"): DR's probe success, the mean over seeds of the
# smoothed curve against total_env_steps, has flattened when the last quarter of the step budget adds less
# than this. It was 0.03 until the check it asked for: Minigrid 60 walls passed it at +0.025, and doubling its
# budgets still added +0.041 to DR's probe and +0.07 to its mean success on the matched set. On a curve that
# rises by b per doubling of the steps, the last quarter adds log2(4/3) b = 0.42 b: 0.01 keeps the next
# doubling's gain near 0.02.
PLATEAU_RISE = 0.01


def _marks(success: dict) -> list[int]:
    """Indices of the first probe, the first ones at or past ½ and ¾ of the curve's last x, and the last."""
    return [0] + [next(i for i, x in enumerate(success["x"]) if x >= success["x"][-1] * fraction)
                  for fraction in (0.5, 0.75)] + [len(success["x"]) - 1]


def plateau(success: dict) -> tuple[float, bool]:
    """DR's rise in probe success over the last quarter of the steps, and whether it is under PLATEAU_RISE."""
    marks = _marks(success)
    rise = success["mean"][marks[-1]] - success["mean"][marks[-2]]
    return rise, rise < PLATEAU_RISE


def distribution(directory: Path) -> str:
    """The level distribution: the unsolvable share of its plain draws, and DR's probe learnability (first and
    last probe) and success (first, at ½ and ¾ of the steps, and last probe), mean over seeds of the smoothed
    curves, with the plateau rule's verdict on the last quarter."""
    group, _ = _parts(directory)
    drawn = _load(directory, "distribution.json")
    dr = _dr_curves(directory, group)
    learnability, success = dr["probe_learnability_mean"], dr["probe_success_mean"]
    rise, flat = plateau(success)
    cells = [f"{drawn['unsolvable_fraction']:.3f} of {drawn['unsolvable_draws']:,}",
             f"{learnability['mean'][0]:.3f} → {learnability['mean'][-1]:.3f}",
             " → ".join(f"{success['mean'][i]:.3f}" for i in _marks(success)),
             f"{rise:+.3f}: {'flat' if flat else 'rising'}"]
    return _table(["unsolvable draws", "DR probe learnability (first → last)",
                   "DR probe success (first → at ½ and ¾ of the steps → last)",
                   f"last quarter (flat below +{PLATEAU_RISE:.2f})"], [cells])


def _verdict(stats: dict, null: float = 0.0) -> str:
    """What a 95 % interval of SFL − B (or P(SFL > B), null 0.5) resolves."""
    if stats.get("ci") is None:
        return "no interval"
    low, high = stats["ci"]
    return "SFL higher, resolved" if low > null else "SFL lower, resolved" if high < null else "not resolved"


def claims(directory: Path) -> str:
    """The paper's claims against this table's data, each with what its 95 % interval resolves: SFL − B at
    CVaR@10 % and at the mean success (paired bootstrap), P(SFL > B) per level, the probe's buffer
    learnability (3 seeds: resolved when every SFL seed is on one side of every seed of B), and, in the
    step table, the UED scores' correlation with success on the PLR checkpoint's levels."""
    group, table = _parts(directory)
    _load(directory, f"{table}-{group}-cvar.json")  # the whole budget's comparison: FileNotFoundError if missing
    rows = []
    for row in by_budget(directory.parent, group, table, against=None):
        if row["fraction"] == 1:
            for name, key in (("CVaR@10 % higher", "cvar10"), ("mean success higher", "mean")):
                rows.append([name, row["method"], _interval(row[key], signed=True), _verdict(row[key])])
    dominated = _load(directory, f"{table}-{group}-dominate.json")
    for comparison in dominated["comparisons"]:
        stats = comparison["probability_of_improvement"]
        rows.append(["per level: P(SFL > B) above 0.5", _method(comparison["run"], group),
                     _interval(stats, digits=2), _verdict(stats, 0.5)])
    probes = {_method(run["run"], group): run["learnability_mean"]["per_seed"]
              for run in _load(directory, f"{table}-{group}-buffers.json")["runs"]}
    for method, seeds in probes.items():
        if method == "sfl":
            continue
        ours = probes["sfl"]
        verdict = ("SFL higher, every seed" if min(ours) > max(seeds) else
                   "SFL lower, every seed" if max(ours) < min(seeds) else "seeds overlap")
        rows.append(["buffer learnability higher (probe)", method,
                     f"{sum(ours) / len(ours):.3f} vs {sum(seeds) / len(seeds):.3f}", verdict])
    if table == "steps" and (directory / "data" / f"{group}-score-analysis-plr.json").exists():
        scores = _load(directory, f"{group}-score-analysis-plr.json")["scores"]
        for score in ("maxmc", "pvl"):
            stats = scores[score]["vs_success"]
            verdict = ("tracks success, resolved" if stats["r"] is not None and stats["r"] > 0 and stats["p"] < 0.05
                       else "not resolved")
            rows.append([f"{score} tracks success (PLR's levels)", "—",
                         f"r = {_number(stats['r'], '.2f')}, p = {_number(stats['p'], '.2g')}", verdict])
    return _table(["claim (SFL against B)", "B", "value [95 %]", "verdict"], rows)


def difficulty(directory: Path) -> str:
    """The difficulty axis of one env (`laptop-ENV/difficulty`): a row per level distribution it trained on
    (each group `laptop-ENV-DISTRIBUTION-*`), its step and time budgets (DR's), its unsolvable share, DR's last
    probe learnability, and SFL − DR at CVaR@10 % and at the mean success at the whole step and time budgets,
    with 95 % intervals."""
    env = directory.name.removeprefix("laptop-")
    rows = []
    for steps in sorted(directory.parent.glob(f"laptop-{env}-*-steps")):
        group, _ = _parts(steps)
        if not all((steps / "data" / name).exists() for name in (
                "distribution.json", f"steps-{group}-curves-total_env_steps.json")):
            continue  # a group not trained yet (its levels drawn, perhaps)
        drawn = _load(steps, "distribution.json")
        budget = []
        for table, key in (("steps", "step_budget"), ("time", "time_budget")):
            figures, copy = directory.parent / f"laptop-{group}-{table}", f"train-{table}-{group}-dr.json"
            value = _load(figures, copy).get(key) if (figures / "data" / copy).exists() else None
            budget.append("—" if value is None else f"{value / 1e6:.3g} M" if table == "steps" else str(value))
        cells = [group.removeprefix(f"{env}-"), ", ".join(budget), f"{drawn['unsolvable_fraction']:.3f}",
                 f"{_dr_curves(steps, group)['probe_learnability_mean']['mean'][-1]:.3f}"]
        for key in ("cvar10", "mean"):
            for table in ("steps", "time"):
                whole = [row for row in by_budget(directory.parent, group, table)
                         if row["fraction"] == 1 and row["method"] == "dr"]
                cells.append(_interval(whole[0][key], signed=True) if whole else "—")
        rows.append(cells)
    if not rows:
        raise FileNotFoundError(f"no laptop-{env}-*-steps/data/distribution.json under {directory.parent}")
    return _table(["distribution", "budgets (steps, time)", "unsolvable draws", "DR probe learnability (last)", "SFL − DR CVaR@10%, steps",
                   "time", "SFL − DR mean, steps", "time"], rows)


def budget_figure(plots: Path, group: str) -> Path:
    """PLOTS/laptop-GROUP-budgets.png: SFL − DR and SFL − PLR at CVaR@10 % and at the mean, by budget fraction,
    with 95 % intervals, for the step table and the time table side by side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(2, 2, figsize=(9, 6), sharex=True, squeeze=False)
    for column, table in enumerate(("steps", "time")):
        rows = by_budget(plots, group, table)
        for row_index, (key, title) in enumerate((("cvar10", "CVaR@10 %"), ("mean", "mean success"))):
            ax = axes[row_index][column]
            for offset, method in zip((-0.01, 0.01), AGAINST):
                points = [row for row in rows if row["method"] == method]
                if not points:
                    continue
                x = [row["fraction"] + offset for row in points]
                y = [row[key]["value"] for row in points]
                low, high = zip(*(row[key]["ci"] or [value, value] for value, row in zip(y, points)))
                # never below 0: a paired difference can lie a rounding error outside its interval
                errors = [[max(0.0, v - bound) for v, bound in zip(y, low)],
                          [max(0.0, bound - v) for v, bound in zip(y, high)]]
                ax.errorbar(x, y, yerr=errors, marker="o", capsize=3, label=f"SFL − {method.upper()}")
            ax.axhline(0, color="grey", linewidth=0.8)
            ax.set_title(f"{title}, {'step' if table == 'steps' else 'time'} budget")
            ax.set_xticks([float(f) for f in FRACTIONS], [f"{f}×" for f in FRACTIONS])
            if row_index == 1:
                ax.set_xlabel("fraction of the budget")
            if column == 0:
                ax.set_ylabel("difference (95 % interval)")
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=8)
            else:
                ax.text(0.5, 0.5, "no data yet", transform=ax.transAxes, ha="center", color="grey")
    figure.suptitle(f"{group}: SFL against DR and PLR as the budget grows")
    figure.tight_layout()
    path = plots / f"laptop-{group}-budgets.png"
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path


def policy_spread(directory: Path) -> str:
    """JaxNav DR's final policy, per seed: its log-std per action dimension, and its mean success acting on
    sampled actions (the protocol) and on the Gaussian's mean (policy_spread.py)."""
    group, _ = _parts(directory)
    data = _load(directory, f"{group}-policy-spread.json")
    rows = [[seed, ", ".join(f"{value:.2f}" for value in row["log_std"]), f"{row['success_sampled']:.3f}",
             f"{row['success_mean_action']:.3f}"] for seed, row in data["seeds"].items()]
    return _table(["seed", "log-std (v, ω)", "success, sampled actions", "success, mean action"], rows)


def hardest(directory: Path) -> str:
    """Success by quantile bin of the levels' shortest path, per run, at the whole budget, with the share of each
    bin's levels that no seed of any run solved in any episode (hardest_levels.py)."""
    group, table = _parts(directory)
    data = _load(directory, f"{table}-{group}-hardest.json")
    last = len(data["bins"]) - 1
    rows = [[f"[{bin_['low']:g}, {bin_['high']:g}{']' if b == last else ')'}", bin_["levels"],
             f"{bin_['unsolved_fraction']:.3f}", *(f"{run['success'][b]:.3f}" for run in data["runs"])]
            for b, bin_ in enumerate(data["bins"])]
    return _table([data["feature"].replace("_", " "), "levels", "solved by no run",
                   *(_method(run["run"], group) for run in data["runs"])], rows)


KINDS = {"ledger": ledger, "cvar": cvar, "cvar-difference": cvar_difference, "easy-cvar": easy_cvar,
         "easy-cvar-difference": easy_cvar_difference, "dominate": dominate, "test-set": test_set,
         "buffers": buffers, "score-analysis": score_analysis, "budgets": budgets, "distribution": distribution,
         "claims": claims, "difficulty": difficulty, "policy-spread": policy_spread,
         "hardest": hardest}


def make(name: str, plots: Path = PLOTS) -> str:
    """The table `DIR/KIND`."""
    directory, kind = name.rsplit("/", 1)
    return KINDS[kind](plots / directory)


def differing(readme: Path, plots: Path = PLOTS) -> list[str]:
    """The names of the README's tables that are not what the data files give."""
    return [match["name"] for match in MARKER.finditer(readme.read_text()) if match["body"] != make(match["name"], plots)]


def write(readme: Path, plots: Path = PLOTS) -> None:
    text = MARKER.sub(lambda match: f"<!-- table: {match['name']} -->\n{make(match['name'], plots)}<!-- end table -->\n",
                      readme.read_text())
    readme.write_text(text)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--readme", type=Path, default=PLOTS / "README.md")
    parser.add_argument("--plots", type=Path, default=PLOTS, help="the figure directories' parent (default plots/)")
    parser.add_argument("--budget-figure", metavar="GROUP", help="draw PLOTS/laptop-GROUP-budgets.png and exit")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--write", action="store_true", help="rewrite the README's tables from the data")
    group.add_argument("--check", action="store_true", help="exit 1 if a README table differs from the data")
    args = parser.parse_args(argv)
    if args.budget_figure:
        print(budget_figure(args.plots, args.budget_figure), file=sys.stderr)
        return 0
    if args.write:
        write(args.readme)
    elif args.check:
        wrong = differing(args.readme)
        for name in wrong:
            print(f"{args.readme}: table {name} differs from its data; run {Path(__file__).name} --write", file=sys.stderr)
        return 1 if wrong else 0
    else:
        for directory in sorted(PLOTS.glob("laptop-*-*")):
            for kind in KINDS:
                try:
                    print(f"<!-- table: {directory.name}/{kind} -->\n{make(f'{directory.name}/{kind}')}<!-- end table -->\n")
                except FileNotFoundError:
                    pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
