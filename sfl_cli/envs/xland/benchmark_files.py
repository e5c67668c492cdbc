"""Read xminigrid's benchmark files (e.g. `high-3m`) from disk, never downloading them.

xminigrid stores a benchmark as a bz2-compressed pickle of a dict: `goals` [N, 5], `rules` [N, R, 7],
`init_tiles` [N, T, 2], `num_rules` [N, 1] (numpy or jax arrays) and, in files its current generator
writes, `generation_config` (the generator's arguments). A pickle can run arbitrary code when loaded,
so this reads it with an unpickler that can build nothing but numpy arrays (jax arrays become numpy
arrays) and plain containers, and refuses any file that asks for anything else.
"""

from __future__ import annotations

import bz2
import importlib
import importlib.util
import io
import pickle
from pathlib import Path

import numpy as np

from sfl_cli.envs.xland.level import GOAL_LEN, RULE_LEN, Level, Params
from sfl_cli.errors import SflError

NUMPY_CORE = "numpy._core.multiarray" if importlib.util.find_spec("numpy._core") else "numpy.core.multiarray"
ALLOWED_GLOBALS = {
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    **{(module, name): getattr(importlib.import_module(NUMPY_CORE), name)
       for module in ("numpy.core.multiarray", "numpy._core.multiarray") for name in ("_reconstruct", "scalar")},
}
# generation_config keys of upstream's generator that are fields of our Params
RECIPE_KEYS = ("chain_depth", "prune_prob", "num_distractor_rules", "sample_distractor_rules", "num_distractor_objects")


def _numpy_from_jax_array(build, args, array_state, aval_state):
    """What jax's `_reconstruct_array` does, without putting the array on a device."""
    del aval_state
    array = build(*args)
    array.__setstate__(array_state)
    return array


class _ArraysOnlyUnpickler(pickle.Unpickler):
    def find_class(self, module, name):
        if (module, name) in ALLOWED_GLOBALS:
            return ALLOWED_GLOBALS[module, name]
        if (module, name) == ("jax._src.array", "_reconstruct_array"):
            return _numpy_from_jax_array
        raise SflError(f"refusing to load: the pickle asks for {module}.{name}, which an xminigrid benchmark "
                       "file never needs (only numpy arrays are read from benchmark files)")


def read_benchmark(path) -> dict:
    """The benchmark's arrays (numpy) and generation config; SflError if the file is not one."""
    path = Path(path)
    if not path.is_file():
        raise SflError(f"{path}: no such benchmark file (xminigrid keeps them in ~/.xland_minigrid, e.g. high_3m_v3)")
    try:
        with bz2.open(path, "rb") as file:
            raw = file.read()
    except (OSError, EOFError, ValueError) as error:
        raise SflError(f"{path} is not an xminigrid benchmark file (not bz2-compressed: {error})")
    try:
        data = _ArraysOnlyUnpickler(io.BytesIO(raw)).load()
    except SflError as error:
        raise SflError(f"{path}: {error}")
    except Exception as error:  # noqa: BLE001 (a malformed pickle raises any of many types)
        raise SflError(f"{path} is not an xminigrid benchmark file ({type(error).__name__}: {error})")
    if not isinstance(data, dict) or not all(isinstance(data.get(k), np.ndarray) for k in ("goals", "rules", "init_tiles")):
        raise SflError(f"{path} is not an xminigrid benchmark file (no goals, rules and init_tiles arrays)")
    goals, rules, init_tiles = data["goals"], data["rules"], data["init_tiles"]
    n = goals.shape[0]
    if (goals.shape != (n, GOAL_LEN) or rules.ndim != 3 or rules.shape[::2] != (n, RULE_LEN)
            or init_tiles.ndim != 3 or init_tiles.shape[::2] != (n, 2)):
        raise SflError(f"{path}: unexpected benchmark shapes goals {goals.shape}, rules {rules.shape}, "
                       f"init_tiles {init_tiles.shape}")
    config = data.get("generation_config")
    return {"goals": goals, "rules": rules, "init_tiles": init_tiles,
            "generation_config": config if isinstance(config, dict) else {}}


def benchmark_params(benchmark: dict, base: Params) -> Params:
    """`base` with the benchmark's recipe where its file records one; its shapes must fit."""
    config = benchmark["generation_config"]
    params = base.replace(**{k: type(getattr(base, k))(config[k]) for k in RECIPE_KEYS if k in config})
    rules, tiles = benchmark["rules"].shape[1], benchmark["init_tiles"].shape[1]
    if rules > params.max_rules or tiles > params.max_init_tiles:
        raise SflError(f"benchmark rulesets have up to {rules} rules and {tiles} objects, more than the recipe's "
                       f"{params.max_rules} and {params.max_init_tiles}; pass its recipe with --set "
                       "(chain_depth, num_distractor_rules, num_distractor_objects)")
    return params


def benchmark_levels(benchmark: dict, indices: np.ndarray, params: Params) -> Level:
    """Rulesets `indices` of the benchmark, zero-padded to `params`' shapes."""
    def pad(array, length):
        array = np.asarray(array[indices], dtype=np.uint8)
        return np.pad(array, [(0, 0), (0, length - array.shape[1]), (0, 0)])

    return Level(goal=np.asarray(benchmark["goals"][indices], dtype=np.uint8),
                 rules=pad(benchmark["rules"], params.max_rules),
                 init_tiles=pad(benchmark["init_tiles"], params.max_init_tiles))

