"""One BLAS thread while the build runs its own threads.

The field's build parallelises coarse, independent work itself (the arm trend's cross-validation
folds, the two GP fits: two threads, what a 2-core machine has). A multi-threaded BLAS inside each of
those threads would put two BLAS threads per core, and OpenBLAS's threads spin while they wait: on a
loaded machine 8 eigendecompositions took 13.7 s instead of 0.59 s. So the build asks for one BLAS
thread while it runs (and gives back the previous count): through threadpoolctl when it is installed,
else OpenBLAS's own setter in the libraries numpy and scipy loaded (the wheels' scipy-openblas, found in
/proc/self/maps); elsewhere (another BLAS, no /proc) nothing changes.
"""

from __future__ import annotations

import contextlib
import ctypes
from collections.abc import Iterator
from functools import lru_cache

try:  # looked for once: a failed import is not cached by Python
    from threadpoolctl import threadpool_limits as _threadpool_limits  # type: ignore[import-not-found]
except ImportError:
    _threadpool_limits = None

_SETTERS = ("openblas_set_num_threads", "openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
            "scipy_openblas_set_num_threads64_")


def _openblas() -> tuple[tuple[object, object], ...]:
    """(set, get) of every loaded OpenBLAS (numpy's and scipy's wheels each bring one), looked up at each
    call: a library loaded later (scipy.linalg after numpy) is found too."""
    try:
        with open("/proc/self/maps") as f:
            paths = sorted({ln.split()[-1] for ln in f if "openblas" in ln.lower() and ".so" in ln})
    except OSError:
        return ()
    return tuple(fns for p in paths if (fns := _setter(p)) is not None)


@lru_cache(maxsize=8)
def _setter(path: str) -> tuple[object, object] | None:
    try:
        lib = ctypes.CDLL(path)
    except OSError:
        return None
    for s in _SETTERS:
        g = s.replace("_set_", "_get_")
        if hasattr(lib, s) and hasattr(lib, g):
            setter, getter = getattr(lib, s), getattr(lib, g)
            setter.restype, getter.restype = None, ctypes.c_int
            return setter, getter
    return None


@contextlib.contextmanager
def single_thread() -> Iterator[None]:
    """BLAS limited to one thread inside the block (the previous count restored after)."""
    if _threadpool_limits is not None:
        with _threadpool_limits(limits=1, user_api="blas"):
            yield
        return
    libs = _openblas()
    before = [int(g()) for _, g in libs]  # type: ignore[operator]
    try:
        for s, _ in libs:
            s(1)  # type: ignore[operator]
        yield
    finally:
        for (s, _), n in zip(libs, before, strict=True):
            s(n)  # type: ignore[operator]
