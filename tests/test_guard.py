"""The motion guard: every unsafe move is refused before it is sent, with a message naming joint and value."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.base import MotionLimits, MotionRejected
from drivers.guard import JointEnvelope, check_box, check_motion, check_path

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
        (0.0, 20.0, "speed must be a positive number"),
        (np.nan, 20.0, "speed must be a positive number"),
        (10.0, -1.0, "acceleration must be a positive number"),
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


def test_path_check_covers_the_start_too() -> None:
    outside = HOME + np.radians([0.0, 0.0, 0.0, 0.0, 0.0, 20.0])
    # entering the envelope from outside is allowed by default (first move of a plan) ...
    check_motion(HOME, outside, 0.1, 0.1, LIMITS, ENV)
    # ... but not when the whole straight path must stay inside
    with pytest.raises(MotionRejected, match=r"joint 6 start 20\.000 deg is outside the envelope"):
        check_motion(HOME, outside, 0.1, 0.1, LIMITS, ENV, check_start=True)


def test_box_path_is_inside_when_both_ends_are() -> None:
    """Convexity: every point of the straight segment between two in-box ends is in the box."""
    rng = np.random.default_rng(0)
    for _ in range(50):
        a, b = rng.uniform(ENV.lower_rad, ENV.upper_rad, (2, 6))
        check_path(a, b, ENV)
        for s in np.linspace(0.0, 1.0, 11):
            check_box(a + s * (b - a), ENV.lower_rad, ENV.upper_rad, "envelope")


def test_envelope_shape_is_checked() -> None:
    with pytest.raises(MotionRejected, match="6 lower and 6 upper"):
        check_motion(HOME, HOME, 0.1, 0.1, LIMITS, (np.zeros(5), np.ones(5)))
