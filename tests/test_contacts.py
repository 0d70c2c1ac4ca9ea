"""Tests for contactjax.contacts and contactjax.geometry against independent geometry.

References (never the closed forms under test):

- the bottom rim sampled densely in NumPy (3600 points, an orthonormal basis
  perpendicular to the axis built in ``helpers``, not the tool's x/y axes):
  face gap = min of the sampled heights, lowest/highest rim point = arg-min /
  arg-max, wall gap = radial distance of the sampled highest point;
- explicit NumPy formulas with hand-built rotations (rim point, lateral, radial,
  depth, tilt of a rotation by a known angle);
- scipy.spatial.transform.Rotation for quaternions (scipy is scalar-LAST);
- central finite differences for the Jacobian of the face gap.

Tolerances. The sampled rim minimum is at most half a sample spacing
(pi / 3600) from the true minimiser, so it overestimates the closed form by at
most ``R (1 - cos(pi / 3600))`` and never underestimates it; the sampled
arg-min lies within one chord ``R 2 pi / 3600`` of the true point (we allow
two). Exact formulas agree to a few ulps of the ~1 m coordinates (1e-13 m
absolute). Finite differences with step 1e-6 have truncation error
~h^2 |f'''| ~ 1e-12 and rounding ~eps / h ~ 1e-10, so 1e-7 absolute on
derivatives of order 0.1..1 leaves a wide margin while any wrong term
(order >= 1e-3) fails.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import contactjax  # noqa: F401  (float64)
from contactjax import contacts as C
from contactjax import geometry as G

import helpers as H

N_RIM = H.N_RIM
EPS_ABS = 1e-13  # a few ulps of ~1 m coordinates
R_PEG, L_PEG = 0.012, 0.11
FACE_TOL = R_PEG * (1.0 - np.cos(np.pi / N_RIM)) + 1e-13
POINT_TOL = R_PEG * 2.0 * np.pi / N_RIM * 2.0


def _cases(seed, k=40, tilt_deg=(0.5, 60.0)):
    """Random (p, rot, n, c, d, R, L) with tilts from -n in ``tilt_deg``."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(k):
        n = H.random_unit(rng)
        p, rot = H.random_tilted_pose(rng, n, tilt_deg)
        c = rng.uniform(-0.3, 0.3, size=3)
        R = rng.uniform(0.005, 0.02)
        L = rng.uniform(0.05, 0.2)
        out.append((p, rot, n, c, float(n @ c), R, L))
    return out


CASES = _cases(0)
face_gap_j = jax.jit(C.face_gap)
lowest_j = jax.jit(C.lowest_rim_point)
highest_j = jax.jit(C.highest_rim_point)
wall_gap_j = jax.jit(C.wall_gap)
wall_gap_at_j = jax.jit(C.wall_gap_at)


# ---------------------------------------------------------------------------
# face gap and extreme rim points vs the sampled rim
# ---------------------------------------------------------------------------


def test_helpers_tilted_rotation_has_requested_tilt():
    rng = np.random.default_rng(1)
    for _ in range(10):
        n = H.random_unit(rng)
        t = rng.uniform(0.01, 1.0)
        rot = H.tilted_rotation(n, t, rng.uniform(0, 6.3), rng.uniform(0, 6.3))
        np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-14)
        assert np.linalg.det(rot) == pytest.approx(1.0, abs=1e-14)
        assert H.tilt_angle_np(rot, n) == pytest.approx(t, abs=1e-12)


@pytest.mark.parametrize("case", range(len(CASES)))
def test_face_gap_vs_sampled_rim(case):
    p, rot, n, c, d, R, L = CASES[case]
    ref = H.brute_face_gap(p, rot, n, d, R, L)
    got = float(face_gap_j(p, rot, n, d, R, L))
    tol = R * (1.0 - np.cos(np.pi / N_RIM)) + EPS_ABS
    # the sampled minimum can only be above the true one
    assert -EPS_ABS <= ref - got <= tol, (ref, got, ref - got, tol)


