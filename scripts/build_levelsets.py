"""Build every level set shipped in levelsets/ (run from the repository root):

    python scripts/build_levelsets.py [--sources levelsets/sources] [--out levelsets]

Hand-designed sets, from the sources in levelsets/sources/ (see its README.md):
- minigrid_holdout.parquet: the eight named mazes of minigrid_holdout.txt (column `name`);
- jaxnav_test_maps.parquet: every case of jaxnav_test_maps.json, with columns `name` and `collections`
  (list<string>; `single` and `multi` are the paper's test sets). Maps of several sizes with 1 to 10
  agents share one `jaxnav-multi` set whose params grow the grid and agent slots to the largest case;
  each row keeps its real size and agent count, and unused slots are inactive.
Solvable evaluation sets, 10,000 levels, seed 0, each equal to
`sfl sample-levels --env ENV -n 10000 --seed 0 --solvable-only [--set KEY=VALUE]`:
- minigrid-10k.parquet (60 walls), minigrid-25walls-10k.parquet (--set n_walls=25), jaxnav-10k.parquet
  (fill 0.6), jaxnav-fill0.3-10k.parquet (--set fill=0.3), jaxnav-multi-10k.parquet.
XLand evaluation set, 10,000 rulesets of the high-3m recipe, seed 0, equal to
`sfl sample-levels --env xland -n 10000 --seed 0` (every ruleset counts as solvable):
- xland-10k.parquet.
"""

import argparse
from pathlib import Path

import jax
import numpy as np

from sfl_cli import envs, generate, levelsets
from sfl_cli.envs import jaxnav
from sfl_cli.envs.minigrid import parse_named_levels

EVAL_SETS = {"minigrid-10k.parquet": ("minigrid", {}), "minigrid-25walls-10k.parquet": ("minigrid", {"n_walls": 25}),
             "jaxnav-10k.parquet": ("jaxnav", {}), "jaxnav-fill0.3-10k.parquet": ("jaxnav", {"fill": 0.3}),
             "jaxnav-multi-10k.parquet": ("jaxnav-multi", {})}
EVAL_N, EVAL_SEED = 10_000, 0
XLAND_SET = "xland-10k.parquet"


def build_minigrid_holdout(source: Path, output: Path) -> None:
    names, levels = parse_named_levels(source.read_text())
    batch = jax.tree.map(lambda *xs: np.stack(xs), *levels)
    levelsets.write(output, "minigrid", batch, extra_columns={"name": names},
                    generator={"kind": "hand-designed", "source": source.name})


def build_jaxnav_test_maps(source: Path, output: Path) -> None:
    maps = jaxnav.read_test_maps(source)
    params = jaxnav.test_map_params(maps, envs.make("jaxnav-multi").default_params)
    extra = {"name": [m.name for m in maps], "collections": [m.collections for m in maps]}
    levelsets.write(output, "jaxnav-multi", jaxnav.test_map_levels(maps, params), params=params,
                    extra_columns=extra, generator={"kind": "hand-designed", "source": source.name})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sources", type=Path, default=Path("levelsets/sources"),
                        help="folder holding minigrid_holdout.txt and jaxnav_test_maps.json")
    parser.add_argument("--out", type=Path, default=Path("levelsets"), help="folder the level sets are written to")
    args = parser.parse_args()
    args.out.mkdir(exist_ok=True)
    build_minigrid_holdout(args.sources / "minigrid_holdout.txt", args.out / "minigrid_holdout.parquet")
    build_jaxnav_test_maps(args.sources / "jaxnav_test_maps.json", args.out / "jaxnav_test_maps.parquet")
    for name, (env_name, overrides) in EVAL_SETS.items():
        generate.write_level_set(args.out / name, env_name, EVAL_N, EVAL_SEED, solvable_only=True, overrides=overrides,
                                 force=True, unsolvable_draws=generate.UNSOLVABLE_DRAWS)
    generate.write_level_set(args.out / XLAND_SET, "xland", EVAL_N, EVAL_SEED, force=True)
    for path in sorted(args.out.glob("*.parquet")):
        print(path, len(levelsets.read(path)))


if __name__ == "__main__":
    main()
