"""Worked example: a user-defined contact state, "the peg's side resting on the hole's rim".

The peg (a cylinder of radius R, axis ``a = rot[:, 2]`` from the tool origin ``p`` to
the bottom-face centre ``p + L a``) leans over the hole mouth and its cylindrical side
bears on the hole's rim, the circle of radius Rh around the hole centre c in the
face plane. The signed gap is the distance from the rim circle to the peg's axis
segment minus R (a line–circle contact, the contact point sliding along the rim).

This file holds

- :class:`SideOnRim`, the contact model, referenced from ``side_contact.toml`` as
  ``"side_contact.py:SideOnRim"``;
- :func:`simulate_side_trial`, a small simulator of a trial with states
  free (1), face (2) and side-on-rim (3) with ground-truth labels, using the
  geometry conventions of ``DESIGN.md``;

Run ``python examples/side_contact.py OUT.npz`` to write a simulated trial (and its
``OUT.truth.json``), then ``contactjax analyze OUT.npz --task examples/side_contact.toml --out results``.
"""

from __future__ import annotations

import sys

import jax
import jax.numpy as jnp
import numpy as np

from contactjax.geometry import tangent_basis
from contactjax.tasks.models import PlaneChart

#: rim samples for the coarse search of the closest rim point
N_RIM = 24


class SideOnRim(PlaneChart):
    """Peg side on the hole rim: ``min over the rim circle of dist(rim point, axis segment) - R``.

    Parameters (shared by name with the built-in face model ``builtin:face``): the face
    plane ``plane_beta1, plane_beta2, plane_offset``, the peg ``peg_radius, peg_length``
    and the hole ``hole_cu, hole_cv, hole_radius`` (m; see :mod:`contactjax.tasks.models`).
    """

    params = (
        "plane_beta1", "plane_beta2", "plane_offset", "peg_radius", "peg_length",
        "hole_cu", "hole_cv", "hole_radius",
    )

    def gap(self, params, p, rot):
        n = self.normal(params)
        c = self.hole_centre(params)
        e1, e2 = tangent_basis(n)
        Rh, R, L = params["hole_radius"], params["peg_radius"], params["peg_length"]
        a = rot[:, 2]

        def dist2(phi, c, Rh, e1, e2, L):
            r = c + Rh * (jnp.cos(phi) * e1 + jnp.sin(phi) * e2)
            s = jnp.clip(jnp.dot(a, r - p), 0.0, L)
            v = r - p - s * a
            return jnp.dot(v, v)

        # The closest rim point: coarse grid, then safeguarded Newton steps on the angle
        # with analytic derivatives, all on values held out of the derivatives (envelope
        # theorem: at the minimum the gap's gradient is the partial one), which keeps the
        # Jacobian exact and cheap.
        c_, Rh_, e1_, e2_, L_ = jax.lax.stop_gradient((c, Rh, e1, e2, L))
        grid = jnp.linspace(0.0, 2 * jnp.pi, N_RIM, endpoint=False)
        phi = grid[jnp.argmin(jax.vmap(lambda f: dist2(f, c_, Rh_, e1_, e2_, L_))(grid))]

        def newton(_, phi):
            cs, sn = jnp.cos(phi), jnp.sin(phi)
            r = c_ + Rh_ * (cs * e1_ + sn * e2_)
            dr = Rh_ * (-sn * e1_ + cs * e2_)
            s_free = jnp.dot(a, r - p)
            inside = (s_free > 0.0) & (s_free < L_)
            v = r - p - jnp.clip(s_free, 0.0, L_) * a
            g = 2.0 * jnp.dot(v, dr)
            h = 2.0 * (Rh_**2 - jnp.where(inside, jnp.dot(a, dr) ** 2, 0.0) - jnp.dot(v, r - c_))
            step = jnp.where(h > 0, -g / jnp.where(h > 0, h, 1.0), -jnp.sign(g) * 0.05)
            return phi + jnp.clip(step, -0.15, 0.15)

        phi = jax.lax.fori_loop(0, 4, newton, phi)
        phi = jax.lax.stop_gradient(phi)
        d = dist2(phi, c, Rh, e1, e2, L)
        return jnp.sqrt(jnp.where(d > 1e-30, d, 1e-30)) - R

    def derived(self, params):
        """Extra result properties: the hole centre (3,) m."""
        return {"hole_center": self.hole_centre(params)}

    def window_init(self, params, p, rot, mask):
        """Window start for the hole: leaning on the rim, the peg's bottom centre hangs
        over the hole, so the hole centre starts below the window's mean bottom centre."""
        n = self.normal(params)
        b = p + params["peg_length"] * rot[:, :, 2]
        w = mask / jnp.maximum(jnp.sum(mask), 1)
        bm = jnp.sum(b * w[:, None], axis=0)
        e1, e2 = tangent_basis(jnp.asarray(self.n0))
        # coordinates of the point of the face below bm, in the chart's (e1, e2)
        x = bm + (params["plane_offset"] - jnp.dot(n, bm)) * n
        t = jnp.dot(x, jnp.asarray(self.n0)) / jnp.dot(n, jnp.asarray(self.n0))
        x0 = x - t * n
        return {"hole_cu": jnp.dot(x0, e1), "hole_cv": jnp.dot(x0, e2)}


