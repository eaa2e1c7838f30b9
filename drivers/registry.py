"""Open a robot or a tracker by URL, so the CLI and the campaign engine never name a backend class.

Robots:   fake | fake://[?cell=CONFIG.toml&state=STATE_FILE]   in-process FakeRobot on a Cell (drivers.fake)
          ur://HOST[:key=value,...]                          URRobot (drivers.ur.url; ur-rtde extra);
                                                             IPv6: ur://[::1][:key=value,...]
Trackers: fake | fake://[?cell=...&state=...]                in-process FakeTracker on a Cell (drivers.fake)
          serial:PORT_OR_URL[?baud=B&timeout_s=T&retries=R]  SerialTracker (serial:/dev/ttyUSB0,
                                                             serial:socket://127.0.0.1:7000, serial:spy://...)
          fake-serial[://?cell=...]                          SerialTracker on the in-process emulator
          tpi://HOST[:PORT][?options]                        drivers.tpi.client.TpiTracker (Leica emScon TPI)

A scheme table, as pyserial's URL handlers: each backend module declares its SCHEME and its URL options and
parses them with drivers.url_options (one grammar: plain finite numbers in range, each option once, unknown
ones refused by name; one-line DriverError); this module only maps a URL's prefix to the module, imported
when a URL asks for it (so a serial tracker never imports a simulator, a fake never imports ur-rtde).
A robot backend module offers `open_robot(url, **context)`, a tracker backend `open_tracker(url, **context)`;
context: limits, envelope, cell, confirm, model, read_only (robots), cell (trackers); a backend ignores what
it has no use for. Adding a scheme is one module plus one line in ROBOTS or TRACKERS below.

The fakes of one process share one Cell per (config, state) pair (shared_cell), so `open_robot("fake")` and
`open_tracker("fake")` see the same arm; with `state=FILE` separate processes do too.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

from numpy.typing import ArrayLike

from drivers.base import DriverError, MotionLimits, Robot, Tracker
from drivers.guard import JointEnvelope, is_loopback

if TYPE_CHECKING:
    from drivers.sim.cell import Cell

__all__ = ["ROBOTS", "TRACKERS", "is_loopback", "open_robot", "open_tracker", "shared_cell"]


class Backend(NamedTuple):
    module: str  # imported only when a URL of this scheme is opened
    usage: str  # how its URLs look, for the "unknown URL" message
    bare: bool = False  # the scheme alone is a URL too ("fake")


# URL prefix -> backend: a URL starting with the prefix (or, when bare, equal to its scheme) is the module's.
ROBOTS = {
    "fake://": Backend("drivers.fake", "fake, fake://", bare=True),
    "ur://": Backend("drivers.ur.url", "ur://HOST"),
}
TRACKERS = {
    "fake://": Backend("drivers.fake", "fake, fake://", bare=True),
    "serial:": Backend("drivers.serial_tracker", "serial:PORT_OR_URL"),
    "fake-serial://": Backend("drivers.sim.fake_serial", "fake-serial", bare=True),
    "tpi://": Backend("drivers.tpi.client", "tpi://HOST[:PORT]"),
}


def scheme_of(prefix: str) -> str:
    """'ur://' -> 'ur', 'serial:' -> 'serial': the SCHEME the prefix's module declares."""
    return prefix.removesuffix("//").removesuffix(":")


def _backend(url: str, table: dict[str, Backend], what: str) -> Any:
    """The backend module for url's scheme, imported now; DriverError listing the schemes otherwise."""
    for prefix, backend in table.items():
        if url.startswith(prefix) or (backend.bare and url == scheme_of(prefix)):
            return importlib.import_module(backend.module)
    known = ", ".join(b.usage for b in table.values())
    raise DriverError(f"unknown {what} URL '{url}': use one of {known}")


def shared_cell(config: str | Path | None = None, state: str | Path | None = None) -> Cell:
    """The fakes' process-wide Cell for a config file and state file (None = the default cell, in memory)."""
    from drivers.fake import shared_cell as fakes_cell

    return fakes_cell(config, state)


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
    backend = _backend(url, ROBOTS, "robot")
    return backend.open_robot(url, limits=limits, envelope=envelope, cell=cell, confirm=confirm, model=model,
                              read_only=read_only)


def open_tracker(url: str, *, cell: Cell | None = None) -> Tracker:
    """A tracker backend for `url` (not yet connected: use it as a context manager)."""
    url = url.strip()
    return _backend(url, TRACKERS, "tracker").open_tracker(url, cell=cell)
