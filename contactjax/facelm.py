"""The face model's Levenberg–Marquardt for many windows at once, the windows in SIMD lanes.

:func:`contactjax.estimate.fit_face_window_lm5` fits one window by
:func:`contactjax.lm.levenberg_marquardt`, and ``vmap`` batches it over a trial's
windows. Each iteration then forms every window's Jacobian (M, 5) and its ``J^T J``
as a batched matrix product: on the CPU a loop of 5 x 21 by 21 x 5 products, ~45 % of
the fit's time (``benchmarks/README.md``, session 24).

This is the same iteration (Marquardt's scaling, Nielsen's damping update, the same
stopping tests and status codes) written for the windows laid out last: samples
``(3, M, B)``, parameters ``(5, B)``. Per iteration it computes each sample's
residual and Jacobian row once and the 21 distinct sums of the damped normal
equations, the gradient and the cost as one reduction over the samples, with no
Jacobian kept between iterations. The sums are taken in another order than the
matrix product's, so the iterates agree with the per-window LM's to rounding, not bit
for bit.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .geometry import tangent_basis
from .lm import CONVERGED, FTOL, GTOL, LAMBDA0, MAX_ITERATIONS, STALLED, XTOL, solve_small

#: the (row, column) pairs of the upper triangle of the 6 x 6 product of the columns
#: [J (5), r]: J^T J (15 entries), J^T r (5) and r^T r (1)
_PAIRS = [(i, j) for i in range(6) for j in range(i, 6)]
_ROW, _COL = np.array([p[0] for p in _PAIRS]), np.array([p[1] for p in _PAIRS])
#: lane counts that are a multiple of this run every lane in whole SIMD vectors; with other
#: counts the compiled loops' remainder lanes can round differently (~1e-10 relative after an
#: LM run), so callers pad to a multiple to make a lane's result independent of its block
LANE_MULTIPLE = 8


def _dot3(v, x):
    """``v . x`` for v (3, B) against x (3, M, B): x[0] v[0] + x[1] v[1] + x[2] v[2] (M, B)."""
    return x[0] * v[0] + x[1] * v[1] + x[2] * v[2]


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


def _sum_samples(q):
    """Sum over the samples of ``q`` (M, K, B) or, split, (block, K, C, B): (K, B)."""
    out = jnp.sum(q, axis=0)
    if out.ndim == 3:  # the blocks, added in order
        acc = out[:, 0]
        for c in range(1, out.shape[1]):
            acc = acc + out[:, c]
        out = acc
    return out


def face_normal_equations(theta, e1, e2, n0, P, A, mask):
    """Cost, ``J^T J`` and ``J^T r`` of the face model at ``theta`` (5, B) for every lane.

    ``n0``, ``e1``, ``e2`` (3, B): each lane's reference normal and its tangent basis;
    ``P``, ``A`` (3, M, B): positions (m) and tool axes; ``mask`` (M, B); or the samples
    split in blocks by :func:`split_samples`, ``P``, ``A`` (3, block, C, B), ``mask``
    (block, C, B). The residuals
    and Jacobian rows are those of :func:`contactjax.estimate.face_residuals_soa` and
    :func:`contactjax.estimate.face_jacobian_soa` (the same formulas).
    **Returns:** ``(cost (B,) m^2, JtJ (5, 5, B), Jtr (5, B))``.
    """
    v = n0 + theta[0] * e1 + theta[1] * e2
    nv = jnp.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    n = v / nv
    t1 = (e1 - jnp.sum(n * e1, axis=0) * n) / nv
    t2 = (e2 - jnp.sum(n * e2, axis=0) * n) / nv
    d, R, L = theta[2], theta[3], theta[4]
    u = _dot3(n, A)
    x = 1.0 - u * u
    pos = x > 1e-30  # safe_sqrt's threshold
    s = jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)
    c = L + R * jnp.where(pos, u / jnp.where(pos, s, 1.0), 0.0)
    b = [P[k] + L * A[k] for k in range(3)]
    r = (n[0] * b[0] + n[1] * b[1] + n[2] * b[2]) - d - R * s
    cols = jnp.stack([_dot3(t1, P) + c * _dot3(t1, A), _dot3(t2, P) + c * _dot3(t2, A),
                      -jnp.ones_like(u), -s, u, r], axis=1)  # (M, 6, B)
    cols = jnp.where(mask[:, None], cols, 0.0)
    sums = _sum_samples(cols[:, _ROW] * cols[:, _COL])  # (21, B)
    G = jnp.zeros((6, 6) + sums.shape[1:], sums.dtype).at[_ROW, _COL].set(sums).at[_COL, _ROW].set(sums)
    return 0.5 * G[5, 5], G[:5, :5], G[:5, 5]


def face_lm_prepare(n0: Float[Array, "3 B"], P: Float[Array, "3 M B"], A: Float[Array, "3 M B"],
                    mask: Bool[Array, "M B"]) -> dict:
    """The lanes' fixed data for :func:`face_lm_init` / :func:`face_lm_run`: the reference
    normals with their tangent bases, the samples and the mask (every array lanes last)."""
    e1, e2 = jax.vmap(tangent_basis, in_axes=1, out_axes=1)(n0)
    return dict(e1=e1, e2=e2, n0=n0, P=P, A=A, mask=mask)


def _equations(theta, data):
    return face_normal_equations(theta, data["e1"], data["e2"], data["n0"], data["P"], data["A"], data["mask"])


def face_lm_init(theta0: Float[Array, "5 B"], data: dict) -> dict:
    """The LM state of every lane at ``theta0`` (every entry lanes last)."""
    cost0, a0, g0 = _equations(theta0, data)
    B = theta0.shape[1]
    return dict(
        x=theta0, a=a0, g=g0, cost=cost0,
        lam=jnp.full(B, LAMBDA0, theta0.dtype), nu=jnp.full(B, 2.0, theta0.dtype),
        scale=jnp.stack([a0[i, i] for i in range(5)]), it=jnp.zeros(B, jnp.asarray(0).dtype),
        done=jnp.max(jnp.abs(g0), axis=0) <= GTOL, status=jnp.full(B, CONVERGED, jnp.asarray(CONVERGED).dtype),
    )


def face_lm_run(state: dict, data: dict, until: int) -> dict:
    """Iterate every lane that has not stopped until it stops or has run ``until`` iterations in
    all (the loop runs until the last lane does); stopped lanes keep their state, as under
    ``vmap``. A run can be split: ``run(run(s, d, k), d, n)`` is ``run(s, d, n)``."""
    eye = jnp.eye(5, dtype=state["x"].dtype)[:, :, None]
    eps = jnp.finfo(state["x"].dtype).eps

    def active(st):
        return (st["it"] < until) & (~st["done"])

    def body(st):
        x, a, g, cost, lam, nu, scale = (st[k] for k in ("x", "a", "g", "cost", "lam", "nu", "scale"))
        dscale = jnp.where(scale > 0, scale, 1.0)
        dx = solve_small(a + eye * (lam * dscale)[None], -g)
        x_new = x + dx
        cost_new, a_new, g_new = _equations(x_new, data)
        pred = -(jnp.sum(g * dx, axis=0) + 0.5 * jnp.sum(dx * jnp.sum(a * dx[None], axis=1), axis=0))
        actual = cost - cost_new
        finite = jnp.isfinite(cost_new) & jnp.all(jnp.isfinite(dx), axis=0)
        rho = jnp.where(pred > 0, actual / jnp.where(pred > 0, pred, 1.0), -1.0)
        accept = finite & (rho > 1e-4)
        lam_acc = lam * jnp.maximum(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
        norm = lambda y: jnp.sqrt(jnp.sum(y * y, axis=0))  # noqa: E731
        small_step = norm(dx) <= XTOL * (norm(x) + XTOL)
        small_dec = actual <= FTOL * cost
        small_grad = jnp.max(jnp.abs(g_new), axis=0) <= GTOL
        converged = accept & (small_step | small_dec | small_grad)
        lost_in_rounding = (~accept) & finite & (jnp.abs(pred) <= 64 * eps * cost)
        converged = converged | lost_in_rounding
        stalled = (~accept) & (~lost_in_rounding) & ((lam * nu > 1e16) | small_step)
        new = dict(
            x=jnp.where(accept, x_new, x), a=jnp.where(accept, a_new, a), g=jnp.where(accept, g_new, g),
            cost=jnp.where(accept, cost_new, cost), lam=jnp.where(accept, lam_acc, lam * nu),
            nu=jnp.where(accept, 2.0, nu * 2.0),
            scale=jnp.where(accept, jnp.maximum(scale, jnp.stack([a_new[i, i] for i in range(5)])), scale),
            it=st["it"] + 1, done=converged | stalled,
            status=jnp.where(converged, CONVERGED, jnp.where(stalled, STALLED, MAX_ITERATIONS)),
        )
        go = active(st)
        return jax.tree_util.tree_map(lambda n_, o: jnp.where(go, n_, o), new, st)

    return jax.lax.while_loop(lambda st: jnp.any(active(st)), body, state)


def face_lm_lanes(
    theta0: Float[Array, "5 B"],
    n0: Float[Array, "3 B"],
    P: Float[Array, "3 M B"],
    A: Float[Array, "3 M B"],
    mask: Bool[Array, "M B"],
    max_iter: int = 30,
) -> tuple[Float[Array, "5 B"], Int[Array, " B"], Int[Array, " B"]]:
    """Levenberg–Marquardt of the face model on every lane (window) from ``theta0``.

    The iteration of :func:`contactjax.lm.levenberg_marquardt` with its default
    tolerances and ``hessian="gauss-newton"``; each lane stops on its own tests, after at
    most ``max_iter`` iterations (the loop runs until the last lane stops). Shapes as
    :func:`face_normal_equations`. Lanes never mix; with ``B`` a multiple of
    :data:`LANE_MULTIPLE` a lane's result is the same, bit for bit, in any block.
    **Returns:** ``(x (5, B), iterations (B,), status (B,))``, status as the LM's before its
    final checks (:func:`contactjax.lm.lm_result` completes it).
    """
    data = face_lm_prepare(n0, P, A, mask)
    out = face_lm_run(face_lm_init(theta0, data), data, max_iter)
    return out["x"], out["it"], out["status"]
