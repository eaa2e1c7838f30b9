"""The grammar of a number written as text, shared by every input layer (files, options, device URLs).

Python's float() also takes '4_5.1' (= 45.1), Arabic-Indic or full-width digits, 'nan', 'inf' and '1e309'
(= inf); int() takes '1_0'. None of these is a measured value. collector.formats.numbers and
drivers.url_options wrap these rules in their own error types (drivers/ cannot import collector/).
"""

from __future__ import annotations

import math
import re

NUMBER = re.compile(r"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?\Z")
INTEGER = re.compile(r"[+-]?[0-9]+\Z")
_NONFINITE = re.compile(r"[+-]?(?:nan|inf|infinity)\Z", re.IGNORECASE)


def number_problem(text: str) -> str:
    """'' when text (stripped by the caller) is a plain finite decimal, else why it is not a number."""
    if not NUMBER.match(text):
        return "is not a finite number" if _NONFINITE.match(text) else "is not a number"
    if not math.isfinite(float(text)):
        return "is not a finite number (beyond a 64-bit float)"
    return ""


def is_integer(text: str) -> bool:
    """text is plain ASCII digits with an optional sign (no '1_0', no '1.0', no '1e3')."""
    return bool(INTEGER.match(text))
