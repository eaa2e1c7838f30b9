"""Open a robot or a tracker by URL, so the CLI and the campaign engine never name a backend class.

Robots:   fake | fake://[?cell=CONFIG.toml&state=STATE_FILE]   in-process FakeRobot on a Cell
          ur://HOST[:key=value,...]                          drivers.ur_backend.URRobot (ur-rtde extra)
Trackers: fake | fake://[?cell=...&state=...]                in-process FakeTracker on a Cell
          serial:PORT_OR_URL                                 SerialTracker (serial:/dev/ttyUSB0,
                                                             serial:socket://127.0.0.1:7000, serial:spy://...)
          fake-serial[://?cell=...]                          SerialTracker on the in-process emulator

The fakes of one process share one Cell per (config, state) pair, so `open_robot("fake")` and
`open_tracker("fake")` see the same arm; with `state=FILE` separate processes do too. A UR host outside
127.0.0.0/8 is a real robot: it is opened only when a confirmation callback returned True.
"""

from __future__ import annotations

import importlib.util
import ipaddress
import threading
from collections.abc import Callable
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import numpy as np
from numpy.typing import ArrayLike

from drivers.base import DriverError, MotionLimits, Robot, Tracker
from drivers.guard import JointEnvelope
from drivers.sim.cell import Cell, CellConfig

ROBOT_SCHEMES = ("fake", "fake://", "ur://HOST")
TRACKER_SCHEMES = ("fake", "fake://", "serial:PORT_OR_URL", "fake-serial")
UR_EXTRA_MISSING = "the ur-rtde extra is not installed: pip install 'localcal[ur]'"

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


def parse_ur_url(url: str) -> tuple[str, dict[str, object]]:
    """'ur://HOST[:key=value,...]' -> (host, options); values become int/float when they parse as such."""
    rest = url[len("ur://") :]
    host, _, opts = rest.partition(":")
    if not host:
        raise DriverError(f"'{url}' has no host: use ur://HOST, e.g. ur://192.168.1.10")
    options: dict[str, object] = {}
    for item in filter(None, opts.split(",")):
        key, eq, value = item.partition("=")
        if not eq or not key:
            raise DriverError(f"bad option '{item}' in '{url}': use key=value")
        options[key] = _number(value)
    return host, options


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
) -> Robot:
    """A robot backend for `url` (not yet connected: use it as a context manager).

    confirm: callable(host) -> bool, asked before a real (non-loopback) robot is opened.
    """
    url = url.strip()
    if _is_fake(url):
        from drivers.fake import FakeRobot

        robot = FakeRobot(_fake_cell(url, cell), limits=limits, envelope=envelope)
        robot.url = url
        return robot
    if url.startswith("ur://"):
        host, options = parse_ur_url(url)
        if not is_loopback(host) and not (callable(confirm) and confirm(host) is True):
            raise DriverError(f"refusing to drive a real robot at {host} without confirmation")
        if any(importlib.util.find_spec(m) is None for m in ("rtde_control", "rtde_receive")):
            raise DriverError(UR_EXTRA_MISSING)
        try:
            from drivers.ur_backend import URRobot
        except ImportError as exc:
            if "rtde" in str(exc):
                raise DriverError(UR_EXTRA_MISSING) from None
            raise
        if limits is None:  # every UR joint turns +-360 deg; the default speed/accel caps apply
            limits = MotionLimits(np.radians(np.full(6, -360.0)), np.radians(np.full(6, 360.0)))
        return URRobot(host, limits=limits, envelope=JointEnvelope.of(envelope), **options)
    raise DriverError(f"unknown robot URL '{url}': use one of {', '.join(ROBOT_SCHEMES)}")


def open_tracker(url: str, *, cell: Cell | None = None) -> Tracker:
    """A tracker backend for `url` (not yet connected: use it as a context manager)."""
    url = url.strip()
    if _is_fake(url, "fake-serial"):
        return _fake_serial(url, cell)
    if _is_fake(url):
        from drivers.fake import FakeTracker

        tracker = FakeTracker(_fake_cell(url, cell))
        tracker.url = url
        return tracker
    if url.startswith("serial:"):
        port = url[len("serial:") :]
        if not port:
            raise DriverError("'serial:' needs a port or URL, e.g. serial:/dev/ttyUSB0 or serial:socket://HOST:PORT")
        from drivers.serial_tracker import SerialTracker

        return SerialTracker(port)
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
