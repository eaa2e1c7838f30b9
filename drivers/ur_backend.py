"""Universal Robots backend on ur-rtde: joint moves, read-back, safety state, reconnect.

Every motion is checked by drivers.guard before anything is sent (URRobot.check needs no link, so callers run
it before connecting), and speed/acceleration are capped to the limits. A move is sent asynchronously and
then watched (safety, connection, arrival), so a protective stop is reported as ProtectiveStop at once and a
move that does not arrive ends, stopped, at 1.5 x its trapezoidal time estimate + 2 s. "Arrived" means every
joint read back is within arrive_tol_rad (default 1e-3 rad, at most 0.01 rad) of the target, at rest.
The ur-rtde modules are imported lazily: without the `ur` extra only connect() fails, with one line.
Connection faults become one-line DriverError / ConnectionLost messages, never C++ exception text.

Stops by others are the operator's: a connect to an arm in protective or emergency stop is ProtectiveStop at
once (no control script is tried); a program stopped or paused at the controller (pendant or dashboard
Stop) with the links up and no safety stop is ProgramStopped, at rest or mid-move, and from then on every
call raises it and nothing re-uploads the control script until connect() is called again. Only a script
that ended on localcal's own command (a target the controller refused) or after a reported safety stop is
uploaded again by the next move. controller_model() asks the dashboard (3.x / 5.x; None on 10.x).

Nothing here can hang. ur-rtde's constructors have no timeout of their own and hold the GIL (a listener on
30004 that never answers keeps RTDEReceiveInterface() waiting forever), so:
  * every connect starts with a pure-Python RTDE handshake bounded by connect_timeout_s (probe_rtde), which
    also reads the controller's version (10.x: its control program is the operator's, never stopped);
  * both ur-rtde interfaces live in worker processes (_Worker) and every call to them has a bound; a worker
    that does not answer in time is killed and the call is ConnectionLost;
  * a controller that stops sending (frozen: the socket stays open) is noticed when its RTDE timestamp has
    not moved for STALE_S.
Why the control interface runs in a child process in the first place: after the controller closes the
connection, ur-rtde 1.6.5's RTDEControlInterface reconnects from inside its own receive thread; reconnect()
starts a second receive thread and the first one never clears its `should_reconnect` flag, so every pass
spawns another thread (each one stopping and re-uploading the control script) and the threads race on one
socket until one dereferences a reset socket in RTDE::isDataAvailable() - a segfault in a C++ thread,
whatever the Python side does. A crash there is a dead worker, i.e. ConnectionLost, and a fresh worker is
started only after the old one has been killed.

Every way out stops the arm: the context manager's exit sends stopJ before closing; the control worker
sends stopJ itself when its parent dies (PR_SET_PDEATHSIG, or end of file on its socket), SIGKILL of the
parent included. The workers run in a session of their own, so what a terminal sends to its whole
foreground process group (Ctrl-C's SIGINT, a hang-up's SIGHUP) reaches only the parent, which then stops
the arm through a worker that is still alive; every request carries an id, so a call a signal interrupted
leaves no stale reply for the stop to read. Only when the worker is killed too (SIGKILL of both) does the
controller finish the move it runs.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from calib.errors import InputError
from drivers.base import (
    ConnectionLost,
    DriverError,
    MotionLimits,
    MotionRejected,
    ProgramStopped,
    ProtectiveStop,
    RobotStatus,
    SafetyMode,
    one_line,
)
from drivers.guard import JointEnvelope, check_motion, check_request, move_time_s

# UR joint speed / acceleration range accepted by the control script (ur-rtde checks the same range)
UR_MAX_SPEED_RAD_S = 3.14
UR_MAX_ACCEL_RAD_S2 = 40.0
# RTDE safety_mode and robot_mode codes (RTDE guide)
_SAFETY = {1: SafetyMode.NORMAL, 2: SafetyMode.REDUCED, 3: SafetyMode.PROTECTIVE_STOP, 4: SafetyMode.FAULT,
           5: SafetyMode.PROTECTIVE_STOP, 6: SafetyMode.EMERGENCY_STOP, 7: SafetyMode.EMERGENCY_STOP,
           8: SafetyMode.FAULT, 9: SafetyMode.FAULT, 10: SafetyMode.FAULT, 12: SafetyMode.PROTECTIVE_STOP,
           13: SafetyMode.PROTECTIVE_STOP}
_ROBOT_MODE = {-1: "no_controller", 0: "disconnected", 1: "confirm_safety", 2: "booting", 3: "power_off",
               4: "power_on", 5: "idle", 6: "backdrive", 7: "running", 8: "updating_firmware"}
_RECEIVE_FIELDS = ["timestamp", "actual_q", "actual_qd", "target_q", "robot_mode", "safety_mode",
                   "safety_status_bits", "runtime_state", "robot_status_bits", "speed_scaling"]
_RUNTIME = {0: "STOPPING", 1: "STOPPED", 2: "PLAYING", 3: "PAUSING", 4: "PAUSED", 5: "RESUMING"}
PLAYING = 2
RTDE_PORT = 30004
DASHBOARD_PORT = 29999  # 3.x / 5.x only: PolyScope X (10.x) has no dashboard server
DASHBOARD_TIMEOUT_S = 2.0
CALL_TIMEOUT_S = 2.0  # bound on one call to a worker that answers from memory (state, stopJ, ...)
STALE_S = 1.0  # no new controller timestamp for this long: a frozen controller
ARRIVAL_MARGIN_S = 2.0  # a move's wait: 1.5 x its trapezoidal time estimate + this
# interface methods the workers run for us (nothing else crosses the process boundary)
_WORKER_CALLS = frozenset({"moveJ", "stopJ", "stopScript", "isConnected", "isProgramRunning", "disconnect"})
_RECEIVE_CALLS = frozenset({"state", "isConnected", "disconnect"})
_ROOT = str(Path(__file__).resolve().parents[1])


def _one_line(exc: BaseException) -> str:
    return one_line(exc).removeprefix("Error: ")  # ur-rtde prefixes its C++ messages


log = logging.getLogger("localcal.ur")


@contextlib.contextmanager
def native_output_to_log() -> Iterator[None]:
    """Send what the C++ client prints on fds 1 and 2 (e.g. "connect: Connection refused") to the
    debug log instead of the operator's terminal, where the one-line error says it better."""
    with tempfile.TemporaryFile() as sink:
        sys.stdout.flush()
        sys.stderr.flush()
        saved = [os.dup(1), os.dup(2)]
        try:
            os.dup2(sink.fileno(), 1)
            os.dup2(sink.fileno(), 2)
            yield
        finally:
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for fd in saved:
                os.close(fd)
            sink.seek(0)
            text = sink.read().decode(errors="replace").strip()
            if text:
                log.debug("ur-rtde: %s", text)