def test_face_gap_vs_sampled_rim_large_offsets():
    """Same check with the face far from the origin and penetrating poses (negative gaps)."""
    rng = np.random.default_rng(2)
    for _ in range(20):
        n = H.random_unit(rng)
        p, rot = H.random_tilted_pose(rng, n)
        R, L = 0.015, 0.1
        d = float(n @ (p + L * rot[:, 2])) + rng.uniform(-0.02, 0.02)  # gap ~ +-2 cm
        ref = H.brute_face_gap(p, rot, n, d, R, L)
        got = float(face_gap_j(p, rot, n, d, R, L))
        assert -EPS_ABS <= ref - got <= R * (1 - np.cos(np.pi / N_RIM)) + EPS_ABS


@pytest.mark.parametrize("case", range(0, len(CASES), 2))
def test_lowest_and_highest_rim_point_vs_sampled(case):
    p, rot, n, c, d, R, L = CASES[case]
    lo = np.asarray(lowest_j(p, rot, n, R, L))
    hi = np.asarray(highest_j(p, rot, n, R, L))
    tol = R * 2.0 * np.pi / N_RIM * 2.0
    assert np.linalg.norm(lo - H.brute_lowest(p, rot, n, R, L)) < tol
    assert np.linalg.norm(hi - H.brute_highest(p, rot, n, R, L)) < tol
    # both are on the rim: distance R from the bottom centre, perpendicular to the axis
    b = p + L * rot[:, 2]
    for x in (lo, hi):
        assert np.linalg.norm(x - b) == pytest.approx(R, abs=1e-13)
        assert (x - b) @ rot[:, 2] == pytest.approx(0.0, abs=1e-13)
    # and the face gap is the height of the lowest point
    assert float(face_gap_j(p, rot, n, d, R, L)) == pytest.approx(lo @ n - d, abs=1e-13)


def test_face_gap_perpendicular_peg_value_and_gradients():
    """a = -n exactly: the lowest point is not unique; value n.b - d, finite gradients."""
    rng = np.random.default_rng(3)
    normals = [np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])] + [
        H.random_unit(rng) for _ in range(4)
    ]
    for n in normals:
        rot = H.aligned_rotation(n, spin=rng.uniform(0, 6.3))
        np.testing.assert_array_equal(rot[:, 2], -n / np.linalg.norm(n))
        p = rng.uniform(-0.5, 0.5, size=3)
        R, L, d = 0.01, 0.1, 0.03
        b = p + L * rot[:, 2]
        got = float(face_gap_j(p, rot, n, d, R, L))
        # 1 - (n.a)^2 is 0 up to rounding (~2e-16), whose sqrt is ~1.5e-8
        assert got == pytest.approx(n @ b - d, abs=R * 3e-8)
        assert H.brute_face_gap(p, rot, n, d, R, L) == pytest.approx(n @ b - d, abs=1e-13)
        grads = jax.grad(C.face_gap, argnums=(0, 1, 2, 3, 4, 5))(p, rot, n, d, R, L)
        for g in grads:
            assert np.all(np.isfinite(np.asarray(g)))
        # d/dp is n and d/dd is -1 whatever happens at the kink
        np.testing.assert_allclose(grads[0], n, atol=1e-12)
        assert float(grads[3]) == -1.0
        # R multiplies sqrt(1 - (n.a)^2) ~ 0
        assert abs(float(grads[4])) < 3e-8
        # other derived quantities stay finite too
        for fn, args in [
            (C.lowest_rim_point, (p, rot, n, R, L)),
            (C.highest_rim_point, (p, rot, n, R, L)),
        ]:
            assert np.all(np.isfinite(np.asarray(fn(*args))))
            jac = jax.jacfwd(fn, argnums=(0, 1, 2, 3, 4))(*args)
            for j in jac:
                assert np.all(np.isfinite(np.asarray(j)))
        jw = jax.grad(C.wall_gap, argnums=(0, 1, 2, 3, 4, 5, 6))(p, rot, n, b + 0.0 * n, R, L, 0.01)
        for j in jw:
            assert np.all(np.isfinite(np.asarray(j)))


def test_face_gap_perpendicular_exact_axes_gradient_values():
    """With exactly representable a = -n = -e_z the kink is hit exactly: check gradients."""
    n = np.array([0.0, 0.0, 1.0])
    rot = np.diag([1.0, -1.0, -1.0])
    p = np.array([0.1, -0.2, 0.3])
    R, L, d = 0.01, 0.1, 0.05
    g = jax.grad(C.face_gap, argnums=(0, 1, 2, 3, 4, 5))(p, rot, n, d, R, L)
    np.testing.assert_allclose(g[0], n)
    assert float(g[3]) == -1.0
    assert float(g[4]) == 0.0  # sqrt term is exactly 0
    assert float(g[5]) == -1.0  # n . a
    np.testing.assert_allclose(g[2], p + L * rot[:, 2])  # the sqrt term has zero gradient here
    assert float(C.face_gap(p, rot, n, d, R, L)) == pytest.approx(0.3 - 0.1 - 0.05, abs=1e-15)


