"""numpy's and JAX's BLAS on one thread while the pipeline runs.

The pipeline's numpy work is many small products (a trial's samples by 3, a hundred plane
hypotheses by 3), and its JAX programs make thousands of tiny LAPACK calls a trial (the
window fits' SVD condition numbers and linear solves), which jaxlib runs through SciPy's
OpenBLAS. Both OpenBLAS builds keep a pool of one thread per core and wake it for such
calls; the pool then spins on the cores XLA's own threads and the other ``--processes``
use. With both on one thread 60 s / 25 Hz trials ran 1.2-1.4x faster on two cores
(benchmarks/README.md, session 19). The limit holds for the duration of an analysis and
is lifted after, so BLAS threading elsewhere in the user's program is left as it was. The
command line goes further: ``contactjax`` sets ``OPENBLAS_NUM_THREADS=1`` (unless set)
before jaxlib's library is loaded and starts its pool (:func:`contactjax.cli.main`).
"""

from __future__ import annotations

import functools
import sys
import threading
from contextlib import contextmanager
from typing import Any, Callable, Iterator, TypeVar

F = TypeVar("F", bound=Callable)

_lock = threading.Lock()
_controller: dict[str, Any] = {"modules": -1, "ctl": None}


def _blas_controller():
    """A :class:`threadpoolctl.ThreadpoolController` of the loaded libraries, made again
    only when modules were imported since (a BLAS library comes with an import: numpy,
    scipy, jaxlib's LAPACK through scipy). Finding the libraries reads the process's
    memory map: ~1.7 ms, once per trial before this cache."""
    from threadpoolctl import ThreadpoolController

    with _lock:
        n = len(sys.modules)
        if _controller["modules"] != n:
            _controller["ctl"], _controller["modules"] = ThreadpoolController(), n
        return _controller["ctl"]


@contextmanager
def single_threaded_blas() -> Iterator[None]:
    """Within the block, every BLAS library loaded so far runs on one thread
    (:meth:`threadpoolctl.ThreadpoolController.limit`); the previous thread counts are
    restored on exit. A library first loaded inside the block (jaxlib's LAPACK, at a
    process's first analysis) is limited from the next block on."""
    with _blas_controller().limit(limits=1, user_api="blas"):
        yield


def with_single_threaded_blas(fn: F) -> F:
    """Decorator: run ``fn`` within :func:`single_threaded_blas`."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with single_threaded_blas():
            return fn(*args, **kwargs)

    return wrapper  # type: ignore[return-value]
