"""The joint pooled fit on per-state sample blocks (segment.sample_blocks,
_state_residuals, _joint_fit_blocks, _joint_fit_trim) against the all-sample masked
residuals and scipy's least_squares on the same problem."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from contactjax import estimate, segment
from contactjax.geometry import tangent_basis
from contactjax.simulate import SimConfig, simulate_trial


@pytest.mark.parametrize("counts", [(0, 0, 0), (5, 17, 40), (70, 10, 3), (20, 30, 50)])
def test_sample_blocks_gather_each_mask_in_order(counts):
    rng = np.random.default_rng(sum(counts))
    n = 128
    owner = rng.permutation(np.repeat([0, 1, 2, 3], [counts[0], counts[1], counts[2], n - sum(counts)]))
    masks = [owner == k for k in range(3)]
    p = rng.standard_normal((n, 3))
    rot = rng.standard_normal((n, 3, 3))
    blocks = segment.sample_blocks(p, rot, masks, n)
    for m, (pb, rb, used) in zip(masks, blocks):
        used = np.asarray(used)
        assert pb.shape[0] == (n // 2 if m.sum() <= n // 2 else n) == rb.shape[0] == used.shape[0]
        assert used.sum() == m.sum() and np.all(used[: m.sum()])
        np.testing.assert_array_equal(np.asarray(pb)[used], p[m])
        np.testing.assert_array_equal(np.asarray(rb)[used], rot[m])


@pytest.fixture(scope="module")
def segmented():
    cfg = SimConfig.preset("medium", rate=25.0, sequence="likely", contact_point="fixed")
    tr = simulate_trial(np.random.default_rng(5), cfg, name="blocks")
    poses = estimate.prepare_poses(tr)
    state = np.asarray(tr.state)[: poses.t.shape[0]] if tr.state.shape[0] == poses.t.shape[0] else None
    assert state is not None
    t = tr.truth
    n = np.asarray(t["hole_axis"], float)
    e1, e2 = (np.asarray(v) for v in tangent_basis(jnp.asarray(n)))
    c = np.asarray(t["hole_center"], float)
    truth = np.array([0.0, 0.0, n @ c, t["peg_radius"], t["peg_length"], c @ e1, c @ e2, t["hole_radius"]])
    return poses, [state == k for k in (2, 3, 4)], n, truth


def test_block_residuals_equal_masked_all_sample_residuals(segmented):
    poses, masks, n0, truth = segmented
    N = poses.t.shape[0]
    theta = truth + np.array([1e-3, -2e-3, 1e-4, 2e-4, 1e-3, 3e-4, -2e-4, 1e-4])
    scales = jnp.asarray([5e-5, 6e-5, 2e-4])
    full = np.asarray(segment._joint_residuals(jnp.asarray(theta), (jnp.asarray(n0), jnp.asarray(poses.p), jnp.asarray(poses.rot), *(jnp.asarray(m) for m in masks), scales)))
    blocks = segment.sample_blocks(poses.p, poses.rot, masks, N)
    blk = np.asarray(segment._state_residuals(jnp.asarray(theta), jnp.asarray(n0), blocks, scales))
    sizes = [b[0].shape[0] for b in blocks]
    g2, g3, r4 = np.split(blk, [sizes[0], sizes[0] + sizes[1]])
    u = [np.asarray(b[2]) for b in blocks]
    np.testing.assert_array_equal(g2[u[0]], full[:N][masks[0]])
    np.testing.assert_array_equal(g3[u[1]], full[N : 2 * N][masks[1]])
    np.testing.assert_array_equal(r4.reshape(-1, 2)[u[2]], full[2 * N :].reshape(N, 2)[masks[2]])
    assert np.all(blk[np.concatenate([~u[0], ~u[1], np.repeat(~u[2], 2)])] == 0)


def test_block_fits_reach_scipys_minimum(segmented):
    from scipy.optimize import least_squares

    poses, masks, n0, truth = segmented
    N = poses.t.shape[0]
    scales = jnp.asarray([5e-5, 6e-5, 2e-4])
    start = truth * np.array([1, 1, 1, 1.03, 0.97, 1, 1, 1.02]) + np.array([2e-3, -1e-3, 2e-4, 0, 0, 5e-4, -5e-4, 0])
    blocks = segment.sample_blocks(poses.p, poses.rot, masks, N)
    th_b, cost_b = (np.asarray(v) for v in segment._joint_fit_blocks(jnp.asarray(start[None]), jnp.asarray(n0), blocks, scales, jnp.ones(8, bool)))
    th_t, res_t, r_all = segment._joint_fit_trim(jnp.asarray(start), jnp.asarray(n0), blocks, scales, jnp.asarray(poses.p), jnp.asarray(poses.rot))
    args = (jnp.asarray(n0), jnp.asarray(poses.p), jnp.asarray(poses.rot), *(jnp.asarray(m) for m in masks), scales)

    resid = jax.jit(segment._joint_residuals)  # scipy calls it thousands of times

    def fun(x):
        return np.asarray(resid(jnp.asarray(x), args))

    ref = least_squares(fun, start, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=20000)
    for th, cost in ((th_b[0], cost_b[0]), (np.asarray(th_t), float(res_t.cost))):
        assert cost <= ref.cost * (1 + 1e-7)
        # the fit's own cost is the all-sample masked cost at its theta
        np.testing.assert_allclose(0.5 * np.sum(fun(th) ** 2), cost, rtol=1e-9)
    # r_all: unscaled residuals of every sample at the trimmed fit
    ones = jnp.ones(N, bool)
    ref_all = segment._joint_residuals(th_t, (jnp.asarray(n0), jnp.asarray(poses.p), jnp.asarray(poses.rot), ones, ones, ones, jnp.ones(3)))
    np.testing.assert_allclose(np.asarray(r_all), np.asarray(ref_all), rtol=0, atol=1e-13)


def _blocks_with_degenerate_samples(segmented):
    """Per-state blocks of the simulated trial plus, in the tilted-entry block, one sample with
    the peg exactly along the face normal (no unique highest rim point) and one whose highest
    rim point lies exactly on the hole axis of ``theta`` (no gradient of the radial distance)."""
    poses, masks, n0, truth = segmented
    N = poses.t.shape[0]
    theta = truth + np.array([1e-3, -2e-3, 1e-4, 2e-4, 1e-3, 3e-4, -2e-4, 1e-4])
    (p2, r2, m2), (p3, r3, m3), (p4, r4, m4) = (tuple(np.array(x) for x in b) for b in segment.sample_blocks(poses.p, poses.rot, masks, N))
    n = np.asarray(segment.normal_from_angles(jnp.asarray(theta[:2]), jnp.asarray(n0)))
    e1, e2 = (np.asarray(v) for v in tangent_basis(jnp.asarray(n)))
    R, L, Rh = theta[3], theta[4], theta[7]
    c = theta[2] * n + theta[5] * e1 + theta[6] * e2
    r3[0] = np.stack([e1, -e2, -n], axis=1)  # tool z = -n exactly
    p3[0] = c + 0.5 * Rh * e1 + 2e-3 * n - L * r3[0][:, 2]
    a = r3[1][:, 2]
    w = n - (n @ a) * a
    w /= np.linalg.norm(w)
    p3[1] = (c - 1e-3 * n) - L * a - R * w  # highest rim point on the axis, 1 mm deep
    m3[:2] = True
    blocks = tuple(tuple(jnp.asarray(x) for x in b) for b in ((p2, r2, m2), (p3, r3, m3), (p4, r4, m4)))
    return blocks, jnp.asarray(n0), jnp.asarray(theta)


def test_state_jacobian_vs_jacfwd_and_central_differences(segmented):
    blocks, n0, theta = _blocks_with_degenerate_samples(segmented)
    scales = jnp.asarray([5e-5, 6e-5, 2e-4])

    @jax.jit
    def fun(x):
        return segment._state_residuals(x, n0, blocks, scales)

    J = np.asarray(segment._state_jacobian(theta, n0, blocks, scales))
    ref = np.asarray(jax.jacfwd(fun)(theta))
    assert J.shape == ref.shape and np.all(np.isfinite(J))
    np.testing.assert_allclose(J, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())
    # central differences, independent of autodiff (the degenerate rows are not smooth there)
    M2 = blocks[0][0].shape[0]
    h = np.array([1e-7, 1e-7, 1e-9, 1e-9, 1e-9, 1e-9, 1e-9, 1e-9])
    fd = np.stack([(np.asarray(fun(theta + h[k] * e)) - np.asarray(fun(theta - h[k] * e))) / (2 * h[k])
                   for k, e in enumerate(np.eye(8))], axis=1)
    smooth = np.ones(J.shape[0], bool)
    smooth[[M2, M2 + 1]] = False
    np.testing.assert_allclose(J[smooth], fd[smooth], rtol=0, atol=2e-5 * np.abs(fd).max())
    # the degenerate samples: zero where there is no gradient, -1/s3 for Rh
    assert np.all(J[M2 + 1, :7] == 0.0) and J[M2 + 1, 7] == pytest.approx(-1.0 / 6e-5)
    # unused slots of a block have zero rows
    used = np.concatenate([np.asarray(blocks[0][2]), np.asarray(blocks[1][2]), np.repeat(np.asarray(blocks[2][2]), 2)])
    assert np.all(J[~used] == 0.0)


@pytest.mark.parametrize("free", [(5, 6, 7), (0, 1, 2, 3), (5, 6)])
def test_block_fit_of_a_subset_reaches_scipys_minimum_of_the_reduced_problem(segmented, free):
    """The staged multi-start's stages: ``free`` fits those parameters, holds the others at
    the start, and reaches scipy's minimum of the reduced problem; a state the stage holds
    off (present, all masked) leaves the fit as an empty block would."""
    from scipy.optimize import least_squares

    poses, masks, n0, truth = segmented
    N = poses.t.shape[0]
    scales = jnp.asarray([5e-5, 6e-5, 2e-4])
    start = truth * np.array([1, 1, 1, 1.03, 0.97, 1, 1, 1.02]) + np.array([2e-3, -1e-3, 2e-4, 0, 0, 5e-4, -5e-4, 0])
    blocks = segment.sample_blocks(poses.p, poses.rot, masks, N)
    empty = tuple(x[:0] for x in blocks[0])
    use = [0] if free[0] == 0 else [1, 2] if 7 in free else [2]
    layout = tuple(b if k in use else empty for k, b in enumerate(blocks))
    mask = jnp.asarray(np.isin(np.arange(8), free))
    fit = jax.jit(segment._joint_fit_blocks)
    th, cost = (np.asarray(v) for v in fit(jnp.asarray(start[None]), jnp.asarray(n0), layout, scales, mask))
    idx = np.array(free)
    fixed = np.setdiff1d(np.arange(8), idx)
    np.testing.assert_array_equal(th[0, fixed], start[fixed])
    resid = jax.jit(lambda x: segment._state_residuals(jnp.asarray(start).at[idx].set(x), jnp.asarray(n0), layout, scales))
    ref = least_squares(lambda x: np.asarray(resid(x)), start[idx], method="lm",
                        xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=20000)
    assert ref.cost < 0.5 * float(np.sum(np.asarray(resid(start[idx])) ** 2))  # the start is not the minimum
    assert cost[0] <= ref.cost * (1 + 1e-7)
    np.testing.assert_allclose(th[0, idx], ref.x, rtol=1e-5, atol=1e-9)
    if free == (5, 6):  # the pipeline's first stage: the wall block present but held off
        off = (empty, (blocks[1][0], blocks[1][1], jnp.zeros_like(blocks[1][2])), blocks[2])
        th_off, cost_off = (np.asarray(v) for v in fit(jnp.asarray(start[None]), jnp.asarray(n0), off, scales, mask))
        np.testing.assert_allclose(th_off, th, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(cost_off, cost, rtol=1e-12)
