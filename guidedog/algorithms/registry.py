"""The algorithm registry: a name -> its config class, its parts' builder and its training family.

Recipes, the CLI and the comparison study find algorithms by name. A new algorithm is a new file in
``guidedog/algorithms/`` (imported automatically) or any installed package exposing an entry point in the
``guidedog.algorithms`` group, calling :func:`register`; no library file changes.
"""

from __future__ import annotations

import difflib
from collections.abc import Callable
from dataclasses import dataclass

FAMILIES = ("off_policy", "on_policy")


class UnknownAlgorithmError(KeyError, ValueError):
    """A name no registered algorithm has (a ``ValueError`` too, so commands report it in one line)."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


@dataclass(frozen=True)
class Algorithm:
    """``build(config, env) -> parts`` makes the modules and losses for an env; ``family`` picks the loop.

    Off-policy parts are :class:`guidedog.algorithms.parts.OffPolicyParts`, on-policy ones
    :class:`guidedog.algorithms.parts.OnPolicyParts`. ``transforms(config, layout)`` returns the TorchRL
    transforms the algorithm needs on its env (reward scheme, grid state, ...).
    """

    name: str
    config_cls: type
    build: Callable
    transforms: Callable
    family: str
    description: str = ""

    def __post_init__(self):
        if self.family not in FAMILIES:
            raise ValueError(f"algorithm {self.name!r}: family must be one of {FAMILIES}, got {self.family!r}")

    def default_config(self, **overrides):
        return self.config_cls(algorithm=self.name, **overrides)


_REGISTRY: dict[str, Algorithm] = {}


def register(algorithm: Algorithm, replace: bool = False) -> Algorithm:
    if algorithm.name in _REGISTRY and not replace and _REGISTRY[algorithm.name] is not algorithm:
        raise ValueError(f"algorithm {algorithm.name!r} is already registered (pass replace=True to override)")
    _REGISTRY[algorithm.name] = algorithm
    return algorithm


def _discover() -> None:
    import importlib
    import pkgutil
    from importlib.metadata import entry_points

    import guidedog.algorithms as package

    for info in pkgutil.iter_modules(package.__path__):
        if info.name not in ("registry", "parts"):
            importlib.import_module(f"guidedog.algorithms.{info.name}")
    for ep in entry_points(group="guidedog.algorithms"):
        ep.load()


def get_algorithm(name: str) -> Algorithm:
    _discover()
    if name not in _REGISTRY:
        close = difflib.get_close_matches(name, _REGISTRY, n=3)
        hint = f"; did you mean {', '.join(close)}?" if close else ""
        raise UnknownAlgorithmError(f"unknown algorithm {name!r}{hint}; registered: {', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[name]


def available() -> list[str]:
    _discover()
    return sorted(_REGISTRY)
