"""contactjax.chunking.map_rows: chunked vmap gives vmap's answer and bounds the batch."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import contactjax  # noqa: F401  (float64)
from contactjax.chunking import map_blocks, map_rows
from contactjax.lm import levenberg_marquardt


def _fit(y, x):
    """A small nonlinear least-squares fit per row: y ~ a exp(b x)."""
    def fun(th, args):
        return th[0] * jnp.exp(th[1] * args[1]) - args[0]

    res = levenberg_marquardt(fun, jnp.array([1.0, 0.1]), (y, x), max_iter=30)
    return res.x, {"cost": res.cost}


@pytest.mark.parametrize("n,chunk", [(5, 8), (8, 8), (9, 8), (23, 4), (64, 16)])
def test_map_rows_equals_vmap(n, chunk):
    rng = np.random.default_rng(n)
    x = np.linspace(0, 1, 12)[None, :].repeat(n, 0)
    y = rng.uniform(0.5, 2.0, (n, 1)) * np.exp(rng.uniform(-1, 1, (n, 1)) * x) + 1e-3 * rng.standard_normal(x.shape)
    ref = jax.jit(jax.vmap(_fit))(y, x)
    got = jax.jit(lambda a, b: map_rows(_fit, (a, b), chunk=chunk))(y, x)
    np.testing.assert_allclose(np.asarray(got[0]), np.asarray(ref[0]), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(np.asarray(got[1]["cost"]), np.asarray(ref[1]["cost"]), rtol=1e-10, atol=1e-18)
    assert got[0].shape == (n, 2)


def test_map_rows_loops_over_chunks_only_above_the_chunk_size():
    """Above ``chunk`` rows the program is a loop over chunks; at or below it, the plain vmap."""
    x = jnp.arange(10.0)
    np.testing.assert_array_equal(np.asarray(map_rows(jnp.sin, (x,), chunk=4)), np.sin(np.arange(10.0)))
    assert "scan" in str(jax.make_jaxpr(lambda v: map_rows(jnp.sin, (v,), chunk=4))(x))
    assert "scan" not in str(jax.make_jaxpr(lambda v: map_rows(jnp.sin, (v,), chunk=10))(x))


def test_map_rows_needs_arrays():
    with pytest.raises(ValueError, match="no arrays"):
        map_rows(lambda: 0, ())


def _kernel_bytes(fn, W, M=25, **static):
    """XLA's ``(temp, output)`` bytes of ``fn`` compiled for W windows of M samples (compile only)."""
    from contactjax import estimate

    win = estimate.Windows(
        p=jax.ShapeDtypeStruct((W, M, 3), jnp.float64),
        rot=jax.ShapeDtypeStruct((W, M, 3, 3), jnp.float64),
        mask=jax.ShapeDtypeStruct((W, M), jnp.bool_),
    )
    args = (win,)
    if fn is estimate.fit_hole_windows.raw:
        s = jax.ShapeDtypeStruct((), jnp.float64)
        args = (win, estimate.PegPlane(n=jax.ShapeDtypeStruct((3,), jnp.float64), d=s, R=s, L=s))
    ma = jax.jit(fn, static_argnames=tuple(static)).lower(*args, **static).compile().memory_analysis()
    return ma.temp_size_in_bytes, ma.output_size_in_bytes


@pytest.mark.parametrize("name", ["fit_face_windows", "fit_hole_windows"])
def test_window_fit_memory_is_bounded_in_the_window_count(name):
    """Peak working memory of the window fits stays that of one block of windows (the lanes'
    WINDOW_LANES, the per-window fits' ROW_CHUNK): 5x the windows (a long trial) adds only the
    inputs and outputs, not every lane's LM intermediates."""
    from contactjax import estimate
    from contactjax.chunking import ROW_CHUNK

    fn = getattr(estimate, name).raw
    (t_small, o_small), (t_large, o_large) = _kernel_bytes(fn, ROW_CHUNK), _kernel_bytes(fn, 5 * ROW_CHUNK)
    assert t_large < 1.25 * t_small + 2**16, (name, t_small / 2**20, t_large / 2**20)
    assert o_large <= 5 * o_small + 2**10  # the outputs: a fixed size per window


@pytest.mark.parametrize("n,block", [(3, 4), (4, 4), (5, 4), (17, 5)])
def test_map_blocks_equals_one_call(n, block):
    """A function of a whole block of rows (each row independent) gives one call's answer,
    padded and cropped, and loops over blocks only above the block size."""
    x = np.arange(n * 3, dtype=float).reshape(n, 3) ** 1.5
    ref = np.cumsum(x, axis=1) - x.mean(axis=1, keepdims=True)
    got = map_blocks(lambda a: jnp.cumsum(a, axis=1) - a.mean(axis=1, keepdims=True), (jnp.asarray(x),), block)
    np.testing.assert_allclose(np.asarray(got), ref, rtol=1e-14)
    assert ("scan" in str(jax.make_jaxpr(lambda v: map_blocks(jnp.sin, (v,), block))(x))) == (n > block)
