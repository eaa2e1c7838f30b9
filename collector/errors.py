"""Errors the operator caused or the hardware raised: shown as one line, never as a traceback."""

from __future__ import annotations


class UserError(Exception):
    """Bad input (file, option, value): the message names the file, line and column where it can."""


def one_line(exc: BaseException) -> str:
    """The exception's message folded to one line (its class name when it has no message)."""
    return " ".join(str(exc).split()) or type(exc).__name__
