"""SerialTracker against the emulator on a REAL pseudo-terminal, with every injected fault.

Truth: the simulated cell knows where each SMR is (truth().smr_true_mm) and the emulator logs every sample
it generated, so "no bad sample accepted" is checked sample by sample, and the averages against the truth.
"""

from __future__ import annotations

import re
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from drivers.base import (
    ConnectionLost,
    DriverError,
    Measurement,
    MeasurementFailed,
    MeasurementOverdue,
    Tracker,
    TrackerState,
)
from drivers.serial_tracker import SerialTracker
from drivers.sim.cell import Cell
from drivers.sim.tracker_emulator import (
    BABBLE_FAULTS,
    LINE_FAULTS,
    FaultPlan,
    TrackerEmulator,
    bind,
    serve_pty,
    unbind,
)
from drivers.tracker_protocol import End, Point, decode_reply, encode_command

pytestmark = [pytest.mark.sim, pytest.mark.timeout(60)]

ROOT = Path(__file__).resolve().parents[1]
TOL_MM = 0.06  # > 5 sigma of an averaged point: point noise 10 um, 2 ppm at ~1.3 m, 20 um / sqrt(50)


@pytest.fixture(scope="module")
def cell() -> Cell:
    return Cell()


@contextmanager
def on_pty(cell: object, plan: FaultPlan | None = None, baud: int = 115200, byte_time: bool = False,
           emu: dict | None = None, **opts: object) -> Iterator[tuple[SerialTracker, TrackerEmulator]]:
    server = serve_pty(cell, plan, baud=baud, byte_time=byte_time, **(emu or {})).start()
    options = {"timeout_s": 0.1, "retries": 4, "state_wait_s": 0.0} | opts
    try:
        with SerialTracker(server.path, **options) as tracker:
            yield tracker, server.emulator
    finally:
        server.close()


def check(m: Measurement, emu: TrackerEmulator, cell: Cell, holder: int, n: int) -> None:
    """Complete, made only of samples the instrument really produced, and true within noise."""
    assert m.n_samples == n and m.samples_mm.shape == (n, 3) and m.state is TrackerState.OK
    produced = {tuple(np.round(p, 4)) for p in emu.generated}
    bad = [s for s in m.samples_mm if tuple(np.round(s, 4)) not in produced]
    assert not bad, f"accepted samples the tracker never sent: {bad[:3]}"
    np.testing.assert_allclose(m.point_mm, m.samples_mm.mean(axis=0))
    truth = cell.truth().smr_true_mm[holder - 1]
    assert np.abs(m.point_mm - truth).max() < TOL_MM
    assert np.all((m.std_mm > 0.005) & (m.std_mm < 0.05))  # 20 um sample noise


def test_is_a_tracker_and_clean_measurements_match_truth(cell: Cell) -> None:
    with on_pty(cell) as (t, emu):
        assert isinstance(t, Tracker)
        st = t.status()
        assert st.connected and st.state is TrackerState.OK and st.identity.startswith("SIMTRACKER")
        for h in (1, 2, 3):
            m = t.measure(h, 50)
            check(m, emu, cell, h, 50)
            assert m.faults == () and m.holder == h
    assert not t.status().connected


@pytest.mark.parametrize("kind", LINE_FAULTS)
def test_random_line_faults_never_give_bad_samples(cell: Cell, kind: str) -> None:
    plan = FaultPlan(seed=LINE_FAULTS.index(kind), **{f"p_{kind}": 0.1})
    with on_pty(cell, plan, retries=6) as (t, emu):
        for h in (1, 2, 3, 1, 2, 3):
            before = len(emu.injected)
            m = t.measure(h, 50)
            check(m, emu, cell, h, 50)
            if len(emu.injected) > before:  # every injected fault shows up in the record
                assert m.faults
        assert any(k == kind for _, k in emu.injected)


@pytest.mark.parametrize("kind", LINE_FAULTS)
def test_a_scheduled_line_fault_is_reported_and_recovered(cell: Cell, kind: str) -> None:
    with on_pty(cell, FaultPlan(at_line={5: kind})) as (t, emu):  # line 0 is the ID reply
        m = t.measure(2, 20)
        check(m, emu, cell, 2, 20)
        assert emu.injected == [(1, kind)]
        assert m.faults, kind


@pytest.mark.parametrize(("kind", "expect"), [("beam", "beam_broken"), ("latency", "timeout"),
                                              ("ignore", "timeout")])
