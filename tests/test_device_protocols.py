"""Every backend is what drivers.base declares: isinstance on the runtime-checkable protocols (every declared
attribute and method present) and info() telling what the backend knows of its device, checked against
what the simulator behind it was built with."""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterator
from contextlib import contextmanager
from itertools import count

import numpy as np
import pytest

from drivers.base import (
    MotionLimits,
    Robot,
    RobotInfo,
    Tracker,
    TrackerInfo,
    TrackerMode,
)
from drivers.fake import FakeRobot, FakeTracker
from drivers.registry import open_robot, open_tracker
from drivers.sim.cell import Cell, CellConfig

_hosts = count(2)
LIMITS = MotionLimits(np.full(6, -np.pi), np.full(6, np.pi))


def _host() -> str:
    return f"127.{10 + os.getpid() % 240}.3.{next(_hosts)}"  # own addresses: other files use .0, .1, .8, .9


def test_infos_are_small_frozen_records() -> None:
    info = RobotInfo(backend="x")
    with pytest.raises(dataclasses.FrozenInstanceError):
        info.model = "UR10"  # type: ignore[misc]
    assert (info.model, info.serial, info.software_version, info.controller_state) == (None,) * 4
    assert TrackerInfo(backend="x").mode is TrackerMode.POINT_3D


@pytest.mark.parametrize("model", ["ur10", "ur5e"])
def test_fake_robot_declares_what_the_cell_has(model: str) -> None:
    cell = Cell(CellConfig.default().replace(model=model))
    robot = open_robot("fake", cell=cell)
    assert isinstance(robot, Robot) and isinstance(robot, FakeRobot)
    assert robot.joint_names == cell.model.joint_names and len(robot.joint_names) == 6
    assert robot.limits_source == f"{model} model joint limits" and robot.envelope is None
    assert robot.arrive_tol_rad is None and robot.reconnects == 0 and robot.controller_state() == ""
    assert robot.info() == RobotInfo(backend="fake", model=model)  # not connected: no controller state
    with robot:
        assert robot.info().controller_state == "idle"
    caller = FakeRobot(cell, limits=LIMITS)
    assert caller.limits_source == "caller's limits" and caller.limits is LIMITS


def test_a_plain_object_is_no_robot_nor_tracker() -> None:
    """The protocols check the declared attributes, not only the methods: a stand-in lacking them fails."""

    class MovesOnly:
        limits = LIMITS

        def connect(self) -> None: ...
        def close(self) -> None: ...
        def __enter__(self) -> MovesOnly: ...
        def __exit__(self, *exc: object) -> None: ...
        def move_joints(self, *a: object) -> None: ...
        def read_joints(self) -> None: ...
        def status(self) -> None: ...
        def stop(self) -> None: ...

    assert not isinstance(MovesOnly(), Robot)
    assert not isinstance(MovesOnly(), Tracker)


def test_fake_tracker_names_the_cells_instrument() -> None:
    cell = Cell(CellConfig.default())
    tracker = open_tracker("fake", cell=cell)
    assert isinstance(tracker, Tracker) and isinstance(tracker, FakeTracker)
    assert tracker.modes == (TrackerMode.POINT_3D,) and tracker.mode is TrackerMode.POINT_3D
    assert not tracker.has_weather
    assert tracker.info() == TrackerInfo(backend="fake", identity="SIMTRACKER,localcal-sim,0001",
                                         model="localcal-sim", serial="0001")


def test_serial_tracker_info_is_its_id_reply() -> None:
    cell = Cell(CellConfig.default().replace(identity="ACME,T-900,4711"))
    tracker = open_tracker("fake-serial", cell=cell)
    assert isinstance(tracker, Tracker)
    assert tracker.info() == TrackerInfo(backend="serial")  # nothing known before the ID command
    with tracker:
        info = tracker.info()
        assert tracker.status().connected
    assert info == TrackerInfo(backend="serial", identity="ACME T-900 s/n 4711 fw emu-1.0",
                               model="ACME T-900", serial="4711", software_version="emu-1.0")
    assert tracker.modes == (TrackerMode.POINT_3D,) and not tracker.has_weather


@pytest.mark.sim
@pytest.mark.parametrize("mode", ["3d", "6dof"])
def test_tpi_tracker_info_comes_from_the_system_status(mode: str) -> None:
    from drivers.sim.tpi_emulator import TpiEmulator, TpiServer
    from drivers.tpi.client import TpiTracker

    cell = Cell(CellConfig.default())
    with TpiServer(TpiEmulator(cell, initialized=True), "127.0.0.1", 0) as server:
        tracker = open_tracker(f"{server.url}?timeout_s=2&mode={mode}")
        assert isinstance(tracker, Tracker) and isinstance(tracker, TpiTracker)
        assert tracker.info().serial is None  # not connected yet
        with tracker:
            info = tracker.info()
            weather = tracker.status().weather
    assert tracker.modes == (TrackerMode.POINT_3D, TrackerMode.POSE_6DOF) and tracker.has_weather
    assert weather is not None and weather.pressure_mbar == 1013.25
    assert info.backend == "emscon-tpi" and info.mode is TrackerMode(mode) and tracker.mode == mode
    assert (info.serial, info.software_version) == ("1", "3.6.0")
    assert info.identity.startswith("Leica emScon 3.6.0, tracker serial 1")


@contextmanager
def ur_controller(version: str) -> Iterator[str]:
    """The loopback UR controller, in this process (threads), on an address of its own."""
    from drivers.sim.ur_controller import FakeURController

    host = _host()
    ctl = FakeURController(host, Cell(CellConfig.default()), version=version)
    ctl.start()
    try:
        yield host
    finally:
        ctl.stop()


@pytest.mark.sim
@pytest.mark.timeout(60)
@pytest.mark.parametrize("version, model, serial", [("5.11.0", "UR10", "20185500001"),
                                                    ("10.7.0", None, None)])
def test_ur_robot_info_from_the_handshake_and_the_dashboard(version: str, model: str | None,
                                                             serial: str | None) -> None:
    """Read-only (receive link only): the version from the RTDE handshake; model and serial from the
    dashboard, which PolyScope X (10.x) does not have."""
    pytest.importorskip("rtde_receive")
    with ur_controller(version) as host:
        robot = open_robot(f"ur://{host}:connect_timeout_s=10", read_only=True, model="ur10")
        assert isinstance(robot, Robot)
        assert robot.joint_names is not None and len(robot.joint_names) == 6
        assert robot.limits_source == "ur10 model joint limits" and robot.arrive_tol_rad == 1e-3
        assert robot.info().software_version is None  # not connected: nothing known of the controller
        with robot:
            info = robot.info()
            mode = robot.status().mode
        after = robot.info()
    assert info.backend == "ur-rtde" and info.software_version.startswith(version)
    assert (info.model, info.serial) == (model, serial) and robot.controller_model() == model
    assert info.controller_state == mode and mode in ("idle", "running")
    assert after.controller_state is None and robot.reconnects == 0
