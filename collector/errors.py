"""Errors the operator caused or the hardware raised: shown as one line, never as a traceback."""

from __future__ import annotations

from drivers.base import one_line

__all__ = ["UserError", "one_line"]


class UserError(Exception):
    """Bad input (file, option, value): the message names the file, line and column where it can."""


