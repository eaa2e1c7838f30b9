"""Issue 7 on the tracker link: URL options, one-line messages that say what happened, and the guard
behind the CRC. pyserial against the emulator (in-process simtracker:// and a real pseudo-terminal)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from collector.services.hardware import tracker_status
from drivers.base import DriverError, MeasurementFailed, TrackerState
from drivers.registry import open_tracker
from drivers.serial_tracker import SerialTracker
from drivers.serial_tracker import parse_url as parse_serial_url
from drivers.sim import tracker_emulator
from drivers.sim.cell import Cell
from drivers.sim.tracker_emulator import FaultPlan, TrackerEmulator, serve_pty
from drivers.tracker_protocol import Point, decode_reply, encode_error, encode_point

pytestmark = [pytest.mark.sim, pytest.mark.timeout(30)]


@pytest.fixture(scope="module")
def cell() -> Cell:
    return Cell()


def bound(name: str, emulator: TrackerEmulator) -> str:
    return tracker_emulator.bind(f"link-{name}", emulator)


def test_serial_url_options_set_baud_timeout_and_retries() -> None:
    t = open_tracker("serial:/dev/ttyUSB9?baud=921600&timeout_s=2&retries=1")  # not opened yet
    assert isinstance(t, SerialTracker)
    assert (t.link.url, t.link.baudrate, t.link.timeout_s, t.retries) == ("/dev/ttyUSB9", 921600, 2.0, 1)
    # pyserial's own URL options stay on the port; ours are taken off
    assert parse_serial_url("serial:spy:///dev/ttyUSB0?file=log.txt&baud=57600") == (
        "spy:///dev/ttyUSB0?file=log.txt", {"baud": 57600})


@pytest.mark.parametrize("url, message", [
    ("serial:/dev/ttyUSB0?baud=fast", "baud=fast in 'serial:/dev/ttyUSB0?baud=fast' is not an integer"),
    ("serial:/dev/ttyUSB0?baud=10", "is outside [50, 4e+06]"),
    ("serial:/dev/ttyUSB0?timeout_s=0", "is outside [0.05, 60]"),
    ("serial:/dev/ttyUSB0?parity=E", "unknown option 'parity'"),
    ("serial:?baud=9600", "'serial:' needs a port"),
])
def test_serial_url_options_are_checked(url: str, message: str) -> None:
    with pytest.raises(DriverError) as err:
        open_tracker(url)
    assert message in str(err.value) and "\n" not in str(err.value)


def test_url_options_reach_a_real_pty(cell: Cell) -> None:
    with serve_pty(cell).start() as server:
        d = tracker_status(f"serial:{server.path}?baud=921600&timeout_s=0.5")
    assert d["connected"] and d["state"] == "ok" and d["identity"].startswith("SIMTRACKER")


def test_a_slow_tracker_is_called_slow_not_foreign(cell: Cell) -> None:
    emu = TrackerEmulator(cell, FaultPlan(p_latency=1.0, latency_s=0.3))
    t = SerialTracker(bound("slow", emu), timeout_s=0.1, retries=1)
    with pytest.raises(DriverError) as err:
        t.connect()
    assert "answers too slowly: no reply within 0.1 s in 2 tries" in str(err.value)
    assert "timeout_s=0.2" in str(err.value) and "speak" not in str(err.value)
    # one that sends only damaged lines is the one that "does not speak the protocol"
    t = SerialTracker(bound("garbled", TrackerEmulator(cell, FaultPlan(p_corrupt=1.0))), timeout_s=0.1,
                      retries=1)
    with pytest.raises(DriverError, match="does not speak the protocol"):
        t.connect()


@pytest.mark.parametrize(("kind", "message"), [
    ("babble", "does not speak the protocol"),
    ("wrong_seq", "keeps sending frames that answer none of its 2 ID commands ("),
])
def test_a_talking_tracker_at_connect_is_named_within_the_query_bound(cell: Cell, kind: str,
                                                                      message: str) -> None:
    """Lines that keep coming do not hold a query: each try lasts at most timeout_s from its command."""
    t = SerialTracker(bound(f"talk-{kind}", TrackerEmulator(cell, FaultPlan(at_command={0: kind}))),
                      timeout_s=0.1, retries=1)
    t0 = time.monotonic()
    with pytest.raises(DriverError) as err:
        t.connect()
    assert message in str(err.value) and "slow" not in str(err.value)
    assert time.monotonic() - t0 < 2 * 0.1 + 2 * 0.2 + 0.5  # two tries (+ the late-frame listen), no more


def test_status_of_a_tracker_replaying_old_frames_is_bounded_and_says_so(cell: Cell) -> None:
    emu = TrackerEmulator(cell, FaultPlan(at_command={1: "wrong_seq"}))  # ID answered, then ST replayed
    with SerialTracker(bound("replay", emu), timeout_s=0.1, retries=2) as t:
        t0 = time.monotonic()
        with pytest.raises(DriverError, match=r"status: no valid reply after 3 attempts \(no valid reply "
                                              r"within 0.1 s \(\d+ other replies skipped\)\)"):
            t.status()
        assert 3 * 0.1 <= time.monotonic() - t0 < 3 * 0.1 + 0.5


def test_messages_name_the_holder_once_and_keep_commas(cell: Cell) -> None:
    text = "warming up, 2.0 s left"
    assert decode_reply(encode_error(4, "BUSY", text))[0].message == text
    cell.set_beam_blocked(True)
    try:
        with SerialTracker(bound("beam", TrackerEmulator(cell)), timeout_s=0.2, retries=1,
                           state_wait_s=0.0) as t:
            with pytest.raises(MeasurementFailed) as err:
                t.measure(2, 5)
    finally:
        cell.set_beam_blocked(False)
    msg = str(err.value)
    assert msg.startswith("tracker: holder 2: 0 of 5 valid samples after 2 tries; last fault: state beam")
    assert msg.count("holder 2") == 1
    with SerialTracker(bound("warm", TrackerEmulator(cell, warmup_s=30)), timeout_s=0.2, retries=0,
                       state_wait_s=0.0) as t:
        with pytest.raises(MeasurementFailed) as err:
            t.measure(1, 3)
    assert "state busy: warming up, " in str(err.value) and "_" not in str(err.value)


class _LuckyCorruption(TrackerEmulator):
    """One sample line corrupted with a checksum that still matches (what CRC-16 lets through once in
    65,536 multi-bit corruptions): +5 mm on x, re-framed."""

    done = False

    def _emit(self, lines: list[bytes]) -> bytes:
        for i, line in enumerate(lines):
            if not self.done and line.startswith(b"$PT"):
                p, _ = decode_reply(line)
                assert isinstance(p, Point)
                lines[i] = encode_point(p.seq, p.holder, p.index, np.add(p.xyz_mm, [5.0, 0, 0]))
                self.done = True
                break
        return super()._emit(lines)


def test_a_corrupted_sample_that_passes_the_crc_is_caught_by_the_plausibility_guard(cell: Cell) -> None:
    emu = _LuckyCorruption(cell)
    with SerialTracker(bound("lucky", emu), timeout_s=0.2) as t:
        m = t.measure(1, 20)
    assert emu.done and m.n_samples == 20 and m.state is TrackerState.OK
    assert np.abs(m.samples_mm - np.median(m.samples_mm, axis=0)).max() < 0.5  # the +5 mm one is gone
    dropped = [f for f in m.faults if "implausible sample dropped" in f]
    assert len(dropped) == 1 and "mm from the median" in dropped[0], m.faults  # one entry per sample
