"""URRobot: drivers.base.Robot on a Universal Robots controller through ur-rtde: joint moves, read-back,
safety state, reconnect.

Every motion is checked by drivers.guard before anything is sent (URRobot.check needs no link, so callers run
it before connecting), and speed/acceleration are capped to the limits. A move is sent asynchronously and
then watched (safety, connection, arrival), so a protective stop is reported as ProtectiveStop at once and a
move that does not arrive ends, stopped, at 1.5 x its trapezoidal time estimate + 2 s. "Arrived" means every
joint read back is within arrive_tol_rad (default 1e-3 rad, at most 0.01 rad) of the target, at rest.
The ur-rtde modules are imported lazily: without the `ur` extra only connect() fails, with one line.
Connection faults become one-line DriverError / ConnectionLost messages (typed: drivers.ur.errors), never
C++ exception text. A controller that stops sending (frozen: the socket stays open) is noticed when its RTDE
timestamp has not moved for STALE_S. The ur-rtde interfaces run in worker processes (drivers.ur.worker).

Stops by others are the operator's: a connect to an arm in protective or emergency stop is ProtectiveStop at
once (no control script is tried); a program stopped or paused at the controller (pendant or dashboard
Stop) with the links up and no safety stop is ProgramStopped, at rest or mid-move, and from then on every
call raises it and nothing re-uploads the control script until connect() is called again. Only a script
that ended on localcal's own command (a target the controller refused) or after a reported safety stop is
uploaded again by the next move. controller_model() and the serial number of info() ask the dashboard
(3.x / 5.x; None on 10.x).

Every way out stops the arm: the context manager's exit sends stopJ before closing, and the control worker
sends stopJ itself when this process dies (drivers.ur.worker).
"""

from __future__ import annotations

import logging
import time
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
    RobotInfo,
    RobotMode,
    RobotStatus,
    SafetyMode,
)
from drivers.guard import JointEnvelope, check_motion, check_request, move_time_s
from drivers.ur.errors import (
    ControlInUse,
    ControlNotStarted,
    HandshakeTimeout,
    ReceiveSilent,
    ScriptNotRunning,
)
from drivers.ur.wire import (
    PAUSED,
    PLAYING,
    ROBOT_MODES,
    RUNTIME_STATES,
    SAFETY_MODES,
    UR_MAX_ACCEL_RAD_S2,
    UR_MAX_SPEED_RAD_S,
    dashboard_query,
    probe_rtde,
    ur_one_line,
)
from drivers.ur.worker import (
    RECEIVE_FIELDS,
    LocalReceive,
    RxState,
    Watchdog,
    Worker,
    WorkerKind,
    construct_control,
    import_rtde,
    native_output_to_log,
)

