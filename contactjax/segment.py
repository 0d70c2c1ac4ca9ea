"""Multi-pass segmentation and pooled property estimation (the full pipeline).

Pass 1 fits the face model with a free plane, radius and length to every
window and separates *face* from *everything else* with a two-state HMM; the
face samples are pooled to estimate the plane, R and L. Pass 2 fixes them and
segments all four states (wall and inserted models fitted per window, signed
face gap and tilt per sample). The tilted-entry samples are pooled to estimate
the hole; later passes use the fully known geometry and alternate pooled
estimation and segmentation until the segmentation stops changing. Final
properties come from one joint pooled fit with Gauss–Newton covariances.
"""

from __future__ import annotations

import os
import time
import warnings
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from . import contacts, determinism, hmm, task
from .blas import with_single_threaded_blas
from .estimate import (
    PegPlane,
    Poses,
    face_jacobian,
    face_residuals,
    fit_face_windows,
    fit_hole_windows,
    hole_centre,
    bucket_size,
    hold_nearest,
    make_windows,
    nearest_window,
    pad_poses,
    prepare_poses,
    sliding_min,
    wall_circle_jacobian,
    window_half,
    window_step,
)
from .geometry import dot3, normal_from_angles, safe_sqrt, tangent_basis
from .hypotheses import GROW_METHODS, grow_face_hypotheses
from .io import Trial, check_trial
from .lm import levenberg_marquardt
from .lockstep import batchable
from .results import Result
from .steps import nearest_steps, steps_within


@dataclass(frozen=True)
class AnalysisConfig:
    """Settings of :func:`analyze` (SI units).

    - `window_s`: window length (s) of the moving-window fits.
    - `max_rate`: data above this rate (Hz) is averaged in blocks of the whole number of
      samples within ``1 / max_rate`` s (:func:`contactjax.estimate.analysis_block`): at
      ``2 max_rate`` and above down to between ``max_rate`` and ``2 max_rate``.
    - `cond_max`: windows whose column-normalised Jacobian condition number
      exceeds this are missing observations.
    - `preset`: transition preset for passes >= 2, ``"flexible"`` (HMM-2f) or ``"rigid"`` (HMM-2r).
    - `mean_duration`: expected time (s) spent in one contact state.
    - `min_duration`: shortest time (s) a state can last in passes >= 2 (each state
      becomes a chain of ``min_duration / dt`` sub-states, rounded to the nearest integer
      with ties down: 12 for 0.25 s at 50 Hz), so no segment is a one-sample detour.
    - `max_passes`: passes in all (>= 2); iteration stops early when the segmentation is unchanged.
    - `rh_ratio`: prior peg/hole radius ratio used before the hole is estimated.
    - `pool_margin_s`: samples this close (s) to a segment's ends are left out of the pooled
      fits (``floor(pool_margin_s / dt)`` samples at each end).
    - `lm_iterations`: Levenberg–Marquardt budget of one window fit.
    - `stride_s`: time (s) between the centres of neighbouring windows of the moving-window
      fits, as ``stride_s / dt`` analysis samples rounded with ties up (0: a window centred on every
      sample). With a stride of k > 1 samples only every k-th sample's window is fitted,
      at about 1/k of the window fits' cost, and each sample takes its nearest window's
      fit (the per-sample window diagnostics come in runs of about k equal values), as
      the task files' ``stride_s`` does for the generic engine. At most half a window.
    - `grow_method`: how pass 1's plane hypotheses are refitted as they grow over the
      trial: ``"lm"`` (Levenberg–Marquardt on plane, R and L, 30 iterations a round) or
      ``"newton"`` (exact-Newton steps on the normal with d, R and L solved exactly,
      all hypotheses at once: ~5x faster, converged, and on 1 of 30 benchmark trials a
      different plane wins; see benchmarks/README.md).
    """

    window_s: float = 0.5
    max_rate: float = 50.0
    cond_max: float = 1e4
    preset: str = "flexible"
    mean_duration: float = 2.0
    min_duration: float = 0.25
    pool_margin_s: float = 0.1
    max_passes: int = 5
    rh_ratio: float = 0.97
    lm_iterations: int = 30
    grow_method: str = "lm"
    stride_s: float = 0.0

    def __post_init__(self):
        _check_config(self)


_DEBUG = bool(os.environ.get("CONTACTJAX_DEBUG"))


#: fewest samples in one window
MIN_WINDOW_SAMPLES = 21


class AnalysisError(ValueError):
    """The trial cannot be analysed (e.g. too short for one window), or the
    :class:`AnalysisConfig` is impossible (the message names the setting)."""


def _check_config(cfg) -> None:
    """Raise :class:`AnalysisError` naming the first impossible setting of ``cfg``."""

    def bad(key, problem):
        raise AnalysisError(f"AnalysisConfig: key '{key}': {getattr(cfg, key)!r} {problem}")

    for key in ("window_s", "max_rate", "cond_max", "mean_duration", "rh_ratio"):
        v = getattr(cfg, key)
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
            bad(key, "is not a number")
        if not (np.isfinite(v) and v > 0):
            bad(key, "must be a positive finite number")
    for key in ("min_duration", "pool_margin_s", "stride_s"):
        v = getattr(cfg, key)
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not (np.isfinite(v) and v >= 0):
            bad(key, "must be a finite number >= 0")
    if cfg.min_duration >= cfg.mean_duration:
        bad("min_duration", f"must be shorter than mean_duration ({cfg.mean_duration!r} s)")
    if not cfg.rh_ratio < 1:
        bad("rh_ratio", "must be below 1 (peg radius / hole radius)")
    if not cfg.cond_max > 1:
        bad("cond_max", "must exceed 1 (condition numbers are >= 1)")
    if cfg.grow_method not in GROW_METHODS:
        bad("grow_method", f"is not one of {GROW_METHODS}")
    if cfg.preset not in ("flexible", "rigid"):
        bad("preset", "is not a transition preset (use 'flexible' or 'rigid')")
    for key, lo in (("max_passes", 2), ("lm_iterations", 1)):
        v = getattr(cfg, key)
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
            bad(key, f"must be an integer >= {lo}")


# --------------------------------------------------------------------------- per-sample features


@batchable
def _sample_features(p, rot, n, d, R, L, c, Rh):
    g2 = jax.vmap(contacts.face_gap, in_axes=(0, 0, None, None, None, None))(p, rot, n, d, R, L)
    g3 = jax.vmap(contacts.wall_gap, in_axes=(0, 0, None, None, None, None, None))(
        p, rot, n, c, R, L, Rh
    )
    tl = jax.vmap(contacts.tilt, in_axes=(0, None))(rot, n)
    return g2, g3, tl


def _decode(obs, obs_mask, table, log_init, log_trans, length=None, state_of=None):
    """Viterbi path (0-based states) of Gaussian emissions ``table`` on ``obs``.

    ``state_of`` maps sub-states of a duration-expanded chain to states (see
    :func:`task.expand_min_duration`); the path is returned in states.
    """
    means, log_scales = task.GaussianEmissions.table_arrays(table)
    K = means.shape[0]
    m = 1 if state_of is None else len(state_of) // K
    if m > 1 and np.array_equal(state_of, np.repeat(np.arange(K), m)):
        # the duration-expanded chain, decoded from its 4-state form with the structured
        # decoder: the dense chain's path, at O(K m) instead of O((K m)^2) work per step
        li4, lt4 = _collapse_min_duration(np.asarray(log_init), np.asarray(log_trans), K, m)
        le, mask = _log_emissions(obs, obs_mask, means, log_scales, np.arange(K))
        path, _ = _viterbi_md(li4, lt4, le, mask, length, min_duration=m)
        return np.asarray(path)
    cols = np.arange(K) if state_of is None else np.asarray(state_of)
    le, mask = _log_emissions(obs, obs_mask, means, log_scales, cols)
    path, _ = _viterbi(np.asarray(log_init), np.asarray(log_trans), le, mask, length)
    path = np.asarray(path)
    return path if state_of is None else np.asarray(state_of)[path]


