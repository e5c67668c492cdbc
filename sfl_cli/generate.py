"""Deterministic level generation in chunks, with vectorised resampling for solvable-only sets.

Level i of a set with seed s comes from key fold_in(PRNGKey(s), i) alone, so a set does not depend on
the chunk size and its first m levels are the m-level set. Solvable-only sampling draws from the env's
`sample_solvable_level` and redraws each unsolvable candidate from fold_in(level_key, attempt) inside
one jitted loop, capped at `MAX_ATTEMPTS` draws per level. An `xland` set can also be drawn from one of
xminigrid's benchmark files (`write_benchmark_level_set`).

The unsolvable fraction of a distribution (`unsolvable_fraction`) is measured on draws of the env's training
sampler, `Environment.sample_level`, never on `sample_solvable_level` (JaxNav's restricted one): a set
sampled without solvable-only is such draws; a solvable-only set records the fraction among the first
`UNSOLVABLE_DRAWS` plain draws of its seed (the first levels of the same set without solvable-only) in its
generator metadata.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path
from typing import Iterator

import jax
import jax.numpy as jnp
import numpy as np

from sfl_cli import envs, levelsets
from sfl_cli.errors import SflError

MAX_ATTEMPTS = 1000
CHUNK_SIZE = 4096
UNSOLVABLE_DRAWS = 2000  # plain draws a solvable-only set's unsolvable fraction is measured on


@dataclasses.dataclass
class Chunk:
    levels: object  # batched Level pytree (numpy)
    attempts: np.ndarray  # int32 [n]: candidates drawn for each level (1 without --solvable-only)


def _sampler(env, params, solvable_only: bool):
    """The compiled sampler of (env, params), one per env name and params (as `levelsets`' describe)."""
    return _named_sampler(env.name, params, solvable_only)


@functools.lru_cache(maxsize=None)
def _named_sampler(env_name: str, params, solvable_only: bool):
    env = envs.make(env_name)

    def sample_one(level_key):
        if not solvable_only:
            return env.sample_level(jax.random.fold_in(level_key, 0), params), jnp.int32(1)

        def draw(attempt):
            level = env.sample_solvable_level(jax.random.fold_in(level_key, attempt), params)
            return level, env.is_solvable(level, params)

        def retry(carry):
            attempt, _, _ = carry
            level, ok = draw(attempt)
            return attempt + 1, level, ok

        level, ok = draw(0)
        attempts, level, ok = jax.lax.while_loop(
            lambda carry: ~carry[2] & (carry[0] < MAX_ATTEMPTS), retry, (jnp.int32(1), level, ok)
        )
        return level, jnp.where(ok, attempts, -1)

    def sample(seed_key, first_index, count_static):
        indices = first_index + jnp.arange(count_static)
        keys = jax.vmap(lambda i: jax.random.fold_in(seed_key, i))(indices)
        return jax.vmap(sample_one)(keys)

    return jax.jit(sample, static_argnums=2)


def sample_levels(env, params, n: int, seed: int, solvable_only: bool = False,
                  chunk_size: int = CHUNK_SIZE) -> Iterator[Chunk]:
    """Yields chunks of at most `chunk_size` levels, n in all."""
    if n <= 0:
        raise SflError(f"the number of levels must be positive, got {n}")
    sample = _sampler(env, params, solvable_only)
    seed_key = jax.random.PRNGKey(seed)
    for first in range(0, n, chunk_size):
        count = min(chunk_size, n - first)
        # Pad the last chunk to the chunk size so that every chunk reuses one compiled program.
        levels, attempts = sample(seed_key, jnp.int32(first), min(chunk_size, n))
        levels = jax.tree.map(lambda x: np.asarray(x)[:count], levels)
        attempts = np.asarray(attempts)[:count]
        if np.any(attempts < 0):
            bad = first + int(np.flatnonzero(attempts < 0)[0])
            raise SflError(
                f"level {bad}: no solvable level in {MAX_ATTEMPTS} draws; these generator settings make "
                "solvable levels too rare (lower the wall count or drop --solvable-only)"
            )
        yield Chunk(levels=levels, attempts=attempts)


@functools.lru_cache(maxsize=None)
def _solvable_fn(env_name: str, params):
    return jax.jit(jax.vmap(envs.make(env_name).is_solvable, (0, None)))


def unsolvable_fraction(env, params, draws: int, seed: int, chunk_size: int = CHUNK_SIZE) -> float:
    """The fraction of the first `draws` draws of the env's training sampler (`sample_level`, the levels
    of a set of seed `seed` sampled without solvable-only) that the env's `is_solvable` rejects."""
    if draws < 1:
        raise SflError(f"the unsolvable fraction needs at least 1 draw, got {draws}")
    solvable = _solvable_fn(env.name, params)
    unsolvable = sum(int(np.sum(~np.asarray(solvable(chunk.levels, params), bool)))
                     for chunk in sample_levels(env, params, draws, seed, False, chunk_size))
    return unsolvable / draws


def write_level_set(path, env_name: str, n: int, seed: int, solvable_only: bool = False,
                    overrides: dict | None = None, force: bool = False, chunk_size: int = CHUNK_SIZE,
                    on_chunk=None, unsolvable_draws: int = 0) -> dict:
    """Sample a level set and write it atomically; returns its summary (see `levelsets.summarize`), with
    `acceptance_rate`. A solvable-only set records in its generator metadata the unsolvable fraction of the
    training sampler over `unsolvable_draws` plain draws of its seed (0: not measured; `sfl sample-levels`
    measures `UNSOLVABLE_DRAWS`).

    `on_chunk(levels_done)` is called after each chunk (for progress bars)."""
    env = envs.make(env_name, **(overrides or {}))
    params = env.default_params
    if unsolvable_draws < 0:
        raise SflError(f"--unsolvable-draws must be 0 or more, got {unsolvable_draws}")
    drawn = 0

    def chunks():
        nonlocal drawn
        done = 0
        for chunk in sample_levels(env, params, n, seed, solvable_only, chunk_size):
            drawn += int(chunk.attempts.sum())
            yield chunk.levels, None
            done += len(chunk.attempts)
            if on_chunk is not None:
                on_chunk(done)

    generator = {"kind": "sample", "seed": seed, "n": n, "solvable_only": solvable_only, "max_attempts": MAX_ATTEMPTS}
    if solvable_only and unsolvable_draws:
        generator.update(unsolvable_fraction=unsolvable_fraction(env, params, unsolvable_draws, seed, chunk_size),
                         unsolvable_draws=unsolvable_draws)
    levelsets.write_chunks(path, env_name, chunks(), params=params, generator=generator, force=force)
    summary = levelsets.summarize(path)
    summary["acceptance_rate"] = n / drawn
    return summary


def write_benchmark_level_set(benchmark_path, output, n: int, seed: int, params, force: bool = False,
                              chunk_size: int = CHUNK_SIZE, on_chunk=None) -> dict:
    """`n` rulesets of an xminigrid benchmark file (`sfl sample-levels --env xland --from-benchmark`), drawn
    without replacement by `seed` (kept in benchmark order, with their row in column `benchmark_index`),
    written as an `xland` level set over `params` (xland's `Params`); returns its summary."""
    from sfl_cli.envs.xland.benchmark_files import benchmark_levels, benchmark_params, read_benchmark

    benchmark = read_benchmark(benchmark_path)
    total = benchmark["goals"].shape[0]
    if not 0 < n <= total:
        raise SflError(f"-n must be in 1..{total} (the rulesets in {benchmark_path}), got {n}")
    params = benchmark_params(benchmark, params)
    indices = np.sort(np.random.default_rng(seed).choice(total, size=n, replace=False))

    def chunks():
        for first in range(0, n, chunk_size):
            chosen = indices[first : first + chunk_size]
            yield benchmark_levels(benchmark, chosen, params), {"benchmark_index": chosen.astype(np.int64)}
            if on_chunk is not None:
                on_chunk(first + len(chosen))

    generator = {"kind": "benchmark", "source": Path(benchmark_path).name, "seed": seed, "n": n,
                 "benchmark_size": total}
    levelsets.write_chunks(output, "xland", chunks(), params=params, generator=generator, force=force)
    return levelsets.summarize(output)
