"""Per-level results made elsewhere, read into sfl's evaluation (docs/import.md).

`sfl import-results` reads one of two layouts and writes one *imported-results directory* per run
(method) it holds; `sfl cvar`, `sfl dominate` and the report take such a directory wherever they take a
run directory (`inputs.load_runs` tells them apart by `IMPORTED_INFO`), and read its per-level success
through the same `results.LevelResults` interface as a trained run's cache, so the CVaR, the bootstrap
and P(A > B) are the ones of sfl_cli/evaluate/cvar.py and dominate.py. No rollout happens: a statistic
that needs a level the results lack is an error.

- The long table (CSV or Parquet), one row per (run, seed, pass, level): `LONG_COLUMNS`. `sfl
  export-results` writes it from a run's cached results (`export_table`).
- The layout of the SFL paper's repository: `<root>/<name>_seed_<P>/<group>/<training seed>.csv`
  with columns env-id, win-rates, returns; P = 0 and 1 are pass A and pass B (`read_sfl_repository`).

An imported-results directory holds `imported.json` (env, run, method, seeds, level set name, count
and digest, episodes, source) and `results.parquet` (the long table of its one run). Levels are
ordered as they first appear in the table (sfl's export writes the level set's order; the published
CSVs are in env-id order): pass-A ties are broken in that order, as for a level set.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pcsv
import pyarrow.parquet as pq

from sfl_cli import atomic
from sfl_cli.errors import SflError
from sfl_cli.evaluate.results import LevelResults

IMPORTED_INFO = "imported.json"
IMPORTED_TABLE = "results.parquet"
FORMAT = "sfl-imported-results"
VERSION = 1
REQUIRED = ("seed", "pass", "level_id", "success")  # and one of run, method
OPTIONAL = ("run", "method", "return", "env", "level_set", "levels_digest", "episodes")
LONG_COLUMNS = ("run", "method", "seed", "pass", "level_id", "success", "return", "env", "level_set",
                "levels_digest", "episodes")
PASS_NAMES = {"A": "A", "B": "B", "0": "A", "1": "B"}
SUCCESS_TOLERANCE = 1e-6  # float32 rounding above 1 or below 0 (the published CSVs hold 1.0000001)
LABEL_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+-]*$")

# The published groups of the paper's repository and the method each one is (paper §6, its appendices).
DEFAULT_LABELS = {
    # single-agent JaxNav (Figures 3 and 4; the learnability-peak ablation of the appendix)
    "rsim_learnability_single_v4": "sfl", "rsim_dr_single_v4": "dr", "rsim_plr_maxmc_single_v4": "plr-maxmc",
    "rsim_plr_pvl_single_v4": "plr-pvl", "rsim_plr_l1vl_single_v4": "plr-l1vl",
    "rsim_accel_maxmc_fixed_single_v4": "accel-maxmc",
    "rsim_robust_plr_maxmc_fixed_single_v2_good": "robust-plr-maxmc",
    "rsim_robust_accel_maxmc_fixed_single_v2_good": "robust-accel-maxmc",
    "rsim_regret_single_v6": "perfect-regret",
    **{f"learn-peak-{peak}-v2": f"sfl-peak-{peak}" for peak in ("0.2", "0.4", "0.5", "0.6", "0.7", "0.8", "0.9", "0.99")},
    # multi-agent JaxNav (Figures 5 and 6)
    "MA-Learnability": "sfl", "MA-DR": "dr", "MA-PLR-MaxMC": "plr-maxmc", "MA-PLR-PVL": "plr-pvl",
    "MA-ACCEL-MaxMC": "accel-maxmc",
    # Minigrid (Figure 7): v3_fixed is the SFL of the paper's figure, v1 an earlier run
    "minigrid_learnability_single_v3_fixed": "sfl", "minigrid_learnability_single_v1": "sfl-v1",
    "minigrid_dr_single_v1": "dr", "minigrid_plr_maxmc_single_v1": "plr-maxmc", "minigrid_plr_pvl_single_v1": "plr-pvl",
    "minigrid_plr_l1vl_single_v1": "plr-l1vl", "minigrid_accel_maxmc_fixed_single_v1": "accel-maxmc",
    "minigrid_robust_plr_maxmc_single_v1": "robust-plr-maxmc",
    "minigrid_robust_accel_maxmc_fixed_single_v1": "robust-accel-maxmc",
    # XLand-Minigrid (Figure 8; the learnability definitions of the appendix)
    "high-13-sfl-40K": "sfl", "high-13-dr-v1": "dr", "high-13-plr-v1": "plr", "high-13-sfl-uniform-v1": "sfl-uniform",
    "meta-task-high-13-sfl-linear-0.0": "sfl-linear-0", "meta-task-high-13-sfl-linear-1.0": "sfl-linear-1",
}


# ---------------------------------------------------------------------------------------------------------
# what an import holds


@dataclasses.dataclass
class Group:
    """One run's per-level results: per seed, pass A and pass B success and return in `level_ids` order
    (NaN where a pass did not cover a level)."""

    run: str
    method: str
    level_ids: np.ndarray
    success: dict  # seed -> {"A": [N], "B": [N]}
    returns: dict
    source: str = ""


@dataclasses.dataclass
class Imported:
    """What an import read: the runs, their env and their level set (name, count, digest if known)."""

    env: str
    level_set: str
    groups: list
    levels_digest: str | None = None
    episodes: int | None = None
    source: str = ""
    warnings: list = dataclasses.field(default_factory=list)


def _where(path, row: int | None, csv: bool) -> str:
    if row is None:
        return str(path)
    return f"{path} line {row + 2}" if csv else f"{path} row {row + 1}"


def _numbers(column: pa.ChunkedArray, name: str, path, csv: bool, integer: bool) -> np.ndarray:
    """A column as float64 (or int64); SflError naming the first row that is not a number (an integer)."""
    if (pa.types.is_integer(column.type) or pa.types.is_floating(column.type)) and column.null_count == 0:
        out = column.to_numpy().astype(np.float64)
        if not integer:
            return out
        whole = np.isfinite(out) & (out == np.round(out))
        if whole.all():
            return out.astype(np.int64)
        row = int(np.flatnonzero(~whole)[0])
        raise SflError(f"{_where(path, row, csv)}: {name} {out[row]:g} is not an integer")
    values = column.to_pylist()
    out = np.empty(len(values), np.float64)
    for row, value in enumerate(values):
        try:
            number = float(value)
        except (TypeError, ValueError):
            raise SflError(f"{_where(path, row, csv)}: {name} {value!r} is not a number") from None
        if integer and not (math.isfinite(number) and number == int(number)):
            raise SflError(f"{_where(path, row, csv)}: {name} {value!r} is not an integer")
        out[row] = number
    return out.astype(np.int64) if integer else out


def _success(values: np.ndarray, path, csv: bool, offset: int = 0) -> np.ndarray:
    bad = np.flatnonzero(~((values >= -SUCCESS_TOLERANCE) & (values <= 1 + SUCCESS_TOLERANCE)))  # NaN too
    if bad.size:
        raise SflError(f"{_where(path, int(bad[0]) + offset, csv)}: success {values[bad[0]]:g} is outside [0, 1]")
    return np.clip(values, 0.0, 1.0)


def _read_table(path: Path) -> tuple[pa.Table, bool]:
    """The file as an Arrow table of strings or numbers -> (table, whether it is CSV)."""
    if not path.is_file():
        raise SflError(f"{path} does not exist; give a CSV or Parquet file, or the folder of the SFL repository's results")
    csv = path.suffix.lower() != ".parquet"
    try:
        if csv:
            return pcsv.read_csv(path, convert_options=pcsv.ConvertOptions(strings_can_be_null=False)), True
        return pq.read_table(path), False
    except (pa.ArrowException, OSError) as error:
        first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise SflError(f"cannot read {path} as {'CSV' if csv else 'Parquet'}: {first}") from None


def _check_columns(table: pa.Table, path, needed, layout: str) -> None:
    for name in needed:
        if name not in table.column_names:
            raise SflError(f"{path}: no column {name!r} (it has {', '.join(table.column_names) or 'none'}); "
                           f"{layout} (docs/import.md)")


def _constant(table: pa.Table, name: str, path, csv: bool, given=None):
    """The one value of an optional constant column (or `given` where the file has none)."""
    if name not in table.column_names:
        return given
    values = table.column(name).to_pylist()
    distinct = {value for value in values if value not in (None, "")}
    if len(distinct) > 1:
        row = next(index for index, value in enumerate(values) if value != values[0])
        raise SflError(f"{_where(path, row, csv)}: {name} {values[row]!r} differs from {values[0]!r}; one file "
                       f"holds one {name}")
    value = distinct.pop() if distinct else None
    if given is not None and value is not None and str(given) != str(value):
        raise SflError(f"{path} holds {name} {value!r} but {given!r} was given")
    return value if value is not None else given


def read_long_table(path, env: str | None = None, level_set: str | None = None,
                    episodes: int | None = None) -> Imported:
    """The long table (docs/import.md): rows (run or method, seed, pass, level_id, success[, return]); the
    env, level set and episodes from their columns or the arguments. SflError, naming the file and row,
    for a missing column, a non-numeric or out-of-range success, a duplicate level id, or seeds of one run
    on different levels."""
    path = Path(path)
    table, csv = _read_table(path)
    layout = "the long table has columns run or method, seed, pass, level_id, success, return"
    _check_columns(table, path, REQUIRED, layout)
    if "run" not in table.column_names and "method" not in table.column_names:
        raise SflError(f"{path}: no column 'run' or 'method' (it has {', '.join(table.column_names)}); {layout} "
                       f"(docs/import.md)")
    if table.num_rows == 0:
        raise SflError(f"{path} has no rows")
    env = _constant(table, "env", path, csv, env)
    if env is None:
        raise SflError(f"{path} has no env column; give --env")
    level_set = _constant(table, "level_set", path, csv, level_set) or path.stem
    digest = _constant(table, "levels_digest", path, csv)
    stored_episodes = _constant(table, "episodes", path, csv, None if episodes is None else int(episodes))
    episodes = None if stored_episodes is None else int(float(stored_episodes))
    key = "run" if "run" in table.column_names else "method"
    names = [str(value) for value in table.column(key).to_pylist()]
    methods = [str(value) for value in table.column("method").to_pylist()] if "method" in table.column_names else names
    seeds = _numbers(table.column("seed"), "seed", path, csv, integer=True)
    level_ids = _numbers(table.column("level_id"), "level_id", path, csv, integer=True)
    success = _success(_numbers(table.column("success"), "success", path, csv, integer=False), path, csv)
    returns = (_numbers(table.column("return"), "return", path, csv, integer=False)
               if "return" in table.column_names else np.full(len(success), np.nan))
    passes = []
    for row, value in enumerate(table.column("pass").to_pylist()):
        name = PASS_NAMES.get(str(value).strip().upper().removesuffix(".0"))
        if name is None:
            raise SflError(f"{_where(path, row, csv)}: pass {value!r} is not A, B, 0 or 1")
        passes.append(name)
    order = list(dict.fromkeys(level_ids.tolist()))  # levels in the order they first appear
    position = {level_id: index for index, level_id in enumerate(order)}
    rows_of = {}
    for row, (name, seed, pass_name) in enumerate(zip(names, seeds.tolist(), passes)):
        rows_of.setdefault(name, {}).setdefault(seed, {}).setdefault(pass_name, []).append(row)
    imported = Imported(env=str(env), level_set=str(level_set), groups=[], levels_digest=digest, episodes=episodes,
                        source=str(path))
    for name, by_seed in rows_of.items():
        method = methods[next(iter(next(iter(by_seed.values())).values()))[0]]
        group = Group(run=name, method=method, level_ids=np.array(order, np.int64), success={}, returns={},
                      source=str(path))
        for seed, by_pass in sorted(by_seed.items()):
            arrays = {}
            for pass_name, rows in by_pass.items():
                ids = level_ids[rows]
                unique, first, counts = np.unique(ids, return_index=True, return_counts=True)
                if (counts > 1).any():
                    repeated = unique[counts > 1][0]
                    row = np.flatnonzero(ids == repeated)[1]
                    raise SflError(f"{_where(path, rows[row], csv)}: level_id {repeated} appears twice for {key} "
                                   f"{name} seed {seed} pass {pass_name}; give each level once per seed and pass")
                values, rewards = np.full(len(order), np.nan), np.full(len(order), np.nan)
                at = np.array([position[level_id] for level_id in ids.tolist()], np.int64)
                values[at], rewards[at] = success[rows], returns[rows]
                arrays[pass_name] = (values, rewards, len(rows), rows[0])
            _add_seed(group, seed, arrays, imported.warnings, lambda row: _where(path, row, csv),
                      f"{key} {name}")
        _finish_group(group, imported.warnings, str(path))
        imported.groups.append(group)
    _check_levels(imported, str(path))
    return imported


def _add_seed(group: Group, seed: int, arrays: dict, warnings: list, where, what: str) -> None:
    """Keep `seed` if it has both passes (else warn); pass A must cover every level of the group's order."""
    if set(arrays) != {"A", "B"}:
        only = next(iter(arrays))
        warnings.append(f"warning: {what} seed {seed} has pass {only} only; left out (CVaR needs both passes)")
        return
    values, rewards, count, first_row = arrays["A"]
    if np.isnan(values).any():
        missing = group.level_ids[np.isnan(values)]
        raise SflError(f"{where(first_row)}: {what} seed {seed} pass A has {count} levels, not the "
                       f"{len(group.level_ids)} of the table (level_id {missing[0]} is missing); pass A needs "
                       f"every level for every seed")
    group.success[seed] = {"A": values, "B": arrays["B"][0]}
    group.returns[seed] = {"A": rewards, "B": arrays["B"][1]}