def test_command_faults_are_reported_and_recovered(cell: Cell, kind: str, expect: str) -> None:
    # a 0.3 s latency costs three 0.1 s tries (the fourth reads the late replies as stale, then its own):
    # 4 of the default 5 tries, so two stalls on a loaded machine failed it once; 9 leave room
    with on_pty(cell, FaultPlan(at_command={1: kind}, latency_s=0.3), retries=8) as (t, emu):
        m = t.measure(3, 50)
        check(m, emu, cell, 3, 50)
        assert any(expect in f for f in m.faults), m.faults
        if kind == "latency":
            time.sleep(0.35)  # the late reply lands in the input buffer before the next command
        m = t.measure(1, 50)  # and is never taken for the next measurement
        check(m, emu, cell, 1, 50)


def test_everything_at_once(cell: Cell) -> None:
    plan = FaultPlan(seed=11, p_drop=0.02, p_garbage=0.02, p_truncate=0.02, p_bad_crc=0.02, p_corrupt=0.02,
                     p_beam=0.05, p_latency=0.05, latency_s=0.02, p_ignore=0.02)
    with on_pty(cell, plan, retries=8) as (t, emu):
        for i in range(12):
            check(t.measure(1 + i % 3, 50), emu, cell, 1 + i % 3, 50)
        assert {k for _, k in emu.injected} >= set(LINE_FAULTS)


def test_disconnect_is_connection_lost(cell: Cell) -> None:
    with on_pty(cell, FaultPlan(at_command={2: "disconnect"})) as (t, emu):
        check(t.measure(1, 10), emu, cell, 1, 10)
        with pytest.raises(ConnectionLost, match=f"^lost serial port {t.url}: ") as e:
            t.measure(1, 10)
        assert "\n" not in str(e.value)


def test_a_tracker_that_stops_answering_is_connection_lost(cell: Cell) -> None:
    with on_pty(cell, FaultPlan(at_command={2: "silent"}), retries=2) as (t, emu):
        check(t.measure(2, 10), emu, cell, 2, 10)
        t0 = time.monotonic()
        with pytest.raises(ConnectionLost, match="stopped answering.*holder 2"):
            t.measure(2, 10)
        assert 3 * 0.1 <= time.monotonic() - t0 < t.deadline_s(10)  # its three timeouts, inside the deadline


def test_no_answer_at_all(cell: Cell) -> None:
    with pytest.raises(DriverError, match=r"^no answer from tracker on /dev/pts/\d+ within 0.3 s"):
        with on_pty(cell, FaultPlan(at_command={0: "silent"}), retries=2):
            pass


def test_beam_broken_fails_naming_the_holder(cell: Cell) -> None:
    with on_pty(cell, retries=2) as (t, _):
        cell.set_beam_blocked(True)
        try:
            with pytest.raises(MeasurementFailed, match="^tracker: holder 2: 0 of 50 .*beam broken"):
                t.measure(2, 50)
        finally:
            cell.set_beam_blocked(False)


class FarCell:
    """Stand-in for a cell whose SMR is beyond the tracker's range."""

    def measure(self, holder: int, n_samples: int, rng: object = None) -> tuple[np.ndarray, TrackerState]:
        return np.empty((0, 3)), TrackerState.OUT_OF_RANGE


def test_out_of_range_fails_at_once() -> None:
    with on_pty(FarCell()) as (t, emu):
        with pytest.raises(MeasurementFailed, match="holder 3.*out of range"):
            t.measure(3, 5)
        assert emu.commands == 2  # ID and one MS: not retried


def test_warm_up_reports_busy_then_measures(cell: Cell) -> None:
    with on_pty(cell, emu={"warmup_s": 0.6}, retries=10, state_wait_s=0.1) as (t, emu):
        assert t.status().state is TrackerState.BUSY
        m = t.measure(1, 20)
        check(m, emu, cell, 1, 20)
        assert any("busy" in f and "warming up" in f for f in m.faults)
        assert t.status().state is TrackerState.OK


def test_byte_time_makes_the_baud_rate_real(cell: Cell) -> None:
    """Behaviour, not speed: paced at 115200 baud a transfer cannot beat the wire time (its figures:
    bench/bench_link.py). The upper bound only catches "not paced by the baud at all" (e.g. 10x slow)."""
    with on_pty(cell, baud=115200, byte_time=True) as (t, _):
        n0 = t.link.bytes_in
        t0 = time.perf_counter()
        t.measure(1, 50)
        elapsed = time.perf_counter() - t0
        wire_s = (t.link.bytes_in - n0) * 10 / 115200
    assert wire_s > 0.2 and 0.9 * wire_s <= elapsed < 3.0 * wire_s + 2.0


