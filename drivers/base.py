"""What the campaign engine needs of a robot and a tracker: two small runtime-checkable protocols.

Backends (fake, ur-rtde, serial, TPI) implement these; nothing above drivers/ knows which one it has, and
nothing probes a device for undeclared attributes: what a device offers is declared here (tests check every
backend with isinstance and its info()). Joint angles in radians, lengths in mm, speeds in rad/s and rad/s^2.
"""

from __future__ import annotations

import contextlib
import signal
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from enum import StrEnum
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

from calib.errors import DeviceError, one_line

if TYPE_CHECKING:
    from drivers.guard import JointEnvelope

# Below these a move takes so long that its wait bound would be meaningless (1e-300 deg/s passes > 0).
MIN_SPEED_RAD_S = float(np.radians(0.1))
MIN_ACCEL_RAD_S2 = float(np.radians(0.1))


class DriverError(DeviceError):
    """A device fault the operator must see: the message is one line and says what to do."""


class ConnectionLost(DriverError):
    """The link to the device dropped; what was measured before it is kept, the session can resume."""


class ProtectiveStop(DriverError):
    """The robot is in protective or emergency stop: no further motion until the operator clears it."""


class ProgramStopped(DriverError):
    """The controller's program was stopped by someone else (pendant or dashboard Stop): an operator stop.

    The campaign records "stopped at the controller" and goes on only with --resume; a driver never
    restarts a program it did not stop itself.
    """


class MotionRejected(DriverError):
    """A motion was refused before it was sent: outside limits or envelope, or speed/accel over caps."""


class MeasurementFailed(DriverError):
    """The tracker could not give a valid point (beam broken, not locked, out of range, bad replies)."""

    state: TrackerState | None = None  # the tracker's state when the backend knows it (a retry may help)


class MeasurementOverdue(MeasurementFailed):
    """The measurement's deadline passed first (a tracker talking without answering, or far too slow);
    `faults` lists every line discarded meanwhile. Retrying rarely helps: the campaign stops after two."""

    def __init__(self, message: str, faults: tuple[str, ...] = (), deadline_s: float = 0.0) -> None:
        super().__init__(message)
        self.faults = faults
        self.deadline_s = deadline_s


class SafetyMode(StrEnum):
    NORMAL = "normal"
    REDUCED = "reduced"
    PROTECTIVE_STOP = "protective_stop"
    EMERGENCY_STOP = "emergency_stop"
    FAULT = "fault"
    UNKNOWN = "unknown"


class RobotMode(StrEnum):
    """The controller's robot mode (the RTDE guide's robot_mode, by name); UNKNOWN for a value outside it."""

    NO_CONTROLLER = "no_controller"
    DISCONNECTED = "disconnected"
    CONFIRM_SAFETY = "confirm_safety"
    BOOTING = "booting"
    POWER_OFF = "power_off"
    POWER_ON = "power_on"
    IDLE = "idle"
    BACKDRIVE = "backdrive"
    RUNNING = "running"
    UPDATING_FIRMWARE = "updating_firmware"
    UNKNOWN = "unknown"


@dataclass(frozen=True)
class RobotStatus:
    connected: bool
    moving: bool
    safety: SafetyMode
    mode: RobotMode  # the controller's robot mode (running, idle, power_off ...)
    q_rad: np.ndarray | None = None

    @property
    def can_move(self) -> bool:
        return self.connected and self.safety in (SafetyMode.NORMAL, SafetyMode.REDUCED)


@dataclass(frozen=True)
class MotionLimits:
    """Caps every motion is checked against before it is sent (the plan narrows, never widens, them)."""

    lower_rad: np.ndarray
    upper_rad: np.ndarray
    max_speed_rad_s: float = 0.5
    max_accel_rad_s2: float = 1.0
    min_speed_rad_s: float = MIN_SPEED_RAD_S
    min_accel_rad_s2: float = MIN_ACCEL_RAD_S2


@dataclass(frozen=True)
class RobotInfo:
    """What a robot backend knows of the arm it drives; None where it does not know (or cannot ask)."""

    backend: str  # e.g. "fake", "ur-rtde"
    model: str | None = None  # as the controller reports it, e.g. "UR10"
    serial: str | None = None
    software_version: str | None = None  # controller software / firmware, e.g. "5.11.0.108"
    controller_state: RobotMode | None = None  # the robot mode when connected (running, idle, power_off ...)


