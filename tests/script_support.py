"""The repository's scripts (experiments/, scripts/) loaded as modules, for the tests of their tables and
builders; they are files, not packages, so they are imported by path."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load_script(relative: str, name: str):
    """The module of ROOT/`relative` (e.g. "experiments/laptop/tables.py"), imported under `name`."""
    spec = importlib.util.spec_from_file_location(name, ROOT / relative)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


TEST_COMPILER_FLAG = "--xla_backend_optimization_level=0"  # what tests/conftest.py compiles the suite with


def default_compiler_environment() -> dict:
    """This process's environment with XLA's default optimisation level: for a child process whose floats
    must be bit for bit those of files made with the default compiler (level 0 differs in the last bit)."""
    import os

    flags = os.environ.get("XLA_FLAGS", "").replace(TEST_COMPILER_FLAG, "").strip()
    return {**os.environ, "XLA_FLAGS": flags}
