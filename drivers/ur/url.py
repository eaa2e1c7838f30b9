"""Scheme `ur` (drivers.registry): ur://HOST[:key=value,...], or ur://[IPv6][:key=value,...].

Options (URRobot settings; limits, envelope and the like come only from code): frequency (Hz, 1..500, or -1
for the client's default: 500 e-Series, 125 CB3), reconnect_timeout_s, arrive_tol_rad, connect_timeout_s.
A host outside 127.0.0.0/8 is a real robot: it is opened for motion only when a confirmation callback
returned True (read_only=True, for status, needs none). Moves are checked against the joint limits of
`model` when one is given, else +-360 deg; `robot.limits_source` says which.
"""

from __future__ import annotations

import importlib.util
import ipaddress
import logging
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Literal, TypedDict, TypeGuard, get_args

import numpy as np
from numpy.typing import ArrayLike

from drivers.base import DriverError, MotionLimits
from drivers.guard import JointEnvelope, is_loopback

if TYPE_CHECKING:
    from drivers.ur.robot import URRobot

SCHEME = "ur"
UR_EXTRA_MISSING = "the ur-rtde extra is not installed: pip install 'localcal[ur]'"
# URRobot settings a ur:// URL may give
Option = Literal["frequency", "reconnect_timeout_s", "arrive_tol_rad", "connect_timeout_s"]
OPTIONS: tuple[Option, ...] = get_args(Option)


class UROptions(TypedDict, total=False):
    """The URRobot keyword arguments a ur:// URL gives (OPTIONS), checked against OPTION_RANGES."""

    frequency: float
    reconnect_timeout_s: float
    arrive_tol_rad: float
    connect_timeout_s: float


# accepted ranges: a tolerance of 10 rad would call any position "arrived", a 0 s timeout never connects
OPTION_RANGES = {
    "frequency": (1.0, 500.0),  # Hz; -1 = the client's default (500 e-Series, 125 CB3)
    "reconnect_timeout_s": (0.0, 120.0),
    "arrive_tol_rad": (1e-5, 0.01),  # 0.01 rad = 0.57 deg
    "connect_timeout_s": (0.5, 120.0),
}
UR_DEFAULT_LIMITS = "UR default +-360 deg joint limits (no robot model given)"
log = logging.getLogger("localcal.registry")


def _split_host(url: str, rest: str) -> tuple[str, str]:
    """'HOST:opts' or '[IPv6]:opts' -> (host, opts)."""
    if rest.startswith("["):
        host, bracket, tail = rest[1:].partition("]")
        if not bracket or (tail and not tail.startswith(":")):
            raise DriverError(f"'{url}': write an IPv6 address in brackets, e.g. ur://[fd00::10]")
        try:
            ipaddress.IPv6Address(host)
        except ValueError:
            raise DriverError(f"'{url}': '{host}' is not an IPv6 address") from None
        return host, tail[1:]
    host, _, opts = rest.partition(":")
    return host, opts


def _is_option(key: str) -> TypeGuard[Option]:
    return key in OPTIONS


def _number(text: str) -> object:
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def parse_url(url: str) -> tuple[str, UROptions]:
    """'ur://HOST[:key=value,...]' or 'ur://[IPv6][:...]' -> (host, options): keys from OPTIONS, numbers
    within OPTION_RANGES."""
    host, opts = _split_host(url, url[len("ur://") :])
    if not host:
        raise DriverError(f"'{url}' has no host: use ur://HOST, e.g. ur://192.168.1.10")
    options: UROptions = {}
    for item in filter(None, opts.split(",")):
        key, eq, value = item.partition("=")
        if not eq or not key:
            raise DriverError(f"bad option '{item}' in '{url}': use key=value")
        if not _is_option(key):
            raise DriverError(f"unknown option '{key}' in '{url}' (known: {', '.join(OPTIONS)})")
        number = _number(value)
        if not isinstance(number, (int, float)) or not np.isfinite(number):
            raise DriverError(f"option {key}={value} in '{url}' is not a number")
        lo, hi = OPTION_RANGES[key]
        if not (lo <= number <= hi or (key == "frequency" and number == -1)):
            extra = " or -1 (default)" if key == "frequency" else ""
            raise DriverError(f"option {key}={value} in '{url}' is outside [{lo:g}, {hi:g}]{extra}")
        options[key] = number
    return host, options


def _limits(model: str | None,
            limits: MotionLimits | None) -> tuple[MotionLimits, str, tuple[str, ...] | None]:
    """(limits, where they came from, joint names): the caller's, else the model's, else +-360 deg."""
    source, names = "caller's limits", None
    if model is not None:
        from calib.kinematics import RobotModel

        m = RobotModel.load(model)
        if m.n_joints != 6:
            raise DriverError(f"--model {model} has {m.n_joints} joints; a UR arm has 6")
        names = m.joint_names
        if limits is None:  # the model's joint limits with the default speed/accel caps
            limits = MotionLimits(m.lower_rad.copy(), m.upper_rad.copy())
            source = f"{m.name} model joint limits"
    if limits is None:  # every UR joint turns +-360 deg; the default speed/accel caps apply
        limits = MotionLimits(np.radians(np.full(6, -360.0)), np.radians(np.full(6, 360.0)))
        source = UR_DEFAULT_LIMITS
    return limits, source, names


def open_robot(
    url: str,
    *,
    limits: MotionLimits | None = None,
    envelope: JointEnvelope | tuple[ArrayLike, ArrayLike] | None = None,
    confirm: Callable[[str], bool] | None = None,
    model: str | None = None,
    read_only: bool = False,
    **_context: Any,
) -> URRobot:
    """drivers.registry's entry: a URRobot for the URL (not yet connected), after the confirmation a real
    arm needs and a check that the ur-rtde extra is installed."""
    host, options = parse_url(url)
    if not read_only and not is_loopback(host) and not (callable(confirm) and confirm(host) is True):
        raise DriverError(f"refusing to drive a real robot at {host} without confirmation")
    if any(importlib.util.find_spec(m) is None for m in ("rtde_control", "rtde_receive")):
        raise DriverError(UR_EXTRA_MISSING)
    try:
        from drivers.ur.robot import URRobot
    except ImportError as exc:
        if (exc.name or "").startswith("rtde"):
            raise DriverError(UR_EXTRA_MISSING) from None
        raise
    limits, source, names = _limits(model, limits)
    log.info("ur://%s: checking moves against %s", host, source)
    return URRobot(host, limits=limits, envelope=JointEnvelope.of(envelope), joint_names=names,
                   read_only=read_only, limits_source=source, **options)
