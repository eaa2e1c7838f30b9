"""Tracker drift measured by reference visits, and its removal (pure, vectorized; mm and seconds).

A reference visit measures the same pose again (its three SMRs, or a 6DoF probe's origin); its points'
mean displacement from the first reference visit is the drift of the tracker frame then, a translation.
Between two reference visits the drift is taken as linear in time (np.interp, per axis); before the first
and after the last it is held at the nearest one (no extrapolation). Rotation drift is not modelled: over a
plate or probe a few centimetres across it is below what the reference points resolve.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from calib.se3 import Array


def drift_at(t_s: ArrayLike, ref_t_s: ArrayLike, ref_offset_mm: ArrayLike) -> Array:
    """The drift (..., 3) mm at times t_s (...), piecewise linear between the reference visits at ref_t_s
    (R,) ascending with their offsets (R, 3) mm, constant outside them."""
    t = np.asarray(t_s, dtype=float)
    rt = np.asarray(ref_t_s, dtype=float)
    off = np.asarray(ref_offset_mm, dtype=float)
    if rt.ndim != 1 or off.shape != (len(rt), 3) or len(rt) < 1:
        raise ValueError(f"need R reference times and (R, 3) offsets, got {rt.shape} and {off.shape}")
    if np.any(np.diff(rt) < 0):
        raise ValueError("reference visit times must be ascending")
    flat = t.reshape(-1)
    out = np.stack([np.interp(flat, rt, off[:, i]) for i in range(3)], axis=-1)
    return out.reshape(*t.shape, 3)


def remove(points_mm: ArrayLike, t_s: ArrayLike, ref_t_s: ArrayLike, ref_offset_mm: ArrayLike) -> Array:
    """Points (..., 3) mm measured at times t_s (...) with the drift at their time taken off."""
    P = np.asarray(points_mm, dtype=float)
    t = np.asarray(t_s, dtype=float)
    if P.shape[:-1] != t.shape or P.shape[-1] != 3:
        raise ValueError(f"points (..., 3) and times (...) must match, got {P.shape} and {t.shape}")
    return P - drift_at(t, ref_t_s, ref_offset_mm)
