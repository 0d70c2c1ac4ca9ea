"""Whole-trial plane hypotheses grown from single-window face fits (pass 1).

A window whose face-model fit (free plane, peg radius R and length L) is good
may be a true face contact or free motion that happens to lie in a plane. Each
such window fit is grown over the whole trial by region growing: take every
sample within ``k_in`` noise scales of the hypothesis' plane as an inlier, refit
the plane, R and L to the inliers, repeat. A true face fit spreads over the
whole face segment; a lucky fit to free motion stays confined to its window.

The refit of one round works on at most ``n_fit`` inliers, spread evenly over the
inliers' time order: a round only has to move the hypothesis towards the plane
of its current inliers, and a few hundred well-spread samples fix the plane, R
and L as well as all of them do, at a cost that no longer grows with the trial's
length. Inliers are still classified on every sample, and the returned face
gaps are those of every sample.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from . import facefit, facelm, lmlanes
from .estimate import face_jacobian, face_residuals, face_residuals_soa
from .geometry import angles_from_normal, dot3, normal_from_angles, safe_sqrt
from .lm import levenberg_marquardt
from .lockstep import batchable

#: most inliers a growth round refits to (``None``: all of them)
N_FIT = 256
#: growth refits: ``"newton"`` (projected exact-Newton steps over the normal, as
#: :mod:`contactjax.facefit`) or ``"lm"`` (Levenberg–Marquardt on all five parameters)
GROW_METHODS = ("newton", "lm")
#: exact-Newton iterations of one ``"newton"`` growth round
NEWTON_ITERS = 8
#: ``"lm"`` growth: LM iterations every hypothesis runs together; the unfinished ones
#: then finish in groups of ``LM_GROUP`` (a batched loop runs at its slowest lane's pace)
LM_FIRST = 15
LM_GROUP = 16
#: the spread subset of ``n_fit`` inliers is split in two tiers (hypotheses with at most
#: ``n_fit // 2`` inliers refit on that many slots) when ``n_fit // 2`` is at least this
SPLIT_MIN = 32


def spread_subset(mask: Bool[Array, " N"], k: int):
    """Indices of at most ``k`` true entries of ``mask``, evenly spread over their order.

    With ``m = sum(mask)`` true entries, entry ``j`` is the ``floor(j max(m, k) / k)``-th
    true one (so every one of them when ``m <= k``).
    **Returns:** ``(indices (k,) int, used (k,) bool)``; unused slots point at index 0.
    """
    csum = jnp.cumsum(mask.astype(jnp.int32))
    m = csum[-1]
    j = jnp.arange(k)
    rank = (j * jnp.maximum(m, k)) // k
    used = rank < m
    idx = jnp.searchsorted(csum, rank + 1, side="left")
    return jnp.where(used, idx, 0), used


def _grow_one(theta, n0, p, rot, valid, sigma, rounds: int, max_iter: int, k_in: float, n_fit):
    """Region growing from one window's face fit: inliers -> LM on (a subset of) them -> ..."""
    ones = jnp.ones(p.shape[0], bool)

    def body(_, th):
        g = face_residuals(th, (n0, p, rot, ones))
        n = normal_from_angles(th[:2], n0)
        into = -dot3(rot[:, :, 2], n) > 0.5  # the rim rests on a face the peg points into
        inl = (jnp.abs(g) < k_in * sigma) & valid & into
        if n_fit is None or n_fit >= p.shape[0]:
            args = (n0, p, rot, inl)
        else:
            idx, used = spread_subset(inl, n_fit)
            args = (n0, p[idx], rot[idx], used)
        res = levenberg_marquardt(face_residuals, th, args, max_iter=max_iter, jac=face_jacobian)
        return jnp.where(jnp.all(jnp.isfinite(res.x)), res.x, th)

    theta = jax.lax.fori_loop(0, rounds, body, theta)
    g = face_residuals(theta, (n0, p, rot, ones))
    return theta, g


