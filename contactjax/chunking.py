"""Bounded-memory batching: ``vmap`` over rows, in chunks when there are many.

A vmapped LM over every analysis window keeps each lane's intermediates
(residuals, forward-mode tangents, Jacobians) alive at once: 50,000 windows of
a 10^6-sample trial took ~1.8 GB in the face fit alone. :func:`map_rows` runs
the same per-row function with ``jax.lax.map(..., batch_size=chunk)``: one
vmapped chunk at a time, so peak memory is that of ``chunk`` rows, whatever the
trial length. Inputs with at most ``chunk`` rows take the plain ``vmap`` path,
so ordinary trials compile and compute exactly as before.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp

#: Rows (windows, hypotheses) per chunk: ~150 MB of face-fit intermediates.
ROW_CHUNK = 4096


def map_rows(fn: Callable[..., Any], xs: tuple, chunk: int = ROW_CHUNK) -> Any:
    """``jax.vmap(fn)(*xs)``, computed ``chunk`` rows at a time when there are more.

    **Arguments:**
    - `fn`: function of one row of each array in ``xs`` (returns any pytree).
    - `xs`: tuple of arrays sharing their leading dimension N.
    - `chunk`: rows per vmapped chunk (static).

    **Returns:** the pytree ``vmap`` would return, leading dimension N. Rows past N
    (the last chunk is padded by repeating the last row) are computed and dropped.
    """
    leaves = jax.tree_util.tree_leaves(xs)
    if not leaves:
        raise ValueError("map_rows: xs holds no arrays")
    n = leaves[0].shape[0]
    if n <= chunk:
        return jax.vmap(fn)(*xs)
    n_chunks = -(-n // chunk)
    pad = n_chunks * chunk - n

    def padded(x):
        return jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)], axis=0) if pad else x

    out = jax.lax.map(lambda row: fn(*row), jax.tree_util.tree_map(padded, xs), batch_size=chunk)
    return jax.tree_util.tree_map(lambda y: y[:n], out)