# ---------------------------------------------------------------------------
# rim point, wall gaps
# ---------------------------------------------------------------------------


def test_rim_point_explicit_rotation_about_x():
    th = np.deg2rad(30.0)
    rot = np.array(
        [[1.0, 0.0, 0.0], [0.0, np.cos(th), -np.sin(th)], [0.0, np.sin(th), np.cos(th)]]
    )
    p = np.array([0.2, -0.1, 0.4])
    R, L = 0.01, 0.1
    for alpha in [0.0, 0.3, np.pi / 2, 2.0, np.pi, -1.0]:
        x_loc = R * np.cos(alpha)
        y_loc = R * np.sin(alpha)
        expected = p + np.array(
            [x_loc, np.cos(th) * y_loc - np.sin(th) * L, np.sin(th) * y_loc + np.cos(th) * L]
        )
        np.testing.assert_allclose(np.asarray(C.rim_point(p, rot, R, L, alpha)), expected, atol=1e-15)
    # alpha = 0 lies on the tool x axis
    np.testing.assert_allclose(
        np.asarray(C.rim_point(p, rot, R, L, 0.0)), p + L * rot[:, 2] + R * rot[:, 0], atol=1e-15
    )


@pytest.mark.parametrize("case", range(1, len(CASES), 2))
def test_wall_gap_vs_sampled_highest_point(case):
    p, rot, n, c, d, R, L = CASES[case]
    Rh = 1.02 * R
    ref = H.radial_np(H.brute_highest(p, rot, n, R, L), n, c) - Rh
    got = float(wall_gap_j(p, rot, n, c, R, L, Rh))
    # radial distance is 1-Lipschitz in the point: chord-size tolerance
    assert abs(got - ref) < R * 2.0 * np.pi / N_RIM


def test_wall_gap_at_vs_numpy():
    rng = np.random.default_rng(4)
    for p, rot, n, c, _d, R, L in CASES[:15]:
        alpha = rng.uniform(-np.pi, np.pi)
        Rh = 1.01 * R
        x = p + rot @ np.array([R * np.cos(alpha), R * np.sin(alpha), L])
        v = x - c
        ref = np.linalg.norm(v - (v @ n) * n) - Rh
        got = float(wall_gap_at_j(p, rot, n, c, R, L, Rh, alpha))
        assert got == pytest.approx(ref, abs=EPS_ABS)


def test_wall_gap_at_max_over_alpha_equals_farthest_rim_point():
    """Sampling alpha over the rim: the rim point with max n-height is the highest rim point."""
    p, rot, n, c, d, R, L = CASES[3]
    alphas = 2 * np.pi * np.arange(720) / 720
    pts = p + (rot @ np.stack([R * np.cos(alphas), R * np.sin(alphas), np.full_like(alphas, L)])).T
    hi_alpha = alphas[np.argmax(pts @ n)]
    hi = np.asarray(highest_j(p, rot, n, R, L))
    np.testing.assert_allclose(
        np.asarray(C.rim_point(p, rot, R, L, hi_alpha)), hi, atol=R * 2 * np.pi / 720
    )
    assert float(wall_gap_at_j(p, rot, n, c, R, L, R, hi_alpha)) == pytest.approx(
        float(wall_gap_j(p, rot, n, c, R, L, R)), abs=R * 2 * np.pi / 720
    )


# ---------------------------------------------------------------------------
# lateral / radial / inserted / depth / tilt
# ---------------------------------------------------------------------------


