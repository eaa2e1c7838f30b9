"""The in-process fakes and the URL registry: protocols, guard in the loop, errors, shared cells."""

from __future__ import annotations

import numpy as np
import pytest

from calib.kinematics import RobotModel
from drivers.base import (
    DriverError,
    MeasurementFailed,
    MotionRejected,
    Robot,
    RobotStatus,
    SafetyMode,
    Tracker,
    TrackerState,
    stop_and_confirm,
)
from drivers.fake import FakeRobot, FakeTracker
from drivers.guard import JointEnvelope, is_loopback
from drivers.registry import open_robot, open_tracker, shared_cell
from drivers.sim.cell import Cell, CellConfig
from drivers.ur.url import parse_url as parse_ur_url


@pytest.fixture
def cell() -> Cell:
    return Cell(CellConfig.default())


def test_fakes_implement_the_protocols(cell: Cell) -> None:
    assert isinstance(FakeRobot(cell), Robot)
    assert isinstance(FakeTracker(cell), Tracker)


def test_robot_needs_connection_and_reports_status(cell: Cell) -> None:
    robot = FakeRobot(cell)
    assert not robot.status().connected
    with pytest.raises(DriverError, match="not connected"):
        robot.read_joints()
    with robot:
        st = robot.status()
        assert st.connected and st.can_move and st.safety == SafetyMode.NORMAL and st.mode == "idle"
        np.testing.assert_allclose(st.q_rad, np.radians(cell.config.home_deg))


def test_robot_move_goes_through_the_guard(cell: Cell) -> None:
    home = cell.actual_joints()
    env = JointEnvelope.around(home, np.radians(5.0))
    with FakeRobot(cell, envelope=env) as robot:
        q = robot.move_joints(home + np.radians(4.0), 0.2, 0.5)
        np.testing.assert_allclose(q, home + np.radians(4.0))
        with pytest.raises(MotionRejected, match="outside the envelope"):
            robot.move_joints(home + np.radians(6.0), 0.2, 0.5)
        with pytest.raises(MotionRejected, match="over the cap"):
            robot.move_joints(home, 10.0, 0.5)
        np.testing.assert_allclose(robot.read_joints(), home + np.radians(4.0))  # nothing was sent


def test_robot_stop_halts_a_real_time_move() -> None:
    cell = Cell(CellConfig.default().replace(time_scale=1.0, settle_s=0.0))
    home = cell.actual_joints()
    with FakeRobot(cell) as robot:
        cell.command_joints(home + 0.3, 0.5, 1.0)
        assert robot.status().moving
        robot.stop()
        assert not robot.status().moving
        assert np.all(np.abs(robot.read_joints() - home) < 0.3)


def test_robot_move_timeout_stops_the_arm() -> None:
    cell = Cell(CellConfig.default().replace(time_scale=1.0))
    with FakeRobot(cell) as robot, pytest.raises(DriverError, match="did not finish within 0.05 s"):
        robot.move_joints(cell.actual_joints() + 0.2, 0.5, 1.0, timeout_s=0.05)
    assert not cell.is_moving()


def test_tracker_averages_and_keeps_samples(cell: Cell) -> None:
    with FakeTracker(cell) as tracker:
        m = tracker.measure(2, 40)
        st = tracker.status()
    assert st.connected and st.state == TrackerState.OK and st.identity.startswith("SIMTRACKER")
    assert m.holder == 2 and m.n_samples == 40 and m.samples_mm.shape == (40, 3)
    np.testing.assert_allclose(m.point_mm, m.samples_mm.mean(axis=0))
    np.testing.assert_allclose(m.std_mm, m.samples_mm.std(axis=0, ddof=1))
    assert np.all((m.std_mm > 0.01) & (m.std_mm < 0.03))  # configured sample noise 0.02 mm
    assert np.linalg.norm(m.point_mm - cell.truth().smr_true_mm[1]) < 0.06


