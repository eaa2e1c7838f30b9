"""The motion guard: every unsafe move is refused before it is sent, with a message naming joint and value."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from drivers.base import MotionLimits, MotionRejected
from drivers.fake import FakeRobot
from drivers.guard import JointEnvelope, check_motion, check_request, move_time_s
from drivers.sim.cell import Cell, CellConfig

LIMITS = MotionLimits(np.radians([-360.0] * 6), np.radians([360.0] * 6), np.radians(30.0), np.radians(60.0))
HOME = np.radians([0.0, -90.0, 90.0, -90.0, -90.0, 0.0])
ENV = JointEnvelope.around(HOME, np.radians(10.0))
NAMES = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")


def test_a_safe_move_passes() -> None:
    check_motion(HOME + np.radians(5.0), HOME, np.radians(10.0), np.radians(20.0), LIMITS, ENV)
    check_motion(HOME, HOME, np.radians(30.0), np.radians(60.0), LIMITS, (ENV.lower_rad, ENV.upper_rad))


def test_out_of_envelope_names_joint_and_degrees() -> None:
    q = HOME.copy()
    q[2] = np.radians(101.5)
    with pytest.raises(MotionRejected) as exc:
        check_motion(q, HOME, 0.1, 0.1, LIMITS, ENV, NAMES)
    msg = str(exc.value)
    assert "joint 3 (elbow)" in msg and "101.500 deg" in msg and "[80.000, 100.000]" in msg
    assert "\n" not in msg


def test_out_of_joint_limits() -> None:
    q = HOME.copy()
    q[5] = np.radians(361.0)
    with pytest.raises(MotionRejected, match=r"joint 6 target 361\.000 deg is outside the joint limits"):
        check_motion(q, HOME, 0.1, 0.1, LIMITS)


@pytest.mark.parametrize(
    ("speed_deg", "accel_deg", "pattern"),
    [
        (31.0, 20.0, r"speed 31\.000 deg/s is over the cap of 30\.000 deg/s"),
        (10.0, 61.0, r"acceleration 61\.000 deg/s\^2 is over the cap of 60\.000"),
        (0.0, 20.0, "speed must be a positive number, got 0 deg/s$"),
        (np.nan, 20.0, "speed must be a positive number, got nan deg/s$"),
        (-5.0, 20.0, "speed must be a positive number, got -5 deg/s$"),  # in degrees, as it was given
        (10.0, -1.0, r"acceleration must be a positive number, got -1 deg/s\^2$"),
    ],
)
def test_speed_and_accel_caps(speed_deg: float, accel_deg: float, pattern: str) -> None:
    with pytest.raises(MotionRejected, match=pattern):
        check_motion(HOME, HOME, np.radians(speed_deg), np.radians(accel_deg), LIMITS, ENV)


def test_count_and_finite_values() -> None:
    with pytest.raises(MotionRejected, match="target has 5 joint values, the robot has 6"):
        check_motion(HOME[:5], HOME, 0.1, 0.1, LIMITS)
    bad = HOME.copy()
    bad[1] = np.inf
    with pytest.raises(MotionRejected, match="target joint 2 is not a finite number"):
        check_motion(bad, HOME, 0.1, 0.1, LIMITS)
    with pytest.raises(MotionRejected, match="current position has 7"):
        check_motion(HOME, np.zeros(7), 0.1, 0.1, LIMITS)
    with pytest.raises(MotionRejected, match="not numbers"):
        check_motion(["a"] * 6, HOME, 0.1, 0.1, LIMITS)


def test_first_move_may_enter_the_envelope_from_outside() -> None:
    outside = HOME + np.radians([0.0, 0.0, 0.0, 0.0, 0.0, 20.0])
    check_motion(HOME, outside, 0.1, 0.1, LIMITS, ENV)  # towards the plan's box: allowed
    with pytest.raises(MotionRejected, match=r"joint 6 \(wrist_3\) target 20\.000 deg is outside the env"):
        check_motion(outside, HOME, 0.1, 0.1, LIMITS, ENV, NAMES)  # away from it: refused


def test_the_simulated_arm_never_leaves_the_envelope_between_checked_moves() -> None:
    """Checking only targets is enough because a joint move is linear in joint space: sample the arm of
    the simulated cell during guarded moves (real time scaled) and every sample lies inside the box."""
    cell = Cell(CellConfig.default().replace(time_scale=0.05, settle_s=0.0))
    env = JointEnvelope.around(cell.actual_joints(), np.radians(8.0))
    rng = np.random.default_rng(3)
    targets = rng.uniform(env.lower_rad, env.upper_rad, (6, 6))
    samples: list[np.ndarray] = []
    done = threading.Event()

    def sample() -> None:
        while not done.is_set():
            samples.append(cell.actual_joints())
            time.sleep(0.002)

    with FakeRobot(cell, envelope=env) as robot:
        t = threading.Thread(target=sample)
        t.start()
        try:
            for q in targets:
                np.testing.assert_allclose(robot.move_joints(q, 0.5, 1.0), q, atol=1e-12)
            with pytest.raises(MotionRejected, match="outside the envelope"):
                robot.move_joints(env.upper_rad + 0.01, 0.5, 1.0)
        finally:
            done.set()
            t.join(5)
    q = np.array(samples)
    assert len(q) > 50 and np.ptp(q, axis=0).max() > np.radians(4.0)  # it did move, and was watched
    assert np.all((q >= env.lower_rad - 1e-12) & (q <= env.upper_rad + 1e-12))


def test_envelope_shape_is_checked() -> None:
    with pytest.raises(MotionRejected, match="6 lower and 6 upper"):
        check_motion(HOME, HOME, 0.1, 0.1, LIMITS, (np.zeros(5), np.ones(5)))


def test_minimum_speed_and_acceleration() -> None:
    """1e-300 deg/s is positive but would never arrive: below 0.1 deg/s (deg/s^2) is refused."""
    limits = MotionLimits(np.full(6, -np.pi), np.full(6, np.pi))
    with pytest.raises(MotionRejected, match=r"speed 1e-300 deg/s is under the minimum of 0.1 deg/s"):
        check_motion(np.zeros(6), np.zeros(6), np.radians(1e-300), 0.5, limits)
    with pytest.raises(MotionRejected, match=r"acceleration 0.05 deg/s\^2 is under the minimum of 0.1"):
        check_motion(np.zeros(6), np.zeros(6), 0.1, np.radians(0.05), limits)
    check_motion(np.zeros(6), np.zeros(6), np.radians(0.1), np.radians(0.1), limits)  # the minimum itself


def test_check_request_needs_no_current_joints() -> None:
    limits = MotionLimits(np.full(6, -1.0), np.full(6, 1.0))
    q = check_request([0.1] * 6, 0.2, 0.4, limits, (np.full(6, -0.5), np.full(6, 0.5)))
    np.testing.assert_array_equal(q, 0.1)
    with pytest.raises(MotionRejected, match="outside the envelope"):
        check_request([0.6] * 6, 0.2, 0.4, limits, (np.full(6, -0.5), np.full(6, 0.5)))


@pytest.mark.parametrize("d, v, a, expected", [
    (1.0, 0.5, 1.0, 1.0 / 0.5 + 0.5 / 1.0),  # trapezoid: reaches v
    (0.1, 0.5, 1.0, 2.0 * np.sqrt(0.1 / 1.0)),  # triangle: never reaches v
    (0.0, 0.5, 1.0, 0.0),
])
def test_move_time_estimate(d: float, v: float, a: float, expected: float) -> None:
    q0 = np.zeros(6)
    assert move_time_s(q0, q0 + np.array([0, 0, -d, 0, 0, 0]), v, a) == pytest.approx(expected)