@runtime_checkable
class Robot(Protocol):
    """A joint-space robot. The attributes are part of the contract (callers read them, never probe)."""

    limits: MotionLimits  # every move is checked against these before it is sent
    limits_source: str  # where `limits` came from, in words for the operator ("ur10 model joint limits")
    envelope: JointEnvelope | None  # the plan's joint envelope, narrower than limits; None = limits only
    joint_names: tuple[str, ...] | None  # for messages; None when the backend has no model
    arrive_tol_rad: float | None  # "arrived": every joint within this of the target at rest; None = exact
    reconnects: int  # links re-established after a drop (a move in flight then is re-checked)

    def controller_model(self) -> str | None:
        """The robot model the controller reports (e.g. "UR10"); None when it cannot tell."""
        ...
    def controller_state(self) -> str:
        """What the controller runs after close(), in words for the operator; "" when nothing to say."""
        ...
    def info(self) -> RobotInfo: ...
    def connect(self) -> None: ...
    def close(self) -> None: ...
    def __enter__(self) -> Robot: ...
    def __exit__(self, *exc: object) -> None: ...
    def move_joints(
        self, q_rad: np.ndarray, speed_rad_s: float, accel_rad_s2: float, timeout_s: float = 60.0
    ) -> np.ndarray:
        """Block until the arm has reached and settled at q_rad; return the joints read back."""
        ...
    def read_joints(self) -> np.ndarray: ...
    def status(self) -> RobotStatus: ...
    def stop(self) -> None: ...


class TrackerState(StrEnum):
    OK = "ok"
    BEAM_BROKEN = "beam_broken"
    NOT_LOCKED = "not_locked"
    OUT_OF_RANGE = "out_of_range"
    BUSY = "busy"
    ERROR = "error"


@dataclass(frozen=True)
class Weather:
    """Air as the tracker reports it (its weather station, or the values it was given)."""

    temperature_c: float
    pressure_mbar: float
    humidity_pct: float


class TrackerMode(StrEnum):
    """What a tracker measures: an SMR's centre (3D point) or a 6DoF probe's pose."""

    POINT_3D = "3d"
    POSE_6DOF = "6dof"


@dataclass(frozen=True)
class TrackerInfo:
    """What a tracker backend knows of its instrument; None where it does not know."""

    backend: str  # e.g. "fake", "serial", "emscon-tpi"
    identity: str = ""  # the one-line identity, as in TrackerStatus
    model: str | None = None
    serial: str | None = None
    software_version: str | None = None  # firmware / server version
    mode: TrackerMode = TrackerMode.POINT_3D  # what it measures as opened


@dataclass(frozen=True)
class TrackerStatus:
    connected: bool
    state: TrackerState
    identity: str = ""
    temperature_c: float | None = None
    weather: Weather | None = None


NEST_HOLDER = 0  # the label of a fixed nest SMR's measurement (plate holders are 1..3)
AIM_RADIUS_MM = 25.0  # default search radius about an aim: under half the plate's holder spacing


@dataclass(frozen=True)
class Aim:
    """Where the campaign predicts the reflector to measure: a point in the tracker frame (mm) and the
    radius (mm) about it within which the tracker may search for it."""

    point_mm: np.ndarray
    radius_mm: float = AIM_RADIUS_MM


@dataclass(frozen=True)
class Measurement:
    """An averaged SMR centre (mm) with its per-axis std (mm), over n_samples valid samples."""

    point_mm: np.ndarray
    std_mm: np.ndarray
    n_samples: int
    state: TrackerState
    holder: int
    samples_mm: np.ndarray = field(default_factory=lambda: np.empty((0, 3)))  # raw, for recording
    faults: tuple[str, ...] = ()  # recoverable faults seen (retried lines, etc.), for the record
    weather: Weather | None = None  # the air the tracker measured in, when it reports it
    # when the samples were in (wall clock, ns since the epoch): stamped by the backend as it makes the
    # result, not when the collector records it later, so drift correction places the point in time
    measured_ns: int = field(default_factory=time.time_ns)


@dataclass(frozen=True)
class PoseMeasurement:
    """A 6DoF probe's pose in the tracker frame: 4x4, mm; per-axis std of position (mm) and angles (deg)."""

    pose_mm: np.ndarray
    std_mm: np.ndarray
    std_deg: np.ndarray
    n_samples: int
    weather: Weather | None = None
    faults: tuple[str, ...] = ()
    measured_ns: int = field(default_factory=time.time_ns)  # as Measurement.measured_ns


