"""calib.lapack: the same numbers as scipy's f2py wrappers, bit for bit, with the GIL released."""

from __future__ import annotations

import sys
import threading

import numpy as np
import pytest
from scipy.linalg import blas, lapack

from calib import lapack as nogil


@pytest.fixture
def spd() -> np.ndarray:
    rng = np.random.default_rng(0)
    A = rng.normal(size=(60, 60))
    return np.asfortranarray(A @ A.T + 60 * np.eye(60))


def test_the_c_interface_is_there() -> None:
    assert nogil.NOGIL  # SciPy's cython_lapack / cython_blas: else every routine holds the GIL


@pytest.mark.parametrize("c_interface", [True, False], ids=["c-interface", "f2py-fallback"])
def test_each_routine_gives_the_f2py_wrappers_numbers(spd: np.ndarray, c_interface: bool,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    if not c_interface:  # another Python without SciPy's C interface: every routine through f2py
        monkeypatch.setattr(nogil, "_C", dict.fromkeys(nogil._C))
    rng = np.random.default_rng(1)
    L_ref, info_ref = lapack.dpotrf(spd.copy(order="F"), lower=1, clean=0)
    L, info = nogil.dpotrf_lower(spd.copy(order="F"))
    assert info == info_ref == 0 and np.array_equal(L, L_ref)
    b = rng.normal(size=(60, 3))
    assert np.array_equal(nogil.dpotrs_lower(L, b)[0], lapack.dpotrs(L_ref, b, lower=1)[0])
    inv, _ = nogil.dtrtri_lower(L)
    assert np.array_equal(inv, lapack.dtrtri(L_ref, lower=1)[0])
    assert np.array_equal(nogil.dlauum_lower(inv.copy(order="F"))[0],
                          lapack.dlauum(inv.copy(order="F"), lower=1)[0])
    B = np.asfortranarray(rng.normal(size=(60, 7)))
    assert np.array_equal(nogil.dtrmm_lower(-2.0, L, B.copy(order="F")), blas.dtrmm(-2.0, L_ref, B, lower=1))
    B = np.asfortranarray(rng.normal(size=(7, 60)))
    assert np.array_equal(nogil.dtrmm_lower(1.5, L, B.copy(order="F"), right=True),
                          blas.dtrmm(1.5, L_ref, B, side=1, lower=1))
    A = np.asfortranarray(rng.normal(size=(60, 3)))
    assert np.array_equal(nogil.dsyrk_lower(-0.5, A, 3.0, spd.copy(order="F")),
                          blas.dsyrk(-0.5, A, beta=3.0, c=spd.copy(order="F"), lower=1))
    D = np.asfortranarray(rng.normal(size=(500, 6)))
    x6, x500 = rng.normal(size=6), rng.normal(size=500)
    assert np.array_equal(nogil.dgemv(D, x6), blas.dgemv(1.0, D, x6))
    assert np.array_equal(nogil.dgemv(D, x500, trans=True), blas.dgemv(1.0, D, x500, trans=1))
    assert nogil.ddot(x500, x500[::-1].copy()) == blas.ddot(x500, x500[::-1].copy())
    lw = int(lapack.dsytrd_lwork(60, lower=1)[0])
    ref = lapack.dsytrd(spd.copy(order="F"), lower=1, lwork=lw)
    got = nogil.dsytrd_lower(spd.copy(order="F"))
    for a, r in zip(got, ref, strict=True):
        assert np.array_equal(a, r)
    d, e, rhs = 4.0 + rng.random(50), rng.normal(size=49), rng.normal(size=50)
    x, info = nogil.dptsv(d, e, rhs)
    assert info == 0 and np.array_equal(x, lapack.dptsv(d, e, rhs)[2])
    assert nogil.dptsv(-d, e, rhs)[1] > 0  # not positive definite: LAPACK's info, no solution claimed


def test_a_long_factorisation_lets_other_threads_run() -> None:
    """While one thread factorises large matrices, this one runs: with a switch interval longer than the
    work, a routine holding the GIL (scipy's f2py dpotrf) keeps this thread waiting until the other has
    done every factorisation; calib.lapack's releases it in its first."""
    rng = np.random.default_rng(2)
    A = rng.normal(size=(1500, 1500))
    K = np.asfortranarray(A @ A.T + 1500 * np.eye(1500))
    mats = [K.copy(order="F") for _ in range(6)]
    started, finished = threading.Event(), [0]

    def work() -> None:
        started.set()
        for m in mats:
            nogil.dpotrf_lower(m)
            finished[0] += 1

    old = sys.getswitchinterval()
    sys.setswitchinterval(30.0)
    try:
        t = threading.Thread(target=work)
        t.start()
        assert started.wait(60)
        seen = finished[0]  # this thread runs again only once the other lets go of the GIL
    finally:
        sys.setswitchinterval(old)
    t.join()
    assert finished[0] == len(mats) and seen < len(mats)
