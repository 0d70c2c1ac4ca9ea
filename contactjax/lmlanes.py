"""Levenberg–Marquardt on many small problems at once, the problems in SIMD lanes.

``vmap(levenberg_marquardt)`` over a trial's windows forms every problem's Jacobian
(M, P) and its ``J^T J`` as a batched matrix product, on the CPU a loop of tiny
products (~45 % of the face window fits). Here the same iteration
(:func:`contactjax.lm.levenberg_marquardt` with its default tolerances, Gauss–Newton:
Marquardt's scaling, Nielsen's damping update, the same stopping tests and status codes)
runs on arrays with the problems laid out last (the step's outcome by the same
:func:`contactjax.lm.step_outcome`): parameters ``(P, B)``, samples
``(M, B)``. A model supplies its *normal equations*: from each sample's residual and
Jacobian row, the distinct sums of ``[J, r]``'s products (``J^T J``, ``J^T r``, the cost)
as one reduction over the samples (:func:`normal_equations`), with no Jacobian kept
between iterations. The sums are taken in another order than the matrix product's, so
the iterates agree with ``levenberg_marquardt``'s to rounding, not bit for bit.
Models: the face (:mod:`contactjax.facelm`), the wall circle
(:func:`contactjax.estimate.wall_circle_normal_equations`).
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .lm import CONVERGED, FTOL, GTOL, LAMBDA0, MAX_ITERATIONS, STALLED, XTOL, solve_small, step_outcome

#: lane counts that are a multiple of this run every lane in whole SIMD vectors; with other
#: counts the compiled loops' remainder lanes can round differently (~1e-10 relative after an
#: LM run), so callers pad to a multiple. Lanes never mix, but the compiler may still
#: vectorise some block sizes otherwise: a lane's result can differ between blocks of
#: different sizes in its last bits (seen: 1e-18 m on one of seven sizes tried)
LANE_MULTIPLE = 8

#: most samples a lane's sums take in one reduction: :func:`split_samples` lays longer sample
#: sets out in blocks of this many
SUM_BLOCK = 32


def split_samples(x, block: int = SUM_BLOCK):
    """Samples ``x`` (..., M, B) laid out as (..., block, M / block, B), sample ``c block + j``
    at ``[j, c]`` (``M`` a multiple of ``block``; otherwise ``x`` unchanged).

    XLA's CPU compiler rewrites a reduction over more than 32 elements into a windowed one,
    which materialises its input (the products of every sample: 21 x 128 x 120 for a growth
    round) instead of computing it inside the reduction. Over the blocks' rows, then the
    blocks added in order, each sum stays fused.
    """
    m = x.shape[-2]
    if m <= block or m % block:
        return x
    x = x.reshape(x.shape[:-2] + (m // block, block, x.shape[-1]))
    return jnp.swapaxes(x, -3, -2)


def pad_lanes(x, pad: int, axis: int = -1):
    """``x`` with its last lane (along ``axis``) repeated ``pad`` more times."""
    if not pad:
        return x
    return jnp.concatenate([x, jnp.repeat(jax.lax.slice_in_dim(x, -1, None, axis=axis), pad, axis)], axis)


def normal_equations(cols, mask):
    """Cost, ``J^T J`` and ``J^T r`` of every lane from its samples' columns ``[J, r]``.

    ``cols`` (M, P + 1, B) (or, split by :func:`split_samples`, (block, P + 1, C, B)): each
    sample's Jacobian row and residual; ``mask`` (M, B) (or (block, C, B)): masked samples
    count as zero rows. **Returns:** ``(cost (B,), JtJ (P, P, B), Jtr (P, B))``.
    """
    k = cols.shape[1]
    pairs = [(i, j) for i in range(k) for j in range(i, k)]
    row, col = np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])
    cols = jnp.where(mask[:, None], cols, 0.0)
    sums = jnp.sum(cols[:, row] * cols[:, col], axis=0)  # the distinct products, summed
    if sums.ndim == 3:  # split samples: the blocks, added in order
        acc = sums[:, 0]
        for c in range(1, sums.shape[1]):
            acc = acc + sums[:, c]
        sums = acc
    G = jnp.zeros((k, k) + sums.shape[1:], sums.dtype).at[row, col].set(sums).at[col, row].set(sums)
    return 0.5 * G[k - 1, k - 1], G[: k - 1, : k - 1], G[: k - 1, k - 1]


#: ``equations(theta (P, B), data) -> (cost (B,), JtJ (P, P, B), Jtr (P, B))``
Equations = Callable


def lm_init(theta0, data, equations: Equations) -> dict:
    """The LM state of every lane starting at ``theta0`` (P, B) (every entry lanes last).

    Nothing is evaluated here: :func:`lm_run`'s first pass evaluates every lane at
    ``theta0`` with the loop's own code (a zero step, taken, not counted as an iteration), so
    the normal equations appear in the compiled program once rather than also before the
    loop (as :func:`contactjax.lm.levenberg_marquardt`). ``data``, ``equations``: as
    :func:`lm_run`'s, unused here.
    """
    P, B = theta0.shape
    zero = jnp.zeros((B,), theta0.dtype)
    return dict(
        x=theta0, a=jnp.zeros((P, P, B), theta0.dtype), g=jnp.zeros((P, B), theta0.dtype), cost=zero,
        lam=jnp.full(B, LAMBDA0, theta0.dtype), nu=jnp.full(B, 2.0, theta0.dtype),
        scale=jnp.zeros((P, B), theta0.dtype), it=jnp.zeros(B, jnp.asarray(0).dtype),
        done=jnp.zeros(B, bool), status=jnp.full(B, CONVERGED, jnp.asarray(CONVERGED).dtype),
        first=jnp.ones(B, bool),
    )


def lm_run(state: dict, data, until: int, equations: Equations) -> dict:
    """Iterate every lane of ``state`` (:func:`lm_init`) that has not stopped until it stops or
    has run ``until`` iterations in all (the loop runs until the last lane does); stopped lanes
    keep their state, as under ``vmap``. A run can be split: running to ``k`` and then to ``n``
    is running to ``n``. ``data``: any pytree ``equations`` takes with the state."""
    P = state["x"].shape[0]
    eye = jnp.eye(P, dtype=state["x"].dtype)[:, :, None]
    eps = jnp.finfo(state["x"].dtype).eps

    def active(st):
        return st["first"] | ((st["it"] < until) & (~st["done"]))

    def body(st):
        x, a, g, cost, lam, nu, scale = (st[k] for k in ("x", "a", "g", "cost", "lam", "nu", "scale"))
        first = st["first"]  # the pass that evaluates theta0: a zero step, taken
        dscale = jnp.where(scale > 0, scale, 1.0)
        dx = jnp.where(first, 0.0, solve_small(a + eye * (lam * dscale)[None], -g))
        x_new = jnp.where(first, x, x + dx)
        cost_new, a_new, g_new = equations(x_new, data)
        pred = -(jnp.sum(g * dx, axis=0) + 0.5 * jnp.sum(dx * jnp.sum(a * dx[None], axis=1), axis=0))
        finite = jnp.isfinite(cost_new) & jnp.all(jnp.isfinite(dx), axis=0)
        norm = lambda y: jnp.sqrt(jnp.sum(y * y, axis=0))  # noqa: E731
        small_step = norm(dx) <= XTOL * (norm(x) + XTOL)
        grad_max = jnp.max(jnp.abs(g_new), axis=0)
        accept, lam_next, nu_next, converged, stalled = step_outcome(
            cost, cost_new, pred, finite, small_step, grad_max, lam, nu, FTOL, GTOL, eps, first
        )
        diag_new = jnp.stack([a_new[i, i] for i in range(P)])
        status = jnp.where(converged, CONVERGED, jnp.where(stalled, STALLED, MAX_ITERATIONS))
        new = dict(
            x=jnp.where(accept, x_new, x), a=jnp.where(accept, a_new, a), g=jnp.where(accept, g_new, g),
            cost=jnp.where(accept, cost_new, cost), lam=lam_next, nu=nu_next,
            scale=jnp.where(first, diag_new, jnp.where(accept, jnp.maximum(scale, diag_new), scale)),
            it=st["it"] + jnp.where(first, 0, 1), done=converged | stalled,
            status=jnp.where(first, CONVERGED, status), first=jnp.zeros_like(first),
        )
        go = active(st)
        return jax.tree_util.tree_map(lambda n_, o: jnp.where(go, n_, o), new, st)

    return jax.lax.while_loop(lambda st: jnp.any(active(st)), body, state)
