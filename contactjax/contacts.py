"""Peg-in-hole contact models: signed penetration functions in ``jax.numpy``.

All functions take one pose sample: ``p`` (3,) tool position in metres and
``rot`` (3, 3) tool-to-world rotation. The peg axis is ``a = rot[:, 2]``, its
bottom-face centre ``b = p + L a``. The block's top face passes through the
hole centre ``c`` with outward unit normal ``n`` (``d = n . c``); the hole is a
cylinder of radius ``Rh`` along ``n`` into the block. Every function returns
metres (signed: positive = gap, negative = penetration) unless it says
otherwise, and is finite with finite gradients everywhere, including the
peg exactly perpendicular to the face (where the rim's lowest point is not
unique and the closed forms are not differentiable).
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

from .geometry import dot3, safe_norm, safe_sqrt

Vec3 = Float[Array, "3"]
Mat3 = Float[Array, "3 3"]
Scalar = Float[Array, ""]


def peg_axis(rot: Mat3) -> Vec3:
    """Peg axis ``a`` (unit, tool +z) in the world frame."""
    return rot[:, 2]


def bottom_centre(p: Vec3, rot: Mat3, L) -> Vec3:
    """Bottom-face centre ``b = p + L a`` (m)."""
    return p + L * rot[:, 2]


def rim_direction_up(rot: Mat3, n: Vec3) -> Vec3:
    """Unit direction in the rim plane of the rim point highest along ``n``.

    ``(n - (n.a) a) / |...|``; when the peg is perpendicular to the face the
    direction is undefined and the tool x axis is returned instead.
    """
    a = rot[:, 2]
    w = n - dot3(n, a) * a
    s = dot3(w, w)
    ok = s > 1e-24
    w_safe = jnp.where(ok, w, rot[:, 0])
    return w_safe / jnp.sqrt(jnp.where(ok, s, 1.0))


def face_gap(p: Vec3, rot: Mat3, n: Vec3, d, R, L) -> Scalar:
    """Height (m) of the peg's lowest bottom-rim point above the face plane (model 2).

    Closed form ``n.b - d - R sqrt(1 - (n.a)^2)``: for a rim on a plane the
    contact is the rim's lowest point, so no anticipated-path assumption.
    """
    a = rot[:, 2]
    na = dot3(n, a)
    return dot3(n, p + L * a) - d - R * safe_sqrt(1.0 - na * na)


def lowest_rim_point(p: Vec3, rot: Mat3, n: Vec3, R, L) -> Vec3:
    """World position (m) of the bottom-rim point lowest along ``n``."""
    return bottom_centre(p, rot, L) - R * rim_direction_up(rot, n)


def highest_rim_point(p: Vec3, rot: Mat3, n: Vec3, R, L) -> Vec3:
    """World position (m) of the bottom-rim point highest along ``n``.

    In a tilted entry this is the rim point on the side toward which the peg's
    bottom leans, the one that bears on the hole wall.
    """
    return bottom_centre(p, rot, L) + R * rim_direction_up(rot, n)


def rim_point(p: Vec3, rot: Mat3, R, L, alpha) -> Vec3:
    """Rim point fixed on the peg at tool-frame angle ``alpha`` (rad): ``p + rot (R cos, R sin, L)``."""
    # rot @ (R cos, R sin, L) written out: a (3, 3) x (3,) product per sample is a batched
    # dot under vmap (see geometry.dot3)
    return p + R * jnp.cos(alpha) * rot[:, 0] + R * jnp.sin(alpha) * rot[:, 1] + (L + 0.0 * alpha) * rot[:, 2]


def lateral(x: Vec3, n: Vec3, c: Vec3) -> Vec3:
    """Component of ``x - c`` perpendicular to the hole axis ``n`` (m)."""
    v = x - c
    return v - dot3(n, v) * n


def radial(x: Vec3, n: Vec3, c: Vec3) -> Scalar:
    """Distance (m) of ``x`` from the hole axis through ``c`` along ``n``."""
    return safe_norm(lateral(x, n, c))


def wall_gap(p: Vec3, rot: Mat3, n: Vec3, c: Vec3, R, L, Rh) -> Scalar:
    """Tilted-entry gap (model 3, closed form): ``radial(A) - Rh`` with ``A`` the highest rim point.

    Zero when the leaning side of the rim bears on the hole wall; needs no
    anticipated path, so it also holds while the contact point moves on the rim.
    """
    return radial(highest_rim_point(p, rot, n, R, L), n, c) - Rh


def wall_gap_at(p: Vec3, rot: Mat3, n: Vec3, c: Vec3, R, L, Rh, alpha) -> Scalar:
    """Tilted-entry gap with the paper's anticipated path: rim point fixed at angle ``alpha``."""
    return radial(rim_point(p, rot, R, L, alpha), n, c) - Rh


def inserted_gap(p: Vec3, rot: Mat3, n: Vec3, c: Vec3, L, delta) -> Scalar:
    """Inserted-state residual ``|(I - n n^T)(b - c)| - delta`` (m), ``delta`` the lateral offset."""
    return radial(bottom_centre(p, rot, L), n, c) - delta


def depth_below_face(x: Vec3, n: Vec3, d) -> Scalar:
    """Depth (m) of ``x`` below the face plane (negative above it)."""
    return d - dot3(n, x)


def tilt(rot: Mat3, n: Vec3) -> Scalar:
    """Angle (rad) between the peg axis and the hole direction ``-n``; 0 = aligned."""
    a = rot[:, 2]
    return jnp.arctan2(safe_norm(jnp.cross(a, n)), -dot3(a, n))
