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


def map_blocks(fn: Callable[..., Any], xs: tuple, block: int) -> Any:
    """``fn(*xs)`` computed ``block`` rows at a time: ``fn`` takes and returns whole blocks.

    For functions written for a batch of rows (the batched Viterbi, the face fit's SIMD
    lanes) whose working set should stay that of ``block`` rows. At most ``block`` rows:
    one plain call. Otherwise the rows are padded (repeating the last row) to a multiple
    of ``block``, ``jax.lax.map`` runs ``fn`` block by block, and the pad is cropped.

    **Returns:** ``fn``'s pytree with leading dimension N (the rows of ``xs``).
    """
    leaves = jax.tree_util.tree_leaves(xs)
    if not leaves:
        raise ValueError("map_blocks: xs holds no arrays")
    n = leaves[0].shape[0]
    if n <= block:
        return fn(*xs)
    n_blocks = -(-n // block)
    pad = n_blocks * block - n

    def padded(x):
        x = jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)], axis=0) if pad else x
        return x.reshape((n_blocks, block) + x.shape[1:])

    out = jax.lax.map(lambda b: fn(*b), jax.tree_util.tree_map(padded, xs))
    return jax.tree_util.tree_map(lambda y: y.reshape((n_blocks * block,) + y.shape[2:])[:n], out)


def map_rows(fn: Callable[..., Any], xs: tuple, chunk: int = ROW_CHUNK) -> Any:
    """``jax.vmap(fn)(*xs)``, computed ``chunk`` rows at a time when there are more.

    **Arguments:**
    - `fn`: function of one row of each array in ``xs`` (returns any pytree).
    - `xs`: tuple of arrays sharing their leading dimension N.
    - `chunk`: rows per vmapped chunk (static).

    **Returns:** the pytree ``vmap`` would return, leading dimension N. Rows past N
    (the last chunk is padded by repeating the last row) are computed and dropped.
    """
    if not jax.tree_util.tree_leaves(xs):
        raise ValueError("map_rows: xs holds no arrays")
    return map_blocks(jax.vmap(fn), xs, chunk)