def test_lateral_radial_inserted_depth_vs_numpy():
    rng = np.random.default_rng(5)
    for p, rot, n, c, d, _R, L in CASES[:20]:
        x = rng.uniform(-0.5, 0.5, size=3)
        P = np.eye(3) - np.outer(n, n)
        lat = P @ (x - c)
        np.testing.assert_allclose(np.asarray(C.lateral(x, n, c)), lat, atol=EPS_ABS)
        assert float(C.radial(x, n, c)) == pytest.approx(np.linalg.norm(lat), abs=EPS_ABS)
        assert float(C.depth_below_face(x, n, d)) == pytest.approx(d - n @ x, abs=EPS_ABS)
        delta = rng.uniform(0, 0.01)
        b = p + L * rot[:, 2]
        assert float(C.inserted_gap(p, rot, n, c, L, delta)) == pytest.approx(
            np.linalg.norm(P @ (b - c)) - delta, abs=EPS_ABS
        )
        np.testing.assert_allclose(np.asarray(C.peg_axis(rot)), rot[:, 2])
        np.testing.assert_allclose(np.asarray(C.bottom_centre(p, rot, L)), b, atol=EPS_ABS)


def test_radial_on_axis_has_finite_gradient():
    n = np.array([0.0, 0.0, 1.0])
    c = np.array([0.1, 0.2, 0.0])
    x = c + 0.3 * n
    assert float(C.radial(x, n, c)) == 0.0
    g = jax.grad(C.radial, argnums=(0, 1, 2))(x, n, c)
    for gi in g:
        assert np.all(np.isfinite(np.asarray(gi)))


def test_tilt_known_angles():
    n = np.array([0.0, 0.0, 1.0])
    base = np.diag([1.0, -1.0, -1.0])  # a = -n
    assert float(C.tilt(base, n)) == 0.0
    for deg in [0.001, 1.0, 7.0, 45.0, 90.0, 135.0, 179.0]:
        rot = H.rot_x(np.deg2rad(deg)) @ base
        assert float(C.tilt(rot, n)) == pytest.approx(np.deg2rad(deg), abs=1e-14)
    # tilt is about any axis, for any n
    rng = np.random.default_rng(6)
    for _ in range(10):
        nn = H.random_unit(rng)
        t = rng.uniform(0.0, np.pi)
        rot = H.tilted_rotation(nn, t, rng.uniform(0, 6.3), rng.uniform(0, 6.3))
        assert float(C.tilt(rot, nn)) == pytest.approx(t, abs=1e-12)
    # finite gradient at exact alignment
    g = jax.grad(C.tilt, argnums=(0, 1))(base, n)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in g)


# ---------------------------------------------------------------------------
# geometry
# ---------------------------------------------------------------------------


def test_quat_to_rotmat_vs_scipy():
    rng = np.random.default_rng(7)
    q = rng.normal(size=(200, 4)) * rng.uniform(0.3, 3.0, size=(200, 1))  # unnormalised
    got = np.asarray(G.quat_to_rotmat(jnp.asarray(q)))
    ref = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()  # scipy: (x, y, z, w)
    np.testing.assert_allclose(got, ref, atol=1e-14)
    # single quaternion and q ~ -q
    np.testing.assert_allclose(np.asarray(G.quat_to_rotmat(q[0])), ref[0], atol=1e-14)
    np.testing.assert_allclose(np.asarray(G.quat_to_rotmat(-q[0])), ref[0], atol=1e-14)
    # a known one: 90 degrees about z, scalar first
    qz = np.array([np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)])
    np.testing.assert_allclose(
        np.asarray(G.quat_to_rotmat(qz)), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15
    )
    # batch shapes
    assert G.quat_to_rotmat(jnp.asarray(q.reshape(10, 20, 4))).shape == (10, 20, 3, 3)


def test_tangent_basis_orthonormal_right_handed():
    rng = np.random.default_rng(8)
    normals = list(H.random_unit(rng, 50)) + [np.eye(3)[k] * s for k in range(3) for s in (1, -1)]
    normals.append(np.array([1.0, 1.0, 1.0]) / np.sqrt(3))  # ties in argmin
    for n in normals:
        e1, e2 = (np.asarray(x) for x in G.tangent_basis(jnp.asarray(n)))
        M = np.column_stack([e1, e2, n])
        np.testing.assert_allclose(M.T @ M, np.eye(3), atol=1e-14)
        assert np.linalg.det(M) == pytest.approx(1.0, abs=1e-14)
        np.testing.assert_allclose(np.cross(e1, e2), n, atol=1e-14)
    # normalises its input
    e1, e2 = G.tangent_basis(jnp.array([0.0, 0.0, 5.0]))
    np.testing.assert_allclose(np.cross(np.asarray(e1), np.asarray(e2)), [0, 0, 1], atol=1e-15)