# --------------------------------------------------------------------------- simulator

TRUTH = dict(
    peg_radius=0.006, peg_length=0.12, hole_radius=0.0062,
    hole_center=[0.40, 0.05, 0.02], hole_axis=[0.03, -0.02, 1.0],
)


def _unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _basis(n):
    e1, e2 = tangent_basis(jnp.asarray(n))
    return np.asarray(e1), np.asarray(e2)


def _frame(a, spin, e1):
    """Rotations (k, 3, 3) with tool z = ``a`` (k, 3) and a spin angle (k,) about it."""
    x0 = _unit(e1 - (a @ e1)[:, None] * a)
    y0 = np.cross(a, x0)
    x = np.cos(spin)[:, None] * x0 + np.sin(spin)[:, None] * y0
    y = np.cross(a, x)
    return np.stack([x, y, a], axis=-1)


def _quat(rot):
    """Scalar-first unit quaternions of rotation matrices (k, 3, 3), sign-continuous."""
    from contactjax.simulate import matrix_to_quaternion

    q = np.stack([matrix_to_quaternion(r) for r in rot])
    for i in range(1, len(q)):
        if q[i] @ q[i - 1] < 0:
            q[i] = -q[i]
    return q


def _smooth(s):
    return s * s * s * (10 - 15 * s + 6 * s * s)


def _face_segment(rng, t, geo):
    n, c, R, L, Rh = geo["n"], geo["c"], geo["R"], geo["L"], geo["Rh"]
    e1, e2 = _basis(n)
    u = (t - t[0]) / max(t[-1] - t[0], 1e-9)
    w1, w2 = rng.uniform(2.0, 4.0, 2)
    theta = np.radians(13 + 7 * np.sin(2 * np.pi * w1 * u + rng.uniform(0, 6)))
    psi = rng.uniform(0, 2 * np.pi) + 1.5 * u + 0.4 * np.sin(2 * np.pi * w2 * u)
    spin = rng.uniform(0, 2 * np.pi) + 0.8 * np.sin(2 * np.pi * u)
    a = -np.cos(theta)[:, None] * n + np.sin(theta)[:, None] * (np.cos(psi)[:, None] * e1 + np.sin(psi)[:, None] * e2)
    # the lowest rim point slides on the face, well away from the hole
    rho = Rh + 4 * R + 0.01 * _smooth(u) + 0.004 * np.sin(2 * np.pi * 1.3 * u)
    om = rng.uniform(0, 2 * np.pi) + 0.6 * u
    q = c + rho[:, None] * (np.cos(om)[:, None] * e1 + np.sin(om)[:, None] * e2)
    w_up = _unit(n - (a @ n)[:, None] * a)
    b = q + R * w_up
    p = b - L * a
    return p, _frame(a, spin, e1)


def _side_segment(rng, t, geo):
    n, c, R, L, Rh = geo["n"], geo["c"], geo["R"], geo["L"], geo["Rh"]
    e1, e2 = _basis(n)
    u = (t - t[0]) / max(t[-1] - t[0], 1e-9)
    phi = rng.uniform(0, 2 * np.pi) + rng.choice([-1, 1]) * 1.4 * _smooth(u) + 0.1 * np.sin(2 * np.pi * 2.1 * u)
    gam = np.radians(32 + 6 * np.sin(2 * np.pi * rng.uniform(1.5, 3.0) * u + rng.uniform(0, 6)))
    chi = np.radians(8 * np.sin(2 * np.pi * rng.uniform(1.0, 2.0) * u))
    lam = Rh * (0.5 + 0.12 * np.sin(2 * np.pi * 1.7 * u))
    spin = rng.uniform(0, 2 * np.pi) + 0.6 * np.sin(2 * np.pi * u)
    rad = np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2
    tan = -np.sin(phi)[:, None] * e1 + np.cos(phi)[:, None] * e2
    q = c + Rh * rad
    h = np.cos(chi)[:, None] * (-rad) + np.sin(chi)[:, None] * tan
    a = _unit(-np.sin(gam)[:, None] * n + np.cos(gam)[:, None] * h)
    m = _unit(np.cross(a, tan))
    m = np.where((m @ n)[:, None] > 0, m, -m)
    s = L - lam
    p = q + R * m - s[:, None] * a
    return p, _frame(a, spin, e1)


