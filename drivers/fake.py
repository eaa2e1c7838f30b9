"""In-process fake robot and tracker on one simulated Cell: what the tracker reads follows the arm.

They implement drivers.base.Robot / Tracker, run every move through drivers.guard first, and report
faults with the same exceptions the real backends raise.

Scheme `fake` (drivers.registry): `fake` or `fake://[?cell=CONFIG.toml&state=STATE_FILE&aim=1]`. The fakes of
one process share one Cell per (config, state) pair, so a robot and a tracker opened by URL see the same
arm; with `state=FILE` separate processes do too. `aim=1` makes the tracker an aiming one (as tpi://): it
measures the reflector it finds within the aim's radius (Cell.locate), a nest SMR included.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any, Self

import numpy as np
from numpy.typing import ArrayLike

from drivers.base import (
    NEST_HOLDER,
    Aim,
    DriverError,
    Measurement,
    MeasurementFailed,
    MotionLimits,
    ProtectiveStop,
    RobotInfo,
    RobotMode,
    RobotStatus,
    SafetyMode,
    TrackerInfo,
    TrackerMode,
    TrackerState,
    TrackerStatus,
)
from drivers.guard import JointEnvelope, check_motion
from drivers.sim.cell import Cell, CellConfig
from drivers.url_options import Choice, Spec, Text, parse_options, split_items, split_scheme

SCHEME = "fake"
CELL_OPTIONS: Spec = {"cell": Text(), "state": Text()}  # file paths
OPTIONS: Spec = {**CELL_OPTIONS, "aim": Choice(("0", "1"))}  # aim=1: the fake tracker aims (as tpi://)

_cells: dict[tuple[str, str], Cell] = {}
_cells_lock = threading.Lock()


def shared_cell(config: str | Path | None = None, state: str | Path | None = None) -> Cell:
    """The process-wide Cell for a config file and state file (None = the default cell, in memory)."""
    key = (str(Path(config).resolve()) if config else "", str(Path(state).resolve()) if state else "")
    with _cells_lock:
        if key not in _cells:
            _cells[key] = Cell(CellConfig.load(config), shared_state=state)
        return _cells[key]


def url_cell(url: str, cell: Cell | None, scheme: str = SCHEME) -> Cell:
    """The cell a fake URL (`scheme` or `scheme://?cell=...&state=...`) names, or the given one."""
    rest = "" if url == scheme else split_scheme(url, scheme)
    where, _, query = rest.partition("?")
    if where:
        raise DriverError(f"'{url}': a fake has no host: use {scheme} or {scheme}://?cell=CONFIG.toml&state=FILE")
    spec = OPTIONS if scheme == SCHEME else CELL_OPTIONS  # other schemes (fake-serial) do not aim
    options, _ = parse_options(url, split_items(url, query, "&"), spec)
    paths = {key: str(value) for key, value in options.items() if key in CELL_OPTIONS}  # Text: str already
    if cell is not None:
        if paths:
            raise DriverError(f"'{url}': give either a cell object or ?cell=/?state= options, not both")
        return cell
    return shared_cell(paths.get("cell"), paths.get("state"))


def open_robot(
    url: str,
    *,
    limits: MotionLimits | None = None,
    envelope: JointEnvelope | tuple[ArrayLike, ArrayLike] | None = None,
    cell: Cell | None = None,
    model: str | None = None,
    **_context: Any,
) -> FakeRobot:
    """drivers.registry's entry for fake robots; `model` must name the cell's robot (a check, not a choice).
    A fake needs no confirmation and has no read-only mode (it has no program to leave alone)."""
    from calib.kinematics import RobotModel

    robot = FakeRobot(url_cell(url, cell), limits=limits, envelope=envelope)
    if model is not None and RobotModel.load(model).name != robot.cell.model.name:
        raise DriverError(f"--model {model} does not match the fake cell's robot ({robot.cell.model.name})")
    robot.url = url
    return robot


def open_tracker(url: str, *, cell: Cell | None = None, **_context: Any) -> FakeTracker:
    """drivers.registry's entry for fake trackers."""
    query = url.partition("?")[2]
    options, _ = parse_options(url, split_items(url, query, "&"), OPTIONS) if query else ({}, [])
    tracker = FakeTracker(url_cell(url, cell), aims=options.get("aim") == "1")
    tracker.url = url
    return tracker


