"""Compiled kernels whose values do not depend on how many CPU threads run them.

``contactjax batch --processes 2`` pins each process to one core, so its result files must
be those of one process on two cores, bit for bit (``tests/test_batch.py``). On the CPU,
XLA hands some fused reductions to YNNPACK (``ynn_fusion`` in the compiled HLO), which
splits them across its threads and rounds differently with one thread than with two: a
``(21, 1536)`` sum of squares differed in ~700 of 1,536 values, and a 600 s trial's joint
fit (the column norms of a 30,208-row Jacobian in its condition number, the cost inside
its LM loop) came out different in the last bits of its uncertainties
(``benchmarks/README.md``, session 22). :func:`jit` compiles without those fusions, where
this jaxlib has the option (``xla_cpu_experimental_ynn_fusion_type``); XLA's own loops then
compute every element the same way on any number of threads. Long matrix products have a
second such source (Eigen's threaded contraction), handled in :func:`contactjax.lm.gram`.

Compiled this way the kernels round differently from plain ``jax.jit``; the face fit's start
(:func:`contactjax.estimate.face_linear_init`) is rank-aware, so windows whose normal
equations are singular to rounding have no start either way (in session 22 this option
turned LAPACK's non-finite answer there into finite noise, and a free-motion trial grew a
plane from it).
"""

from __future__ import annotations

import functools
import os
from typing import Any, Callable

import jax

#: the XLA option that lists the YNNPACK fusion types to use (empty: none)
YNN_OPTION = "xla_cpu_experimental_ynn_fusion_type"
#: the XLA option for the SIMD width (bits) its CPU loops are vectorised for (XLA's default: 256)
VECTOR_OPTION = "xla_cpu_prefer_vector_width"
#: environment variable that sets :data:`VECTOR_OPTION` (``0``: XLA's default)
VECTOR_ENV = "CONTACTJAX_VECTOR_WIDTH"


def vector_width() -> int | None:
    """The SIMD width (bits) kernels are compiled for: :data:`VECTOR_ENV` if set (``0``:
    XLA's default, ``None``), else 512 on a CPU with AVX-512 (as numpy's dispatcher sees it),
    else ``None``. On the 2-core AVX-512 machine of ``benchmarks/README.md`` (session 25) a
    trial's analysis ran 1.13x faster at 512 than at XLA's 256 (one core, interleaved A/B)."""
    env = os.environ.get(VECTOR_ENV, "").strip()
    if env:
        if not env.isdigit():
            raise ValueError(f"{VECTOR_ENV}={env!r}: expected a width in bits (e.g. 256, 512) or 0")
        return int(env) or None
    try:
        from numpy._core._multiarray_umath import __cpu_features__ as features
    except ImportError:  # numpy < 2 or another layout: no guess
        return None
    return 512 if features.get("AVX512F") else None


def _accepted(opts: dict[str, str]) -> bool:
    """Whether this jaxlib compiles a one-operation program with ``opts``."""
    try:
        jax.jit(lambda x: x + 1, compiler_options=opts).lower(1.0).compile()
    except Exception:  # noqa: BLE001 - "No such compile option" (or any compile failure): go without
        return False
    return True


@functools.cache
def compiler_options() -> dict[str, str]:
    """The kernels' compiler options, each kept if this jaxlib accepts it (checked once, by
    compiling a one-operation program): ``YNN_OPTION: ""`` (no YNNPACK fusions; older jaxlibs
    have none) and, where :func:`vector_width` gives one, ``VECTOR_OPTION``. Neither makes a
    kernel's values depend on the thread count; the vector width changes their rounding."""
    opts = {}
    for key, value in ((YNN_OPTION, ""), (VECTOR_OPTION, vector_width())):
        if value is not None and _accepted({key: str(value)}):
            opts[key] = str(value)
    return opts


class _Jit:
    """``jax.jit(fn, **kwargs)`` with :func:`compiler_options`, made at the first use (so
    that importing contactjax does not start JAX's backend). Called inside another traced
    function (a ``jit``, ``vmap`` or ``grad`` of the caller's), it is a plain nested
    ``jax.jit``: JAX takes compiler options only at the top level, where the caller's own
    ``jit`` decides them."""

    def __init__(self, fn: Callable, kwargs: dict[str, Any], max_vector_width: int | None = None):
        self._fn, self._kwargs, self._jitted = fn, kwargs, None
        self._max_width = max_vector_width
        self._nested = jax.jit(fn, **kwargs)
        functools.update_wrapper(self, fn)

    @property
    def max_vector_width(self) -> int | None:
        """The cap (bits) on this kernel's SIMD width, or ``None``."""
        return self._max_width

    def options(self) -> dict[str, str]:
        """This kernel's compiler options: :func:`compiler_options`, its vector width capped
        at ``max_vector_width``."""
        opts = dict(compiler_options())
        if self._max_width is not None and VECTOR_OPTION in opts:
            opts[VECTOR_OPTION] = str(min(int(opts[VECTOR_OPTION]), self._max_width))
        return opts

    def _get(self):
        if self._jitted is None:
            self._jitted = jax.jit(self._fn, compiler_options=self.options() or None, **self._kwargs)
        return self._jitted

    def __call__(self, *args, **kwargs):
        if any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves((args, kwargs))):
            return self._nested(*args, **kwargs)
        return self._get()(*args, **kwargs)

    def lower(self, *args, **kwargs):
        return self._get().lower(*args, **kwargs)

    def __getattr__(self, name):
        if name.startswith("__"):
            raise AttributeError(name)
        return getattr(self._get(), name)


def jit(fn: Callable | None = None, *, max_vector_width: int | None = None, **kwargs: Any) -> Any:
    """``jax.jit`` (same keyword arguments) compiled with :func:`compiler_options`; also a
    decorator, with or without arguments. ``max_vector_width`` (bits) caps the SIMD width of
    :func:`vector_width` for this kernel (one that measured slower with wider vectors)."""
    if fn is None:
        return lambda f: _Jit(f, kwargs, max_vector_width)
    return _Jit(fn, kwargs, max_vector_width)