def _lm_lanes(x0, n0, P, A, mask, max_iter: int, first: int, group: int, active=None):
    """The face-model LM of every lane (hypothesis) from ``x0`` (H, 5) about ``n0`` (H, 3) on
    its samples ``P``, ``A`` (3, k, H) and ``mask`` (k, H) (lanes last: SIMD lanes of
    :mod:`contactjax.facelm`), as ``vmap(levenberg_marquardt)`` would fit each.

    A batched loop runs at its slowest lane's pace, and in a growth round a few hypotheses
    (free motion that happens to lie near a plane) run the whole budget where most converge
    in 10-20 iterations. So all lanes run ``first`` iterations together; the unfinished ones
    are then gathered ``group`` at a time and run to ``max_iter``. Each lane runs the same
    LM iterations as alone. The lanes are padded to whole SIMD vectors
    (:data:`contactjax.lmlanes.LANE_MULTIPLE`, as ``group`` should be one).
    ``active`` (H,) bool, default all: only these lanes are finished in groups; the
    others stop after the first ``first`` iterations (``first = 0``: they keep ``x0``).
    **Returns:** (H, 5) solutions.
    """
    H = x0.shape[0]
    pad = -H % lmlanes.LANE_MULTIPLE
    if active is None:
        active = jnp.ones(H, bool)
    if pad:  # copies of the last lane, never finished in groups
        x0, n0 = lmlanes.pad_lanes(x0, pad, 0), lmlanes.pad_lanes(n0, pad, 0)
        active = jnp.concatenate([active, jnp.zeros(pad, bool)])
        P, A, mask = (lmlanes.pad_lanes(v, pad) for v in (P, A, mask))
    data = facelm.face_lm_prepare(n0.T, P, A, mask)
    state = facelm.face_lm_init(x0.T, data)
    if min(first, max_iter) > 0:
        state = facelm.face_lm_run(state, data, min(first, max_iter))
    Hp = H + pad
    pending = (~state["done"]) & (state["it"] < max_iter) & active
    n_pending = jnp.sum(pending)
    n_groups = -(-Hp // group)
    order = jnp.argsort(~pending, stable=True)  # the unfinished lanes first
    order = jnp.concatenate([order, jnp.full(n_groups * group - Hp, order[-1])])

    def one_group(c):
        gi, state = c
        lanes = jax.lax.dynamic_slice_in_dim(order, gi * group, group)
        take = lambda v: v[..., lanes]  # noqa: E731
        sub = facelm.face_lm_run(jax.tree_util.tree_map(take, state), jax.tree_util.tree_map(take, data), max_iter)
        return gi + 1, jax.tree_util.tree_map(lambda v, w: v.at[..., lanes].set(w), state, sub)

    _, state = jax.lax.while_loop(lambda c: c[0] * group < n_pending, one_group, (0, state))
    return state["x"][:, :H].T


def _grow_lm_lanes(theta, n0, p, rot, valid, sigma, rounds: int, max_iter: int, k_in: float, n_fit: int,
                   first: int | None = None, group: int | None = None):
    """`_grow_one` for every hypothesis at once, its LM refits by `_lm_lanes`."""
    first = LM_FIRST if first is None else first
    group = LM_GROUP if group is None else group
    ones = jnp.ones(p.shape[0], bool)
    a = rot[:, :, 2]
    # the samples component-major (3, N): the values of face_residuals, loaded faster
    pT, aT = p.T, a.T
    H = theta.shape[0]

    def gaps(th, n):  # face_residuals at every sample, from the component-major samples
        return face_residuals_soa(th, (n, pT, aT, ones))

    def lanes(idx, used):  # (H, k) sample indices -> P, A (3, k, H), mask (k, H): lanes last, split in blocks
        ix, m = lmlanes.split_samples(idx.T), lmlanes.split_samples(used.T)
        return pT[:, ix], aT[:, ix], m

    def body(_, th):
        g = jax.vmap(gaps)(th, n0)  # (H, N)
        n = jax.vmap(normal_from_angles)(th[:, :2], n0)
        into = -jax.vmap(lambda m: aT[0] * m[0] + aT[1] * m[1] + aT[2] * m[2])(n) > 0.5  # dot3(a, m)
        inl = (jnp.abs(g) < k_in * sigma) & valid[None, :] & into
        if n_fit >= p.shape[0]:
            every = (jnp.broadcast_to(pT[:, :, None], pT.shape + (H,)), jnp.broadcast_to(aT[:, :, None], aT.shape + (H,)))
            x = _lm_lanes(th, n0, *every, inl.T, max_iter, first, group)
        else:
            idx, used = jax.vmap(lambda m: spread_subset(m, n_fit))(inl)
            k = n_fit // 2
            if k < SPLIT_MIN:
                x = _lm_lanes(th, n0, *lanes(idx, used), max_iter, first, group)
            else:
                # most hypotheses have at most k inliers, and for them the first k slots of
                # the subset are the whole of it (spread_subset takes every inlier in order):
                # they run on k slots; the few with more run on all n_fit, in groups
                big = jnp.sum(inl, axis=1) > k
                x = _lm_lanes(th, n0, *lanes(idx[:, :k], used[:, :k]), max_iter, first, group, active=~big)
                x_big = _lm_lanes(th, n0, *lanes(idx, used), max_iter, 0, group, active=big)
                x = jnp.where(big[:, None], x_big, x)
        return jnp.where(jnp.all(jnp.isfinite(x), axis=1, keepdims=True), x, th)

    theta = jax.lax.fori_loop(0, rounds, body, theta)
    return theta, jax.vmap(gaps)(theta, n0)


def _face_gaps_lanes(n, d, R, L, p, a):
    """Face gaps (N, H) of H planes/pegs (n (H, 3), d, R, L (H,)) at every sample."""
    u = a @ n.T
    return p @ n.T + L * u - d - R * safe_sqrt(1.0 - u * u), u


def _grow_newton(theta, n0, p, rot, valid, sigma, rounds: int, iters: int, k_in: float, n_fit: int):
    """All hypotheses at once (lanes): inliers on every sample, then :func:`facefit._newton`
    on the normal with (d, R, L) solved exactly, on at most ``n_fit`` spread inliers."""
    a = rot[:, :, 2]
    n = jax.vmap(normal_from_angles)(theta[:, :2], n0)
    lin = (theta[:, 2], theta[:, 3], theta[:, 4])
    k = min(n_fit, p.shape[0])

    def body(_, c):
        n, (d, R, L) = c
        g, u = _face_gaps_lanes(n, d, R, L, p, a)
        inl = (jnp.abs(g) < k_in * sigma) & valid[:, None] & (-u > 0.5)
        idx, used = jax.vmap(lambda m: spread_subset(m, k), in_axes=1)(inl)  # (H, k)
        # the spread inliers as facefit's lanes (one hypothesis a lane), centred and masked
        D, pbar, _ = facefit._window_data(p[idx], rot[idx], used)
        out = facefit._newton(D, n.T, iters, facefit.RADIUS0)
        n_new = out["n"].T
        d_new = out["d"] + jnp.sum(out["n"] * pbar, axis=0)
        ok = (
            jnp.all(jnp.isfinite(n_new), axis=1) & jnp.isfinite(d_new) & jnp.isfinite(out["R"])
            & jnp.isfinite(out["L"]) & (jnp.sum(used, axis=1) >= 5)
        )
        n_new = jnp.where(ok[:, None], n_new, n)
        lin_new = tuple(jnp.where(ok, x, x0) for x, x0 in zip((d_new, out["R"], out["L"]), (d, R, L)))
        return n_new, lin_new

    n, (d, R, L) = jax.lax.fori_loop(0, rounds, body, (n, lin))
    g, _ = _face_gaps_lanes(n, d, R, L, p, a)
    beta = jax.vmap(angles_from_normal)(n, n0)
    return jnp.concatenate([beta, jnp.stack([d, R, L], axis=1)], axis=1), g.T


@batchable(static_argnames=("rounds", "max_iter", "n_fit", "method"))
def grow_face_hypotheses(
    theta: Float[Array, "H 5"],
    n0: Float[Array, "H 3"],
    p: Float[Array, "N 3"],
    rot: Float[Array, "N 3 3"],
    valid: Bool[Array, " N"],
    sigma: float,
    rounds: int = 6,
    max_iter: int = 30,
    k_in: float = 3.0,
    n_fit: int | None = N_FIT,
    method: str = "lm",
):
    """Grow each face hypothesis (a window fit) over the whole trial.

    ``theta = [beta1, beta2, d, R, L]`` about the reference normals ``n0`` (as
    :func:`contactjax.estimate.face_residuals`). Each of ``rounds`` rounds takes
    every valid sample within ``k_in * sigma`` (m) of the plane, on a face the peg
    points into, as an inlier and refits the plane, R and L by LM (``max_iter``)
    to at most ``n_fit`` of them (``None``: all).

    ``method="lm"`` refits every hypothesis for ``LM_FIRST`` iterations together and
    finishes the unfinished ones ``LM_GROUP`` at a time (`_lm_lanes`): the solutions
    of one batched LM loop, which would run at its slowest hypothesis' pace. A round's
    hypotheses with at most ``n_fit // 2`` inliers (most of them: free motion near a
    plane) refit on ``n_fit // 2`` slots, which hold all their inliers; the others on
    ``n_fit``, in groups of ``LM_GROUP`` (the same fits up to rounding).

    ``method="newton"`` refits by exact-Newton steps on the normal's two angles with
    (d, R, L) solved exactly (:mod:`contactjax.facefit`, ``NEWTON_ITERS`` per round, all
    hypotheses in SIMD lanes); ``max_iter`` then does not apply and ``n_fit=None`` is
    not allowed.

    **Returns:** ``(theta (H, 5), face gaps (H, N) m)`` of the grown hypotheses.
    """
    if method not in GROW_METHODS:
        raise ValueError(f"method must be one of {GROW_METHODS}, got {method!r}")
    if method == "newton":
        if n_fit is None:
            raise ValueError("method='newton' refits to a spread subset: n_fit must be an int")
        return _grow_newton(theta, n0, p, rot, valid, sigma, rounds, NEWTON_ITERS, k_in, n_fit)
    if n_fit is None:
        return jax.vmap(
            lambda th, n: _grow_one(th, n, p, rot, valid, sigma, rounds, max_iter, k_in, n_fit)
        )(theta, n0)
    return _grow_lm_lanes(theta, n0, p, rot, valid, sigma, rounds, max_iter, k_in, n_fit)
