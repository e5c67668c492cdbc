"""Environments behind one interface: `make(name, **params)`."""

from __future__ import annotations

import importlib

from sfl_cli.envs.base import Environment
from sfl_cli.errors import SflError

# name -> "module:Class"; imported lazily so that `sfl --help` does not import every env.
REGISTRY = {
    "minigrid": "sfl_cli.envs.minigrid:MinigridMaze",
    "jaxnav": "sfl_cli.envs.jaxnav:JaxNav",
    "jaxnav-multi": "sfl_cli.envs.jaxnav:JaxNavMulti",
    "xland": "sfl_cli.envs.xland:XLand",
}


def names() -> list[str]:
    return list(REGISTRY)


def make(name: str, **params) -> Environment:
    """The env `name`; `env.default_params` are the published settings with `params` overridden."""
    if name not in REGISTRY:
        raise SflError(f"unknown env {name!r}; choose one of: {', '.join(REGISTRY)}")
    module_name, class_name = REGISTRY[name].split(":")
    return getattr(importlib.import_module(module_name), class_name)(**params)
