"""Environments behind one interface: `make(name, **params)`. The built-ins and plug-ins (entry point
group `sfl.envs`) are registered in `sfl_cli.plugins`; each is imported only when it is first used."""

from __future__ import annotations

from sfl_cli import plugins
from sfl_cli.envs.base import Environment


def names() -> list[str]:
    return plugins.ENVS.names()


def env_class(name: str) -> type[Environment]:
    """The class registered as `name` (its declarations: `Environment.defaults`, `presets`, ...)."""
    return plugins.ENVS.get(name)


def make(name: str, **params) -> Environment:
    """The env `name`; `env.default_params` are the published settings with `params` overridden."""
    return env_class(name)(**params)
