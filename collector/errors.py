"""Errors the operator caused or the hardware raised: shown as one line, never as a traceback.

Kept free of numpy and the drivers: `localcal --help` imports it. The classes live in calib.errors (the
one base every layer can import); UserError is the historical name of InputError.
"""

from __future__ import annotations

from calib.errors import DataError, DeviceError, InputError, LocalcalError, one_line

__all__ = ["DataError", "DeviceError", "InputError", "LocalcalError", "UserError", "one_line"]

UserError = InputError  # bad input (file, option, value): the message names the file, line and column

