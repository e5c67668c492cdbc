"""The registries of environments and curricula: the built-ins, and plug-ins of other packages that
declare Python entry points in the groups `sfl.envs` and `sfl.curricula` (see docs/extending.md):

    [project.entry-points."sfl.envs"]
    my-env = "my_package.env:MyEnv"

A name maps to a class; nothing is imported until a name is looked up (so `sfl --help` stays fast), and
each class is imported once. Two registrations of one name, an entry point that does not import, or a
class of the wrong kind or name is one SflError naming the package and the fix.
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.metadata

from sfl_cli.errors import SflError

BUILT_IN = "sfl-cli"  # the package the built-ins are listed under


@dataclasses.dataclass(frozen=True)
class Entry:
    name: str
    target: str  # "module:attribute"
    package: str  # the distribution that registers it (BUILT_IN for ours)


class Registry:
    """Names of one kind (`what`: "env" or "method") -> classes deriving from `base` ("module:Class")."""

    def __init__(self, group: str, what: str, base: str, built_in: dict[str, str]):
        self.group, self.what, self.base = group, what, base
        self.built_in = {name: Entry(name, target, BUILT_IN) for name, target in built_in.items()}
        self._entries: dict[str, Entry] | None = None
        self._classes: dict[str, type] = {}

    def reset(self) -> None:
        """Forget what was discovered (after installing a plug-in in this process, e.g. in tests)."""
        self._entries, self._classes = None, {}

    def entries(self) -> dict[str, Entry]:
        """Every registered name, the built-ins first; SflError if two registrations share a name."""
        if self._entries is None:
            entries = dict(self.built_in)
            for point in importlib.metadata.entry_points(group=self.group):
                package = point.dist.name if point.dist is not None else "an unknown package"
                if point.name in entries:
                    other = entries[point.name]
                    if (other.target, other.package) == (point.value, package):
                        continue  # the same distribution seen twice on sys.path
                    raise SflError(f"two packages register the {self.what} {point.name!r} ({self.group}): "
                                   f"{other.package} and {package}; uninstall one of them")
                entries[point.name] = Entry(point.name, point.value, package)
            self._entries = entries
        return self._entries

    def names(self) -> list[str]:
        return list(self.entries())

    def get(self, name: str) -> type:
        """The class registered as `name`; SflError for an unknown name or a plug-in that cannot be loaded."""
        if name in self._classes:
            return self._classes[name]
        entries = self.entries()
        if name not in entries:
            raise SflError(f"unknown {self.what} {name!r}; choose one of: {', '.join(entries)} (or install the "
                           f"package of the plug-in that provides it)")
        entry = entries[name]
        where = f"the {self.what} {name!r} of {entry.package} (entry point {entry.target!r} in {self.group})"
        module_name, _, attribute = entry.target.partition(":")
        try:
            cls = importlib.import_module(module_name)
            for part in attribute.split("."):
                cls = getattr(cls, part)
        except Exception as error:  # a plug-in's import may fail in any way: report it, in one line
            raise SflError(f"{where} cannot be loaded ({type(error).__name__}: {error}); reinstall or uninstall "
                           f"{entry.package}")
        base_module, _, base_name = self.base.partition(":")
        base = getattr(importlib.import_module(base_module), base_name)
        if not (isinstance(cls, type) and issubclass(cls, base)):
            raise SflError(f"{where} is not a subclass of {base.__module__}.{base.__name__}; fix the entry point")
        if getattr(cls, "name", None) != name:
            raise SflError(f"{where} is a class named {getattr(cls, 'name', None)!r}, not {name!r}; its `name` "
                           f"must be the entry point's name")
        self._classes[name] = cls
        return cls


ENVS = Registry("sfl.envs", "env", "sfl_cli.envs.base:Environment", {
    "minigrid": "sfl_cli.envs.minigrid:MinigridMaze",
    "jaxnav": "sfl_cli.envs.jaxnav:JaxNav",
    "jaxnav-multi": "sfl_cli.envs.jaxnav:JaxNavMulti",
    "xland": "sfl_cli.envs.xland:XLand",
})
CURRICULA = Registry("sfl.curricula", "method", "sfl_cli.curricula.base:Curriculum", {
    "dr": "sfl_cli.curricula.dr:DomainRandomisation",
    "sfl": "sfl_cli.curricula.sfl:SFL",
    "plr": "sfl_cli.curricula.plr:PLR",
    "robust-plr": "sfl_cli.curricula.plr:RobustPLR",
    "accel": "sfl_cli.curricula.accel:ACCEL",
    "robust-accel": "sfl_cli.curricula.accel:RobustACCEL",
    "perfect-regret": "sfl_cli.curricula.perfect_regret:PerfectRegret",
})


def reset() -> None:
    ENVS.reset()
    CURRICULA.reset()

