"""Tests for contactjax.lm (and the window fits of contactjax.estimate) against scipy.

Reference: ``scipy.optimize.least_squares(method="lm")`` (MINPACK's lmder) with
``xtol = ftol = gtol = 1e-15`` from the same start, given the Jacobian from
``jax.jacfwd`` of the same residual so that only the optimisers differ; for
the face windows an independent NumPy model with an analytic Jacobian and its
own normal parametrisation is used instead. Covariances are checked against
``s^2 (J^T J)^{-1}`` built in NumPy from scipy's Jacobian and against a
Monte-Carlo over noise realisations; condition numbers against
``np.linalg.cond``.

Tolerances. Where the minimum is well conditioned both solvers stop within
~1e-10 relative of it, so solutions are compared at 1e-6 relative and final
costs at 1e-8 relative (the cost is quadratic in the parameter error). For
zero-residual problems the costs are compared absolutely (both < 1e-20).
Powell's singular function has a singular Jacobian at its minimum and both
solvers converge only linearly there, so only ``|x| < 1e-3`` and a tiny cost
are required. The 25-sample face window is ill conditioned (smallest singular
value of J ~1e-3): see ``_compare_ill_conditioned`` for its looser parameter
tolerance. vmap vs loop: the same arithmetic per lane, 1e-12 relative.

Two regression tests pin fixed bugs: the condition number of a Jacobian with
fewer rows than columns, and a converged fit reported STALLED.
"""

from __future__ import annotations


import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import least_squares

import contactjax  # noqa: F401  (float64)
from contactjax import estimate as E
from contactjax.geometry import normal_from_angles, tangent_basis
from contactjax.lm import (
    CONVERGED,
    MAX_ITERATIONS,
    NONFINITE,
    STALLED,
    condition_number,
    gauss_newton_covariance,
    householder_r,
    jacobi_singular_values,
    levenberg_marquardt,
    solve_small,
    step_outcome,
)

import helpers as H

SCIPY_TOL = dict(method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)


def _solver(fn, **kw):
    return jax.jit(lambda x0, args: levenberg_marquardt(fn, x0, args, **kw))


def _scipy(fn, x0, args, max_nfev=None):
    f = jax.jit(fn)
    j = jax.jit(jax.jacfwd(fn))
    return least_squares(
        lambda x: np.asarray(f(x, args)),
        np.asarray(x0, float),
        jac=lambda x: np.asarray(j(x, args)),
        max_nfev=max_nfev,
        **SCIPY_TOL,
    )


def _compare(res, ref, x_rtol=1e-6, x_atol=0.0, cost_rtol=1e-8):
    x = np.asarray(res.x)
    np.testing.assert_allclose(x, ref.x, rtol=x_rtol, atol=x_atol)
    assert float(res.cost) == pytest.approx(ref.cost, rel=cost_rtol)
    # reported residuals/cost/jac are consistent with x
    np.testing.assert_allclose(0.5 * np.sum(np.asarray(res.residuals) ** 2), float(res.cost), rtol=1e-12)


# ---------------------------------------------------------------------------
# classic problems
# ---------------------------------------------------------------------------


def exp_residuals(x, args):
    t, y = args
    return x[0] * jnp.exp(-x[1] * t) + x[2] - y


def exp_data(rng, truth=(2.5, 1.3, 0.5), noise=0.01, m=30):
    t = np.linspace(0.0, 4.0, m)
    y = truth[0] * np.exp(-truth[1] * t) + truth[2] + noise * rng.normal(size=m)
    return jnp.asarray(t), jnp.asarray(y)


def rosenbrock(x, args):
    return jnp.stack([10.0 * (x[1] - x[0] ** 2), 1.0 - x[0]])


def circle_residuals(x, pts):
    return jnp.sqrt((pts[:, 0] - x[0]) ** 2 + (pts[:, 1] - x[1]) ** 2) - x[2]


def circle_data(rng, c=(1.0, -2.0), r=3.0, arc=1.5 * np.pi, m=40, noise=0.05):
    phi = rng.uniform(0.0, arc, size=m)
    pts = np.column_stack([c[0] + r * np.cos(phi), c[1] + r * np.sin(phi)])
    return jnp.asarray(pts + noise * rng.normal(size=pts.shape))


def powell_singular(x, args):
    return jnp.stack(
        [
            x[0] + 10.0 * x[1],
            np.sqrt(5.0) * (x[2] - x[3]),
            (x[1] - 2.0 * x[2]) ** 2,
            np.sqrt(10.0) * (x[0] - x[3]) ** 2,
        ]
    )


exp_solve = _solver(exp_residuals)
circle_solve = _solver(circle_residuals)


def test_exponential_fit_vs_scipy():
    rng = np.random.default_rng(0)
    args = exp_data(rng)
    x0 = np.array([1.0, 0.5, 0.0])
    res = exp_solve(x0, args)
    ref = _scipy(exp_residuals, x0, args)
    assert int(res.status) == CONVERGED
    _compare(res, ref)
    np.testing.assert_allclose(res.x, [2.5, 1.3, 0.5], atol=0.05)


def test_rosenbrock_vs_scipy():
    x0 = np.array([-1.2, 1.0])
    res = _solver(rosenbrock, max_iter=200)(x0, None)
    ref = _scipy(rosenbrock, x0, None)
    assert int(res.status) == CONVERGED
    np.testing.assert_allclose(res.x, [1.0, 1.0], rtol=1e-6)
    np.testing.assert_allclose(res.x, ref.x, rtol=1e-6)
    assert float(res.cost) < 1e-20 and ref.cost < 1e-20
    assert int(res.iterations) < 200


def test_circle_fit_vs_scipy():
    rng = np.random.default_rng(1)
    pts = circle_data(rng)
    x0 = np.array([0.0, 0.0, 1.0])
    res = circle_solve(x0, pts)
    ref = _scipy(circle_residuals, x0, pts)
    assert int(res.status) == CONVERGED
    _compare(res, ref)
    np.testing.assert_allclose(res.x, [1.0, -2.0, 3.0], atol=0.05)


def test_powell_singular_vs_scipy():
    x0 = np.array([3.0, -1.0, 0.0, 1.0])
    res = _solver(powell_singular, max_iter=200)(x0, None)
    ref = _scipy(powell_singular, x0, None)
    assert int(res.status) != NONFINITE
    assert np.all(np.abs(np.asarray(res.x)) < 1e-3)
    assert np.all(np.abs(ref.x) < 1e-3)
    # the absolute gtol (1e-14) stops the library at |x| ~ 1e-5, cost ~ 1e-20
    assert float(res.cost) < 1e-16 and ref.cost < 1e-16
    # singular at the solution
    assert float(res.cond) > 1e3


@pytest.mark.parametrize("free", [(True, False, True), (False, True, False), (True, True, True)])
def test_free_mask_fits_only_the_free_parameters(free):
    """``free`` holds the other parameters at the start: the fit equals LM on the free ones
    alone (same iterations, x to rounding) and scipy's fit of that reduced problem. A fourth,
    unused parameter held at 1e6 would stop the fit at its first step if the relative-step
    test counted held parameters."""
    rng = np.random.default_rng(4)
    args = exp_data(rng)
    x0 = np.array([1.0, 0.5, 0.2, 1e6])
    mask = np.array(free + (False,))
    idx = np.flatnonzero(mask)

    def exp4(x, a):
        return exp_residuals(x[:3], a)

    def reduced(x, a):
        return exp4(jnp.asarray(x0).at[idx].set(x), a)

    res = jax.jit(lambda x, a: levenberg_marquardt(exp4, x, a, free=jnp.asarray(mask)))(x0, args)
    sub = _solver(reduced)(x0[idx], args)
    ref = _scipy(reduced, x0[idx], args)
    x = np.asarray(res.x)
    np.testing.assert_array_equal(x[~mask], x0[~mask])
    assert int(res.status) == CONVERGED and int(res.iterations) == int(sub.iterations) > 3
    np.testing.assert_allclose(x[idx], np.asarray(sub.x), rtol=1e-13)
    np.testing.assert_allclose(x[idx], ref.x, rtol=1e-6)
    assert float(res.cost) == pytest.approx(ref.cost, rel=1e-8)
    assert np.all(np.asarray(res.jac)[:, ~mask] == 0.0)
    if all(free):  # a mask of the used parameters is the plain fit of them
        plain = exp_solve(x0[:3], args)
        np.testing.assert_array_equal(x[:3], np.asarray(plain.x))
        assert int(plain.iterations) == int(res.iterations)


def test_exact_start_returns_immediately():
    rng = np.random.default_rng(2)
    args = exp_data(rng, noise=0.0)
    res = exp_solve(np.array([2.5, 1.3, 0.5]), args)
    assert int(res.status) == CONVERGED
    assert int(res.iterations) <= 1
    np.testing.assert_allclose(res.x, [2.5, 1.3, 0.5], rtol=1e-12)