def import_rtde() -> tuple[Any, Any]:
    """(rtde_control, rtde_receive), or a one-line DriverError naming the missing extra."""
    try:
        import rtde_control
        import rtde_receive
    except ImportError as exc:
        raise DriverError(
            f"the UR backend needs ur-rtde ({exc.name or 'rtde_control'} is missing): "
            "install it with pip install 'localcal[ur]'"
        ) from None
    return rtde_control, rtde_receive


def _exit_text(code: int | None) -> str:
    if code is None:
        return "still running"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit status {code}"


# ---- a bounded RTDE handshake in pure Python ------------------------------------------------------------
def _recv_message(sock: socket.socket, kind: str) -> bytes:
    """The payload of the next RTDE message of `kind` (others, e.g. text messages, are skipped)."""
    while True:
        head = recv_exact(sock, 3)
        size, got = struct.unpack(">HB", head)
        payload = recv_exact(sock, size - 3) if size > 3 else b""
        if chr(got) == kind:
            return payload


def recv_exact(sock: socket.socket, n: int) -> bytes:
    """Exactly n bytes of an RTDE stream (also the loopback controller's reader); ConnectionError at EOF."""
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise ConnectionError("the controller closed the connection")
        buf += chunk
    return bytes(buf)


def probe_rtde(host: str, timeout_s: float) -> tuple[int, int, int, int]:
    """The controller's software version from an RTDE handshake bounded by timeout_s (connect included).

    ur-rtde's constructors have no bound of their own (a listener that never answers holds the receive
    constructor forever, in C++, with the GIL), so every connection is first probed here.
    """
    where = f"the UR controller at {host} (RTDE port {RTDE_PORT})"
    deadline = time.monotonic() + timeout_s
    try:
        with socket.create_connection((host, RTDE_PORT), timeout=timeout_s) as sock:
            sock.settimeout(max(deadline - time.monotonic(), 0.05))
            sock.sendall(struct.pack(">HBH", 5, ord("V"), 2))
            if _recv_message(sock, "V")[:1] != b"\x01":
                raise DriverError(f"{where} refused RTDE protocol version 2: is it a UR controller?")
            sock.settimeout(max(deadline - time.monotonic(), 0.05))
            sock.sendall(struct.pack(">HB", 3, ord("v")))
            version = struct.unpack(">IIII", _recv_message(sock, "v")[:16])
    except TimeoutError:
        raise DriverError(f"{where} did not answer the RTDE handshake within {timeout_s:.3g} s "
                          "(frozen, busy, or not a UR controller)") from None
    except (OSError, ConnectionError, struct.error) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else _one_line(exc)
        raise DriverError(f"cannot connect to {where}: {reason}; check it is on and the address") from None
    return version  # type: ignore[return-value]


def dashboard_query(host: str, command: str, timeout_s: float = DASHBOARD_TIMEOUT_S) -> str:
    """One command on the controller's dashboard server (port 29999), its one-line answer; the whole
    exchange (connect, welcome line, answer) bounded by timeout_s. OSError / ConnectionError on failure."""
    deadline = time.monotonic() + timeout_s
    with socket.create_connection((host, DASHBOARD_PORT), timeout=timeout_s) as sock, \
            sock.makefile("rb") as rfile:

        def line() -> str:
            sock.settimeout(max(deadline - time.monotonic(), 0.05))
            raw = rfile.readline()
            if not raw:
                raise ConnectionError("the dashboard server closed the connection")
            return raw.decode(errors="replace").strip()

        line()  # "Connected: Universal Robots Dashboard Server"
        sock.sendall(command.encode() + b"\n")
        return line()


@dataclass(frozen=True)
class _RxState:
    """One reading of the receive link (what every poll needs, in one round trip)."""

    connected: bool
    t: float  # controller timestamp, s: frozen when the controller is
    q: np.ndarray
    qd: np.ndarray
    safety: int
    mode: int
    pstop: bool
    estop: bool
    runtime: int
    scaling: float


def _rx_state(rcv: Any) -> dict:
    """A receive interface's state as plain JSON-able values (getters a stand-in lacks get defaults)."""
    def get(name: str, default: Any) -> Any:
        fn = getattr(rcv, name, None)
        return fn() if fn is not None else default

    return {"connected": bool(rcv.isConnected()), "t": float(get("getTimestamp", time.monotonic())),
            "q": list(rcv.getActualQ()), "qd": list(rcv.getActualQd()), "safety": int(rcv.getSafetyMode()),
            "mode": int(rcv.getRobotMode()), "pstop": bool(rcv.isProtectiveStopped()),
            "estop": bool(rcv.isEmergencyStopped()), "runtime": int(get("getRuntimeState", PLAYING)),
            "scaling": float(get("getSpeedScaling", 1.0))}


