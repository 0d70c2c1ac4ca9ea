"""Tests for contactjax.facefit, the batched variable-projection face fit.

References: ``jax.grad`` / ``jax.hessian`` of the projected cost written with the
library's own (independent, Gram-Schmidt) projection for the hand-written
derivatives; numpy ``lstsq`` for the linear parameters; scipy
``least_squares(method="lm")`` with tight tolerances on an independent numpy
model for the minimum; ``np.linalg.cond`` of ``jax.jacfwd`` for the condition
number; ``np.linalg.eigvalsh`` for the unrolled Jacobi eigenvalues.

Tolerances: derivatives agree to 1e-6 relative (both are exact; the difference is
rounding in sums of ~1e-8 quantities); the fitted cost may not be improved by
scipy by more than 1e-9 relative (scipy's own stopping noise is below that);
conditions numbers agree to 1e-6 relative below 1e5 (the Gram-matrix eigenvalues
lose accuracy as cond^2 eps).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import least_squares

import contactjax  # noqa: F401  (float64)
from contactjax import estimate as E
from contactjax import facefit as F

import helpers as H

SCIPY_TOL = dict(method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=5000)
M, PAD = 30, 4


def _truth(rng):
    n = H.random_unit(rng)
    while n[2] < 0.3:
        n = H.random_unit(rng)
    return n, rng.uniform(-0.1, 0.1), rng.uniform(0.008, 0.025), rng.uniform(0.06, 0.15)


@pytest.fixture(scope="module")
def windows():
    """8 noisy face windows (tilt 5-25 deg), each padded with masked garbage samples."""
    rng = np.random.default_rng(23)
    P, ROT, MASK, data, truths = [], [], [], [], []
    for _ in range(8):
        n, d, R, L = _truth(rng)
        p, rot = H.face_window(rng, n, d, R, L, m=M, tilt_deg=(5.0, 25.0), azimuth_span_deg=180.0,
                               noise=1e-5, tilt_cycles=2.5)
        P.append(np.concatenate([p, rng.uniform(-1, 1, (PAD, 3))]))
        ROT.append(np.concatenate([rot, np.array([H.random_rotation(rng) for _ in range(PAD)])]))
        MASK.append(np.r_[np.ones(M, bool), np.zeros(PAD, bool)])
        data.append((p, rot))
        truths.append((n, d, R, L))
    return np.array(P), np.array(ROT), np.array(MASK), data, truths


_fit = jax.jit(F.fit_face_batch)


@pytest.fixture(scope="module")
def fitted(windows):
    p, rot, mask, _, _ = windows
    return _fit(jnp.asarray(p), jnp.asarray(rot), jnp.asarray(mask))


def _lanes(p, rot, mask):
    """The solver's internal layout, as fit_face_batch builds it."""
    w = mask.T.astype(float)
    P = jnp.asarray(p).transpose(2, 1, 0)
    A = jnp.asarray(rot[..., 2]).transpose(2, 1, 0)
    pbar = jnp.sum(P * w, 1) / w.sum(0)
    P = jnp.where(w > 0, P - pbar[:, None], 0.0)
    A = jnp.where(w > 0, A, 0.0)
    return F._Data(P, A, jnp.asarray(w)), pbar


def test_linear_parameters_vs_lstsq(windows):
    p, rot, mask, data, truths = windows
    D, pbar = _lanes(p, rot, mask)
    rng = np.random.default_rng(1)
    n = np.array([H.random_unit(rng) * 0.1 + t[0] for t in truths])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    st = F._linear(D, jnp.asarray(n.T))
    for k, (pk, rk) in enumerate(data):
        na = rk[:, :, 2] @ n[k]
        X = np.column_stack([np.ones(M), np.sqrt(1 - na * na), -na])  # r = n.p - d - R s + L na
        sol, res, *_ = np.linalg.lstsq(X, pk @ n[k], rcond=None)
        d = float(st["d"][k] + n[k] @ np.asarray(pbar[:, k]))
        np.testing.assert_allclose([d, st["R"][k], st["L"][k]], sol, rtol=1e-7, atol=1e-12)
        assert 2 * float(st["f"][k]) == pytest.approx(float(res[0]), rel=1e-7)


