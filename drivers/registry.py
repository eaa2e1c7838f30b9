"""Open a robot or a tracker by URL, so the CLI and the campaign engine never name a backend class.

Robots:   fake | fake://[?cell=CONFIG.toml&state=STATE_FILE]   in-process FakeRobot on a Cell
          ur://HOST[:key=value,...]                          drivers.ur_backend.URRobot (ur-rtde extra);
                                                             IPv6: ur://[::1][:key=value,...]
Trackers: fake | fake://[?cell=...&state=...]                in-process FakeTracker on a Cell
          serial:PORT_OR_URL[?baud=B&timeout_s=T&retries=R]  SerialTracker (serial:/dev/ttyUSB0,
                                                             serial:socket://127.0.0.1:7000, serial:spy://...)
          fake-serial[://?cell=...]                          SerialTracker on the in-process emulator
          tpi://HOST[:PORT][?options]                        drivers.tpi.client.TpiTracker (Leica emScon TPI)

The fakes of one process share one Cell per (config, state) pair, so `open_robot("fake")` and
`open_tracker("fake")` see the same arm; with `state=FILE` separate processes do too. A UR host outside
127.0.0.0/8 is a real robot: it is opened for motion only when a confirmation callback returned True
(read_only=True, for status, needs none). A UR checks moves against the joint limits of `model` when one
is given, else +-360 deg; `robot.limits_source` says which.
"""

from __future__ import annotations

import importlib.util
import ipaddress
import logging
import threading
from collections.abc import Callable
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import numpy as np
from numpy.typing import ArrayLike

from calib.kinematics import RobotModel
from drivers.base import DriverError, MotionLimits, Robot, Tracker
from drivers.fake import FakeRobot, FakeTracker
from drivers.guard import JointEnvelope
from drivers.sim.cell import Cell, CellConfig

ROBOT_SCHEMES = ("fake", "fake://", "ur://HOST")
TRACKER_SCHEMES = ("fake", "fake://", "serial:PORT_OR_URL", "fake-serial", "tpi://HOST[:PORT]")
UR_EXTRA_MISSING = "the ur-rtde extra is not installed: pip install 'localcal[ur]'"
# URRobot settings a ur:// URL may give; limits, envelope and the like come only from code
UR_URL_OPTIONS = ("frequency", "reconnect_timeout_s", "arrive_tol_rad", "connect_timeout_s")
# accepted ranges: a tolerance of 10 rad would call any position "arrived", a 0 s timeout never connects
UR_OPTION_RANGES = {
    "frequency": (1.0, 500.0),  # Hz; -1 = the client's default (500 e-Series, 125 CB3)
    "reconnect_timeout_s": (0.0, 120.0),
    "arrive_tol_rad": (1e-5, 0.01),  # 0.01 rad = 0.57 deg
    "connect_timeout_s": (0.5, 120.0),
}
# SerialTracker settings a serial: URL may give after '?', with their ranges
SERIAL_OPTIONS = {"baud": (int, 50, 4_000_000), "timeout_s": (float, 0.05, 60.0), "retries": (int, 0, 20)}
UR_DEFAULT_LIMITS = "UR default +-360 deg joint limits (no robot model given)"
log = logging.getLogger("localcal.registry")

_cells: dict[tuple[str, str], Cell] = {}
_cells_lock = threading.Lock()
_n_bound = 0  # emulators bound to simtracker://fake-serial-N


def shared_cell(config: str | Path | None = None, state: str | Path | None = None) -> Cell:
    """The process-wide Cell for a config file and state file (None = the default cell, in memory)."""
    key = (str(Path(config).resolve()) if config else "", str(Path(state).resolve()) if state else "")
    with _cells_lock:
        if key not in _cells:
            _cells[key] = Cell(CellConfig.load(config), shared_state=state)
        return _cells[key]


def _fake_cell(url: str, cell: Cell | None) -> Cell:
    """The cell a fake:// URL names (its ?cell= and ?state= options), or the given one."""
    query = parse_qs(urlsplit(url).query) if "?" in url else {}
    unknown = set(query) - {"cell", "state"}
    if unknown:
        raise DriverError(f"unknown option(s) {', '.join(sorted(unknown))} in '{url}' (known: cell, state)")
    if cell is not None:
        if query:
            raise DriverError(f"'{url}': give either a cell object or ?cell=/?state= options, not both")
        return cell
    return shared_cell(query.get("cell", [None])[0], query.get("state", [None])[0])


def _is_fake(url: str, scheme: str = "fake") -> bool:
    return url == scheme or url.startswith(scheme + "://")


