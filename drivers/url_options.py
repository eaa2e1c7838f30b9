"""The one URL grammar of drivers/: host, port and typed options: strict, one-line DriverErrors.

Each backend module (drivers.registry's scheme table) declares its options as a table of Number, Choice
and Text and parses its URL with these functions, so every scheme refuses the same things the same way:
  * numbers are plain ASCII decimals ('10', '-1', '0.5', '2e-3'), finite and in the option's range: int()
    and float() would also take '1_0' (= 10), Arabic-Indic or full-width digits, 'nan', 'inf' and '1e999'
    (= inf); an integer option takes no '1.0' and no '1e3';
  * an empty value, an item without '=', an option given twice, and an unknown option (the message names
    the known ones) are errors.
The number grammar is calib.number_text, shared with collector.formats.numbers (the parser of files and
CLI options); the option names carry their units (timeout_s, temperature_c, ...), as every field does.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from ipaddress import IPv6Address
from urllib.parse import unquote

from calib.number_text import NUMBER, is_integer
from drivers.base import DriverError

OptionValue = int | float | str


@dataclass(frozen=True)
class Number:
    """A numeric option: int or float, within [lo, hi] (plus the `special` values, e.g. -1 = default)."""

    kind: type[int] | type[float]
    lo: float
    hi: float
    special: tuple[float, ...] = ()
    special_note: str = ""  # what the special values mean, for the out-of-range message

    def parse(self, text: str) -> int | float:
        """text as self.kind; ValueError saying why when it is not a plain number in range."""
        if self.kind is int and not is_integer(text):
            raise ValueError("is not an integer (plain ASCII digits)")
        if not NUMBER.match(text):
            raise ValueError("is not a number (a plain finite decimal, e.g. 2.5)")
        if self.kind is int and len(text.lstrip("+-").lstrip("0")) > 18:  # int() refuses 4300+ digits itself
            raise ValueError(f"is outside [{self.lo:g}, {self.hi:g}]")
        number: int | float = int(text) if self.kind is int else float(text)
        if not math.isfinite(number):
            raise ValueError("is not a number (beyond a 64-bit float)")
        if not (self.lo <= number <= self.hi or number in self.special):
            note = f" or {self.special_note}" if self.special_note else ""
            raise ValueError(f"is outside [{self.lo:g}, {self.hi:g}]{note}")
        return number


@dataclass(frozen=True)
class Choice:
    """A word option: one of `values` (e.g. an enum's values)."""

    values: tuple[str, ...]

    def parse(self, text: str) -> str:
        if text not in self.values:
            raise ValueError(f"is not one of {', '.join(self.values)}")
        return text

    def usage(self, key: str) -> str:
        return " or ".join(f"{key}={v}" for v in self.values)


@dataclass(frozen=True)
class Text:
    """A free text option (a file path), percent-decoded as in any URL query."""

    def parse(self, text: str) -> str:
        return unquote(text)


Spec = Mapping[str, Number | Choice | Text]


def split_scheme(url: str, scheme: str, sep: str = "://") -> str:
    """What follows 'scheme://' (or 'scheme:' with sep=':'); DriverError when url is of another scheme."""
    prefix = scheme + sep
    if not url.startswith(prefix):
        raise DriverError(f"'{url}' is not a {prefix} URL")
    return url[len(prefix):]


def split_host(url: str, rest: str, example: str) -> tuple[str, str]:
    """'HOST...' or '[IPv6]...' (rest: what follows the scheme in url) -> (host, the rest from the first
    ':', '?' or '/'); a host is required. example: a URL of the scheme for the message."""
    if rest.startswith("["):
        host, bracket, tail = rest[1:].partition("]")
        if not bracket or (tail and tail[0] not in ":?/"):
            prefix = url[: len(url) - len(rest)]
            raise DriverError(f"'{url}': write an IPv6 address in brackets, e.g. {prefix}[fd00::10]")
        try:
            IPv6Address(host)
        except ValueError:
            raise DriverError(f"'{url}': '{host}' is not an IPv6 address") from None
        return host, tail
    match = re.match(r"[^:?/]*", rest)
    host = match.group(0) if match else ""
    if not host:
        raise DriverError(f"'{url}' has no host: use e.g. {example}")
    return host, rest[len(host):]


def parse_port(url: str, text: str) -> int:
    """A TCP port: a plain integer 1..65535."""
    try:
        return int(Number(int, 1, 65535).parse(text))
    except ValueError:
        raise DriverError(f"'{url}': the port must be a number 1..65535, not '{text}'") from None


def split_items(url: str, text: str, sep: str) -> list[tuple[str, str]]:
    """'k=v<sep>k=v' -> [(k, v), ...], in order; empty items are skipped, an item without 'k=' refused."""
    pairs = []
    for item in filter(None, text.split(sep)):
        key, eq, value = item.partition("=")
        if not eq or not key:
            raise DriverError(f"bad option '{item}' in '{url}': use key=value")
        pairs.append((key, value))
    return pairs


def parse_options(url: str, pairs: Iterable[tuple[str, str]], spec: Spec,
                  passthrough: bool = False) -> tuple[dict[str, OptionValue], list[tuple[str, str]]]:
    """(options by name, parsed with spec; the pairs of no option in spec).

    Unknown keys are refused naming the known ones, unless passthrough (they go to the second list, for a
    layer below, e.g. pyserial's own URL options). An option given twice or empty is refused.
    """
    options: dict[str, OptionValue] = {}
    rest: list[tuple[str, str]] = []
    for key, value in pairs:
        option = spec.get(key)
        if option is None:
            if passthrough:
                rest.append((key, value))
                continue
            raise DriverError(f"unknown option '{key}' in '{url}' (known: {', '.join(spec) or 'none'})")
        if key in options:
            raise DriverError(f"option {key} is given twice in '{url}'")
        if not value:
            raise DriverError(f"option {key} in '{url}' has no value: use {key}=VALUE")
        try:
            options[key] = option.parse(value)
        except ValueError as exc:
            why = f": use {option.usage(key)}" if isinstance(option, Choice) else f" {exc}"
            raise DriverError(f"option {key}={value} in '{url}'{why}") from None
    return options, rest
