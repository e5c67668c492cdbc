"""Which levels bound success? Every run of one `sfl cvar --out` comparison, its pass-A success (mean over seeds,
then over levels) in each quantile bin of a level feature of the set it evaluated (shortest_path by default),
and the share of each bin's levels that no seed of any run solved in any episode. JSON on stdout
(plots/README.md).

    python experiments/laptop/hardest_levels.py RESULTS [--levels LEVELSET] [--feature shortest_path] [--bins 4]

RESULTS is the directory `sfl cvar --out` wrote (per_level.parquet, cvar.json); the level set defaults to the
one cvar.json names.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from sfl_cli.evaluate.imported import read_long_table


def bin_edges(values: np.ndarray, bins: int) -> np.ndarray:
    """Quantile edges of `values` (bins + 1 of them, ties merged: fewer bins when a feature has few values)."""
    return np.unique(np.quantile(values, np.linspace(0.0, 1.0, bins + 1)))


def hardest(results: Path, levels: Path | None = None, feature: str = "shortest_path", bins: int = 4) -> dict:
    report = json.loads((results / "cvar.json").read_text())
    levels = levels or Path(report["levels"])
    table = pq.read_table(levels, columns=["level_id", feature]).to_pydict()
    value_of = {level: value for level, value in zip(table["level_id"], table[feature]) if value is not None}
    env = next((run["env"] for run in report.get("runs", []) if "env" in run), "unknown")  # a label only, here
    groups = read_long_table(results / "per_level.parquet", env=env).groups  # the one reader of per-level tables
    # pass A: every level, the episodes that rank them (pass B measures only the worst again)
    keep = np.array([level in value_of for level in groups[0].level_ids.tolist()], bool)
    ids = groups[0].level_ids[keep].tolist()
    runs = [group.run for group in groups]
    method = {group.run: group.method for group in groups}
    per_seed = {group.run: np.stack([passes["A"][keep] for passes in group.success.values()]) for group in groups}
    by_run = {run: success.mean(axis=0) for run, success in per_seed.items()}
    solved_by_any = np.any(np.concatenate(list(per_seed.values())) > 0, axis=0)
    values = np.array([value_of[level] for level in ids], dtype=float)
    edges = bin_edges(values, bins)
    where = np.clip(np.searchsorted(edges, values, side="right") - 1, 0, len(edges) - 2)
    result = {"results": str(results), "levels": levels.name, "feature": feature, "num_levels": len(ids),
              "bins": [], "runs": [{"run": run, "method": method[run], "success": []} for run in runs],
              "unsolved": {"levels": int((~solved_by_any).sum()),
                           "fraction": round(float((~solved_by_any).mean()), 4) if ids else None,
                           f"{feature}_mean": round(float(values[~solved_by_any].mean()), 4) if (~solved_by_any).any() else None,
                           f"{feature}_mean_all": round(float(values.mean()), 4) if ids else None}}
    for b in range(len(edges) - 1):
        inside = where == b
        result["bins"].append({"low": round(float(edges[b]), 4), "high": round(float(edges[b + 1]), 4),
                               "levels": int(inside.sum()),
                               "unsolved_fraction": round(float((~solved_by_any[inside]).mean()), 4)})
        for entry in result["runs"]:
            entry["success"].append(round(float(by_run[entry["run"]][inside].mean()), 4))
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", type=Path, help="a directory `sfl cvar --out` wrote")
    parser.add_argument("--levels", type=Path, help="the level set evaluated (default: the one cvar.json names)")
    parser.add_argument("--feature", default="shortest_path", help="a numeric column of the level set")
    parser.add_argument("--bins", type=int, default=4, help="quantile bins of the feature")
    args = parser.parse_args(argv)
    for path, what in ((args.results / "per_level.parquet", "per-level results"), (args.levels, "level set")):
        if path is not None and not path.exists():
            print(f"hardest_levels.py: no {what} at {path}: run `sfl cvar ... --out {args.results}` first",
                  file=sys.stderr)
            return 2
    print(json.dumps(hardest(args.results, args.levels, args.feature, args.bins), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