def _finish_group(group: Group, warnings: list, where: str) -> None:
    if not group.success:
        raise SflError(f"{where}: {group.run} has no seed with both passes A and B; nothing to import")


def _check_levels(imported: Imported, where: str) -> None:
    labels = [group.run for group in imported.groups]
    for group in imported.groups:
        if not LABEL_PATTERN.match(group.run):
            raise SflError(f"{where}: run name {group.run!r} cannot name a directory; use letters, digits, . _ + -")
    if len(set(labels)) != len(labels):
        repeated = next(label for label in labels if labels.count(label) > 1)
        raise SflError(f"{where}: two groups are both labelled {repeated!r}; give each its own --label")


# ---------------------------------------------------------------------------------------------------------
# the SFL repository's layout

PASS_FOLDER = re.compile(r"^(?P<name>.+)_seed_(?P<pass>\d+)$")
SFL_COLUMNS = ("env-id", "win-rates", "returns")


def parse_labels(texts) -> dict:
    """--label GROUP=NAME (repeatable) -> {group: name}."""
    labels = {}
    for text in texts or []:
        group, sep, name = str(text).partition("=")
        if not sep or not group or not name:
            raise SflError(f"--label {text!r}: write GROUP=NAME, e.g. --label rsim_learnability_single_v4=sfl")
        if not LABEL_PATTERN.match(name):
            raise SflError(f"--label {text!r}: {name!r} cannot name a directory; use letters, digits, . _ + -")
        labels[group] = name
    return labels


