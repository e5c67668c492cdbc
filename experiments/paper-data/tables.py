"""The tables of plots/paper-data/README.md, made from the `--json` files that run.sh leaves in
plots/paper-data/data/; tests/test_paper_data_readme.py checks that the README's tables are these.

    python experiments/paper-data/tables.py            # print every table
    python experiments/paper-data/tables.py --write    # rewrite the tables between the markers in the README
    python experiments/paper-data/tables.py --check    # exit 1 naming each table that differs

A table sits between `<!-- table: ENV/KIND -->` (KIND one of `KINDS`) or `<!-- table: claims -->` and
`<!-- end table -->`.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import re
import sys
from pathlib import Path

DATA = Path(__file__).resolve().parents[2] / "plots" / "paper-data"
README = DATA / "README.md"
MARKER = re.compile(r"<!-- table: (?P<name>[\w./-]+) -->\n(?P<body>.*?)<!-- end table -->\n", re.S)
ENVS = ("jaxnav-single", "jaxnav-multi", "minigrid", "xland")
REFERENCE = "sfl"


def _laptop_tables():
    """experiments/laptop/tables.py, whose Markdown helpers these tables share."""
    spec = importlib.util.spec_from_file_location("laptop_tables", Path(__file__).resolve().parents[1] / "laptop" / "tables.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_shared = _laptop_tables()
_table, _interval = _shared._table, _shared._interval


def load(name: str, root: Path = DATA) -> dict:
    path = root / "data" / f"{name}.json"
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing: run experiments/paper-data/run.sh (see plots/paper-data/README.md)")
    return json.loads(path.read_text())


def _excludes_zero(stats: dict) -> int:
    """+1 if the interval is above 0, -1 if below, 0 if it holds 0 (or there is none)."""
    if stats.get("ci") is None:
        return 0
    low, high = stats["ci"]
    return 1 if low > 0 else -1 if high < 0 else 0


def cvar(report: dict) -> str:
    """Per method: seeds, and CVaR at each α with its 95 % stratified interval."""
    alphas = list(report["runs"][0]["cvar"])
    rows = [[run["run"], len(run["seeds"]), *(_interval(run["cvar"][alpha]) for alpha in alphas)] for run in report["runs"]]
    return _table(["method", "seeds", *(f"α={alpha}" for alpha in alphas)], rows)


def difference(report: dict) -> str:
    """Per method: its CVaR minus SFL's at each α, paired on the same resampled levels; `*` where the
    interval excludes 0."""
    alphas = list(report["runs"][0]["cvar"])
    rows = []
    for entry in report["differences"]:
        cells = [_interval(entry["cvar"][alpha], signed=True) + (" *" if _excludes_zero(entry["cvar"][alpha]) else "")
                 for alpha in alphas]
        rows.append([f"{entry['run']} − {entry['reference']}", *cells])
    return _table(["", *(f"α={alpha}" for alpha in alphas)], rows)


def dominate(report: dict) -> str:
    """SFL against each method, per level (success averaged over seeds), and P(SFL > B)."""
    reference = report["reference"]
    rows = [[comparison["run"], f"{comparison['better']:.1%}", f"{comparison['equal']:.1%}", f"{comparison['worse']:.1%}",
             _interval(comparison["probability_of_improvement"])] for comparison in report["comparisons"]]
    return _table(["B", f"{reference} better", "equal", "worse", f"P({reference} > B) [95 % CI]"], rows)


KINDS = {"cvar": ("cvar", cvar), "difference": ("cvar", difference), "dominate": ("dominate", dominate),
         "ablation": ("ablation-cvar", cvar), "ablation-difference": ("ablation-cvar", difference)}


# ---------------------------------------------------------------------------------------------------------
# the claims of the paper's text, each against what its published seeds resolve


def _listed(values) -> str:
    return ", ".join(str(value) for value in values)


def _grouped(pairs, total: int) -> str:
    """[(key, names)] -> "α = 1, 2 (all 7); α = 5 (dr)": keys that share their names written together."""
    groups = {}
    for key, names in pairs:
        groups.setdefault(tuple(names), []).append(key)
    shown = lambda names: f"all {total}" if len(names) == total and total > 1 else _listed(names)
    return "; ".join(f"α = {_listed(keys)} ({shown(names)})" for names, keys in groups.items())


def above_baselines(report: dict, baselines=None) -> str:
    """At which α < 100 every B − reference interval is below 0 (the reference resolved above B), where it
    is not, and where the reference is resolved below some B."""
    reference = report["reference"]
    entries = [entry for entry in report["differences"] if baselines is None or entry["run"] in baselines]
    alphas = [alpha for alpha in report["runs"][0]["cvar"] if float(alpha) < 100]
    signs = {alpha: {entry["run"]: _excludes_zero(entry["cvar"][alpha]) for entry in entries} for alpha in alphas}
    resolved = [alpha for alpha in alphas if all(sign < 0 for sign in signs[alpha].values())]
    text = (f"{reference} above all {len(entries)} at α = {_listed(resolved)}" if resolved
            else f"{reference} above all {len(entries)} at no α")
    open_ = [(alpha, [run for run, sign in signs[alpha].items() if sign >= 0]) for alpha in alphas if alpha not in resolved]
    if open_:
        text += f"; not resolved at {_grouped(open_, len(entries))}"
    below = [(alpha, [run for run, sign in signs[alpha].items() if sign > 0]) for alpha in alphas]
    below = [(alpha, runs) for alpha, runs in below if runs]
    if below:
        text += f"; {reference} resolved *below* at {_grouped(below, len(entries))}"
    return text


def _per_alpha(pairs) -> str:
    """[(α, name)] -> "sfl-linear-1 at every α < 100", or "a at α = 1, 2; b at α = 5"."""
    names = {}
    for alpha, name in pairs:
        names.setdefault(name, []).append(alpha)
    if len(names) == 1:
        return f"{next(iter(names))} at every α < 100"
    return "; ".join(f"{name} at α = {_listed(alphas)}" for name, alphas in names.items())


def similar_at_100(report: dict) -> str:
    values = [entry["cvar"]["100"] for entry in report["differences"]]
    excluding = [entry["run"] for entry in report["differences"] if _excludes_zero(entry["cvar"]["100"])]
    low, high = min(value["value"] for value in values), max(value["value"] for value in values)
    return (f"B − SFL at α=100 from {low:+.3f} to {high:+.3f}; the interval excludes 0 for "
            f"{len(excluding)} of {len(values)} ({_listed(excluding) or 'none'})")


def matches(report: dict, method: str) -> str:
    entry = next(entry for entry in report["differences"] if entry["run"] == method)
    alphas = list(entry["cvar"])
    same = [alpha for alpha in alphas if _excludes_zero(entry["cvar"][alpha]) == 0]
    other = [f"{alpha} ({entry['cvar'][alpha]['value']:+.3f})" for alpha in alphas if _excludes_zero(entry["cvar"][alpha])]
    return (f"{method} − SFL holds 0 at α = {_listed(same) or 'none'}" + (f"; differs at α = {_listed(other)}" if other
                                                                          else "") +
            "; the hand-designed test set is not among the published results")


def dominates(report: dict, baselines=None) -> str:
    comparisons = [c for c in report["comparisons"] if baselines is None or c["run"] in baselines]
    above = [c["run"] for c in comparisons if c["probability_of_improvement"]["ci"][0] > 0.5]
    rest = [f"{c['run']} {_interval(c['probability_of_improvement'])}" for c in comparisons if c["run"] not in above]
    text = f"P(SFL > B) above 1/2 (95 % CI) for {_listed(above) or 'none'}"
    return text + (f"; not for {_listed(rest)}" if rest else "")


def identical(report: dict) -> list[str]:
    """Pairs of runs whose per-seed CVaR is the same at every α (the same results under two names)."""
    runs = report["runs"]
    same = lambda one, two: all(one["cvar"][alpha]["per_seed"] == two["cvar"][alpha]["per_seed"] for alpha in one["cvar"])
    return [f"{one['run']} = {two['run']}" for index, one in enumerate(runs) for two in runs[index + 1:] if same(one, two)]


def best(report: dict, among=None) -> str:
    """Which run has the highest CVaR at each α < 100 (among `among`), and whether the reference is resolved
    above each other run (the report's differences are against it)."""
    runs = [run for run in report["runs"] if among is None or run["run"] in among]
    alphas = [alpha for alpha in runs[0]["cvar"] if float(alpha) < 100]
    tops = [(alpha, max(runs, key=lambda run: run["cvar"][alpha]["mean"])["run"]) for alpha in alphas]
    text = f"highest CVaR: {_per_alpha(tops)}. " + above_baselines(report, among)
    twins = identical(report)
    return text + (f"; identical results: {_listed(twins)}" if twins else "")


def closest(report: dict) -> str:
    """Which run's CVaR is nearest the reference's at each α < 100."""
    alphas = [alpha for alpha in report["runs"][0]["cvar"] if float(alpha) < 100]
    near = [(alpha, min(report["differences"], key=lambda entry: abs(entry["cvar"][alpha]["value"]))["run"])
            for alpha in alphas]
    return f"nearest {report['reference']}: {_per_alpha(near)}. " + above_baselines(report)


def seeds(report: dict, method: str = REFERENCE) -> str:
    counts = {run["run"]: len(run["seeds"]) for run in report["runs"]}
    return f"{_listed(f'{run} {count}' for run, count in counts.items())} seeds with both passes"


CLAIMS = [
    # (figure, env, the paper's words, the paper's numbers, how the data answers)
    ("Fig. 3a", "jaxnav-single", "optimising for learnability ... results in superior robustness over a wide range of "
     "α values", "none in the text", lambda: above_baselines(load("jaxnav-single-cvar"),
                                                             {"dr", "plr-maxmc", "plr-pvl", "plr-l1vl", "accel-maxmc",
                                                              "robust-plr-maxmc", "robust-accel-maxmc"})),
    ("Fig. 3a", "jaxnav-single", "despite all methods performing similarly with α=100%", "none in the text",
     lambda: similar_at_100(load("jaxnav-single-cvar"))),
    ("Fig. 3", "jaxnav-single", "Only Perfect (Oracle) Regret matches SFL across both metrics", "none in the text",
     lambda: matches(load("jaxnav-single-cvar"), "perfect-regret")),
    ("Fig. 4", "jaxnav-single", "The density below the diagonal indicates that SFL is more robust than DR, ACCEL and "
     "PLR", "none in the text", lambda: dominates(load("jaxnav-single-dominate"), {"dr", "accel-maxmc", "plr-maxmc"})),
    ("Fig. 5", "jaxnav-multi", "SFL outperforms all UED baselines in each of these", "\"over 5 seeds\" (caption)",
     lambda: above_baselines(load("jaxnav-multi-cvar")) + "; " + seeds(load("jaxnav-multi-cvar"))),
    ("Fig. 6", "jaxnav-multi", "The bright areas toward the right of the plots indicate that SFL outperforms the "
     "baselines", "none in the text", lambda: dominates(load("jaxnav-multi-dominate"))),
    ("Fig. 7a", "minigrid", "SFL significantly outperforms all other methods on the adversarial evaluation",
     "none in the text", lambda: above_baselines(load("minigrid-cvar"))),
    ("Fig. 7a", "minigrid", "SFL is more robust than the baselines on worst-case levels", "none in the text",
     lambda: dominates(load("minigrid-dominate"))),
    ("Fig. 8a", "xland", "SFL outperforming both PLR and DR", "\"over five seeds\" (caption); 10 episodes per ruleset",
     lambda: above_baselines(load("xland-cvar")) + "; " + seeds(load("xland-cvar"))),
    ("App. (learnability peak)", "jaxnav-single", "a peak of 0.6 performs the best ... performance is poor when the "
     "peak is at p=0.99", "none in the text",
     lambda: best(load("jaxnav-single-ablation-cvar"), {f"sfl-peak-{peak}" for peak in
                                                       ("0.2", "0.4", "0.5", "0.7", "0.8", "0.9", "0.99", "0.6")})),
    ("App. (definitions)", "xland", "Linear(1) ... is the closest to SFL's performance on XLand", "none in the text",
     lambda: closest(load("xland-ablation-cvar"))),
]


def claims() -> str:
    return _table(["figure", "env", "the paper's claim", "the paper's numbers", "what the published seeds resolve"],
                  [[figure, env, f"\"{claim}\"", numbers, answer()] for figure, env, claim, numbers, answer in CLAIMS])


def render(name: str) -> str:
    if name == "claims":
        return claims()
    env, kind = name.split("/")
    file_kind, make = KINDS[kind]
    return make(load(f"{env}-{file_kind}"))


def differing(readme: Path = README) -> list[str]:
    """The tables of `readme` that are not what the data gives."""
    return [match["name"] for match in MARKER.finditer(readme.read_text()) if match["body"] != render(match["name"])]


def write(readme: Path = README) -> None:
    text = readme.read_text()
    readme.write_text(MARKER.sub(lambda match: f"<!-- table: {match['name']} -->\n{render(match['name'])}"
                                               f"<!-- end table -->\n", text))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--write", action="store_true")
    parser.add_argument("--check", action="store_true")
    args = parser.parse_args()
    if args.write:
        write()
    elif args.check:
        wrong = differing()
        if wrong:
            print("tables that differ from the data:", ", ".join(wrong))
            sys.exit(1)
    else:
        names = [f"{env}/{kind}" for env in ENVS for kind in KINDS] + ["claims"]
        for name in names:
            try:
                print(f"## {name}\n\n{render(name)}")
            except FileNotFoundError:
                pass


if __name__ == "__main__":
    main()
