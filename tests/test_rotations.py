"""Karcher (Moakher) mean of rotations against constructed truth."""

from __future__ import annotations

import numpy as np
import pytest

from calib import se3
from calib.rotations import chordal_mean, karcher_mean, psi_angles


def _around(M0: np.ndarray, v: np.ndarray) -> np.ndarray:
    return M0 @ se3.exp_so3(v)


def test_mean_of_log_balanced_set_is_the_centre_and_differs_from_chordal():
    # log(M0^T R_j) = v_j sum to zero, so M0 is the geodesic mean by definition (Moakher Eq. 3.12);
    # the set is lopsided, so the chordal (projected arithmetic) mean is elsewhere.
    M0 = se3.exp_so3(np.array([0.3, -1.1, 0.7]))
    v = np.array([[1.2, 0.0, 0.0], [-0.6, 0.5, 0.1], [-0.6, -0.5, -0.1]])
    R = _around(M0, v)
    M = karcher_mean(R)
    assert se3.relative_angle(M, M0) < 1e-10
    assert se3.relative_angle(chordal_mean(R), M0) > 1e-2
    assert np.allclose(M @ M.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(M), 1.0)


def test_symmetric_spread_recovers_known_mean():
    rng = np.random.default_rng(3)
    M0 = se3.exp_so3(rng.normal(size=3))
    v = rng.normal(size=(20, 3)) * 0.3
    R = _around(M0, np.concatenate([v, -v]))
    assert se3.relative_angle(karcher_mean(R), M0) < 1e-10


def test_weights_pull_along_a_common_axis_and_zero_weight_ignores_padding():
    axis = np.array([0.0, 0.6, 0.8])
    R = se3.exp_so3(np.outer([0.2, 0.8], axis))
    M = karcher_mean(R, weights=[2.0, 1.0])  # geodesic mean on one axis: weighted mean angle
    assert se3.relative_angle(M, se3.exp_so3(axis * (2 * 0.2 + 0.8) / 3)) < 1e-12
    junk = se3.exp_so3(np.array([[2.0, 1.0, 0.0], [0.0, -2.5, 0.3]]))
    padded = karcher_mean(np.concatenate([R, junk]), weights=[2.0, 1.0, 0.0, 0.0])
    assert se3.relative_angle(padded, M) < 1e-12


def test_batched_equals_looped():
    rng = np.random.default_rng(4)
    R = se3.exp_so3(rng.normal(size=(2, 3, 7, 3)) * 0.8)
    w = rng.uniform(0.0, 1.0, size=(2, 3, 7))
    M = karcher_mean(R, w)
    assert M.shape == (2, 3, 3, 3)
    for i in range(2):
        for k in range(3):
            assert se3.relative_angle(M[i, k], karcher_mean(R[i, k], w[i, k])) < 1e-12


def test_psi_angles_are_angles_to_the_mean():
    M0 = se3.exp_so3(np.array([0.1, 0.2, 0.3]))
    v = np.array([[0.01, 0.0, 0.0], [0.0, -0.02, 0.0]])
    assert np.allclose(psi_angles(_around(M0, v), M0), [0.01, 0.02], atol=1e-14)


def test_bad_weights_and_shapes_are_rejected():
    with pytest.raises(ValueError, match="non-negative"):
        karcher_mean(np.stack([np.eye(3)] * 2), weights=[1.0, -1.0])
    with pytest.raises(ValueError, match=r"\(\.\.\., J, 3, 3\)"):
        karcher_mean(np.zeros((2, 4, 4)))
