"""One BLAS thread while the build runs its own threads.

The field's build parallelises coarse, independent work itself (the arm trend's cross-validation
folds, the two GP fits: two threads, what a 2-core machine has). A multi-threaded BLAS inside each of
those threads would put two BLAS threads per core, and OpenBLAS's threads spin while they wait: on a
loaded machine 8 eigendecompositions took 13.7 s instead of 0.59 s. So the build asks threadpoolctl for
one BLAS thread while it runs (the previous count is restored after).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

from threadpoolctl import threadpool_limits


@contextlib.contextmanager
def single_thread() -> Iterator[None]:
    """BLAS limited to one thread inside the block (the previous count restored after)."""
    with threadpool_limits(limits=1, user_api="blas"):
        yield
