"""contactjax.facelm: the face model's LM with the windows in SIMD lanes.

References: numpy's J^T J / J^T r of the closed-form Jacobian, scipy's least_squares(lm) with
the independent NumPy face model of tests/helpers.py, and the lanes' independence of one another.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import least_squares

import contactjax  # noqa: F401  (float64)
from contactjax import estimate as E
from contactjax import facelm, lmlanes
from contactjax.geometry import normal_from_angles, tangent_basis
from contactjax.lm import CONVERGED, MAX_ITERATIONS

import helpers as H

N_LANES, M = 12, 30


def _windows(seed, n_lanes=N_LANES, m=M, noise=3e-5):
    """Face windows of random planes and pegs, some samples masked, and a start off each
    window's truth; returned as (W, ...) arrays plus the truths."""
    rng = np.random.default_rng(seed)
    ps, rots, masks, n0s, th0s, truths = [], [], [], [], [], []
    for _ in range(n_lanes):
        n = H.random_unit(rng)
        while n[2] < 0.3:
            n = H.random_unit(rng)
        d, R, L = rng.uniform(-0.1, 0.1), rng.uniform(0.008, 0.025), rng.uniform(0.06, 0.15)
        p, rot = H.face_window(rng, n, d, R, L, m=m, tilt_deg=(5.0, 30.0), azimuth_span_deg=360.0,
                               slide=0.02, tilt_cycles=2.5, noise=noise)
        mask = rng.random(m) > 0.15
        u, v = H.perp_basis(n)
        off = np.deg2rad(rng.uniform(0.5, 3.0))
        n0 = np.cos(off) * n + np.sin(off) * (u + v) / np.sqrt(2)
        th0 = np.array([0.0, 0.0, d + rng.normal(0, 1e-3), R * rng.uniform(0.8, 1.2), L * rng.uniform(0.9, 1.1)])
        ps.append(p), rots.append(rot), masks.append(mask), n0s.append(n0), th0s.append(th0)
        truths.append((n, d, R, L))
    return (np.stack(ps), np.stack(rots), np.stack(masks), np.stack(n0s), np.stack(th0s), truths)


def _lanes(x):
    return jnp.moveaxis(jnp.asarray(x), 0, -1)


def _run(th0, n0, p, rot, mask, max_iter=30):
    P, A = jax.vmap(E.face_soa)(jnp.asarray(p), jnp.asarray(rot))
    f = jax.jit(facelm.face_lm_lanes, static_argnames="max_iter")
    x, it, st = f(_lanes(th0), _lanes(n0), _lanes(P), _lanes(A), _lanes(mask), max_iter=max_iter)
    return np.asarray(x).T, np.asarray(it), np.asarray(st)


def test_normal_equations_are_numpys_of_the_jacobian():
    """Cost, J^T J and J^T r of every lane: numpy's products of face_jacobian_soa's rows and
    face_residuals_soa's values (masked rows zero) at several parameter vectors."""
    p, rot, mask, n0, th0, _ = _windows(3)
    rng = np.random.default_rng(4)
    theta = th0 + np.c_[rng.normal(0, 0.05, (N_LANES, 2)), np.zeros((N_LANES, 3))]
    P, A = jax.vmap(E.face_soa)(jnp.asarray(p), jnp.asarray(rot))
    e1, e2 = jax.vmap(tangent_basis)(jnp.asarray(n0))
    cost, a, g = jax.jit(facelm.face_normal_equations)(
        _lanes(theta), _lanes(e1), _lanes(e2), _lanes(n0), _lanes(P), _lanes(A), _lanes(mask))
    for w in range(N_LANES):
        args = (jnp.asarray(n0[w]), P[w], A[w], jnp.asarray(mask[w]))
        r = np.asarray(E.face_residuals_soa(jnp.asarray(theta[w]), args))
        J = np.asarray(E.face_jacobian_soa(jnp.asarray(theta[w]), args))
        assert np.all(J[~mask[w]] == 0) and np.all(r[~mask[w]] == 0)
        np.testing.assert_allclose(np.asarray(a[:, :, w]), J.T @ J, rtol=1e-12, atol=1e-14 * np.abs(J.T @ J).max())
        np.testing.assert_allclose(np.asarray(g[:, w]), J.T @ r, rtol=1e-10, atol=1e-12 * np.abs(J).max() * np.abs(r).max())
        assert float(cost[w]) == pytest.approx(0.5 * r @ r, rel=1e-12)


