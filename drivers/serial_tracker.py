"""SerialTracker: drivers.base.Tracker over the ASCII line protocol (docs/tracker-protocol.md).

Instrument logic only (what to ask, what a reply means, when to retry); the line transport is SerialAdapter.
A line that fails framing, CRC or field formats is never data: it is noted in Measurement.faults and the
missing samples are asked for again, at most `retries` times per call. Beam broken / not locked / busy are
retried after `state_wait_s` (the samples of that burst are dropped: the SMR may have moved); out of range
is final. Nothing but timeouts on every attempt means the tracker stopped answering: ConnectionLost.

Every measurement has a deadline: deadline_s(n) = n / rate + margin, rate the slower of sample_rate_hz
and what the link carries (a sample line is POINT_LINE_BYTES at 10 bits a byte), margin = retries x n /
rate + (retries + 1) x timeout_s + retries x state_wait_s: room for every try the rules above allow (each a
whole burst and a timeout) and the state waits between them, so the deadline never cuts short a
measurement the retries would have saved. It bounds what they cannot: a tracker that keeps sending lines
that are not its reply (noise, frames of another sequence number), so that no read ever times out. At the
deadline: MeasurementOverdue (a MeasurementFailed) naming what came instead, or ConnectionLost if not one
byte came. status() and the other single-line queries take at most (retries + 1) x timeout_s.

Measurement.faults has one entry per line received and not used (discarded as not a frame, stale or of
another sequence, duplicate, unexpected, implausible sample), per line used despite leading garbage, and
per cause of a re-request (timeout, samples lost in transit, state error, command rejected); the same list
is on MeasurementOverdue.faults when the deadline passes.

Second guard behind the CRC (which lets about 1 in 65,536 multi-bit corruptions through): a sample farther
than `plausible_mm` from the median of the call's samples of that SMR (at least 3) is dropped as a fault
and asked for again, so a corrupted line that passes the CRC moves an average of N samples by less than
plausible_mm / N.

Scheme `serial` (drivers.registry): `serial:PORT_OR_URL[?baud=B&timeout_s=T&retries=R]`, PORT_OR_URL a device
(serial:/dev/ttyUSB0) or a pyserial URL (serial:socket://127.0.0.1:7000, serial:spy://...).
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, TypeGuard

import numpy as np

from calib.errors import InputError
from drivers.base import (
    Aim,
    ConnectionLost,
    DriverError,
    Measurement,
    MeasurementFailed,
    MeasurementOverdue,
    TrackerInfo,
    TrackerMode,
    TrackerState,
    TrackerStatus,
)
from drivers.serial_adapter import NoValidReply, SerialAdapter
from drivers.tracker_protocol import (
    HOLDERS,
    MAX_SAMPLES,
    POINT_LINE_BYTES,
    SEQ_MOD,
    Ack,
    End,
    Error,
    FrameError,
    Identity,
    Point,
    Status,
    decode_reply,
    encode_command,
)
from drivers.url_options import Number, parse_options, split_items, split_scheme

PLAUSIBLE_MM = 0.5  # a static SMR's samples scatter by tens of um; a corrupted digit moves one by far more
SAMPLE_RATE_HZ = 1000.0  # a laser tracker's usual output rate; the link's own limit is applied on top
SCHEME = "serial"
# SerialTracker settings a serial: URL may give after '?', with their ranges
OPTIONS = {"baud": Number(int, 50, 4_000_000), "timeout_s": Number(float, 0.05, 60.0),
           "retries": Number(int, 0, 20)}


def parse_url(url: str) -> tuple[str, dict[str, int | float]]:
    """'serial:PORT[?baud=B&timeout_s=T&retries=R]' -> (port, the SerialTracker options given), each a plain
    number in range, given once (drivers.url_options).

    Other query keys stay on the port when it is a pyserial URL (spy://...?file=..., socket://...?logging=...),
    and are an error on a device path.
    """
    port, _, query = split_scheme(url, SCHEME, ":").partition("?")
    if not port:
        raise DriverError("'serial:' needs a port or URL, e.g. serial:/dev/ttyUSB0 or serial:socket://HOST:PORT")
    parsed, rest = parse_options(url, split_items(url, query, "&"), OPTIONS, passthrough="://" in port)
    options = {key: value for key, value in parsed.items() if not isinstance(value, str)}  # Numbers only
    return port + ("?" + "&".join(f"{k}={v}" for k, v in rest) if rest else ""), options


def open_tracker(url: str, **_context: Any) -> SerialTracker:
    """drivers.registry's entry: a SerialTracker on the URL's port (not yet connected)."""
    port, options = parse_url(url)
    tracker = SerialTracker(port, baudrate=int(options.get("baud", 115200)),
                            timeout_s=float(options.get("timeout_s", 1.0)),
                            retries=int(options.get("retries", 3)))
    tracker.url = url
    return tracker


@dataclass
class _Received:
    """What one measurement received besides its samples: the 'received instead' of a missed deadline."""

    noise: Counter[str] = field(default_factory=Counter)  # why a line is not a frame -> lines
    other_seq: Counter[int] = field(default_factory=Counter)  # sequence number of a skipped frame -> frames
    states: Counter[str] = field(default_factory=Counter)  # state error code -> ER lines
    other: int = 0  # frames of this sequence skipped (duplicate, other holder, unexpected kind)

    def describe(self, want: int) -> str:
        parts = []
        if self.noise:
            why = ", ".join(f"{reason} x{k}" for reason, k in self.noise.most_common(3))
            parts.append(f"{self.noise.total()} lines of noise ({why})")
        if self.other_seq:
            seqs = ", ".join(f"{s:03d}" for s, _ in self.other_seq.most_common(3))
            parts.append(f"{self.other_seq.total()} well-formed frames of another sequence (seq {seqs}; "
                         f"last request {want:03d})")
        if self.states:
            codes = ", ".join(f"{code} x{k}" for code, k in self.states.most_common(3))
            parts.append(f"{self.states.total()} state errors ({codes})")
        if self.other:
            parts.append(f"{self.other} unexpected frames of this sequence")
        return "; ".join(parts) or "nothing but valid samples, too slowly (a tracker slower than the rate?)"


@dataclass(frozen=True)
class _Burst:
    samples: list[tuple[float, float, float]]
    state: TrackerState  # OK: ended (EN), timed out or overdue, keep the samples; else drop them
    silent: bool  # not one byte came back
    overdue: bool = False  # the measurement's deadline passed during it


class SerialTracker:
    """A laser tracker on a serial line. Use as a context manager, or connect() / close()."""

    modes = (TrackerMode.POINT_3D,)  # the line protocol has no 6DoF replies
    mode = TrackerMode.POINT_3D
    has_weather = False  # ST reports a temperature only
    aims = False  # labelled holders: the line protocol has no pointing command; an Aim is ignored

    def __init__(
        self,
        url: str,
        baudrate: int = 115200,
        timeout_s: float = 1.0,
        retries: int = 3,
        state_wait_s: float = 0.2,
        plausible_mm: float = PLAUSIBLE_MM,
        sample_rate_hz: float = SAMPLE_RATE_HZ,
    ) -> None:
        if retries < 0:
            raise InputError(f"retries must be >= 0, got {retries}")
        if not sample_rate_hz > 0:
            raise InputError(f"sample_rate_hz must be > 0, got {sample_rate_hz}")
        self.sample_rate_hz = sample_rate_hz
        self.url = url
        self.retries = retries
        self.state_wait_s = state_wait_s
        self.plausible_mm = plausible_mm
        self.link = SerialAdapter(url, baudrate=baudrate, timeout_s=timeout_s)
        self.identity = ""
        self._ident: Identity | None = None  # the ID reply, once connected
        self._seq = 0
        self._valid_frames = 0  # well-formed frames seen (tells a slow tracker from one speaking garbage)

    # ---- lifecycle ----------------------------------------------------------------------------------------
    def connect(self) -> None:
        self.link.open()
        frames = self._valid_frames
        try:
            ident, _ = self._query("ID", Identity)
        except NoValidReply as e:
            frames, t = self._valid_frames - frames, self.link.timeout_s
            late = 0 < frames <= self.retries + 1 or (not frames and self._late_frame(2 * t))
            self.link.close()
            if frames > self.retries + 1:  # more frames than commands: not late replies, a flow of others
                raise DriverError(f"tracker on {self.url} keeps sending frames that answer none of its "
                                  f"{self.retries + 1} ID commands ({frames} frames of other sequence "
                                  f"numbers or kinds: replaying, or another program talks to it)") from None
            raise self._connect_error(e, late) from None
        self.identity, self._ident = ident.text, ident

    def info(self) -> TrackerInfo:
        """From the ID reply (vendor, model, serial, firmware); only the backend before connect()."""
        i = self._ident
        if i is None:
            return TrackerInfo(backend="serial")
        model = f"{i.vendor} {i.model}".strip() or None
        return TrackerInfo(backend="serial", identity=self.identity, model=model, serial=i.serial or None,
                           software_version=i.firmware or None)

    def _late_frame(self, wait_s: float) -> bool:
        """After the last try: does a well-formed frame still arrive within wait_s (a slow tracker)?"""
        deadline = time.monotonic() + wait_s
        while (left := deadline - time.monotonic()) > 0:
            raw = self.link.read_line(left)
            if raw is None:
                return False
            try:
                decode_reply(raw)
                return True
            except FrameError:
                continue
        return False

    def _connect_error(self, e: NoValidReply, late: bool) -> DriverError:
        """Silent, slow (valid frames, but late) or foreign (bytes, never a valid frame): each its message."""
        t = self.link.timeout_s
        if late:  # it speaks the protocol, only later than we wait
            return DriverError(
                f"tracker on {self.url} answers too slowly: no reply within {t:g} s in {self.retries + 1} "
                f"tries, its replies came late (raise the timeout, e.g. serial:PORT?timeout_s={2 * t:g})")
        if e.silent:
            return DriverError(
                f"no answer from tracker on {self.url} within {t * (self.retries + 1):g} s "
                f"(is it powered, on this port, at {self.link.baudrate} baud?)")
        return DriverError(f"tracker on {self.url} does not speak the protocol (or is not at "
                           f"{self.link.baudrate} baud): {e}")

    def close(self) -> None:
        self.link.close()

    def __enter__(self) -> SerialTracker:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- queries ------------------------------------------------------------------------------------------
    def _next_seq(self) -> int:
        self._seq = (self._seq + 1) % SEQ_MOD
        return self._seq

    def _query(self, name: str, kind: type, *args: int, retries: int | None = None) -> tuple:
        """Single-line request/reply; a reply of another kind or sequence is skipped as stale."""
        seqs: list[int] = []

        def make(_attempt: int) -> bytes:
            seqs.append(self._next_seq())
            return encode_command(name, seqs[-1], *args)

        def accept(raw: bytes):
            msg, _ = decode_reply(raw)
            self._valid_frames += 1
            if _garbled_command(msg):
                raise FrameError(f"tracker could not read {name}: {msg.code} {msg.message}")
            if msg.seq != seqs[-1]:
                return None
            if isinstance(msg, Error):
                raise FrameError(f"tracker refused {name}: {msg.code} {msg.message}")
            return msg if isinstance(msg, kind) else None

        return self.link.query(make, accept, self.retries if retries is None else retries)

    def status(self) -> TrackerStatus:
        if not self.link.is_open:
            return TrackerStatus(connected=False, state=TrackerState.ERROR, identity=self.identity)
        try:
            st, _ = self._query("ST", Status)
        except NoValidReply as e:
            if e.silent:
                raise ConnectionLost(f"tracker on {self.url} stopped answering: {e}") from None
            raise DriverError(f"tracker on {self.url}: status: {e}") from None
        return TrackerStatus(True, st.state, self.identity, st.temperature_c)

    # ---- measurement --------------------------------------------------------------------------------------
    def rate_hz(self, rate_hz: float | None = None) -> float:
        """Samples a second the deadline counts on: the slower of the tracker's rate (sample_rate_hz, or a
        stream's rate_hz) and what the link carries (POINT_LINE_BYTES at 10 bits a byte of the baud)."""
        return min(self.sample_rate_hz if rate_hz is None else rate_hz,
                   self.link.baudrate / (10 * POINT_LINE_BYTES))

    def deadline_s(self, n_samples: int, rate_hz: float | None = None) -> float:
        """The most a measure(h, n_samples) (or stream at rate_hz) may take: n / rate + margin, the margin
        retries x n / rate + (retries + 1) x timeout_s + retries x state_wait_s (room for every retry)."""
        burst_s = n_samples / self.rate_hz(rate_hz)  # = (retries + 1) tries of a burst and a timeout
        return (self.retries + 1) * (burst_s + self.link.timeout_s) + self.retries * self.state_wait_s

    def measure(self, holder: int, n_samples: int = 50, aim: Aim | None = None) -> Measurement:
        """Average n_samples valid samples of the SMR in `holder` (1..3), within deadline_s(n_samples).
        The line protocol labels holders itself: `aim` is accepted and ignored.

        Raises MeasurementFailed (out of range, instrument error, retries used up; MeasurementOverdue when
        the deadline passed, naming what came instead of samples), ConnectionLost (no byte came back).
        """
        if holder not in HOLDERS:
            raise InputError(f"holder must be one of {HOLDERS}, got {holder}")
        if not 1 <= n_samples <= MAX_SAMPLES:
            raise InputError(f"n_samples must be 1..{MAX_SAMPLES}, got {n_samples}")
        limit = self.deadline_s(n_samples)
        deadline = time.monotonic() + limit
        samples: list[tuple[float, float, float]] = []
        faults: list[str] = []
        seen = _Received()
        silent_bursts = 0
        state = TrackerState.OK
        for attempt in range(self.retries + 1):
            if attempt and self.state_wait_s > 0 and state is not TrackerState.OK:
                time.sleep(max(0.0, min(self.state_wait_s, deadline - time.monotonic())))
            burst = self._burst(holder, n_samples - len(samples), faults, seen, deadline)
            state = burst.state
            silent_bursts += burst.silent
            if state is TrackerState.OUT_OF_RANGE or state is TrackerState.ERROR:
                raise MeasurementFailed(f"tracker: {faults[-1]}")
            if state is TrackerState.OK:
                samples = self._plausible(samples + burst.samples, holder, faults)
            if len(samples) == n_samples:
                pts = np.asarray(samples, dtype=float)
                return Measurement(
                    point_mm=pts.mean(axis=0),
                    std_mm=pts.std(axis=0, ddof=1) if n_samples > 1 else np.zeros(3),
                    n_samples=n_samples,
                    state=TrackerState.OK,
                    holder=holder,
                    samples_mm=pts,
                    faults=tuple(faults),
                )
            if burst.overdue:
                break
        if silent_bursts == attempt + 1:
            raise ConnectionLost(
                f"tracker on {self.url} stopped answering (no bytes in {attempt + 1} tries of "
                f"{self.link.timeout_s:g} s) while measuring holder {holder}"
            )
        if burst.overdue:
            raise self._overdue(f"tracker: holder {holder}", limit, n_samples, None, len(samples), seen,
                                faults)
        last = _text(faults[-1], holder) if faults else "none"
        raise MeasurementFailed(
            f"tracker: holder {holder}: {len(samples)} of {n_samples} valid samples after "
            f"{self.retries + 1} tries; last fault: {last}"
        )

    def _overdue(self, what: str, limit: float, n: int, rate_hz: float | None, valid: int, seen: _Received,
                 faults: list[str]) -> MeasurementOverdue:
        rate = self.rate_hz(rate_hz)
        margin = limit - n / rate
        return MeasurementOverdue(
            f"{what}: deadline of {limit:.3g} s passed ({n} samples at {rate:.4g}/s + {margin:.3g} s margin) "
            f"with {valid} of {n} valid samples; received instead: {seen.describe(self._seq)}",
            tuple(faults), limit)

    def _plausible(self, samples: list[tuple[float, float, float]], holder: int,
                   faults: list[str]) -> list[tuple[float, float, float]]:
        """Drop samples farther than plausible_mm from the median (needs 3 or more): the guard behind the
        CRC for a corrupted line whose checksum happens to match."""
        if len(samples) < 3:
            return samples
        pts = np.asarray(samples, dtype=float)
        off = np.linalg.norm(pts - np.median(pts, axis=0), axis=1)
        bad = off > self.plausible_mm
        if not bad.any():
            return samples
        faults.extend(f"holder {holder}: implausible sample dropped ({d:.4g} mm from the median; limit "
                      f"{self.plausible_mm:g} mm)" for d in off[bad])  # one entry per discarded line
        return [s for s, b in zip(samples, bad, strict=True) if not b]

    def stream(self, holder: int, n_samples: int, rate_hz: int = 1000) -> Measurement:
        """n_samples streamed samples of holder, in time order (e.g. to watch a moving SMR).

        Bad lines are skipped and noted; state errors during the stream are noted and the stream goes on;
        more than `retries` consecutive timeouts end it with MeasurementFailed / ConnectionLost, and so does
        deadline_s(n_samples, rate_hz) (MeasurementOverdue; the SX that stops the stream then gets one try,
        at most timeout_s more).
        """
        if holder not in HOLDERS or not 1 <= rate_hz <= 10_000 or n_samples < 1:
            raise InputError(f"stream: bad holder {holder}, rate {rate_hz}/s or count {n_samples}")
        limit = self.deadline_s(n_samples, rate_hz)
        deadline = time.monotonic() + limit
        try:
            ack, faults = self._query("SS", Ack, holder, rate_hz)
        except NoValidReply as e:
            raise MeasurementFailed(f"tracker: holder {holder}: stream not started: {e}") from None
        got: list[tuple[float, float, float]] = []
        seen = _Received()
        misses = 0
        done = False
        try:
            while len(got) < n_samples:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise self._overdue(f"tracker: holder {holder}: stream", limit, n_samples, rate_hz,
                                        len(got), seen, faults)
                raw = self.link.read_line(min(self.link.timeout_s, left))
                if raw is None:
                    if left < self.link.timeout_s:
                        continue  # the deadline, not a timeout
                    misses += 1
                    faults.append(f"holder {holder}: stream timeout after {len(got)} samples")
                    if misses > self.retries:
                        raise MeasurementFailed(f"tracker: holder {holder}: stream stalled; {faults[-1]}")
                    continue
                misses = 0
                try:
                    msg, _ = decode_reply(raw)
                except FrameError as e:
                    seen.noise[_reason(e)] += 1
                    faults.append(f"holder {holder}: discarded line ({e}): {raw[:48]!r}")
                    continue
                if isinstance(msg, Point) and msg.seq == ack.seq and msg.holder == holder:
                    got.append(msg.xyz_mm)
                elif isinstance(msg, Error):
                    seen.states[msg.code] += 1
                    faults.append(f"holder {holder}: state {msg.code}: {_text(msg.message, holder)}")
                elif msg.seq != ack.seq:
                    seen.other_seq[msg.seq] += 1
                    faults.append(f"holder {holder}: stale reply skipped (seq {msg.seq}, want {ack.seq})")
                else:
                    seen.other += 1
                    faults.append(f"holder {holder}: unexpected reply skipped: {raw[:48]!r}")
            done = True
        finally:
            if self.link.is_open:
                try:  # samples still in flight are skipped there: not faults of this data
                    self._query("SX", Ack, retries=self.retries if done else 0)
                except NoValidReply as e:
                    faults.append(f"stream stop not acknowledged: {e}")
        pts = np.asarray(got, dtype=float)
        std = pts.std(axis=0, ddof=1) if n_samples > 1 else np.zeros(3)
        return Measurement(pts.mean(axis=0), std, n_samples, TrackerState.OK, holder, pts, tuple(faults))

    def _burst(self, holder: int, k: int, faults: list[str], seen: _Received, deadline: float) -> _Burst:
        """Ask for k samples once, until the burst ends or time.monotonic() reaches `deadline`.

        Outcome OK means the burst ended (EN), timed out or is overdue: the caller keeps the valid samples
        and asks again for the missing ones. Any other state means the burst's samples must not be used.
        Every line not used is noted in `faults` (and tallied in `seen`).
        """
        if self.link.reset_input():
            faults.append("stale input discarded")
        seq = self._next_seq()
        before = self.link.bytes_in
        got: dict[int, tuple[float, float, float]] = {}

        def end(state: TrackerState = TrackerState.OK, overdue: bool = False) -> _Burst:
            return _Burst(list(got.values()), state, self.link.bytes_in == before, overdue)

        if time.monotonic() >= deadline:
            return end(overdue=True)
        self.link.write_line(encode_command("MS", seq, holder, k))
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                faults.append(f"holder {holder}: deadline passed after {len(got)} of {k} samples")
                return end(overdue=True)
            raw = self.link.read_line(min(self.link.timeout_s, left))
            if raw is None:
                if left < self.link.timeout_s:
                    continue  # the read stopped at the deadline: not a timeout
                faults.append(f"holder {holder}: timeout after {len(got)} of {k} samples")
                return end()
            try:
                msg, garbage = decode_reply(raw)
            except FrameError as e:
                seen.noise[_reason(e)] += 1
                faults.append(f"holder {holder}: discarded line ({e}): {raw[:48]!r}")
                continue
            if garbage:
                faults.append(f"holder {holder}: garbage before frame skipped")
            if _garbled_command(msg):  # `---`: our MS arrived unreadable (input was reset before it)
                faults.append(f"holder {holder}: tracker rejected command: {msg.code} {msg.message}")
                got.clear()
                return end()
            if msg.seq != seq:
                seen.other_seq[msg.seq] += 1
                faults.append(f"holder {holder}: stale reply skipped (seq {msg.seq}, want {seq})")
            elif isinstance(msg, Point) and msg.holder == holder and 0 <= msg.index < k:
                if msg.index in got:
                    seen.other += 1
                    faults.append(f"holder {holder}: duplicate sample {msg.index} skipped")
                else:
                    got[msg.index] = msg.xyz_mm
            elif isinstance(msg, End) and msg.holder == holder:
                if len(got) < k:
                    faults.append(f"holder {holder}: {k - len(got)} of {k} samples lost in transit")
                return end()
            elif isinstance(msg, Error):
                state = msg.state
                got.clear()  # the samples of a burst that ends in an error are not used
                if state is None:  # our command was garbled on the way: resend
                    faults.append(f"holder {holder}: tracker rejected command: {msg.code} {msg.message}")
                    return end()
                seen.states[msg.code] += 1
                faults.append(f"holder {holder}: state {state.value}: {_text(msg.message, holder)}")
                return end(state)
            else:
                seen.other += 1
                faults.append(f"holder {holder}: unexpected reply skipped: {raw[:48]!r}")


def _reason(e: FrameError) -> str:
    """Why a line is not a frame, without its details (`line too long (300 bytes)` -> `line too long`)."""
    return str(e).split(" (")[0]


def _text(message: str, holder: int) -> str:
    """A tracker's error message without its own 'holder H: ' prefix (ours names the holder once)."""
    return message.removeprefix(f"holder {holder}: ")


def _garbled_command(msg: object) -> TypeGuard[Error]:
    """An `ER,---` reply: the tracker could not read the command's sequence number, so it cannot echo it.

    Input is discarded before every command and host and tracker take turns, so it answers the command
    just sent: resend at once instead of skipping it as stale and waiting out the timeout.
    """
    return isinstance(msg, Error) and msg.seq < 0 and msg.state is None