def _free_segment(rng, t, pose_a, pose_b, geo):
    """Smooth free motion from pose_a to pose_b, lifted off the block."""
    u = (t - t[0]) / max(t[-1] - t[0], 1e-9)
    from contactjax.simulate import _matrix_to_rotvec, _rotvec_to_matrix

    (pa, ra), (pb, rb) = pose_a, pose_b
    lift = rng.uniform(0.025, 0.04)
    wig = rng.normal(0, 0.004, 3)
    p = (pa + (pb - pa) * _smooth(u)[:, None] + lift * np.sin(np.pi * u)[:, None] * geo["n"]
         + np.sin(np.pi * u)[:, None] ** 2 * wig)
    w = _matrix_to_rotvec(ra.T @ rb)
    rot = np.stack([ra @ _rotvec_to_matrix(w * _smooth(x)) for x in u])
    return p, rot


def simulate_side_trial(seed: int = 0, rate: float = 100.0, sequence=(1, 2, 1, 3, 1, 2, 1, 3, 1),
                        noise_pos: float = 2e-5, noise_rot: float = 2e-4, name: str = "side_trial"):
    """Simulate a trial with states free (1), face (2) and side-on-rim (3).

    Contact segments last 2.5–3.5 s, free ones 1.2–1.8 s; noise is Gaussian on the
    position (m) and a small random rotation (rad). **Returns:** a
    :class:`contactjax.io.Trial` with ``state`` labels and ``truth`` (the parameters
    of ``TRUTH`` plus the task's parameter names for the chart of reference normal +z).
    """
    from contactjax.io import make_trial
    from contactjax.simulate import _rotvec_to_matrix

    rng = np.random.default_rng(seed)
    n = _unit(TRUTH["hole_axis"])
    c = np.asarray(TRUTH["hole_center"], float)
    geo = dict(n=n, c=c, R=TRUTH["peg_radius"], L=TRUTH["peg_length"], Rh=TRUTH["hole_radius"])
    dt = 1.0 / rate
    durs = [rng.uniform(1.2, 1.8) if s == 1 else rng.uniform(2.5, 3.5) for s in sequence]
    bounds = np.concatenate([[0.0], np.cumsum(durs)])
    T = int(np.floor(bounds[-1] / dt))
    t = np.arange(T) * dt
    seg = np.clip(np.searchsorted(bounds, t, side="right") - 1, 0, len(sequence) - 1)
    P = np.zeros((T, 3))
    Rt = np.zeros((T, 3, 3))
    # contact segments first; free segments join their neighbours' end poses
    for i, s in enumerate(sequence):
        idx = np.flatnonzero(seg == i)
        if s == 2:
            P[idx], Rt[idx] = _face_segment(rng, t[idx], geo)
        elif s == 3:
            P[idx], Rt[idx] = _side_segment(rng, t[idx], geo)
    for i, s in enumerate(sequence):
        if s != 1:
            continue
        idx = np.flatnonzero(seg == i)
        prev = np.flatnonzero(seg == i - 1)
        nxt = np.flatnonzero(seg == i + 1)
        lift = 0.05 * n
        pa = (P[prev[-1]], Rt[prev[-1]]) if prev.size else (P[nxt[0]] + lift, Rt[nxt[0]])
        pb = (P[nxt[0]], Rt[nxt[0]]) if nxt.size else (pa[0] + lift, pa[1])
        if not prev.size:
            pa = (pb[0] + lift, pb[1])
        P[idx], Rt[idx] = _free_segment(rng, t[idx], pa, pb, geo)
    labels = np.asarray(sequence)[seg]
    # noise
    P = P + rng.normal(0, noise_pos, P.shape)
    Rt = np.stack([r @ _rotvec_to_matrix(rng.normal(0, noise_rot, 3)) for r in Rt])
    q = _quat(Rt)
    e1, e2 = _basis(np.array([0.0, 0.0, 1.0]))
    beta = np.array([n @ e1, n @ e2]) / n[2]
    n0 = np.array([0.0, 0.0, 1.0])
    x0 = c - (c @ n0) / (n @ n0) * n  # hole centre = x0 + (d - n.x0) n with x0 in the chart's tangent plane
    x0 = np.array([x0 @ e1, x0 @ e2])
    truth = dict(TRUTH)
    truth.update(
        plane_beta1=float(beta[0]), plane_beta2=float(beta[1]), plane_offset=float(n @ c),
        hole_cu=float(x0[0]), hole_cv=float(x0[1]),
    )
    return make_trial(t, P, q, labels, name=name, truth=truth)


def main(argv=None) -> int:
    from contactjax.io import save_trial

    argv = sys.argv[1:] if argv is None else argv
    out = argv[0] if argv else "side_trial.npz"
    seed = int(argv[1]) if len(argv) > 1 else 0
    tr = simulate_side_trial(seed)
    save_trial(out, tr)
    print(f"wrote {out} ({tr.n_samples} samples, states {sorted(set(tr.state.tolist()))})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
