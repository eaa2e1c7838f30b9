"""Errors the operator caused or the hardware raised: shown as one line, never as a traceback.

Kept free of numpy and the drivers: `localcal --help` imports it.
"""

from __future__ import annotations

__all__ = ["UserError", "one_line"]


class UserError(Exception):
    """Bad input (file, option, value): the message names the file, line and column where it can."""


def one_line(exc: BaseException | str) -> str:
    """An exception's message folded to one line (its class name when it has no message)."""
    text = " ".join(str(exc).split())
    return text or (type(exc).__name__ if isinstance(exc, BaseException) else "")