def _as_state(d: dict) -> _RxState:
    return _RxState(d["connected"], d["t"], np.asarray(d["q"], float), np.asarray(d["qd"], float),
                    d["safety"], d["mode"], d["pstop"], d["estop"], d["runtime"], d["scaling"])


class _LocalReceive:
    """An in-process receive interface (stand-ins in tests) behind the worker's state() call."""

    def __init__(self, rcv: Any) -> None:
        self.rcv = rcv

    def state(self) -> _RxState:
        return _as_state(_rx_state(self.rcv))

    def isConnected(self) -> bool:  # noqa: N802 - ur-rtde's name
        return bool(self.rcv.isConnected())

    def disconnect(self, wait: bool = True) -> None:
        try:
            self.rcv.disconnect()
        except RuntimeError:
            pass  # closing a dead link is not an error


class _Worker:
    """A ur-rtde interface (kind "control" or "receive") in a child process, driven over a socket pair.

    Every call, the constructor included, is bounded: a worker that does not answer in time is killed
    (SIGKILL: its C++ threads may be looping) and the call is ConnectionLost. The worker's stdout and
    stderr (ur-rtde's C++ chatter) go to a file that ends in the debug log, never on the terminal.
    """

    def __init__(self, kind: str, host: str, frequency: float, start_timeout_s: float,
                 stop_accel: float = 2.0) -> None:
        self.kind, self.host = kind, host
        ours, theirs = socket.socketpair()
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (_ROOT, os.environ.get("PYTHONPATH"))
                                                           if p)}
        code = "import sys; from drivers.ur_backend import worker_main; sys.exit(worker_main(sys.argv[1:]))"
        self._output = tempfile.TemporaryFile()
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-c", code, str(theirs.fileno()), kind, host, repr(float(frequency)),
                 repr(float(stop_accel))],
                pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL, stdout=self._output,
                stderr=self._output, env=env, start_new_session=True)
        except OSError as exc:
            ours.close()
            self._output.close()
            raise DriverError(f"cannot start the ur-rtde {kind} process: {_one_line(exc)}") from None
        finally:
            theirs.close()
        self._sock = ours
        self._rfile = ours.makefile("rb")
        self._lock = threading.Lock()
        self._seq = 0  # request ids: a reply left unread by an interrupted call is skipped, never taken
        try:
            reply = self._exchange(None, start_timeout_s, f"the RTDE {kind} handshake")
        except BaseException:  # a signal (StopSignal, Ctrl-C) during the handshake: leave no worker behind
            self.kill()
            raise
        if "error" in reply:
            self.kill()
            raise DriverError(reply["error"])

    @property
    def alive(self) -> bool:
        return self._proc.poll() is None

    def _ended(self) -> str:
        return _exit_text(self._proc.returncode)

    def kill(self) -> None:
        """End the worker now and wait for it; harmless when it is already gone."""
        if self._proc.poll() is None:
            self._proc.kill()
        try:
            self._proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            pass  # a process SIGKILL cannot end within 5 s is the kernel's; nothing more to do here
        self._sock.close()
        self._drain_output()

    def _drain_output(self) -> None:
        if self._output.closed:
            return
        try:
            self._output.seek(0)
            text = self._output.read().decode(errors="replace").strip()
        except (OSError, ValueError):
            text = ""
        self._output.close()
        if text:
            log.debug("ur-rtde %s: %s", self.kind, text)

    def _exchange(self, request: dict | None, timeout_s: float, what: str) -> dict:
        """Send one request (None: only read the start reply) and return the worker's reply."""
        with self._lock:
            want = None
            if request is not None:
                self._seq += 1
                want = request["id"] = self._seq
            try:
                if request is not None:
                    self._sock.sendall(json.dumps(request).encode() + b"\n")
                self._sock.settimeout(timeout_s)
                line = self._rfile.readline()
                while line and want is not None and json.loads(line).get("id") != want:
                    line = self._rfile.readline()  # the reply to a call a signal interrupted (Ctrl-C)
            except TimeoutError:
                self.kill()
                raise ConnectionLost(f"the UR controller at {self.host} did not answer {what} within "
                                     f"{timeout_s:g} s; the link was closed") from None
            except (OSError, ValueError):  # ValueError: the socket was closed by kill()
                line = b""
        if not line:
            self.kill()
            raise ConnectionLost(f"lost the connection to the UR controller at {self.host} during {what} "
                                 f"(the ur-rtde {self.kind} process ended: {self._ended()})")
        return json.loads(line)

    def call(self, name: str, *args: Any, timeout_s: float = 10.0) -> Any:
        if not self.alive:
            raise ConnectionLost(f"the {self.kind} link to the UR controller at {self.host} is closed "
                                 f"(the ur-rtde {self.kind} process ended: {self._ended()})")
        reply = self._exchange({"call": name, "args": list(args)}, timeout_s, name)
        if "error" in reply:
            raise (ValueError if reply.get("kind") == "ValueError" else RuntimeError)(reply["error"])
        return reply.get("result")

    # ur-rtde's names, so URRobot treats a worker and an in-process interface alike
    def isConnected(self) -> bool:  # noqa: N802
        try:
            return bool(self.call("isConnected", timeout_s=CALL_TIMEOUT_S))
        except ConnectionLost:
            return False

    def state(self) -> _RxState:
        return _as_state(self.call("state", timeout_s=CALL_TIMEOUT_S))

    def isProgramRunning(self) -> bool:  # noqa: N802
        return bool(self.call("isProgramRunning", timeout_s=CALL_TIMEOUT_S))

    def moveJ(self, q: list, speed: float, accel: float, asynchronous: bool = False) -> bool:  # noqa: N802
        return bool(self.call("moveJ", q, speed, accel, asynchronous, timeout_s=15.0))

    def stopJ(self, a: float = 2.0, asynchronous: bool = False) -> None:  # noqa: N802
        self.call("stopJ", a, asynchronous, timeout_s=CALL_TIMEOUT_S)

    def stopScript(self) -> None:  # noqa: N802
        self.call("stopScript", timeout_s=CALL_TIMEOUT_S)

    def disconnect(self, wait: bool = True) -> None:
        """ur-rtde's orderly disconnect (it sleeps 0.5 s); wait=False leaves it running for finish()."""
        try:
            if self.alive:
                with self._lock:
                    self._sock.sendall(json.dumps({"call": "disconnect", "args": []}).encode() + b"\n")
        except OSError:
            pass
        if wait:
            self.finish()

    def finish(self, timeout_s: float = 3.0) -> None:
        """Wait for the worker to end after disconnect(), killing it when it does not."""
        try:
            self._proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            pass
        self.kill()


