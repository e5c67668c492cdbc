"""What is installed (`sfl envs`, `sfl methods`): a row per registered env and per curriculum, each with
what it trains with. Above both registries (`sfl_cli.plugins`) and the rule of which curriculum trains on
which env (`sfl_cli.curricula.unsupported`)."""

from __future__ import annotations

from sfl_cli import curricula, plugins


def describe_envs() -> list[dict]:
    """One row per registered env: name, package, class, the curricula it trains with, its test sets."""
    rows = []
    for name, entry in plugins.ENVS.entries().items():
        cls = plugins.ENVS.get(name)
        rows.append({"name": name, "package": entry.package, "class": entry.target,
                     "curricula": curricula.supported(cls), "test_sets": list(cls.test_sets),
                     "default_test_set": cls.default_test_set})
    return rows


def describe_methods() -> list[dict]:
    """One row per registered curriculum: name, package, class, config sections, `--score` key, the scores
    it accepts, and the envs it trains on."""
    env_classes = {name: plugins.ENVS.get(name) for name in plugins.ENVS.names()}
    rows = []
    for name, entry in plugins.CURRICULA.entries().items():
        cls = plugins.CURRICULA.get(name)
        rows.append({"name": name, "package": entry.package, "class": entry.target, "sections": list(cls.sections),
                     "score_key": cls.score_key, "scores": list(cls.accepted_scores),
                     "envs": [env for env, env_cls in env_classes.items() if curricula.unsupported(env_cls, cls) is None]})
    return rows
