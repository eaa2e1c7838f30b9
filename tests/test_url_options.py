"""Every scheme of drivers.registry refuses the same bad URL options the same way (drivers.url_options):
plain ASCII decimals only, finite, in range, each option once, unknown ones named with the known ones."""

from __future__ import annotations

import re

import pytest

from drivers.base import DriverError
from drivers.registry import open_robot, open_tracker
from drivers.serial_tracker import parse_url as parse_serial_url
from drivers.tpi.client import parse_tpi_url
from drivers.ur.url import parse_url as parse_ur_url
from drivers.url_options import Number

# scheme -> (open, URL before the options, separator between options, a float option, an int option)
SCHEMES = {
    "ur": (open_robot, "ur://127.0.0.1:", ",", "connect_timeout_s", None),
    "serial": (open_tracker, "serial:/dev/ttyUSB0?", "&", "timeout_s", "baud"),
    "serial-url": (open_tracker, "serial:socket://127.0.0.1:7000?", "&", "timeout_s", "retries"),
    "tpi": (open_tracker, "tpi://127.0.0.1:700?", "&", "timeout_s", "reflector"),
    "fake-robot": (open_robot, "fake://?", "&", None, None),
    "fake": (open_tracker, "fake://?", "&", None, None),
    "fake-serial": (open_tracker, "fake-serial://?", "&", None, None),
}
NUMBERS = [  # value -> why it is refused
    ("1_0", "is not a number"),  # float() would take it as 10
    ("\u0661\u0660", "is not a number"),  # Arabic-Indic 10: float() takes it
    ("nan", "is not a number"),
    ("inf", "is not a number"),
    ("-Infinity", "is not a number"),
    ("1e999", "beyond a 64-bit float"),  # float() gives inf
    ("0x10", "is not a number"),
    (" 1", "is not a number"),
]


def refused(scheme: str, options: str) -> str:
    """The one-line message with which the scheme's registry entry refuses a URL with these options."""
    open_, head, _, _, _ = SCHEMES[scheme]
    url = head + options
    with pytest.raises(DriverError) as err:
        open_(url)
    message = str(err.value)
    assert "\n" not in message and f"'{url}'" in message, message
    return message


@pytest.mark.parametrize("scheme", [s for s, v in SCHEMES.items() if v[3]])
@pytest.mark.parametrize("value, why", NUMBERS, ids=[v for v, _ in NUMBERS])
def test_numbers_are_plain_finite_decimals(scheme: str, value: str, why: str) -> None:
    key = SCHEMES[scheme][3]
    assert f"option {key}={value} in" in refused(scheme, f"{key}={value}")
    assert why in refused(scheme, f"{key}={value}")


@pytest.mark.parametrize("scheme", [s for s, v in SCHEMES.items() if v[4]])
@pytest.mark.parametrize("value", ["1_0", "\u0661\u0660", "1.0", "1e1", "nan", "9" * 5000])
def test_integers_are_plain_ascii_digits(scheme: str, value: str) -> None:
    key = SCHEMES[scheme][4]
    message = refused(scheme, f"{key}={value}")
    assert f"option {key}=" in message
    assert ("is not an integer" in message) != (value == "9" * 5000 and "is outside" in message)


@pytest.mark.parametrize("scheme", SCHEMES)
def test_empty_repeated_unknown_and_bare_options_are_refused(scheme: str) -> None:
    _, _, sep, key, _ = SCHEMES[scheme]
    key = key or "cell"
    assert f"option {key} in" in refused(scheme, f"{key}=") and "has no value" in refused(scheme, f"{key}=")
    assert f"option {key} is given twice" in refused(scheme, f"{key}=1{sep}{key}=1")
    if scheme != "serial-url":  # pyserial's own options pass through to it on a pyserial URL
        message = refused(scheme, "speed_mm_s=1")
        assert "unknown option 'speed_mm_s' in" in message and key in message.split("(known: ")[1]
    assert f"bad option '{key}'" in refused(scheme, key)


def test_valid_options_are_parsed_to_their_values() -> None:
    assert parse_ur_url("ur://[::1]:frequency=-1,connect_timeout_s=2e0") == (
        "::1", {"frequency": -1.0, "connect_timeout_s": 2.0})
    assert parse_serial_url("serial:socket://127.0.0.1:7?logging=debug&baud=+9600&timeout_s=.5") == (
        "socket://127.0.0.1:7?logging=debug", {"baud": 9600, "timeout_s": 0.5})
    host, port, options = parse_tpi_url("tpi://h:7000?mode=6dof&reflector=007&pressure_mbar=1013.25")
    assert (host, port, options) == ("h", 7000, {"mode": "6dof", "reflector": 7, "pressure_mbar": 1013.25})


@pytest.mark.parametrize("url, message", [
    ("tpi://h:70000", "the port must be a number 1..65535"),
    ("tpi://h:1_0", "the port must be a number 1..65535"),
    ("tpi://h/x", "use tpi://HOST[:PORT][?options]"),
    ("ur://h?frequency=125", "options follow the host after ':'"),
    ("fake://h", "a fake has no host"),
])
def test_what_follows_the_host_is_checked(url: str, message: str) -> None:
    with pytest.raises(DriverError, match=re.escape(message)):
        (open_robot if url.startswith("ur") else open_tracker)(url)


def test_special_values_are_allowed_beside_the_range() -> None:
    frequency = Number(float, 1.0, 500.0, special=(-1.0,), special_note="-1 (default)")
    assert frequency.parse("-1") == -1.0 and frequency.parse("500") == 500.0
    with pytest.raises(ValueError, match=r"outside \[1, 500\] or -1 \(default\)"):
        frequency.parse("-2")


def test_the_ur_option_names_agree_with_urrobot_keywords() -> None:
    import inspect
    from typing import get_args

    pytest.importorskip("rtde_control")
    from drivers.ur.robot import URRobot
    from drivers.ur.url import OPTIONS, Option, UROptions

    assert set(get_args(Option)) == set(OPTIONS) == set(UROptions.__annotations__)
    assert set(OPTIONS) <= set(inspect.signature(URRobot).parameters)