class _ParentGone(BaseException):
    """The process that started this worker died (PR_SET_PDEATHSIG delivered SIGTERM)."""


def _parent_gone(*_: object) -> None:
    raise _ParentGone


def _die_with_parent() -> None:
    """Linux: SIGTERM this worker when the process that started it dies, so it can stop the arm first."""
    signal.signal(signal.SIGTERM, _parent_gone)
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    if os.getppid() == 1:
        os._exit(1)


def _orphaned(iface: Any, kind: str, stop_accel: float) -> None:
    """The parent died without disconnecting (SIGKILL, crash): stop the arm, then end, within 3 s."""
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # end of file and PR_SET_PDEATHSIG both come: act once
    timer = threading.Timer(3.0, os._exit, (1,))
    timer.daemon = True
    timer.start()
    if kind == "control":
        with contextlib.suppress(Exception, _ParentGone):
            iface.stopJ(stop_accel, False)
    os._exit(1)


def _serve(iface: Any, kind: str, rfile: Any, reply: Any) -> bool:
    """Answer calls until EOF; True when the parent asked for the disconnect."""
    calls = _WORKER_CALLS if kind == "control" else _RECEIVE_CALLS
    for line in rfile:
        request = json.loads(line)
        name, rid = request.get("call"), request.get("id")
        try:
            if name not in calls:
                raise RuntimeError(f"the {kind} worker does not offer {name!r}")
            if name == "state":
                reply(id=rid, result=_rx_state(iface))
            else:
                reply(id=rid, result=getattr(iface, name)(*request.get("args", [])))
        except ValueError as exc:
            reply(id=rid, error=_one_line(exc), kind="ValueError")
        except Exception as exc:  # noqa: BLE001 - C++ exceptions arrive as assorted Python types
            reply(id=rid, error=_one_line(exc), kind="RuntimeError")
        if name == "disconnect":
            return True
    return False


def _construct(kind: str, host: str, frequency: float) -> Any:
    """The ur-rtde interface, or a one-line DriverError text as RuntimeError."""
    if kind == "control":
        import rtde_control

        return rtde_control.RTDEControlInterface(host, frequency)
    import rtde_receive

    rcv = rtde_receive.RTDEReceiveInterface(host, frequency, _RECEIVE_FIELDS)
    if not rcv.isConnected():
        raise RuntimeError(f"the UR controller at {host} accepted RTDE but sends no data; check it is on")
    return rcv


def worker_main(argv: list[str]) -> int:
    """A worker: FD KIND HOST FREQUENCY STOP_ACCEL. Builds the interface, then serves calls until EOF."""
    fd, kind, host, frequency = int(argv[0]), argv[1], argv[2], float(argv[3])
    stop_accel = float(argv[4]) if len(argv) > 4 else 2.0
    _die_with_parent()
    sock = socket.socket(fileno=fd)
    rfile, wfile = sock.makefile("rb"), sock.makefile("wb")

    def reply(**kw: Any) -> None:
        wfile.write(json.dumps(kw).encode() + b"\n")
        wfile.flush()

    iface = None
    try:
        iface = _construct(kind, host, frequency)
        reply(ready=True)
        if _serve(iface, kind, rfile, reply):
            os._exit(0)  # no destructors: after a drop ur-rtde's receive threads may still be running
    except _ParentGone:
        pass
    except Exception as exc:  # noqa: BLE001 - any failure is reported to the parent as one line
        if iface is None:
            with contextlib.suppress(OSError, _ParentGone):
                reply(error=_one_line(exc))
            os._exit(1)
    while True:
        try:
            _orphaned(iface, kind, stop_accel)  # it ends the process
        except _ParentGone:
            continue  # the signal came before _orphaned ignored it: start the stop again


class _Watchdog(threading.Thread):
    """Kills the control worker as soon as the receive link drops, before ur-rtde's self-reconnect loop
    in it can stop and re-upload the control script again and again while we are idle."""

    def __init__(self, rcv: Any, worker: _Worker, period_s: float = 0.02) -> None:
        super().__init__(daemon=True, name="ur-link-watchdog")
        self.rcv, self.worker, self.period_s = rcv, worker, period_s
        self._quit = threading.Event()

    def run(self) -> None:
        while not self._quit.wait(self.period_s):
            try:
                ok = self.rcv.isConnected() and self.worker.alive
            except DriverError:
                ok = False
            if not ok and not self._quit.is_set():
                self.worker.kill()
                return

    def stop(self) -> None:
        self._quit.set()
        if self.is_alive() and threading.current_thread() is not self:
            self.join(timeout=2.0)


