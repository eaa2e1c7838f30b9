"""Process isolation of the ur-rtde interfaces: each one in a worker process, every call bounded, a watchdog.

Nothing here can hang. ur-rtde's constructors have no timeout of their own and hold the GIL, so:
  * every connect starts with the pure-Python RTDE handshake of drivers.ur.wire (probe_rtde), bounded by
    connect_timeout_s;
  * both ur-rtde interfaces live in worker processes (Worker) and every call to them has a bound; a worker
    that does not answer in time is killed and the call is ConnectionLost;
  * a controller that stops sending (frozen: the socket stays open) is noticed by the robot when its RTDE
    timestamp has not moved for STALE_S (drivers.ur.robot).
Why the control interface runs in a child process in the first place: after the controller closes the
connection, ur-rtde 1.6.5's RTDEControlInterface reconnects from inside its own receive thread; reconnect()
starts a second receive thread and the first one never clears its `should_reconnect` flag, so every pass
spawns another thread (each one stopping and re-uploading the control script) and the threads race on one
socket until one dereferences a reset socket in RTDE::isDataAvailable() - a segfault in a C++ thread,
whatever the Python side does. A crash there is a dead worker, i.e. ConnectionLost, and a fresh worker is
started only after the old one has been killed. The Watchdog kills the control worker as soon as the
receive link drops, before that self-reconnect loop can start.

The control worker sends stopJ itself when its parent dies (PR_SET_PDEATHSIG, or end of file on its socket),
SIGKILL of the parent included. The workers run in a session of their own, so what a terminal sends to its
whole foreground process group (Ctrl-C's SIGINT, a hang-up's SIGHUP) reaches only the parent, which then
stops the arm through a worker that is still alive; every request carries an id, so a call a signal
interrupted leaves no stale reply for the stop to read. Only when the worker is killed too (SIGKILL of both)
does the controller finish the move it runs. A worker's setup failure comes back as the class name of a
drivers.ur.errors exception with its message, and is raised as that class here.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any

import numpy as np

from drivers.base import ConnectionLost, DriverError
from drivers.ur.errors import HandshakeTimeout, ReceiveSilent, classify_rtde, from_worker
from drivers.ur.wire import PLAYING, ur_one_line

CALL_TIMEOUT_S = 2.0  # bound on one call to a worker that answers from memory (state, stopJ, ...)
RECEIVE_FIELDS = ["timestamp", "actual_q", "actual_qd", "target_q", "robot_mode", "safety_mode",
                  "safety_status_bits", "runtime_state", "robot_status_bits", "speed_scaling"]
# interface methods the workers run for us (nothing else crosses the process boundary)
_WORKER_CALLS = frozenset({"moveJ", "stopJ", "stopScript", "isConnected", "isProgramRunning", "disconnect"})
_RECEIVE_CALLS = frozenset({"state", "isConnected", "disconnect"})
_ROOT = str(Path(__file__).resolve().parents[2])

log = logging.getLogger("localcal.ur")


class WorkerKind(StrEnum):
    """The ur-rtde interface a worker process holds (its value crosses the command line to the child)."""

    CONTROL = "control"  # RTDEControlInterface: uploads the control script, moves and stops the arm
    RECEIVE = "receive"  # RTDEReceiveInterface: the arm's state, read-only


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



@dataclass(frozen=True)
class RxState:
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


def _as_state(d: dict) -> RxState:
    return RxState(d["connected"], d["t"], np.asarray(d["q"], float), np.asarray(d["qd"], float),
                    d["safety"], d["mode"], d["pstop"], d["estop"], d["runtime"], d["scaling"])


class LocalReceive:
    """An in-process receive interface (stand-ins in tests) behind the worker's state() call."""

    def __init__(self, rcv: Any) -> None:
        self.rcv = rcv

    def state(self) -> RxState:
        return _as_state(_rx_state(self.rcv))

    def isConnected(self) -> bool:  # noqa: N802 - ur-rtde's name
        return bool(self.rcv.isConnected())

    def disconnect(self, wait: bool = True) -> None:
        try:
            self.rcv.disconnect()
        except RuntimeError:
            pass  # closing a dead link is not an error