def test_tracker_beam_break_raises_with_state(cell: Cell) -> None:
    cell.set_beam_blocked(True)
    with FakeTracker(cell) as tracker, pytest.raises(MeasurementFailed, match="holder 3: .*beam_broken") as e:
        tracker.measure(3, 10)
    assert e.value.state == TrackerState.BEAM_BROKEN


def test_tracker_waits_for_lock_after_a_move() -> None:
    cell = Cell(CellConfig.default().replace(time_scale=1.0, settle_s=0.05))
    cell.command_joints(cell.actual_joints() + 0.01, 1.0, 10.0)
    with FakeTracker(cell) as tracker:
        m = tracker.measure(1, 5)
    assert m.state == TrackerState.OK and m.faults and "not_locked" in m.faults[0]


def test_registry_fakes_share_one_cell() -> None:
    with open_robot("fake") as robot, open_tracker("fake://") as tracker:
        assert robot.cell is tracker.cell is shared_cell()
        before = tracker.measure(1, 5).point_mm
        robot.move_joints(robot.read_joints() + np.radians(1.0), 0.2, 0.5)
        after = tracker.measure(1, 5).point_mm
    assert np.linalg.norm(after - before) > 5.0  # the tracker saw the arm move


def test_registry_fake_options(tmp_path) -> None:
    state = tmp_path / "s.state"
    r = open_robot(f"fake://?state={state}")
    t = open_tracker(f"fake://?state={state}")
    assert r.cell is t.cell and r.cell is not shared_cell() and state.exists()
    with pytest.raises(DriverError, match="unknown option"):
        open_robot("fake://?speed=3")
    own = Cell(CellConfig.default())
    assert open_robot("fake", cell=own).cell is own


def test_registry_real_robot_needs_confirmation() -> None:
    with pytest.raises(DriverError, match="refusing to drive a real robot at 192.168.1.10 without confirm"):
        open_robot("ur://192.168.1.10")
    with pytest.raises(DriverError, match="without confirmation"):
        open_robot("ur://192.168.1.10", confirm=lambda host: False)
    with pytest.raises(DriverError, match="without confirmation"):
        open_robot("ur://robot.local", confirm="yes")
    with pytest.raises(DriverError, match="has no host"):
        open_robot("ur://")
    assert is_loopback("127.0.0.5") and is_loopback("localhost") and not is_loopback("10.0.0.1")
    host, opts = parse_ur_url("ur://127.0.0.2:frequency=125,reconnect_timeout_s=2.5")
    assert (host, opts) == ("127.0.0.2", {"frequency": 125, "reconnect_timeout_s": 2.5})
    for bad, message in (("name=x", "unknown option 'name'"), ("limits=9", "unknown option 'limits'"),
                         ("frequency=fast", "is not a number")):
        with pytest.raises(DriverError, match=message):
            open_robot(f"ur://127.0.0.2:{bad}")


def test_registry_ur_limits_come_from_the_model_and_are_named() -> None:
    pytest.importorskip("rtde_control")
    from drivers.ur.url import UR_DEFAULT_LIMITS

    plain = open_robot("ur://127.0.0.2")  # not connected: nothing is contacted
    assert plain.limits_source == UR_DEFAULT_LIMITS
    np.testing.assert_allclose(np.degrees(plain.limits.upper_rad), 360.0)
    ur5e = open_robot("ur://127.0.0.2", model="ur5e")
    m = RobotModel.load("ur5e")
    assert ur5e.limits_source == "ur5e model joint limits" and ur5e.joint_names == m.joint_names
    np.testing.assert_array_equal(ur5e.limits.lower_rad, m.lower_rad)
    assert open_robot("fake", model="ur10").limits_source == "ur10 model joint limits"
    with pytest.raises(DriverError, match=r"--model ur5e does not match the fake cell's robot \(ur10\)"):
        open_robot("fake", model="ur5e")
    with pytest.raises(DriverError, match="has 7 joints; a UR arm has 6"):
        open_robot("ur://127.0.0.2", model="kuka-lwr4p")
    # status of a real robot is read-only: no confirmation asked, and it refuses to move
    ro = open_robot("ur://192.168.1.10", read_only=True)
    with pytest.raises(MotionRejected, match="read-only"):
        ro.move_joints(np.zeros(6), 0.1, 0.1)


