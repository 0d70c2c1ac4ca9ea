"""contactjax.determinism: the pipeline's kernels give the same values on one CPU thread as
on several (``batch --processes 2`` pins each process to one core)."""

from __future__ import annotations


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from contactjax import determinism

import helpers as H


def _sum_sq(x):
    return jnp.sum(x * x, axis=0)


def test_kernels_compile_without_ynn_fusions():
    if determinism.YNN_OPTION not in determinism.compiler_options():
        pytest.skip("this jaxlib has no YNNPACK fusion option")
    x = jnp.asarray(np.random.default_rng(0).normal(size=(21, 1536)))
    ours = determinism.jit(_sum_sq).lower(x).compile().as_text()
    plain = jax.jit(_sum_sq).lower(x).compile().as_text()
    marker = '"__ynn_fusion"'  # the fusion kind in the compiled HLO's backend config
    assert marker not in ours
    if marker not in plain:
        pytest.skip("this jaxlib's plain jit makes no YNNPACK fusion of this sum either")
    np.testing.assert_allclose(np.asarray(determinism.jit(_sum_sq)(x)), np.sum(np.asarray(x) ** 2, axis=0),
                               rtol=1e-13)


def test_a_kernel_inside_another_trace_is_a_plain_nested_jit():
    """JAX takes compiler options only at the top level: inside the caller's jit, vmap or grad
    the kernel must still trace (the pooled fits call batchable kernels under vmap)."""
    f = determinism.jit(lambda x, k=2.0: k * jnp.sin(x), static_argnames=("k",))
    x = jnp.linspace(0.0, 1.0, 5)
    np.testing.assert_allclose(np.asarray(jax.jit(lambda y: f(y) + 1.0)(x)), 2.0 * np.sin(x) + 1.0, rtol=1e-15)
    np.testing.assert_allclose(np.asarray(jax.vmap(lambda y: f(y, k=3.0))(x)), 3.0 * np.sin(x), rtol=1e-15)
    np.testing.assert_allclose(np.asarray(jax.grad(lambda y: f(y).sum())(x)), 2.0 * np.cos(x), rtol=1e-15)
    assert f.__name__ == "<lambda>" and f.lower(x).compile() is not None


_CHILD = r"""
import hashlib, os, sys
import numpy as np
if sys.argv[1] == "one":
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # before JAX starts its threads
import jax, jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
from contactjax import determinism
from contactjax.lm import condition_number
JIT = determinism.jit if len(sys.argv) < 3 else jax.jit  # "plain" (argv[2]): these differ
rng = np.random.default_rng(0)
x = jnp.asarray(rng.normal(size=(21, 1536)))
j = jnp.asarray(rng.normal(size=(30_208, 8)) * np.logspace(-3, 2, 8))
out = [JIT(lambda a: jnp.sum(a * a, axis=0))(x), JIT(lambda a: jnp.sum(a, axis=0))(x),
       JIT(condition_number)(j)]
print(hashlib.sha1(b"".join(np.ascontiguousarray(np.asarray(o)).tobytes() for o in out)).hexdigest())
"""


@H.needs_two_cpus
def test_kernels_do_not_depend_on_the_thread_count():
    """Sums over a (21, 1536) array (the window fits' shape) and a 30,208-row Jacobian's
    condition number (a long trial's joint fit): bit for bit the same in a process on one core
    as in one on several. Under plain ``jax.jit`` (YNNPACK fusions) these differed."""
    one, all_cores = H.digests_on_one_and_on_all_cores(_CHILD)
    assert one == all_cores


def test_vector_width_from_the_environment_or_the_cpu(monkeypatch):
    monkeypatch.setenv(determinism.VECTOR_ENV, "256")
    assert determinism.vector_width() == 256
    monkeypatch.setenv(determinism.VECTOR_ENV, "0")
    assert determinism.vector_width() is None
    for bad in ("wide", "-512"):
        monkeypatch.setenv(determinism.VECTOR_ENV, bad)
        with pytest.raises(ValueError, match=determinism.VECTOR_ENV):
            determinism.vector_width()
    monkeypatch.delenv(determinism.VECTOR_ENV)
    try:  # the kernel's own CPU flags, an independent source for the default
        with open("/proc/cpuinfo") as f:
            flags = {w for line in f if line.startswith("flags") for w in line.split()}
    except OSError:
        pytest.skip("no /proc/cpuinfo to check the AVX-512 default against")
    assert determinism.vector_width() == (512 if "avx512f" in flags else None)


def test_a_kernel_caps_the_vector_width(monkeypatch):
    """``max_vector_width`` lowers the process's width for one kernel, never raises it, and the
    kernel compiles and computes the same sum with either width."""
    if determinism.VECTOR_OPTION not in determinism.compiler_options():
        pytest.skip("no vector width chosen on this machine (no AVX-512, or the option is unknown)")
    width = int(determinism.compiler_options()[determinism.VECTOR_OPTION])
    capped = determinism.jit(_sum_sq, max_vector_width=128)
    wide = determinism.jit(_sum_sq, max_vector_width=4096)
    assert capped.options()[determinism.VECTOR_OPTION] == str(min(width, 128))
    assert wide.options()[determinism.VECTOR_OPTION] == str(width)
    x = jnp.asarray(np.random.default_rng(1).normal(size=(21, 1536)))
    ref = np.sum(np.asarray(x) ** 2, axis=0)
    np.testing.assert_allclose(np.asarray(capped(x)), ref, rtol=1e-13)
    np.testing.assert_allclose(np.asarray(wide(x)), ref, rtol=1e-13)
