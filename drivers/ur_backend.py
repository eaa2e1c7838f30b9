"""Universal Robots backend on ur-rtde: joint moves, read-back, safety state, reconnect.

Every motion is checked by drivers.guard.check_motion before anything is sent, and speed/acceleration are
capped to the limits. A move is sent asynchronously and then watched (safety, connection, arrival), so a
protective stop is reported as ProtectiveStop at once and a hung move ends at its timeout with a stopJ.
The ur-rtde modules are imported lazily: without the `ur` extra only connect() fails, with one line.
Connection faults become one-line DriverError / ConnectionLost messages, never C++ exception text.

Why the control interface runs in a child process: after the controller closes the connection,
ur-rtde 1.6.5's RTDEControlInterface reconnects from inside its own receive thread; reconnect() starts a
second receive thread and the first one never clears its `should_reconnect` flag, so every pass spawns
another thread (each one stopping and re-uploading the control script) and the threads race on one
socket until one dereferences a reset socket in RTDE::isDataAvailable() - a segfault in a C++ thread,
whatever the Python side does. So the control interface lives in a worker process (_ControlWorker): a
crash there is a dead worker, i.e. ConnectionLost, and a fresh worker is started only after the old one
has been killed. The receive interface has no self-reconnect and stays in this process.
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
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike

from drivers.base import (
    ConnectionLost,
    DriverError,
    MotionLimits,
    MotionRejected,
    ProtectiveStop,
    RobotStatus,
    SafetyMode,
    one_line,
)

if TYPE_CHECKING:
    from drivers.guard import JointEnvelope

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
                   "safety_status_bits", "runtime_state", "robot_status_bits"]
# control-interface methods the worker runs for us (nothing else crosses the process boundary)
_WORKER_CALLS = frozenset({"moveJ", "stopJ", "stopScript", "isConnected", "isProgramRunning", "disconnect"})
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


class _ControlWorker:
    """RTDEControlInterface in a child process, driven by name over a socket pair (JSON lines).

    It offers the few ur-rtde methods URRobot uses, with ur-rtde's names and errors (RuntimeError /
    ValueError), so URRobot drives it like the in-process interface. A dead, silent or crashed worker is
    ConnectionLost; kill() ends it at once (SIGKILL: its C++ threads may be looping and must not linger).
    """

    def __init__(self, host: str, frequency: float, start_timeout_s: float) -> None:
        self.host = host
        ours, theirs = socket.socketpair()
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in (_ROOT, os.environ.get("PYTHONPATH"))
                                                           if p)}
        code = "import sys; from drivers.ur_backend import worker_main; sys.exit(worker_main(sys.argv[1:]))"
        try:
            # ur-rtde chatters on stdout: both of the worker's streams go to our stderr, never our stdout
            self._proc = subprocess.Popen(
                [sys.executable, "-c", code, str(theirs.fileno()), host, repr(float(frequency))],
                pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL, stdout=2, stderr=2, env=env)
        except OSError as exc:
            ours.close()
            raise DriverError(f"cannot start the ur-rtde control process: {_one_line(exc)}") from None
        finally:
            theirs.close()
        self._sock = ours
        self._rfile = ours.makefile("rb")
        self._lock = threading.Lock()
        reply = self._exchange(None, start_timeout_s, "the RTDE control handshake")
        if "error" in reply:
            self.kill()
            raise DriverError(f"cannot start control of the UR controller at {host}: {reply['error']} "
                              "(is the robot powered, brakes released, in remote control?)")

    @property
    def alive(self) -> bool:
        return self._proc.poll() is None

    def kill(self) -> None:
        """End the worker now and wait for it; harmless when it is already gone."""
        if self._proc.poll() is None:
            self._proc.kill()
        try:
            self._proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            pass  # a process SIGKILL cannot end within 5 s is the kernel's; nothing more to do here
        self._sock.close()

    def _exchange(self, request: dict | None, timeout_s: float, what: str) -> dict:
        """Send one request (None: only read the start reply) and return the worker's reply."""
        with self._lock:
            try:
                if request is not None:
                    self._sock.sendall(json.dumps(request).encode() + b"\n")
                self._sock.settimeout(timeout_s)
                line = self._rfile.readline()
            except TimeoutError:
                self.kill()
                raise ConnectionLost(f"the UR controller at {self.host} did not answer {what} within "
                                     f"{timeout_s:g} s; the link was closed") from None
            except (OSError, ValueError):  # ValueError: the socket was closed by kill()
                line = b""
        if not line:
            self.kill()
            raise ConnectionLost(f"lost the connection to the UR controller at {self.host} during {what} "
                                 f"(the ur-rtde control process ended: {_exit_text(self._proc.returncode)})")
        return json.loads(line)

    def call(self, name: str, *args: Any, timeout_s: float = 10.0) -> Any:
        if not self.alive:
            raise ConnectionLost(f"the control link to the UR controller at {self.host} is closed "
                                 f"(the ur-rtde control process ended: {_exit_text(self._proc.returncode)})")
        reply = self._exchange({"call": name, "args": list(args)}, timeout_s, name)
        if "error" in reply:
            raise (ValueError if reply.get("kind") == "ValueError" else RuntimeError)(reply["error"])
        return reply.get("result")

    # ur-rtde's names, so URRobot treats the worker and RTDEControlInterface alike
    def isConnected(self) -> bool:  # noqa: N802
        try:
            return bool(self.call("isConnected", timeout_s=2.0))
        except ConnectionLost:
            return False

    def isProgramRunning(self) -> bool:  # noqa: N802
        return bool(self.call("isProgramRunning", timeout_s=2.0))

    def moveJ(self, q: list, speed: float, accel: float, asynchronous: bool = False) -> bool:  # noqa: N802
        return bool(self.call("moveJ", q, speed, accel, asynchronous, timeout_s=15.0))

    def stopJ(self, a: float = 2.0, asynchronous: bool = False) -> None:  # noqa: N802
        self.call("stopJ", a, asynchronous, timeout_s=10.0)

    def stopScript(self) -> None:  # noqa: N802
        self.call("stopScript", timeout_s=10.0)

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


