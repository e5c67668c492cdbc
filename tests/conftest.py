"""Shared, compiled-once fixtures: tests reuse these rather than each compiling its own."""

import os
import shutil
import tempfile

# The suite compiles hundreds of small programs and runs most for moments: on CPU, XLA's backend (LLVM)
# optimisation is much of its time, so the tests compile at optimisation level 0 (what every test asserts
# is unchanged; measured on the 2-core machine: 33 s of CPU in place of 53 s for two compile-bound tests of
# tests/test_ledger.py, 48 s in place of 58 s for 80 PPO updates). The `sfl` processes the tests start
# inherit it. A level set in XLA_FLAGS from outside is kept.
# Level 0 changes some floats in their last bit: a test comparing bits with a file made by the default
# compiler (a shipped level set) runs that part in a child process at the default level
# (`script_support.default_compiler_environment`).
from script_support import TEST_COMPILER_FLAG  # noqa: E402

if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {TEST_COMPILER_FLAG}".strip()

import jax  # noqa: E402  (after XLA_FLAGS, which XLA reads once)
import pytest  # noqa: E402

# One persistent compilation cache for the test session, which the `sfl` processes the tests start inherit
# (JAX_COMPILATION_CACHE_DIR): a program the session compiled (the wheel's `sfl eval`, a subprocess's
# `sfl train`) is loaded there, not compiled again. Removed at the end unless it was given from outside.
_OWN_CACHE = "JAX_COMPILATION_CACHE_DIR" not in os.environ
if _OWN_CACHE:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="sfl-tests-jax-cache-")
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])  # before any compile

from sfl_cli import envs  # noqa: E402


def pytest_sessionfinish(session, exitstatus):
    if _OWN_CACHE:
        shutil.rmtree(os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)


@pytest.fixture(scope="session")
def minigrid():
    env = envs.make("minigrid")
    return env, env.default_params


@pytest.fixture(scope="session")
def minigrid_levels(minigrid):
    env, params = minigrid
    keys = jax.random.split(jax.random.PRNGKey(0), 256)
    return jax.jit(jax.vmap(env.sample_level, (0, None)))(keys, params)


@pytest.fixture(scope="session")
def small():
    """A 5-row, 7-column maze (non-square, so x/y mix-ups show)."""
    env = envs.make("minigrid", height=5, width=7, n_walls=10)
    return env, env.default_params


@pytest.fixture(scope="session")
def short():
    """13x13 with a 5-step episode limit."""
    env = envs.make("minigrid", max_steps=5)
    return env, env.default_params


@pytest.fixture(scope="session")
def fns(minigrid):
    """jit-compiled env functions; `params` (all static) is an argument, compiled once per value."""
    env, _ = minigrid
    return {
        "reset": jax.jit(lambda level, params: env.reset_to_level(jax.random.PRNGKey(0), level, params)),
        "step": jax.jit(lambda state, action, params: env.step(jax.random.PRNGKey(0), state, action, params)),
        "solvable": jax.jit(env.is_solvable),
        "metrics": jax.jit(env.level_metrics),
        "solvable_batch": jax.jit(jax.vmap(env.is_solvable, (0, None))),
        "metrics_batch": jax.jit(jax.vmap(env.level_metrics, (0, None))),
        "sample": jax.jit(env.sample_level),
        "mutate": jax.jit(env.mutate),
        "mutate_batch": jax.jit(jax.vmap(env.mutate, (0, 0, None, None))),
        "render": jax.jit(env.render),
        "render_batch": jax.jit(jax.vmap(env.render, (0, None))),
    }


@pytest.fixture
def run_cli(capsys):
    """Run the CLI in-process (compiled functions are shared across tests) -> (exit code, out, err)."""
    from sfl_cli.cli import main

    def run(*args):
        capsys.readouterr()
        with pytest.raises(SystemExit) as exit_:
            main([str(a) for a in args])
        out, err = capsys.readouterr()
        return exit_.value.code, out, err

    return run


@pytest.fixture(scope="session")
def tiny_minigrid_runs(tmp_path_factory):
    """Two tiny trained Minigrid run directories, {"dr": 2 seeds, "sfl": 1 seed}, shared by the evaluation
    and analysis tests (they are the configs of tests/test_train.py, so the programs compile once)."""
    from train_support import train_tiny

    root = tmp_path_factory.mktemp("runs")
    return {"dr": train_tiny(root / "dr", "minigrid", "dr", seeds=2), "sfl": train_tiny(root / "sfl", "minigrid", "sfl")}


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs_in_the_slow_tier(request):
    """In the slow tier (one process compiling every method on every env for half an hour), drop JAX's
    compiled programs after each test module: a slow-tier run on 2026-12-17 segfaulted inside XLA's
    compiler 27 minutes in, in a test that passes on its own."""
    yield
    if request.config.getoption("markexpr") == "slow":
        import gc

        jax.clear_caches()
        gc.collect()