def is_loopback(host: str) -> bool:
    """True for localhost and 127.0.0.0/8 (and ::1): the loopback UR controller, never a real arm."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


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


def parse_ur_url(url: str) -> tuple[str, dict[str, object]]:
    """'ur://HOST[:key=value,...]' or 'ur://[IPv6][:...]' -> (host, options): keys from UR_URL_OPTIONS,
    numbers within UR_OPTION_RANGES."""
    host, opts = _split_host(url, url[len("ur://") :])
    if not host:
        raise DriverError(f"'{url}' has no host: use ur://HOST, e.g. ur://192.168.1.10")
    options: dict[str, object] = {}
    for item in filter(None, opts.split(",")):
        key, eq, value = item.partition("=")
        if not eq or not key:
            raise DriverError(f"bad option '{item}' in '{url}': use key=value")
        if key not in UR_URL_OPTIONS:
            raise DriverError(f"unknown option '{key}' in '{url}' (known: {', '.join(UR_URL_OPTIONS)})")
        number = _number(value)
        if not isinstance(number, (int, float)) or not np.isfinite(number):
            raise DriverError(f"option {key}={value} in '{url}' is not a number")
        lo, hi = UR_OPTION_RANGES[key]
        if not (lo <= number <= hi or (key == "frequency" and number == -1)):
            extra = " or -1 (default)" if key == "frequency" else ""
            raise DriverError(f"option {key}={value} in '{url}' is outside [{lo:g}, {hi:g}]{extra}")
        options[key] = number
    return host, options


def parse_serial_url(url: str) -> tuple[str, dict[str, float]]:
    """'serial:PORT[?baud=B&timeout_s=T&retries=R]' -> (port, SerialTracker options), range-checked.

    Other query keys stay on the port when it is a pyserial URL (spy://...?file=..., socket://...?logging=...),
    and are an error on a device path.
    """
    port, _, query = url[len("serial:") :].partition("?")
    if not port:
        raise DriverError("'serial:' needs a port or URL, e.g. serial:/dev/ttyUSB0 or serial:socket://HOST:PORT")
    options: dict[str, float] = {}
    rest: list[str] = []
    for item in filter(None, query.split("&")):
        key, eq, value = item.partition("=")
        if key not in SERIAL_OPTIONS:
            if "://" in port:
                rest.append(item)
                continue
            known = ", ".join(SERIAL_OPTIONS)
            raise DriverError(f"unknown option '{key}' in '{url}' (known: {known})")
        kind, lo, hi = SERIAL_OPTIONS[key]
        try:
            number = kind(value)
        except ValueError:
            what = "an integer" if kind is int else "a number"
            raise DriverError(f"option {key}={value} in '{url}' is not {what}") from None
        if not (eq and lo <= number <= hi):
            raise DriverError(f"option {key}={value} in '{url}' is outside [{lo:g}, {hi:g}]")
        options[key] = number
    return port + ("?" + "&".join(rest) if rest else ""), options


def _number(text: str) -> object:
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def open_robot(
    url: str,
    *,
    limits: MotionLimits | None = None,
    envelope: JointEnvelope | tuple[ArrayLike, ArrayLike] | None = None,
    cell: Cell | None = None,
    confirm: Callable[[str], bool] | None = None,
    model: str | None = None,
    read_only: bool = False,
) -> Robot:
    """A robot backend for `url` (not yet connected: use it as a context manager).

    confirm: callable(host) -> bool, asked before a real (non-loopback) robot is opened for motion.
    model: robot model (name or URDF) whose joint limits and names apply when `limits` is not given;
    without either a UR uses +-360 deg. The robot's `limits_source` says which limits it checks.
    read_only: status and joints only (UR: no control script uploaded), so no confirmation is asked.
    """
    url = url.strip()
    if _is_fake(url):
        robot = FakeRobot(_fake_cell(url, cell), limits=limits, envelope=envelope)
        if model is not None and RobotModel.load(model).name != robot.cell.model.name:
            raise DriverError(
                f"--model {model} does not match the fake cell's robot ({robot.cell.model.name})")
        robot.url = url
        return robot
    if url.startswith("ur://"):
        host, options = parse_ur_url(url)
        if not read_only and not is_loopback(host) and not (callable(confirm) and confirm(host) is True):
            raise DriverError(f"refusing to drive a real robot at {host} without confirmation")
        if any(importlib.util.find_spec(m) is None for m in ("rtde_control", "rtde_receive")):
            raise DriverError(UR_EXTRA_MISSING)
        try:
            from drivers.ur_backend import URRobot
        except ImportError as exc:
            if "rtde" in str(exc):
                raise DriverError(UR_EXTRA_MISSING) from None
            raise
        source, names = "caller's limits", None
        if model is not None:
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
        log.info("ur://%s: checking moves against %s", host, source)
        return URRobot(host, limits=limits, envelope=JointEnvelope.of(envelope), joint_names=names,
                       read_only=read_only, limits_source=source, **options)
    raise DriverError(f"unknown robot URL '{url}': use one of {', '.join(ROBOT_SCHEMES)}")


def open_tracker(url: str, *, cell: Cell | None = None) -> Tracker:
    """A tracker backend for `url` (not yet connected: use it as a context manager)."""
    url = url.strip()
    if _is_fake(url, "fake-serial"):
        return _fake_serial(url, cell)
    if _is_fake(url):
        tracker = FakeTracker(_fake_cell(url, cell))
        tracker.url = url
        return tracker
    if url.startswith("serial:"):
        port, options = parse_serial_url(url)
        from drivers.serial_tracker import SerialTracker

        tracker = SerialTracker(port, baudrate=int(options.get("baud", 115200)),
                                timeout_s=float(options.get("timeout_s", 1.0)),
                                retries=int(options.get("retries", 3)))
        tracker.url = url
        return tracker
    if url.startswith("tpi://"):
        from drivers.tpi.client import TpiTracker

        return TpiTracker.from_url(url)
    raise DriverError(f"unknown tracker URL '{url}': use one of {', '.join(TRACKER_SCHEMES)}")


def _fake_serial(url: str, cell: Cell | None) -> Tracker:
    """SerialTracker talking to the tracker emulator through its in-process pyserial URL handler."""
    from drivers.serial_tracker import SerialTracker
    from drivers.sim import tracker_emulator

    the_cell = _fake_cell(url.replace("fake-serial", "fake", 1), cell)
    with _cells_lock:
        global _n_bound
        _n_bound += 1
        name = f"fake-serial-{_n_bound}"
    tracker = SerialTracker(tracker_emulator.bind(name, tracker_emulator.TrackerEmulator(the_cell)))
    tracker.url = url
    return tracker