def default_label(group: str) -> str:
    """The published group's method (`DEFAULT_LABELS`), else the group's own name."""
    return DEFAULT_LABELS.get(group, group)


def read_sfl_repository(root, env: str, labels: dict | None = None, level_set: str | None = None,
                        episodes: int | None = None, groups: list | None = None) -> Imported:
    """`root` holds `<name>_seed_0/` and `<name>_seed_1/` (passes A and B), each with one folder per group of
    `<training seed>.csv` files (env-id, win-rates, returns). Labels: `labels` (group -> name) over
    `DEFAULT_LABELS`; `groups`: only these. The level set is `<env>/<name>` unless given."""
    root, labels = Path(root), dict(labels or {})
    if not root.is_dir():
        raise SflError(f"{root} is not a folder; give the folder holding eval_<N>_envs_seed_0 and _seed_1")
    folders = {}
    for folder in sorted(root.iterdir()):
        match = PASS_FOLDER.match(folder.name) if folder.is_dir() else None
        if match:
            folders.setdefault(match["name"], {})[int(match["pass"])] = folder
    if len(folders) != 1 or set(next(iter(folders.values()), {})) != {0, 1}:
        found = ", ".join(folder.name for passes in folders.values() for folder in passes.values()) or "none"
        raise SflError(f"{root} needs exactly two pass folders NAME_seed_0 and NAME_seed_1 (found {found})")
    name, passes = next(iter(folders.items()))
    present = sorted({group.name for folder in passes.values() for group in folder.iterdir() if group.is_dir()})
    for group in list(labels) + list(groups or []):
        if group not in present:
            raise SflError(f"{root} has no group {group!r} (it has {', '.join(present)})")
    chosen = [group for group in present if groups is None or group in groups]
    imported = Imported(env=env, level_set=level_set or f"{env}/{name}", groups=[], episodes=episodes, source=str(root))
    count = None
    for group_name in chosen:
        label = labels.get(group_name, default_label(group_name))
        by_seed, order = {}, None
        for pass_index, pass_name in ((0, "A"), (1, "B")):
            folder = passes[pass_index] / group_name
            for file in sorted(folder.glob("*.csv")) if folder.is_dir() else []:
                if not file.stem.isdigit():
                    raise SflError(f"{file}: the file name is not a training seed (write <seed>.csv)")
                by_seed.setdefault(int(file.stem), {})[pass_name] = file
        group = None
        for seed, files in sorted(by_seed.items()):
            if set(files) != {"A", "B"}:
                only = next(iter(files))
                imported.warnings.append(f"warning: group {group_name} seed {seed} has pass {'0' if only == 'A' else '1'} "
                                         f"only ({files[only]}); left out (CVaR needs both passes)")
                continue
            arrays = {}
            for pass_name, file in files.items():
                table, _ = _read_table(file)
                _check_columns(table, file, SFL_COLUMNS, "the SFL repository's files have columns env-id, win-rates, returns")
                ids = _numbers(table.column("env-id"), "env-id", file, True, integer=True)
                if count is None:
                    count = len(ids)
                if len(ids) != count:
                    raise SflError(f"{file} has {len(ids)} levels but the other files have {count}; every file of "
                                   f"an import needs the same levels")
                unique, counts = np.unique(ids, return_counts=True)
                if (counts > 1).any():
                    row = int(np.flatnonzero(ids == unique[counts > 1][0])[1])
                    raise SflError(f"{_where(file, row, True)}: env-id {ids[row]} appears twice; give each level once")
                if order is None:
                    order = ids
                    group = Group(run=label, method=label, level_ids=ids, success={}, returns={}, source=group_name)
                if not np.array_equal(np.sort(ids), np.sort(order)):
                    raise SflError(f"{file} holds other env-ids than {files['A'] if pass_name == 'B' else 'the group'}'s "
                                   f"first file; every file needs the same levels")
                at = np.argsort(ids)[np.searchsorted(np.sort(ids), order)]  # this file's row of each level in order
                values = _success(_numbers(table.column("win-rates"), "win-rates", file, True, False), file, True)
                arrays[pass_name] = (values[at], _numbers(table.column("returns"), "returns", file, True, False)[at])
            group.success[seed] = {name_: values for name_, (values, _) in arrays.items()}
            group.returns[seed] = {name_: rewards for name_, (_, rewards) in arrays.items()}
        if group is None or not group.success:
            raise SflError(f"{root}: group {group_name} has no training seed with both passes; nothing to import")
        imported.groups.append(group)
    if imported.groups and len({tuple(np.sort(group.level_ids)) for group in imported.groups}) > 1:
        raise SflError(f"{root}: the groups hold different env-ids; one import is one level set")
    _check_levels(imported, str(root))
    return imported


