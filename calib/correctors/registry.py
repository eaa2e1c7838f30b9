"""THE registry of correctors: their names (in tables, `build/eval/correct --corrector`, the command
line's help) are its keys, in this order (the order of every report; "global" first, the reference and
the cap of the others' error models).

A new corrector is one module with a class implementing calib.correctors.base.Corrector and one line in
BUILTIN below ("name": "module:Class"), or `register(instance)` at run time (a plug-in, a test's toy).
Light on purpose: the names are known without importing the numerics (`localcal --help` stays fast);
a corrector's module is imported when it is first used."""

from __future__ import annotations

import importlib
from collections.abc import Iterator, Mapping
from typing import TYPE_CHECKING, cast

from calib.errors import InputError

if TYPE_CHECKING:
    from calib.correctors.base import Corrector

BUILTIN: dict[str, str] = {
    "global": "calib.correctors.global_cal:Global",
    "nearest-local": "calib.correctors.nearest_local:NearestLocal",
    "field-idw": "calib.correctors.field_idw:FieldIDW",
    "field": "calib.correctors.field_gp:FieldGP",
}
AUTO = "auto"  # not a corrector: the cross-validated choice among them (calib.correctors.auto)
ALL = "all"  # eval: every corrector
DEFAULT = "nearest-local"  # the paper's method: what a table without a corrector block holds
GLOBAL = "global"  # the reference: judged against, caps the error models, the fallback


class _Registry(Mapping[str, "Corrector"]):
    """name → corrector, in registration order; built-in ones instantiated on first use."""

    def __init__(self) -> None:
        self._where: dict[str, str] = dict(BUILTIN)
        self._made: dict[str, Corrector] = {}

    def __getitem__(self, name: str) -> Corrector:
        c = self._made.get(name)
        if c is None:
            mod, cls = self._where[name].split(":")
            c = self._made[name] = cast("Corrector", getattr(importlib.import_module(mod), cls)())
        return c

    def __iter__(self) -> Iterator[str]:
        return iter(self._where)

    def __len__(self) -> int:
        return len(self._where)

    def add(self, c: Corrector) -> None:
        self._where[c.name] = f"{type(c).__module__}:{type(c).__qualname__}"
        self._made[c.name] = c

    def remove(self, name: str) -> None:
        self._where.pop(name, None)
        self._made.pop(name, None)


REGISTRY = _Registry()


def names() -> tuple[str, ...]:
    """Every registered corrector, in registry order."""
    return tuple(REGISTRY)


def choices() -> tuple[str, ...]:
    """What --corrector accepts: every corrector and auto (eval: also all)."""
    return (*REGISTRY, AUTO)


def get(name: str) -> Corrector:
    """The corrector of that name; InputError naming the choices for any other."""
    if name not in REGISTRY:
        raise InputError(f"unknown corrector '{name}' (choose from {', '.join(choices())})")
    return REGISTRY[name]


def check_name(name: str, allow_all: bool = False) -> None:
    """Raise InputError unless name is a corrector, auto (or, allow_all, all)."""
    ok = (*choices(), ALL) if allow_all else choices()
    if name not in ok:
        raise InputError(f"unknown corrector '{name}' (choose from {', '.join(ok)})")


def register(c: Corrector) -> None:
    """Add a corrector after the built-in ones."""
    if c.name in REGISTRY or c.name in (AUTO, ALL):
        raise ValueError(f"corrector name '{c.name}' is taken")
    REGISTRY.add(c)


def unregister(name: str) -> None:
    """Remove a corrector added by register (built-in ones stay)."""
    if name in BUILTIN:
        raise ValueError(f"'{name}' is a built-in corrector")
    REGISTRY.remove(name)
