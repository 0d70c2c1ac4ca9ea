"""Shared NumPy builders for the contact and LM tests.

Everything here is plain NumPy and independent of ``contactjax`` (no closed
forms from the library are used to build references or synthetic data); the last
helpers run child processes on one core and on all cores.
Conventions match the library: ``rot`` is tool->world, the peg axis is
``a = rot[:, 2]``, the bottom-face centre is ``b = p + L a``; the face plane has
outward unit normal ``n`` and offset ``d = n . c``.
"""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

N_RIM = 3600


# ---------------------------------------------------------------------------
# rotations and frames
# ---------------------------------------------------------------------------


def axis_angle(axis, angle):
    """Rodrigues rotation matrix for a rotation of ``angle`` (rad) about ``axis``."""
    k = np.asarray(axis, float)
    k = k / np.linalg.norm(k)
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(angle) * K + (1.0 - np.cos(angle)) * (K @ K)


def rot_x(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def random_unit(rng, size=None):
    v = rng.normal(size=(3,) if size is None else (size, 3))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def random_rotation(rng):
    """Uniform random rotation (QR of a Gaussian matrix, sign-fixed, det +1)."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def perp_basis(n):
    """Orthonormal ``(u, v)`` with ``(u, v, n)`` right-handed (own construction)."""
    n = np.asarray(n, float) / np.linalg.norm(n)
    h = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = h - (h @ n) * n
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    return u, v


def aligned_rotation(n, spin=0.0):
    """Rotation whose tool z axis is exactly ``-n`` (peg perpendicular to the face)."""
    u, v = perp_basis(n)
    r0 = np.column_stack([u, -v, -np.asarray(n, float) / np.linalg.norm(n)])
    return r0 @ rot_z(spin)


def rot_z(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def tilted_rotation(n, tilt, azimuth, spin=0.0):
    """Tool rotation with axis at ``tilt`` (rad) from ``-n``, bottom leaning toward ``azimuth``.

    The bottom end of the axis, ``a``, is ``-cos(tilt) n + sin(tilt) t`` with
    ``t = cos(azimuth) u + sin(azimuth) v`` in the face plane; ``spin`` turns
    the tool about its own axis first.
    """
    n = np.asarray(n, float) / np.linalg.norm(n)
    u, v = perp_basis(n)
    t = np.cos(azimuth) * u + np.sin(azimuth) * v
    # rotate -n toward t: axis = (-n) x t
    rot = axis_angle(np.cross(-n, t), tilt) @ aligned_rotation(n, spin)
    return rot


def random_tilted_pose(rng, n, tilt_deg=(0.5, 60.0)):
    tilt = np.deg2rad(rng.uniform(*tilt_deg))
    rot = tilted_rotation(n, tilt, rng.uniform(0, 2 * np.pi), rng.uniform(0, 2 * np.pi))
    p = rng.uniform(-0.5, 0.5, size=3)
    return p, rot


def tilt_angle_np(rot, n):
    a = rot[:, 2]
    return np.arccos(np.clip(-(a @ n) / np.linalg.norm(n), -1.0, 1.0))


# ---------------------------------------------------------------------------
# brute-force rim geometry
# ---------------------------------------------------------------------------


def rim_points(p, rot, R, L, n_rim=N_RIM):
    """(n_rim, 3) points of the bottom rim, ``b + R (cos phi u + sin phi v)``.

    ``(u, v)`` is an orthonormal basis perpendicular to the axis built here, not
    the tool's x/y axes.
    """
    a = rot[:, 2]
    b = p + L * a
    u, v = perp_basis(a)
    phi = 2.0 * np.pi * np.arange(n_rim) / n_rim
    return b + R * (np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v)


def brute_heights(p, rot, n, c, R, L, n_rim=N_RIM):
    pts = rim_points(p, rot, R, L, n_rim)
    return pts, (pts - c) @ n


def brute_face_gap(p, rot, n, d, R, L, n_rim=N_RIM):
    pts = rim_points(p, rot, R, L, n_rim)
    return np.min(pts @ n - d)


def brute_lowest(p, rot, n, R, L, n_rim=N_RIM):
    pts = rim_points(p, rot, R, L, n_rim)
    return pts[np.argmin(pts @ n)]


def brute_highest(p, rot, n, R, L, n_rim=N_RIM):
    pts = rim_points(p, rot, R, L, n_rim)
    return pts[np.argmax(pts @ n)]


def radial_np(x, n, c):
    v = x - c
    return np.linalg.norm(v - (v @ n) * n)


# ---------------------------------------------------------------------------
# synthetic contact windows
# ---------------------------------------------------------------------------


def face_window(
    rng,
    n,
    d,
    R,
    L,
    m=25,
    tilt_deg=(5.0, 20.0),
    azimuth_span_deg=60.0,
    noise=0.0,
    slide=2e-3,
    constant_tilt=False,
    tilt_cycles=1.5,
):
    """Face-contact window: poses whose lowest rim point lies exactly on the plane.

    The tilt varies linearly over ``tilt_deg`` across the ``m`` samples (or is
    held at its mean when ``constant_tilt``), the lean azimuth sweeps
    ``azimuth_span_deg`` and the contact point slides up to ``slide`` m on the
    face. The lowest rim point is computed from the rim parametrisation
    ``b + R (cos phi e + sin phi f)`` in a basis built here (minimum over phi
    of ``n.(cos phi e + sin phi f)``), not with the library, and the peg is
    placed so that it sits on the plane. Gaussian noise
    of standard deviation ``noise`` (m) is then added to each coordinate of the
    positions. Returns ``(p (m, 3), rot (m, 3, 3))``.
    """
    n = np.asarray(n, float) / np.linalg.norm(n)
    u, v = perp_basis(n)
    c0 = d * n + rng.uniform(-0.05, 0.05) * u + rng.uniform(-0.05, 0.05) * v
    if constant_tilt:
        tilts = np.full(m, np.deg2rad(np.mean(tilt_deg)))
        az = np.full(m, rng.uniform(0, 2 * np.pi))
        spin = np.full(m, rng.uniform(0, 2 * np.pi))
    else:
        # tilt and azimuth must not move in lockstep (that makes R and the
        # normal nearly collinear): the tilt goes up and down ``tilt_cycles``
        # times while the azimuth sweeps once
        x = 0.5 - 0.5 * np.cos(2.0 * np.pi * tilt_cycles * np.arange(m) / max(m - 1, 1))
        tilts = np.deg2rad(tilt_deg[0] + (tilt_deg[1] - tilt_deg[0]) * x)
        az0 = rng.uniform(0, 2 * np.pi)
        az = az0 + np.deg2rad(azimuth_span_deg) * np.linspace(0.0, 1.0, m)
        spin = rng.uniform(0, 2 * np.pi, size=m)
    ps, rots = [], []
    for k in range(m):
        rot = tilted_rotation(n, tilts[k], az[k], spin[k])
        a = rot[:, 2]
        # lowest rim point direction, analytically from the rim parametrisation:
        # minimise n.(cos phi e + sin phi f) over phi -> -(n.e, n.f)/norm
        e, f = perp_basis(a)
        ce, cf = n @ e, n @ f
        s = np.hypot(ce, cf)
        w_low = -(ce * e + cf * f) / s
        contact = c0 + slide * (k / max(m - 1, 1)) * (np.cos(az[k]) * u + np.sin(az[k]) * v)
        b = contact - R * w_low
        p = b - L * a
        ps.append(p)
        rots.append(rot)
    p = np.array(ps)
    rot = np.array(rots)
    if noise:
        p = p + noise * rng.normal(size=p.shape)
    return p, rot


def wall_window(rng, n, c, R, L, Rh, m=25, arc_deg=150.0, tilt_deg=(3.0, 8.0), noise=0.0):
    """Tilted-entry window: the highest rim point lies on the hole wall (radius ``Rh``).

    The contact point goes round an arc of ``arc_deg`` of the wall at depths of
    0..2 mm below the face; the peg leans toward the contact. Returns
    ``(p, rot)``.
    """
    n = np.asarray(n, float) / np.linalg.norm(n)
    u, v = perp_basis(n)
    psi = rng.uniform(0, 2 * np.pi) + np.deg2rad(arc_deg) * np.linspace(0, 1, m)
    tilts = np.deg2rad(rng.uniform(*tilt_deg, size=m))
    depth = rng.uniform(0.0, 2e-3, size=m)
    ps, rots = [], []
    for k in range(m):
        t = np.cos(psi[k]) * u + np.sin(psi[k]) * v
        A = c + Rh * t - depth[k] * n
        rot = tilted_rotation(n, tilts[k], psi[k], rng.uniform(0, 2 * np.pi))
        a = rot[:, 2]
        e, f = perp_basis(a)
        ce, cf = n @ e, n @ f
        w_up = (ce * e + cf * f) / np.hypot(ce, cf)
        b = A - R * w_up
        ps.append(b - L * a)
        rots.append(rot)
    p = np.array(ps)
    if noise:
        p = p + noise * rng.normal(size=p.shape)
    return p, np.array(rots)


def inserted_window(rng, n, c, L, offset, m=25, noise=0.0, tilt_deg=(0.0, 3.0)):
    """Inserted window: bottom centre at lateral offset ``offset`` (2,) in ``perp_basis(n)``."""
    n = np.asarray(n, float) / np.linalg.norm(n)
    u, v = perp_basis(n)
    ps, rots = [], []
    for _k in range(m):
        rot = tilted_rotation(
            n, np.deg2rad(rng.uniform(*tilt_deg)), rng.uniform(0, 2 * np.pi), rng.uniform(0, 2 * np.pi)
        )
        b = c + offset[0] * u + offset[1] * v - rng.uniform(0.005, 0.02) * n
        ps.append(b - L * rot[:, 2])
        rots.append(rot)
    p = np.array(ps)
    if noise:
        p = p + noise * rng.normal(size=p.shape)
    return p, np.array(rots)


# ---------------------------------------------------------------------------
# independent NumPy face model (for scipy references)
# ---------------------------------------------------------------------------


def frame_with_z(n):
    """Orthonormal matrix ``Q`` with ``Q[:, 2] = n`` (right-handed)."""
    u, v = perp_basis(n)
    return np.column_stack([u, v, np.asarray(n, float) / np.linalg.norm(n)])


def _chart(uu):
    u1, u2 = uu
    v = np.array([np.sin(u1) * np.cos(u2), np.sin(u2), np.cos(u1) * np.cos(u2)])
    dv = np.array(
        [
            [np.cos(u1) * np.cos(u2), -np.sin(u1) * np.sin(u2)],
            [0.0, np.cos(u2)],
            [-np.sin(u1) * np.cos(u2), -np.cos(u1) * np.sin(u2)],
        ]
    )
    return v, dv


def np_face_model(Q, p, rot):
    """Residuals and analytic Jacobian of model 2 in NumPy, theta = [u1, u2, d, R, L].

    ``n = Q v(u1, u2)`` with a unit-sphere chart ``v``; residual
    ``n.(p + L a) - d - R sqrt(1 - (n.a)^2)`` per sample.
    """
    a = rot[:, :, 2]

    def res(theta):
        v, _ = _chart(theta[:2])
        n = Q @ v
        na = a @ n
        return (p + theta[4] * a) @ n - theta[2] - theta[3] * np.sqrt(1.0 - na * na)

    def jac(theta):
        v, dv = _chart(theta[:2])
        n = Q @ v
        dn = Q @ dv  # (3, 2)
        na = a @ n
        s = np.sqrt(1.0 - na * na)
        R, L = theta[3], theta[4]
        drdn = p + L * a + (R * na / s)[:, None] * a  # (m, 3)
        J = np.empty((p.shape[0], 5))
        J[:, :2] = drdn @ dn
        J[:, 2] = -1.0
        J[:, 3] = -s
        J[:, 4] = na
        return J

    return res, jac


#: skip marker for tests that compare a process pinned to one core with one on several
needs_two_cpus = pytest.mark.skipif(
    not hasattr(os, "sched_setaffinity") or len(os.sched_getaffinity(0)) < 2,
    reason="needs 2 CPUs and sched_setaffinity",
)


def digests_on_one_and_on_all_cores(child: str) -> list[str]:
    """Run the Python source ``child`` twice, with ``sys.argv[1]`` "one" (it pins itself to
    one core before JAX starts) and "all"; each prints a digest of its results on stdout.
    **Returns:** the two digests."""
    digests = []
    for mode in ("one", "all"):
        proc = subprocess.run([sys.executable, "-c", child, mode], capture_output=True, text=True,
                              timeout=600)  # a hang guard
        assert proc.returncode == 0, proc.stderr[-2000:]
        digests.append(proc.stdout.strip())
    return digests