def _die_with_parent() -> None:
    """Linux: SIGKILL this worker when the process that started it dies (best effort elsewhere)."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    if os.getppid() == 1:
        os._exit(1)


def worker_main(argv: list[str]) -> int:
    """The control worker: FD HOST FREQUENCY. Builds RTDEControlInterface, then serves calls until EOF."""
    fd, host, frequency = int(argv[0]), argv[1], float(argv[2])
    _die_with_parent()
    sock = socket.socket(fileno=fd)
    rfile, wfile = sock.makefile("rb"), sock.makefile("wb")

    def reply(**kw: Any) -> None:
        wfile.write(json.dumps(kw).encode() + b"\n")
        wfile.flush()

    try:
        import rtde_control

        ctrl = rtde_control.RTDEControlInterface(host, frequency)
    except Exception as exc:  # noqa: BLE001 - any failure is reported to the parent as one line
        reply(error=_one_line(exc))
        os._exit(1)
    reply(ready=True)
    for line in rfile:
        request = json.loads(line)
        name = request.get("call")
        try:
            if name not in _WORKER_CALLS:
                raise RuntimeError(f"the control worker does not offer {name!r}")
            reply(result=getattr(ctrl, name)(*request.get("args", [])))
        except ValueError as exc:
            reply(error=_one_line(exc), kind="ValueError")
        except Exception as exc:  # noqa: BLE001 - C++ exceptions arrive as assorted Python types
            reply(error=_one_line(exc), kind="RuntimeError")
        if name == "disconnect":
            break
    os._exit(0)  # no destructors: after a drop ur-rtde's receive threads may still be running


class _Watchdog(threading.Thread):
    """Kills the control worker as soon as the receive link drops, before ur-rtde's self-reconnect loop
    in it can stop and re-upload the control script again and again while we are idle."""

    def __init__(self, rcv: Any, worker: _ControlWorker, period_s: float = 0.02) -> None:
        super().__init__(daemon=True, name="ur-link-watchdog")
        self.rcv, self.worker, self.period_s = rcv, worker, period_s
        self._quit = threading.Event()

    def run(self) -> None:
        while not self._quit.wait(self.period_s):
            if not self.rcv.isConnected() or not self.worker.alive:
                self.worker.kill()
                return

    def stop(self) -> None:
        self._quit.set()
        if self.is_alive() and threading.current_thread() is not self:
            self.join(timeout=2.0)


class URRobot:
    """drivers.base.Robot on a UR controller (CB3 3.x, e-Series 5.x, PolyScope X 10.x) through ur-rtde.

    isolate_control: run the control interface in a worker process (see the module docstring). None
    (default) isolates whenever rtde_control is the compiled ur-rtde module, not a stand-in.
    read_only: open only the receive interface (status, joints): no control script is uploaded, so a
    program running on the controller is left alone; move_joints is refused.
    limits_source: what `limits` are, in words, for the operator (e.g. "ur10 model joint limits").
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
        self.host = host
        self.limits = limits
        self.limits_source = limits_source
        self.read_only = read_only
        self.envelope = envelope
        self.frequency = frequency  # -1: the client's default (500 Hz e-Series, 125 Hz CB3)
        self.reconnect_timeout_s = reconnect_timeout_s
        self.connect_timeout_s = connect_timeout_s  # bound on one control handshake (script upload incl.)
        self.arrive_tol_rad = arrive_tol_rad
        self.joint_names = joint_names
        self.isolate_control = isolate_control
        self.reconnects = 0  # links re-established after a drop (a move in flight then is re-checked)
        self._ctrl: Any = None
        self._rcv: Any = None
        self._watchdog: _Watchdog | None = None
        self._modules: tuple[Any, Any] | None = None
        self._graveyard: list[Any] = []

    # ---- connection ----------------------------------------------------------------------------
    def connect(self) -> None:
        """Open both links; an earlier (maybe dropped) connection is shut down first."""
        self._shutdown()
        self._modules = import_rtde()
        if self.isolate_control is None:  # stand-in modules (tests) have no file; ur-rtde is compiled
            self.isolate_control = bool(getattr(self._modules[0], "__file__", None))
        self._open()

    def _open(self) -> None:
        rcv = self._open_receive()
        if self.read_only:
            self._rcv = rcv
            return
        try:
            ctrl = self._open_control()
        except BaseException:
            self._disconnect_receive(rcv)
            raise
        self._rcv, self._ctrl = rcv, ctrl
        if isinstance(ctrl, _ControlWorker):
            self._watchdog = _Watchdog(rcv, ctrl)
            self._watchdog.start()

    def _open_receive(self) -> Any:
        _, rtde_receive = self._modules  # type: ignore[misc]
        try:
            with native_output_to_log():
                rcv = rtde_receive.RTDEReceiveInterface(self.host, self.frequency, _RECEIVE_FIELDS)
        except RuntimeError as exc:
            raise DriverError(
                f"cannot connect to the UR controller at {self.host}: {_one_line(exc)}") from None
        if not rcv.isConnected():
            self._disconnect_receive(rcv)
            raise DriverError(
                f"the UR controller at {self.host} accepted RTDE but sends no data; check it is on")
        return rcv

    def _open_control(self) -> Any:
        if self.isolate_control:
            try:
                return _ControlWorker(self.host, self.frequency, self.connect_timeout_s)
            except ConnectionLost as exc:
                raise DriverError(str(exc)) from None
        rtde_control, _ = self._modules  # type: ignore[misc]
        try:
            return rtde_control.RTDEControlInterface(self.host, self.frequency)
        except RuntimeError as exc:
            raise DriverError(
                f"cannot start control of the UR controller at {self.host}: {_one_line(exc)} "
                "(is the robot powered, brakes released, in remote control?)"
            ) from None

    @staticmethod
    def _disconnect_receive(rcv: Any) -> None:
        try:
            rcv.disconnect()
        except RuntimeError:
            pass  # closing a dead link is not an error

    def _shutdown(self, stop_script: bool = False, graceful: bool = True) -> None:
        """Close both links: the watchdog first, then the control side, then receive. graceful=False (a
        dropped link) kills the control worker at once, so ur-rtde cannot go on reconnecting by itself."""
        ctrl, rcv, self._ctrl, self._rcv = self._ctrl, self._rcv, None, None
        if self._watchdog is not None:
            self._watchdog.stop()
            self._watchdog = None
        worker = ctrl if isinstance(ctrl, _ControlWorker) else None
        if worker is not None and not graceful:
            worker.kill()
        elif ctrl is not None:
            try:
                if stop_script and ctrl.isConnected():
                    ctrl.stopScript()
            except (RuntimeError, DriverError):
                pass
            try:
                if worker is not None:
                    worker.disconnect(wait=False)  # its 0.5 s disconnect sleep overlaps the receive one
                else:
                    ctrl.disconnect()
                    self._graveyard.append(ctrl)  # in-process: its detached threads may still touch it
            except RuntimeError:
                pass
        if rcv is not None:
            self._disconnect_receive(rcv)
        if worker is not None:
            worker.finish()

    def close(self) -> None:
        self._shutdown(stop_script=True)

    def __enter__(self) -> URRobot:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _connected(self) -> bool:
        return bool(self._rcv is not None and self._rcv.isConnected()
                    and (self.read_only or (self._ctrl is not None and self._ctrl.isConnected())))

    def _healthy(self) -> bool:
        """Both links up and the control script running (or held by a safety stop, reported elsewhere)."""
        try:
            if self.read_only:
                return self._connected()
            return self._connected() and (self._ctrl.isProgramRunning() or self._stopped() is not None)
        except ConnectionLost:
            return False

    def _ensure_connected(self) -> None:
        """Reconnect a dropped link within reconnect_timeout_s, else ConnectionLost (and disconnected).

        Both old links are shut down (the control worker killed) before fresh ones are opened: the old
        control interface must not reconnect by itself, because it stops the control script it finds.
        """
        if self._rcv is None or (self._ctrl is None and not self.read_only):
            raise DriverError(f"the UR robot at {self.host} is not connected: call connect() first")
        if self._healthy():
            return
        self._shutdown(graceful=False)
        deadline = time.monotonic() + self.reconnect_timeout_s
        last = "no answer"
        while True:
            try:
                self._open()
                if self._healthy():
                    self.reconnects += 1
                    return
                last = "the control script is not running"
                self._shutdown(graceful=False)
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
    def _stopped(self) -> SafetyMode | None:
        """PROTECTIVE_STOP / EMERGENCY_STOP when the controller is in one, else None."""
        rcv = self._rcv
        if rcv.isEmergencyStopped():
            return SafetyMode.EMERGENCY_STOP
        if rcv.isProtectiveStopped():
            return SafetyMode.PROTECTIVE_STOP
        safety = _SAFETY.get(int(rcv.getSafetyMode()), SafetyMode.UNKNOWN)
        return safety if safety in (SafetyMode.PROTECTIVE_STOP, SafetyMode.EMERGENCY_STOP) else None

    def status(self) -> RobotStatus:
        if not self._connected():
            return RobotStatus(connected=False, moving=False, safety=SafetyMode.UNKNOWN, mode="disconnected")
        rcv = self._rcv
        safety = self._stopped() or _SAFETY.get(int(rcv.getSafetyMode()), SafetyMode.UNKNOWN)
        qd = np.asarray(rcv.getActualQd(), float)
        return RobotStatus(
            connected=True,
            moving=bool(np.abs(qd).max() > 1e-3),
            safety=safety,
            mode=_ROBOT_MODE.get(int(rcv.getRobotMode()), "unknown"),
            q_rad=np.asarray(rcv.getActualQ(), float),
        )

    def read_joints(self) -> np.ndarray:
        self._ensure_connected()
        return np.asarray(self._rcv.getActualQ(), float)

    def _raise_if_stopped(self, when: str) -> None:
        mode = self._stopped()
        if mode is not None:
            what = "emergency stop" if mode is SafetyMode.EMERGENCY_STOP else "protective stop"
            raise ProtectiveStop(
                f"UR robot at {self.host} is in {what} {when}; clear it on the pendant before moving again"
            )

    # ---- motion --------------------------------------------------------------------------------
    def move_joints(
        self, q_rad: ArrayLike, speed_rad_s: float, accel_rad_s2: float, timeout_s: float = 60.0
    ) -> np.ndarray:
        """Check, send, and wait until the arm has arrived at q_rad; return the joints read back."""
        from drivers.guard import check_motion

        if self.read_only:
            raise MotionRejected(f"the UR robot at {self.host} was opened read-only (status): no motion")
        for _ in range(2):  # a second try only when the link was re-established after a refused send
            q_now = self.read_joints()
            check_motion(q_rad, q_now, speed_rad_s, accel_rad_s2, self.limits, self.envelope,
                         self.joint_names)
            q = np.asarray(q_rad, float)
            speed = min(float(speed_rad_s), self.limits.max_speed_rad_s, UR_MAX_SPEED_RAD_S)
            accel = min(float(accel_rad_s2), self.limits.max_accel_rad_s2, UR_MAX_ACCEL_RAD_S2)
            self._raise_if_stopped("before the move")
            reconnects = self.reconnects
            try:
                ok = self._ctrl.moveJ(q.tolist(), speed, accel, True)
            except ConnectionLost:
                ok = False  # the link dropped while sending: the control script is replaced on reconnect
            except (RuntimeError, ValueError) as exc:  # range_error from the client maps to ValueError
                raise MotionRejected(f"ur-rtde refused the move: {_one_line(exc)}") from None
            if ok:
                return self._wait_arrival(q, timeout_s)
            self._raise_if_stopped("and refused the move")
            self._ensure_connected()
            if self.reconnects == reconnects:
                break
        raise DriverError(
            f"the UR controller at {self.host} did not run the move (control script not running)")

    def _wait_arrival(self, q: np.ndarray, timeout_s: float) -> np.ndarray:
        """Poll until arrived; a link re-established meanwhile may have ended the move (the new control
        script replaces the one running it), so an arm at rest short of q is then ConnectionLost."""
        deadline = time.monotonic() + timeout_s
        reconnects = self.reconnects
        while True:
            self._ensure_connected()
            self._raise_if_stopped("during the move")
            q_act = np.asarray(self._rcv.getActualQ(), float)
            qd = np.asarray(self._rcv.getActualQd(), float)
            still = np.abs(qd).max() < 1e-3
            off = np.abs(q_act - q)
            if off.max() <= self.arrive_tol_rad and still:
                return q_act
            if still and self.reconnects != reconnects:
                worst = int(np.argmax(off))
                raise ConnectionLost(
                    f"the connection to the UR controller at {self.host} dropped during the move; it is "
                    f"back, but the arm stopped short (joint {worst + 1} is "
                    f"{np.degrees(q_act[worst] - q[worst]):+.3f} deg off): repeat the move")
            if time.monotonic() > deadline:
                self.stop()
                worst = int(np.argmax(off))
                raise DriverError(
                    f"the UR robot did not reach the target within {timeout_s:g} s (joint {worst + 1} is "
                    f"{np.degrees(q_act[worst] - q[worst]):+.3f} deg off); it was stopped"
                )
            time.sleep(0.004)

    def stop(self) -> None:
        """Decelerate to a stop now (stopJ); harmless when the arm is still."""
        if self._ctrl is None:
            return
        try:
            self._ctrl.stopJ(max(self.limits.max_accel_rad_s2, 2.0), False)
        except DriverError:
            raise  # ConnectionLost from the control worker: keep its type and message
        except RuntimeError as exc:
            raise DriverError(f"stopJ failed on the UR controller at {self.host}: {_one_line(exc)}") from None
