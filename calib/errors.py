"""The one error base of localcal: what the command line shows as one line instead of a traceback.

Here in calib/ (which imports nothing of the project) so that calib/, drivers/ and collector/ all raise
the same classes without an import cycle. Anything else that escapes a command is a bug.
"""

from __future__ import annotations

__all__ = ["DataError", "DeviceError", "InputError", "LocalcalError", "one_line"]


class LocalcalError(Exception):
    """A failure the user can act on; its message is one line and says what to do."""


class InputError(LocalcalError, ValueError):
    """The user's input is wrong (file, option, value): the message names the file, line, option."""


class DataError(LocalcalError, ValueError):
    """The data cannot give a result (degenerate geometry, too few poses, no pairs): the input is well
    formed but says too little."""


class DeviceError(LocalcalError, RuntimeError):
    """A device fault (robot, tracker, link): an expected event, what was measured is kept."""


def one_line(exc: BaseException | str) -> str:
    """An exception's message (or a text) folded to one line; an exception's class name when it has no
    message. The one folding of the project (collector.errors and drivers.base re-export it)."""
    text = " ".join(str(exc).split())
    return text or (type(exc).__name__ if isinstance(exc, BaseException) else "")