# ---------------------------------------------------------------------------------------------------------
# the long table, written


def long_table(group: Group, imported: Imported) -> pa.Table:
    """One group as the long table (`LONG_COLUMNS`): seeds in order, pass A then pass B, levels in order
    (pass B only where it covers a level)."""
    parts = {name: [] for name in LONG_COLUMNS}
    for seed in sorted(group.success):
        for pass_name in ("A", "B"):
            values, rewards = group.success[seed][pass_name], group.returns[seed][pass_name]
            done = ~np.isnan(values)
            count = int(done.sum())
            parts["seed"] += [seed] * count
            parts["pass"] += [pass_name] * count
            parts["level_id"] += group.level_ids[done].tolist()
            parts["success"] += values[done].tolist()
            parts["return"] += rewards[done].tolist()
    count = len(parts["seed"])
    for name, value in (("run", group.run), ("method", group.method), ("env", imported.env),
                        ("level_set", imported.level_set), ("levels_digest", imported.levels_digest),
                        ("episodes", imported.episodes)):
        parts[name] = [value] * count
    schema = pa.schema([("run", pa.string()), ("method", pa.string()), ("seed", pa.int64()), ("pass", pa.string()),
                        ("level_id", pa.int64()), ("success", pa.float64()), ("return", pa.float64()),
                        ("env", pa.string()), ("level_set", pa.string()), ("levels_digest", pa.string()),
                        ("episodes", pa.int64())])
    return pa.table(parts, schema=schema)