def test_the_start_is_evaluated_by_the_loops_own_first_pass():
    """The residuals and model at x0 come from the loop body's first pass (a zero step, taken,
    not counted), not from a copy of the residual and Jacobian code before the loop: the
    Jacobian is traced twice (loop body, solution), not three times, which is what makes the
    compiled program a third smaller. With no iteration budget the result is the start, its
    cost and residuals exactly those of x0; the first counted iteration is the first step."""
    traced = []

    def jac(x, a):
        traced.append(1)
        return jax.jacfwd(exp_residuals)(x, a)

    rng = np.random.default_rng(5)
    args = exp_data(rng)
    x0 = jnp.asarray([1.0, 0.5, 0.0])
    jax.make_jaxpr(lambda x: levenberg_marquardt(exp_residuals, x, args, jac=jac))(x0)
    assert len(traced) == 2
    r0 = np.asarray(exp_residuals(x0, args))
    res = jax.jit(lambda x: levenberg_marquardt(exp_residuals, x, args, max_iter=0))(x0)
    np.testing.assert_array_equal(np.asarray(res.x), np.asarray(x0))
    np.testing.assert_allclose(np.asarray(res.residuals), r0, rtol=1e-14, atol=1e-15)
    assert float(res.cost) == pytest.approx(0.5 * float(r0 @ r0), rel=1e-14)
    assert int(res.iterations) == 0 and int(res.status) == CONVERGED
    one = jax.jit(lambda x: levenberg_marquardt(exp_residuals, x, args, max_iter=1))(x0)
    assert int(one.iterations) == 1 and float(one.cost) < float(res.cost)


def test_max_iterations_status():
    x0 = np.array([-1.2, 1.0])
    res = _solver(rosenbrock, max_iter=3)(x0, None)
    assert int(res.status) == MAX_ITERATIONS
    assert int(res.iterations) == 3
    assert float(res.cost) < 0.5 * float(jnp.sum(rosenbrock(jnp.asarray(x0), None) ** 2))



def _outcome(cost, cost_new, pred, finite=True, small_step=False, grad=1.0, lam=1e-3, nu=2.0):
    out = step_outcome(*(jnp.asarray(v) for v in (cost, cost_new, pred, finite, small_step, grad, lam, nu)),
                       1e-10, 1e-10, np.finfo(np.float64).eps)
    return tuple(v.item() for v in out)


def test_step_outcome_follows_nielsens_rules():
    """`step_outcome` (the rules `levenberg_marquardt` and `lmlanes.lm_run` share), case by
    case against Nielsen's update written out by hand: gain ratio rho = actual / predicted
    decrease; accepted when rho > 1e-4, lam *= max(1/3, 1 - (2 rho - 1)^3) and nu = 2;
    rejected: lam *= nu, nu *= 2."""
    # a step that does what the model predicted (rho = 1): lam shrinks by 3
    acc, lam, nu, conv, stall = _outcome(10.0, 9.0, 1.0)
    assert (acc, conv, stall) == (True, False, False) and lam == pytest.approx(1e-3 / 3) and nu == 2.0
    # rho = 0.5: the factor 1 - 0^3 = 1 keeps lam
    acc, lam, nu, _, _ = _outcome(10.0, 9.5, 1.0, nu=8.0)
    assert acc and lam == pytest.approx(1e-3) and nu == 2.0
    # rho = 0.25: factor 1 - (-0.5)^3 = 1.125
    acc, lam, _, _, _ = _outcome(10.0, 9.75, 1.0)
    assert acc and lam == pytest.approx(1.125e-3)
    # the cost went up: rejected, lam grows by nu and nu doubles
    acc, lam, nu, conv, stall = _outcome(10.0, 11.0, 1.0, nu=4.0)
    assert (acc, conv, stall) == (False, False, False) and lam == pytest.approx(4e-3) and nu == 8.0
    # rho just above and below 1e-4
    assert _outcome(10.0, 10.0 - 2e-4, 1.0)[0] and not _outcome(10.0, 10.0 - 5e-5, 1.0)[0]
    # a non-finite trial point is never accepted, whatever its ratio
    assert not _outcome(10.0, 9.0, 1.0, finite=False)[0]
    # converged: an accepted step with a small relative decrease, a small step or a small gradient
    assert _outcome(10.0, 10.0 - 1e-10, 1e-10)[3]  # actual <= ftol * cost
    assert _outcome(10.0, 9.0, 1.0, small_step=True)[3]
    assert _outcome(10.0, 9.0, 1.0, grad=1e-11)[3]
    assert not _outcome(10.0, 9.0, 1.0, grad=1e-9)[3]
    # a rejected step whose predicted decrease is below the cost's rounding: at the minimum
    eps = np.finfo(np.float64).eps
    acc, _, _, conv, stall = _outcome(10.0, 10.0, 32 * eps * 10.0)
    assert (acc, conv, stall) == (False, True, False)
    # rejected, not lost in rounding: stalled once lam * nu passes 1e16, or on a small step
    assert _outcome(10.0, 11.0, 1.0, lam=1e15, nu=16.0)[4]
    assert not _outcome(10.0, 11.0, 1.0, lam=1e15, nu=8.0)[4]
    assert _outcome(10.0, 11.0, 1.0, small_step=True)[4]
    # elementwise over lanes, as lmlanes runs it: each lane its own decision
    out = step_outcome(jnp.array([10.0, 10.0]), jnp.array([9.0, 11.0]), jnp.array([1.0, 1.0]),
                       jnp.array([True, True]), jnp.array([False, False]), jnp.array([1.0, 1.0]),
                       jnp.array([1e-3, 1e-3]), jnp.array([2.0, 2.0]), 1e-10, 1e-10, eps)
    np.testing.assert_array_equal(out[0], [True, False])
    np.testing.assert_allclose(out[1], [1e-3 / 3, 2e-3])
    np.testing.assert_array_equal(out[2], [2.0, 4.0])
    # the first pass (the start evaluated, a zero step from a zero state): taken whatever the
    # ratio, the damping pair kept, converged only on the gradient, never stalled
    for grad, want in ((1.0, False), (1e-11, True)):
        out = step_outcome(*(jnp.asarray(v) for v in (0.0, 11.0, 0.0, True, True, grad, 1e15, 16.0)),
                           1e-10, 1e-10, eps, jnp.asarray(True))
        assert tuple(v.item() for v in out) == (True, 1e15, 16.0, want, False)


# ---------------------------------------------------------------------------
# the library's window problems
# ---------------------------------------------------------------------------

N_FACE = np.array([0.1, -0.2, 0.97]) / np.linalg.norm([0.1, -0.2, 0.97])
D_FACE, R_TRUE, L_TRUE = 0.05, 0.02, 0.1


def _face_args(seed, noise=5e-5, m=25, tilt=(5.0, 20.0), n_off_deg=2.0):
    rng = np.random.default_rng(seed)
    p, rot = H.face_window(
        rng, N_FACE, D_FACE, R_TRUE, L_TRUE, m=m, tilt_deg=tilt, noise=noise,
        azimuth_span_deg=360.0, slide=0.01,
    )
    # reference normal a little off the truth
    u, v = H.perp_basis(N_FACE)
    off = np.deg2rad(n_off_deg)
    n0 = np.cos(off) * N_FACE + np.sin(off) * (u + v) / np.sqrt(2)
    return p, rot, n0


def test_synthetic_face_window_is_on_the_plane():
    """The builder's lowest rim point (sampled) is on the plane: sanity of the fixture."""
    p, rot, _ = _face_args(3, noise=0.0)
    for k in range(p.shape[0]):
        g = H.brute_face_gap(p[k], rot[k], N_FACE, D_FACE, R_TRUE, L_TRUE)
        assert 0.0 <= g + 1e-13 <= R_TRUE * (1 - np.cos(np.pi / H.N_RIM)) + 1e-13
        t = np.rad2deg(H.tilt_angle_np(rot[k], N_FACE))
        assert 5.0 - 1e-9 <= t <= 20.0 + 1e-9


face_solve = _solver(E.face_residuals)
face_solve_closed_form = _solver(E.face_residuals, jac=E.face_jacobian)


@pytest.mark.parametrize("jac", ["jacfwd", "closed form"])
@pytest.mark.parametrize("seed", [4, 5, 6])
def test_face_residuals_vs_scipy(seed, jac):
    p, rot, n0 = _face_args(seed)
    mask = np.ones(p.shape[0], bool)
    args = (jnp.asarray(n0), jnp.asarray(p), jnp.asarray(rot), jnp.asarray(mask))
    rng = np.random.default_rng(seed + 100)
    x0 = np.array([0.0, 0.0, D_FACE + 1e-3, R_TRUE * 1.1, L_TRUE * 0.95]) + np.r_[
        rng.normal(0, 0.005, 2), 0, 0, 0
    ]
    res = (face_solve if jac == "jacfwd" else face_solve_closed_form)(x0, args)
    ref = _scipy(E.face_residuals, x0, args)
    assert int(res.status) == CONVERGED
    _compare_ill_conditioned(res, ref, E.face_residuals, args)
    # and near the truth (25 samples, 5e-5 m noise)
    n_hat = np.asarray(normal_from_angles(res.x[:2], jnp.asarray(n0)))
    assert np.rad2deg(np.arccos(min(1.0, n_hat @ N_FACE))) < 2.0


