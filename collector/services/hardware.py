"""The hardware checks behind `localcal robot ...` and `localcal tracker ...`: plain functions returning
typed reports, plain JSON values with the unit in every key (the CLI in collector.cli.hardware prints them;
tests call them directly). Device faults surface as DriverError / UserError; the CLI turns them into one line.
"""

from __future__ import annotations

import dataclasses
import signal
from collections.abc import Callable
from typing import NotRequired, TypedDict

import numpy as np

from collector.errors import UserError
from drivers.base import stop_and_confirm, stop_on_signals
from drivers.guard import check_request
from drivers.registry import open_robot, open_tracker

# Caps of a hand-commanded move: slow enough to hit the e-stop in time.
MAX_SPEED_DEG_S = 30.0
MAX_ACCEL_DEG_S2 = 60.0


class RobotStatusReport(TypedDict):
    url: str
    connected: bool
    mode: str  # the controller's robot mode, e.g. "running", "idle", "power_off"
    safety: str  # a drivers.base.SafetyMode value
    moving: bool
    joints_deg: list[float] | None


class MoveReport(TypedDict):
    url: str
    limits: str  # what the move was checked against, in words
    target_deg: list[float]
    joints_deg: list[float]  # read back at rest
    arrive_tol_deg: NotRequired[float]  # what "arrived" means, when the backend has a tolerance
    controller: NotRequired[str]  # what the controller runs now, when there is something to say


class TrackerStatusReport(TypedDict):
    url: str
    connected: bool
    state: str  # a drivers.base.TrackerState value
    identity: str
    temperature_c: float | None


class MeasureReport(TypedDict):
    url: str
    holder: int
    state: str  # a drivers.base.TrackerState value
    n_samples: int
    x_mm: float
    y_mm: float
    z_mm: float
    std_x_mm: float
    std_y_mm: float
    std_z_mm: float
    faults: NotRequired[list[str]]  # the recoverable faults seen (retried lines, ...)


def _deg(q_rad: np.ndarray) -> list[float]:
    return [round(float(v), 4) for v in np.degrees(q_rad)]


def parse_joints_deg(text: str, n_joints: int | None = None) -> np.ndarray:
    """'a,b,c,d,e,f' in degrees -> radians, through the one strict number parser; UserError naming the
    bad value (a hand-commanded move takes no '1_0' for 10 and no non-ASCII digits)."""
    from collector.formats import numbers, vectors

    values = vectors.parse_vector(text, None, "--joints", "deg", numbers.JOINT_LIMIT)
    if n_joints is not None and len(values) != n_joints:
        raise UserError(f"--joints: got {len(values)} values, the robot has {n_joints} joints")
    return np.radians(values)


class MoveInterrupted(Exception):
    """A hand-commanded move ended by Ctrl-C (signum None), SIGTERM or SIGHUP; says what is known of the arm.

    q_rest_rad: the joints read back at rest after the stop, None when that could not be confirmed (`why`).
    sent=False: the signal came before the move was sent (while connecting).
    """

    def __init__(self, signum: int | None, q_rest_rad: np.ndarray | None, why: str, sent: bool = True):
        self.signum, self.q_rest_rad, self.why, self.sent = signum, q_rest_rad, why, sent
        super().__init__(self.message())

    @property
    def exit_code(self) -> int:
        return 128 + (self.signum or signal.SIGINT)

    def message(self) -> str:
        what = f"stopped by {signal.Signals(self.signum).name}" if self.signum else "interrupted (Ctrl-C)"
        if not self.sent:
            return f"{what} before the move was sent; the arm was not moved"
        if self.q_rest_rad is not None:
            joints = ", ".join(f"{v:.3f}" for v in np.degrees(self.q_rest_rad))
            return f"{what}: the arm was stopped: read back at rest at joints_deg {joints}"
        return (f"{what}: a stop was sent, but the arm could not be read back at rest ({self.why}); it may "
                "still be moving: keep clear, watch it from the pendant (e-stop at hand), then check it with "
                "`localcal robot status`")


def robot_status(url: str) -> RobotStatusReport:
    """Connection, controller mode, safety state and joints (deg). Read-only (a UR gets no control
    script, its running program is left alone), so no confirmation is asked."""
    with open_robot(url, read_only=True) as robot:
        st = robot.status()
    return {
        "url": url,
        "connected": st.connected,
        "mode": st.mode,
        "safety": str(st.safety),
        "moving": st.moving,
        "joints_deg": None if st.q_rad is None else _deg(st.q_rad),
    }


