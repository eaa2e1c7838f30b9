"""Checks every motion passes before it is sent to a robot: a refused move never reaches the arm.

All angles in radians inside; messages give degrees and name the joint (1-based, with its name when known).
is_loopback tells the loopback simulator from a real robot, which needs the operator's confirmation.
"""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from calib.motion import trapezoid_time_s
from drivers.base import MotionLimits, MotionRejected


@dataclass(frozen=True)
class JointEnvelope:
    """A per-joint box [lower_rad, upper_rad] the plan allows the arm to be in (narrower than the limits)."""

    lower_rad: np.ndarray
    upper_rad: np.ndarray

    @classmethod
    def of(cls, envelope: JointEnvelope | tuple[ArrayLike, ArrayLike] | None) -> JointEnvelope | None:
        """Accept an envelope or a (lower_rad, upper_rad) pair."""
        if envelope is None or isinstance(envelope, JointEnvelope):
            return envelope
        lo, hi = envelope
        return cls(np.asarray(lo, dtype=float), np.asarray(hi, dtype=float))

    @classmethod
    def around(cls, q_rad: ArrayLike, margin_rad: float) -> JointEnvelope:
        """The box spanned by joint configurations (..., n), widened by margin_rad."""
        q = np.atleast_2d(np.asarray(q_rad, dtype=float))
        return cls(q.min(axis=0) - margin_rad, q.max(axis=0) + margin_rad)


def _name(i: int, joint_names: tuple[str, ...] | None) -> str:
    return f"joint {i + 1}" + (f" ({joint_names[i]})" if joint_names and i < len(joint_names) else "")


def check_joints(
    q_rad: ArrayLike,
    n_joints: int,
    what: str = "target",
) -> np.ndarray:
    """Right count and finite values; returns q as a float array."""
    try:
        q = np.asarray(q_rad, dtype=float)
    except (TypeError, ValueError):
        raise MotionRejected(f"{what} joints {q_rad!r} are not numbers") from None
    if q.shape != (n_joints,):
        raise MotionRejected(f"{what} has {q.size} joint values, the robot has {n_joints}")
    bad = np.flatnonzero(~np.isfinite(q))
    if bad.size:
        raise MotionRejected(f"{what} joint {bad[0] + 1} is not a finite number ({q[bad[0]]})")
    return q


def check_box(
    q: np.ndarray,
    lower_rad: ArrayLike,
    upper_rad: ArrayLike,
    what: str,
    joint_names: tuple[str, ...] | None = None,
    label: str = "target",
) -> None:
    """Every joint within [lower, upper]; MotionRejected naming the first offending joint in degrees."""
    lo, hi = np.asarray(lower_rad, dtype=float), np.asarray(upper_rad, dtype=float)
    bad = np.flatnonzero((q < lo) | (q > hi))
    if bad.size:
        i = int(bad[0])
        raise MotionRejected(
            f"{_name(i, joint_names)} {label} {np.degrees(q[i]):.3f} deg is outside the {what} "
            f"[{np.degrees(lo[i]):.3f}, {np.degrees(hi[i]):.3f}] deg"
        )


def check_speed_accel(speed_rad_s: float, accel_rad_s2: float, limits: MotionLimits) -> None:
    """Speed and acceleration finite, positive, within [minimum, cap] of `limits`."""
    for value, low, cap, what, unit in (
        (speed_rad_s, limits.min_speed_rad_s, limits.max_speed_rad_s, "speed", "deg/s"),
        (accel_rad_s2, limits.min_accel_rad_s2, limits.max_accel_rad_s2, "acceleration", "deg/s^2"),
    ):
        if not (np.isfinite(value) and value > 0):  # said in degrees, like every other guard message
            raise MotionRejected(f"{what} must be a positive number, got {np.degrees(value):.6g} {unit}")
        if value > cap * (1 + 1e-12):
            raise MotionRejected(
                f"{what} {np.degrees(value):.3f} {unit} is over the cap of {np.degrees(cap):.3f} {unit}"
            )
        if value < low * (1 - 1e-12):
            raise MotionRejected(
                f"{what} {np.degrees(value):.3g} {unit} is under the minimum of {np.degrees(low):.3g} {unit}"
            )


def check_request(
    q_target: ArrayLike,
    speed_rad_s: float,
    accel_rad_s2: float,
    limits: MotionLimits,
    envelope: JointEnvelope | tuple[ArrayLike, ArrayLike] | None = None,
    joint_names: tuple[str, ...] | None = None,
) -> np.ndarray:
    """Every check that needs no robot: run it before connecting, so a refused move opens no link.

    Joint count, finite values, target within the limits and the envelope, speed and acceleration within
    [minimum, cap]. Returns the target as a float array.
    """
    n = len(limits.lower_rad)
    q = check_joints(q_target, n, "target")
    check_box(q, limits.lower_rad, limits.upper_rad, "joint limits", joint_names)
    env = JointEnvelope.of(envelope)
    if env is not None:
        if env.lower_rad.shape != (n,) or env.upper_rad.shape != (n,):
            raise MotionRejected(f"the envelope must give {n} lower and {n} upper joint bounds")
        check_box(q, env.lower_rad, env.upper_rad, "envelope", joint_names)
    check_speed_accel(speed_rad_s, accel_rad_s2, limits)
    return q


def move_time_s(q_from: ArrayLike, q_to: ArrayLike, speed_rad_s: float, accel_rad_s2: float) -> float:
    """Duration of a synchronized trapezoidal joint move (the leading joint's), for bounding waits."""
    d = float(np.max(np.abs(np.asarray(q_to, float) - np.asarray(q_from, float)), initial=0.0))
    return float(trapezoid_time_s(d, speed_rad_s, accel_rad_s2))


def check_motion(
    q_target: ArrayLike,
    q_now: ArrayLike,
    speed_rad_s: float,
    accel_rad_s2: float,
    limits: MotionLimits,
    envelope: JointEnvelope | tuple[ArrayLike, ArrayLike] | None = None,
    joint_names: tuple[str, ...] | None = None,
) -> None:
    """Refuse (MotionRejected, one line) any joint move that is not entirely safe to send.

    Checks: joint count and finite values of target and current joints; target within the joint
    limits and the envelope; speed and acceleration positive, finite, at least the minimums and under
    the caps of `limits`. The envelope is a box and a joint move interpolates every joint linearly, so
    from a start inside it the whole path stays inside when the target is (convexity); the first move
    of a plan may come from outside, towards the envelope.
    """
    n = len(limits.lower_rad)
    q = check_joints(q_target, n, "target")
    check_joints(q_now, n, "current position")
    check_request(q, speed_rad_s, accel_rad_s2, limits, envelope, joint_names)


def is_loopback(host: str) -> bool:
    """True for localhost and 127.0.0.0/8 (and ::1): the loopback UR controller, never a real arm."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