@runtime_checkable
class Tracker(Protocol):
    """A laser tracker. identity is "" until connect() has read it."""

    identity: str
    modes: tuple[TrackerMode, ...]  # what the backend can measure (a TPI tracker: 3d or 6dof, by URL)
    mode: TrackerMode  # what it measures as opened: measure() needs POINT_3D
    has_weather: bool  # its measurements and status carry the air (Weather) it measured in
    aims: bool  # measure() points the beam at its Aim and searches there; False: the aim is ignored

    def info(self) -> TrackerInfo: ...
    def connect(self) -> None: ...
    def close(self) -> None: ...
    def __enter__(self) -> Tracker: ...
    def __exit__(self, *exc: object) -> None: ...
    def status(self) -> TrackerStatus: ...
    def measure(self, holder: int, n_samples: int = 50, aim: Aim | None = None) -> Measurement:
        """Average n_samples valid samples of the SMR in `holder` (1..3; NEST_HOLDER: a fixed nest, which
        needs an aim); raise MeasurementFailed. An aiming tracker first points its beam at `aim` and
        searches within its radius ("reflector not found" -> MeasurementFailed); others ignore it."""
        ...


class StopSignal(KeyboardInterrupt):
    """SIGTERM / SIGHUP turned into an exception by stop_on_signals.

    A KeyboardInterrupt, not a DriverError: code that skips a failed pose and carries on must not carry on
    after the operator (or a supervisor) asked the process to end.
    """

    def __init__(self, signum: int) -> None:
        self.signum = signum
        super().__init__(f"stopped by {signal.Signals(signum).name}")


def _stop_quietly(robot: Robot) -> None:
    with contextlib.suppress(Exception):
        robot.stop()


STOP_SIGNALS = tuple(getattr(signal, n) for n in ("SIGTERM", "SIGHUP") if hasattr(signal, n))


@contextlib.contextmanager
def stop_on_signals(robot: Robot, signals: tuple[int, ...] = STOP_SIGNALS) -> Iterator[Robot]:
    """Inside the block SIGTERM / SIGHUP raise StopSignal; any exception leaving it stops the arm first.

    Python's default for SIGTERM is to die at once, leaving a moving arm to finish its move; Ctrl-C already
    raises KeyboardInterrupt, which this also answers with robot.stop(). Only the first signal raises (a
    second one while stopping is ignored). Outside the main thread handlers cannot be set: the block then
    only gets the stop-on-exception part. Handlers are restored on exit.
    """
    fired: list[int] = []

    def handler(signum: int, _frame: object) -> None:
        if not fired:
            fired.append(signum)
            raise StopSignal(signum)

    in_main = threading.current_thread() is threading.main_thread()
    previous = {s: signal.signal(s, handler) for s in signals} if in_main else {}
    try:
        yield robot
    except BaseException:
        fired.append(0)  # from here on, further signals are ignored until the stop is sent
        _stop_quietly(robot)
        raise
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


REST_CONFIRM_S = 2.0  # how long a stop may take to be read back at rest before it is called unconfirmed


def stop_and_confirm(robot: Robot, within_s: float = REST_CONFIRM_S) -> tuple[np.ndarray | None, str]:
    """Stop the arm and read it back at rest: (joints, "") or (None, why it could not be confirmed).

    At rest = connected, not moving (every joint speed under the backend's threshold, ~1e-3 rad/s) and
    the joints unchanged between two readings 20 ms apart. A second Ctrl-C meanwhile does not end the
    check early (the stop is sent again), so what the operator is told about the arm is what was read.
    """
    deadline = time.monotonic() + within_s
    why, last = "", None
    while time.monotonic() < deadline:
        try:
            robot.stop()
            st = robot.status()
            if not st.connected or st.q_rad is None:
                why, last = "the link to the robot is down", None
            elif st.moving:
                why, last = "it was still moving", None
            elif last is not None and float(np.abs(st.q_rad - last).max()) < 1e-5:
                return st.q_rad, ""
            else:
                last = st.q_rad
        except DriverError as exc:
            why, last = one_line(exc), None
        except KeyboardInterrupt:
            pass
        with contextlib.suppress(KeyboardInterrupt):
            time.sleep(0.02)
    return None, f"{why or 'no reading'} within {within_s:g} s"
