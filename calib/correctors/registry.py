"""THE registry of correctors: their names (in tables, `build/eval/correct --corrector` and the typer
choices) are its keys, in this order (the order of every report; "global" first, the reference and the
cap of the others' error models). A new corrector is one module implementing base.Corrector and one
line below (or `register` at run time, e.g. a test's toy corrector)."""

from __future__ import annotations

from calib.correctors import auto
from calib.correctors.base import Corrector
from calib.correctors.field_gp import FieldGP
from calib.correctors.field_idw import FieldIDW
from calib.correctors.global_cal import Global
from calib.correctors.nearest_local import NearestLocal
from calib.errors import InputError

REGISTRY: dict[str, Corrector] = {c.name: c for c in (
    Global(),
    NearestLocal(),
    FieldIDW(),
    FieldGP(),
)}
AUTO = auto.NAME
ALL = "all"  # eval: every corrector
DEFAULT = "nearest-local"  # the paper's method: what a table without a corrector block holds
GLOBAL = "global"  # the reference: judged against, caps the error models, the fallback


def names() -> tuple[str, ...]:
    """Every registered corrector, in registry order."""
    return tuple(REGISTRY)


def choices() -> tuple[str, ...]:
    """What --corrector accepts: every corrector and auto (eval: also all)."""
    return (*REGISTRY, AUTO)


def get(name: str) -> Corrector:
    try:
        return REGISTRY[name]
    except KeyError:
        raise InputError(f"unknown corrector '{name}' (choose from {', '.join(choices())})") from None


def check_name(name: str, allow_all: bool = False) -> None:
    """Raise InputError unless name is a corrector, auto (or, allow_all, all)."""
    ok = (*choices(), ALL) if allow_all else choices()
    if name not in ok:
        raise InputError(f"unknown corrector '{name}' (choose from {', '.join(ok)})")


def register(c: Corrector) -> None:
    """Add a corrector (a plug-in, a test's toy) after the built-in ones."""
    if c.name in REGISTRY or c.name in (AUTO, ALL):
        raise ValueError(f"corrector name '{c.name}' is taken")
    REGISTRY[c.name] = c


def unregister(name: str) -> None:
    """Remove a corrector added by register (built-in ones stay)."""
    if name in _BUILTIN:
        raise ValueError(f"'{name}' is a built-in corrector")
    REGISTRY.pop(name, None)


_BUILTIN = frozenset(REGISTRY)
