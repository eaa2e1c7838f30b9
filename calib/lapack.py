"""The LAPACK and BLAS routines the GP field's hyper-parameter fit and the arm trend's cross-validation
call, called so that they release the GIL.

scipy's f2py wrappers (scipy.linalg.lapack / .blas) hold the GIL while the routine runs (measured: a
thread beside a dpotrf, dtrtri, dlauum, dtrmm, dsyrk or dsytrd barely runs), so the build's threads
(the two GP fits, the trend's folds, the table and the cross-validations beside them) took turns instead
of running on two cores: the two GP fits took longer side by side than one after the other. The same
routines of the same library are reached through scipy.linalg.cython_lapack / cython_blas, SciPy's
public C interface, whose function pointers ctypes calls with the GIL released: the same numbers, bit
for bit (tests/test_lapack.py). Where that interface is not there (another Python), the f2py wrappers.

Arrays are float64 and Fortran-ordered where a routine writes them; each function says what it
overwrites. Only the forms the callers use are wrapped."""

from __future__ import annotations

import ctypes
from collections.abc import Callable
from typing import Any

import numpy as np
from scipy.linalg import blas as _fblas
from scipy.linalg import cython_blas, cython_lapack
from scipy.linalg import lapack as _flapack

from calib.se3 import Array

_P = ctypes.c_void_p  # every Fortran argument is a pointer


def _pointer(module: Any, name: str) -> int | None:
    """The C function pointer in module's Cython C-API capsule `name`, None if it has none."""
    try:
        cap = module.__pyx_capi__[name]
        get_name = ctypes.pythonapi.PyCapsule_GetName
        get_name.restype, get_name.argtypes = ctypes.c_char_p, [ctypes.py_object]
        get = ctypes.pythonapi.PyCapsule_GetPointer
        get.restype, get.argtypes = ctypes.c_void_p, [ctypes.py_object, ctypes.c_char_p]
        return int(get(cap, get_name(cap)))
    except (AttributeError, KeyError, TypeError, ValueError):
        return None


def _bind(module: Any, name: str, n_args: int, restype: Any = None) -> Callable[..., Any] | None:
    ptr = _pointer(module, name)
    return None if ptr is None else ctypes.CFUNCTYPE(restype, *([_P] * n_args))(ptr)


_C: dict[str, Callable[..., Any] | None] = {
    "dpotrf": _bind(cython_lapack, "dpotrf", 5),
    "dpotrs": _bind(cython_lapack, "dpotrs", 8),
    "dtrtri": _bind(cython_lapack, "dtrtri", 6),
    "dlauum": _bind(cython_lapack, "dlauum", 5),
    "dsytrd": _bind(cython_lapack, "dsytrd", 10),
    "dptsv": _bind(cython_lapack, "dptsv", 7),
    "dtrmm": _bind(cython_blas, "dtrmm", 11),
    "dsyrk": _bind(cython_blas, "dsyrk", 10),
    "dgemv": _bind(cython_blas, "dgemv", 11),
    "ddot": _bind(cython_blas, "ddot", 5, ctypes.c_double),
}
NOGIL = all(f is not None for f in _C.values())  # False: every routine through the f2py wrappers


def _i(v: int) -> ctypes.c_int:
    return ctypes.c_int(int(v))


def _r(*xs: Array | bytes | float | int | ctypes.c_int) -> list[Any]:
    """The Fortran arguments: the arrays' data pointers, the characters', and references to the scalars
    (a float a double, an int an int; a c_int itself, for LAPACK's info)."""
    out: list[Any] = []
    for x in xs:
        if isinstance(x, np.ndarray):
            out.append(x.ctypes.data)
        elif isinstance(x, bytes):
            out.append(ctypes.c_char_p(x))
        elif isinstance(x, float):
            out.append(ctypes.byref(ctypes.c_double(x)))
        elif isinstance(x, ctypes.c_int):
            out.append(ctypes.byref(x))
        else:
            out.append(ctypes.byref(_i(x)))
    return out


def _fortran(a: Array) -> Array:
    """a itself if it is a Fortran-ordered float64 array LAPACK may write, else a Fortran copy."""
    if a.dtype == np.float64 and a.flags.f_contiguous and a.flags.writeable:
        return a
    return np.array(a, dtype=np.float64, order="F")


def dpotrf_lower(a: Array) -> tuple[Array, int]:
    """Cholesky factor L of the lower triangle of a (n, n), in place if a is Fortran-ordered (the upper
    triangle left as it was); LAPACK's info."""
    f = _C["dpotrf"]
    if f is None:
        L, info = _flapack.dpotrf(a, lower=1, clean=0, overwrite_a=1)
        return L, int(info)
    a = _fortran(a)
    n, info = len(a), _i(0)
    f(*_r(b"L", n, a, max(n, 1), info))
    return a, info.value


def dpotrs_lower(L: Array, b: Array) -> tuple[Array, int]:
    """(L L^T)^-1 b for b (n,) or (n, m), a new Fortran array; LAPACK's info."""
    f = _C["dpotrs"]
    if f is None:
        x, info = _flapack.dpotrs(L, b, lower=1)
        return x, int(info)
    L = np.asfortranarray(L, dtype=np.float64)
    x = np.array(b, dtype=np.float64, order="F")
    n, m, info = len(L), 1 if x.ndim == 1 else x.shape[1], _i(0)
    f(*_r(b"L", n, m, L, max(n, 1), x, max(n, 1), info))
    return x, info.value


