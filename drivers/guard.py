"""Checks every motion passes before it is sent to a robot: a refused move never reaches the arm.

All angles in radians inside; messages give degrees and name the joint (1-based, with its name when known).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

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


def check_path(
    q_from: np.ndarray,
    q_to: np.ndarray,
    envelope: JointEnvelope,
    joint_names: tuple[str, ...] | None = None,
) -> None:
    """The straight joint-space path q_from -> q_to stays in the envelope.

    A box is convex, so the segment is inside exactly when both ends are: checking the ends is exact
    (a joint move interpolates every joint linearly in time-scaled form, so it follows that segment).
    """
    check_box(q_from, envelope.lower_rad, envelope.upper_rad, "envelope", joint_names, label="start")
    check_box(q_to, envelope.lower_rad, envelope.upper_rad, "envelope", joint_names, label="target")


def check_motion(
    q_target: ArrayLike,
    q_now: ArrayLike,
    speed_rad_s: float,
    accel_rad_s2: float,
    limits: MotionLimits,
    envelope: JointEnvelope | tuple[ArrayLike, ArrayLike] | None = None,
    joint_names: tuple[str, ...] | None = None,
    check_start: bool = False,
) -> None:
    """Refuse (MotionRejected, one line) any joint move that is not entirely safe to send.

    Checks: joint count and finite values of target and current joints; target within the joint
    limits; if an envelope is given, the whole straight path within it (both ends; with
    check_start=False only the target, for the first move into the envelope from outside); speed
    and acceleration positive, finite and under the caps of `limits`.
    """
    n = len(limits.lower_rad)
    q = check_joints(q_target, n, "target")
    q0 = check_joints(q_now, n, "current position")
    check_box(q, limits.lower_rad, limits.upper_rad, "joint limits", joint_names)
    env = JointEnvelope.of(envelope)
    if env is not None:
        if env.lower_rad.shape != (n,) or env.upper_rad.shape != (n,):
            raise MotionRejected(f"the envelope must give {n} lower and {n} upper joint bounds")
        if check_start:
            check_path(q0, q, env, joint_names)
        else:
            check_box(q, env.lower_rad, env.upper_rad, "envelope", joint_names)
    for value, cap, what, unit in (
        (speed_rad_s, limits.max_speed_rad_s, "speed", "deg/s"),
        (accel_rad_s2, limits.max_accel_rad_s2, "acceleration", "deg/s^2"),
    ):
        if not (np.isfinite(value) and value > 0):
            raise MotionRejected(f"{what} must be a positive number, got {value!r}")
        if value > cap * (1 + 1e-12):
            raise MotionRejected(
                f"{what} {np.degrees(value):.3f} {unit} is over the cap of {np.degrees(cap):.3f} {unit}"
            )
