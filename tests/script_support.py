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