def test_gradient_and_exact_hessian_vs_autodiff(windows):
    """Hand-written gradient and Schur-complement Hessian of the projected cost vs
    jax.grad / jax.hessian of estimate.face_projected_residuals (chart at n)."""
    p, rot, mask, data, truths = windows
    D, _ = _lanes(p, rot, mask)
    rng = np.random.default_rng(2)
    n = np.array([t[0] + rng.normal(scale=0.05, size=3) for t in truths])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    st = F._linear(D, jnp.asarray(n.T))
    md = F._newton_model(D, st)
    for k in range(len(data)):
        args = (jnp.asarray(n[k]), jnp.asarray(p[k]), jnp.asarray(rot[k]), jnp.asarray(mask[k]))

        def cost(b, args=args):
            return 0.5 * jnp.sum(E.face_projected_residuals(b, args) ** 2)

        g = np.asarray(jax.grad(cost)(jnp.zeros(2)))
        h = np.asarray(jax.hessian(cost)(jnp.zeros(2)))
        scale_g, scale_h = np.max(np.abs(g)), np.max(np.abs(h))
        np.testing.assert_allclose([md["g1"][k], md["g2"][k]], g, rtol=0, atol=1e-6 * scale_g)
        np.testing.assert_allclose(
            [md["h11"][k], md["h12"][k], md["h22"][k]], [h[0, 0], h[0, 1], h[1, 1]], rtol=0, atol=1e-6 * scale_h
        )


def test_fit_reaches_scipy_minimum_and_recovers_truth(windows, fitted):
    p, rot, mask, data, truths = windows
    out = fitted
    for k, ((pk, rk), (n, d, R, L)) in enumerate(zip(data, truths)):
        nf = np.asarray(out["n"][k])
        x = np.array([0.0, 0.0, float(out["d"][k]), float(out["R"][k]), float(out["L"][k])])
        res_fn, jac_fn = H.np_face_model(H.frame_with_z(nf), pk, rk)
        c0 = 0.5 * np.sum(res_fn(x) ** 2)
        assert c0 == pytest.approx(float(out["cost"][k]), rel=1e-8)
        ref = least_squares(res_fn, x, jac=jac_fn, **SCIPY_TOL)
        assert ref.cost >= c0 * (1 - 1e-9), k
        # and no lower than scipy from the truth
        res_t, jac_t = H.np_face_model(H.frame_with_z(n), pk, rk)
        ref_t = least_squares(res_t, np.array([0.0, 0.0, d, R, L]), jac=jac_t, **SCIPY_TOL)
        assert c0 <= ref_t.cost * (1 + 1e-9), k
        # near the truth (loose: a 30-sample window pins the normal to ~1 deg, R and L to a few %)
        assert np.rad2deg(np.arccos(np.clip(nf @ n, -1, 1))) < 3.0
        assert abs(float(out["R"][k]) / R - 1) < 0.1 and abs(float(out["L"][k]) / L - 1) < 0.1
        assert bool(out["converged"][k]) and bool(out["finite"][k])


def test_condition_number_vs_numpy(windows, fitted):
    p, rot, mask, data, truths = windows
    out = fitted
    jac = jax.jit(jax.jacfwd(E.face_residuals))
    for k in range(len(data)):
        th = jnp.array([0.0, 0.0, out["d"][k], out["R"][k], out["L"][k]])
        J = np.asarray(jac(th, (out["n"][k], jnp.asarray(p[k]), jnp.asarray(rot[k]), jnp.asarray(mask[k]))))
        ref = np.linalg.cond(J / np.linalg.norm(J, axis=0))
        assert ref < 1e5
        assert float(out["cond"][k]) == pytest.approx(ref, rel=1e-6)


def test_jacobi_eigenvalues_vs_numpy():
    rng = np.random.default_rng(4)
    g = rng.normal(size=(20, 5, 5))
    a = g @ np.swapaxes(g, 1, 2) + np.diag([1e-6, 0, 0, 0, 0])
    ev = F._jacobi_eig5([[jnp.asarray(a[:, i, j]) for j in range(5)] for i in range(5)])
    got = np.sort(np.stack([np.asarray(e) for e in ev], 1), axis=1)
    np.testing.assert_allclose(got, np.linalg.eigvalsh(a), rtol=1e-9, atol=1e-12 * np.abs(a).max())