def robot_move(
    url: str,
    joints_deg: str,
    speed_deg_s: float = 10.0,
    accel_deg_s2: float = 20.0,
    model: str | None = None,
    confirm: Callable[[str], bool] | None = None,
) -> MoveReport:
    """One guarded joint move; returns the joints read back (deg). confirm(host) is asked for a real robot.

    Joint limits: the model's (`model`, or the fake cell's), else the backend's default, which the
    result names; speed and acceleration are capped at MAX_SPEED_DEG_S / MAX_ACCEL_DEG_S2 on top.
    """
    q = parse_joints_deg(joints_deg)
    for option, value, unit in (("--speed-deg-s", speed_deg_s, "deg/s"), ("--accel-deg-s2", accel_deg_s2,
                                                                           "deg/s^2")):
        if not (np.isfinite(value) and value > 0):  # in the option's own units, before any conversion
            raise UserError(f"{option} must be a positive number of {unit}, got {value:g}")
    robot = open_robot(url, model=model, confirm=confirm)  # not connected: a confirmation comes first
    n = len(robot.limits.lower_rad)
    if len(q) != n:
        raise UserError(f"--joints: got {len(q)} values, the robot has {n} joints")
    robot.limits = dataclasses.replace(  # the hand-move caps replace the backend's default caps
        robot.limits,
        max_speed_rad_s=float(np.radians(MAX_SPEED_DEG_S)),
        max_accel_rad_s2=float(np.radians(MAX_ACCEL_DEG_S2)),
    )
    limits = (f"{robot.limits_source}; speed "
              f"{np.degrees(robot.limits.min_speed_rad_s):g}..{np.degrees(robot.limits.max_speed_rad_s):g} "
              f"deg/s, accel {np.degrees(robot.limits.min_accel_rad_s2):g}.."
              f"{np.degrees(robot.limits.max_accel_rad_s2):g} deg/s^2")
    speed, accel = float(np.radians(speed_deg_s)), float(np.radians(accel_deg_s2))
    # every check that needs no robot, before any link is opened (a 5.x controller would get a script)
    check_request(q, speed, accel, robot.limits, robot.envelope, robot.joint_names)
    try:
        with stop_on_signals(robot), robot:
            try:
                q_back = robot.move_joints(q, speed, accel)
            except KeyboardInterrupt as exc:  # Ctrl-C, or StopSignal (SIGTERM / SIGHUP): stop, then read
                q_rest, why = stop_and_confirm(robot)
                raise MoveInterrupted(getattr(exc, "signum", None), q_rest, why) from None
    except MoveInterrupted:
        raise
    except KeyboardInterrupt as exc:  # while connecting: no move was sent
        raise MoveInterrupted(getattr(exc, "signum", None), None, "", sent=False) from None
    out: MoveReport = {"url": url, "limits": limits, "target_deg": _deg(q), "joints_deg": _deg(q_back)}
    if robot.arrive_tol_rad is not None:  # what "arrived" means: every joint read back within this of it
        out["arrive_tol_deg"] = round(float(np.degrees(robot.arrive_tol_rad)), 6)
    state = robot.controller_state()
    if state:
        out["controller"] = state
    return out


def tracker_status(url: str) -> TrackerStatusReport:
    """Connection, state, identity and temperature of the tracker at url."""
    with open_tracker(url) as tracker:
        st = tracker.status()
    return {
        "url": url,
        "connected": st.connected,
        "state": str(st.state),
        "identity": st.identity,
        "temperature_c": st.temperature_c,
    }


def tracker_measure(url: str, holder: int, samples: int) -> MeasureReport:
    """One averaged measurement of the SMR in holder (1..3): point and per-axis std (mm, 5 decimals)."""
    if holder not in (1, 2, 3):
        raise UserError(f"--holder must be 1, 2 or 3, got {holder}")
    if samples < 1:
        raise UserError(f"--samples must be >= 1, got {samples}")
    with open_tracker(url) as tracker:
        m = tracker.measure(holder, samples)
    x, y, z = (round(float(v), 5) for v in m.point_mm)
    sx, sy, sz = (round(float(v), 5) for v in m.std_mm)
    out: MeasureReport = {"url": url, "holder": m.holder, "state": str(m.state), "n_samples": m.n_samples,
                          "x_mm": x, "y_mm": y, "z_mm": z, "std_x_mm": sx, "std_y_mm": sy, "std_z_mm": sz}
    if m.faults:
        out["faults"] = list(m.faults)
    return out