class Worker:
    """A ur-rtde interface (a WorkerKind) in a child process, driven over a socket pair.

    Every call, the constructor included, is bounded: a worker that does not answer in time is killed
    (SIGKILL: its C++ threads may be looping) and the call is ConnectionLost. The worker's stdout and
    stderr (ur-rtde's C++ chatter) go to a file that ends in the debug log, never on the terminal.
    """

    def __init__(self, kind: WorkerKind, host: str, frequency: float, start_timeout_s: float,
                 stop_accel: float = 2.0) -> None:
        self.kind, self.host = kind, host
        ours, theirs = socket.socketpair()
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (_ROOT, os.environ.get("PYTHONPATH"))
                                                           if p)}
        code = "import sys; from drivers.ur.worker import worker_main; sys.exit(worker_main(sys.argv[1:]))"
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
            raise DriverError(f"cannot start the ur-rtde {kind} process: {ur_one_line(exc)}") from None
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
            raise from_worker(reply.get("kind"), reply["error"])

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
                late = HandshakeTimeout if request is None else ConnectionLost  # setup, or a call
                raise late(f"the UR controller at {self.host} did not answer {what} within {timeout_s:g} s; "
                           "the link was closed") from None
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

    def state(self) -> RxState:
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


def _orphaned(iface: Any, kind: WorkerKind, stop_accel: float) -> None:
    """The parent died without disconnecting (SIGKILL, crash): stop the arm, then end, within 3 s."""
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # end of file and PR_SET_PDEATHSIG both come: act once
    timer = threading.Timer(3.0, os._exit, (1,))
    timer.daemon = True
    timer.start()
    if kind is WorkerKind.CONTROL:
        with contextlib.suppress(Exception, _ParentGone):
            iface.stopJ(stop_accel, False)
    os._exit(1)


def _serve(iface: Any, kind: WorkerKind, rfile: Any, reply: Any) -> bool:
    """Answer calls until EOF; True when the parent asked for the disconnect."""
    calls = _WORKER_CALLS if kind is WorkerKind.CONTROL else _RECEIVE_CALLS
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
            reply(id=rid, error=ur_one_line(exc), kind="ValueError")
        except Exception as exc:  # noqa: BLE001 - C++ exceptions arrive as assorted Python types
            reply(id=rid, error=ur_one_line(exc), kind="RuntimeError")
        if name == "disconnect":
            return True
    return False


def construct_control(rtde_control: Any, host: str, frequency: float) -> Any:
    """ur-rtde's control interface (it uploads the control script); its failure typed by classify_rtde."""
    try:
        return rtde_control.RTDEControlInterface(host, frequency)
    except Exception as exc:  # noqa: BLE001 - C++ exceptions arrive as assorted Python types
        raise classify_rtde(exc, ur_one_line(exc)) from None


def _construct(kind: WorkerKind, host: str, frequency: float) -> Any:
    """The ur-rtde interface, or a drivers.ur.errors exception (other exceptions: ur-rtde's own)."""
    if kind is WorkerKind.CONTROL:
        import rtde_control

        return construct_control(rtde_control, host, frequency)
    import rtde_receive

    rcv = rtde_receive.RTDEReceiveInterface(host, frequency, RECEIVE_FIELDS)
    if not rcv.isConnected():
        raise ReceiveSilent(f"the UR controller at {host} accepted RTDE but sends no data; check it is on")
    return rcv


def worker_main(argv: list[str]) -> int:
    """A worker: FD KIND HOST FREQUENCY STOP_ACCEL. Builds the interface, then serves calls until EOF."""
    fd, kind, host, frequency = int(argv[0]), WorkerKind(argv[1]), argv[2], float(argv[3])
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
                reply(error=ur_one_line(exc), kind=type(exc).__name__)
            os._exit(1)
    while True:
        try:
            _orphaned(iface, kind, stop_accel)  # it ends the process
        except _ParentGone:
            continue  # the signal came before _orphaned ignored it: start the stop again


class Watchdog(threading.Thread):
    """Kills the control worker as soon as the receive link drops, before ur-rtde's self-reconnect loop
    in it can stop and re-upload the control script again and again while we are idle."""

    def __init__(self, rcv: Any, worker: Worker, period_s: float = 0.02) -> None:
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