STALE_S = 1.0  # no new controller timestamp for this long: a frozen controller
ARRIVAL_MARGIN_S = 2.0  # a move's wait: 1.5 x its trapezoidal time estimate + this
log = logging.getLogger("localcal.ur")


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
        self._asked: dict[str, str | None] = {}  # dashboard answers, each command asked once
        self._restart_ok = False  # localcal's own command (a refused target) or a safety stop ended it
        self._ctrl: Any = None
        self._rcv: Any = None
        self._watchdog: Watchdog | None = None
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
        return self._dashboard("get robot model")

    def _dashboard(self, command: str) -> str | None:
        """A dashboard answer, asked once per command; None: no dashboard (10.x), no answer, a refusal."""
        if command not in self._asked:
            self._asked[command] = None
            if not self.polyscope_x:
                try:
                    answer = dashboard_query(self.host, command)
                except (OSError, ConnectionError) as exc:
                    log.debug("dashboard at %s: %s", self.host, ur_one_line(exc))
                else:
                    low = answer.lower()
                    if answer and not any(w in low for w in ("could not understand", "not allowed", "error")):
                        self._asked[command] = answer
        return self._asked[command]

    def info(self) -> RobotInfo:
        """Model and serial from the dashboard (asked once each; None on 10.x), the software version from
        the RTDE handshake, the robot mode when connected."""
        version = ".".join(map(str, self.controller_version)) if self.controller_version else None
        st = self.status() if self._rcv is not None else None
        return RobotInfo(backend="ur-rtde", model=self.controller_model(),
                         serial=self._dashboard("get serial number"), software_version=version,
                         controller_state=st.mode if st is not None and st.connected else None)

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
                    f"(runtime state {RUNTIME_STATES.get(st.runtime, st.runtime)}): start it on the pendant, "
                    "then connect again")
            ctrl = self._open_control(left())
        except BaseException:
            rcv.disconnect()
            raise
        self._rcv, self._ctrl = rcv, ctrl
        if isinstance(ctrl, Worker):
            self._watchdog = Watchdog(rcv, ctrl)
            self._watchdog.start()

    def _refuse_start_in_stop(self, st: RxState) -> None:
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
                return Worker(WorkerKind.RECEIVE, self.host, self.frequency, timeout_s)
            except HandshakeTimeout:
                raise HandshakeTimeout(f"the UR controller at {self.host} did not complete the RTDE receive "
                                       f"setup within {timeout_s:.3g} s; check it is on") from None
            except ReceiveSilent as exc:
                raise ReceiveSilent(str(exc)) from None
            except DriverError as exc:
                raise DriverError(f"cannot connect to the UR controller at {self.host}: {exc}") from None
        _, rtde_receive = self._modules or import_rtde()
        try:
            with native_output_to_log():
                rcv = rtde_receive.RTDEReceiveInterface(self.host, self.frequency, RECEIVE_FIELDS)
        except RuntimeError as exc:
            raise DriverError(
                f"cannot connect to the UR controller at {self.host}: {ur_one_line(exc)}") from None
        local = LocalReceive(rcv)
        if not rcv.isConnected():
            local.disconnect()
            raise ReceiveSilent(
                f"the UR controller at {self.host} accepted RTDE but sends no data; check it is on")
        return local

    def _control_failed(self, exc: DriverError) -> DriverError:
        """The operator's message for a control interface that did not start, by the failure's type."""
        if isinstance(exc, ControlInUse):
            return ControlInUse(
                f"another client already controls the UR controller at {self.host} (its RTDE input "
                "registers are in use): one control client at a time; end the other one first")
        if isinstance(exc, HandshakeTimeout):
            return HandshakeTimeout(f"the UR controller at {self.host} did not accept control within the "
                                    f"connect bound: {exc}")
        return ControlNotStarted(f"cannot start control of the UR controller at {self.host}: {exc} "
                                 "(is the robot powered, brakes released, in remote control?)")

    def _open_control(self, timeout_s: float) -> Any:
        try:
            if self.isolate_control:
                return Worker(WorkerKind.CONTROL, self.host, self.frequency, timeout_s, self._stop_accel())
            rtde_control, _ = self._modules or import_rtde()
            return construct_control(rtde_control, self.host, self.frequency)
        except DriverError as exc:
            raise self._control_failed(exc) from None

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
                if isinstance(link, Worker):
                    link.kill()
            if not isinstance(rcv, Worker) and rcv is not None:
                rcv.disconnect()
            return
        if ctrl is not None:
            self._close_control(ctrl, stop_script and not self.polyscope_x and self.operator_stop is None)
        if rcv is not None:
            rcv.disconnect(wait=False)
        for link in (ctrl, rcv):
            if isinstance(link, Worker):
                link.finish()

    def _close_control(self, ctrl: Any, stop_script: bool) -> None:
        try:
            if stop_script and ctrl.isConnected():
                ctrl.stopScript()
                self.script_stopped = True
        except (RuntimeError, DriverError):
            pass
        try:
            if isinstance(ctrl, Worker):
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

    def _fresh(self, st: RxState) -> bool:
        """The controller's clock moved within stale_s: a frozen controller keeps its sockets open."""
        now = time.monotonic()
        if st.t != self._last_t:
            self._last_t, self._last_seen = st.t, now
            return True
        return now - self._last_seen <= self.stale_s

    def _healthy(self) -> RxState | None:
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

    def _stop_seen_late(self, within_s: float = 0.05) -> RxState | None:
        """The program stopped. A safety stop explains it, but the receive link may show that stop some
        packages after the control interface saw the program end, and may show the program paused before
        it shows the stop that paused it: look for within_s of wall time for the receive link to show the
        program ended, then for within_s of controller time beyond that for a safety stop. A program that
        ended with no safety stop, the links up, and not on localcal's own command, was stopped at the
        controller (pendant or dashboard Stop): ProgramStopped, and no script is uploaded again."""
        deadline = time.monotonic() + within_s
        ended_t: float | None = None  # controller time of the first package showing the program ended
        while time.monotonic() < deadline:
            st = self._rcv.state()
            if _stop_mode(st) is not None:
                return st
            if st.runtime != PLAYING and st.connected and self._fresh(st) and not self._restart_ok:
                if ended_t is None:
                    ended_t = st.t
                    deadline = time.monotonic() + self.stale_s  # bounded, should the clock stop
                elif st.t - ended_t >= within_s:
                    self._operator_stopped(st)
            time.sleep(0.004)
        return None

    def _operator_stopped(self, st: RxState) -> None:
        state = "paused" if st.runtime == PAUSED else "stopped"
        then = ("start the control program on the pendant again, then go on with --resume" if self.polyscope_x
                else "then go on with --resume")
        self.operator_stop = (
            f"the program on the UR controller at {self.host} was {state} at the controller (pendant or "
            f"dashboard Stop), not by localcal: an operator stop; check the cell, {then}")
        raise ProgramStopped(self.operator_stop)

    def _ensure_connected(self) -> RxState:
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
            return RobotStatus(connected=False, moving=False, safety=SafetyMode.UNKNOWN,
                               mode=RobotMode.DISCONNECTED)
        return RobotStatus(
            connected=True,
            moving=bool(np.abs(st.qd).max() > 1e-3),
            safety=_stop_mode(st) or SAFETY_MODES.get(st.safety, SafetyMode.UNKNOWN),
            mode=_robot_mode(st.mode),
            q_rad=st.q,
        )

    def read_joints(self) -> np.ndarray:
        return self._ensure_connected().q

    def _raise_if_stopped(self, st: RxState, when: str) -> None:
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
                # the link dropped while sending: the control script is replaced on reconnect, and the move
                # sent again (it may have reached the arm already; q is absolute, so the arm ends at q)
                ok = False
            except (RuntimeError, ValueError) as exc:  # range_error from the client maps to ValueError
                raise MotionRejected(f"ur-rtde refused the move: {ur_one_line(exc)}") from None
            if ok:
                return self._wait_arrival(q, bound, estimate)
            self._refused(q, reconnects)
        raise ScriptNotRunning(
            f"the UR controller at {self.host} did not run the move (control script not running)")

    @staticmethod
    def _wait_bound(st: RxState, q: np.ndarray, speed: float, accel: float,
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
            raise ScriptNotRunning(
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
            raise DriverError(
                f"stopJ failed on the UR controller at {self.host}: {ur_one_line(exc)}") from None


def _robot_mode(value: int) -> RobotMode:
    """The RTDE robot_mode number by name (wire.ROBOT_MODES); UNKNOWN for one outside the RTDE guide's."""
    return RobotMode(ROBOT_MODES.get(value, RobotMode.UNKNOWN))


def _stop_mode(st: RxState) -> SafetyMode | None:
    """PROTECTIVE_STOP / EMERGENCY_STOP when the controller is in one, else None."""
    if st.estop:
        return SafetyMode.EMERGENCY_STOP
    if st.pstop:
        return SafetyMode.PROTECTIVE_STOP
    safety = SAFETY_MODES.get(st.safety, SafetyMode.UNKNOWN)
    return safety if safety in (SafetyMode.PROTECTIVE_STOP, SafetyMode.EMERGENCY_STOP) else None