def write_table(table: pa.Table, path) -> None:
    """The long table, atomically, as Parquet (.parquet) or CSV (any other name)."""
    path = Path(path)
    with atomic.atomic_path(path) as temporary:
        if path.suffix.lower() == ".parquet":
            pq.write_table(table, temporary)
        else:
            pcsv.write_csv(table, temporary)


def check_out(out) -> Path:
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise SflError(f"--out {out} exists and is not a directory")
    return out


def write_imported(imported: Imported, out) -> list[Path]:
    """One imported-results directory per group under `out` (created): OUT/<run>/imported.json and
    results.parquet. A folder there that is not an imported-results directory is refused before anything
    is written."""
    out = check_out(out)
    targets = [out / group.run for group in imported.groups]
    for target in targets:
        if target.exists() and (not target.is_dir() or (any(target.iterdir()) and not is_imported(target))):
            raise SflError(f"{target} exists and is not an imported-results directory; choose another --out")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise SflError(f"cannot create --out {out}: {error.strerror}")
    for group, target in zip(imported.groups, targets):
        target.mkdir(exist_ok=True)
        write_table(long_table(group, imported), target / IMPORTED_TABLE)
        info = {"format": FORMAT, "version": VERSION, "env": imported.env, "run": group.run, "method": group.method,
                "seeds": sorted(group.success), "level_set": imported.level_set, "num_levels": len(group.level_ids),
                "levels_digest": imported.levels_digest, "episodes": imported.episodes,
                "source": imported.source, "group": group.source}
        atomic.write_bytes(target / IMPORTED_INFO, (json.dumps(info, indent=2) + "\n").encode())
    return targets


