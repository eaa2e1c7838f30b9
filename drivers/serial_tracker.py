"""SerialTracker: drivers.base.Tracker over the ASCII line protocol (docs/tracker-protocol.md).

Instrument logic only (what to ask, what a reply means, when to retry); the line transport is SerialAdapter.
A line that fails framing, CRC or field formats is never data: it is noted in Measurement.faults and the
missing samples are asked for again, at most `retries` times per call. Beam broken / not locked / busy are
retried after `state_wait_s` (the samples of that burst are dropped: the SMR may have moved); out of range
is final. Nothing but timeouts on every attempt means the tracker stopped answering: ConnectionLost.

Second guard behind the CRC (which lets about 1 in 65,536 multi-bit corruptions through): a sample farther
than `plausible_mm` from the median of the call's samples of that SMR (at least 3) is dropped as a fault
and asked for again, so a corrupted line that passes the CRC moves an average of N samples by less than
plausible_mm / N.
"""

from __future__ import annotations

import time

import numpy as np

from drivers.base import (
    ConnectionLost,
    DriverError,
    Measurement,
    MeasurementFailed,
    TrackerState,
    TrackerStatus,
)
from drivers.serial_adapter import NoValidReply, SerialAdapter
from drivers.tracker_protocol import (
    HOLDERS,
    MAX_SAMPLES,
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

PLAUSIBLE_MM = 0.5  # a static SMR's samples scatter by tens of um; a corrupted digit moves one by far more


class SerialTracker:
    """A laser tracker on a serial line. Use as a context manager, or connect() / close()."""

    def __init__(
        self,
        url: str,
        baudrate: int = 115200,
        timeout_s: float = 1.0,
        retries: int = 3,
        state_wait_s: float = 0.2,
        plausible_mm: float = PLAUSIBLE_MM,
    ) -> None:
        if retries < 0:
            raise ValueError(f"retries must be >= 0, got {retries}")
        self.url = url
        self.retries = retries
        self.state_wait_s = state_wait_s
        self.plausible_mm = plausible_mm
        self.link = SerialAdapter(url, baudrate=baudrate, timeout_s=timeout_s)
        self.identity = ""
        self._seq = 0
        self._valid_frames = 0  # well-formed frames seen (tells a slow tracker from one speaking garbage)

    # ---- lifecycle ----------------------------------------------------------------------------------------
    def connect(self) -> None:
        self.link.open()
        frames = self._valid_frames
        try:
            ident, _ = self._query("ID", Identity)
        except NoValidReply as e:
            late = self._valid_frames > frames or self._late_frame(2 * self.link.timeout_s)
            self.link.close()
            raise self._connect_error(e, late) from None
        self.identity = ident.text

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

    def _query(self, name: str, kind: type, *args: int) -> tuple:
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

        return self.link.query(make, accept, self.retries)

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
    def measure(self, holder: int, n_samples: int = 50) -> Measurement:
        """Average n_samples valid samples of the SMR in `holder` (1..3). Raises MeasurementFailed."""
        if holder not in HOLDERS:
            raise ValueError(f"holder must be one of {HOLDERS}, got {holder}")
        if not 1 <= n_samples <= MAX_SAMPLES:
            raise ValueError(f"n_samples must be 1..{MAX_SAMPLES}, got {n_samples}")
        samples: list[tuple[float, float, float]] = []
        faults: list[str] = []
        silent_bursts = 0
        state = TrackerState.OK
        for attempt in range(self.retries + 1):
            if attempt and self.state_wait_s > 0 and state is not TrackerState.OK:
                time.sleep(self.state_wait_s)
            got, state, silent = self._burst(holder, n_samples - len(samples), faults)
            silent_bursts += silent
            if state is TrackerState.OUT_OF_RANGE or state is TrackerState.ERROR:
                raise MeasurementFailed(f"tracker: {faults[-1]}")
            if state is TrackerState.OK:
                samples = self._plausible(samples + got, holder, faults)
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
        if silent_bursts == self.retries + 1:
            raise ConnectionLost(
                f"tracker on {self.url} stopped answering (no bytes in {self.retries + 1} tries of "
                f"{self.link.timeout_s:g} s) while measuring holder {holder}"
            )
        last = _text(faults[-1], holder) if faults else "none"
        raise MeasurementFailed(
            f"tracker: holder {holder}: {len(samples)} of {n_samples} valid samples after "
            f"{self.retries + 1} tries; last fault: {last}"
        )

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
        faults.append(f"holder {holder}: {int(bad.sum())} implausible sample(s) dropped (up to "
                      f"{off.max():.4g} mm from the median; limit {self.plausible_mm:g} mm)")
        return [s for s, b in zip(samples, bad, strict=True) if not b]

    def stream(self, holder: int, n_samples: int, rate_hz: int = 1000) -> Measurement:
        """n_samples streamed samples of holder, in time order (e.g. to watch a moving SMR).

        Bad lines are skipped and noted; state errors during the stream are noted and the stream goes on;
        more than `retries` consecutive timeouts end it with MeasurementFailed / ConnectionLost.
        """
        if holder not in HOLDERS or not 1 <= rate_hz <= 10_000 or n_samples < 1:
            raise ValueError(f"stream: bad holder {holder}, rate {rate_hz}/s or count {n_samples}")
        try:
            ack, faults = self._query("SS", Ack, holder, rate_hz)
        except NoValidReply as e:
            raise MeasurementFailed(f"tracker: holder {holder}: stream not started: {e}") from None
        got: list[tuple[float, float, float]] = []
        misses = 0
        try:
            while len(got) < n_samples:
                raw = self.link.read_line()
                if raw is None:
                    misses += 1
                    faults.append(f"holder {holder}: stream timeout after {len(got)} samples")
                    if misses > self.retries:
                        raise MeasurementFailed(f"tracker: holder {holder}: stream stalled; {faults[-1]}")
                    continue
                misses = 0
                try:
                    msg, _ = decode_reply(raw)
                except FrameError as e:
                    faults.append(f"holder {holder}: discarded line ({e}): {raw[:48]!r}")
                    continue
                if isinstance(msg, Point) and msg.seq == ack.seq and msg.holder == holder:
                    got.append(msg.xyz_mm)
                elif isinstance(msg, Error):
                    faults.append(f"holder {holder}: state {msg.code}: {_text(msg.message, holder)}")
        finally:
            if self.link.is_open:
                try:  # samples still in flight are skipped there: not faults of this data
                    self._query("SX", Ack)
                except NoValidReply as e:
                    faults.append(f"stream stop not acknowledged: {e}")
        pts = np.asarray(got, dtype=float)
        std = pts.std(axis=0, ddof=1) if n_samples > 1 else np.zeros(3)
        return Measurement(pts.mean(axis=0), std, n_samples, TrackerState.OK, holder, pts, tuple(faults))

    def _burst(
        self, holder: int, k: int, faults: list[str]
    ) -> tuple[list[tuple[float, float, float]], TrackerState, bool]:
        """Ask for k samples once; return (valid samples, outcome state, silent?), faults appended.

        Outcome OK means the burst ended (EN) or timed out: the caller keeps the valid samples and asks
        again for the missing ones. Any other state means the burst's samples must not be used.
        """
        if self.link.reset_input():
            faults.append("stale input discarded")
        seq = self._next_seq()
        before = self.link.bytes_in
        self.link.write_line(encode_command("MS", seq, holder, k))
        got: dict[int, tuple[float, float, float]] = {}
        while True:
            raw = self.link.read_line()
            if raw is None:
                faults.append(f"holder {holder}: timeout after {len(got)} of {k} samples")
                return list(got.values()), TrackerState.OK, self.link.bytes_in == before
            try:
                msg, garbage = decode_reply(raw)
            except FrameError as e:
                faults.append(f"holder {holder}: discarded line ({e}): {raw[:48]!r}")
                continue
            if garbage:
                faults.append(f"holder {holder}: garbage before frame skipped")
            if _garbled_command(msg):  # `---`: our MS arrived unreadable (input was reset before it)
                faults.append(f"holder {holder}: tracker rejected command: {msg.code} {msg.message}")
                return [], TrackerState.OK, False
            if msg.seq != seq:
                faults.append(f"holder {holder}: stale reply skipped (seq {msg.seq}, want {seq})")
            elif isinstance(msg, Point) and msg.holder == holder and 0 <= msg.index < k:
                if msg.index in got:
                    faults.append(f"holder {holder}: duplicate sample {msg.index} skipped")
                else:
                    got[msg.index] = msg.xyz_mm
            elif isinstance(msg, End) and msg.holder == holder:
                if len(got) < k:
                    faults.append(f"holder {holder}: {k - len(got)} of {k} samples lost in transit")
                return list(got.values()), TrackerState.OK, False
            elif isinstance(msg, Error):
                state = msg.state
                if state is None:  # our command was garbled on the way: resend
                    faults.append(f"holder {holder}: tracker rejected command: {msg.code} {msg.message}")
                    return [], TrackerState.OK, False
                faults.append(f"holder {holder}: state {state.value}: {_text(msg.message, holder)}")
                return [], state, False
            else:
                faults.append(f"holder {holder}: unexpected reply skipped: {raw[:48]!r}")


def _text(message: str, holder: int) -> str:
    """A tracker's error message without its own 'holder H: ' prefix (ours names the holder once)."""
    return message.removeprefix(f"holder {holder}: ")


def _garbled_command(msg: object) -> bool:
    """An `ER,---` reply: the tracker could not read the command's sequence number, so it cannot echo it.

    Input is discarded before every command and host and tracker take turns, so it answers the command
    just sent: resend at once instead of skipping it as stale and waiting out the timeout.
    """
    return isinstance(msg, Error) and msg.seq < 0 and msg.state is None
