"""A laser-tracker emulator speaking docs/tracker-protocol.md, physically coupled to the simulated cell.

Layers (after lsst-ts ts_lasertracker's mock_t2sa): TrackerEmulator holds a dispatch table of command
handlers and physical state (warm-up, busy while streaming, beam) and turns one received line into reply
bytes: `handle_line(bytes) -> bytes` is the transport-free core, with seeded fault injection (FaultPlan);
poll() gives what it sends unasked (stream samples, the flow of a `babble` / `wrong_seq` fault).
Two transports serve it: PtyServer on a real pseudo-terminal (os.openpty, raw mode, optional byte-time
pacing so a nominal baud rate means something), and the in-process pyserial URL `simtracker://NAME`
(importing this module registers it; bind(NAME, emulator) attaches an emulator) for fast unit tests.
Run standalone: `localcal sim tracker [--cell cell.toml] [--state FILE]`.
"""

from __future__ import annotations

import os
import select
import sys
import termios
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Protocol
from urllib.parse import urlsplit

import numpy as np
import serial
from serial.serialutil import PortNotOpenError, SerialBase, SerialException

from calib.errors import InputError
from drivers.base import TrackerState
from drivers.tracker_protocol import (
    MAX_SAMPLES,
    SEQ_MOD,
    STATE_TO_CODE,
    TERMINATOR,
    Command,
    FrameError,
    decode_command,
    encode_ack,
    encode_end,
    encode_error,
    encode_identity,
    encode_points,
    encode_status,
    parse_holder_count,
)


class LineFault(StrEnum):
    """What a fault does to one reply line (FaultPlan.at_line, p_*)."""

    DROP = "drop"
    GARBAGE = "garbage"
    TRUNCATE = "truncate"
    BAD_CRC = "bad_crc"
    CORRUPT = "corrupt"


class CommandFault(StrEnum):
    """What a fault does to one command or its whole reply (FaultPlan.at_command, p_*)."""

    BEAM = "beam"
    LATENCY = "latency"
    IGNORE = "ignore"
    DISCONNECT = "disconnect"
    SILENT = "silent"
    BABBLE = "babble"
    WRONG_SEQ = "wrong_seq"


LINE_FAULTS = tuple(LineFault)  # in the order of FaultPlan's p_* line probabilities
COMMAND_FAULTS = tuple(CommandFault)
# from that command on it talks without listening, until cleared
BABBLE_FAULTS = (CommandFault.BABBLE, CommandFault.WRONG_SEQ)
MAX_BAUD = 4_000_000  # the highest nominal rate the pty server paces (pyserial/termios go up to 4 Mbaud)
_STATE_TEXT = {
    TrackerState.BEAM_BROKEN: "beam broken (SMR faces away or line of sight blocked)",
    TrackerState.NOT_LOCKED: "not locked (target moving or settling)",
    TrackerState.OUT_OF_RANGE: "out of range",
    TrackerState.BUSY: "busy",
    TrackerState.ERROR: "instrument error",
}


class MeasuredCell(Protocol):
    """What the emulator needs of drivers.sim.cell.Cell (a stand-in with these two is enough)."""

    def measure(
        self, holder: int, n_samples: int, rng: np.random.Generator | None = None
    ) -> tuple[np.ndarray, TrackerState]: ...