def test_chunks_padding_and_masked_samples_do_not_change_results(windows, fitted):
    """lax.map chunks (with a padded last chunk) vs one call, and garbage in masked samples."""
    p, rot, mask, data, truths = windows
    args = (jnp.asarray(p), jnp.asarray(rot), jnp.asarray(mask))
    one = fitted
    chunked = jax.jit(lambda *a: F.fit_face_batch(*a, chunk=3))(*args)
    # the same arithmetic per lane, but XLA may fuse (and round) differently per shape: the
    # cost agrees to rounding, the parameters to rounding amplified by the window's conditioning
    np.testing.assert_allclose(np.asarray(chunked["cost"]), np.asarray(one["cost"]), rtol=1e-10)
    for key in ("d", "R", "L", "n"):
        np.testing.assert_allclose(np.asarray(chunked[key]), np.asarray(one[key]), rtol=1e-6, atol=1e-12)
    p2 = p.copy()
    p2[:, M:] = 1e3  # different garbage where masked
    other = _fit(jnp.asarray(p2), args[1], args[2])
    np.testing.assert_allclose(np.asarray(other["cost"]), np.asarray(one["cost"]), rtol=1e-10)


def test_odd_line_pad_against_enumeration():
    """The pad is the smallest that makes a row of lanes an odd number of whole 64-byte lines."""
    for itemsize in (4, 8):
        per_line = 64 // itemsize
        for lanes in range(1, 2100):
            ref = next(q for q in range(4 * per_line)
                       if (lanes + q) % per_line == 0 and ((lanes + q) // per_line) % 2 == 1)
            assert F._odd_line_pad(lanes, itemsize) == ref, (lanes, itemsize)
    assert F._odd_line_pad(1024, 8) == 8 and F._odd_line_pad(384, 8) == 8 and F._odd_line_pad(1032, 8) == 0


def test_newton_lane_padding_does_not_change_results(windows, fitted, monkeypatch):
    """Without the cache-line pad every window's fit is the same to rounding: the pad lanes are
    copies that are cropped, not mixed in. Its 8 windows x 8 starts (64 lanes, 8 lines) are
    padded to 72 lanes by default (a second, longer pad of 24 left the default run for CI
    time: each pad is a new program, ~25 s of compiling)."""
    p, rot, mask, _, _ = windows
    args = (jnp.asarray(p), jnp.asarray(rot), jnp.asarray(mask))
    assert F._odd_line_pad(8 * F.STARTS, 8) == 8
    monkeypatch.setattr(F, "_odd_line_pad", lambda lanes, itemsize: 0)
    other = jax.jit(lambda *a: F.fit_face_batch(*a))(*args)  # a new function: traced again
    np.testing.assert_allclose(np.asarray(other["cost"]), np.asarray(fitted["cost"]), rtol=1e-10)
    for key in ("d", "R", "L", "n"):
        np.testing.assert_allclose(np.asarray(other[key]), np.asarray(fitted[key]), rtol=1e-6, atol=1e-12)


def test_fit_face_windows_varpro_uses_the_batched_solver(windows, fitted):
    p, rot, mask, data, truths = windows
    win = E.Windows(p=jnp.asarray(p), rot=jnp.asarray(rot), mask=jnp.asarray(mask))
    fit, normals = E.fit_face_windows(win, method="varpro")
    out = fitted
    np.testing.assert_allclose(np.asarray(normals), np.asarray(out["n"]), atol=1e-14)
    np.testing.assert_allclose(np.asarray(fit.theta[:, 3]), np.asarray(out["R"]), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(fit.rms), np.sqrt(2 * np.asarray(out["cost"]) / (M - 5)), rtol=1e-12)
    # the single-window entry point agrees with the batch
    res, n1, rms1 = E.fit_face_window(win.p[0], win.rot[0], win.mask[0], method="varpro")
    np.testing.assert_allclose(np.asarray(n1), np.asarray(normals[0]), atol=1e-12)
