"""Universal Robots backend on ur-rtde: joint moves, read-back, safety state, reconnect.

Every motion is checked by drivers.guard.check_motion before anything is sent, and speed/acceleration are
capped to the limits. A move is sent asynchronously and then watched (safety, connection, arrival), so a
protective stop is reported as ProtectiveStop at once and a hung move ends at its timeout with a stopJ.
The ur-rtde modules are imported lazily: without the `ur` extra only connect() fails, with one line.
Connection faults become one-line DriverError / ConnectionLost messages, never C++ exception text.
"""

from __future__ import annotations

import time
from typing import Any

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
)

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


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text.removeprefix("Error: ")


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


class URRobot:
    """drivers.base.Robot on a UR controller (CB3 3.x, e-Series 5.x, PolyScope X 10.x) through ur-rtde."""

    def __init__(
        self,
        host: str,
        limits: MotionLimits,
        envelope: Any = None,
        frequency: float = -1.0,
        reconnect_timeout_s: float = 5.0,
        arrive_tol_rad: float = 1e-3,
        joint_names: tuple[str, ...] | None = None,
    ) -> None:
        self.host = host
        self.limits = limits
        self.envelope = envelope
        self.frequency = frequency  # -1: the client's default (500 Hz e-Series, 125 Hz CB3)
        self.reconnect_timeout_s = reconnect_timeout_s
        self.arrive_tol_rad = arrive_tol_rad
        self.joint_names = joint_names
        self._ctrl: Any = None
        self._rcv: Any = None
        self._modules: tuple[Any, Any] | None = None
        self._graveyard: list[tuple[Any, Any]] = []

    # ---- connection ----------------------------------------------------------------------------
    def connect(self) -> None:
        self._modules = import_rtde()
        self._rcv = self._open_receive()
        self._ctrl = self._open_control()

    def _open_receive(self) -> Any:
        _, rtde_receive = self._modules  # type: ignore[misc]
        try:
            rcv = rtde_receive.RTDEReceiveInterface(self.host, self.frequency, _RECEIVE_FIELDS)
        except RuntimeError as exc:
            raise DriverError(
                f"cannot connect to the UR controller at {self.host}: {_one_line(exc)}") from None
        if not rcv.isConnected():
            raise DriverError(
                f"the UR controller at {self.host} accepted RTDE but sends no data; check it is on")
        return rcv

    def _open_control(self) -> Any:
        rtde_control, _ = self._modules  # type: ignore[misc]
        try:
            return rtde_control.RTDEControlInterface(self.host, self.frequency)
        except RuntimeError as exc:
            raise DriverError(
                f"cannot start control of the UR controller at {self.host}: {_one_line(exc)} "
                "(is the robot powered, brakes released, in remote control?)"
            ) from None

    def close(self) -> None:
        ctrl, rcv, self._ctrl, self._rcv = self._ctrl, self._rcv, None, None
        for iface, stop_script in ((ctrl, True), (rcv, False)):
            if iface is None:
                continue
            try:
                if stop_script and iface.isConnected():
                    iface.stopScript()
                iface.disconnect()
            except RuntimeError:
                pass  # closing a dead link is not an error

    def __enter__(self) -> URRobot:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _connected(self) -> bool:
        return bool(self._ctrl is not None and self._rcv is not None and self._ctrl.isConnected()
                    and self._rcv.isConnected())

    def _healthy(self) -> bool:
        """Both links up and the control script running (or held by a safety stop, reported elsewhere)."""
        return self._connected() and (self._ctrl.isProgramRunning() or self._stopped() is not None)

    def _ensure_connected(self) -> None:
        """Reconnect a dropped link within reconnect_timeout_s, else ConnectionLost.

        ur-rtde 1.6.5's control interface reconnects by itself in its receive thread, but that thread never
        clears its reconnect flag and keeps reconnecting (re-uploading the script each time). So a lost link
        is handled by stopping both old interfaces and opening fresh ones; the old objects are kept alive,
        because their detached threads may still touch them.
        """
        if self._ctrl is None or self._rcv is None:
            raise DriverError("the UR robot is not connected: call connect() first")
        if self._healthy():
            return
        self._graveyard.append((self._ctrl, self._rcv))
        for iface in (self._ctrl, self._rcv):
            try:
                iface.disconnect()
            except RuntimeError:
                pass
        deadline = time.monotonic() + self.reconnect_timeout_s
        last = "no answer"
        while time.monotonic() < deadline:
            try:
                self._rcv = self._open_receive()
                self._ctrl = self._open_control()
                if self._healthy():
                    return
            except DriverError as exc:
                last = str(exc)
            time.sleep(0.1)
        raise ConnectionLost(
            f"lost the connection to the UR controller at {self.host} and could not reconnect within "
            f"{self.reconnect_timeout_s:g} s ({last}); check the cable and the controller, then resume"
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

        q_now = self.read_joints()
        check_motion(q_rad, q_now, speed_rad_s, accel_rad_s2, self.limits, self.envelope, self.joint_names)
        q = np.asarray(q_rad, float)
        speed = min(float(speed_rad_s), self.limits.max_speed_rad_s, UR_MAX_SPEED_RAD_S)
        accel = min(float(accel_rad_s2), self.limits.max_accel_rad_s2, UR_MAX_ACCEL_RAD_S2)
        self._raise_if_stopped("before the move")
        try:
            ok = self._ctrl.moveJ(q.tolist(), speed, accel, True)
        except (RuntimeError, ValueError) as exc:  # range_error from the client maps to ValueError
            raise MotionRejected(f"ur-rtde refused the move: {_one_line(exc)}") from None
        if not ok:
            self._raise_if_stopped("and refused the move")
            self._ensure_connected()
            raise DriverError(
                f"the UR controller at {self.host} did not run the move (control script not running)")
        return self._wait_arrival(q, timeout_s)

    def _wait_arrival(self, q: np.ndarray, timeout_s: float) -> np.ndarray:
        deadline = time.monotonic() + timeout_s
        while True:
            self._ensure_connected()
            self._raise_if_stopped("during the move")
            q_act = np.asarray(self._rcv.getActualQ(), float)
            qd = np.asarray(self._rcv.getActualQd(), float)
            if np.abs(q_act - q).max() <= self.arrive_tol_rad and np.abs(qd).max() < 1e-3:
                return q_act
            if time.monotonic() > deadline:
                self.stop()
                worst = int(np.argmax(np.abs(q_act - q)))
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
        except RuntimeError as exc:
            raise DriverError(f"stopJ failed on the UR controller at {self.host}: {_one_line(exc)}") from None