@dataclass
class FaultPlan:
    """Seeded faults. p_* are probabilities (per reply line for line faults, per command otherwise).

    at_line: {reply line number (0-based, counted over the emulator's life): line fault}.
    at_command: {command number (0-based): command fault}. 'disconnect' closes the transport (pty master
    closed, URL port raises), 'silent' stops answering for good, 'ignore' drops that one command,
    'beam' breaks the beam partway through that MS burst, 'latency' delays that reply by latency_s.
    'babble' and 'wrong_seq' replace that command's reply by an endless flow, `babble_bytes_s` bytes a
    second (the default fills a 115200-baud line), and every later command goes unanswered until
    TrackerEmulator.clear_faults(): 'babble' is random noise (binary, CR/LF or not, some starting like a
    frame), 'wrong_seq' well-formed PT/EN frames of the previous sequence number (a tracker replaying an
    old burst). Lines keep coming, so only a deadline ends the wait for the reply.
    """

    seed: int = 0
    p_drop: float = 0.0
    p_garbage: float = 0.0
    p_truncate: float = 0.0
    p_bad_crc: float = 0.0
    p_corrupt: float = 0.0
    p_beam: float = 0.0
    p_latency: float = 0.0
    p_ignore: float = 0.0
    latency_s: float = 0.05
    babble_bytes_s: float = 11_520.0
    at_line: dict[int, LineFault] = field(default_factory=dict)  # names (str) are taken too
    at_command: dict[int, CommandFault] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for where, kinds, table in (("at_line", LINE_FAULTS, self.at_line), ("at_command", COMMAND_FAULTS,
                                                                              self.at_command)):
            bad = [k for k in table.values() if k not in kinds]
            if bad:
                raise InputError(f"FaultPlan.{where}: unknown fault {bad[0]!r} (known: {', '.join(kinds)})")
        # the names as their enum members (a StrEnum member is its name as str, so both spellings compare)
        self.at_line = {n: LineFault(k) for n, k in self.at_line.items()}
        self.at_command = {n: CommandFault(k) for n, k in self.at_command.items()}
        for name in ("p_drop", "p_garbage", "p_truncate", "p_bad_crc", "p_corrupt", "p_beam", "p_latency",
                     "p_ignore"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise InputError(f"FaultPlan.{name} must be in [0, 1], got {getattr(self, name)}")
        if not self.babble_bytes_s > 0:
            raise InputError(f"FaultPlan.babble_bytes_s must be > 0, got {self.babble_bytes_s}")


@dataclass(frozen=True)
class Reply:
    data: bytes  # reply bytes with terminators (possibly damaged by faults)
    delay_s: float = 0.0  # how long the instrument takes before the first byte
    disconnect: bool = False  # the transport must drop the link after this


@dataclass
class _Babble:
    """An endless flow after a `babble` / `wrong_seq` fault: `frames` cycled (wrong_seq) or noise."""

    kind: CommandFault
    t0: float
    frames: list[bytes]
    sent: int = 0  # bytes so far (paces the flow at FaultPlan.babble_bytes_s)
    next: int = 0  # next frame of `frames`


@dataclass
class _Stream:
    seq: int
    holder: int
    period_s: float
    next_t: float
    index: int = 0


class TrackerEmulator:
    """Protocol + physical state + fault injection, no transport."""

    def __init__(
        self,
        cell: MeasuredCell,
        faults: FaultPlan | None = None,
        warmup_s: float = 0.0,
        sample_rate_hz: float = 0.0,
        temperature_c: float = 20.0,
        identity: str | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.cell = cell
        self.faults = faults or FaultPlan()
        self._rng = np.random.default_rng([self.faults.seed, 7])
        self.sample_rate_hz = sample_rate_hz
        self.temperature_c = temperature_c
        # a drivers.sim.cell.Cell's config names its tracker; a MeasuredCell stand-in need not have one
        configured: str | None = getattr(getattr(cell, "config", None), "identity", None)
        ident = identity or configured or "SIMTRACKER,localcal-sim,0001"
        parts = (ident.split(",") + ["", "", ""])[:3]
        self.identity = (*parts, "emu-1.0")
        self._clock = clock
        self._ready_t = clock() + warmup_s
        self._stream: _Stream | None = None
        self._babble: _Babble | None = None
        self.silent = False
        self.commands = 0  # commands received (numbering for at_command)
        self.lines_out = 0  # reply lines produced (numbering for at_line)
        self.injected: list[tuple[int, LineFault | CommandFault]] = []  # (command number, fault) injected
        self.generated: list[np.ndarray] = []  # every sample produced (as rounded on the wire), before damage
        self._handlers: dict[str, Callable[[Command], list[bytes]]] = {
            "ID": self._on_id, "ST": self._on_st, "MS": self._on_ms, "SS": self._on_ss, "SX": self._on_sx,
        }

    # ---- state -----------------------------------------------------------------------------------------
    @property
    def warming_up(self) -> bool:
        return self._clock() < self._ready_t

    def _state(self) -> TrackerState:
        return TrackerState.BUSY if self.warming_up else TrackerState.OK

    def _busy(self, cmd: Command) -> list[bytes] | None:
        if self.warming_up:
            return [encode_error(cmd.seq, "BUSY", f"warming up, {self._ready_t - self._clock():.1f} s left")]
        if self._stream is not None:
            return [encode_error(cmd.seq, "BUSY", "streaming; send SX first")]
        return None

    # ---- handlers --------------------------------------------------------------------------------------
    def _on_id(self, cmd: Command) -> list[bytes]:
        return [encode_identity(cmd.seq, *self.identity)]

    def _on_st(self, cmd: Command) -> list[bytes]:
        return [encode_status(cmd.seq, self._state(), self.temperature_c)]

    def _on_ms(self, cmd: Command) -> list[bytes]:
        busy = self._busy(cmd)
        if busy:
            return busy
        holder, k = parse_holder_count(cmd, MAX_SAMPLES)
        samples, state = self.cell.measure(holder, k)
        if state is not TrackerState.OK:
            return [encode_error(cmd.seq, STATE_TO_CODE[state], f"holder {holder}: {_STATE_TEXT[state]}")]
        lines = encode_points(cmd.seq, holder, 0, samples)
        if self._command_fault(CommandFault.BEAM, self.faults.p_beam):
            cut = int(self._rng.integers(0, k))
            return lines[:cut] + [encode_error(cmd.seq, "BEAM", f"holder {holder}: beam broken mid-burst")]
        return lines + [encode_end(cmd.seq, holder, k)]

    def _on_ss(self, cmd: Command) -> list[bytes]:
        busy = self._busy(cmd)
        if busy:
            return busy
        holder, rate = parse_holder_count(cmd, 10_000)
        self._stream = _Stream(cmd.seq, holder, 1.0 / rate, self._clock())
        return [encode_ack(cmd.seq, "SS")]

    def _on_sx(self, cmd: Command) -> list[bytes]:
        self._stream = None
        return [encode_ack(cmd.seq, "SX")]

    # ---- the core --------------------------------------------------------------------------------------
    def handle_line(self, line: bytes) -> bytes:
        """Reply bytes for one received line (terminator stripped), faults applied; b'' = no reply."""
        return self.serve_line(line).data

    def serve_line(self, line: bytes) -> Reply:
        n = self.commands
        self.commands += 1
        if self.silent or self._babble is not None:  # a babbling tracker does not listen
            return Reply(b"")
        scheduled = self.faults.at_command.get(n)
        if scheduled in BABBLE_FAULTS:
            self.injected.append((n, scheduled))
            self._babble = self._start_babble(scheduled, line)
            return Reply(b"")
        if scheduled in (CommandFault.DISCONNECT, CommandFault.SILENT):
            self.injected.append((n, scheduled))
            self.silent = True
            return Reply(b"", disconnect=scheduled == CommandFault.DISCONNECT)
        if self._command_fault(CommandFault.IGNORE, self.faults.p_ignore):
            return Reply(b"")
        cmd = None
        try:
            cmd = decode_command(line.rstrip(b"\r"))
            lines = self._handlers[cmd.name](cmd)
        except FrameError as e:
            lines = [encode_error(None, "CRC", f"bad command line: {e}")]
        except ValueError as e:  # a command read whole but refused (ARG) echoes its sequence number
            code, _, text = str(e).partition(": ")
            seq = cmd.seq if cmd is not None else None
            lines = [encode_error(seq, code if code in ("SYNT", "ARG") else "SYNT", text or str(e))]
        delay = 0.0
        if self._command_fault(CommandFault.LATENCY, self.faults.p_latency):
            delay = self.faults.latency_s
        if self.sample_rate_hz > 0:
            delay += sum(ln.startswith(b"$PT") for ln in lines) / self.sample_rate_hz
        return Reply(self._emit(lines), delay)

    def clear_faults(self) -> None:
        """The fault is gone (cable fixed, tracker restarted): no more faults, babble or silence."""
        self.faults = FaultPlan(seed=self.faults.seed)
        self._babble = None
        self.silent = False

    def poll(self) -> bytes:
        """Everything the emulator sends unasked by now: stream samples and babble (transports call it)."""
        return self.poll_stream() + self._poll_babble()

    def _start_babble(self, kind: CommandFault, line: bytes) -> _Babble:
        frames: list[bytes] = []
        if kind == CommandFault.WRONG_SEQ:
            try:
                cmd = decode_command(line.rstrip(b"\r"))
                seq = cmd.seq
                holder, k = parse_holder_count(cmd, MAX_SAMPLES) if cmd.name == "MS" else (1, 50)
            except ValueError:  # FrameError included: an unreadable command, replay some old burst anyway
                seq, holder, k = 0, 1, 50
            old = (seq - 1) % SEQ_MOD
            samples, _ = self.cell.measure(holder, min(k, 50))
            frames = [ln + TERMINATOR for ln in encode_points(old, holder, 0, samples)]
            frames.append(encode_end(old, holder, len(samples)) + TERMINATOR)
        return _Babble(kind, self._clock(), frames)

    def _poll_babble(self) -> bytes:
        b = self._babble
        if b is None:
            return b""
        # at most 1 KiB a call: a paced pty (byte_time, low baud) is never more than about 1 s behind
        due = min(int((self._clock() - b.t0) * self.faults.babble_bytes_s) - b.sent, 1024)
        out = bytearray()
        while len(out) < due:
            if b.frames:
                out += b.frames[b.next]
                b.next = (b.next + 1) % len(b.frames)
            else:
                out += self._noise()
        b.sent += len(out)
        return bytes(out)

    def _noise(self) -> bytes:
        """One burst of line noise: 1-300 random bytes, a quarter of them after a `$PT,` (like a frame
        start), half of them ending in CR LF (so some lines are short, others run past MAX_LINE)."""
        rng = self._rng
        chunk = rng.integers(0, 256, int(rng.integers(1, 301)), dtype=np.uint8).tobytes()
        if rng.random() < 0.25:
            chunk = b"$PT," + chunk
        return chunk + (TERMINATOR if rng.random() < 0.5 else b"")

    def poll_stream(self) -> bytes:
        """Stream samples due by now (empty when not streaming)."""
        s = self._stream
        if s is None or self.silent:
            return b""
        now = self._clock()
        due = int((now - s.next_t) / s.period_s) + 1 if now >= s.next_t else 0
        if due == 0:
            return b""
        due = min(due, 1000)
        samples, state = self.cell.measure(s.holder, due)
        s.next_t += due * s.period_s
        if state is not TrackerState.OK:
            msg = f"holder {s.holder}: {_STATE_TEXT[state]}"
            return self._emit([encode_error(s.seq, STATE_TO_CODE[state], msg)])
        lines = encode_points(s.seq, s.holder, s.index, samples)
        s.index += due
        return self._emit(lines)

    def _command_fault(self, kind: CommandFault, p: float) -> bool:
        hit = self.faults.at_command.get(self.commands - 1) == kind or (p > 0 and self._rng.random() < p)
        if hit:
            self.injected.append((self.commands - 1, kind))
        return hit

    def _emit(self, lines: list[bytes]) -> bytes:
        """Join reply lines with terminators, damaging some of them as the fault plan says."""
        f = self.faults
        probs = np.array([f.p_drop, f.p_garbage, f.p_truncate, f.p_bad_crc, f.p_corrupt])
        cum = np.cumsum(probs)
        draws = self._rng.random(len(lines)) if cum[-1] > 0 else np.ones(len(lines))
        out = bytearray()
        for line, u in zip(lines, draws, strict=True):
            if line.startswith(b"$PT"):
                self.generated.append(np.array([float(v) for v in line[:-5].split(b",")[4:7]]))
            kind = f.at_line.get(self.lines_out)
            if kind is None and u < cum[-1]:
                kind = LINE_FAULTS[int(np.searchsorted(cum, u, side="right"))]
            self.lines_out += 1
            if kind is None:
                out += line + TERMINATOR
                continue
            self.injected.append((self.commands - 1, kind))
            out += self._damage(line, kind)
        return bytes(out)

    def _damage(self, line: bytes, kind: LineFault) -> bytes:
        rng = self._rng
        if kind == LineFault.DROP:
            return b""
        if kind == LineFault.GARBAGE:  # noise bytes somewhere in the line (may include CR/LF, `$`, anything)
            at = int(rng.integers(0, len(line) + 1))
            noise = rng.integers(0, 256, int(rng.integers(1, 9)), dtype=np.uint8).tobytes()
            return line[:at] + noise + line[at:] + TERMINATOR
        if kind == LineFault.TRUNCATE:  # cut short; half the time without terminator (glues to the next)
            cut = line[: int(rng.integers(1, len(line)))]
            return cut + (TERMINATOR if rng.random() < 0.5 else b"")
        if kind == LineFault.BAD_CRC:
            crc = int(line[-4:], 16) ^ int(rng.integers(1, 0x10000))
            return line[:-4] + b"%04X" % crc + TERMINATOR
        # corrupt: one bit flipped in one byte of the body
        b = bytearray(line)
        i = int(rng.integers(1, len(b) - 5))
        b[i] ^= 1 << int(rng.integers(0, 7))
        return bytes(b) + TERMINATOR


def _split_lines(buf: bytearray) -> list[bytes]:
    """Complete lines (CR LF or LF terminated) taken off the front of buf."""
    lines = []
    while (i := buf.find(b"\n")) >= 0:
        lines.append(bytes(buf[:i]).rstrip(b"\r"))
        del buf[: i + 1]
    return lines


# ---- transport 1: a real pseudo-terminal ------------------------------------------------------------------


class PtyServer:
    """Serves an emulator on a pseudo-terminal: point a client at `.path` (e.g. /dev/pts/5).

    byte_time=True paces writes at 10 bits per byte of the nominal `baud` (a pty itself has no speed).
    Use .start() (background thread) and .close(), or a `with` block; .serve_forever() runs in the caller.
    cpu_s is the CPU time the server thread used (time.thread_time), for the benchmark.
    """

    def __init__(self, emulator: TrackerEmulator, baud: int = 115200, byte_time: bool = False) -> None:
        if not 0 < baud <= MAX_BAUD:
            raise InputError(f"baud must be 1..{MAX_BAUD}, got {baud}")
        self.emulator = emulator
        self.baud = baud
        self.byte_time = byte_time
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no line editing, no CR/LF translation
        attrs = termios.tcgetattr(self._slave)
        speed = getattr(termios, f"B{baud}", None)
        if speed is not None:
            attrs[4] = attrs[5] = speed  # nominal only
            termios.tcsetattr(self._slave, termios.TCSANOW, attrs)
        os.set_blocking(self._master, False)
        self.path = os.ttyname(self._slave)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._free_t = 0.0
        self.cpu_s = 0.0
        self.disconnected = False

    def start(self) -> PtyServer:
        name = f"tracker-pty {self.path}"
        self._thread = threading.Thread(target=self.serve_forever, name=name, daemon=True)
        self._thread.start()
        return self

    def __enter__(self) -> PtyServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def serve_forever(self) -> None:
        buf = bytearray()
        t_cpu0 = time.thread_time()
        try:
            while not self._stop.is_set() and not self.disconnected:
                r, _, _ = select.select([self._master], [], [], 0.005)
                if r:
                    try:
                        buf += os.read(self._master, 4096)
                    except BlockingIOError:
                        pass
                    except OSError:
                        break
                for line in _split_lines(buf):
                    reply = self.emulator.serve_line(line)
                    if reply.delay_s > 0:
                        self._stop.wait(reply.delay_s)
                    self._write(reply.data)
                    if reply.disconnect:
                        self._hang_up()
                        break
                self._write(self.emulator.poll())
                self.cpu_s = time.thread_time() - t_cpu0
        finally:
            self.cpu_s = time.thread_time() - t_cpu0

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        chunk = 64 if self.byte_time else 4096
        while view and not self._stop.is_set() and not self.disconnected:
            if self.byte_time:
                self._free_t = max(self._free_t, time.monotonic())
                wait = self._free_t - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
            _, w, _ = select.select([], [self._master], [], 0.05)
            if not w:
                continue
            try:
                n = os.write(self._master, view[:chunk])
            except BlockingIOError:
                continue
            except OSError:
                return
            view = view[n:]
            if self.byte_time:
                self._free_t += n * 10.0 / self.baud

    def _hang_up(self) -> None:
        """The cable is pulled: close both ends we hold, so the client's reads fail (EIO)."""
        self.disconnected = True
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        if not self.disconnected:
            self._hang_up()


def serve_pty(
    cell: MeasuredCell, faults: FaultPlan | None = None, baud: int = 115200, byte_time: bool = False,
    *, warmup_s: float = 0.0, sample_rate_hz: float = 0.0, temperature_c: float = 20.0,
    identity: str | None = None,
) -> PtyServer:
    """A PtyServer (not yet started) serving a new TrackerEmulator (TrackerEmulator's options) on `cell`."""
    emulator = TrackerEmulator(cell, faults, warmup_s=warmup_s, sample_rate_hz=sample_rate_hz,
                               temperature_c=temperature_c, identity=identity)
    return PtyServer(emulator, baud=baud, byte_time=byte_time)


# ---- transport 2: in-process pyserial URL simtracker://NAME -----------------------------------------------

_BOUND: dict[str, TrackerEmulator] = {}
URL_SCHEME = "simtracker"


def bind(name: str, emulator: TrackerEmulator) -> str:
    """Attach an emulator to simtracker://NAME; returns the URL to open."""
    _BOUND[name] = emulator
    return f"{URL_SCHEME}://{name}"


def unbind(name: str) -> None:
    _BOUND.pop(name, None)


class SimTrackerSerial(SerialBase):
    """pyserial port whose far end is a bound TrackerEmulator: replies appear after their delay."""

    def open(self) -> None:
        if self._port is None:
            raise SerialException("Port must be configured before it can be used.")
        parts = urlsplit(self._port)
        if parts.scheme != URL_SCHEME or parts.netloc not in _BOUND:
            raise SerialException(f"no emulator bound to {self._port!r} (use tracker_emulator.bind)")
        self._emu = _BOUND[parts.netloc]
        self._rx = bytearray()  # bytes the host can read now
        self._pending: list[tuple[float, bytes]] = []  # (release time, bytes) still "on the wire"
        self._tx = bytearray()
        self._dead = False
        self.is_open = True

    def close(self) -> None:
        self.is_open = False

    def _reconfigure_port(self, *args: object, **kwargs: object) -> None:
        pass

    def _check(self) -> None:
        if not self.is_open:
            raise PortNotOpenError()
        if self._dead:
            raise SerialException("device disconnected (emulated cable pull)")

    def _release(self) -> None:
        now = time.monotonic()
        while self._pending and self._pending[0][0] <= now:
            self._rx += self._pending.pop(0)[1]
        self._rx += self._emu.poll()

    @property
    def in_waiting(self) -> int:
        self._check()
        self._release()
        return len(self._rx)

    def write(self, data: bytes) -> int:
        self._check()
        self._tx += bytes(data)
        for line in _split_lines(self._tx):
            reply = self._emu.serve_line(line)
            if reply.disconnect:
                self._dead = True
                break
            if reply.data:
                t = max(time.monotonic() + reply.delay_s, self._pending[-1][0] if self._pending else 0.0)
                self._pending.append((t, reply.data))
        return len(data)

    def read(self, size: int = 1) -> bytes:
        self._check()
        deadline = time.monotonic() + (self._timeout if self._timeout is not None else 1e9)
        while True:
            self._release()
            if self._rx or size == 0:
                out = bytes(self._rx[:size])
                del self._rx[:size]
                return out
            now = time.monotonic()
            if now >= deadline:
                return b""
            nxt = self._pending[0][0] if self._pending else deadline
            time.sleep(max(0.0, min(nxt, deadline, now + 0.005) - now))
            self._check()

    def reset_input_buffer(self) -> None:
        self._check()
        self._rx.clear()

    def reset_output_buffer(self) -> None:
        self._check()

    def flush(self) -> None:
        self._check()


Serial = SimTrackerSerial  # the name pyserial's URL lookup expects in a protocol_<scheme> module


def register_url_handler() -> None:
    """Make serial.serial_for_url('simtracker://NAME') resolve here (idempotent)."""
    sys.modules.setdefault(f"{__name__}.protocol_{URL_SCHEME}", sys.modules[__name__])
    if __name__ not in serial.protocol_handler_packages:
        serial.protocol_handler_packages.append(__name__)


register_url_handler()