def test_face_jacobian_vs_central_differences():
    """estimate.face_jacobian (closed form) vs central differences of face_residuals
    (h = 1e-7 in each parameter), with masked rows and a reference normal off the plane's."""
    p, rot, n0 = _face_args(8)
    mask = np.ones(p.shape[0], bool)
    mask[::4] = False
    args = (jnp.asarray(n0), jnp.asarray(p), jnp.asarray(rot), jnp.asarray(mask))
    f = jax.jit(E.face_residuals)
    for theta in ([0.0, 0.0, D_FACE, R_TRUE, L_TRUE], [0.08, -0.05, D_FACE + 2e-3, 1.3 * R_TRUE, 0.8 * L_TRUE]):
        theta = np.asarray(theta)
        J = np.asarray(jax.jit(E.face_jacobian)(jnp.asarray(theta), args))
        fd = np.empty_like(J)
        h = 1e-7
        for k in range(5):
            e = np.zeros(5)
            e[k] = h
            fd[:, k] = (np.asarray(f(jnp.asarray(theta + e), args)) - np.asarray(f(jnp.asarray(theta - e), args))) / (2 * h)
        np.testing.assert_allclose(J, fd, rtol=0, atol=1e-8)
        assert np.all(J[~mask] == 0.0) and np.all(np.abs(J[mask, 2] + 1.0) == 0.0)


def test_face_soa_forms_equal_bit_for_bit():
    """face_residuals_soa / face_jacobian_soa (samples component-major, what the window fits and
    the growth run) give exactly face_residuals' / face_jacobian's values, under jit(vmap) over
    windows as the pipeline runs them, with masked rows; and the window fit (its LM with the
    windows in SIMD lanes, facelm) reaches the minimum of the per-window LM of face_residuals with
    face_jacobian from the same start: the same cost to rounding, the same status. (Its sums are
    taken in another order, so in the flat (R, L) valley the iterates, and where the LM stops, may
    differ at the ~1e-7 level; never by more than 1e-5 relative here.)"""
    rng = np.random.default_rng(12)
    ps, rots = [], []
    for _ in range(16):
        p, rot, n0 = _face_args(int(rng.integers(100)))
        ps.append(p)
        rots.append(rot)
    p, rot = jnp.asarray(np.stack(ps)), jnp.asarray(np.stack(rots))
    mask = jnp.asarray(rng.random(p.shape[:2]) > 0.2)
    n0s = jnp.asarray(np.repeat(n0[None], 16, 0))
    theta = jnp.asarray([0.03, -0.02, D_FACE, R_TRUE, L_TRUE]) + 0.01 * jnp.asarray(rng.standard_normal((16, 5)))

    def both(th, n, p, rot, m):
        P, A = E.face_soa(p, rot)
        soa = (n, P, A, m)
        aos = (n, p, rot, m)
        return (E.face_residuals(th, aos), E.face_residuals_soa(th, soa), E.face_jacobian(th, aos),
                E.face_jacobian_soa(th, soa))

    r, r_soa, J, J_soa = jax.jit(jax.vmap(both))(theta, n0s, p, rot, mask)
    assert np.array_equal(np.asarray(r), np.asarray(r_soa)) and np.array_equal(np.asarray(J), np.asarray(J_soa))
    fit, _ = E.fit_face_windows(E.Windows(p=p, rot=rot, mask=mask), max_iter=30)
    ref = jax.jit(jax.vmap(lambda th, n, p, rot, m: levenberg_marquardt(
        E.face_residuals, th, (n, p, rot, m), max_iter=30, jac=E.face_jacobian)))
    # the fit's start: the best of the cone normals, (d, R, L) solved for it
    def start(p, rot, m):
        a = jnp.sum(rot[:, :, 2] * m[:, None], axis=0)
        cands = E._cone_normals(-a / jnp.linalg.norm(a))
        th, sse = jax.vmap(lambda n: E.face_linear_init(n, p, rot, m))(cands)
        k = jnp.argmin(jnp.where(jnp.isfinite(sse), sse, jnp.inf))
        return th[k], cands[k]

    th0, nref = jax.jit(jax.vmap(start))(p, rot, mask)
    res = ref(th0, nref, p, rot, mask)
    rms_ref = np.sqrt(2 * np.asarray(res.cost) / (np.sum(np.asarray(mask), axis=1) - 5))
    np.testing.assert_allclose(np.asarray(fit.rms), rms_ref, rtol=1e-10)
    np.testing.assert_allclose(np.asarray(fit.theta), np.asarray(res.x), rtol=1e-5, atol=0)
    assert np.array_equal(np.asarray(fit.status), np.asarray(res.status))
    assert np.all(np.asarray(fit.iterations) <= 30) and np.all(np.asarray(fit.iterations) >= 5)


def test_face_jacobian_peg_along_the_normal():
    """At s = sqrt(1 - (n.a)^2) = 0 (peg exactly along the normal; no derivative exists) the
    closed form takes safe_sqrt's zero gradient, as jacfwd does: finite, equal to jacfwd's rows."""
    n0 = np.array([0.0, 0.0, 1.0])
    # the second sample tilted 10 deg, for contrast (its u / s term is not zero)
    rot = np.stack([np.diag([1.0, -1.0, -1.0]), H.tilted_rotation(n0, np.deg2rad(10.0), 0.5)])
    p = np.array([[0.01, 0.02, 0.3], [-0.02, 0.01, 0.31]])
    args = (jnp.asarray(n0), jnp.asarray(p), jnp.asarray(rot), jnp.ones(2, bool))
    theta = jnp.asarray([0.0, 0.0, 0.1, 0.005, 0.12])
    J = np.asarray(E.face_jacobian(theta, args))
    ref = np.asarray(jax.jacfwd(E.face_residuals)(theta, args))
    assert np.all(np.isfinite(J))
    np.testing.assert_allclose(J, ref, rtol=0, atol=1e-15)
    # d r / d beta_k = (p + L a) . e_k there: a = -z, e_k in the plane, so p's x and y
    np.testing.assert_allclose(np.abs(J[0, :2]), np.abs(p[0, :2]), rtol=0, atol=1e-15)
    assert J[0, 3] == 0.0 and J[0, 4] == -1.0


def _compare_ill_conditioned(res, ref, fn, args):
    """Agreement for the face problem, whose minimum is flat along one direction.

    With 25 samples at 5-20 deg the smallest singular value of J is ~1e-3
    (L, d and the normal are strongly coupled): moving 5e-8 along that
    direction changes the cost (~2e-8 m^2) by ~1e-21, below what a cost-based
    stopping test at ftol ~1e-12 (or scipy's xtol) can resolve. Both solvers
    stop within ~1e-7 of each other in beta, which is 1e-5 of the statistical
    uncertainty. So: costs to 1e-8 relative, the fitted residual vectors to
    1e-5 of their norm (|J dx| << |r|) and parameters to 1e-4 relative.
    """
    x = np.asarray(res.x)
    assert float(res.cost) == pytest.approx(ref.cost, rel=1e-8)
    J = np.asarray(jax.jacfwd(fn)(jnp.asarray(ref.x), args))[: ref.fun.shape[0]]
    assert np.linalg.norm(J @ (x - ref.x)) < 1e-5 * np.linalg.norm(ref.fun)
    np.testing.assert_allclose(x, ref.x, rtol=1e-4, atol=1e-6)
    r_lib = np.asarray(fn(jnp.asarray(x), args))[: ref.fun.shape[0]]
    np.testing.assert_allclose(r_lib, ref.fun, atol=1e-5 * np.linalg.norm(ref.fun))


def test_face_residuals_mask_zeroes_samples():
    p, rot, n0 = _face_args(7)
    mask = np.ones(p.shape[0], bool)
    mask[-5:] = False
    p_bad = p.copy()
    p_bad[-5:] += 1.0  # garbage where masked
    args = (jnp.asarray(n0), jnp.asarray(p_bad), jnp.asarray(rot), jnp.asarray(mask))
    x0 = np.array([0.0, 0.0, D_FACE, R_TRUE, L_TRUE])
    r = np.asarray(E.face_residuals(jnp.asarray(x0), args))
    assert np.all(r[-5:] == 0.0)
    res = face_solve(x0, args)
    args_ref = (jnp.asarray(n0), jnp.asarray(p[:-5]), jnp.asarray(rot[:-5]), jnp.ones(p.shape[0] - 5, bool))
    ref = _scipy(E.face_residuals, x0, args_ref)
    _compare_ill_conditioned(res, ref, E.face_residuals, args_ref)


def _geom():
    return E.PegPlane(
        n=jnp.asarray(N_FACE), d=jnp.asarray(D_FACE), R=jnp.asarray(R_TRUE), L=jnp.asarray(L_TRUE)
    )