def test_normal_from_angles_round_trip_and_meaning():
    rng = np.random.default_rng(9)
    for _ in range(30):
        n0 = H.random_unit(rng)
        beta = rng.uniform(-1.2, 1.2, size=2)
        n = np.asarray(G.normal_from_angles(jnp.asarray(beta), jnp.asarray(n0)))
        assert np.linalg.norm(n) == pytest.approx(1.0, abs=1e-15)
        back = np.asarray(G.angles_from_normal(jnp.asarray(n), jnp.asarray(n0)))
        np.testing.assert_allclose(back, beta, atol=1e-13)
        # inverse direction: any n in the hemisphere of n0
        m = H.random_unit(rng)
        if m @ n0 < 0.05:
            m = m - 2 * (m @ n0) * n0 + 0.1 * n0
            m /= np.linalg.norm(m)
        b2 = G.angles_from_normal(jnp.asarray(m), jnp.asarray(n0))
        np.testing.assert_allclose(np.asarray(G.normal_from_angles(b2, jnp.asarray(n0))), m, atol=1e-13)
        # beta = 0 is n0; a single coordinate t tilts toward e1 by exactly atan(t)
        # (gnomonic chart: n = normalize(n0 + beta1 e1 + beta2 e2))
        np.testing.assert_allclose(
            np.asarray(G.normal_from_angles(jnp.zeros(2), jnp.asarray(n0))), n0, atol=1e-15
        )
        e1, e2 = (np.asarray(x) for x in G.tangent_basis(jnp.asarray(n0)))
        t = rng.uniform(-1.0, 1.0)
        ang = np.arctan(t)
        n1 = np.asarray(G.normal_from_angles(jnp.array([t, 0.0]), jnp.asarray(n0)))
        np.testing.assert_allclose(n1, np.cos(ang) * n0 + np.sin(ang) * e1, atol=1e-14)
        n2 = np.asarray(G.normal_from_angles(jnp.array([0.0, t]), jnp.asarray(n0)))
        np.testing.assert_allclose(n2, np.cos(ang) * n0 + np.sin(ang) * e2, atol=1e-14)


def test_safe_sqrt_and_safe_norm():
    xs = np.array([0.0, 1e-40, 1e-10, 0.25, 4.0, -1.0])
    np.testing.assert_allclose(
        np.asarray(G.safe_sqrt(jnp.asarray(xs))), [0.0, 0.0, 1e-5, 0.5, 2.0, 0.0], rtol=1e-15
    )
    for x in [0.0, -1.0, 1e-40]:
        g = float(jax.grad(G.safe_sqrt)(x))
        assert np.isfinite(g) and g == 0.0
    assert float(jax.grad(G.safe_sqrt)(0.25)) == pytest.approx(1.0, rel=1e-15)
    gn = np.asarray(jax.grad(G.safe_norm)(jnp.zeros(3)))
    assert np.all(np.isfinite(gn))
    np.testing.assert_array_equal(gn, 0.0)
    v = np.array([3.0, -4.0, 12.0])
    assert float(G.safe_norm(jnp.asarray(v))) == pytest.approx(13.0, rel=1e-15)
    np.testing.assert_allclose(np.asarray(jax.grad(G.safe_norm)(jnp.asarray(v))), v / 13.0, rtol=1e-15)
    # second derivative of safe_norm at 0 is finite too (used inside jacfwd of gradients)
    h = np.asarray(jax.hessian(G.safe_norm)(jnp.zeros(3)))
    assert np.all(np.isfinite(h))
    # batched
    assert G.safe_norm(jnp.ones((4, 5, 3))).shape == (4, 5)
    # other lengths than 3 still sum over the last axis
    assert float(G.safe_norm(jnp.asarray([3.0, 4.0]))) == pytest.approx(5.0, rel=1e-15)


def test_dot3_vs_numpy_with_broadcasting():
    rng = np.random.default_rng(11)
    x, y = rng.standard_normal((4, 7, 3)), rng.standard_normal((7, 3))
    got = np.asarray(G.dot3(jnp.asarray(x), jnp.asarray(y)))
    assert got.shape == (4, 7)
    np.testing.assert_allclose(got, np.einsum("ijk,jk->ij", x, y), rtol=0, atol=1e-14)
    assert float(G.dot3(jnp.asarray([1.0, 2.0, 3.0]), jnp.asarray([4.0, -5.0, 6.0]))) == 12.0


