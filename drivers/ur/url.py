"""Scheme `ur` (drivers.registry): ur://HOST[:key=value,...], or ur://[IPv6][:key=value,...].

Options (URRobot settings; limits, envelope and the like come only from code): frequency (Hz, 1..500, or -1
for the client's default: 500 e-Series, 125 CB3), reconnect_timeout_s, arrive_tol_rad, connect_timeout_s;
plain numbers only, each once (drivers.url_options).
A host outside 127.0.0.0/8 is a real robot: it is opened for motion only when a confirmation callback
returned True (read_only=True, for status, needs none). Moves are checked against the joint limits of
`model` when one is given, else +-360 deg; `robot.limits_source` says which.
"""

from __future__ import annotations

import importlib.util
import logging
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Literal, TypedDict, TypeGuard

import numpy as np
from numpy.typing import ArrayLike

from drivers.base import DriverError, MotionLimits
from drivers.guard import JointEnvelope, is_loopback
from drivers.url_options import Number, parse_options, split_host, split_items, split_scheme

if TYPE_CHECKING:
    from drivers.ur.robot import URRobot

SCHEME = "ur"
UR_EXTRA_MISSING = "the ur-rtde extra is not installed: pip install 'localcal[ur]'"


class UROptions(TypedDict, total=False):
    """The URRobot keyword arguments a ur:// URL gives (OPTIONS)."""

    frequency: float
    reconnect_timeout_s: float
    arrive_tol_rad: float
    connect_timeout_s: float


Option = Literal["frequency", "reconnect_timeout_s", "arrive_tol_rad", "connect_timeout_s"]
# URRobot settings a ur:// URL may give, with their ranges (limits, envelope and the like come only from
# code): a tolerance of 10 rad would call any position "arrived", a 0 s timeout never connects
OPTIONS: dict[str, Number] = {  # keys: Option
    "frequency": Number(float, 1.0, 500.0, special=(-1.0,), special_note="-1 (default)"),  # Hz
    "reconnect_timeout_s": Number(float, 0.0, 120.0),
    "arrive_tol_rad": Number(float, 1e-5, 0.01),  # 0.01 rad = 0.57 deg
    "connect_timeout_s": Number(float, 0.5, 120.0),
}
UR_DEFAULT_LIMITS = "UR default +-360 deg joint limits (no robot model given)"
log = logging.getLogger("localcal.registry")


def parse_url(url: str) -> tuple[str, UROptions]:
    """'ur://HOST[:key=value,...]' or 'ur://[IPv6][:...]' -> (host, options): keys from OPTIONS, plain
    numbers within their ranges (drivers.url_options)."""
    host, tail = split_host(url, split_scheme(url, SCHEME), "ur://192.168.1.10")
    if tail and not tail.startswith(":"):
        raise DriverError(f"'{url}': options follow the host after ':', e.g. ur://HOST:frequency=125")
    parsed, _ = parse_options(url, split_items(url, tail[1:], ","), OPTIONS)
    options: UROptions = {}
    for key, value in parsed.items():
        if _is_option(key):  # every key of OPTIONS is
            options[key] = float(value)
    return host, options


def _is_option(key: str) -> TypeGuard[Option]:
    return key in OPTIONS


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
