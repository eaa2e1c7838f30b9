"""Scheme `fake-serial` (drivers.registry): a SerialTracker talking to the tracker emulator through its
in-process pyserial URL handler, on the fakes' shared Cell: `fake-serial[://?cell=CONFIG.toml&state=FILE]`.

The whole serial stack (framing, CRC, retries) runs, with no port and no second process.
"""

from __future__ import annotations

import threading
from typing import Any

from drivers.fake import url_cell
from drivers.serial_tracker import SerialTracker
from drivers.sim import tracker_emulator
from drivers.sim.cell import Cell

SCHEME = "fake-serial"

_lock = threading.Lock()
_n_bound = 0  # emulators bound to simtracker://fake-serial-N


def open_tracker(url: str, *, cell: Cell | None = None, **_context: Any) -> SerialTracker:
    """drivers.registry's entry: a SerialTracker on a fresh emulator of the URL's (or the given) cell."""
    global _n_bound
    the_cell = url_cell(url, cell, SCHEME)
    with _lock:
        _n_bound += 1
        name = f"fake-serial-{_n_bound}"
    tracker = SerialTracker(tracker_emulator.bind(name, tracker_emulator.TrackerEmulator(the_cell)))
    tracker.url = url
    return tracker