def _collapse_min_duration(log_init_e, log_trans_e, K: int, m: int):
    """The (K,) and (K, K) log matrices that :func:`task.expand_min_duration` expanded
    (its entries are copies of them, so this is exact)."""
    last = np.arange(K) * m + m - 1
    lt = log_trans_e[np.ix_(last, np.arange(K) * m)]
    lt[np.arange(K), np.arange(K)] = log_trans_e[last, last]
    return log_init_e[last], lt


_viterbi = batchable(hmm.viterbi)


@batchable(static_argnames=("min_duration",))
def _viterbi_md(log_init, log_trans, log_emis, mask, length, min_duration: int):
    return hmm.viterbi_min_duration(log_init, log_trans, log_emis, min_duration, mask, length)


@batchable
def _log_emissions(obs, obs_mask, means, log_scales, cols):
    """Log emissions (T, len(cols)) of the states ``cols`` and the observable mask (T,)."""
    le = hmm.gaussian_log_emissions(obs, obs_mask, means, log_scales)[:, cols]
    # a sample no state can explain (or a NaN score) is a missing observation, not a dead end
    return le, hmm.observable_mask(le, obs_mask.any(axis=1))


def _hmm_matrices(preset: str, dt: float, cfg: AnalysisConfig):
    """Log initial/transition matrices of the 4-state task, expanded for the minimum duration."""
    m = max(1, nearest_steps(cfg.min_duration, dt, ties_up=False))
    A = task.transition_matrix(preset, dt, max(cfg.mean_duration - cfg.min_duration, dt))
    pi = task.initial_probabilities(preset)
    pe, Ae, state_of = task.expand_min_duration(pi, A, m)
    return task.safe_log(pe), task.safe_log(Ae), state_of


# --------------------------------------------------------------------------- pooled fits


def _robust_scale(r: np.ndarray) -> float:
    med = np.median(r)
    return float(1.4826 * np.median(np.abs(r - med)))


@batchable
def _face_pool_step(theta0, n0, p, rot, mask):
    res = levenberg_marquardt(face_residuals, theta0, (n0, p, rot, mask), max_iter=50, jac=face_jacobian)
    return res, face_residuals(res.x, (n0, p, rot, jnp.ones(mask.shape, bool)))


def _pooled_lm(step, theta0, sel: np.ndarray, rounds: int = 3, k: float = 4.0):
    """Robust pooled LM: fit, trim residuals beyond ``k`` robust sigmas, refit."""
    inl = sel.copy()
    res = None
    for _ in range(rounds):
        res, r_all = step(theta0, inl)
        theta0 = res.x
        r_all = np.asarray(r_all)
        r_all = r_all.reshape(sel.shape[0], -1)[:, 0]
        s = max(_robust_scale(r_all[inl]), 1e-9)
        new = sel & (np.abs(r_all) < k * s)
        if new.sum() < 8 or np.array_equal(new, inl):
            break
        inl = new
    return res, inl


@batchable
def _face_gaps(p, rot, n, d, R, L):
    return jax.vmap(contacts.face_gap, in_axes=(0, 0, None, None, None, None))(p, rot, n, d, R, L)


#: 256-bit vectors: this dense vmap-of-LM (24 starts, 4 parameters) ran 1.13x slower at 512
@batchable(max_vector_width=256)
def _face_profile_L(starts, n0, p, rot, mask):
    """Face fits with the peg length held at each start's L: (thetas (S, 5), costs (S,))."""

    def one(th0):
        def fun(x, args):
            return face_residuals(jnp.concatenate([x, th0[4:]]), args)

        def jac(x, args):
            return face_jacobian(jnp.concatenate([x, th0[4:]]), args)[:, :4]

        res = levenberg_marquardt(fun, th0[:4], (n0, p, rot, mask), max_iter=50, jac=jac)
        return jnp.concatenate([res.x, th0[4:]]), res.cost

    return jax.vmap(one)(starts)


def pool_face(poses: Poses, sel: np.ndarray, n_init, R_init, L_init):
    """Pooled face-model fit over the selected samples: returns (PegPlane, cov (5,5), s, inliers)."""
    p = jnp.asarray(poses.p)
    rot = jnp.asarray(poses.rot)
    n0 = jnp.asarray(n_init)
    # d from the initial normal by the closed form, as a robust median
    g = np.asarray(_face_gaps(p, rot, n0, 0.0, R_init, L_init))
    d0 = float(np.median(g[sel]))
    theta0 = np.array([0.0, 0.0, d0, R_init, L_init])
    # profile over the peg length first: with L held, plane and R are well conditioned,
    # so the valley along which L, R and the tilt of the plane trade off cannot trap LM
    Ls = np.concatenate([L_init * np.geomspace(0.4, 2.5, 12), np.geomspace(0.02, 0.6, 12)])
    starts = np.repeat(theta0[None], len(Ls), axis=0)
    starts[:, 4] = Ls
    # on the selected samples only (gathered by sample_blocks): the masked rest adds nothing
    (pb, rotb, mb), = sample_blocks(poses.p, poses.rot, [sel], poses.p.shape[0])
    ths, costs = (np.asarray(v) for v in _face_profile_L(starts, n0, pb, rotb, mb))
    ok = np.isfinite(costs) & (ths[:, 3] > 0) & (ths[:, 3] < 0.05)
    if ok.any():
        theta0 = ths[np.flatnonzero(ok)[np.argmin(costs[ok])]]
    res, inl = _pooled_lm(lambda th, m: _face_pool_step(th, n0, p, rot, m), theta0, sel)
    th = np.asarray(res.x)
    n, r = (np.asarray(v) for v in _face_normal_residuals(res.x, n0, p, rot, inl))
    r = r[inl]
    s = float(np.sqrt(np.sum(r**2) / max(inl.sum() - 5, 1)))
    return (
        PegPlane(n=jnp.asarray(n), d=jnp.asarray(th[2]), R=jnp.asarray(th[3]), L=jnp.asarray(th[4])),
        s,
        inl,
    )


@batchable
def _face_normal_residuals(theta, n0, p, rot, mask):
    """Unit normal (3,) and masked face residuals (N,) of a face fit ``theta`` about ``n0``."""
    return normal_from_angles(theta[:2], n0), face_residuals(theta, (n0, p, rot, mask))


def _geometry_from_theta(theta, n0):
    n = normal_from_angles(theta[:2], n0)
    geom = PegPlane(n=n, d=theta[2], R=theta[3], L=theta[4])
    return geom, hole_centre(geom, theta[5], theta[6]), theta[7]


def _joint_residuals(theta, args):
    """Scaled residuals of every segmented sample under one shared geometry.

    theta = [beta1, beta2, d, R, L, cu, cv, Rh]. Face samples: face gap / s2;
    tilted entry: wall gap / s3; inserted: lateral offset of the bottom centre
    from the hole axis / s4 (the peg wobbles within the clearance, so this only
    locates the hole when the wall was never touched).
    """
    n0, p, rot, m2, m3, m4, scales = args
    return _state_residuals(theta, n0, ((p, rot, m2), (p, rot, m3), (p, rot, m4)), scales)


