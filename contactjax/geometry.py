"""Rotations and plane parametrisations in ``jax.numpy``.

Conventions: quaternions are scalar-first ``(w, x, y, z)`` and map tool
coordinates to world coordinates; rotation matrices act on column vectors.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float


def dot3(x: Float[Array, "... 3"], y: Float[Array, "... 3"]) -> Float[Array, "..."]:
    """Dot product over a last axis of length 3, as three products and two sums.

    The value of ``jnp.dot`` / ``jnp.sum(x * y, -1)`` on 3-vectors (up to rounding). Per-sample
    contact functions run under nested ``vmap`` (samples, then windows or hypotheses), where
    those become batched dot or reduce ops that XLA's CPU backend runs as loops of tiny calls;
    written out, the products fuse with the elementwise code around them (with the closed-form
    face Jacobian, the pipeline's kernels ran 1.8-3x faster: ``benchmarks/README.md``).
    """
    return x[..., 0] * y[..., 0] + x[..., 1] * y[..., 1] + x[..., 2] * y[..., 2]


def quat_to_rotmat(q: Float[Array, "... 4"]) -> Float[Array, "... 3 3"]:
    """Rotation matrix of a scalar-first unit quaternion (normalised here)."""
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r = jnp.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return r.reshape(q.shape[:-1] + (3, 3))


def tangent_basis(n: Float[Array, "3"]) -> tuple[Float[Array, "3"], Float[Array, "3"]]:
    """Two unit vectors ``(e1, e2)`` such that ``(e1, e2, n)`` is right-handed orthonormal.

    The helper axis is the world axis least aligned with ``n``, so the basis is
    smooth wherever that choice does not switch.
    """
    n = n / jnp.linalg.norm(n)
    k = jnp.argmin(jnp.abs(n))
    helper = jnp.eye(3, dtype=n.dtype)[k]
    e1 = helper - jnp.dot(helper, n) * n
    e1 = e1 / jnp.linalg.norm(e1)
    e2 = jnp.cross(n, e1)
    return e1, e2


def normal_from_angles(
    beta: Float[Array, "2"], n0: Float[Array, "3"]
) -> Float[Array, "3"]:
    """Unit normal from two tilt coordinates ``beta`` about a reference normal ``n0``.

    ``n = normalize(n0 + beta1 e1 + beta2 e2)`` with ``(e1, e2)`` the tangent basis
    of ``n0`` (gnomonic chart): ``beta = 0`` gives ``n0`` and ``atan(beta_i)`` is the
    tilt (rad) of ``n`` from ``n0`` toward ``e_i`` (``beta_i`` ~ that angle when
    small). Smooth and single-valued for every ``beta``, always in the hemisphere
    of ``n0``, with no pole, which keeps Levenberg–Marquardt well posed.
    """
    e1, e2 = tangent_basis(n0)
    v = n0 + beta[0] * e1 + beta[1] * e2
    return v / jnp.linalg.norm(v)


def angles_from_normal(n: Float[Array, "3"], n0: Float[Array, "3"]) -> Float[Array, "2"]:
    """Inverse of :func:`normal_from_angles` (for ``n`` in the hemisphere of ``n0``)."""
    e1, e2 = tangent_basis(n0)
    s = jnp.dot(n, n0)
    return jnp.stack([jnp.dot(n, e1), jnp.dot(n, e2)]) / s


def safe_sqrt(x: Float[Array, "..."], eps: float = 1e-30) -> Float[Array, "..."]:
    """``sqrt(max(x, 0))`` with a zero (not NaN) gradient at and below 0 (double where)."""
    pos = x > eps
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def safe_norm(v: Float[Array, "... k"], eps: float = 1e-30) -> Float[Array, "..."]:
    """Euclidean norm over the last axis with a finite gradient at 0."""
    return safe_sqrt(dot3(v, v) if v.shape[-1] == 3 else jnp.sum(v * v, axis=-1), eps)
