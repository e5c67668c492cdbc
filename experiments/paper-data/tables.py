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
import json
import re
import sys
from pathlib import Path

DATA = Path(__file__).resolve().parents[2] / "plots" / "paper-data"
README = DATA / "README.md"
MARKER = re.compile(r"<!-- table: (?P<name>[\w./-]+) -->\n(?P<body>.*?)<!-- end table -->\n", re.S)
ENVS = ("jaxnav-single", "jaxnav-multi", "minigrid", "xland")
REFERENCE = "sfl"


def load(name: str, root: Path = DATA) -> dict:
    path = root / "data" / f"{name}.json"
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing: run experiments/paper-data/run.sh (see plots/paper-data/README.md)")
    return json.loads(path.read_text())


def _row(cells) -> str:
    return "| " + " | ".join(str(cell) for cell in cells) + " |"


def _table(header, rows) -> str:
    return "\n".join([_row(header), _row(["---"] * len(header)), *(_row(row) for row in rows)]) + "\n"


def _interval(stats: dict, signed: bool = False) -> str:
    value = stats["value"] if "value" in stats else stats["mean"]
    sign = "+" if signed else ""
    text = f"{value:{sign}.3f}"
    if stats.get("ci") is not None:
        low, high = stats["ci"]
        text += f" [{low:{sign}.3f}, {high:{sign}.3f}]"
    return text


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


def above_baselines(report: dict, baselines=None) -> str:
    """At which α < 100 every B − SFL interval is below 0 (SFL resolved above B), and where it is not."""
    entries = [entry for entry in report["differences"] if baselines is None or entry["run"] in baselines]
    alphas = [alpha for alpha in report["runs"][0]["cvar"] if float(alpha) < 100]
    resolved, open_, below = [], [], []
    for alpha in alphas:
        signs = {entry["run"]: _excludes_zero(entry["cvar"][alpha]) for entry in entries}
        if all(sign < 0 for sign in signs.values()):
            resolved.append(alpha)
        else:
            open_.append(f"{alpha} ({_listed(run for run, sign in signs.items() if sign >= 0)})")
        below += [f"{run} at α={alpha}" for run, sign in signs.items() if sign > 0]
    text = f"SFL above all {len(entries)} at α = {_listed(resolved)}" if resolved else "SFL above all at no α"
    if open_:
        text += f"; not resolved at α = {'; '.join(open_)}"
    if below:
        text += f"; SFL resolved *below* {_listed(below)}"
    return text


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
     "peak is at p=0.99", "none in the text", lambda: above_baselines(load("jaxnav-single-ablation-cvar"),
                                                                     {"sfl-peak-0.99"})),
    ("App. (definitions)", "xland", "Linear(1) ... is the closest to SFL's performance on XLand", "none in the text",
     lambda: above_baselines(load("xland-ablation-cvar"))),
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
