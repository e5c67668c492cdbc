"""Curricula: small strategies that choose the levels each PPO update trains on (paper §4.1–4.3; paper §2.2 and JaxUED).
A new curriculum is one class (`base.Curriculum`) registered in `sfl_cli.plugins`: a built-in there, a
plug-in by an entry point of the group `sfl.curricula` (docs/extending.md)."""

from __future__ import annotations

from sfl_cli import plugins
from sfl_cli.curricula.base import Curriculum
from sfl_cli.errors import SflError


def names() -> list[str]:
    return plugins.CURRICULA.names()


def curriculum_class(method: str) -> type[Curriculum]:
    return plugins.CURRICULA.get(method)


def unsupported(env_cls, method_cls) -> str | None:
    """Why `method_cls` cannot train on `env_cls` (one error line), or None: the env's list of curricula
    first, then the curriculum's own needs (e.g. ACCEL's mutator)."""
    if env_cls.curricula is not None and method_cls.name not in env_cls.curricula:
        return (f"--method {method_cls.name} is not available for {env_cls.name} ({env_cls.why_not(method_cls.name)}); "
                f"use {', '.join(env_cls.curricula)}")
    return method_cls.unsupported(env_cls)


def supported(env_cls) -> list[str]:
    """The registered methods that train on `env_cls`."""
    return [name for name in names() if unsupported(env_cls, curriculum_class(name)) is None]


def make(method: str, env, env_params, config: dict) -> Curriculum:
    cls = curriculum_class(method)
    reason = unsupported(type(env), cls)
    if reason is not None:
        raise SflError(reason)
    return cls(env, env_params, config)