def _hole_centre_np(cu, cv):
    e1, e2 = (np.asarray(x) for x in tangent_basis(jnp.asarray(N_FACE)))
    return D_FACE * N_FACE + cu * e1 + cv * e2


wall_solve = _solver(E.wall_residuals)
inserted_solve = _solver(E.inserted_residuals)


@pytest.mark.parametrize("seed", [8, 9])
def test_wall_residuals_vs_scipy(seed):
    rng = np.random.default_rng(seed)
    cu, cv, Rh = 0.013, -0.007, 1.02 * R_TRUE
    c = _hole_centre_np(cu, cv)
    p, rot = H.wall_window(rng, N_FACE, c, R_TRUE, L_TRUE, Rh, noise=2e-5)
    # noise-free version of the fixture: residual exactly zero at the truth
    p0, rot0 = H.wall_window(np.random.default_rng(seed), N_FACE, c, R_TRUE, L_TRUE, Rh)
    mask = jnp.ones(p.shape[0], bool)
    r0 = np.asarray(E.wall_residuals(jnp.array([cu, cv, Rh]), (_geom(), jnp.asarray(p0), jnp.asarray(rot0), mask)))
    np.testing.assert_allclose(r0, 0.0, atol=1e-13)
    args = (_geom(), jnp.asarray(p), jnp.asarray(rot), mask)
    x0 = np.array([cu + 2e-3, cv - 1e-3, R_TRUE / 0.97])
    res = wall_solve(x0, args)
    ref = _scipy(E.wall_residuals, x0, args)
    assert int(res.status) == CONVERGED
    _compare(res, ref)
    np.testing.assert_allclose(res.x, [cu, cv, Rh], atol=2e-4)


def test_inserted_residuals_vs_scipy():
    rng = np.random.default_rng(10)
    cu, cv = -0.004, 0.009
    c = _hole_centre_np(cu, cv)
    p, rot = H.inserted_window(rng, N_FACE, c, L_TRUE, offset=(0.0, 0.0), noise=2e-5)
    args = (_geom(), jnp.asarray(p), jnp.asarray(rot), jnp.ones(p.shape[0], bool))
    x0 = np.array([0.0, 0.0])
    res = inserted_solve(x0, args)
    ref = _scipy(E.inserted_residuals, x0, args)
    assert int(res.status) == CONVERGED
    _compare(res, ref)
    np.testing.assert_allclose(res.x, [cu, cv], atol=2e-5)
    # linear least squares in (cu, cv): the answer is the mean lateral position of b
    e1, e2 = (np.asarray(x) for x in tangent_basis(jnp.asarray(N_FACE)))
    b = p + L_TRUE * rot[:, :, 2]
    np.testing.assert_allclose(res.x, [np.mean(b @ e1), np.mean(b @ e2)], rtol=1e-9, atol=1e-12)


def _hole_data(seed):
    """A tilted-entry window and an inserted window (noisy), two samples masked, hole
    parameters ``theta = [cu, cv, Rh]`` near the truth, and the windows' in-plane coordinates:
    ``(p3, rot3, p4, rot4, mask, mask4, theta, qa, qb)``."""
    rng = np.random.default_rng(seed)
    cu, cv, Rh = 0.013, -0.007, 1.02 * R_TRUE
    c = _hole_centre_np(cu, cv)
    p3, rot3 = H.wall_window(rng, N_FACE, c, R_TRUE, L_TRUE, Rh, noise=2e-5)
    p4, rot4 = H.inserted_window(rng, N_FACE, c, L_TRUE, offset=(3e-4, -2e-4), noise=2e-5)
    mask = np.ones(p3.shape[0], bool)
    mask[[2, 7]] = False
    p3, rot3, p4, rot4, mask = (jnp.asarray(x) for x in (p3, rot3, p4, rot4, mask))
    qa, _ = E.hole_plane_coords(_geom(), p3, rot3)
    _, qb = E.hole_plane_coords(_geom(), p4, rot4)
    theta = np.array([cu + 4e-4, cv - 3e-4, 1.01 * Rh])
    return p3, rot3, p4, rot4, mask, mask[: p4.shape[0]], theta, qa, qb


@pytest.mark.parametrize("seed", [21, 22])
def test_hole_plane_coords_give_the_3d_hole_models(seed):
    # the circle / in-plane forms the window fits use are the 3-D models (closed-form
    # penetration functions of contacts.py) evaluated once per sample
    p3, rot3, p4, rot4, mask, m4, theta, qa, qb = _hole_data(seed)
    g = _geom()
    np.testing.assert_allclose(
        E.wall_circle_residuals(jnp.asarray(theta), (qa, mask)),
        E.wall_residuals(jnp.asarray(theta), (g, p3, rot3, mask)), rtol=0, atol=1e-15,
    )
    np.testing.assert_allclose(
        E.inserted_plane_residuals(jnp.asarray(theta[:2]), (qb, m4)),
        E.inserted_residuals(jnp.asarray(theta[:2]), (g, p4, rot4, m4)), rtol=0, atol=1e-15,
    )