def summary(imported: Imported, targets) -> dict:
    """What an import wrote (the --json of `sfl import-results`)."""
    return {"env": imported.env, "level_set": imported.level_set, "num_levels": len(imported.groups[0].level_ids),
            "levels_digest": imported.levels_digest, "episodes": imported.episodes, "source": imported.source,
            "runs": [{"run": group.run, "method": group.method, "group": group.source, "seeds": sorted(group.success),
                      "path": str(target)} for group, target in zip(imported.groups, targets)]}


# ---------------------------------------------------------------------------------------------------------
# an imported-results directory, read for evaluation


def is_imported(path) -> bool:
    return (Path(path) / IMPORTED_INFO).is_file()


@dataclasses.dataclass
class ImportedLevels:
    """The level set of imported results, known by name and level ids only (no levels to roll out): what
    `cvar.evaluate` and `dominate.compare` are given in place of a `levelsets.LevelSet`."""

    path: str  # the level set's name
    env_name: str
    level_ids: np.ndarray
    digest: str | None = None
    episodes: int | None = None

    def __len__(self) -> int:
        return len(self.level_ids)

    def column(self, name: str) -> np.ndarray:
        if name != "level_id":
            raise KeyError(name)
        return self.level_ids


@dataclasses.dataclass
class ImportedRun:
    """An imported-results directory as an evaluation input, beside `inputs.EvalRun`."""

    label: str
    path: Path
    info: dict
    group: Group
    status: dict
    imported = True

    @property
    def seeds(self) -> list[int]:
        return sorted(self.group.success)

    @property
    def env_name(self) -> str:
        return self.info["env"]

    @property
    def method(self) -> str:
        return self.info["method"]

    def levels(self) -> ImportedLevels:
        return ImportedLevels(self.info["level_set"], self.env_name, self.group.level_ids, self.info.get("levels_digest"),
                              self.info.get("episodes"))

    def results(self, seed: int, level_set, episodes: int) -> "ImportedSeedResults":
        return ImportedSeedResults(self, seed, level_set)