class URRobot:
    """drivers.base.Robot on a UR controller (CB3 3.x, e-Series 5.x, PolyScope X 10.x) through ur-rtde.

    isolate_control: run both ur-rtde interfaces in worker processes (see the module docstring). None
    (default) isolates whenever rtde_control is the compiled ur-rtde module, not a stand-in.
    read_only: open only the receive link (status, joints): no control script is uploaded, so a
    program running on the controller is left alone; move_joints is refused.
    limits_source: what `limits` are, in words, for the operator (e.g. "ur10 model joint limits").
    arrive_tol_rad: a move has arrived when every joint read back is within this of the target (at rest).
    """

    def __init__(
        self,
        host: str,
        limits: MotionLimits,
        envelope: JointEnvelope | None = None,
        frequency: float = -1.0,
        reconnect_timeout_s: float = 5.0,
        arrive_tol_rad: float = 1e-3,
        joint_names: tuple[str, ...] | None = None,
        isolate_control: bool | None = None,
        connect_timeout_s: float = 15.0,
        read_only: bool = False,
        limits_source: str = "caller's limits",
    ) -> None:
        if not 0 < arrive_tol_rad <= 0.01:
            raise InputError(f"arrive_tol_rad must be in (0, 0.01] rad, got {arrive_tol_rad!r}")
        if not (connect_timeout_s > 0 and reconnect_timeout_s >= 0):
            raise InputError("connect_timeout_s must be > 0 and reconnect_timeout_s >= 0, got "
                             f"{connect_timeout_s!r}, {reconnect_timeout_s!r}")
        self.host = host
        self.limits = limits
        self.limits_source = limits_source
        self.read_only = read_only
        self.envelope = envelope
        self.frequency = frequency  # -1: the client's default (500 Hz e-Series, 125 Hz CB3)
        self.reconnect_timeout_s = reconnect_timeout_s
        self.connect_timeout_s = connect_timeout_s  # bound on one connect (handshake, script upload incl.)
        self.arrive_tol_rad = arrive_tol_rad
        self.joint_names = joint_names
        self.isolate_control = isolate_control
        self.stale_s = STALE_S  # no new controller timestamp for this long: the link is dead
        self.reconnects = 0  # links re-established after a drop (a move in flight then is re-checked)
        self.controller_version: tuple[int, int, int, int] | None = None
        self.script_stopped = False  # close() stopped localcal's control script (3.x / 5.x)
        # the program was stopped at the controller (pendant / dashboard Stop): every call raises this
        # ProgramStopped message until connect(), and nothing re-uploads the control script before that
        self.operator_stop: str | None = None
        self._model: str | None | bool = False  # controller_model()'s answer once asked (False: not yet)
        self._restart_ok = False  # localcal's own command (a refused target) or a safety stop ended it
        self._ctrl: Any = None
        self._rcv: Any = None
        self._watchdog: _Watchdog | None = None
        self._modules: tuple[Any, Any] | None = None
        self._graveyard: list[Any] = []
        self._last_t, self._last_seen = -1.0, 0.0

    # ---- connection ----------------------------------------------------------------------------
    def connect(self) -> None:
        """Open both links (each step bounded by connect_timeout_s); an earlier connection is shut first."""
        self._shutdown()
        self.operator_stop, self._restart_ok = None, False
        self._modules = import_rtde()
        if self.isolate_control is None:  # stand-in modules (tests) have no file; ur-rtde is compiled
            self.isolate_control = bool(getattr(self._modules[0], "__file__", None))
        self._open(time.monotonic() + self.connect_timeout_s)

    @property
    def polyscope_x(self) -> bool:
        """A 10.x controller: its control program is started on the pendant, never replaced or stopped."""
        return self.controller_version is not None and self.controller_version[0] >= 10

    def controller_state(self) -> str:
        """What the controller runs after close(), in words for the operator."""
        if self.polyscope_x:
            return ("PolyScope X: its control program was left running (PLAYING), ready for the next client; "
                    "localcal never stops it")
        if self.script_stopped:
            return ("localcal's rtde_control script was stopped (program STOPPED); load and play your own "
                    "program on the pendant to run it again")
        return "no control script was started (receive link only)" if self.read_only else ""

    def controller_model(self) -> str | None:
        """The robot model the controller reports (dashboard `get robot model`, e.g. "UR10"), asked once;
        None where there is no dashboard (PolyScope X 10.x) or it gives no model (old software, no answer)."""
        if self._model is False:
            self._model = None
            if not self.polyscope_x:
                try:
                    answer = dashboard_query(self.host, "get robot model")
                except (OSError, ConnectionError) as exc:
                    log.debug("dashboard at %s: %s", self.host, _one_line(exc))
                else:
                    low = answer.lower()
                    if answer and not any(w in low for w in ("could not understand", "not allowed", "error")):
                        self._model = answer
        return self._model  # type: ignore[return-value]

    def _open(self, deadline: float) -> None:
        def left() -> float:
            return max(deadline - time.monotonic(), 0.5)

        if self.isolate_control:
            self.controller_version = probe_rtde(self.host, left())
        rcv = self._open_receive(left())
        try:
            st = rcv.state()
            self._last_t, self._last_seen = st.t, time.monotonic()
            if self.read_only:
                self._rcv = rcv
                return
            self._refuse_start_in_stop(st)
            if self.polyscope_x and st.runtime != PLAYING:
                raise DriverError(
                    f"the control program on the PolyScope X controller at {self.host} is not running "
                    f"(runtime state {_RUNTIME.get(st.runtime, st.runtime)}): start it on the pendant, then "
                    "connect again")
            ctrl = self._open_control(left())
        except BaseException:
            rcv.disconnect()
            raise
        self._rcv, self._ctrl = rcv, ctrl
        if isinstance(ctrl, _Worker):
            self._watchdog = _Watchdog(rcv, ctrl)
            self._watchdog.start()

    def _refuse_start_in_stop(self, st: _RxState) -> None:
        """A control script cannot start on an arm in protective or emergency stop (ur-rtde would wait for
        it and then blame power, brakes and remote control): say which stop it is and how to clear it."""
        mode = _stop_mode(st)
        if mode is SafetyMode.EMERGENCY_STOP:
            raise ProtectiveStop(
                f"the UR robot at {self.host} is in emergency stop: release the e-stop button, then on the "
                "pendant reset the stop, power on and release the brakes; then start again")
        if mode is SafetyMode.PROTECTIVE_STOP:
            raise ProtectiveStop(
                f"the UR robot at {self.host} is in protective stop: find its cause, clear it on the pendant "
                "(Enable / unlock) or with the dashboard command `unlock protective stop`, then start again")

    def _open_receive(self, timeout_s: float) -> Any:
        if self.isolate_control:
            try:
                return _Worker("receive", self.host, self.frequency, timeout_s)
            except DriverError as exc:
                text = str(exc)
                if "within" in text and "did not answer" in text:
                    raise DriverError(f"the UR controller at {self.host} did not complete the RTDE receive "
                                      f"setup within {timeout_s:.3g} s; check it is on") from None
                if text.startswith("the UR controller"):
                    raise DriverError(text) from None
                raise DriverError(f"cannot connect to the UR controller at {self.host}: {text}") from None
        _, rtde_receive = self._modules  # type: ignore[misc]
        try:
            with native_output_to_log():
                rcv = rtde_receive.RTDEReceiveInterface(self.host, self.frequency, _RECEIVE_FIELDS)
        except RuntimeError as exc:
            raise DriverError(
                f"cannot connect to the UR controller at {self.host}: {_one_line(exc)}") from None
        local = _LocalReceive(rcv)
        if not rcv.isConnected():
            local.disconnect()
            raise DriverError(
                f"the UR controller at {self.host} accepted RTDE but sends no data; check it is on")
        return local

    def _control_error(self, text: str) -> DriverError:
        if "in_use" in text.lower().replace(" ", "_"):
            return DriverError(
                f"another client already controls the UR controller at {self.host} (its RTDE input "
                "registers are in use): one control client at a time; end the other one first")
        if "within" in text and "did not answer" in text:
            return DriverError(f"the UR controller at {self.host} did not accept control within the "
                               f"connect bound: {text}")
        return DriverError(f"cannot start control of the UR controller at {self.host}: {text} "
                           "(is the robot powered, brakes released, in remote control?)")

    def _open_control(self, timeout_s: float) -> Any:
        if self.isolate_control:
            try:
                return _Worker("control", self.host, self.frequency, timeout_s, self._stop_accel())
            except DriverError as exc:
                raise self._control_error(str(exc)) from None
        rtde_control, _ = self._modules  # type: ignore[misc]
        try:
            return rtde_control.RTDEControlInterface(self.host, self.frequency)
        except RuntimeError as exc:
            raise self._control_error(_one_line(exc)) from None

    def _shutdown(self, stop_script: bool = False, graceful: bool = True) -> None:
        """Close both links: the watchdog first, then the control side, then receive. graceful=False (a
        dropped link) kills the workers at once, so ur-rtde cannot go on reconnecting by itself. The
        control script is stopped only on 3.x / 5.x (on 10.x it is the operator's program)."""
        ctrl, rcv, self._ctrl, self._rcv = self._ctrl, self._rcv, None, None
        if self._watchdog is not None:
            self._watchdog.stop()
            self._watchdog = None
        if not graceful:
            for link in (ctrl, rcv):
                if isinstance(link, _Worker):
                    link.kill()
            if not isinstance(rcv, _Worker) and rcv is not None:
                rcv.disconnect()
            return
        if ctrl is not None:
            self._close_control(ctrl, stop_script and not self.polyscope_x and self.operator_stop is None)
        if rcv is not None:
            rcv.disconnect(wait=False)
        for link in (ctrl, rcv):
            if isinstance(link, _Worker):
                link.finish()

    def _close_control(self, ctrl: Any, stop_script: bool) -> None:
        try:
            if stop_script and ctrl.isConnected():
                ctrl.stopScript()
                self.script_stopped = True
        except (RuntimeError, DriverError):
            pass
        try:
            if isinstance(ctrl, _Worker):
                ctrl.disconnect(wait=False)  # its 0.5 s disconnect sleep overlaps the receive one
            else:
                ctrl.disconnect()
                self._graveyard.append(ctrl)  # in-process: its detached threads may still touch it
        except RuntimeError:
            pass

    def close(self) -> None:
        self._shutdown(stop_script=True)

    def __enter__(self) -> URRobot:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        """Stop motion first, whatever ends the block (an exception, Ctrl-C, StopSignal), then close."""
        try:
            self.stop()
        except DriverError as err:
            log.warning("stop at exit failed: %s", err)
        finally:
            self.close()

    def _fresh(self, st: _RxState) -> bool:
        """The controller's clock moved within stale_s: a frozen controller keeps its sockets open."""
        now = time.monotonic()
        if st.t != self._last_t:
            self._last_t, self._last_seen = st.t, now
            return True
        return now - self._last_seen <= self.stale_s

    def _healthy(self) -> _RxState | None:
        """The receive state when both links are up and the control script runs (or is held by a safety
        stop, reported elsewhere); None otherwise."""
        try:
            st = self._rcv.state()
            if not (st.connected and self._fresh(st)):
                return None
            if self.read_only:
                return st
            if not self._ctrl.isConnected():
                return None
            if self._ctrl.isProgramRunning() or _stop_mode(st) is not None:
                return st
            return self._stop_seen_late()
        except ProgramStopped:
            raise
        except (DriverError, RuntimeError):
            pass
        return None

    def _stop_seen_late(self, within_s: float = 0.05) -> _RxState | None:
        """The program stopped. A safety stop explains it, but the receive link may show that stop a
        package or two after the control interface saw the program end: look again briefly. A program
        that ended with no safety stop, the links up, and not on localcal's own command, was stopped at
        the controller (pendant or dashboard Stop): ProgramStopped, and no script is uploaded again."""
        deadline = time.monotonic() + within_s
        while time.monotonic() < deadline:
            st = self._rcv.state()
            if _stop_mode(st) is not None:
                return st
            if st.runtime != PLAYING and st.connected and self._fresh(st) and not self._restart_ok:
                self._operator_stopped(st)
            time.sleep(0.004)
        return None

    def _operator_stopped(self, st: _RxState) -> None:
        state = "paused" if st.runtime == 4 else "stopped"  # 4: PAUSED (RTDE runtime_state)
        then = ("start the control program on the pendant again, then go on with --resume" if self.polyscope_x
                else "then go on with --resume")
        self.operator_stop = (
            f"the program on the UR controller at {self.host} was {state} at the controller (pendant or "
            f"dashboard Stop), not by localcal: an operator stop; check the cell, {then}")
        raise ProgramStopped(self.operator_stop)

    def _ensure_connected(self) -> _RxState:
        """Reconnect a dropped link within reconnect_timeout_s, else ConnectionLost (and disconnected).

        Both old links are shut down (the control worker killed) before fresh ones are opened: the old
        control interface must not reconnect by itself, because it stops the control script it finds.
        """
        if self.operator_stop is not None:
            raise ProgramStopped(self.operator_stop)
        if self._rcv is None or (self._ctrl is None and not self.read_only):
            raise DriverError(f"the UR robot at {self.host} is not connected: call connect() first")
        st = self._healthy()
        if st is not None:
            return st
        stale = time.monotonic() - self._last_seen > self.stale_s
        self._shutdown(graceful=False)
        deadline = time.monotonic() + self.reconnect_timeout_s
        last = f"no data for {self.stale_s:g} s: the controller is frozen or gone" if stale else "no answer"
        while True:
            try:
                self._open(min(deadline, time.monotonic() + self.connect_timeout_s))
                st = self._healthy()
                if st is not None:
                    self.reconnects += 1
                    self._restart_ok = False
                    return st
                last = "the control script is not running"
                self._shutdown(graceful=False)
            except (ProtectiveStop, ProgramStopped):
                self._shutdown(graceful=False)
                raise
            except DriverError as exc:
                last = str(exc)
            if time.monotonic() + 0.1 > deadline:
                break
            time.sleep(0.1)
        raise ConnectionLost(
            f"lost the connection to the UR controller at {self.host} and could not reconnect within "
            f"{self.reconnect_timeout_s:g} s ({last}); check the cable and the controller, then connect again"
        )

    # ---- state ---------------------------------------------------------------------------------
    def status(self) -> RobotStatus:
        st = None
        if self._rcv is not None:
            try:
                st = self._rcv.state()
            except (DriverError, RuntimeError):
                st = None
        if st is None or not st.connected or not self._fresh(st) or (
                not self.read_only and (self._ctrl is None or not self._ctrl.isConnected())):
            return RobotStatus(connected=False, moving=False, safety=SafetyMode.UNKNOWN, mode="disconnected")
        return RobotStatus(
            connected=True,
            moving=bool(np.abs(st.qd).max() > 1e-3),
            safety=_stop_mode(st) or _SAFETY.get(st.safety, SafetyMode.UNKNOWN),
            mode=_ROBOT_MODE.get(st.mode, "unknown"),
            q_rad=st.q,
        )

    def read_joints(self) -> np.ndarray:
        return self._ensure_connected().q

    def _raise_if_stopped(self, st: _RxState, when: str) -> None:
        mode = _stop_mode(st)
        if mode is not None:
            self._restart_ok = True  # the safety stop ends the program, not the operator's Stop
            what = "emergency stop" if mode is SafetyMode.EMERGENCY_STOP else "protective stop"
            raise ProtectiveStop(
                f"UR robot at {self.host} is in {what} {when}; clear it on the pendant before moving again"
            )

    # ---- motion --------------------------------------------------------------------------------
    def check(self, q_rad: ArrayLike, speed_rad_s: float, accel_rad_s2: float) -> np.ndarray:
        """Every check of a move that needs no robot (limits, envelope, speed, acceleration): callers run
        it before connect(), so a refused move never opens a link or uploads a control script."""
        return check_request(q_rad, speed_rad_s, accel_rad_s2, self.limits, self.envelope, self.joint_names)

    def move_joints(
        self, q_rad: ArrayLike, speed_rad_s: float, accel_rad_s2: float, timeout_s: float = 60.0
    ) -> np.ndarray:
        """Check, send, and wait until the arm has arrived at q_rad; return the joints read back.

        The wait is bounded by the trapezoidal move time (at the controller's speed scaling) x 1.5 + 2 s,
        and by timeout_s; past it the arm is stopped and the move is an error."""
        if self.read_only:
            raise MotionRejected(f"the UR robot at {self.host} was opened read-only (status): no motion")
        q = self.check(q_rad, speed_rad_s, accel_rad_s2)
        for _ in range(2):  # a second try only when the link was re-established after a refused send
            st = self._ensure_connected()
            check_motion(q, st.q, speed_rad_s, accel_rad_s2, self.limits, self.envelope, self.joint_names)
            speed = min(float(speed_rad_s), self.limits.max_speed_rad_s, UR_MAX_SPEED_RAD_S)
            accel = min(float(accel_rad_s2), self.limits.max_accel_rad_s2, UR_MAX_ACCEL_RAD_S2)
            self._raise_if_stopped(st, "before the move")
            bound, estimate = self._wait_bound(st, q, speed, accel, timeout_s)
            reconnects = self.reconnects
            try:
                ok = self._ctrl.moveJ(q.tolist(), speed, accel, True)
            except ConnectionLost:
                ok = False  # the link dropped while sending: the control script is replaced on reconnect
            except (RuntimeError, ValueError) as exc:  # range_error from the client maps to ValueError
                raise MotionRejected(f"ur-rtde refused the move: {_one_line(exc)}") from None
            if ok:
                return self._wait_arrival(q, bound, estimate)
            self._refused(q, reconnects)
        raise DriverError(
            f"the UR controller at {self.host} did not run the move (control script not running)")

    @staticmethod
    def _wait_bound(st: _RxState, q: np.ndarray, speed: float, accel: float,
                    timeout_s: float) -> tuple[float, float]:
        estimate = move_time_s(st.q, q, speed, accel) / min(max(st.scaling, 0.05), 1.0)
        return min(float(timeout_s), 1.5 * estimate + ARRIVAL_MARGIN_S), estimate

    def _refused(self, q: np.ndarray, reconnects: int) -> None:
        """moveJ returned False: a safety stop, the controller refusing the target, or a dropped link."""
        st = None
        try:
            st = self._rcv.state()
        except (DriverError, RuntimeError):
            pass
        if st is not None:
            self._raise_if_stopped(st, "and refused the move")
            try:
                running = self._ctrl.isProgramRunning() if self._ctrl.isConnected() else None
            except (DriverError, RuntimeError):
                running = None
            if running is False and st.connected and self._fresh(st):
                self._restart_ok = True  # the script ended on localcal's own command
                again = ("start the control program on the pendant again" if self.polyscope_x else
                         "the script is uploaded again at the next move")
                target = ", ".join(f"{v:.3f}" for v in np.degrees(q))
                raise MotionRejected(
                    f"the UR controller at {self.host} refused the move to [{target}] deg: its control "
                    f"script stopped on the command (a target it cannot reach or outside its own limits); "
                    f"{again}")
        self._ensure_connected()
        if self.reconnects == reconnects:
            raise DriverError(
                f"the UR controller at {self.host} did not run the move (control script not running)")

    def _wait_arrival(self, q: np.ndarray, bound_s: float, estimate_s: float) -> np.ndarray:
        """Poll until every joint read back is within arrive_tol_rad of q, at rest. A link re-established
        meanwhile may have ended the move (the new control script replaces the one running it), so an arm
        at rest short of q is then ConnectionLost."""
        deadline = time.monotonic() + bound_s
        reconnects = self.reconnects
        while True:
            st = self._ensure_connected()
            self._raise_if_stopped(st, "during the move")
            still = np.abs(st.qd).max() < 1e-3
            off = np.abs(st.q - q)
            if off.max() <= self.arrive_tol_rad and still:
                return st.q
            if still and self.reconnects != reconnects:
                worst = int(np.argmax(off))
                raise ConnectionLost(
                    f"the connection to the UR controller at {self.host} dropped during the move; it is "
                    f"back, but the arm stopped short (joint {worst + 1} is "
                    f"{np.degrees(st.q[worst] - q[worst]):+.3f} deg off): repeat the move")
            if time.monotonic() > deadline:
                self.stop()
                worst = int(np.argmax(off))
                raise DriverError(
                    f"the UR robot did not reach the target within {bound_s:.3g} s (move time estimate "
                    f"{estimate_s:.3g} s; joint {worst + 1} is {np.degrees(st.q[worst] - q[worst]):+.3f} deg "
                    f"off, tolerance {np.degrees(self.arrive_tol_rad):.3g} deg); it was stopped")
            time.sleep(0.004)

    def _stop_accel(self) -> float:
        return max(self.limits.max_accel_rad_s2, 2.0)

    def stop(self) -> None:
        """Decelerate to a stop now (stopJ); harmless when the arm is still or the link is closed."""
        if self._ctrl is None:
            return
        try:
            self._ctrl.stopJ(self._stop_accel(), False)
        except DriverError:
            raise  # ConnectionLost from the control worker: keep its type and message
        except RuntimeError as exc:
            raise DriverError(f"stopJ failed on the UR controller at {self.host}: {_one_line(exc)}") from None


def _stop_mode(st: _RxState) -> SafetyMode | None:
    """PROTECTIVE_STOP / EMERGENCY_STOP when the controller is in one, else None."""
    if st.estop:
        return SafetyMode.EMERGENCY_STOP
    if st.pstop:
        return SafetyMode.PROTECTIVE_STOP
    safety = _SAFETY.get(st.safety, SafetyMode.UNKNOWN)
    return safety if safety in (SafetyMode.PROTECTIVE_STOP, SafetyMode.EMERGENCY_STOP) else None