def default_limits(cell: Cell, max_speed_rad_s: float = 0.5, max_accel_rad_s2: float = 1.0) -> MotionLimits:
    """The model's joint limits with the default speed and acceleration caps."""
    m = cell.model
    return MotionLimits(m.lower_rad.copy(), m.upper_rad.copy(), max_speed_rad_s, max_accel_rad_s2)


class _InProcessDevice:
    """Connection bookkeeping of an in-process fake: nothing to open, but the same usage rules."""

    kind = "device"
    _connected = False

    def connect(self) -> None:
        self._connected = True

    def close(self) -> None:
        self._connected = False

    def __enter__(self) -> Self:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _need_connection(self) -> None:
        if not self._connected:
            raise DriverError(f"fake {self.kind} is not connected: use it in a with block or call connect()")


class FakeRobot(_InProcessDevice):
    """drivers.base.Robot on a Cell; move_joints blocks until the arm has settled."""

    kind = "robot"

    def __init__(
        self,
        cell: Cell,
        limits: MotionLimits | None = None,
        envelope: JointEnvelope | tuple[ArrayLike, ArrayLike] | None = None,
    ):
        self.cell = cell
        self.limits = limits or default_limits(cell)
        self.limits_source = "caller's limits" if limits else f"{cell.model.name} model joint limits"
        self.envelope = JointEnvelope.of(envelope)
        self.url = "fake://"
        self.reconnects = 0  # an in-process cell never drops its link
        self.arrive_tol_rad: float | None = None  # a move ends when the cell has settled on its target
        self._connected = False

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.cell.model.joint_names

    def controller_model(self) -> str | None:
        """The model name of the in-process cell's robot (e.g. "ur10"), None when it has none."""
        return self.cell.model.name or None

    def controller_state(self) -> str:
        return ""  # no controller program to leave behind

    def info(self) -> RobotInfo:
        mode = self.status().mode if self._connected else None
        return RobotInfo(backend="fake", model=self.controller_model(), controller_state=mode)

    def move_joints(
        self, q_rad: np.ndarray, speed_rad_s: float, accel_rad_s2: float, timeout_s: float = 60.0
    ) -> np.ndarray:
        self._need_connection()
        if self.cell.in_protective_stop:
            raise ProtectiveStop("robot is in protective stop: clear it on the teach pendant, then resume")
        check_motion(q_rad, self.cell.actual_joints(), speed_rad_s, accel_rad_s2, self.limits, self.envelope,
                     self.cell.model.joint_names)
        self.cell.command_joints(np.asarray(q_rad, dtype=float), speed_rad_s, accel_rad_s2)
        if not self.cell.wait_until_settled(timeout_s):
            self.cell.halt()
            raise DriverError(f"move did not finish within {timeout_s:g} s; the arm was stopped")
        if self.cell.in_protective_stop:
            q = np.degrees(self.cell.actual_joints())
            raise ProtectiveStop(
                "protective stop during the move; arm stopped at ["
                + ", ".join(f"{v:.2f}" for v in q)
                + "] deg"
            )
        return self.cell.actual_joints()

    def read_joints(self) -> np.ndarray:
        self._need_connection()
        return self.cell.actual_joints()

    def status(self) -> RobotStatus:
        if not self._connected:
            return RobotStatus(connected=False, moving=False, safety=SafetyMode.UNKNOWN,
                               mode=RobotMode.DISCONNECTED)
        stopped = self.cell.in_protective_stop
        moving = self.cell.is_moving()
        return RobotStatus(
            connected=True,
            moving=moving,
            safety=SafetyMode.PROTECTIVE_STOP if stopped else SafetyMode.NORMAL,
            mode=RobotMode.RUNNING if moving else RobotMode.IDLE,
            q_rad=self.cell.actual_joints(),
        )

    def stop(self) -> None:
        self.cell.halt()