def test_registry_missing_ur_extra_is_one_clear_line(monkeypatch) -> None:
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda n, *a: None if "rtde" in n else real(n, *a))
    with pytest.raises(DriverError, match=r"ur-rtde extra is not installed: pip install 'localcal\[ur\]'"):
        open_robot("ur://127.0.0.2")


def test_registry_unknown_schemes_list_the_known_ones() -> None:
    with pytest.raises(DriverError, match="unknown robot URL 'kuka://x': use one of fake, fake://, ur://HOST"):
        open_robot("kuka://x")
    with pytest.raises(DriverError, match="unknown tracker URL '/dev/ttyUSB0': use one of .*serial:PORT"):
        open_tracker("/dev/ttyUSB0")
    with pytest.raises(DriverError, match="needs a port"):
        open_tracker("serial:")


def test_fake_serial_tracker_reads_the_same_cell(cell: Cell) -> None:
    with open_tracker("fake-serial", cell=cell) as serial_tracker, FakeTracker(cell) as fake:
        a = serial_tracker.measure(1, 20)
        b = fake.measure(1, 20)
    assert a.state == TrackerState.OK
    assert np.linalg.norm(a.point_mm - b.point_mm) < 0.08
    assert np.linalg.norm(a.point_mm - cell.truth().smr_true_mm[0]) < 0.06


@pytest.mark.parametrize("model", ["ur10", "ur5e"])
def test_robot_reports_the_cells_model_and_no_reconnects(model: str) -> None:
    robot = FakeRobot(Cell(CellConfig.default().replace(model=model)))
    assert robot.controller_model() == model and robot.reconnects == 0


def test_stop_and_confirm_reads_a_real_time_move_back_at_rest() -> None:
    cell = Cell(CellConfig.default().replace(time_scale=1.0, settle_s=0.0))
    home = cell.actual_joints()
    with FakeRobot(cell) as robot:
        cell.command_joints(home + 0.3, 0.5, 1.0)
        q, why = stop_and_confirm(robot)
        assert why == "" and not cell.is_moving()
        np.testing.assert_allclose(q, cell.actual_joints())
        assert np.all(np.abs(q - home) < 0.3)  # stopped short, read back where it is


class _NeverAtRest:
    """A robot whose stop does nothing it can see: always moving, or its link down."""

    def __init__(self, connected: bool) -> None:
        self.connected, self.stops = connected, 0

    def stop(self) -> None:
        self.stops += 1

    def status(self) -> RobotStatus:
        return RobotStatus(connected=self.connected, moving=self.connected, safety=SafetyMode.NORMAL,
                           mode="running", q_rad=np.zeros(6) if self.connected else None)


@pytest.mark.parametrize("connected, why", [(True, "it was still moving within 0.2 s"),
                                            (False, "the link to the robot is down within 0.2 s")])
def test_stop_and_confirm_never_claims_a_rest_it_did_not_read(connected: bool, why: str) -> None:
    robot = _NeverAtRest(connected)
    assert stop_and_confirm(robot, within_s=0.2) == (None, why)  # type: ignore[arg-type]
    assert robot.stops >= 2  # the stop is sent again while it waits


def test_a_second_ctrl_c_does_not_end_the_confirmation_early() -> None:
    cell = Cell(CellConfig.default())
    with FakeRobot(cell) as robot:
        real_status, hits = robot.status, []

        def status() -> RobotStatus:
            if not hits:
                hits.append(1)
                raise KeyboardInterrupt  # the operator pressing Ctrl-C again while it is checked
            return real_status()

        robot.status = status  # type: ignore[method-assign]
        q, why = stop_and_confirm(robot)
    assert hits and why == "" and q is not None
    np.testing.assert_allclose(q, cell.actual_joints())