def test_in_process_url_handler(cell: Cell) -> None:
    emu = TrackerEmulator(cell, FaultPlan(seed=2, p_bad_crc=0.1))
    url = bind("unit", emu)
    try:
        with SerialTracker(url, timeout_s=0.1, retries=6) as t:
            check(t.measure(3, 50), emu, cell, 3, 50)
    finally:
        unbind("unit")
    with pytest.raises(DriverError, match="^cannot open serial port simtracker://unit: no emulator bound"):
        SerialTracker(url).connect()


def test_streaming_and_busy_transport_free(cell: Cell) -> None:
    now = [0.0]
    emu = TrackerEmulator(cell, clock=lambda: now[0])
    assert emu.handle_line(encode_command("SS", 1, 2, 100)).startswith(b"$OK,001,SS*")
    assert emu.handle_line(encode_command("MS", 2, 2, 5)).startswith(b"$ER,002,BUSY,")
    now[0] = 0.095  # 10 samples due at 100 Hz
    lines = emu.poll_stream().split(b"\r\n")[:-1]
    assert len(lines) == 10 and all(ln.startswith(b"$PT,001,2,") for ln in lines)
    assert emu.handle_line(encode_command("SX", 3)).startswith(b"$OK,003,SX*")
    assert emu.poll_stream() == b""
    assert emu.handle_line(b"garbage").startswith(b"$ER,---,CRC,")


# ---- issue 14: a tracker that keeps talking but never answers: every measurement has a deadline ---------

def test_deadline_is_samples_over_rate_plus_room_for_every_retry() -> None:
    t = SerialTracker("/dev/ttyUSB9", baudrate=115200, timeout_s=0.5, retries=3, state_wait_s=0.2)
    wire_hz = 115200 / (10 * 57)  # a PT line is 57 bytes with CR LF: the link, not the tracker, is the limit
    assert t.rate_hz() == pytest.approx(wire_hz) and t.rate_hz(50) == 50
    burst = 40 / wire_hz
    assert t.deadline_s(40) == pytest.approx(burst + 3 * burst + 4 * 0.5 + 3 * 0.2)
    fast = SerialTracker("/dev/ttyUSB9", baudrate=4_000_000, sample_rate_hz=1000, timeout_s=0.5, retries=0,
                         state_wait_s=0.2)
    assert fast.deadline_s(1000) == pytest.approx(1.0 + 0.5)  # the tracker's 1000/s is the limit
    assert SerialTracker("/dev/ttyUSB9").deadline_s(50) == pytest.approx(5.59, abs=0.01)  # docs' figure


def test_babble_and_wrong_seq_transport_free(cell: Cell) -> None:
    """At its command the emulator stops listening and talks at babble_bytes_s until clear_faults()."""
    now = [0.0]
    plan = FaultPlan(at_command={1: "babble"}, babble_bytes_s=10_000)
    emu = TrackerEmulator(cell, plan, clock=lambda: now[0])
    assert emu.handle_line(encode_command("ID", 1)).startswith(b"$ID,001,")
    assert emu.handle_line(encode_command("MS", 2, 1, 20)) == b"" and emu.poll() == b""
    now[0] = 0.5

    def drain() -> bytes:  # what is due by now, in the (at most 1 KiB) pieces poll() hands out
        out = b""
        while chunk := emu.poll():
            assert len(chunk) < 1024 + 310
            out += chunk
        return out

    noise = drain()
    assert 5000 <= len(noise) < 5000 + 310 and emu.injected == [(1, "babble")]
    assert emu.handle_line(encode_command("ST", 3)) == b""  # it does not listen
    emu.clear_faults()
    assert emu.poll() == b"" and emu.handle_line(encode_command("ST", 4)).startswith(b"$ST,004,OK")
    emu.faults = FaultPlan(at_command={4: "wrong_seq"})  # commands are counted from 0: ID, MS, ST, ST, MS
    assert emu.handle_line(encode_command("MS", 6, 2, 10)) == b""
    now[0] = 1.5
    lines = drain().split(b"\r\n")[:-1]
    msgs = [decode_reply(ln)[0] for ln in lines]  # all well-formed, none of sequence 006
    assert len(lines) > 100 and {m.seq for m in msgs} == {5}
    assert {type(m) for m in msgs} == {Point, End} and {m.holder for m in msgs} == {2}


