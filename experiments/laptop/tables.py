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
    """laptop-jaxnav-steps -> ("jaxnav", "steps")."""
    _, env, table = directory.name.split("-")
    return env, table


def _method(run: str, env: str) -> str:
    return Path(run).name.removeprefix(f"{env}-")


def _row(cells) -> str:
    return "| " + " | ".join(str(cell) for cell in cells) + " |"


def _table(header, rows) -> str:
    return "\n".join([_row(header), _row(["---"] * len(header)), *(_row(row) for row in rows)]) + "\n"


def _interval(stats: dict, digits: int = 3, signed: bool = False) -> str:
    """A statistic with its bootstrap interval: `0.340 [0.200, 0.450]`."""
    value = stats["value"] if "value" in stats else stats["mean"]
    sign = "+" if signed else ""
    text = f"{value:{sign}.{digits}f}"
    if stats.get("ci") is not None:
        low, high = stats["ci"]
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


KINDS = {"ledger": ledger, "cvar": cvar, "cvar-difference": cvar_difference, "easy-cvar": easy_cvar,
         "easy-cvar-difference": easy_cvar_difference, "dominate": dominate, "test-set": test_set,
         "buffers": buffers, "score-analysis": score_analysis}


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
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--write", action="store_true", help="rewrite the README's tables from the data")
    group.add_argument("--check", action="store_true", help="exit 1 if a README table differs from the data")
    args = parser.parse_args(argv)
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
