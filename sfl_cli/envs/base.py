"""The one environment interface every curriculum, rollout and evaluation talks to (docs/python-api.md).

An environment is a stateless object whose methods are pure functions of explicit pytrees: a `Level`
(what a curriculum chooses), a `State` (one episode in progress) and `Params` (static settings, a flax
struct whose fields are all static, so it can be closed over or passed to `jax.jit`). Every method is
jit- and vmap-able; batching is the caller's `jax.vmap`. Auto-replay and auto-reset are not here: they
live once, in `sfl_cli.rollout`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar

import jax
import numpy as np
import pyarrow as pa

from sfl_cli.errors import SflError


class Environment:
    name: ClassVar[str]
    num_agents: ClassVar[int] = 1
    agent_axis: ClassVar[bool] = False  # observations, actions and rewards carry a leading agent axis
    # Meta-RL (XLand): a rollout or evaluation on a level is one trial of consecutive episodes, with the
    # policy's recurrent state kept across them and the previous action and reward among its inputs
    # (`sfl_cli.rollout.TrialObs`). Meta-RL envs are single-agent with discrete actions.
    meta_rl: ClassVar[bool] = False
    Params: ClassVar[type]
    Level: ClassVar[type]

    # --- declarations: what config, training and evaluation know of the env (docs/extending.md) ------
    # The published settings by config section: "ppo", "network" (the size fields of `network`'s module),
    # and the env's values of curricula's sections ("sfl", "plr", "accel"), over each curriculum's defaults.
    defaults: ClassVar[dict[str, dict]] = {}
    # Dotted overrides of the presets other than "paper" ("cpu", "paper-table"); "PRESET:SECTION" entries
    # apply on top for the methods configured by that section (e.g. "cpu:plr"). A preset not declared is "paper".
    presets: ClassVar[dict[str, dict]] = {}
    # The curricula it trains with (None: every curriculum whose needs it meets, e.g. ACCEL's mutator).
    curricula: ClassVar[tuple[str, ...] | None] = None
    # Hand-designed test sets, name -> (level-set file, collection or None for every row, the env that reads
    # the rows, None for the file's own); a file name is one shipped with sfl (`levelsets.shipped_path`), an
    # absolute path a plug-in's own. `default_test_set` is the one training evaluates on (None: none).
    test_sets: ClassVar[dict[str, tuple]] = {}
    default_test_set: ClassVar[str | None] = None
    alphas: ClassVar[tuple[float, ...]] = (1, 2, 5, 10, 20, 50, 100)  # `sfl cvar`'s default α (%)
    # The evaluation level sets (file names or paths as above), one per training distribution; the first is
    # the default (the paper's distribution). `sfl cvar` evaluates a run on the one whose stored params equal
    # the run's in `level_params` (evaluate/inputs.py). A single name is one set.
    shipped_levels: ClassVar[tuple[str, ...] | str | None] = None
    # The params that define the level distribution (what the level generator reads), each with how a level
    # set's value reads in a warning ("{}": the value), e.g. {"fill": "fill up to {}"}; None: every param.
    level_params: ClassVar[dict[str, str] | None] = None

    @classmethod
    def network(cls, **sizes):
        """The flax actor-critic module (sfl_cli.agents.networks' interface) with these size fields."""
        raise NotImplementedError

    @classmethod
    def why_not(cls, method: str) -> str:
        """Why `method` is not among `curricula` (the error's reason)."""
        return f"{cls.name} trains with {', '.join(cls.curricula or ())}"

    @classmethod
    def test_levels(cls, level_set, rows):
        """Rows `rows` of a level set read as this env's test levels -> (env, params, levels). By default
        the file's own env and params; an env reading another env's file (`test_sets`) overrides this."""
        return level_set.env, level_set.params, jax.tree.map(lambda x: np.asarray(x)[rows], level_set.levels)

    def __init__(self, **params):
        """`params` override the published defaults; they become `default_params`."""
        self.default_params = self.params_from_dict(params, base=self.Params())

    # --- the level interface -------------------------------------------------------------------
    def sample_level(self, key, params):
        """A random level from the training distribution (not necessarily solvable)."""
        raise NotImplementedError

    def sample_solvable_level(self, key, params):
        """A draw for solvable-only sets; callers still reject unsolvable draws. Envs whose solvable
        levels are defined by a restricted sampler (JaxNav: goals in the start's component) override
        this; by default it is `sample_level`, so rejection gives the conditional distribution."""
        return self.sample_level(key, params)

    def is_solvable(self, level, params):
        raise NotImplementedError

    def level_metrics(self, level, params) -> dict[str, Any]:
        """Scalar metrics of one level (e.g. `n_walls`, `shortest_path`), stored as level-set columns."""
        raise NotImplementedError

    def active_agents(self, level):
        """How many of the level's agent slots are in use (JaxNav test maps pad the agent count)."""
        return self.num_agents

    def mutate(self, key, level, params, n_edits):
        """ACCEL's editor: apply `n_edits` random edits (static or traced int)."""
        raise NotImplementedError

    # --- the episode interface -----------------------------------------------------------------
    def reset_to_level(self, key, level, params):
        """-> (obs, state)."""
        raise NotImplementedError

    def step(self, key, state, action, params):
        """-> (obs, state, reward, done, info); `info["success"]` (per agent for multi-agent envs)."""
        raise NotImplementedError

    def render(self, level_or_state, params):
        """An RGB uint8 image [H, W, 3]."""
        raise NotImplementedError

    def render_extent(self, levels, params) -> np.ndarray | None:
        """Per level of a batch, the (rows, columns) of `render`'s image that show the real map, for
        envs that pad small maps to a common shape; None when every image is all map."""
        return None

    # --- Arrow conversion of a batch of levels (numpy arrays with a leading batch axis) -----------
    def levels_to_columns(self, levels) -> dict[str, pa.Array]:
        raise NotImplementedError

    def levels_from_columns(self, table: pa.Table, params):
        """Inverse of `levels_to_columns`; raises SflError naming a missing or malformed column."""
        raise NotImplementedError

    def level_columns(self) -> list[str]:
        raise NotImplementedError

    # --- params <-> plain dicts (metadata, `--set key=value`) ------------------------------------
    def params_to_dict(self, params) -> dict[str, Any]:
        return {f.name: getattr(params, f.name) for f in dataclasses.fields(params)}

    def params_from_dict(self, values: dict[str, Any], base=None):
        """`base` (default params) with `values` replaced; strings are parsed with the field's type."""
        base = self.default_params if base is None else base
        fields = {f.name: f for f in dataclasses.fields(base)}
        updates = {}
        for key, value in values.items():
            if key not in fields:
                raise SflError(
                    f"unknown parameter {key!r} for env {self.name!r}; valid keys: {', '.join(sorted(fields))}"
                )
            kind = type(getattr(base, key))
            if isinstance(value, str):
                try:
                    value = _parse_value(value, kind)
                except ValueError:
                    raise SflError(f"parameter {key}={value!r} for env {self.name!r} is not a valid {kind.__name__}")
            updates[key] = kind(value)
        params = base.replace(**updates)
        self.validate_params(params)
        return params

    def validate_params(self, params) -> None:
        """Raise SflError if `params` make no sense (e.g. a negative count)."""


def _parse_value(text: str, kind: type):
    if kind is bool:
        lowered = text.lower()
        if lowered in ("1", "true", "yes"):
            return True
        if lowered in ("0", "false", "no"):
            return False
        raise ValueError(text)
    if kind is int:
        return int(text)
    if kind is float:
        return float(text)
    return kind(text)


# --- column helpers shared by the environments' Arrow conversions --------------------------------
def list_column(values: np.ndarray, value_type: pa.DataType) -> pa.Array:
    """[n, k, ...] array -> list<value_type> column of n rows (the trailing axes flattened)."""
    values = np.asarray(values)
    n = values.shape[0]
    flat = values.reshape(n, -1)
    offsets = np.arange(0, flat.size + 1, flat.shape[1], dtype=np.int32)
    return pa.ListArray.from_arrays(pa.array(offsets), pa.array(flat.reshape(-1), type=value_type))


def read_list_column(table: pa.Table, name: str, length: int, dtype) -> np.ndarray:
    """A list column whose rows all have `length` values -> [n, length] array; SflError otherwise."""
    column = _column(table, name)
    if not (pa.types.is_list(column.type) or pa.types.is_large_list(column.type)):
        raise SflError(f"column {name!r} should be a list column, found {column.type}")
    column = column.combine_chunks()
    if column.null_count:
        raise SflError(f"column {name!r} has {column.null_count} missing values")
    lengths = column.value_lengths().to_numpy(zero_copy_only=False)
    if len(lengths) and not np.all(lengths == length):
        bad = int(np.flatnonzero(lengths != length)[0])
        raise SflError(f"column {name!r}: row {bad} has {lengths[bad]} values, expected {length}")
    values = column.flatten().to_numpy(zero_copy_only=False)
    return values.astype(dtype).reshape(len(column), length)


def read_scalar_column(table: pa.Table, name: str, dtype) -> np.ndarray:
    column = _column(table, name)
    if column.null_count:
        raise SflError(f"column {name!r} has {column.null_count} missing values")
    return column.to_numpy().astype(dtype)


def _column(table: pa.Table, name: str):
    if name not in table.column_names:
        raise SflError(f"level set has no column {name!r} (columns: {', '.join(table.column_names)})")
    return table.column(name)
