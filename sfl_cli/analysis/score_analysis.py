"""Do regret approximations find the learning frontier? (paper §4.2 and Appendices F and H)

1. Collection: roll a trained checkpoint on random levels in batches (auto-replay) and keep levels per
   success-rate bin ((−inf, 1/B], (1/B, 2/B], …, ((B−1)/B, 1]) until every bin holds `per_bin`, or a bound
   on batches is reached; the bins left short are reported.
2. Scoring: every level is rolled in `copies` parallel copies for `num_steps` steps with auto-replay; GAE
   with the run's γ and λ (on a meta-RL env, XLand, over the whole trial, as training does);
   `scores.episode_stats` per copy; then per level: success, mean return, learnability, MaxMC, PVL, L1
   value loss and the standard deviation of V.
3. Pearson r and p of every score against success and against return.

Buffer analysis (the paper's Table 7): from a run's metrics, the mean and median learnability and success of
the levels its curriculum trains on, averaged over training, mean ± std over seeds.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from sfl_cli import atomic, levelsets, rollout, runs, train
from sfl_cli.curricula import scores
from sfl_cli.errors import SflError

SCORE_COLUMNS = ("learnability", "maxmc", "pvl", "l1_value_loss", "value_std")
TARGETS = {"vs_success": "success", "vs_return": "mean_return"}
ENVS_PER_CHUNK = 1024  # scoring rolls at most this many envs at once (levels × copies), so memory stays bounded
LEVELS_FILE, SCORES_FILE, SUMMARY_FILE = "levels.parquet", "scores.parquet", "summary.json"
FIGURES = {"vs_success": "scores-vs-success.png", "vs_return": "scores-vs-return.png"}


# --- success-rate bins ---------------------------------------------------------------------------

def bin_edges(num_bins: int) -> np.ndarray:
    """Upper edges 1/B, 2/B, …, 1 of the bins."""
    return np.arange(1, num_bins + 1) / num_bins


def bin_labels(num_bins: int) -> list[str]:
    edges = bin_edges(num_bins)
    lows = ["-inf"] + [f"{edge:g}" for edge in edges[:-1]]
    return [f"({low}, {high:g}]" for low, high in zip(lows, edges)]


def success_rates(successes, completed) -> np.ndarray:
    """Level success rates (mean over agents) from counts [N, A] and [N], in float64 so that a rate k/n on a
    bin edge falls in the bin that edge closes; NaN on a level without a completed episode."""
    successes, completed = np.asarray(successes, np.int64), np.asarray(completed, np.int64)
    return rollout.success_rate(successes.sum(axis=-1), successes.shape[-1] * completed, np.nan)


def bin_index(success_rate, num_bins: int) -> np.ndarray:
    """The bin of each rate: i with edge[i−1] < p ≤ edge[i] (bin 0 is (−inf, 1/B]); −1 for NaN."""
    rate = np.asarray(success_rate, np.float64)
    index = np.minimum(np.searchsorted(bin_edges(num_bins), rate, side="left"), num_bins - 1)
    return np.where(np.isnan(rate), -1, index)


def take_into_bins(bins, counts, per_bin: int) -> np.ndarray:
    """Which levels of a batch (their bins, −1 = none) enter bins already holding `counts`: the first ones in
    batch order, as many as each bin has room for -> bool mask."""
    bins = np.asarray(bins)
    accept = np.zeros(bins.shape, bool)
    for index, count in enumerate(counts):
        accept[np.flatnonzero(bins == index)[:max(per_bin - int(count), 0)]] = True
    return accept


def take_rows(levels, rows):
    """The levels at `rows` (indices or a mask) of a batched pytree, as numpy."""
    return jax.tree.map(lambda x: np.asarray(x)[rows], levels)


@dataclasses.dataclass
class Collection:
    levels: object  # numpy Level pytree [N], ordered by bin
    success: np.ndarray  # [N] success rate measured during collection
    bins: np.ndarray  # [N]
    counts: np.ndarray  # [B] levels kept per bin
    per_bin: int
    batches: int
    tried: int  # random levels rolled
    no_episode: int  # of which had no completed episode (not binned)

    @property
    def complete(self) -> bool:
        return bool(np.all(self.counts >= self.per_bin))

    def unfilled(self) -> list[int]:
        return [index for index, count in enumerate(self.counts) if count < self.per_bin]


def collect(sample_batch, num_bins: int, per_bin: int, max_batches: int, on_batch=None) -> Collection:
    """Fill the bins from `sample_batch(index) -> (levels, success_rates)`; stop when every bin holds
    `per_bin` levels or after `max_batches` batches. `on_batch(batches, counts)` after each batch."""
    counts = np.zeros(num_bins, np.int64)
    kept, batches, tried, no_episode = [], 0, 0, 0
    while batches < max_batches and np.any(counts < per_bin):
        levels, rates = sample_batch(batches)
        rates = np.asarray(rates, np.float64)
        bins = bin_index(rates, num_bins)
        accept = take_into_bins(bins, counts, per_bin)
        counts += np.bincount(bins[accept], minlength=num_bins)
        kept.append((take_rows(levels, accept), rates[accept], bins[accept]))
        batches, tried, no_episode = batches + 1, tried + len(rates), no_episode + int(np.sum(bins < 0))
        if on_batch is not None:
            on_batch(batches, counts.copy())
    levels = jax.tree.map(lambda *parts: np.concatenate(parts), *[part[0] for part in kept])
    success, bins = np.concatenate([part[1] for part in kept]), np.concatenate([part[2] for part in kept])
    order = np.argsort(bins, kind="stable")
    return Collection(levels=jax.tree.map(lambda x: x[order], levels), success=success[order], bins=bins[order],
                      counts=counts, per_bin=per_bin, batches=batches, tried=tried, no_episode=no_episode)


@functools.cache
def _collector(trainer, batch: int, num_steps: int):
    """jit: `batch` fresh random levels and their episode counts under the stochastic policy."""

    def sample_and_roll(params, key):
        key_levels, key_roll = jax.random.split(key)
        keys = jax.random.split(key_levels, batch)
        levels = jax.vmap(trainer.env.sample_level, (0, None))(keys, trainer.env_params)
        successes, completed, _ = trainer.outcomes(params, key_roll, levels, num_steps, num_steps)
        return levels, successes, completed

    return jax.jit(sample_and_roll)


def collect_levels(trained: train.TrainedRun, seed: int, key, num_bins: int, per_bin: int, num_steps: int,
                   batch: int, max_batches: int, on_batch=None) -> Collection:
    """Collection from the checkpoint of `seed`: batches of random levels, `num_steps` steps each."""
    roll = _collector(trained.trainer, batch, num_steps)
    params = trained.params[seed]

    def sample_batch(index):
        levels, successes, completed = jax.device_get(roll(params, jax.random.fold_in(key, index)))
        return levels, success_rates(successes, completed)

    return collect(sample_batch, num_bins, per_bin, max_batches, on_batch)


# --- scoring ---------------------------------------------------------------------------------------

def level_summary(stats: scores.EpisodeStats, values, masks, copies: int) -> dict:
    """Per level from a level-major batch of `copies` consecutive copies per level (stats [C·copies, ...],
    values and masks [T, C·copies, A]):

    - `episodes`, `successes` [C, A]: completed episodes and successes over all copies (success and
      learnability pool them: p = successes / episodes, learnability p(1−p) summed over agents);
    - `mean_return`: the team return averaged over every completed episode of every copy;
    - `maxmc`, `pvl`, `l1_value_loss`: the mean over the copies with a completed episode (a copy without one
      scores −inf and is left out; NaN if no copy has one); `scored_copies` counts them. MaxMC's R_max is the
      level's (paper §2.2 and JaxUED; paper §4.2 and Appendix F): the highest return over all its copies, per agent;
    - `value_std`: the standard deviation of V over every active step of every copy.
    """
    levels = stats.completed.shape[0] // copies
    per_level = lambda x: x.reshape((levels, copies) + x.shape[1:])
    episodes = per_level(stats.completed).sum(axis=1)
    successes = per_level(stats.successes).sum(axis=1)
    learnability, _ = scores.level_scores(scores.learnability, successes, episodes)
    team_returns = per_level(stats.mean_return.mean(axis=-1) * stats.completed).sum(axis=1)
    mean_return = jnp.where(episodes > 0, team_returns / jnp.maximum(episodes, 1), jnp.nan)
    scored = per_level(stats.completed > 0)
    scored_copies = scored.sum(axis=1)

    def over_scored_copies(per_copy):
        total = jnp.sum(jnp.where(scored, per_level(per_copy), 0.0), axis=1)
        return jnp.where(scored_copies > 0, total / jnp.maximum(scored_copies, 1), jnp.nan)

    level_max_return = jnp.repeat(per_level(stats.max_return).max(axis=1), copies, axis=0)  # [C·copies, A]

    by_level = lambda x: jnp.moveaxis(x, 0, 1).reshape(levels, -1)  # [T, B, A] -> [C, copies·T·A]
    value, mask = by_level(values), by_level(masks.astype(jnp.float32))
    active = jnp.sum(mask, axis=1)
    mean_value = jnp.sum(value * mask, axis=1) / jnp.maximum(active, 1)
    variance = jnp.sum(mask * (value - mean_value[:, None]) ** 2, axis=1) / jnp.maximum(active, 1)
    return {"episodes": episodes, "successes": successes, "mean_return": mean_return, "learnability": learnability,
            "maxmc": over_scored_copies(scores.max_mc(stats, level_max_return)),
            "pvl": over_scored_copies(scores.pvl(stats)), "l1_value_loss": over_scored_copies(scores.l1_value_loss(stats)),
            "scored_copies": scored_copies, "value_std": jnp.where(active > 0, jnp.sqrt(variance), jnp.nan)}


@functools.cache
def _scorer(trainer, copies: int, num_steps: int):
    """jit: `level_summary` of a chunk of levels (compiled once per chunk shape)."""
    env, env_params, agents = trainer.env, trainer.env_params, trainer.num_agents
    gamma, lam = trainer.config["ppo"]["gamma"], trainer.config["ppo"]["gae_lambda"]

    def score(params, key, levels):
        repeated = jax.tree.map(lambda x: jnp.repeat(x, copies, axis=0), levels)
        key_begin, key_collect, key_value = jax.random.split(key, 3)
        start = rollout.begin(env, env_params, key_begin, repeated, trainer.initial_hidden, agents)
        final, trajectory = rollout.collect(env, env_params, trainer.policy, params, key_collect, start, num_steps)
        _, _, _, last_value = trainer.policy(params, final.hidden, final.obs, final.resets, key_value)
        _, advantages, _ = train.agent_advantages(trajectory, final, last_value, gamma, lam, trial_return=env.meta_rl)
        stats = scores.episode_stats(trajectory.values, advantages, trajectory.rewards, trajectory.dones,
                                     trajectory.masks, trajectory.success)
        return level_summary(stats, trajectory.values, trajectory.masks, copies)

    return jax.jit(score)


def score_levels(trained: train.TrainedRun, seed: int, key, levels, copies: int, num_steps: int,
                 envs_per_chunk: int = ENVS_PER_CHUNK, on_chunk=None) -> dict[str, np.ndarray]:
    """Per-level scores (see `level_summary`) plus `success`, in chunks of levels; the last chunk is padded
    to the same shape, so the program compiles once. `on_chunk(done, total)` after each chunk."""
    count = len(jax.tree.leaves(levels)[0])
    chunk = max(1, min(count, envs_per_chunk // copies))
    score = _scorer(trained.trainer, copies, num_steps)
    parts = []
    for index, first in enumerate(range(0, count, chunk)):
        rows = np.minimum(np.arange(first, first + chunk), count - 1)
        result = jax.device_get(score(trained.params[seed], jax.random.fold_in(key, index), take_rows(levels, rows)))
        parts.append({name: value[:count - first] for name, value in result.items()})
        if on_chunk is not None:
            on_chunk(min(first + chunk, count), count)
    table = {name: np.concatenate([part[name] for part in parts]) for name in parts[0]}
    table["success"] = success_rates(table.pop("successes"), table["episodes"])
    return table


# --- statistics ------------------------------------------------------------------------------------

def pearson(x, y) -> dict:
    """Pearson r and its two-sided p over the pairs where both are finite; r and p are None when fewer
    than two pairs remain or either side is constant."""
    from scipy import stats

    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    finite = np.isfinite(x) & np.isfinite(y)
    x, y, count = x[finite], y[finite], int(finite.sum())
    if count < 2 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return {"r": None, "p": None, "n": count}
    result = stats.pearsonr(x, y)
    return {"r": float(result.statistic), "p": float(result.pvalue), "n": count}


def correlations(table: dict) -> dict:
    return {name: {target: pearson(table[name], table[column]) for target, column in TARGETS.items()}
            for name in SCORE_COLUMNS}


# --- the whole analysis ----------------------------------------------------------------------------

def check_positive(**values) -> None:
    for name, value in values.items():
        if value < 1:
            raise SflError(f"--{name.replace('_', '-')} must be at least 1, got {value}")


def default_out(run_dir, seed: int) -> Path:
    return Path(run_dir) / "score-analysis" / f"seed-{seed}"


def _read_levels(path, trained: train.TrainedRun):
    """A level set for the run's env whose levels have the shapes the run's network was trained on."""
    level_set = levelsets.read(path, expected_env=trained.env_name)
    trainer = trained.trainer
    expected = jax.eval_shape(lambda key: trainer.env.sample_level(key, trainer.env_params), jax.random.PRNGKey(0))
    shapes = lambda tree: jax.tree.map(lambda x: tuple(x.shape), tree)
    if jax.tree.structure(expected) != jax.tree.structure(level_set.levels) or shapes(expected) != jax.tree.map(
            lambda x: tuple(np.shape(x)[1:]), level_set.levels):
        raise SflError(f"{path} holds {trained.env_name} levels of another size than the run's "
                       f"({trainer.env.params_to_dict(trainer.env_params)}); collect levels with this run instead")
    return level_set


def run_score_analysis(run_dir, seed: int | None = None, levels_file=None, num_bins: int = 10, per_bin: int = 250,
                       collect_steps: int = 5000, collect_batch: int = 1000, max_batches: int = 100, copies: int = 10,
                       num_steps: int = 512, out_dir=None, sample_seed: int = 0, plot: bool = False,
                       on_collect=None, on_score=None, log=None) -> dict:
    """Collect (unless `levels_file`), score, correlate; writes the level set, the per-level table
    (scores.parquet), summary.json and with `plot` the figures into `out_dir` -> the summary.
    `log(text)` hears once the input is checked and the work begins."""
    check_positive(bins=num_bins, per_bin=per_bin, collect_steps=collect_steps, collect_batch=collect_batch,
                   max_batches=max_batches, copies=copies, steps=num_steps)
    config = runs.read_config(run_dir)
    seed = config["seed"] if seed is None else seed
    trained = train.load_run(run_dir, [seed])
    out_dir = Path(out_dir) if out_dir is not None else default_out(run_dir, seed)
    if out_dir.exists() and not out_dir.is_dir():
        raise SflError(f"--out {out_dir} is a file; give a directory")
    level_set = _read_levels(levels_file, trained) if levels_file is not None else None
    key = jax.random.PRNGKey(sample_seed)
    labels = bin_labels(num_bins)
    if log is not None:
        log(f"score analysis of {run_dir}, seed {seed}, into {out_dir}; compiling ...")

    collection_summary = None
    if level_set is None:
        collection = collect_levels(trained, seed, jax.random.fold_in(key, 0), num_bins, per_bin, collect_steps,
                                    collect_batch, max_batches, on_collect)
        if not len(collection.bins):
            raise SflError(f"none of {collection.tried} random levels completed an episode in {collect_steps} "
                           "steps; raise --collect-steps")
        levels_file = out_dir / LEVELS_FILE
        out_dir.mkdir(parents=True, exist_ok=True)
        levelsets.write(levels_file, trained.env_name, collection.levels, params=trained.trainer.env_params,
                        extra_columns={"bin": collection.bins.astype(np.int32), "collect_success": collection.success},
                        generator={"kind": "score-analysis", "run": str(run_dir), "seed": seed, "bins": num_bins,
                                   "per_bin": per_bin, "collect_steps": collect_steps, "sample_seed": sample_seed})
        levels, level_ids, collect_success = collection.levels, np.arange(len(collection.bins)), collection.success
        collection_summary = {"collect_steps": collect_steps, "batch": collect_batch, "batches": collection.batches,
                              "max_batches": max_batches, "levels_tried": collection.tried,
                              "no_episode": collection.no_episode, "per_bin": per_bin, "complete": collection.complete,
                              "unfilled": [labels[index] for index in collection.unfilled()]}
    else:
        levels, level_ids = level_set.levels, level_set.column("level_id")
        collect_success = (level_set.column("collect_success").astype(np.float64)
                           if "collect_success" in level_set.table.column_names else None)

    table = score_levels(trained, seed, jax.random.fold_in(key, 1), levels, copies, num_steps, on_chunk=on_score)
    binned_by = "collect_success" if collect_success is not None else "success"
    bins = bin_index(collect_success if collect_success is not None else table["success"], num_bins)
    columns = {"level_id": level_ids, "bin": bins}
    if collect_success is not None:
        columns["collect_success"] = collect_success
    columns.update({name: table[name] for name in ("success", "mean_return", "episodes", "scored_copies",
                                                    *SCORE_COLUMNS)})
    out_dir.mkdir(parents=True, exist_ok=True)
    write_table(out_dir / SCORES_FILE, columns)

    counts = np.bincount(bins[bins >= 0], minlength=num_bins)
    summary = {"run": str(run_dir), "seed": seed, "env": trained.env_name, "method": trained.method,
               "levels": len(bins), "levels_file": str(levels_file), "out": str(out_dir),
               "copies": copies, "steps": num_steps, "collection": collection_summary, "binned_by": binned_by,
               "bins": [{"range": label, "count": int(count)} for label, count in zip(labels, counts)],
               "no_episode": {"levels": int(np.sum(table["episodes"] == 0)),
                              "copies": int(len(bins) * copies - np.sum(table["scored_copies"]))},
               "scores": correlations(table), "files": [str(out_dir / SCORES_FILE), str(out_dir / SUMMARY_FILE)]}
    if collection_summary is not None:
        summary["files"].insert(0, str(levels_file))
    if plot:
        from sfl_cli.plotting import scores as score_plots

        title = f"{trained.method} on {trained.env_name}, seed {seed}: {len(bins)} levels"
        for target, column in TARGETS.items():
            stats = {name: summary["scores"][name][target] for name in SCORE_COLUMNS}
            path = score_plots.scores_against(table, column, SCORE_COLUMNS, stats, out_dir / FIGURES[target], title)
            summary["files"].append(str(path))
    atomic.write_bytes(out_dir / SUMMARY_FILE, (json.dumps(summary, indent=2) + "\n").encode())
    return summary


def write_table(path, columns: dict) -> None:
    """A plain Parquet table; NaN floats are stored as nulls (so DuckDB's aggregates skip them)."""
    arrays = {}
    for name, values in columns.items():
        values = np.asarray(values)
        mask = np.isnan(values) if values.dtype.kind == "f" else None
        arrays[name] = pa.array(values, mask=mask)
    with atomic.atomic_path(path) as temporary:
        pq.write_table(pa.table(arrays), temporary)


# --- buffer analysis (Table 7) ----------------------------------------------------------------------

QUANTITIES = ("learnability_mean", "learnability_median", "success_mean", "success_median")


def buffer_columns(config: dict, columns) -> dict[str, str]:
    """The metrics column that measures each quantity: the probe's, one measurement for every method
    (`train.Trainer.probe`: the current policy, `probe.episodes` episodes per level to completion, keys
    independent of training). A curriculum with a buffer: its buffer (`probe_buffer_*`, a uniform sample
    of it when it is larger than `probe.levels`); DR: the fresh levels it trains on (`probe_*`)."""
    for prefix in ("probe_buffer", "probe"):
        chosen = {quantity: f"{prefix}_{quantity}" for quantity in QUANTITIES}
        if all(column in columns for column in chosen.values()):
            return chosen
    raise SflError(f"the metrics have no probe columns (probe_buffer_*, probe_*): the run predates the probe or "
                   f"trained with probe.every = 0; train it with probe.every > 0 (sfl train --set probe.every=N)")


def _mean_std(values) -> dict:
    values = np.asarray(values, np.float64)
    finite = values[np.isfinite(values)]
    number = lambda x: float(x) if np.isfinite(x) else None
    return {"mean": number(finite.mean()) if finite.size else None, "std": number(finite.std()) if finite.size else None,
            "per_seed": [number(value) for value in values]}


def buffer_analysis(run_dir) -> tuple[dict, object]:
    """One run's Table 7 row: each quantity's per-seed average over training (over the probed updates; an
    update without a value is skipped), mean ± std (ddof 0) over seeds -> (row, curves: a DataFrame
    per update with `env_steps` and each quantity's mean and `_std` over seeds)."""
    import pandas as pd

    config = runs.read_config(run_dir)
    path = Path(run_dir) / runs.METRICS
    if not path.exists():
        raise SflError(f"{run_dir} has no {runs.METRICS} yet; train it first")
    frame = pd.read_parquet(path)
    try:
        chosen = buffer_columns(config, frame.columns)
    except SflError as error:
        raise SflError(f"{run_dir}: {error}")
    values = frame[["update", "seed", "env_steps", *dict.fromkeys(chosen.values())]].copy()
    for quantity, column in chosen.items():
        values[quantity] = values[column].astype(np.float64)
    per_seed = values.groupby("seed")[list(QUANTITIES)].mean()
    row = {"run": str(run_dir), "env": config["env"]["name"], "method": config["method"],
           "seeds": [int(seed) for seed in per_seed.index], "updates": int(values["update"].nunique()),
           "columns": chosen, **{quantity: _mean_std(per_seed[quantity]) for quantity in QUANTITIES}}
    by_update = values.groupby("update")
    curves = by_update[["env_steps"]].first().join(by_update[list(QUANTITIES)].mean()).join(
        by_update[list(QUANTITIES)].std(ddof=0).add_suffix("_std"))
    return row, curves


def run_buffer_analysis(run_dirs, out_dir=None, plot: bool = False) -> dict:
    """Table 7 for every run; with `plot`, a figure of the quantities over training in `out_dir`."""
    rows, curves = zip(*[buffer_analysis(run_dir) for run_dir in run_dirs])
    summary = {"runs": list(rows), "files": []}
    if plot:
        from sfl_cli.plotting import scores as score_plots

        out_dir = Path(out_dir if out_dir is not None else "buffer-analysis")
        if out_dir.exists() and not out_dir.is_dir():
            raise SflError(f"--out {out_dir} is a file; give a directory")
        out_dir.mkdir(parents=True, exist_ok=True)
        labels = [f"{Path(row['run']).name} ({row['method']})" for row in rows]
        summary["files"].append(str(score_plots.buffer_curves(list(zip(labels, curves)), QUANTITIES,
                                                              out_dir / "buffer-analysis.png")))
    return summary