def _state_residuals(theta, n0, blocks, scales):
    """:func:`_joint_residuals` with each state's samples in its own block
    ``(p (M_k, 3), rot (M_k, 3, 3), mask (M_k,))``, k = face, wall, inserted; a block
    may be empty. **Returns:** ``[g2 / s2 (M_2,), g3 / s3 (M_3,), r4 / s4 (2 M_4,)]``."""
    (p2, rot2, m2), (p3, rot3, m3), (p4, rot4, m4) = blocks
    geom, c, Rh = _geometry_from_theta(theta, n0)
    n, d, R, L = geom.n, geom.d, geom.R, geom.L
    g2 = jax.vmap(contacts.face_gap, in_axes=(0, 0, None, None, None, None))(p2, rot2, n, d, R, L)
    g3 = jax.vmap(contacts.wall_gap, in_axes=(0, 0, None, None, None, None, None))(p3, rot3, n, c, R, L, Rh)
    e1, e2 = tangent_basis(n)
    lb = jax.vmap(contacts.lateral, in_axes=(0, None, None))(p4 + L * rot4[:, :, 2], n, c)
    r4 = jnp.stack([dot3(lb, e1), dot3(lb, e2)], axis=-1)
    return jnp.concatenate(
        [
            jnp.where(m2, g2, 0.0) / scales[0],
            jnp.where(m3, g3, 0.0) / scales[1],
            (jnp.where(m4[:, None], r4, 0.0) / scales[2]).reshape(-1),
        ]
    )


def _state_jacobian(theta, n0, blocks, scales):
    """Jacobian (M_2 + M_3 + 2 M_4, 8) of :func:`_state_residuals` in closed form (what
    ``jax.jacfwd`` gives, up to rounding): forward mode pushed eight tangents through every
    sample's rim geometry in each LM iteration of the joint fits.

    With ``n(beta)``, its tangent basis ``(e1, e2)`` and ``c = d n + cu e1 + cv e2``: the face
    gap as :func:`contactjax.estimate.face_jacobian`; the inserted residuals are
    ``b.e_k - (cu, cv)_k`` (``b = p + L a``), so ``d/d beta = b . d e_k / d beta``; the wall gap
    is ``|q| - Rh`` with ``q_k = A.e_k - (cu, cv)_k``, ``A = b + R w`` the highest rim point and
    ``w = unit(n - (n.a) a)``, so ``d w / d n = (I - w w^T)(I - a a^T) / |n - (n.a) a|`` (zero
    where the peg is along the normal, as the rim direction's fallback) and ``d|q| = q.dq/|q|``
    (zero on the axis, as safe_norm; the circle fit's :func:`contactjax.estimate.wall_circle_jacobian`).
    ``d n``, ``d e_k / d beta`` come from ``jax.jacfwd`` of the (sample-free) basis. Masked rows
    are zero.
    """
    (p2, rot2, m2), (p3, rot3, m3), (p4, rot4, m4) = blocks
    beta, R, L = theta[:2], theta[3], theta[4]

    def basis(b):
        n = normal_from_angles(b, n0)
        e1, e2 = tangent_basis(n)
        return n, e1, e2

    n, e1, e2 = basis(beta)
    dn, de1, de2 = jax.jacfwd(basis)(beta)  # (3, 2) each
    # face: face_jacobian's five columns (its beta columns are d n / d beta along p + (L + R u/s) a)
    J2 = face_jacobian(theta[:5], (n0, p2, rot2, m2))
    J2 = jnp.concatenate([J2, jnp.zeros((J2.shape[0], 3), J2.dtype)], axis=1) / scales[0]

    # tilted entry: |q| - Rh, q_k = A.e_k - (cu, cv)_k
    a3 = rot3[:, :, 2]
    y = n - dot3(n, a3)[:, None] * a3
    yy = dot3(y, y)
    ok = yy > 1e-24  # contacts.rim_direction_up's threshold
    ny = jnp.sqrt(jnp.where(ok, yy, 1.0))
    w = jnp.where(ok[:, None], y, rot3[:, :, 0]) / ny[:, None]
    A = p3 + L * a3 + R * w
    # d|q| / d (cu, cv, Rh) of the circle fit: -(unit q, zero on the axis), -1
    Jc = wall_circle_jacobian(theta[5:], (jnp.stack([dot3(A, e1), dot3(A, e2)], axis=1), m3))
    u1, u2 = -Jc[:, 0], -Jc[:, 1]

    def along(v):  # d|q| along a change v (N, 3) of A
        return u1 * dot3(v, e1) + u2 * dot3(v, e2)

    cols_b = []
    for j in range(2):
        t = dn[:, j]
        z = t - dot3(a3, t)[:, None] * a3
        dw = jnp.where(ok[:, None], (z - dot3(w, z)[:, None] * w) / ny[:, None], 0.0)
        cols_b.append(R * along(dw) + u1 * dot3(A, de1[:, j]) + u2 * dot3(A, de2[:, j]))
    zero3 = jnp.zeros_like(u1)
    J3 = jnp.concatenate([jnp.stack([cols_b[0], cols_b[1], zero3, along(w), along(a3)], axis=1), Jc], axis=1)
    J3 = jnp.where(m3[:, None], J3, 0.0) / scales[1]

    # inserted: b.e_k - (cu, cv)_k
    a4 = rot4[:, :, 2]
    b = p4 + L * a4
    zero4 = jnp.zeros((p4.shape[0],), theta.dtype)
    one4 = jnp.ones_like(zero4)
    r1 = jnp.stack([dot3(b, de1[:, 0]), dot3(b, de1[:, 1]), zero4, zero4, dot3(a4, e1), -one4, zero4, zero4], axis=1)
    r2 = jnp.stack([dot3(b, de2[:, 0]), dot3(b, de2[:, 1]), zero4, zero4, dot3(a4, e2), zero4, -one4, zero4], axis=1)
    J4 = jnp.where(m4[:, None, None], jnp.stack([r1, r2], axis=1), 0.0).reshape(-1, 8) / scales[2]
    return jnp.concatenate([J2, J3, J4], axis=0)


@batchable
def _joint_fit_blocks(thetas, n0, blocks, scales, free):
    """LM of the parameters where ``free`` (8,) is true, the others held at their start, on
    per-state sample blocks (:func:`_state_residuals`) from several starts (first axis of
    ``thetas``). ``free`` is an array, not a static choice, so the staged multi-start's
    stages share one compiled program per block layout (``lm.levenberg_marquardt``'s
    ``free``). **Returns:** ``(theta (S, 8), cost (S,))``."""

    def one(theta0):
        res = levenberg_marquardt(
            lambda x, a: _state_residuals(x, *a), theta0, (n0, blocks, scales), max_iter=80,
            jac=lambda x, a: _state_jacobian(x, *a), free=free,
        )
        return res.x, res.cost

    return jax.vmap(one)(thetas)


@batchable
def _joint_fit_trim(theta0, n0, blocks, scales, p, rot):
    """LM of all 8 parameters on per-state blocks (:func:`_state_residuals`); the
    unscaled residuals ``r_all`` of every sample of ``p, rot`` under the fit."""
    res = levenberg_marquardt(
        lambda x, a: _state_residuals(x, *a), theta0, (n0, blocks, scales), max_iter=80,
        jac=lambda x, a: _state_jacobian(x, *a),
    )
    ones = jnp.ones(p.shape[0], bool)
    r_all = _joint_residuals(res.x, (n0, p, rot, ones, ones, ones, jnp.ones(3)))
    return res.x, res, r_all


