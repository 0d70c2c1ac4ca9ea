"""The face model's Levenberg–Marquardt for many windows or hypotheses at once, in SIMD lanes.

The face model's normal equations for :mod:`contactjax.lmlanes` (its LM with the problems
laid out last): samples ``(3, M, B)``, parameters ``(5, B)``. Used by the face window fits
(:func:`contactjax.estimate.fit_face_windows_lm5`) and the plane growth's refits
(:mod:`contactjax.hypotheses`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from . import lmlanes
from .geometry import tangent_basis


def _dot3(v, x):
    """``v . x`` for v (3, B) against x (3, M, B): x[0] v[0] + x[1] v[1] + x[2] v[2] (M, B)."""
    return x[0] * v[0] + x[1] * v[1] + x[2] * v[2]


def face_normal_equations(theta, e1, e2, n0, P, A, mask):
    """Cost, ``J^T J`` and ``J^T r`` of the face model at ``theta`` (5, B) for every lane.

    ``n0``, ``e1``, ``e2`` (3, B): each lane's reference normal and its tangent basis;
    ``P``, ``A`` (3, M, B): positions (m) and tool axes; ``mask`` (M, B); or the samples
    split in blocks by :func:`contactjax.lmlanes.split_samples`, ``P``, ``A`` (3, block, C, B),
    ``mask`` (block, C, B). The residuals and Jacobian rows are those of
    :func:`contactjax.estimate.face_residuals_soa` and :func:`contactjax.estimate.face_jacobian_soa`
    (the same formulas).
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
    return lmlanes.normal_equations(cols, mask)


def face_lm_prepare(n0: Float[Array, "3 B"], P: Float[Array, "3 M B"], A: Float[Array, "3 M B"],
                    mask: Bool[Array, "M B"]) -> dict:
    """The lanes' fixed data for :func:`face_lm_init` / :func:`face_lm_run`: the reference
    normals with their tangent bases, the samples and the mask (every array lanes last)."""
    e1, e2 = jax.vmap(tangent_basis, in_axes=1, out_axes=1)(n0)
    return dict(e1=e1, e2=e2, n0=n0, P=P, A=A, mask=mask)


def _equations(theta, data):
    return face_normal_equations(theta, data["e1"], data["e2"], data["n0"], data["P"], data["A"], data["mask"])


def face_lm_init(theta0: Float[Array, "5 B"], data: dict) -> dict:
    """The LM state of every lane at ``theta0`` (:func:`contactjax.lmlanes.lm_init`)."""
    return lmlanes.lm_init(theta0, data, _equations)


def face_lm_run(state: dict, data: dict, until: int) -> dict:
    """:func:`contactjax.lmlanes.lm_run` of the face model (``data`` from :func:`face_lm_prepare`)."""
    return lmlanes.lm_run(state, data, until, _equations)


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
    :func:`face_normal_equations`. Lanes never mix; pad ``B`` to a multiple of
    :data:`contactjax.lmlanes.LANE_MULTIPLE` (see there).
    **Returns:** ``(x (5, B), iterations (B,), status (B,))``, status as the LM's before its
    final checks (:func:`contactjax.lm.lm_result` completes it).
    """
    data = face_lm_prepare(n0, P, A, mask)
    out = face_lm_run(face_lm_init(theta0, data), data, max_iter)
    return out["x"], out["it"], out["status"]