def test_lanes_reach_scipys_minimum():
    """Every lane converges to the minimum scipy's least_squares(method="lm") finds from the
    same start with the independent NumPy model (its own chart of the normal): the same cost and
    the same normal, R and L."""
    p, rot, mask, n0, th0, truths = _windows(5)
    x, it, st = _run(th0, n0, p, rot, mask)
    assert np.all(st == CONVERGED) and np.all(it < 30)
    for w in range(N_LANES):
        m = mask[w]
        Q = H.frame_with_z(n0[w])
        res_fn, jac_fn = H.np_face_model(Q, p[w][m], rot[w][m])
        ref = least_squares(res_fn, th0[w], jac=jac_fn, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
        n = np.asarray(normal_from_angles(jnp.asarray(x[w, :2]), jnp.asarray(n0[w])))
        a = rot[w][m][:, :, 2]
        na = a @ n
        r = (p[w][m] + x[w, 4] * a) @ n - x[w, 2] - x[w, 3] * np.sqrt(1 - na * na)
        assert 0.5 * r @ r == pytest.approx(ref.cost, rel=1e-7), w
        n_ref = Q @ H._chart(ref.x[:2])[0]
        assert np.rad2deg(np.arccos(np.clip(n_ref @ n, -1, 1))) < 1e-3, w
        np.testing.assert_allclose(x[w, 3:], ref.x[3:], rtol=1e-4)
        # and near the truth
        assert abs(x[w, 3] / truths[w][2] - 1) < 0.05 and abs(x[w, 4] / truths[w][3] - 1) < 0.05


def test_a_lane_does_not_depend_on_the_others():
    """Each lane's fit is the same in a block of 24, of 16 and of 8 (other windows, other
    orders): lanes never mix. To 1e-12, not bit for bit: the compiler may vectorise some block
    sizes otherwise (lmlanes.LANE_MULTIPLE); mixing lanes would differ by far more."""
    p, rot, mask, n0, th0, _ = _windows(9, n_lanes=24)
    x24, it24, st24 = _run(th0, n0, p, rot, mask)
    for sel in (list(range(8)), list(range(16, 24))[::-1] + list(range(8)), [5, 17, 2, 9, 23, 0, 11, 14]):
        x, it, st = _run(th0[sel], n0[sel], p[sel], rot[sel], mask[sel])
        np.testing.assert_allclose(x, x24[sel], rtol=1e-12, atol=1e-15)
        assert np.array_equal(st, st24[sel])


def test_windows_lm5_pads_to_whole_vectors():
    """fit_face_windows_lm5 pads its block to a multiple of LANE_MULTIPLE (here 3 windows to 8):
    a window fitted among 2, 3 and 12 gets the same fit to rounding (without the pad, lanes
    in the compiled loops' remainder differed by ~1e-10). (A block of one window is a
    degenerate vmap, whose start, the per-window code of before, rounds differently.)"""
    assert lmlanes.LANE_MULTIPLE == 8
    p, rot, mask, _, _, _ = _windows(21)
    fit = jax.jit(E.fit_face_windows_lm5)
    full, _, rms_full = fit(jnp.asarray(p), jnp.asarray(rot), jnp.asarray(mask))
    for sel in ([4, 0, 7], [11, 4], [4, 4]):
        res, _, rms = fit(jnp.asarray(p[sel]), jnp.asarray(rot[sel]), jnp.asarray(mask[sel]))
        np.testing.assert_allclose(np.asarray(res.x), np.asarray(full.x)[sel], rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(np.asarray(rms), np.asarray(rms_full)[sel], rtol=1e-12)


def test_max_iter_stops_every_lane():
    """With a budget of 2 iterations no lane runs more, and those it cuts short say so."""
    p, rot, mask, n0, th0, _ = _windows(11)
    x, it, st = _run(th0, n0, p, rot, mask, max_iter=2)
    assert np.all(it <= 2) and np.all((st == MAX_ITERATIONS) == (it == 2))
    assert np.all(np.isfinite(x))
    x0, it0, _ = _run(th0, n0, p, rot, mask, max_iter=0)
    assert np.array_equal(x0, th0) and np.all(it0 == 0)


def test_windows_lm5_is_vmap_of_the_window_fit():
    """fit_face_windows_lm5 (lanes) against vmap(fit_face_window_lm5) (one LM per window):
    the same starts and minima (cost to 1e-10, parameters to 1e-5 in the flat valley), the same
    statuses; a window whose tool axis does not turn is no fit on both paths."""
    p, rot, mask, _, _, _ = _windows(13, n_lanes=8)
    p, rot, mask = np.concatenate([p, p[:1]]), np.concatenate([rot, np.repeat(rot[:1, :1], M, axis=1)]), np.concatenate([mask, mask[:1]])
    args = (jnp.asarray(p), jnp.asarray(rot), jnp.asarray(mask))
    res, n0, rms = jax.jit(E.fit_face_windows_lm5)(*args)
    ref, n0r, rmsr = jax.jit(jax.vmap(E.fit_face_window_lm5))(*args)
    assert np.array_equal(np.asarray(n0), np.asarray(n0r))
    np.testing.assert_allclose(np.asarray(rms[:8]), np.asarray(rmsr[:8]), rtol=1e-10)
    np.testing.assert_allclose(np.asarray(res.x[:8]), np.asarray(ref.x[:8]), rtol=1e-5)
    assert np.array_equal(np.asarray(res.status), np.asarray(ref.status))
    assert float(rms[8]) == np.inf and float(rmsr[8]) == np.inf and float(res.cond[8]) == np.inf
    np.testing.assert_allclose(np.asarray(res.cond[:8]), np.asarray(ref.cond[:8]), rtol=1e-5)
