"""contactjax.chunking.map_rows: chunked vmap gives vmap's answer and bounds the batch."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import contactjax  # noqa: F401  (float64)
from contactjax.chunking import map_rows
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
