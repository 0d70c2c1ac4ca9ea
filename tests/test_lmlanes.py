"""contactjax.lmlanes: the LM with problems in SIMD lanes, its normal equations and sample
blocks, and the wall-circle model (3) on it.

References: numpy's products of the closed-form Jacobian, scipy's least_squares(lm) on the same
residuals, and the lanes' independence of one another. (The face model: tests/test_facelm.py.)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import least_squares

import contactjax  # noqa: F401  (float64)
from contactjax import estimate as E
from contactjax import lmlanes
from contactjax.lm import CONVERGED


@pytest.mark.parametrize("m,split", [(21, False), (128, True), (96, True), (40, False)])
def test_normal_equations_are_numpys(m, split):
    """Cost, J^T J and J^T r from columns [J, r] against numpy's products, masked rows zero, for
    sample sets in one piece and split into blocks of 32 (which must hold every sample once)."""
    rng = np.random.default_rng(m)
    B, P = 16, 4
    cols = rng.normal(size=(m, P + 1, B))
    mask = rng.random((m, B)) > 0.2
    c, mk = jnp.asarray(cols), jnp.asarray(mask)
    if split:
        c = jnp.moveaxis(lmlanes.split_samples(jnp.moveaxis(c, 1, 0)), 0, 1)  # (32, P + 1, C, B)
        mk = lmlanes.split_samples(mk)
        assert c.shape == (32, P + 1, m // 32, B) and mk.shape == (32, m // 32, B)
    else:
        assert lmlanes.split_samples(mk) is mk  # not a multiple of 32 (or at most 32): as it is
    cost, a, g = jax.jit(lmlanes.normal_equations)(c, mk)
    for b in range(B):
        J, r = cols[mask[:, b], :P, b], cols[mask[:, b], P, b]
        np.testing.assert_allclose(np.asarray(a[:, :, b]), J.T @ J, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(np.asarray(g[:, b]), J.T @ r, rtol=1e-12, atol=1e-12)
        assert float(cost[b]) == pytest.approx(0.5 * r @ r, rel=1e-12)


def test_split_samples_puts_sample_c_block_plus_j_at_j_c():
    x = jnp.arange(3 * 64 * 5).reshape(3, 64, 5)
    y = np.asarray(lmlanes.split_samples(x))
    assert y.shape == (3, 32, 2, 5)
    for c in range(2):
        for j in range(32):
            assert np.array_equal(y[:, j, c], np.asarray(x)[:, c * 32 + j])


def _circle_windows(seed, W=20, M=21):
    """Arcs of circles (the wall model's plane coordinates qa) with noise, some samples masked."""
    rng = np.random.default_rng(seed)
    c = rng.uniform(-0.05, 0.05, (W, 2))
    Rh = rng.uniform(0.005, 0.02, W)
    phi = rng.uniform(0, 2 * np.pi, (W, 1)) + np.linspace(0, np.deg2rad(150), M)[None]
    qa = c[:, None] + Rh[:, None, None] * np.stack([np.cos(phi), np.sin(phi)], -1) + rng.normal(0, 2e-5, (W, M, 2))
    mask = rng.random((W, M)) > 0.1
    x0 = np.c_[c + rng.normal(0, 2e-3, (W, 2)), Rh * rng.uniform(0.8, 1.2, W)]
    return qa, mask, x0


def _run_circle(qa, mask, x0, max_iter=30):
    data = (jnp.asarray(np.moveaxis(qa, 0, -1)).swapaxes(0, 1), jnp.asarray(mask.T))  # (2, M, W), (M, W)
    eq = E.wall_circle_normal_equations

    @jax.jit
    def run(x0, data):
        return lmlanes.lm_run(lmlanes.lm_init(x0, data, eq), data, max_iter, eq)

    out = run(jnp.asarray(x0.T), data)
    return np.asarray(out["x"]).T, np.asarray(out["it"]), np.asarray(out["status"])


def test_wall_circle_normal_equations_are_numpys_of_its_jacobian():
    qa, mask, x0 = _circle_windows(1)
    data = (jnp.asarray(np.moveaxis(qa, 0, -1)).swapaxes(0, 1), jnp.asarray(mask.T))
    cost, a, g = jax.jit(E.wall_circle_normal_equations)(jnp.asarray(x0.T), data)
    for w in range(qa.shape[0]):
        args = (jnp.asarray(qa[w]), jnp.asarray(mask[w]))
        J = np.asarray(E.wall_circle_jacobian(jnp.asarray(x0[w]), args))
        r = np.asarray(E.wall_circle_residuals(jnp.asarray(x0[w]), args))
        np.testing.assert_allclose(np.asarray(a[:, :, w]), J.T @ J, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(np.asarray(g[:, w]), J.T @ r, rtol=1e-10, atol=1e-15)
        assert float(cost[w]) == pytest.approx(0.5 * r @ r, rel=1e-12)


def test_wall_circle_lanes_reach_scipys_minimum():
    """Every lane's circle fit is scipy least_squares(method="lm")'s on the same residuals."""
    qa, mask, x0 = _circle_windows(2)
    x, it, st = _run_circle(qa, mask, x0)
    assert np.all(st == CONVERGED) and np.all(it < 30)
    for w in range(qa.shape[0]):
        q = qa[w][mask[w]]

        def res(t, q=q):
            return np.hypot(q[:, 0] - t[0], q[:, 1] - t[1]) - t[2]

        ref = least_squares(res, x0[w], method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
        assert 0.5 * np.sum(res(x[w]) ** 2) == pytest.approx(ref.cost, rel=1e-9)
        np.testing.assert_allclose(x[w], ref.x, rtol=1e-6, atol=1e-9)


def test_fit_hole_windows_is_one_window_at_a_time():
    """fit_hole_windows (model 3 on lanes, blocks padded to whole vectors) against the
    per-window LM of wall_circle_residuals from the same start: the same minima and statuses;
    and a window's fit is the same (to 1e-12) in blocks of other compositions."""
    from contactjax.lm import levenberg_marquardt

    rng = np.random.default_rng(3)
    n = np.array([0.1, -0.05, 1.0])
    geom = E.PegPlane(n=jnp.asarray(n / np.linalg.norm(n)), d=jnp.asarray(0.02), R=jnp.asarray(0.01),
                      L=jnp.asarray(0.1))
    W, M = 19, 21
    p = rng.normal(0, 0.01, (W, M, 3)) + np.array([0, 0, 0.12])
    rot = np.stack([[np.linalg.qr(rng.normal(size=(3, 3)))[0] for _ in range(M)] for _ in range(W)])
    rot = rot * np.sign(np.linalg.det(rot))[..., None, None]
    mask = rng.random((W, M)) > 0.1
    win = E.Windows(p=jnp.asarray(p), rot=jnp.asarray(rot), mask=jnp.asarray(mask))
    f3, _ = E.fit_hole_windows(win, geom, rh_ratio=0.97, max_iter=30)

    def one(p, rot, m):
        cu, cv = E._lateral_mean(geom, p, rot, m)
        qa, _ = E.hole_plane_coords(geom, p, rot)
        return levenberg_marquardt(E.wall_circle_residuals, jnp.stack([cu, cv, geom.R / 0.97]), (qa, m),
                                   max_iter=30, jac=E.wall_circle_jacobian)

    ref = jax.jit(jax.vmap(one))(win.p, win.rot, win.mask)
    rms_ref = np.sqrt(2 * np.asarray(ref.cost) / np.maximum(mask.sum(1) - 3, 1))
    np.testing.assert_allclose(np.asarray(f3.rms), rms_ref, rtol=1e-8)
    assert np.array_equal(np.asarray(f3.status), np.asarray(ref.status))
    conv = np.asarray(ref.status) == CONVERGED
    assert conv.sum() >= W // 2
    np.testing.assert_allclose(np.asarray(f3.theta)[conv], np.asarray(ref.x)[conv], rtol=1e-6, atol=1e-9)
    for sel in ([3, 0, 11], [11, 18, 3, 5, 7, 2, 1, 0, 9]):
        sub = E.Windows(p=win.p[np.array(sel)], rot=win.rot[np.array(sel)], mask=win.mask[np.array(sel)])
        g3, _ = E.fit_hole_windows(sub, geom, rh_ratio=0.97, max_iter=30)
        np.testing.assert_allclose(np.asarray(g3.theta), np.asarray(f3.theta)[sel], rtol=1e-12, atol=1e-15)
