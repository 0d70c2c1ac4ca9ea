"""Plane-hypothesis growth (contactjax.hypotheses) against the original full-sample
growth and against simulator ground truth."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from contactjax import estimate
import jax

from contactjax.geometry import normal_from_angles
from contactjax.hypotheses import grow_face_hypotheses, spread_subset
from contactjax.simulate import SimConfig, simulate_trial


_normals = jax.vmap(normal_from_angles)


def _spread_reference(mask, k):
    """numpy: the floor(j max(m, k) / k)-th true entry for j < k (those that exist)."""
    where = np.flatnonzero(mask)
    m = where.size
    ranks = (np.arange(k) * max(m, k)) // k
    used = ranks < m
    idx = np.where(used, where[np.minimum(ranks, max(m - 1, 0))] if m else 0, 0)
    return idx, used


@pytest.mark.parametrize("n_true", [0, 1, 7, 16, 17, 50, 200])
def test_spread_subset_matches_numpy(n_true):
    rng = np.random.default_rng(n_true)
    mask = np.zeros(200, bool)
    mask[rng.choice(200, n_true, replace=False)] = True
    idx, used = (np.asarray(v) for v in spread_subset(jnp.asarray(mask), 16))
    ref_idx, ref_used = _spread_reference(mask, 16)
    np.testing.assert_array_equal(used, ref_used)
    np.testing.assert_array_equal(idx[used], ref_idx[used])
    assert used.sum() == min(n_true, 16)
    assert np.all(mask[idx[used]]) and len(set(idx[used].tolist())) == used.sum()


@pytest.fixture(scope="module")
def face_trial():
    # long contact segments: ~200 face samples at 25 Hz, enough to pin the plane, R and L
    cfg = SimConfig.preset(
        "medium", rate=25.0, sequence="likely", contact_point="fixed", contact_duration=(8.0, 9.0)
    )
    tr = simulate_trial(np.random.default_rng(3), cfg, name="grow")
    poses = estimate.prepare_poses(tr)
    return tr, poses


def _starts(tr):
    """Two hypotheses about the true normal: the true plane and peg, and one with R 5 % off."""
    truth = tr.truth
    n = np.asarray(truth["hole_axis"], float)
    d = float(n @ np.asarray(truth["hole_center"], float))
    R, L = truth["peg_radius"], truth["peg_length"]
    theta = np.array([[0.0, 0.0, d, R, L], [0.0, 0.0, d, 1.05 * R, L]])
    return jnp.asarray(theta), jnp.asarray(np.stack([n, n])), (n, d, R, L)


def test_grow_all_samples_equals_original(face_trial):
    tr, poses = face_trial
    theta, n0, _ = _starts(tr)
    args = (theta, n0, jnp.asarray(poses.p), jnp.asarray(poses.rot), jnp.ones(poses.t.shape[0], bool), 5e-5)
    ref_th, ref_g = estimate.grow_face_hypotheses(*args)
    th, g = grow_face_hypotheses(*args, n_fit=None)
    # the original's LM takes jacfwd's Jacobian, this one the closed form: equal up to rounding,
    # which the rounds' unconverged iterations along the flat (R, L) valley carry to ~1e-9
    # (3e-7 relative) on AVX-512 CPUs (1e-12 on AVX2 ones); a wrong growth is off by far more
    np.testing.assert_allclose(np.asarray(th), np.asarray(ref_th), rtol=1e-6, atol=1e-10)
    np.testing.assert_allclose(np.asarray(g), np.asarray(ref_g), rtol=0, atol=1e-8)


@pytest.mark.parametrize("method", ["lm", "newton"])
def test_grow_on_subset_recovers_true_face(face_trial, method):
    tr, poses = face_trial
    theta, n0, (n, d, R, L) = _starts(tr)
    N = poses.t.shape[0]
    sigma = 5e-5  # the medium preset's position noise
    args = (theta, n0, jnp.asarray(poses.p), jnp.asarray(poses.rot), jnp.ones(N, bool), sigma)
    n_fit = 64
    th, g = (np.asarray(v) for v in grow_face_hypotheses(*args, n_fit=n_fit, method=method))
    _, g_all = (np.asarray(v) for v in grow_face_hypotheses(*args, n_fit=None))
    face = np.asarray(tr.state) == 2
    assert face.sum() > 2 * n_fit  # the subset really is a subset
    normals = np.asarray(_normals(jnp.asarray(th[:, :2]), n0))
    for h in range(2):
        # this face's tilt range pins the normal and R only loosely (a fit to all true
        # face samples from the truth lands ~0.5 deg and ~10 % off): bounds to match
        assert np.degrees(np.arccos(min(1.0, normals[h] @ n))) < 1.0
        assert abs(th[h, 3] - R) < 0.25 * R and abs(th[h, 4] - L) < 0.03 * L
        inl = np.abs(g[h]) < 3 * sigma
        # the grown plane takes in nearly every true face sample, and little else
        assert np.mean(inl[face]) > 0.95
        assert np.sum(inl & ~face) < 0.05 * face.sum()
        # and fits them as well as the growth on every inlier does
        rms, rms_all = (np.sqrt(np.mean(v[h][face] ** 2)) for v in (g, g_all))
        assert rms < 1.1 * rms_all


@pytest.mark.parametrize("n_true", [0, 5, 16, 40, 200])
def test_pool_subset_indices_match_growth_subset(n_true):
    """segment.spread_indices (numpy, the joint fit's multi-start subset) picks the same
    samples as the growth rounds' spread_subset (jax)."""
    from contactjax.segment import spread_indices

    rng = np.random.default_rng(100 + n_true)
    mask = np.zeros(300, bool)
    mask[rng.choice(300, n_true, replace=False)] = True
    idx, used = (np.asarray(v) for v in spread_subset(jnp.asarray(mask), 16))
    np.testing.assert_array_equal(spread_indices(mask, 16), idx[used])


def test_grow_newton_gaps_and_agreement_with_lm(face_trial):
    tr, poses = face_trial
    theta, n0, _ = _starts(tr)
    N = poses.t.shape[0]
    p, rot = jnp.asarray(poses.p), jnp.asarray(poses.rot)
    args = (theta, n0, p, rot, jnp.ones(N, bool), 5e-5)
    th, g = (np.asarray(v) for v in grow_face_hypotheses(*args, n_fit=64, method="newton"))
    th_lm, _ = (np.asarray(v) for v in grow_face_hypotheses(*args, n_fit=64))
    for h in range(2):
        # the returned gaps are the face gaps of the returned theta
        g_ref = np.asarray(estimate.face_residuals(jnp.asarray(th[h]), (n0[h], p, rot, jnp.ones(N, bool))))
        np.testing.assert_allclose(g[h], g_ref, rtol=0, atol=1e-12)
    # both refits land on the same plane and peg
    np.testing.assert_allclose(th[:, 3:], th_lm[:, 3:], rtol=2e-3)


def test_grow_newton_round_is_scipys_minimum(face_trial):
    """One growth round: the inliers of the start, spread to n_fit, then the Newton refit.
    scipy's least_squares (lm, tight) on the same samples neither improves on it from its
    result nor finds a lower minimum from the start."""
    from scipy.optimize import least_squares

    tr, poses = face_trial
    theta, n0, _ = _starts(tr)
    p, rot = jnp.asarray(poses.p), jnp.asarray(poses.rot)
    N = poses.t.shape[0]
    sigma, n_fit = 5e-5, 64
    th, _ = grow_face_hypotheses(theta, n0, p, rot, jnp.ones(N, bool), sigma, rounds=1, n_fit=n_fit, method="newton")
    th = np.asarray(th)
    a = np.asarray(poses.rot)[:, :, 2]
    for h in range(2):
        args_all = (n0[h], p, rot, jnp.ones(N, bool))
        g0 = np.asarray(estimate.face_residuals(theta[h], args_all))
        nrm = np.asarray(normal_from_angles(theta[h, :2], n0[h]))
        inl = (np.abs(g0) < 3 * sigma) & (-(a @ nrm) > 0.5)
        idx, used = (np.asarray(v) for v in spread_subset(jnp.asarray(inl), n_fit))
        idx = idx[used]
        sub = (n0[h], p[idx], rot[idx], jnp.ones(idx.size, bool))

        def fun(x, sub=sub):
            return np.asarray(estimate.face_residuals(jnp.asarray(x), sub))

        cost = 0.5 * np.sum(fun(th[h]) ** 2)
        kw = dict(method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=20000)
        polish = least_squares(fun, th[h], **kw)
        fresh = least_squares(fun, np.asarray(theta[h]), **kw)
        assert polish.cost >= cost * (1 - 1e-8)
        assert cost <= fresh.cost * (1 + 1e-8)


def _lm_problems(face_trial, H=37, seed=0):
    """H face-model problems on spread subsets of the trial's face samples, from starts
    perturbed by very different amounts: some lanes converge in a few iterations, some
    run long, some use up the budget."""
    from contactjax.lm import levenberg_marquardt

    tr, poses = face_trial
    theta, n0, _ = _starts(tr)
    rng = np.random.default_rng(seed)
    face = np.flatnonzero(np.asarray(tr.state) == 2)
    p, rot = np.asarray(poses.p), np.asarray(poses.rot)
    k = 48
    idx = np.stack([np.sort(rng.choice(face, k, replace=False)) for _ in range(H)])
    used = rng.random((H, k)) > 0.1
    scale = np.geomspace(1e-4, 3.0, H)[:, None] * np.array([0.05, 0.05, 2e-3, 2e-3, 5e-3])
    x0 = np.asarray(theta[0])[None] + scale * rng.standard_normal((H, 5))
    lane_args = (jnp.asarray(np.repeat(np.asarray(n0[:1]), H, 0)), jnp.asarray(p[idx]), jnp.asarray(rot[idx]),
                 jnp.asarray(used))
    ref = jax.jit(jax.vmap(lambda x, a: levenberg_marquardt(estimate.face_residuals, x, a, max_iter=30,
                                                            jac=estimate.face_jacobian)))(jnp.asarray(x0), lane_args)
    return jnp.asarray(x0), lane_args, ref


# a group of whole SIMD vectors, one that does not divide the lanes, a first phase of none and
# one of the whole budget (groups of 8 and of more than the pending lanes left the default run
# for CI time: a case is ~7 s of compiling; test_grow_lanes_equal_per_hypothesis_growth runs groups of 8)
@pytest.mark.parametrize("first,group", [(15, 16), (6, 5), (0, 37), (30, 16)])
def test_lm_lanes_equal_one_loop_over_all_lanes(face_trial, first, group):
    """All lanes for `first` iterations, then the unfinished ones `group` at a time: every
    lane's solution is the one a single loop over all lanes (facelm.face_lm_lanes) gives it,
    to the last bits with groups of whole SIMD vectors (multiples of lmlanes.LANE_MULTIPLE), to
    rounding with others (groups that do not divide the lanes, a first phase of none or all of
    the budget); and the minimum of `vmap(levenberg_marquardt)`, whose sums are taken in another
    order: the same cost to 1e-9 on the lanes it converges, the same parameters to ~1e-6 in the
    flat (R, L) valley."""
    from contactjax import facelm, lmlanes
    from contactjax.hypotheses import _lm_lanes

    x0, lane_args, ref = _lm_problems(face_trial)
    it = np.asarray(ref.iterations)
    # the problems are mixed: lanes that stop early, lanes that need the second phase,
    # lanes that use the whole budget
    assert np.sum(it <= 15) >= 10 and np.sum(it > 15) >= 10 and np.any(it == 30)
    # _lm_lanes takes the samples component-major with the lanes last (3, k, H)
    n0s, p, rot, used = lane_args
    P, A = jnp.moveaxis(p, 0, -1).swapaxes(0, 1), jnp.moveaxis(rot[:, :, :, 2], 0, -1).swapaxes(0, 1)
    x = np.asarray(jax.jit(lambda x0, n0s, P, A, m: _lm_lanes(x0, n0s, P, A, m, 30, first, group))(x0, n0s, P, A, used.T))
    H = x0.shape[0]
    pad = -H % lmlanes.LANE_MULTIPLE
    padded = lambda v: jnp.concatenate([v, jnp.repeat(v[..., -1:], pad, axis=-1)], axis=-1)  # noqa: E731
    one = jax.jit(lambda *a: facelm.face_lm_lanes(*a, max_iter=30))(
        padded(x0.T), padded(n0s.T), padded(P), padded(A), padded(used.T))
    x_one = np.asarray(one[0]).T[:H]
    # lanes in whole SIMD vectors (groups of multiples of 8) agree to the last bits (the
    # compiler may vectorise a block size otherwise: lmlanes.LANE_MULTIPLE), others to rounding
    tight = group % lmlanes.LANE_MULTIPLE == 0
    np.testing.assert_allclose(x, x_one, rtol=1e-12 if tight else 1e-9, atol=1e-15 if tight else 1e-12)

    def cost(th, h):
        r = estimate.face_residuals(jnp.asarray(th), (n0s[h], p[h], rot[h], used[h]))
        return 0.5 * float(jnp.sum(r * r))

    conv = np.flatnonzero((np.asarray(ref.status) == 0) & (it < 30))
    assert conv.size >= 20
    for h in conv:
        assert cost(x[h], h) == pytest.approx(cost(ref.x[h], h), rel=1e-9), h
    np.testing.assert_allclose(x[conv], np.asarray(ref.x)[conv], rtol=1e-5, atol=1e-8)


def test_grow_lanes_equal_per_hypothesis_growth(face_trial):
    """The 'lm' growth (every hypothesis in lanes, `_lm_lanes` refits) against the
    per-hypothesis `_grow_one` under vmap, for a subset refit and an all-sample one (groups of
    8, so the second phase runs)."""
    from contactjax.hypotheses import _grow_lm_lanes, _grow_one

    tr, poses = face_trial
    theta, n0, _ = _starts(tr)
    rng = np.random.default_rng(4)
    H = 20
    theta = jnp.asarray(np.repeat(np.asarray(theta), H // 2, 0) + 2e-3 * rng.standard_normal((H, 5)) * [5, 5, 1, 1, 1])
    n0 = jnp.asarray(np.repeat(np.asarray(n0), H // 2, 0))
    N = poses.t.shape[0]
    p, rot = jnp.asarray(poses.p), jnp.asarray(poses.rot)
    valid = jnp.asarray(rng.random(N) > 0.05)
    for n_fit in (64, N):
        ref = jax.jit(jax.vmap(lambda t, n, k=n_fit: _grow_one(t, n, p, rot, valid, 5e-5, 3, 30, 3.0, k)))(theta, n0)
        out = jax.jit(lambda t, n, k=n_fit: _grow_lm_lanes(t, n, p, rot, valid, 5e-5, 3, 30, 3.0, k, 8, 8))(theta, n0)
        if n_fit == 64:
            # both tiers of the subset refit: hypotheses with at most 32 inliers refit on 32
            # slots (the same samples in the same order), the others on 64
            inl = np.sum((np.abs(np.asarray(ref[1])) < 3 * 5e-5) & np.asarray(valid), axis=1)
            assert np.sum(inl <= 32) >= 3 and np.sum(inl > 32) >= 3
        # the lanes' LM (facelm) takes its sums in another order than levenberg_marquardt's
        # matrix products, and the unconverged lanes of the flat (R, L) valley carry that on:
        # measured up to 1e-6 relative in theta and 2e-7 m in the gaps (the noise is 5e-5 m)
        np.testing.assert_allclose(np.asarray(out[0]), np.asarray(ref[0]), rtol=1e-5, atol=1e-7)
        np.testing.assert_allclose(np.asarray(out[1]), np.asarray(ref[1]), rtol=0, atol=2e-6)


def test_grow_method_errors():
    th = jnp.zeros((1, 5))
    n0 = jnp.array([[0.0, 0.0, 1.0]])
    p, rot = jnp.zeros((8, 3)), jnp.broadcast_to(jnp.eye(3), (8, 3, 3))
    with pytest.raises(ValueError, match="method must be one of"):
        grow_face_hypotheses(th, n0, p, rot, jnp.ones(8, bool), 1e-4, method="bfgs")
    with pytest.raises(ValueError, match="n_fit must be an int"):
        grow_face_hypotheses(th, n0, p, rot, jnp.ones(8, bool), 1e-4, n_fit=None, method="newton")
    from contactjax.segment import AnalysisConfig, AnalysisError

    with pytest.raises(AnalysisError, match="key 'grow_method'"):
        AnalysisConfig(grow_method="bfgs")


def test_plane_ranking_scores_only_what_the_best_need(face_trial, monkeypatch, capsys):
    """Pass 1's ranking of plane hypotheses (`segment._rank_planes`, which stops scoring once
    the rest cannot reach the best `keep`) against scoring every hypothesis and sorting:
    the same best `keep`, in the same order, ties included (duplicated hypotheses), with
    unphysical pegs and non-finite gaps left out; and it does stop early."""
    from contactjax.geometry import tangent_basis
    from contactjax import segment
    from contactjax.segment import _plane_score, _rank_planes

    tr, poses = face_trial
    _, _, (n, d, R, L) = _starts(tr)
    p, rot = np.asarray(poses.p), np.asarray(poses.rot)
    a = rot[:, :, 2]
    N = p.shape[0]
    valid = np.ones(N, bool)
    valid[::17] = False
    sigma = 5e-5
    e1, e2 = (np.asarray(v) for v in tangent_basis(jnp.asarray(n)))
    rng = np.random.default_rng(5)
    rows = []
    for k in range(48):
        # from the true plane and peg to planes tilted and shifted far off
        s = [0.0, 1e-3, 1e-2, 0.1][k % 4] * rng.standard_normal(5)
        nh = n + s[0] * e1 + s[1] * e2
        rows.append((nh / np.linalg.norm(nh), d + 2e-2 * s[2], R * (1 + s[3]), L * (1 + s[4])))
    rows += rows[:12]  # duplicates: equal scores, ranked by index
    rows.append((n, d, 0.2, L))  # no physical peg
    rows.append((n, d, R, L))  # non-finite gaps below
    normals = np.stack([r[0] for r in rows])
    thg = np.array([[0.0, 0.0, dh, Rh, Lh] for _, dh, Rh, Lh in rows])
    u = a @ normals.T  # (N, H)
    g = (p @ normals.T + thg[:, 4] * u - thg[:, 2] - thg[:, 3] * np.sqrt(np.maximum(1 - u * u, 0))).T
    g[-1, 5] = np.nan
    H = len(rows)

    brute = []
    for h in range(H - 2):
        score = _plane_score(p, a, valid, normals[h], g[h], thg[h, 3], thg[h, 4], sigma)
        if score is not None:
            brute.append((score, h))
    brute.sort(key=lambda x: (-x[0], x[1]))
    assert len(brute) >= 20 and len({s for s, _ in brute}) >= 5
    assert brute[0][0] == brute[1][0]  # the best is tied with its duplicate
    for keep in (1, 2, 6, 13, H):
        got = _rank_planes(p, a, valid, thg, g, normals, sigma, keep)
        assert got[:keep] == brute[:keep], keep
        assert all(x in brute for x in got)
    assert len(_rank_planes(p, a, valid, thg, g, normals, sigma, 1)) < len(brute)

    # CONTACTJAX_DEBUG: each scored hypothesis' line names it and the window it grew from
    monkeypatch.setattr(segment, "_DEBUG", True)
    centres = 3 * np.arange(H) + 7
    assert _rank_planes(p, a, valid, thg, g, normals, sigma, H, centres=centres) == brute
    lines = [s for s in capsys.readouterr().out.splitlines() if s.strip().startswith("hyp")]
    assert len(lines) == len(brute)  # one for each hypothesis with a score
    for h in {brute[0][1], brute[1][1], brute[-1][1]}:
        assert sum(s.strip().startswith(f"hyp {h} (window at sample {3 * h + 7}):") for s in lines) == 1


def _tilted_axes(tilt_deg: float, k: int) -> np.ndarray:
    """``k`` peg axes tilted ``tilt_deg`` from ``-z`` (about x)."""
    t = np.radians(tilt_deg)
    return np.tile([0.0, np.sin(t), -np.cos(t)], (k, 1))


@pytest.mark.parametrize("tilt_deg, depth, expected", [
    # 2 R sin(tilt) against depth + 3 sigma + 0.1 R = depth + 0.65 mm (R 5 mm, sigma 50 um)
    (0.0, 2e-3, 20.0),  # in the hole along n: nothing subtracted
    (20.0, 2e-3, 20.0 - 2 * 30),  # 3.42 mm > 2.65 mm: the rim would straddle the face
    (20.0, 3e-3, 20.0),  # 3.42 mm < 3.65 mm: a tilted entry this deep is possible
    (6.0, 3e-4, 20.0 - 2 * 30),  # 1.05 mm > 0.95 mm
    (4.0, 3e-4, 20.0),  # 0.70 mm < 0.95 mm
])
def test_plane_score_aligned_counts_samples_too_tilted_to_be_in_the_hole(tilt_deg, depth, expected):
    """`_plane_score(aligned=True)` also subtracts twice each sample below the plane whose
    bottom rim would straddle the face (2 R sin(tilt) > depth + 3 sigma + 0.1 R), computed
    here by hand on a plane z = 0; ``aligned=False`` does not look at the tilt."""
    from contactjax.segment import _plane_score

    R, L, sigma = 5e-3, 0.1, 5e-5
    n = np.array([0.0, 0.0, 1.0])
    # 20 samples on the face, 3 R beside the hole; 30 below it, their peg bottoms over the hole
    a_on = _tilted_axes(10.0, 20)
    a_pen = _tilted_axes(tilt_deg, 30)
    b_on = np.tile([3 * R, 0.0, 0.0], (20, 1))
    b_pen = np.column_stack([np.linspace(-0.2, 0.2, 30) * R, np.zeros(30), np.full(30, -depth)])
    a = np.concatenate([a_on, a_pen])
    p = np.concatenate([b_on, b_pen]) - L * a
    gh = np.concatenate([np.zeros(20), np.full(30, -depth)])
    valid = np.ones(50, bool)
    assert _plane_score(p, a, valid, n, gh, R, L, sigma) == 20.0
    assert _plane_score(p, a, valid, n, gh, R, L, sigma, aligned=True) == expected


def test_grow_subset_tiers_equal_one_subset_refit(face_trial):
    """The 'lm' growth refits hypotheses with at most n_fit / 2 inliers on n_fit / 2 slots
    and the others on n_fit: against `_grow_one` on n_fit slots for all, with hypotheses
    whose inlier counts fall in every range (few, up to n_fit / 2, up to n_fit, more)."""
    from contactjax.hypotheses import _grow_lm_lanes, _grow_one

    tr, poses = face_trial
    theta, n0, _ = _starts(tr)
    rng = np.random.default_rng(4)
    H, n_fit, sigma = 24, 64, 5e-5
    scale = np.geomspace(1e-5, 2e-3, H)[:, None] * np.array([5, 5, 1, 1, 1])
    theta = jnp.asarray(np.asarray(theta)[:1] + scale * rng.standard_normal((H, 5)))
    n0 = jnp.asarray(np.repeat(np.asarray(n0)[:1], H, 0))
    N = poses.t.shape[0]
    p, rot = jnp.asarray(poses.p), jnp.asarray(poses.rot)
    valid = jnp.asarray(rng.random(N) > 0.05)
    counts = []
    for rounds in range(3):
        th, g = jax.jit(jax.vmap(lambda t, n, r=rounds: _grow_one(t, n, p, rot, valid, sigma, r, 30, 3.0, n_fit)))(
            theta, n0)
        into = -np.asarray(rot)[:, :, 2] @ np.asarray(_normals(th[:, :2], n0)).T > 0.5  # (N, H)
        counts.append(np.sum((np.abs(np.asarray(g)) < 3 * sigma) & np.asarray(valid) & into.T, axis=1))
    counts = np.concatenate(counts)  # every round's inlier count of every hypothesis
    for lo, hi in ((8, n_fit // 2), (n_fit // 2 + 1, n_fit), (n_fit + 1, N)):
        assert np.sum((counts >= lo) & (counts <= hi)) >= 2, (lo, hi, counts)
    ref = jax.jit(jax.vmap(lambda t, n: _grow_one(t, n, p, rot, valid, sigma, 3, 30, 3.0, n_fit)))(theta, n0)
    out = jax.jit(lambda t, n: _grow_lm_lanes(t, n, p, rot, valid, sigma, 3, 30, 3.0, n_fit))(theta, n0)
    # the same samples in the same order; the lanes' sums (facelm) are taken in another order
    # than levenberg_marquardt's, and an unconverged LM carries that on. The discrete outcome,
    # every hypothesis' inliers, is the same; the parameters agree to 1e-7 (rad, m: far below
    # the noise's effect, 5e-5 m) where the peg is plausible (L < 0.3 m); a lane that wandered
    # off along the valley where d and L trade off (here L ~ 0.67 m) has the same cost to 1e-4
    th_o, th_r, g_o, g_r = (np.asarray(v) for v in (out[0], ref[0], out[1], ref[1]))
    inl_o, inl_r = np.abs(g_o) < 3 * sigma, np.abs(g_r) < 3 * sigma
    assert np.array_equal(inl_o, inl_r)
    plausible = (th_r[:, 4] < 0.3) & (th_r[:, 4] > 0)
    assert plausible.sum() >= H - 3
    np.testing.assert_allclose(th_o[plausible], th_r[plausible], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(g_o[plausible], g_r[plausible], rtol=0, atol=2e-6)
    v = np.asarray(valid)
    for h in np.flatnonzero(~plausible):
        use = inl_r[h] & v
        assert np.sum(g_o[h, use] ** 2) == pytest.approx(np.sum(g_r[h, use] ** 2), rel=1e-4), h