@pytest.mark.parametrize(("kind", "instead"), [
    ("babble", r"received instead: (\d+) lines of noise \("),
    ("wrong_seq", r"received instead: (\d+) well-formed frames of another sequence \(seq 001; last request "
                  r"002\)"),
])
def test_a_tracker_that_talks_but_never_answers_fails_within_the_deadline(cell: Cell, kind: str,
                                                                          instead: str) -> None:
    assert kind in BABBLE_FAULTS
    with on_pty(cell, FaultPlan(seed=3, at_command={1: kind}), retries=2) as (t, emu):  # ID is command 0
        deadline = t.deadline_s(20)
        t0 = time.monotonic()
        with pytest.raises(MeasurementFailed) as err:
            t.measure(1, 20)
        elapsed = time.monotonic() - t0
        # lines kept coming, so no read timed out: only the deadline ended it, and did so at once
        assert deadline <= elapsed < deadline + 0.5, (elapsed, deadline)
        msg = str(err.value)
        assert "\n" not in msg and msg.startswith(f"tracker: holder 1: deadline of {deadline:.3g} s passed "
                                                   "(20 samples at 202.1/s + ")
        assert "with 0 of 20 valid samples" in msg
        m = re.search(instead, msg)
        assert m, msg
        assert isinstance(err.value, MeasurementOverdue) and err.value.deadline_s == deadline
        what = "discarded line" if kind == "babble" else "stale reply skipped"
        counted = [f for f in err.value.faults if what in f]
        assert len(counted) == int(m[1]) > 20  # every line it threw away is one entry (the engine's events)
        emu.clear_faults()  # the fault is gone: the same link measures again, only real samples
        check(t.measure(2, 20), emu, cell, 2, 20)


class _NeverLocked:
    """A cell whose SMR never locks: a stream then carries NLCK errors forever (no timeout, no sample)."""

    def measure(self, holder: int, n_samples: int, rng: object = None) -> tuple[np.ndarray, TrackerState]:
        return np.empty((0, 3)), TrackerState.NOT_LOCKED


def test_a_stream_that_never_delivers_ends_at_its_deadline() -> None:
    with on_pty(_NeverLocked(), retries=1) as (t, emu):
        deadline = t.deadline_s(50, 200)
        t0 = time.monotonic()
        with pytest.raises(MeasurementOverdue, match=r"^tracker: holder 3: stream: deadline of .* with 0 of "
                                                     r"50 valid samples; received instead: \d+ state errors "
                                                     r"\(NLCK x\d+\)$"):
            t.stream(3, 50, rate_hz=200)
        elapsed = time.monotonic() - t0
        assert deadline <= elapsed < deadline + t.link.timeout_s + 0.5  # + the one SX that stops it
        assert emu._stream is None  # and the stream was stopped


def test_seventy_percent_damaged_lines_still_measure_within_the_deadline(cell: Cell) -> None:
    """The deadline leaves room for every retry: heavy but recoverable damage is still a measurement."""
    plan = FaultPlan(seed=21, **{f"p_{k}": 0.14 for k in LINE_FAULTS})  # 70 % of the lines damaged
    # unloaded, the worse holder takes 13 tries (most end in a 0.1 s timeout: a damaged EN line). The spare
    # ones are for a loaded machine, where a stalled emulator thread ends a burst early: with 14 retries
    # (2 spare) the test failed once in a loaded suite run
    with on_pty(cell, plan, retries=20) as (t, emu):
        for h in (1, 3):
            t0 = time.monotonic()
            m = t.measure(h, 20)
            assert time.monotonic() - t0 < t.deadline_s(20)
            check(m, emu, cell, h, 20)
            assert len(m.faults) > 20


def test_every_discarded_line_is_one_fault_entry(cell: Cell) -> None:
    """bad_crc and corrupt damage exactly one line each (no CR/LF added or lost): one entry apiece."""
    plan = FaultPlan(seed=8, p_bad_crc=0.15, p_corrupt=0.15)
    with on_pty(cell, plan, retries=8) as (t, emu):
        for h in (1, 2, 3):
            before = len(emu.injected)
            m = t.measure(h, 30)
            check(m, emu, cell, h, 30)
            damaged = len(emu.injected) - before
            assert damaged > 0 and sum("discarded line" in f for f in m.faults) == damaged, m.faults