@batchable
def _recentre(theta, n0):
    """The joint fit ``theta`` about ``n0`` re-expressed about its own normal ``n``.

    **Returns:** ``(theta (8,) with beta = 0, n (3,), hole centre c (3,))``.
    """
    geom, c, Rh = _geometry_from_theta(theta, n0)
    e1, e2 = tangent_basis(geom.n)
    zero = jnp.zeros((), theta.dtype)
    return jnp.stack([zero, zero, geom.d, geom.R, geom.L, c @ e1, c @ e2, Rh]), geom.n, c


def _outputs(theta, n0):
    """Reported quantities of a joint fit: ``[R, L, Rh, c (3), n (3)]``."""
    geom, c, Rh = _geometry_from_theta(theta, n0)
    return jnp.concatenate([theta[3:5], theta[7:8], c, geom.n])


@batchable
def _outputs_and_jacobian(theta, n0):
    return _outputs(theta, n0), jax.jacfwd(_outputs)(theta, n0)


#: multiplicative starts for the peg length in the joint pooled fit
L_STARTS = (0.7, 0.85, 1.0, 1.2, 1.45)

#: most samples of each state the joint fit's staged multi-start uses (``None``: all)
POOL_START_SAMPLES = 256
#: final properties reuse the last pass's joint fit when the segmentation is unchanged
REUSE_LAST_FIT = True
#: peg-length starts of the joint fits of passes >= 4 (warm: from the previous pass's fit)
WARM_L_STARTS = (1.0,)


def sample_blocks(p, rot, masks, n: int):
    """The samples of each mask gathered into its own block: ``n // 2`` slots when they
    fit, else ``n`` (the trial's padded length). Three states share the trial's samples,
    so at most one needs ``n``, and a bucket has at most four block layouts to compile.
    **Returns:** a tuple of ``(p (M_k, 3), rot (M_k, 3, 3), mask (M_k,))``."""
    out = []
    for m in masks:
        idx = np.flatnonzero(m)
        k = n // 2 if idx.size <= n // 2 else n
        sel = np.zeros(k, int)
        sel[: idx.size] = idx
        used = np.arange(k) < idx.size
        out.append((p[sel], rot[sel], used))
    return tuple(out)