@pytest.mark.parametrize("seed", [21, 22])
def test_hole_jacobians_vs_central_differences(seed):
    p3, rot3, p4, rot4, mask, m4, theta, qa, qb = _hole_data(seed)
    g = _geom()
    cases = [
        (E.wall_circle_jacobian, E.wall_residuals, theta, (qa, mask), (g, p3, rot3, mask)),
        (E.inserted_plane_jacobian, E.inserted_residuals, theta[:2], (qb, m4), (g, p4, rot4, m4)),
    ]
    for jac, fn3d, th, args, args3d in cases:
        J = np.asarray(jac(jnp.asarray(th), args))
        h = 1e-7
        fd = np.stack(
            [(np.asarray(fn3d(jnp.asarray(th + h * e), args3d)) - np.asarray(fn3d(jnp.asarray(th - h * e), args3d)))
             / (2 * h) for e in np.eye(th.size)], axis=1,
        )
        np.testing.assert_allclose(J, fd, rtol=0, atol=1e-8)
        assert np.all(J[~np.repeat(np.asarray(args[1]), J.shape[0] // args[1].shape[0])] == 0.0)


def test_wall_circle_jacobian_on_the_axis():
    # a rim point exactly on the hole axis: the radial distance has no gradient there;
    # the closed form takes safe_sqrt's zero, as jacfwd of the 3-D model does
    p3, rot3, _, _, mask, _, theta, qa, _ = _hole_data(21)
    th = jnp.asarray(np.concatenate([np.asarray(qa[4]), [theta[2]]]))
    J = np.asarray(E.wall_circle_jacobian(th, (qa, mask)))
    ref = np.asarray(jax.jacfwd(E.wall_residuals)(th, (_geom(), p3, rot3, mask)))
    assert np.all(np.isfinite(J)) and np.all(J[4] == [0.0, 0.0, -1.0])
    ok = np.arange(qa.shape[0]) != 4
    np.testing.assert_allclose(J[ok], ref[ok], rtol=0, atol=1e-9)


@pytest.mark.parametrize("seed", [8, 9])
def test_fit_hole_windows_vs_scipy(seed):
    # the pipeline's window fits (circle form, closed-form Jacobians) against scipy's LM
    # on the 3-D models from the same starts
    rng = np.random.default_rng(seed)
    cu, cv, Rh = 0.013, -0.007, 1.02 * R_TRUE
    c = _hole_centre_np(cu, cv)
    p3, rot3 = H.wall_window(rng, N_FACE, c, R_TRUE, L_TRUE, Rh, noise=2e-5)
    p4, rot4 = H.inserted_window(rng, N_FACE, c, L_TRUE, offset=(0.0, 0.0), noise=2e-5, m=p3.shape[0])
    win = E.Windows(p=jnp.asarray(np.stack([p3, p4])), rot=jnp.asarray(np.stack([rot3, rot4])),
                    mask=jnp.ones((2, p3.shape[0]), bool))
    f3, f4 = E.fit_hole_windows(win, _geom(), rh_ratio=0.97, max_iter=50)
    for w, (p, rot) in enumerate([(p3, rot3), (p4, rot4)]):
        args = (_geom(), jnp.asarray(p), jnp.asarray(rot), jnp.ones(p.shape[0], bool))
        b = p + L_TRUE * rot[:, :, 2]
        e1, e2 = (np.asarray(x) for x in tangent_basis(jnp.asarray(N_FACE)))
        x0 = np.array([np.mean(b @ e1), np.mean(b @ e2)])
        ref3 = _scipy(E.wall_residuals, np.append(x0, R_TRUE / 0.97), args)
        ref4 = _scipy(E.inserted_residuals, x0, args)
        if w == 0:  # the tilted-entry window: the wall model's minimum is well conditioned
            assert int(f3.status[w]) == CONVERGED
            np.testing.assert_allclose(f3.theta[w], ref3.x, rtol=1e-6)
            np.testing.assert_allclose(float(f3.rms[w]), np.sqrt(2 * ref3.cost / (p.shape[0] - 3)), rtol=1e-6)
        np.testing.assert_allclose(f4.theta[w], ref4.x, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(float(f4.rms[w]), np.sqrt(2 * ref4.cost / (2 * p.shape[0] - 2)), rtol=1e-6)
        assert float(f4.cond[w]) == pytest.approx(1.0)
    assert np.all(np.asarray(f4.status) == CONVERGED)


def test_inserted_window_fit_closed_form_edge_cases():
    # model 4 is solved in closed form (the masked mean of the bottom centres' plane
    # coordinates): one sample gives that sample's coordinates and a condition number of 1;
    # no sample gives zero columns (cond inf), as the LM's SVD did, and never NaN
    rng = np.random.default_rng(3)
    c = _hole_centre_np(0.004, 0.002)
    p4, rot4 = H.inserted_window(rng, N_FACE, c, L_TRUE, offset=(0.001, -0.002), noise=2e-5, m=9)
    one = np.zeros(9, bool)
    one[4] = True
    win = E.Windows(p=jnp.asarray(np.stack([p4, p4])), rot=jnp.asarray(np.stack([rot4, rot4])),
                    mask=jnp.asarray(np.stack([one, np.zeros(9, bool)])))
    _, f4 = E.fit_hole_windows(win, _geom())
    e1, e2 = (np.asarray(x) for x in tangent_basis(jnp.asarray(N_FACE)))
    b = p4[4] + L_TRUE * rot4[4, :, 2]
    np.testing.assert_allclose(f4.theta[0], [b @ e1, b @ e2], rtol=0, atol=1e-15)
    assert float(f4.cond[0]) == 1.0 and float(f4.rms[0]) == 0.0
    assert np.isinf(float(f4.cond[1])) and np.all(np.asarray(f4.theta[1]) == 0.0)
    assert np.all(np.asarray(f4.status) == CONVERGED) and np.all(np.asarray(f4.iterations) == 0)


# ---------------------------------------------------------------------------
# batching
# ---------------------------------------------------------------------------


def test_vmap_batch_of_64_equals_loop_and_scipy():
    rng = np.random.default_rng(11)
    B = 64
    ts, ys, x0s = [], [], []
    for _ in range(B):
        truth = (rng.uniform(1.0, 4.0), rng.uniform(0.5, 2.0), rng.uniform(-1.0, 1.0))
        t, y = exp_data(rng, truth=truth, noise=rng.uniform(0.002, 0.05))
        ts.append(t)
        ys.append(y)
        x0s.append(np.array(truth) * rng.uniform(0.5, 1.5, size=3) + rng.normal(0, 0.1, size=3))
    T, Y, X0 = jnp.stack(ts), jnp.stack(ys), jnp.asarray(np.array(x0s))
    batched = jax.jit(jax.vmap(lambda x0, t, y: levenberg_marquardt(exp_residuals, x0, (t, y))))(X0, T, Y)
    its = np.asarray(batched.iterations)
    assert its.min() < its.max()  # lanes really stop at different iterations
    for i in range(B):
        single = exp_solve(X0[i], (T[i], Y[i]))
        np.testing.assert_allclose(batched.x[i], single.x, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(float(batched.cost[i]), float(single.cost), rtol=1e-12)
        assert int(batched.iterations[i]) == int(single.iterations)
        assert int(batched.status[i]) == int(single.status) == CONVERGED
        ref = _scipy(exp_residuals, X0[i], (T[i], Y[i]))
        _compare(single, ref)


# ---------------------------------------------------------------------------
# condition number and covariance
# ---------------------------------------------------------------------------


def test_condition_number_vs_numpy():
    rng = np.random.default_rng(12)
    for _ in range(20):
        J = rng.normal(size=(30, 5)) * 10.0 ** rng.uniform(-6, 3, size=5)
        Js = J / np.linalg.norm(J, axis=0)
        assert float(condition_number(jnp.asarray(J))) == pytest.approx(np.linalg.cond(Js), rel=1e-9)
    # invariance to column scaling
    J = rng.normal(size=(10, 3))
    c1 = float(condition_number(jnp.asarray(J)))
    c2 = float(condition_number(jnp.asarray(J * np.array([1e-8, 1.0, 1e6]))))
    assert c1 == pytest.approx(c2, rel=1e-9)
    # nearly collinear but full rank: large and finite
    J = rng.normal(size=(20, 3))
    J[:, 2] = J[:, 0] + 1e-6 * rng.normal(size=20)
    c = float(condition_number(jnp.asarray(J)))
    assert np.isfinite(c) and c == pytest.approx(np.linalg.cond(J / np.linalg.norm(J, axis=0)), rel=1e-6)


def test_jacobi_singular_values_vs_lapack_across_conditioning():
    """The window path of condition_number (Householder R, then one-sided Jacobi) against
    numpy's LAPACK SVD, on matrices of known singular values with cond 1 .. 1e12 and
    column scales 1e-1 .. 1e1, under jit(vmap) as the window fits run it. Both are
    backward stable, so cond agrees to a few eps * cond; singular values to eps * s_max.
    Fails with too few sweeps (4 sweeps are off by up to ~1e-9) or a wrong rotation."""
    rng = np.random.default_rng(21)
    for m, p in ((21, 5), (6, 5), (12, 3), (5, 5), (9, 1), (30, 8)):
        mats, refs = [], []
        for logk in np.linspace(0, 12, 13):
            u, _ = np.linalg.qr(rng.standard_normal((m, p)))
            v, _ = np.linalg.qr(rng.standard_normal((p, p)))
            a = (u * np.geomspace(1, 10.0 ** -logk, p)) @ v.T * rng.uniform(0.1, 10, p)
            mats.append(a)
            refs.append(a / np.linalg.norm(a, axis=0))
        ref = np.array([np.linalg.cond(r) for r in refs])
        got = np.asarray(jax.jit(jax.vmap(condition_number))(jnp.asarray(np.stack(mats))))
        assert np.all(np.abs(got / ref - 1) <= 16 * np.finfo(float).eps * ref), (m, p, got / ref - 1)
        sv = np.sort(np.asarray(jax.vmap(jacobi_singular_values)(jnp.asarray(np.stack(refs)))), axis=1)[:, ::-1]
        sv_ref = np.stack([np.linalg.svd(r, compute_uv=False) for r in refs])
        np.testing.assert_allclose(sv, sv_ref, rtol=0, atol=16 * np.finfo(float).eps * np.sqrt(p))
        # the triangular factor: a's Gram matrix, and zeros below the diagonal
        r = np.asarray(householder_r(jnp.asarray(mats[3]))) if m >= p else None
        if r is not None:
            np.testing.assert_allclose(r.T @ r, mats[3].T @ mats[3], rtol=1e-12, atol=1e-12 * np.abs(mats[3]).max() ** 2)
            assert np.abs(np.tril(r, -1)).max() < 1e-14
    # the sweeps do the work: two leave the columns far from orthogonal
    a = rng.standard_normal((21, 5))
    a /= np.linalg.norm(a, axis=0)
    few = np.sort(np.asarray(jacobi_singular_values(jnp.asarray(a), 2)))[::-1]
    assert np.max(np.abs(few - np.linalg.svd(a, compute_uv=False))) > 1e-6


def test_condition_number_edge_cases_on_each_path():
    """inf for a zero column, a rank-deficient matrix, a NaN entry, fewer rows than columns,
    under vmap (the window path); numpy's value on the QR (> 512 rows) and the plain SVD
    (> 8 columns) paths."""
    rng = np.random.default_rng(22)
    good = rng.normal(size=(12, 4))
    zero = good.copy()
    zero[:, 1] = 0.0
    dep = good.copy()
    dep[:, 3] = 2.0 * dep[:, 0] - 0.5 * dep[:, 2]
    nan = good.copy()
    nan[4, 2] = np.nan
    got = np.asarray(jax.vmap(condition_number)(jnp.asarray(np.stack([good, zero, dep, nan]))))
    assert got[0] == pytest.approx(np.linalg.cond(good / np.linalg.norm(good, axis=0)), rel=1e-12)
    assert np.all(got[1:] == np.inf)
    assert np.all(np.asarray(jax.vmap(condition_number)(jnp.asarray(rng.normal(size=(3, 2, 4))))) == np.inf)
    for shape in ((2, 700, 4), (2, 30, 10)):
        mats = rng.normal(size=shape) * 10.0 ** rng.uniform(-3, 3, size=shape[2])
        ref = [np.linalg.cond(a / np.linalg.norm(a, axis=0)) for a in mats]
        np.testing.assert_allclose(np.asarray(jax.vmap(condition_number)(jnp.asarray(mats))), ref, rtol=1e-12)


def test_condition_number_rank_deficient_is_inf():
    rng = np.random.default_rng(13)
    J = rng.normal(size=(20, 4))
    J[:, 3] = 2.0 * J[:, 0] - 0.5 * J[:, 1]
    assert float(condition_number(jnp.asarray(J))) == np.inf
    J2 = rng.normal(size=(20, 3))
    J2[:, 1] = 0.0  # zero column
    assert float(condition_number(jnp.asarray(J2))) == np.inf
    J3 = np.tile(rng.normal(size=(20, 1)), (1, 3)) * np.array([1.0, 3.0, -7.0])
    assert float(condition_number(jnp.asarray(J3))) == np.inf


# regression: condition_number of an (M < P) Jacobian used to be finite
def test_condition_number_fewer_rows_than_columns_is_inf():
    rng = np.random.default_rng(13)
    J = rng.normal(size=(2, 3))
    assert float(condition_number(jnp.asarray(J))) == np.inf


def test_result_cond_and_jac_at_solution():
    rng = np.random.default_rng(14)
    pts = circle_data(rng)
    res = circle_solve(np.array([0.0, 0.0, 1.0]), pts)
    J = np.asarray(jax.jacfwd(circle_residuals)(res.x, pts))
    np.testing.assert_allclose(np.asarray(res.jac), J, rtol=1e-10, atol=1e-12)
    assert float(res.cond) == pytest.approx(np.linalg.cond(J / np.linalg.norm(J, axis=0)), rel=1e-9)


def test_gauss_newton_covariance_vs_numpy():
    rng = np.random.default_rng(15)
    pts = circle_data(rng)
    x0 = np.array([0.0, 0.0, 1.0])
    res = circle_solve(x0, pts)
    ref = _scipy(circle_residuals, x0, pts)
    m, P = pts.shape[0], 3
    s2 = 2.0 * ref.cost / (m - P)
    cov_ref = s2 * np.linalg.inv(ref.jac.T @ ref.jac)
    cov, s = gauss_newton_covariance(res, m)
    np.testing.assert_allclose(np.asarray(cov), cov_ref, rtol=1e-6)
    assert float(s) == pytest.approx(np.sqrt(s2), rel=1e-8)
    # masked residuals: n_active counts only the live ones
    cov2, s_2 = gauss_newton_covariance(res, m - 10)
    assert float(s_2) == pytest.approx(np.sqrt(2.0 * ref.cost / (m - 10 - P)), rel=1e-8)


def test_gauss_newton_covariance_vs_monte_carlo():
    """Spread of 400 fits over noise realisations vs the GN covariance (diagonal within 20 %)."""
    rng = np.random.default_rng(16)
    m, K, noise = 40, 400, 0.05
    phi = rng.uniform(0.0, 1.5 * np.pi, size=m)
    clean = np.column_stack([1.0 + 3.0 * np.cos(phi), -2.0 + 3.0 * np.sin(phi)])
    batch = jnp.asarray(clean[None] + noise * rng.normal(size=(K, m, 2)))
    fits = jax.jit(jax.vmap(lambda pts: levenberg_marquardt(circle_residuals, jnp.array([0.5, -1.5, 2.5]), pts)))(
        batch
    )
    st = np.asarray(fits.status)
    # see test_converged_circle_fit_not_reported_stalled: ~2 % of these lanes are
    # reported STALLED at the minimum; all must at least be finite and at the minimum
    assert np.all((st == CONVERGED) | (st == STALLED))
    assert np.mean(st == CONVERGED) > 0.9
    for k in np.where(st != CONVERGED)[0][:3]:
        ref = _scipy(circle_residuals, np.array([0.5, -1.5, 2.5]), batch[k])
        np.testing.assert_allclose(fits.x[k], ref.x, rtol=1e-8)
    xs = np.asarray(fits.x)
    emp = np.cov(xs.T)
    covs, ss = jax.vmap(lambda r: gauss_newton_covariance(r, m))(fits)
    gn = np.mean(np.asarray(covs), axis=0)
    # sampling error of a variance from 400 draws ~ sqrt(2/400) = 7 %
    np.testing.assert_allclose(np.diag(emp), np.diag(gn), rtol=0.2)
    assert np.mean(np.asarray(ss)) == pytest.approx(noise, rel=0.05)


def _stalled_circle_case():
    # lane 104 of the Monte-Carlo batch above (same seed and construction)
    rng = np.random.default_rng(16)
    m, K = 40, 400
    phi = rng.uniform(0.0, 1.5 * np.pi, size=m)
    clean = np.column_stack([1.0 + 3.0 * np.cos(phi), -2.0 + 3.0 * np.sin(phi)])
    batch = clean[None] + 0.05 * rng.normal(size=(K, m, 2))
    return jnp.asarray(batch[104]), np.array([0.5, -1.5, 2.5])


def test_stalled_circle_case_is_at_the_minimum():
    """The lane below does reach scipy's minimum (so STALLED is a mislabel, not a failure)."""
    pts, x0 = _stalled_circle_case()
    res = circle_solve(x0, pts)
    ref = _scipy(circle_residuals, x0, pts)
    _compare(res, ref, x_rtol=1e-9)
    assert float(res.cost) <= ref.cost * (1 + 1e-14)


# regression: a converged circle fit used to be reported STALLED (rejected step lost in rounding)
def test_converged_circle_fit_not_reported_stalled():
    pts, x0 = _stalled_circle_case()
    res = circle_solve(x0, pts)
    assert int(res.status) == CONVERGED


# ---------------------------------------------------------------------------
# NaN safety
# ---------------------------------------------------------------------------


def sqrt_problem(x, args):
    return jnp.stack([jnp.sqrt(x[0]) - 0.1, x[1] - 1.0])


def sqrt_boundary_problem(x, args):
    # minimum on the boundary x0 = 0 of the domain; outside it the residual is NaN
    return jnp.stack([jnp.sqrt(x[0]) + 0.1, x[1] - 1.0])


def log_problem(x, args):
    return jnp.stack([jnp.log(x[0]) + 2.0, 3.0 * (x[1] - x[0])])


sqrt_solve = _solver(sqrt_problem)


def test_nan_region_is_stepped_around():
    # The Gauss-Newton step from x0 = 1 lands at x0 = -0.8 (NaN): it must be rejected.
    res = sqrt_solve(np.array([1.0, 0.0]), None)
    assert int(res.status) == CONVERGED
    np.testing.assert_allclose(res.x, [0.01, 1.0], rtol=1e-8)
    assert np.isfinite(float(res.cost)) and np.all(np.isfinite(np.asarray(res.jac)))
    ref = _scipy(sqrt_problem, np.array([0.02, 0.0]), None)  # scipy has no NaN guard: start closer
    np.testing.assert_allclose(res.x, ref.x, rtol=1e-8)

    res = _solver(log_problem)(np.array([3.0, 0.0]), None)
    assert int(res.status) == CONVERGED
    np.testing.assert_allclose(res.x, [np.exp(-2.0)] * 2, rtol=1e-8)


def test_nan_at_boundary_minimum_finite_status():
    res = _solver(sqrt_boundary_problem, max_iter=100)(np.array([1.0, 0.0]), None)
    assert int(res.status) in (CONVERGED, MAX_ITERATIONS, STALLED)
    assert np.all(np.isfinite(np.asarray(res.x))) and np.isfinite(float(res.cost))
    assert 0.0 <= float(res.x[0]) < 1e-3
    # progress, though not necessarily convergence in x1: near x0 = 0 the
    # sqrt's derivative blows up and every full step in x0 lands in the NaN region
    assert float(res.cost) < 0.5 * (1.1**2 + 1.0)


@pytest.mark.parametrize("x0", [[np.nan, 0.0], [np.inf, 0.0], [-1.0, 0.0]])
def test_nonfinite_start_is_reported(x0):
    res = sqrt_solve(np.array(x0), None)  # no exception
    assert int(res.status) == NONFINITE
    assert np.isfinite(float(res.cond)) or float(res.cond) == np.inf


def test_nonfinite_only_for_nonfinite_start_in_batch():
    X0 = jnp.array([[1.0, 0.0], [np.nan, 0.0], [4.0, 3.0], [-2.0, 0.0], [0.5, -1.0]])
    out = jax.jit(jax.vmap(lambda x0: levenberg_marquardt(sqrt_problem, x0, None)))(X0)
    st = np.asarray(out.status)
    np.testing.assert_array_equal(st == NONFINITE, [False, True, False, True, False])
    for i in (0, 2, 4):
        assert st[i] == CONVERGED
        np.testing.assert_allclose(out.x[i], [0.01, 1.0], rtol=1e-8)


# ---------------------------------------------------------------------------
# fit_face_windows
# ---------------------------------------------------------------------------

N_WIN, M_WIN, M_PAD = 10, 50, 6
FACE_NOISE = 2e-5


def _face_truths(rng):
    out = []
    for _ in range(N_WIN + 1):
        n = H.random_unit(rng)
        while n[2] < 0.3:  # roughly upward faces, any tilt of up to ~70 deg
            n = H.random_unit(rng)
        out.append((n, rng.uniform(-0.1, 0.1), rng.uniform(0.008, 0.025), rng.uniform(0.06, 0.15)))
    return out


@pytest.fixture(scope="module")
def face_batch():
    """10 face windows (50 samples, tilt 5-30 deg, azimuth sweeping 360 deg) + 1 constant-tilt window.

    Every window is padded with 6 masked garbage samples. The tilt range and
    sample count are chosen so that R and L are identifiable at 2e-5 m noise:
    the Cramer-Rao standard deviations (from the analytic Jacobian) are
    <= 0.6 % for R and L and < 0.03 deg for the normal, so the 3 % / 0.5 deg
    acceptance bounds are >= 5 sigma. (With 25 samples at 5-20 deg, the
    bound on R is ~1.5 %: 3 % would be a 2-sigma test.)
    """
    rng = np.random.default_rng(17)
    truths = _face_truths(rng)
    P, ROT, MASK, data = [], [], [], []
    for w, (n, d, R, L) in enumerate(truths):
        const = w == N_WIN
        p, rot = H.face_window(
            rng, n, d, R, L, m=M_WIN, tilt_deg=(5.0, 30.0), azimuth_span_deg=360.0, slide=0.02,
            tilt_cycles=3.5, noise=FACE_NOISE, constant_tilt=const,
        )
        data.append((p, rot))
        pad_p = rng.uniform(-1, 1, size=(M_PAD, 3))
        pad_r = np.array([H.random_rotation(rng) for _ in range(M_PAD)])
        P.append(np.concatenate([p, pad_p]))
        ROT.append(np.concatenate([rot, pad_r]))
        MASK.append(np.r_[np.ones(M_WIN, bool), np.zeros(M_PAD, bool)])
    win = E.Windows(p=jnp.asarray(np.array(P)), rot=jnp.asarray(np.array(ROT)), mask=jnp.asarray(np.array(MASK)))
    fit, normals = E.fit_face_windows(win)
    _FACE_WIN["win"] = win
    return truths, data, fit, np.asarray(normals)


_FACE_WIN = {}


@pytest.fixture(scope="module")
def face_batch_varpro(face_batch):
    """The same windows fitted with ``method="varpro"``."""
    truths, data, _, _ = face_batch
    fit, normals = E.fit_face_windows(_FACE_WIN["win"], method="varpro")
    return truths, data, fit, np.asarray(normals)


def test_fit_face_windows_recovers_truth(face_batch):
    truths, data, fit, normals = face_batch
    theta = np.asarray(fit.theta)
    for w in range(N_WIN):
        n, d, R, L = truths[w]
        assert int(fit.status[w]) == CONVERGED, w
        ang = np.rad2deg(np.arccos(np.clip(normals[w] @ n, -1, 1)))
        assert ang < 0.5, (w, ang)
        assert abs(theta[w, 3] / R - 1) < 0.03, (w, theta[w, 3], R)
        assert abs(theta[w, 4] / L - 1) < 0.03, (w, theta[w, 4], L)
        assert np.linalg.norm(normals[w]) == pytest.approx(1.0, abs=1e-14)
        # rms ~ noise (noise of positions projected on n, dof-corrected)
        assert 0.6 * FACE_NOISE < float(fit.rms[w]) < 1.5 * FACE_NOISE


def test_fit_face_windows_matches_scipy(face_batch):
    """Independent NumPy model + scipy lm from the truth: the library reaches the same cost."""
    truths, data, fit, normals = face_batch
    theta = np.asarray(fit.theta)
    for w in range(N_WIN):
        n, d, R, L = truths[w]
        p, rot = data[w]
        Q = H.frame_with_z(n)
        res_fn, jac_fn = H.np_face_model(Q, p, rot)
        ref = least_squares(res_fn, np.array([0.0, 0.0, d, R, L]), jac=jac_fn, **SCIPY_TOL)
        # library solution evaluated in the NumPy model
        nl = normals[w]
        a = rot[:, :, 2]
        na = a @ nl
        r_lib = (p + theta[w, 4] * a) @ nl - theta[w, 2] - theta[w, 3] * np.sqrt(1 - na * na)
        cost_lib = 0.5 * np.sum(r_lib**2)
        assert cost_lib == pytest.approx(ref.cost, rel=1e-6), w
        # and its own rms is consistent with that cost
        assert float(fit.rms[w]) == pytest.approx(np.sqrt(2 * cost_lib / (M_WIN - 5)), rel=1e-6)
        # same minimum: the normals agree closely too
        n_ref = Q @ H._chart(ref.x[:2])[0]
        assert np.rad2deg(np.arccos(np.clip(n_ref @ nl, -1, 1))) < 1e-3


def test_fit_face_windows_fixed_orientation_has_no_fit(face_batch):
    """The window whose tool orientation never changes (constant tilt, azimuth and spin) does
    not determine R and L: every start is singular, so the window is reported as no face fit
    (rms and cond inf, status NONFINITE: pass 1 grows no plane from it), with finite
    parameters, whichever way the rounding of its normal equations fell; the well-posed
    windows are finite, well conditioned and fitted."""
    truths, data, fit, normals = face_batch
    theta, conds = np.asarray(fit.theta), np.asarray(fit.cond)
    assert np.all(np.isfinite(theta)) and np.all(np.isfinite(normals))
    assert float(fit.rms[N_WIN]) == np.inf and conds[N_WIN] == np.inf
    assert int(fit.status[N_WIN]) == NONFINITE
    assert np.all(np.isfinite(np.asarray(fit.rms[:N_WIN]))) and np.all(conds[:N_WIN] < 1e4)
    assert np.all(np.asarray(fit.status[:N_WIN]) != NONFINITE)


def test_fit_face_windows_cond_is_numpys_at_the_solution(face_batch):
    """The window fits' condition numbers (lm.condition_number's Jacobi path under vmap) are
    numpy's of each window's own column-normalised Jacobian at its solution, padding included."""
    win = _FACE_WIN["win"]
    fit = face_batch[2]
    for w in range(N_WIN):  # (window N_WIN, the fixed orientation, has no fit: cond inf)
        _, n0, _ = E.fit_face_window(win.p[w], win.rot[w], win.mask[w])  # the window's chart
        J = np.asarray(E.face_jacobian(fit.theta[w], (n0, win.p[w], win.rot[w], win.mask[w])))
        assert np.all(J[M_WIN:] == 0)
        ref = np.linalg.cond(J / np.linalg.norm(J, axis=0))
        assert float(fit.cond[w]) == pytest.approx(ref, rel=1e-8), w


def test_fit_hole_windows_cond_is_numpys_at_the_solution():
    rng = np.random.default_rng(31)
    c = _hole_centre_np(0.011, -0.004)
    ps, rots = zip(*(H.wall_window(rng, N_FACE, c, R_TRUE, L_TRUE, 1.02 * R_TRUE, noise=2e-5) for _ in range(3)))
    win = E.Windows(p=jnp.asarray(np.stack(ps)), rot=jnp.asarray(np.stack(rots)), mask=jnp.ones((3, ps[0].shape[0]), bool))
    f3, _ = E.fit_hole_windows(win, _geom(), rh_ratio=0.97, max_iter=50)
    for w in range(3):
        qa, _ = E.hole_plane_coords(_geom(), win.p[w], win.rot[w])
        J = np.asarray(E.wall_circle_jacobian(f3.theta[w], (qa, win.mask[w])))
        assert float(f3.cond[w]) == pytest.approx(np.linalg.cond(J / np.linalg.norm(J, axis=0)), rel=1e-8), w


# ---------------------------------------------------------------------------
# exact-Hessian LM, the unrolled small solve, the variable-projection face fit
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("p", [1, 2, 3, 5, 6, 9])
def test_solve_small_vs_numpy(p):
    rng = np.random.default_rng(p)
    g = rng.normal(size=(p, p))
    a = g @ g.T + 1e-3 * np.eye(p)  # SPD, as LM's damped normal equations
    b = rng.normal(size=p)
    x = np.asarray(jax.jit(solve_small)(jnp.asarray(a), jnp.asarray(b)))
    np.testing.assert_allclose(x, np.linalg.solve(a, b), rtol=1e-9, atol=1e-12)


def test_solve_small_rank_rtol():
    """With ``rank_rtol`` a pivot at rounding level gives NaN everywhere; a merely
    ill-conditioned system (smallest eigenvalue 1e-10 of the largest) is still solved."""
    eps = np.finfo(np.float64).eps
    solve = jax.jit(solve_small, static_argnames="rank_rtol")
    rng = np.random.default_rng(3)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    b = rng.normal(size=3)
    for ev, singular in (([2.0, 1.0, 0.5], False), ([10.0, 1.0, 1e-9], False), ([10.0, 1.0, 0.0], True),
                         ([3.0, 0.0, 0.0], True)):
        a = (q * ev) @ q.T
        x = np.asarray(solve(jnp.asarray(a), jnp.asarray(b), rank_rtol=8 * eps))
        if singular:
            assert np.all(np.isnan(x)), (ev, x)
        else:
            ref = np.linalg.solve(a, b)
            tol = 1e3 * eps * np.linalg.cond(a) * np.abs(ref).max()
            np.testing.assert_allclose(x, ref, rtol=0, atol=tol)
    # a semi-definite Gram of collinear columns, as the face start's with a fixed tool axis
    c = rng.normal(size=(21, 1)) @ np.array([[0.9, -0.4, -1.0]])
    x = np.asarray(solve(jnp.asarray(c.T @ c), jnp.asarray(c.T @ rng.normal(size=21)), rank_rtol=8 * eps))
    assert np.all(np.isnan(x))
    with pytest.raises(ValueError, match="rank_rtol"):
        solve_small(jnp.eye(9), jnp.ones(9), rank_rtol=1e-15)


@pytest.mark.parametrize("turn", ["fixed", "1e-9 rad", "5-20 deg"])
def test_face_start_is_nan_when_the_axis_does_not_turn(turn):
    """The face start (d, R, L for a fixed normal) is numpy's least squares of the linear
    face gap when the tool axis turns in the window, and NaN when it turns by nothing or
    by rounding-level angles (R and L are not determined then)."""
    rng = np.random.default_rng(8)
    if turn == "5-20 deg":
        p, rot, n0 = _face_args(4)
    else:
        p, _, n0 = _face_args(4, tilt=(10.0, 10.0))
        jitter = 0.0 if turn == "fixed" else 1e-9  # rad of tilt; 0: every rotation the same
        rot = np.stack([H.tilted_rotation(N_FACE, np.deg2rad(10.0) + jitter * rng.standard_normal(), 0.3)
                        for _ in range(p.shape[0])])
    mask = np.ones(p.shape[0], bool)
    mask[-3:] = False
    theta, sse = jax.jit(E.face_linear_init)(jnp.asarray(n0), jnp.asarray(p), jnp.asarray(rot), jnp.asarray(mask))
    theta, sse = np.asarray(theta), float(sse)
    if turn != "5-20 deg":
        assert np.all(np.isnan(theta[2:])) and np.isnan(sse)
        return
    na = rot[mask, :, 2] @ n0
    X = np.stack([na, -np.sqrt(1 - na * na), -np.ones_like(na)], axis=1)
    y = -(p[mask] @ n0)
    (L, R, d), res, *_ = np.linalg.lstsq(X, y, rcond=None)
    np.testing.assert_allclose(theta, [0.0, 0.0, d, R, L], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(sse, res[0], rtol=1e-6)


@pytest.mark.parametrize("case", ["exp", "circle", "rosenbrock"])
def test_exact_hessian_reaches_scipy_minimum(case):
    rng = np.random.default_rng(5)
    if case == "exp":
        fn, args, x0 = exp_residuals, exp_data(rng, noise=0.2), np.array([1.0, 0.5, 0.0])
    elif case == "circle":
        fn, args, x0 = circle_residuals, circle_data(rng, noise=0.5, arc=np.pi), np.array([0.0, 0.0, 1.0])
    else:
        fn, args, x0 = rosenbrock, None, np.array([-1.2, 1.0])
    res = _solver(fn, max_iter=200, hessian="exact")(x0, args)
    ref = _scipy(fn, x0, args)
    assert int(res.status) == CONVERGED
    if ref.cost < 1e-20:
        assert float(res.cost) < 1e-20
    else:
        assert float(res.cost) == pytest.approx(ref.cost, rel=1e-10)
    np.testing.assert_allclose(res.x, ref.x, rtol=1e-6, atol=1e-9)


def test_unknown_hessian_raises():
    with pytest.raises(ValueError, match="hessian"):
        levenberg_marquardt(exp_residuals, jnp.zeros(3), exp_data(np.random.default_rng(0)), hessian="bfgs")


def test_fit_face_windows_varpro_recovers_truth_and_matches_lm5(face_batch_varpro, face_batch):
    """varpro on the well-posed windows: truth within the same bounds, cost no higher than lm5's."""
    truths, data, fit, normals = face_batch_varpro
    fit5 = face_batch[2]
    theta = np.asarray(fit.theta)
    for w in range(N_WIN):
        n, d, R, L = truths[w]
        assert int(fit.status[w]) == CONVERGED, w
        assert np.rad2deg(np.arccos(np.clip(normals[w] @ n, -1, 1))) < 0.5
        assert abs(theta[w, 3] / R - 1) < 0.03 and abs(theta[w, 4] / L - 1) < 0.03, w
        assert float(fit.rms[w]) <= float(fit5.rms[w]) * (1 + 1e-9), w
    assert np.all(np.isfinite(theta))
    assert float(fit.cond[N_WIN]) > 1e3  # constant tilt stays flagged ill-conditioned


def test_face_projection_is_exact_linear_least_squares(face_batch):
    """For a fixed normal, (d, R, L) from the projection equal numpy's lstsq, and the
    projected residual equals the full face residual at those parameters."""
    truths, data, fit, normals = face_batch
    rng = np.random.default_rng(3)
    for w in range(3):
        p, rot = data[w]
        n0 = jnp.asarray(truths[w][0])
        mask = jnp.ones(p.shape[0], bool)
        beta = jnp.asarray(rng.normal(scale=0.05, size=2))
        res, lin = E.face_projection(beta, n0, jnp.asarray(p), jnp.asarray(rot), mask)
        n = np.asarray(normal_from_angles(beta, n0))
        na = rot[:, :, 2] @ n
        X = np.column_stack([np.ones_like(na), np.sqrt(1 - na * na), -na])  # r = n.p - d - R s + L na
        sol = np.linalg.lstsq(X, p @ n, rcond=None)[0]
        np.testing.assert_allclose(np.asarray(lin), sol, rtol=1e-7, atol=1e-12)
        full = E.face_residuals(jnp.concatenate([beta, lin]), (n0, jnp.asarray(p), jnp.asarray(rot), mask))
        np.testing.assert_allclose(np.asarray(res), np.asarray(full), atol=1e-13)


def test_fit_face_windows_scipy_cannot_improve(face_batch_varpro):
    """scipy lm (tight) started from the varpro face fits lowers no cost by more than 1e-9 relative."""
    truths, data, fit, normals = face_batch_varpro
    theta = np.asarray(fit.theta)
    for w in range(N_WIN):
        p, rot = data[w]
        Q = H.frame_with_z(normals[w])
        res_fn, jac_fn = H.np_face_model(Q, p, rot)
        x = np.array([0.0, 0.0, theta[w, 2], theta[w, 3], theta[w, 4]])
        c0 = 0.5 * np.sum(res_fn(x) ** 2)
        ref = least_squares(res_fn, x, jac=jac_fn, **SCIPY_TOL)
        assert ref.cost >= c0 * (1 - 1e-9), (w, c0, ref.cost)


# --------------------------------------------------------------------------- gram


@pytest.mark.parametrize("m,p", [(7, 3), (2048, 8), (2049, 8), (9001, 5), (3 * 2048, 1), (40_000, 8)])
def test_gram_is_jtj(m, p):
    """gram(J) is J^T J: one product (bit for bit) up to GRAM_ROWS rows, chunks above
    (including a ragged last chunk), within rounding of numpy's product."""
    from contactjax.lm import GRAM_ROWS, gram

    j = np.random.default_rng(m + p).normal(size=(m, p)) * np.linspace(1e-3, 10.0, p)
    got = np.asarray(jax.jit(gram)(jnp.asarray(j)))
    ref = j.T @ j
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())
    if m <= GRAM_ROWS:
        np.testing.assert_array_equal(got, np.asarray(jax.jit(lambda a: a.T @ a)(jnp.asarray(j))))


_THREADS_CHILD = r"""
import hashlib, os, sys
import numpy as np
if sys.argv[1] == "one":
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # before JAX starts its threads
import jax, jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
from contactjax.lm import gram, levenberg_marquardt
rng = np.random.default_rng(0)
out = []
for m, p in [(8192, 8), (16384, 5), (100_000, 1)]:
    out.append(np.asarray(jax.jit(gram)(jnp.asarray(rng.normal(size=(m, p))))))
# a pooled fit's LM: a cubic surface (8 coefficients) through 20,000 noisy points
x, y = rng.uniform(-1, 1, size=(2, 20_000))
basis = jnp.asarray(np.stack([np.ones_like(x), x, y, x * x, x * y, y * y, x ** 3, y ** 3], axis=1))
z = jnp.asarray(basis @ np.linspace(-0.4, 0.4, 8) + 1e-3 * rng.normal(size=x.size))
res = jax.jit(lambda t: levenberg_marquardt(lambda t, a: a[0] @ t - a[1], t, (basis, z), max_iter=20))(jnp.zeros(8))
out.append(np.asarray(res.x))
print(hashlib.sha1(b"".join(np.ascontiguousarray(o).tobytes() for o in out)).hexdigest())
"""


@H.needs_two_cpus
def test_gram_and_a_pooled_lm_do_not_depend_on_the_thread_count():
    """A process on one core and one on several give gram (and an LM over 20,000 residuals)
    bit for bit: with ``j.T @ j`` these Jacobians' products differ in the last bits, which made
    ``batch --processes 2`` (a core each) differ from one process on long trials."""
    one, all_cores = H.digests_on_one_and_on_all_cores(_THREADS_CHILD)
    assert one == all_cores