class ImportedSeedResults(LevelResults):
    """One seed's imported pass A and pass B, in the order of the level set evaluated on."""

    def __init__(self, run: ImportedRun, seed: int, level_set):
        super().__init__(run, seed, level_set.column("level_id"), run.info.get("episodes"), run.label)
        position = {level_id: index for index, level_id in enumerate(run.group.level_ids.tolist())}
        at = np.array([position[level_id] for level_id in self.level_ids.tolist()], np.int64)
        for pass_name in ("A", "B"):
            self.success[pass_name] = run.group.success[seed][pass_name][at]
            self.mean_return[pass_name] = run.group.returns[seed][pass_name][at]

    def ensure(self, pass_name: str, rows, track=None) -> int:
        rows = np.asarray(rows, np.int64)
        missing = int(np.isnan(self.success[pass_name][rows]).sum())
        if missing:
            raise SflError(f"the imported results {self.run.label} seed {self.seed} lack pass {pass_name} on {missing} "
                           f"of the levels this statistic needs (a larger α, or the bootstrap's resamples); import "
                           f"results whose pass {pass_name} covers more levels")
        return 0


def load_imported(path, seeds: list[int] | None, label: str) -> ImportedRun:
    """An imported-results directory (`write_imported`), with the seeds chosen (default all)."""
    path = Path(path)
    try:
        info = json.loads((path / IMPORTED_INFO).read_text())
    except (OSError, ValueError) as error:
        raise SflError(f"cannot read {path / IMPORTED_INFO}: {error}")
    if info.get("format") != FORMAT or info.get("version") != VERSION:
        raise SflError(f"{path / IMPORTED_INFO} is not an sfl imported-results file (format {FORMAT} {VERSION})")
    imported = read_long_table(path / IMPORTED_TABLE)
    group = imported.groups[0]
    for seed in seeds or []:
        if seed not in group.success:
            raise SflError(f"{path} has seeds {', '.join(map(str, sorted(group.success)))}, not {seed}")
    if seeds:
        group = dataclasses.replace(group, success={seed: group.success[seed] for seed in seeds},
                                    returns={seed: group.returns[seed] for seed in seeds})
    status = {"updates_done": None, "updates_total": None, "state": "imported", "total_env_steps": None,
              "wall_seconds": None}
    return ImportedRun(label=label, path=path, info=info, group=group, status=status)


def same_level_set(runs, level_set=None, digest: str | None = None) -> None:
    """SflError (one line) unless every imported run is on one level set: the same name, count and level ids,
    and, when a trained run's level set is given, its digest."""
    imported = [run for run in runs if getattr(run, "imported", False)]
    described = lambda run: f"{run.label} on {run.info['level_set']} ({len(run.group.level_ids):,} levels)"
    if level_set is not None:
        for run in imported:
            if run.info.get("levels_digest") != digest:
                raise SflError(f"results on different level sets are not compared: {described(run)}, the others on "
                               f"{level_set.path} ({len(level_set):,} levels); compare results on one level set")
        return
    first = imported[0]
    for run in imported[1:]:
        if (run.info["level_set"] != first.info["level_set"] or run.info.get("levels_digest") != first.info.get("levels_digest")
                or not np.array_equal(np.sort(run.group.level_ids), np.sort(first.group.level_ids))):
            raise SflError(f"results on different level sets are not compared: {described(first)}, {described(run)}; "
                           f"compare results on one level set")


def export_table(run, level_set, episodes: int) -> pa.Table:
    """A trained run's cached per-level results on `level_set` (`sfl cvar` writes them) as the long table;
    no rollout. SflError where a seed has no complete pass A cached."""
    from sfl_cli.evaluate.results import levels_digest

    digest = levels_digest(level_set)
    group = Group(run=Path(run.trained.path).name, method=run.method, level_ids=level_set.column("level_id"),
                  success={}, returns={})  # the directory's name: a label such as RUN:seed=1 names no directory
    for seed in run.seeds:
        results = run.results(seed, level_set, episodes)
        if np.isnan(results.success["A"]).any():
            raise SflError(f"{run.label} seed {seed} has no cached results on all {len(level_set):,} levels of "
                           f"{level_set.path} with {episodes} episodes; run `sfl cvar` on them first")
        group.success[seed] = dict(results.success)
        group.returns[seed] = dict(results.mean_return)
    imported = Imported(env=run.env_name, level_set=Path(level_set.path).name, groups=[group], levels_digest=digest,
                        episodes=episodes)
    return long_table(group, imported)
