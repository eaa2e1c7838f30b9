"""Real devices: skipped unless --robot-host / --tracker-port are given (see tests/conftest.py).

Read-only checks run with the option alone. Tests that MOVE the robot also need LOCALCAL_HW_MOVE=1 in the
environment and keep to a few degrees at 5 deg/s inside a guarded envelope around the current pose:
    LOCALCAL_HW_MOVE=1 pytest tests/test_hardware.py --robot-host 192.168.1.10 --tracker-port /dev/ttyUSB0
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from drivers.base import MeasurementFailed, MotionLimits, TrackerState
from drivers.guard import JointEnvelope, check_motion
from drivers.registry import open_robot, open_tracker

pytestmark = pytest.mark.hardware
SPEED = np.radians(5.0)
ACCEL = np.radians(10.0)


def _tracker_url(port: str) -> str:
    return port if port.startswith(("serial:", "fake")) else f"serial:{port}"


def _moves_allowed() -> None:
    if os.environ.get("LOCALCAL_HW_MOVE") != "1":
        pytest.skip("moves a real robot: set LOCALCAL_HW_MOVE=1 to allow")


def test_robot_status(robot_host: str) -> None:
    with open_robot(f"ur://{robot_host}", read_only=True) as robot:  # no control script: nothing can move
        st = robot.status()
        q = robot.read_joints()
    assert st.connected
    assert q.shape == (6,) and np.all(np.isfinite(q))


def test_tracker_status_and_measure(tracker_port: str) -> None:
    with open_tracker(_tracker_url(tracker_port)) as tracker:
        st = tracker.status()
        assert st.connected and st.identity
        try:
            m = tracker.measure(1, 10)
        except MeasurementFailed as exc:
            pytest.skip(f"no SMR in holder 1 in view: {exc}")
    assert m.state == TrackerState.OK and m.n_samples == 10
    assert np.all(m.std_mm < 0.1)  # a settled SMR: tens of micrometres


def test_robot_small_guarded_move_and_back(robot_host: str) -> None:
    _moves_allowed()
    with open_robot(f"ur://{robot_host}", confirm=lambda host: True) as robot:
        q0 = robot.read_joints()
        robot.limits = MotionLimits(robot.limits.lower_rad, robot.limits.upper_rad, SPEED, ACCEL)
        env = JointEnvelope.around(q0, np.radians(2.0))
        robot.envelope = env  # the backend refuses anything outside it, whatever this test does
        q1 = q0.copy()
        q1[5] += np.radians(1.0)
        check_motion(q1, q0, SPEED, ACCEL, robot.limits, env)
        np.testing.assert_allclose(robot.move_joints(q1, SPEED, ACCEL), q1, atol=np.radians(0.01))
        np.testing.assert_allclose(robot.move_joints(q0, SPEED, ACCEL), q0, atol=np.radians(0.01))


def test_base_rotation_moves_smr_along_equal_chords(robot_host: str, tracker_port: str) -> None:
    """Model-free coupling check: equal base-joint steps move the SMR by equal chords of one circle."""
    _moves_allowed()
    with open_robot(f"ur://{robot_host}", confirm=lambda host: True) as robot, \
            open_tracker(_tracker_url(tracker_port)) as tracker:
        q0 = robot.read_joints()
        robot.limits = MotionLimits(robot.limits.lower_rad, robot.limits.upper_rad, SPEED, ACCEL)
        robot.envelope = JointEnvelope.around(q0, np.radians(2.0))
        points = []
        try:
            for k in range(3):
                q = q0.copy()
                q[0] += np.radians(0.5 * k)
                robot.move_joints(q, SPEED, ACCEL)
                points.append(tracker.measure(1, 20).point_mm)
        finally:
            robot.move_joints(q0, SPEED, ACCEL)
    p = np.array(points)
    c1, c2 = np.linalg.norm(p[1] - p[0]), np.linalg.norm(p[2] - p[1])
    assert c1 > 0.5 and abs(c1 - c2) < 0.05
