"""Line transport over a pyserial port: terminators, timeouts, logging, bounded retries. No instrument logic.

The port is opened with `serial.serial_for_url`, so a device path (/dev/ttyUSB0, /dev/pts/N) and every
pyserial URL (socket://host:port, spy://..., hwgrep://..., and the emulator's simtracker://name) work.
Reads are buffered by chunk (not byte by byte) and split on the terminator here, in one place.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import TypeVar

import serial

from drivers.base import ConnectionLost, DriverError, one_line
from drivers.tracker_protocol import MAX_LINE, TERMINATOR, FrameError

log = logging.getLogger("localcal.serial")
T = TypeVar("T")

try:  # a vanished tty makes pyserial's tcflush/tcsetattr raise termios.error, which is not an OSError
    import termios

    PORT_ERRORS: tuple[type[BaseException], ...] = (serial.SerialException, OSError, termios.error)
except ImportError:  # Windows
    PORT_ERRORS = (serial.SerialException, OSError)


class NoValidReply(DriverError):
    """Every attempt of a query failed; `faults` lists why, `silent` is True if not one byte came back."""

    def __init__(self, message: str, faults: list[str], silent: bool) -> None:
        super().__init__(message)
        self.faults = faults
        self.silent = silent


class SerialAdapter:
    """One serial line: write_line / read_line with a per-line timeout, and query() with retries."""

    def __init__(
        self,
        url: str,
        baudrate: int = 115200,
        timeout_s: float = 1.0,
        terminator: bytes = TERMINATOR,
        max_line: int = MAX_LINE,
        poll_s: float = 0.02,
    ) -> None:
        self.url = url
        self.baudrate = baudrate
        self.timeout_s = timeout_s
        self.terminator = terminator
        self.max_line = max_line
        self.poll_s = min(poll_s, timeout_s)
        self.bytes_in = 0
        self.bytes_out = 0
        self._port: serial.SerialBase | None = None
        self._buf = bytearray()

    # ---- port ---------------------------------------------------------------------------------------------
    @property
    def is_open(self) -> bool:
        return self._port is not None and self._port.is_open

    def open(self) -> None:
        if self.is_open:
            return
        try:
            self._port = serial.serial_for_url(
                self.url, baudrate=self.baudrate, timeout=self.poll_s, write_timeout=self.timeout_s
            )
        except PORT_ERRORS + (ValueError,) as e:
            raise DriverError(f"cannot open serial port {self.url}: {one_line(e)}") from None
        self._buf.clear()
        log.debug("opened %s at %d baud", self.url, self.baudrate)

    def close(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except PORT_ERRORS:
                pass  # closing a port that already vanished is not an error

    def _require(self) -> serial.SerialBase:
        if self._port is None or not self._port.is_open:
            raise ConnectionLost(f"serial port {self.url} is not open; connect first")
        return self._port

    def _lost(self, e: BaseException) -> ConnectionLost:
        self.close()
        return ConnectionLost(f"lost serial port {self.url}: {one_line(e)}")

    # ---- lines --------------------------------------------------------------------------------------------
    def write_line(self, line: bytes) -> None:
        port = self._require()
        data = line + self.terminator
        try:
            port.write(data)
            port.flush()
        except PORT_ERRORS as e:
            raise self._lost(e) from None
        self.bytes_out += len(data)
        log.debug("%s > %r", self.url, line)

    def read_line(self, timeout_s: float | None = None) -> bytes | None:
        """Next line without its terminator, or None if no whole line came within the timeout.

        A line longer than max_line is returned (truncated) as soon as it is that long, so that garbage
        without terminators cannot grow the buffer; it will fail to decode.
        """
        port = self._require()
        deadline = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
        while True:
            i = self._buf.find(self.terminator)
            if i >= 0:
                line = bytes(self._buf[:i])
                del self._buf[: i + len(self.terminator)]
                log.debug("%s < %r", self.url, line)
                return line
            if len(self._buf) >= self.max_line:
                line = bytes(self._buf[: self.max_line])
                del self._buf[: self.max_line]
                return line
            if time.monotonic() >= deadline:
                return None
            try:
                chunk = port.read(max(1, port.in_waiting))
            except PORT_ERRORS as e:
                raise self._lost(e) from None
            self.bytes_in += len(chunk)
            self._buf += chunk

    def reset_input(self) -> int:
        """Drop whatever is buffered or waiting (stale replies) before a new command; return the count."""
        port = self._require()
        try:
            dropped = len(self._buf) + port.in_waiting
            port.reset_input_buffer()
        except PORT_ERRORS as e:
            raise self._lost(e) from None
        self._buf.clear()
        return dropped

    # ---- request / reply with retries ---------------------------------------------------------------------
    def query(
        self, make_line: Callable[[int], bytes], accept: Callable[[bytes], T | None], retries: int
    ) -> tuple[T, list[str]]:
        """Send make_line(attempt), read until accept(line) gives a value; resend at most `retries` times.

        accept returns None for a well-formed line that is not the awaited reply (stale, other command):
        it is skipped and noted. A FrameError (corrupt, truncated, bad CRC) or a timeout ends the attempt.
        An attempt lasts at most timeout_s from its command, however many skipped lines keep coming, so a
        query takes at most (retries + 1) x timeout_s. Returns (value, faults seen, one per skipped or
        bad line and per timeout); raises NoValidReply after the last attempt.
        """
        faults: list[str] = []
        silent = True
        for attempt in range(retries + 1):
            if self.reset_input():
                faults.append("stale input discarded")
            before = self.bytes_in
            self.write_line(make_line(attempt))
            until = time.monotonic() + self.timeout_s
            skipped = 0
            while True:
                left = until - time.monotonic()
                raw = self.read_line(left) if left > 0 else None
                if raw is None:
                    other = f" ({skipped} other replies skipped)" if skipped else ""
                    faults.append(f"no {'valid ' if skipped else ''}reply within {self.timeout_s:g} s{other}")
                    break
                try:
                    value = accept(raw)
                except FrameError as e:
                    faults.append(f"bad line ({e}): {raw[:48]!r}")
                    break
                if value is not None:
                    return value, faults
                skipped += 1
                faults.append(f"unexpected reply skipped: {raw[:48]!r}")
            silent = silent and self.bytes_in == before
        raise NoValidReply(f"no valid reply after {retries + 1} attempts ({faults[-1]})", faults, silent)