def dtrtri_lower(L: Array) -> tuple[Array, int]:
    """The inverse of the lower-triangular (non-unit) L, a new Fortran array (its upper triangle L's);
    LAPACK's info."""
    f = _C["dtrtri"]
    if f is None:
        inv, info = _flapack.dtrtri(L, lower=1)
        return inv, int(info)
    a = np.array(L, dtype=np.float64, order="F")
    n, info = len(a), _i(0)
    f(*_r(b"L", b"N", n, a, max(n, 1), info))
    return a, info.value


def dlauum_lower(a: Array) -> tuple[Array, int]:
    """L^T L of the lower triangle L of a, into that lower triangle, in place if a is Fortran-ordered;
    LAPACK's info."""
    f = _C["dlauum"]
    if f is None:
        c, info = _flapack.dlauum(a, lower=1, overwrite_c=1)
        return c, int(info)
    a = _fortran(a)
    n, info = len(a), _i(0)
    f(*_r(b"L", n, a, max(n, 1), info))
    return a, info.value


def dtrmm_lower(alpha: float, a: Array, b: Array, right: bool = False) -> Array:
    """alpha A B (right: alpha B A) for the lower-triangular (non-unit) A, into b if b is Fortran-ordered
    (else a copy)."""
    f = _C["dtrmm"]
    if f is None:
        return np.asarray(_fblas.dtrmm(alpha, a, b, side=int(right), lower=1, overwrite_b=1))
    a = np.asfortranarray(a, dtype=np.float64)
    b = _fortran(b)
    m, n = b.shape
    f(*_r(b"R" if right else b"L", b"L", b"N", b"N", m, n, float(alpha), a, max(len(a), 1), b, max(m, 1)))
    return b


def dsyrk_lower(alpha: float, a: Array, beta: float, c: Array) -> Array:
    """alpha A A^T + beta C into the lower triangle of c (n, n), in place if c is Fortran-ordered; a
    (n, k)."""
    f = _C["dsyrk"]
    if f is None:
        return np.asarray(_fblas.dsyrk(alpha, a, beta=beta, c=c, lower=1, overwrite_c=1))
    a = np.asfortranarray(a, dtype=np.float64)
    c = _fortran(c)
    n, k = a.shape
    f(*_r(b"L", b"N", n, k, float(alpha), a, max(n, 1), float(beta), c, max(n, 1)))
    return c


def dgemv(a: Array, x: Array, trans: bool = False) -> Array:
    """A x (trans: A^T x) for a (m, n) Fortran-ordered, a new vector."""
    f = _C["dgemv"]
    if f is None:
        return np.asarray(_fblas.dgemv(1.0, a, x, trans=int(trans)))
    a = np.asfortranarray(a, dtype=np.float64)
    x = np.ascontiguousarray(x, dtype=np.float64)
    m, n = a.shape
    y = np.zeros(n if trans else m)
    f(*_r(b"T" if trans else b"N", m, n, 1.0, a, max(m, 1), x, 1, 0.0, y, 1))
    return y


def ddot(x: Array, y: Array) -> float:
    """x . y of two contiguous vectors."""
    f = _C["ddot"]
    if f is None:
        return float(_fblas.ddot(x, y))
    x = np.ascontiguousarray(x, dtype=np.float64)
    y = np.ascontiguousarray(y, dtype=np.float64)
    return float(f(*_r(len(x), x, 1, y, 1)))


def dsytrd_lower(a: Array) -> tuple[Array, Array, Array, Array, int]:
    """Householder tridiagonalisation Q T Q^T of the lower triangle of a (n, n), in place if a is
    Fortran-ordered: (a with the reflectors below its subdiagonal, T's diagonal d (n,), subdiagonal e
    (n-1,), the reflectors' tau (n-1,), LAPACK's info)."""
    f = _C["dsytrd"]
    if f is None:
        lw = max(1, int(_flapack.dsytrd_lwork(len(a), lower=1)[0]))
        out, d, e, tau, info = _flapack.dsytrd(a, lower=1, lwork=lw, overwrite_a=1)
        return out, d, e, tau, int(info)
    a = _fortran(a)
    n = len(a)
    d, e, tau = np.empty(n), np.empty(max(n - 1, 1)), np.empty(max(n - 1, 1))
    work, info = np.empty(1), _i(0)
    f(*_r(b"L", n, a, max(n, 1), d, e, tau, work, -1, info))  # the workspace query
    work = np.empty(max(1, int(work[0])))
    f(*_r(b"L", n, a, max(n, 1), d, e, tau, work, len(work), info))
    return a, d, e[: n - 1], tau[: n - 1], info.value


def dptsv(d: Array, e: Array, b: Array) -> tuple[Array, int]:
    """The solution of the symmetric positive definite tridiagonal system (diagonal d (n,), subdiagonal
    e (n-1,)) for b (n,); d, e and b are not changed; LAPACK's info (> 0: not positive definite)."""
    f = _C["dptsv"]
    if f is None:
        _, _, x, info = _flapack.dptsv(d, e, b)
        return x, int(info)
    d = np.array(d, dtype=np.float64)
    e = np.array(e, dtype=np.float64)
    x = np.array(b, dtype=np.float64)
    n, info = len(d), _i(0)
    f(*_r(n, 1, d, e, x, max(n, 1), info))
    return x, info.value