@pytest.mark.timeout(90)
def test_localcal_tracker_measure_against_a_babbling_tracker_is_one_line_within_the_deadline() -> None:
    """Two real processes: `localcal sim tracker --fault at_command=1:babble` and `localcal tracker measure`
    (ID is command 0, MS command 1). Before issue 14 the second never returned."""
    code = "import sys; from collector.cli import main; main(sys.argv[1:])"
    sim = subprocess.Popen([sys.executable, "-c", code, "sim", "tracker", "--fault", "at_command=1:babble",
                            "--fault", "babble_bytes_s=20000"],
                           cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        path = sim.stdout.readline().strip()
        assert path.startswith("/dev/"), sim.stderr.read() if sim.poll() is not None else path
        deadline = SerialTracker(path, timeout_s=0.2, retries=1).deadline_s(10)
        t0 = time.monotonic()
        url = f"serial:{path}?timeout_s=0.2&retries=1"
        argv = [sys.executable, "-c", code, "tracker", "measure", url, "--holder", "1", "--samples", "10"]
        res = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=deadline + 60)
        elapsed = time.monotonic() - t0
    finally:
        sim.terminate()
        sim.wait(timeout=10)
    assert res.returncode != 0 and res.stdout == ""
    err = res.stderr.strip()
    assert "\n" not in err and "Traceback" not in err, err
    assert f"tracker: holder 1: deadline of {deadline:.3g} s passed" in err and "lines of noise" in err, err
    assert deadline <= elapsed < deadline + 20  # + two interpreter start-ups on a loaded machine


def test_bad_fault_plan_is_named() -> None:
    with pytest.raises(ValueError, match="at_line: unknown fault 'fire'"):
        FaultPlan(at_line={1: "fire"})
    with pytest.raises(ValueError, match="p_drop must be in"):
        FaultPlan(p_drop=2.0)
    with pytest.raises(ValueError, match="babble_bytes_s must be > 0"):
        FaultPlan(babble_bytes_s=0)


def test_stream_over_the_pty(cell: Cell) -> None:
    with on_pty(cell, FaultPlan(seed=4, p_bad_crc=0.05, p_truncate=0.05)) as (t, emu):
        m = t.stream(1, 100, rate_hz=2000)
        check(m, emu, cell, 1, 100)
        assert m.faults
        check(t.measure(2, 20), emu, cell, 2, 20)  # the stream was stopped: no BUSY


# ---- pyserial URLs: socket:// (a serial-to-Ethernet bridge), spy:// (traffic log), hwgrep:// -------------

def test_socket_url_to_a_serial_bridge(cell: Cell) -> None:
    """`serial:socket://HOST:PORT` through the registry: the emulator behind a loopback TCP 'bridge'."""
    import socket
    import threading

    from drivers.registry import open_tracker
    from drivers.sim.tracker_emulator import _split_lines

    emu = TrackerEmulator(cell)
    srv = socket.create_server(("127.0.0.1", 0))
    srv.settimeout(10)

    def bridge() -> None:
        conn, _ = srv.accept()
        buf = bytearray()
        with conn:
            while chunk := conn.recv(4096):
                buf += chunk
                for line in _split_lines(buf):
                    conn.sendall(emu.serve_line(line).data)

    th = threading.Thread(target=bridge, daemon=True)
    th.start()
    try:
        with open_tracker(f"serial:socket://127.0.0.1:{srv.getsockname()[1]}") as t:
            check(t.measure(2, 30), emu, cell, 2, 30)
    finally:
        srv.close()
        th.join(timeout=5)
    assert not th.is_alive()


def test_spy_url_logs_the_traffic(cell: Cell, tmp_path) -> None:
    server = serve_pty(cell).start()
    log = tmp_path / "spy.txt"
    try:
        with SerialTracker(f"spy://{server.path}?file={log}", timeout_s=0.2) as t:
            check(t.measure(1, 5), emu := server.emulator, cell, 1, 5)
    finally:
        server.close()
    # spy:// writes a hex dump, 16 bytes a row, split wherever the reads fell: rebuild both byte streams
    streams: dict[str, bytes] = {"TX": b"", "RX": b""}
    for m in re.finditer(r"^\S+ (TX|RX) +[0-9A-F]{4}  (.{49})", log.read_text(), re.M):
        streams[m[1]] += bytes.fromhex(m[2])  # the 16 hex columns (an extra space after the 8th)
    assert b"$MS," in streams["TX"] and b"$EN," in streams["RX"] and emu.commands == 2  # ID then MS


def test_hwgrep_url_without_a_match_is_one_line() -> None:
    with pytest.raises(DriverError, match=r"^cannot open serial port hwgrep://no-such-adapter-x: .*no port"):
        SerialTracker("hwgrep://no-such-adapter-x").connect()