# ---------------------------------------------------------------------------
# derivatives, vmap, jit
# ---------------------------------------------------------------------------


def _face_gap_theta(theta, p, rot, n0):
    n = G.normal_from_angles(theta[:2], n0)
    return C.face_gap(p, rot, n, theta[2], theta[3], theta[4])


def test_face_gap_jacfwd_vs_central_differences():
    """d face_gap / d[beta1, beta2, d, R, L]: jacfwd vs central differences (h = 1e-6, atol 1e-7)."""
    rng = np.random.default_rng(10)
    f = jax.jit(_face_gap_theta)
    jf = jax.jit(jax.jacfwd(_face_gap_theta))
    h = 1e-6
    for p, rot, n, _c, d, R, L in CASES[:12]:
        n0 = n + 0.05 * H.random_unit(rng)
        n0 /= np.linalg.norm(n0)
        beta = np.asarray(G.angles_from_normal(jnp.asarray(n), jnp.asarray(n0)))
        theta = np.concatenate([beta, [d, R, L]])
        J = np.asarray(jf(theta, p, rot, n0))
        fd = np.empty(5)
        for k in range(5):
            e = np.zeros(5)
            e[k] = h
            fd[k] = (float(f(theta + e, p, rot, n0)) - float(f(theta - e, p, rot, n0))) / (2 * h)
        np.testing.assert_allclose(J, fd, atol=1e-7)
        # three entries are known exactly: -1, -sqrt(1 - (n.a)^2), n.a
        a = rot[:, 2]
        assert J[2] == pytest.approx(-1.0, abs=1e-15)
        assert J[3] == pytest.approx(-np.sqrt(1 - (n @ a) ** 2), abs=1e-12)
        assert J[4] == pytest.approx(n @ a, abs=1e-12)


def test_vmap_over_samples_equals_loop_and_jit_equals_eager():
    ps = np.array([c[0] for c in CASES])
    rots = np.array([c[1] for c in CASES])
    n, cc, d, R, L = CASES[0][2], CASES[0][3], CASES[0][4], 0.01, 0.1
    Rh, alpha, delta = 0.0102, 0.7, 0.001
    funcs = {
        "face_gap": (C.face_gap, lambda p, r: (p, r, n, d, R, L)),
        "lowest": (C.lowest_rim_point, lambda p, r: (p, r, n, R, L)),
        "highest": (C.highest_rim_point, lambda p, r: (p, r, n, R, L)),
        "wall_gap": (C.wall_gap, lambda p, r: (p, r, n, cc, R, L, Rh)),
        "wall_gap_at": (C.wall_gap_at, lambda p, r: (p, r, n, cc, R, L, Rh, alpha)),
        "inserted": (C.inserted_gap, lambda p, r: (p, r, n, cc, L, delta)),
        "tilt": (C.tilt, lambda p, r: (r, n)),
    }
    for name, (fn, mk) in funcs.items():

        def g(p, r, fn=fn, mk=mk):
            return fn(*mk(p, r))

        batched = np.asarray(jax.vmap(g)(ps, rots))
        loop = np.array([np.asarray(g(ps[i], rots[i])) for i in range(len(ps))])
        np.testing.assert_allclose(batched, loop, rtol=1e-14, atol=1e-15, err_msg=name)
        jitted = np.asarray(jax.jit(jax.vmap(g))(ps, rots))
        np.testing.assert_allclose(jitted, loop, rtol=1e-14, atol=1e-15, err_msg=name)
    # vmap including the perpendicular pose stays finite (value and gradient)
    rot_perp = H.aligned_rotation(n)
    rots2 = np.concatenate([rots[:3], rot_perp[None]])
    ps2 = ps[:4]
    vals = jax.vmap(C.face_gap, in_axes=(0, 0, None, None, None, None))(ps2, rots2, n, d, R, L)
    grads = jax.vmap(jax.grad(C.face_gap, argnums=(0, 1, 2)), in_axes=(0, 0, None, None, None, None))(
        ps2, rots2, n, d, R, L
    )
    assert np.all(np.isfinite(np.asarray(vals)))
    assert all(np.all(np.isfinite(np.asarray(x))) for x in grads)