class FakeTracker(_InProcessDevice):
    """drivers.base.Tracker on a Cell: averages n samples, keeps them raw, waits briefly for lock."""

    kind = "tracker"
    modes = (TrackerMode.POINT_3D,)
    mode = TrackerMode.POINT_3D
    has_weather = False  # status() gives a fixed 20 degC, measurements no weather

    def __init__(self, cell: Cell, lock_timeout_s: float = 10.0, aims: bool = False):
        self.cell = cell
        self.lock_timeout_s = lock_timeout_s
        self.aims = aims  # True: measure() locates the reflector about its Aim (Cell.locate)
        self.url = "fake://"
        self._connected = False

    @property
    def identity(self) -> str:
        return self.cell.config.identity

    def info(self) -> TrackerInfo:
        parts = [p.strip() or None for p in self.identity.split(",")]  # "VENDOR,MODEL,SERIAL"
        return TrackerInfo(backend="fake", identity=self.identity, model=parts[1] if len(parts) > 1 else None,
                           serial=parts[2] if len(parts) > 2 else None)

    def status(self) -> TrackerStatus:
        ident = self.cell.config.identity
        if not self._connected:
            return TrackerStatus(connected=False, state=TrackerState.ERROR, identity=ident)
        _, state = self.cell.measure(1, 1, rng=np.random.default_rng(0))  # a probe: no measurement rank used
        return TrackerStatus(connected=True, state=state, identity=ident, temperature_c=20.0)

    def measure(self, holder: int, n_samples: int = 50, aim: Aim | None = None) -> Measurement:
        self._need_connection()
        faults: tuple[str, ...] = ()
        target = self._locate(holder, aim) if self.aims else holder
        if target == NEST_HOLDER:
            samples, state = self.cell.measure_nest(n_samples)
        else:
            samples, state = self.cell.measure(target, n_samples)
        if target != NEST_HOLDER and state == TrackerState.NOT_LOCKED \
                and self.cell.wait_until_settled(self.lock_timeout_s):
            faults = ("not_locked: waited for the arm to settle",)
            samples, state = self.cell.measure(target, n_samples)
        if state != TrackerState.OK:
            exc = MeasurementFailed(f"holder {holder}: tracker reports {state.value}")
            exc.state = state
            raise exc
        std = samples.std(axis=0, ddof=1) if len(samples) > 1 else np.zeros(3)
        return Measurement(
            point_mm=samples.mean(axis=0), std_mm=std, n_samples=len(samples), state=state, holder=holder,
            samples_mm=samples, faults=faults,
        )

    def _locate(self, holder: int, aim: Aim | None) -> int:
        """The reflector the beam finds about the aim (any of the plate's, or the nest); without an aim the
        labelled holder (a nest cannot be found without one)."""
        if aim is None:
            if holder == NEST_HOLDER:
                raise DriverError("a nest SMR is measured only with an aim (its position)")
            return holder
        self.cell.wait_until_settled(self.lock_timeout_s)  # the search sees where the SMRs come to rest
        found = self.cell.locate(aim.point_mm, aim.radius_mm)
        if found is None:
            where = ", ".join(f"{v:.1f}" for v in np.asarray(aim.point_mm, dtype=float))
            exc = MeasurementFailed(f"holder {holder}: reflector not found within {aim.radius_mm:g} mm of "
                                    f"the aim ({where}) mm")
            exc.state = TrackerState.NOT_LOCKED
            raise exc
        return found
