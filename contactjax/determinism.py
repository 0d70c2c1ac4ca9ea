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
from typing import Any, Callable

import jax

#: the XLA option that lists the YNNPACK fusion types to use (empty: none)
YNN_OPTION = "xla_cpu_experimental_ynn_fusion_type"


@functools.cache
def compiler_options() -> dict[str, str]:
    """``{YNN_OPTION: ""}`` if this jaxlib accepts it (checked once, by compiling a
    one-operation program), else ``{}`` (older jaxlibs have no YNNPACK fusions)."""
    opts = {YNN_OPTION: ""}
    try:
        jax.jit(lambda x: x + 1, compiler_options=opts).lower(1.0).compile()
    except Exception:  # noqa: BLE001 - "No such compile option" (or any compile failure): go without
        return {}
    return opts


class _Jit:
    """``jax.jit(fn, **kwargs)`` with :func:`compiler_options`, made at the first use (so
    that importing contactjax does not start JAX's backend). Called inside another traced
    function (a ``jit``, ``vmap`` or ``grad`` of the caller's), it is a plain nested
    ``jax.jit``: JAX takes compiler options only at the top level, where the caller's own
    ``jit`` decides them."""

    def __init__(self, fn: Callable, kwargs: dict[str, Any]):
        self._fn, self._kwargs, self._jitted = fn, kwargs, None
        self._nested = jax.jit(fn, **kwargs)
        functools.update_wrapper(self, fn)

    def _get(self):
        if self._jitted is None:
            self._jitted = jax.jit(self._fn, compiler_options=compiler_options() or None, **self._kwargs)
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


def jit(fn: Callable | None = None, **kwargs: Any) -> Any:
    """``jax.jit`` (same keyword arguments) compiled with :func:`compiler_options`; also a
    decorator, with or without arguments."""
    if fn is None:
        return lambda f: _Jit(f, kwargs)
    return _Jit(fn, kwargs)