def spread_indices(mask: np.ndarray, k: int) -> np.ndarray:
    """Indices of at most ``k`` true entries of ``mask``, evenly spread over their order."""
    idx = np.flatnonzero(mask)
    return idx if idx.size <= k else idx[(np.arange(k) * idx.size) // k]


def _state_subsets(poses: Poses, sels, k: int):
    """Poses of at most ``k`` spread samples of each state in ``sels`` (3 masks), in
    ``3 k`` slots, with the masks of the slots: ``(p (3k, 3), rot (3k, 3, 3), masks)``."""
    idx = np.zeros(3 * k, int)
    masks = [np.zeros(3 * k, bool) for _ in sels]
    for j, m in enumerate(sels):
        sub = spread_indices(m, k)
        idx[j * k : j * k + sub.size] = sub
        masks[j][j * k : j * k + sub.size] = True
    return poses.p[idx], poses.rot[idx], masks


def _plausible(th, prev, check_rh: bool = True) -> bool:
    """Physical sanity of a stage's result: finite, R in (0.5 mm, 5 cm), L in (5 mm, 1 m),
    R < Rh < 1.3 R (when the wall was touched), and the hole centre moved by less than 2 cm."""
    if not np.all(np.isfinite(th)):
        return False
    R, L, Rh = th[3], th[4], th[7]
    moved = np.hypot(th[5] - prev[5], th[6] - prev[6])
    rh_ok = (R < Rh < 1.3 * R) or not check_rh
    # the face moved by < 2 cm and turned by < ~6 deg (beta are gnomonic tilt coordinates)
    plane_ok = abs(th[2] - prev[2]) < 0.02 and np.hypot(th[0] - prev[0], th[1] - prev[1]) < 0.1
    return bool(5e-4 < R < 0.05 and 5e-3 < L < 1.0 and rh_ok and moved < 0.02 and plane_ok)


def pool_joint(
    poses: Poses, n0, theta0, sel2, sel3, sel4, sigma, rounds: int = 4, k: float = 4.0, l_starts=L_STARTS
):
    """Robust joint pooled fit of plane, peg and hole over the segmented samples.

    A staged fit from each of the peg-length starts ``theta0[4] * l_starts`` picks the
    start (all of :data:`L_STARTS` again when none of ``l_starts`` gives a plausible
    fit); then LM alternates with trimming (residuals beyond ``k`` robust sigmas of
    their state are dropped) and re-estimating each state's residual scale.
    **Returns:** ``(theta (8,), LMResult, scales (3,), inlier masks (3, N))``.
    """
    p = jnp.asarray(poses.p)
    rot = jnp.asarray(poses.rot)
    N = p.shape[0]
    sels = [np.asarray(sel2, bool), np.asarray(sel3, bool), np.asarray(sel4, bool)]
    inl = [m.copy() for m in sels]
    scales = np.array([sigma, sigma, max(4 * sigma, 5e-5)])
    theta = np.asarray(theta0, float)
    # Staged start, each stage well conditioned on its own, so a poor guess of one
    # part cannot drag the others into a degenerate valley (R -> 0, or a hole
    # "circle" of metres through a short arc of wall contacts):
    # C) the hole (centre, radius), then with L (the lever from tool to rim), from
    #    the wall contacts and the inserted samples (whose bottom centres stay
    #    within the clearance of the axis), plane and R held; B) the plane and R
    #    from the face samples; D) everything jointly.
    check_rh = bool(sels[1].sum() >= 8)
    # The staged multi-start only has to find the basin of the minimum; it runs on at
    # most POOL_START_SAMPLES evenly spread samples of each state (a fixed size, so its
    # cost does not grow with the trial), the trimmed fits below on every sample.
    ps, rots, ssels = p, rot, sels
    if POOL_START_SAMPLES is not None and N > 3 * POOL_START_SAMPLES:
        ps, rots, ssels = _state_subsets(poses, sels, POOL_START_SAMPLES)
    none = np.zeros(ps.shape[0], bool)  # a state the stage leaves out: an empty block
    off = np.zeros(ps.shape[0], bool)  # one it holds present but masked: the layout of stages 2-3
    stages = []
    if sels[1].sum() + sels[2].sum() >= 8:
        stages.append(((5, 6), (none, off, ssels[2]) if sels[2].sum() >= 8 else (none, ssels[1], off)))
    if sels[1].sum() >= 8:
        stages.append(((5, 6, 7), (none, ssels[1], ssels[2])))
        stages.append(((4, 5, 6, 7), (none, ssels[1], ssels[2])))
    if sels[0].sum() >= 8:
        stages.append(((0, 1, 2, 3), (ssels[0], none, none)))
    # several starts in the peg length (the parameter the other fits hinge on);
    # each start runs the stages, then the full fit; the lowest plausible cost wins.
    # Each state's samples in their own block, so a sample costs only its own state's
    # residual, and a stage leaves out the states it does not use
    if ps is p:
        full = [(p, rot, m) for m in ssels]
    else:
        kb = POOL_START_SAMPLES
        full = [(ps[j * kb : (j + 1) * kb], rots[j * kb : (j + 1) * kb], ssels[j][j * kb : (j + 1) * kb])
                for j in range(3)]
    empty = (full[0][0][:0], full[0][1][:0], full[0][2][:0])

    def fit_starts(starts, masks, free):
        # three block layouts (stages 1-3, 4, the full fit) for the five fits, whose free
        # parameters are an array: each (layout, number of starts) is one compiled program
        blocks = tuple(empty if m is none else (b[0], b[1], np.zeros_like(b[2])) if m is off else b
                       for b, m in zip(full, masks))
        th, cost = _joint_fit_blocks(starts, n0, blocks, scales, np.isin(np.arange(8), free))
        return np.asarray(th), np.asarray(cost)

    def best_start(factors):
        starts = np.repeat(theta[None], len(factors), axis=0)
        starts[:, 4] *= np.asarray(factors)
        for free, masks in stages:
            th, _ = fit_starts(starts, masks, free)
            for j in range(len(starts)):
                if _plausible(th[j], starts[j], check_rh):
                    starts[j] = th[j]
        th, cost = fit_starts(starts, tuple(ssels), tuple(range(8)))
        ok = [j for j in range(len(starts)) if _plausible(th[j], starts[j], check_rh)]
        if _DEBUG:
            print("   starts", np.round(th[:, 3:5], 5).tolist(), "cost", np.round(cost, 1).tolist())
        return th[min(ok, key=lambda j: cost[j])] if ok else None

    best = best_start(l_starts)
    if best is None and tuple(l_starts) != tuple(L_STARTS):
        best = best_start(L_STARTS)
    if best is not None:
        theta = best
    res = None
    for _ in range(rounds):
        # each state's inliers in their own block: a sample costs only its own residual
        th, res, r_all = _joint_fit_trim(
            theta, n0, sample_blocks(poses.p, poses.rot, inl, N), scales, p, rot,
        )
        if _DEBUG:
            print("   joint", np.round(np.asarray(th), 5), "scales", scales)
        if not _plausible(np.asarray(th), theta, check_rh):
            break
        theta = np.asarray(th)
        r_all = np.asarray(r_all)
        r2, r3, r4 = r_all[:N], r_all[N : 2 * N], r_all[2 * N :].reshape(N, 2)
        r4n = np.linalg.norm(r4, axis=1) / np.sqrt(2)
        new = []
        for j, (r, m) in enumerate(zip((r2, r3, r4n), sels)):
            if m.sum() >= 4:
                s = max(_robust_scale(r[m]) if j < 2 else float(np.sqrt(np.median(r[m] ** 2))), sigma)
                keep = m & (np.abs(r) < k * s)
                # trimming may drop outliers, never most of a state's samples
                if keep.sum() >= max(8, m.sum() // 2):
                    scales[j] = s
                    new.append(keep)
                else:
                    new.append(inl[j])
            else:
                new.append(m)
        if all(np.array_equal(x, y) for x, y in zip(new, inl)):
            break
        inl = new
    return theta, res, scales, inl


def properties_from_fit(theta, res, n0, scales_used_counts):
    """Properties and 1-sigma uncertainties from a joint fit (Gauss–Newton covariance)."""
    m, P = scales_used_counts, 8
    J = np.asarray(res.jac)
    s2 = 2.0 * float(res.cost) / max(m - P, 1)
    cov = s2 * np.linalg.pinv(J.T @ J)

    out, Jo = (np.asarray(v) for v in _outputs_and_jacobian(theta, n0))
    cov_o = Jo @ cov @ Jo.T
    std = np.sqrt(np.clip(np.diag(cov_o), 0.0, None))
    props = {
        "peg_radius": float(out[0]),
        "peg_length": float(out[1]),
        "hole_radius": float(out[2]),
        "hole_center": [float(v) for v in out[3:6]],
        "hole_axis": [float(v) for v in out[6:9]],
    }
    unc = {
        "peg_radius": float(std[0]),
        "peg_length": float(std[1]),
        "hole_radius": float(std[2]),
        "hole_center": [float(v) for v in std[3:6]],
        "hole_axis_deg": float(np.degrees(np.sqrt(max(cov[0, 0] + cov[1, 1], 0.0)))),
    }
    return props, unc


# --------------------------------------------------------------------------- pipeline


def window_length(cfg: AnalysisConfig, dt: float) -> float:
    """The window length (s) `analyze` fits: ``cfg.window_s``, but never fewer than
    ``MIN_WINDOW_SAMPLES`` samples at the analysis step ``dt`` (s), ``MIN_WINDOW_SAMPLES - 1``
    steps: a five-parameter fit needs them (0.5 s at 25 Hz is only 13)."""
    return max(cfg.window_s, (MIN_WINDOW_SAMPLES - 1) * dt)


@with_single_threaded_blas
def analyze(trial: Trial, config: AnalysisConfig | None = None, hmm=None) -> Result:
    """Segment one trial into contact states and estimate the contact geometry.

    **Arguments:**
    - `trial`: a validated :class:`~contactjax.io.Trial` (poses in SI units).
    - `config`: :class:`AnalysisConfig`; defaults are the flexible HMM-2f preset.
    - `hmm`: optional :class:`~contactjax.hmm_model.TaskHMM` (e.g. tuned by
      :mod:`contactjax.tune`); passes >= 3 then decode with its observation transform
      and matrices for the trial's time step instead of the hand-set ``PASS3_EMISSIONS``.

    **Returns:** a :class:`~contactjax.results.Result` with ``states`` (T,) in 1..4
    per original sample, ``properties`` (m, unit vectors), ``uncertainties``
    (1-sigma) and per-pass segmentations and residual traces in ``diagnostics``.
    """
    if not isinstance(trial, Trial):
        raise TypeError(
            f"analyze: expected a contactjax Trial (from load_trial or make_trial), got "
            f"{type(trial).__name__}"
        )
    if config is not None and not isinstance(config, AnalysisConfig):
        raise TypeError(f"analyze: config must be an AnalysisConfig, got {type(config).__name__}")
    cfg = config or AnalysisConfig()
    # a Trial built directly (not by make_trial/load_trial) is validated here
    trial = check_trial(trial)
    if not jax.config.jax_enable_x64:
        warnings.warn(
            "contactjax.analyze: float32 mode (CONTACTJAX_X64=0) is unsupported: gaps of "
            "~1e-5 m on positions of ~1 m lose most of their digits, and the segmentation "
            "can differ from float64; unset CONTACTJAX_X64 for results you report",
            RuntimeWarning,
            stacklevel=2,
        )
    t0 = time.perf_counter()
    poses0 = prepare_poses(trial, cfg.max_rate)
    N = poses0.t.shape[0]
    dt = poses0.dt
    window_s = window_length(cfg, dt)
    half = window_half(window_s, dt)
    # pad to a bucket so trials of similar length reuse the compiled programs
    poses = pad_poses(poses0, bucket_size(N))
    valid = poses.valid
    if N < 2 * half + 1:
        raise AnalysisError(
            f"{trial.source or trial.name}: trial too short: it lasts {trial.duration:.3g} s "
            f"({N} analysis samples), one {2 * half * dt:.3g} s window needs {2 * half + 1} "
            f"samples (window_s = {cfg.window_s:g} s, at least {MIN_WINDOW_SAMPLES} samples)"
        )
    step = window_step(cfg.stride_s, dt)
    if step > half:
        raise AnalysisError(
            f"{trial.source or trial.name}: AnalysisConfig: key 'stride_s': {cfg.stride_s:g} s is "
            f"{step} samples between window centres, more than half a window ({half} samples of "
            f"{2 * half + 1} at this trial's {1 / dt:.4g} Hz analysis rate)"
        )
    win = make_windows(poses, window_s, step)

    def per_sample(x):
        """A per-window array as one value per (padded) analysis sample: its nearest window's."""
        return hold_nearest(x, step, valid.shape[0])

    timings = {}

    # ---- pass 1: face vs other. Free plane/R/L in every window; the best windows
    # are grown into whole-trial plane hypotheses; the winner's signed face gap
    # feeds a two-state HMM.
    fit1, normals = fit_face_windows(win, max_iter=cfg.lm_iterations)
    rms1 = per_sample(fit1.rms)
    cond1 = per_sample(fit1.cond)
    th1 = per_sample(fit1.theta)
    normals = per_sample(normals)
    plausible = valid & (
        (th1[:, 3] > 5e-4) & (th1[:, 3] < 0.05) & (th1[:, 4] > 5e-3) & (th1[:, 4] < 1.0)
        & np.isfinite(rms1) & (rms1 > 0)
    )
    if plausible.sum() < 1:
        return _no_contact_result(trial, poses, "no window fits a face contact", cfg, t0)
    sigma0 = float(np.quantile(rms1[plausible], 0.1))
    ranked = _best_plane_hypothesis(poses, win, normals, rms1, sigma0, half, grow_method=cfg.grow_method,
                                    step=step)
    li1 = task.safe_log([0.6, 0.4])
    p_leave = min(0.5, dt / cfg.mean_duration)
    lt1 = task.safe_log([[1 - p_leave, p_leave], [p_leave, 1 - p_leave]])
    # the best-ranked planes' pooled fits (those with a physical peg), in rank order; the
    # pooled plane that best explains the whole trial wins (ties: the better-ranked)
    pooled = []
    for n_init, theta_best, g_best in ranked[:RANKED_PLANES]:
        obs1 = np.arcsinh(g_best / (4 * sigma0))[:, None]
        face = (_decode(obs1, np.ones_like(obs1, bool), task.PASS1_EMISSIONS, li1, lt1, N) == 1) & valid
        if face.sum() < 8:
            continue
        cand, s_cand, _ = pool_face(poses, face, n_init, float(theta_best[3]), float(theta_best[4]))
        if _plausible_peg(cand):
            pooled.append((face, cand, s_cand))
            if len(pooled) >= POOLED_PLANES:
                break
    timings["pass1_s"] = time.perf_counter() - t0
    if not pooled:
        return _no_contact_result(trial, poses, "no physically plausible face contact", cfg, t0)
    P_, R_ = jnp.asarray(poses.p), jnp.asarray(poses.rot)
    gaps = [np.asarray(_face_gaps(P_, R_, c.n, c.d, c.R, c.L)) for _, c, _ in pooled]
    best = _best_pooled_plane(poses, valid, [c for _, c, _ in pooled], gaps, sigma0)
    (face1, geom, sigma), g_pool = pooled[best], gaps[best]
    sigma = max(sigma, 1e-7)
    # let the face segment grow to its full extent: the pooled plane explains samples
    # the single-window hypothesis missed; re-decode and re-pool until stable
    for _ in range(3):
        obs1 = np.arcsinh(g_pool / (4 * sigma0))[:, None]
        face_new = (_decode(obs1, np.ones_like(obs1, bool), task.PASS1_EMISSIONS, li1, lt1, N) == 1) & valid
        if face_new.sum() < 8 or np.array_equal(face_new, face1):
            break
        cand, s_new, _ = pool_face(poses, face_new, np.asarray(geom.n), float(geom.R), float(geom.L))
        if not _plausible_peg(cand):
            break
        face1, geom, sigma = face_new, cand, max(s_new, 1e-7)
        g_pool = np.asarray(_face_gaps(P_, R_, geom.n, geom.d, geom.R, geom.L))

    # ---- pass 2: all four states with plane/R/L fixed; hole models per window
    t1 = time.perf_counter()
    f3, f4 = fit_hole_windows(win, geom, rh_ratio=cfg.rh_ratio, max_iter=cfg.lm_iterations)
    R = float(geom.R)
    rms3, cond3, th3 = per_sample(f3.rms), per_sample(f3.cond), per_sample(f3.theta)
    ok3 = (cond3 < cfg.cond_max) & np.isfinite(rms3) & (th3[:, 2] > 0.999 * R) & (th3[:, 2] < R / 0.85)
    z3 = np.where(ok3, np.log(np.maximum(rms3, 1e-12) / sigma), np.inf)
    e3 = sliding_min(z3, half)
    c_prior = np.asarray(_hole_centre(geom, 0.0, 0.0))
    g2, _, tl = (np.asarray(v) for v in _sample_features(
        P_, R_, geom.n, geom.d, geom.R, geom.L, c_prior, R / cfg.rh_ratio))
    obs = np.stack([np.arcsinh(g2 / (4 * sigma)), np.where(np.isfinite(e3), e3, 0.0), _tilt_feature(tl)], axis=1)
    Np = valid.shape[0]
    om = np.stack([np.ones(Np, bool), np.isfinite(e3), np.ones(Np, bool)], axis=1)
    li, lt, state_of = _hmm_matrices(cfg.preset, dt, cfg)
    path = _decode(obs, om, task.PASS2_EMISSIONS, li, lt, N, state_of)
    passes = {"hmm1": np.where(face1, 2, 0), "hmm2": path + 1}
    timings["pass2_s"] = time.perf_counter() - t1

    # ---- passes 3..: joint pooled geometry, then per-sample signed gaps
    n0 = np.asarray(geom.n)
    inhole = (g2 < -4 * sigma) & ~face1 & valid
    theta = np.concatenate([[0.0, 0.0, float(geom.d), R, float(geom.L)], _initial_hole(poses, geom, inhole, cfg)])
    converged = False
    g3 = np.zeros(Np)
    erode = steps_within(cfg.pool_margin_s, dt)
    last_fit = None
    for k in range(3, cfg.max_passes + 2):
        # from pass 4 on, theta is the previous pass's joint fit: its own peg length is the
        # only start (all of L_STARTS again if that fit is not plausible)
        fit = pool_joint(
            poses, n0, theta, *(_erode((path == k) & valid, erode) for k in (1, 2, 3)), sigma,
            l_starts=L_STARTS if k == 3 else WARM_L_STARTS,
        )
        # the final properties come from the fit to the final segmentation: keep it
        last_fit = (np.where(valid, path, -1), n0, fit)
        theta, _, scales, _ = fit
        # re-centre the normal's chart on the new estimate
        theta, n0, c = (np.asarray(v) for v in _recentre(theta, n0))
        geom = PegPlane(n=jnp.asarray(n0), d=jnp.asarray(theta[2]), R=jnp.asarray(theta[3]), L=jnp.asarray(theta[4]))
        sigma = max(float(scales[0]), 1e-7)
        if k > cfg.max_passes:
            break
        g2, g3, tl = (np.asarray(v) for v in _sample_features(
            P_, R_, geom.n, geom.d, geom.R, geom.L, c, theta[7]))
        if hmm is None:
            obs = np.stack([np.arcsinh(g2 / (4 * sigma)), np.arcsinh(g3 / (4 * sigma)), _tilt_feature(tl)], axis=1)
            new_path = _decode(obs, np.ones_like(obs, bool), task.PASS3_EMISSIONS, li, lt, N, state_of)
        else:
            from .hmm_model import decode as _decode_tuned

            new_path = _decode_tuned(hmm, g2, g3, tl, sigma, dt, N)
        passes[f"hmm{k}"] = new_path + 1
        if np.array_equal(new_path, path):
            converged = True
            path = new_path
            # one more pooled fit is not needed: the segmentation it was fitted to is unchanged
            break
        path = new_path

    props, unc = _final_properties(poses, n0, theta, np.where(valid, path, -1), sigma, erode, last_fit)
    timings["total_s"] = time.perf_counter() - t0

    to_samples = poses.sample_to_pose
    path = path[:N]
    diagnostics = {
        "analysis_t": poses.t[:N],
        "face_gap": g2[:N],
        "wall_gap": g3[:N],
        "tilt": tl[:N],
        "window_rms_face": rms1[:N],
        "window_rms_wall": rms3[:N],
        "window_rms_inserted": per_sample(f4.rms)[:N],
        "window_cond_face": cond1[:N],
        "window_cond_wall": cond3[:N],
        "noise_scale": sigma,
        "passes_run": len(passes),
        "converged": converged,
        "block": poses.block,
    }
    return Result(
        name=trial.name,
        states=(path + 1)[to_samples].astype(int),
        properties=props,
        uncertainties=unc,
        passes={k: np.asarray(v)[:N][to_samples] for k, v in passes.items()},
        diagnostics=diagnostics,
        config=cfg.__dict__.copy(),
        timings=timings,
    )


def _plausible_peg(geom) -> bool:
    R, L = float(geom.R), float(geom.L)
    return bool(np.isfinite(R) and np.isfinite(L) and 5e-4 < R < 0.05 and 5e-3 < L < 1.0)


def _tilt_feature(tl):
    """Tilt feature: log of the tilt in degrees (+0.1 deg so an aligned peg stays finite)."""
    return np.log(np.degrees(np.asarray(tl)) + 0.1)


def _erode(mask: np.ndarray, k: int) -> np.ndarray:
    """Drop ``k`` samples at both ends of every run of ``mask`` (labels are least sure
    next to transitions); runs shorter than ``2 k + 8`` are kept whole."""
    if k <= 0 or not mask.any():
        return mask
    out = mask.copy()
    m = np.concatenate([[False], mask, [False]]).astype(int)
    starts = np.flatnonzero(np.diff(m) == 1)
    stops = np.flatnonzero(np.diff(m) == -1)
    for a, b in zip(starts, stops):
        if b - a >= 2 * k + 8:
            out[a : a + k] = False
            out[b - k : b] = False
    return out


def _final_properties(poses, n0, theta, path, sigma, erode=0, last_fit=None):
    """Properties and uncertainties from the joint pooled fit to segmentation ``path``
    (0-based states, -1 for padding). ``last_fit = (path, n0, pool_joint result)`` of
    the last pass is used as it is when its segmentation is ``path`` (refitting the same
    samples from that fit's own solution only repeats it)."""
    if REUSE_LAST_FIT and last_fit is not None and np.array_equal(last_fit[0], path):
        n0 = last_fit[1]
        theta, res, scales, inl = last_fit[2]
    else:
        sel2, sel3, sel4 = (_erode(path == k, erode) for k in (1, 2, 3))
        theta, res, scales, inl = pool_joint(poses, n0, theta, sel2, sel3, sel4, sigma)
    m = int(inl[0].sum() + inl[1].sum() + 4 * inl[2].sum())
    props, unc = properties_from_fit(theta, res, n0, m)
    unc["residual_scales"] = [float(v) for v in scales]
    unc["samples_used"] = {"face": int(inl[0].sum()), "tilted_entry": int(inl[1].sum()), "inserted": int(inl[2].sum())}
    if inl[1].sum() < 8:
        # the hole wall was never touched: its radius is not observable
        props["hole_radius"], unc["hole_radius"] = None, None
    if inl[1].sum() + inl[2].sum() < 8:
        props["hole_center"], unc["hole_center"] = None, None
    return props, unc


#: peg lengths (m) tried with every candidate window normal in pass 1
HYP_LENGTHS = (0.04, 0.07, 0.11, 0.17, 0.27)
#: pass 1 tries the pooled fits of this many best-ranked plane hypotheses, best first
RANKED_PLANES = 6
#: of those, pass 1 compares this many pooled fits with a physical peg (the first ones)
POOLED_PLANES = 3


@batchable
def _window_dR(n, L, wi, p, rot, mask):
    """Exact (d, R) of the face gap for fixed normals ``n`` (H, 3) and lengths ``L`` (H,)
    on the windows ``wi`` (H,) of all windows ``p`` (W, M, 3), ``rot``, ``mask`` (gathered
    here, not op by op on the host). **Returns:** theta (H, 5) = [0, 0, d, R, L]."""
    p, rot, mask = p[wi], rot[wi], mask[wi]

    def one(n, L, p, rot, mask):
        a = rot[:, :, 2]
        na = a @ n
        X = jnp.stack([-safe_sqrt(1.0 - na * na), -jnp.ones_like(na)], axis=-1)
        y = -(p @ n) - L * na
        w = mask.astype(X.dtype)
        A = (X * w[:, None]).T @ X + 1e-18 * jnp.eye(2)
        R, d = jnp.linalg.solve(A, (X * w[:, None]).T @ y)
        return jnp.stack([0.0, 0.0, d, R, L])

    return jax.vmap(one)(n, L, p, rot, mask)


#: unit normals (H, 3) of tilt coordinates (H, 2) about reference normals (H, 3)
_normals_from_angles = batchable(jax.vmap(normal_from_angles))


def _best_plane_hypothesis(poses, win, normals, rms1, sigma0, half, n_hyp=24, grow_method="lm", step=1,
                           keep=RANKED_PLANES):
    """Grow the best-fitting windows into whole-trial plane hypotheses and rank them.

    Score = samples on the plane (within 3 sigma) minus twice the samples below it
    that lie outside one hole-sized disk: the only place the peg may be below the
    face is the hole, so a wrong plane is penalised by the motion it cuts through
    (:func:`_plane_score`; ranked by :func:`_rank_planes`, which scores only as many as
    the best ``keep`` need).
    **Returns:** list of ``(normal (3,), theta [0, 0, d, R, L], face gaps (N,) m)``, best
    first (ties: in hypothesis order), at least the best ``keep`` of all hypotheses (all
    of them when fewer are physically plausible; empty when none is).
    """
    # candidates: the best-fitting windows (any R, L: short windows rarely pin them),
    # each combined with a few peg lengths; for a fixed normal and L the face gap is
    # linear in (d, R), solved exactly over the window
    finite = np.isfinite(rms1) & (poses.valid if poses.valid is not None else True)
    order = np.argsort(np.where(finite, rms1, np.inf))
    chosen: list[int] = []
    for i in order:
        if not finite[i] or len(chosen) >= n_hyp:
            break
        if all(abs(int(i) - j) > half // 2 for j in chosen):
            chosen.append(int(i))
    if not chosen:
        return []
    idx_w = np.resize(np.asarray(chosen), n_hyp)  # fixed count: one compiled program
    n0 = np.repeat(np.asarray(normals)[idx_w], len(HYP_LENGTHS), axis=0)
    idx = np.repeat(idx_w, len(HYP_LENGTHS))
    Ls = np.tile(np.asarray(HYP_LENGTHS), len(idx_w))
    wi = nearest_window(poses.p.shape[0], step, win.p.shape[0])[idx]  # where each chosen fit came from
    hyp = np.asarray(_window_dR(n0, Ls, wi, win.p, win.rot, win.mask))
    valid = poses.valid if poses.valid is not None else np.ones(poses.p.shape[0], bool)
    thg, g = grow_face_hypotheses(
        hyp, n0, poses.p, poses.rot, valid, sigma0, method=grow_method
    )
    thg, g = np.asarray(thg), np.asarray(g)
    a = poses.rot[:, :, 2]
    normals_g = np.asarray(_normals_from_angles(thg[:, :2], n0))
    ranked = _rank_planes(poses.p, a, valid, thg, g, normals_g, sigma0, keep, centres=idx)
    return [(normals_g[h], np.array([0.0, 0.0, thg[h, 2], thg[h, 3], thg[h, 4]]), g[h]) for _, h in ranked]


def _plane_score(p, a, valid, n, gh, R, L, sigma0, label: str = "", aligned: bool = False):
    """Pass 1's score of one grown plane hypothesis (normal ``n``, peg ``R``, ``L`` (m), its face
    gaps ``gh`` (N,) m at the samples' positions ``p`` (N, 3) and axes ``a`` (N, 3)), or
    ``None`` when it has fewer than 8 inliers or they do not rest on a face the peg points into.

    Score = inliers (within 3 sigma of the plane, on a face the peg points into) that are
    not over the hole, minus twice the samples below the plane outside one hole-sized disk
    (with fewer than 3 samples below the plane: the inliers, nothing subtracted). It is at
    most the number of inliers. ``label`` names the hypothesis in the ``CONTACTJAX_DEBUG`` line.

    ``aligned``: also subtract twice the samples below the plane that are tilted too far
    from ``n`` to be in a hole along it: a peg whose lowest rim point is ``depth`` below
    the face and whose axis is tilted ``theta`` from the hole's has the highest point of
    its bottom rim ``2 R sin(theta)`` higher; when that exceeds ``depth + 3 sigma0 + 0.1 R``
    the rim straddles the face, which a peg in a tilted entry or inserted does not (it is
    at most a corner dipped over the hole's edge). A wrong plane through a tilted entry
    sees the in-hole motion tilted by its own error (10-50 deg), the true one within a few
    degrees. Used on pooled fits (:func:`_best_pooled_plane`), whose normals are close
    enough for it; single-window hypotheses can be several degrees off.
    """
    # the bottom rim can only rest on a face the peg points into (tilt < 60 deg)
    into = -(a @ n) > 0.5
    inl = (np.abs(gh) < 3 * sigma0) & valid & into
    if inl.sum() < 8 or np.median(-(a[inl] @ n)) < np.cos(np.radians(45)):
        return None
    pen = (gh < -3 * sigma0) & valid
    far = 0
    n_on = int(inl.sum())
    if pen.sum() >= 3:
        b = p[pen] + L * a[pen]
        lat = b - np.outer(b @ n, n)
        centre = np.median(lat, axis=0)
        out = np.linalg.norm(lat - centre, axis=1) > 2.0 * R
        if aligned:
            sin_tilt = np.sqrt(np.maximum(0.0, 1.0 - (a[pen] @ n) ** 2))
            out |= 2.0 * R * sin_tilt > -gh[pen] + 3 * sigma0 + 0.1 * R
        far = int(np.sum(out))
        # a face contact cannot rest on the hole: inliers whose lowest rim point is
        # over the hole region (a tilted entry seen through a wrong plane) do not count
        w = n - (a[inl] @ n)[:, None] * a[inl]
        w /= np.maximum(np.linalg.norm(w, axis=1, keepdims=True), 1e-12)
        q = p[inl] + L * a[inl] - R * w
        ql = q - np.outer(q @ n, n)
        n_on = int(np.sum(np.linalg.norm(ql - centre, axis=1) > 0.9 * R))
    if _DEBUG:
        print(f"   hyp{label}: n {np.round(n, 3)} R {R * 1e3:.2f} L {L * 1e3:.1f} on {n_on}/{int(inl.sum())} far {far} "
              f"score {n_on - 2.0 * far}")
    return n_on - 2.0 * far


def _best_pooled_plane(poses, valid, geoms, gaps, sigma0) -> int:
    """Index of the pooled face fit (:class:`PegPlane` list ``geoms``, in rank order, with their
    face gaps ``gaps``, each (N,) m) with the best :func:`_plane_score` (``aligned=True``) on
    the ``valid`` (N,) samples; ties and unscored fits (fewer than 8 inliers): the earlier one."""
    if len(geoms) == 1:
        return 0
    a = poses.rot[:, :, 2]
    scores = []
    for j, (gm, gh) in enumerate(zip(geoms, gaps)):
        sc = _plane_score(poses.p, a, valid, np.asarray(gm.n), gh, float(gm.R), float(gm.L), sigma0,
                          label=f" pooled {j}", aligned=True)
        scores.append(-np.inf if sc is None else sc)
    return int(np.argmax(scores))


def _rank_planes(p, a, valid, thg, g, normals, sigma0, keep, centres=None):
    """The grown hypotheses (``thg`` (H, 5) = [beta1, beta2, d, R, L], face gaps ``g`` (H, N) m,
    unit ``normals`` (H, 3)) with a physical peg (0.5 mm < R < 5 cm, 5 mm < L < 1 m) and a
    :func:`_plane_score`, as ``(score, h)`` best first (ties: lower ``h`` first).

    A score is at most the hypothesis' inlier count, so hypotheses are scored in
    decreasing order of that count, and scoring stops when the next count is below the
    ``keep``-th best score: those left cannot be among the best ``keep``. The list holds at
    least the best ``keep`` of all hypotheses, exactly as scoring every one would order them.
    ``centres`` (H,) int, optional: the sample at the centre of the window each hypothesis
    was grown from, named with ``h`` in the ``CONTACTJAX_DEBUG`` lines.
    """
    # an upper bound of every hypothesis' inlier count (the threshold on the tilt loosened
    # by far more than the rounding of the same products computed another way)
    bound = np.sum((np.abs(g) < 3 * sigma0) & valid[None, :] & (-(normals @ a.T) > 0.5 - 1e-9), axis=1)
    R, L = thg[:, 3], thg[:, 4]
    physical = (5e-4 < R) & (R < 0.05) & (5e-3 < L) & (L < 1.0) & np.all(np.isfinite(g), axis=1)
    cands = np.flatnonzero(physical)
    cands = cands[np.argsort(-bound[cands], kind="stable")]
    ranked = []
    for h in cands:
        if len(ranked) >= keep and bound[h] < sorted(r[0] for r in ranked)[-keep]:
            break
        label = ""
        if _DEBUG:
            label = f" {h}" + ("" if centres is None else f" (window at sample {int(centres[h])})")
        score = _plane_score(p, a, valid, normals[h], g[h], R[h], L[h], sigma0, label)
        if score is not None:
            ranked.append((score, int(h)))
    ranked.sort(key=lambda x: (-x[0], x[1]))
    return ranked


#: compiled forms of two small functions that analyze calls on the host: run op by op,
#: each of their dozen operations is dispatched on its own (~1 ms a call, against 20 us)
_tangent_basis = determinism.jit(tangent_basis)
_hole_centre = determinism.jit(hole_centre)


def _initial_hole(poses, geom, inhole, cfg):
    """Initial (cu, cv, Rh): hole centre from the bottom centres of samples below the face."""
    e1, e2 = (np.asarray(v) for v in _tangent_basis(geom.n))
    n = np.asarray(geom.n)
    if inhole.sum() >= 1:
        b = poses.p[inhole] + float(geom.L) * poses.rot[inhole, :, 2]
        bm = np.median(b, axis=0)
    else:
        bm = float(geom.d) * n
    return np.array([bm @ e1, bm @ e2, float(geom.R) / cfg.rh_ratio])


def _no_contact_result(trial, poses, why, cfg, t0):
    T = trial.t.shape[0]
    return Result(
        name=trial.name,
        states=np.ones(T, int),
        properties={
            "peg_radius": None,
            "peg_length": None,
            "hole_radius": None,
            "hole_center": None,
            "hole_axis": None,
        },
        uncertainties={},
        passes={"hmm1": np.zeros(T, int)},
        diagnostics={"analysis_t": poses.t[: poses.n_valid], "warning": why},
        config=cfg.__dict__.copy(),
        timings={"total_s": time.perf_counter() - t0},
    )
