"""Multiple-model estimation over moving windows.

Every contact model is fitted to every data window by Levenberg–Marquardt in
one jit-compiled call (``vmap`` over windows, one call per model inside the
same ``jit``). Windows are given in seconds and centred on each analysis
sample; windows that reach past the trial's ends are masked, never dropped.
"""

from __future__ import annotations

from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from . import contacts, facefit, facelm, lmlanes
from .chunking import map_blocks, map_rows
from .lockstep import batchable
from .geometry import dot3, normal_from_angles, safe_sqrt, tangent_basis
from .io import Trial
from .lm import (
    CONVERGED,
    MAX_ITERATIONS,
    NONFINITE,
    LMResult,
    condition_number,
    levenberg_marquardt,
    lm_result,
    solve_small,
)
from .steps import nearest_steps, steps_within


@dataclass(frozen=True)
class Poses:
    """Poses at the analysis rate.

    ``t`` (N,) s, ``p`` (N, 3) m, ``rot`` (N, 3, 3) tool-to-world; ``sample_to_pose``
    (T,) maps each sample of the original trial to its analysis sample;
    ``block`` is the number of original samples averaged into one.
    """

    t: np.ndarray
    p: np.ndarray
    rot: np.ndarray
    sample_to_pose: np.ndarray
    block: int
    valid: np.ndarray | None = None

    @property
    def n_valid(self) -> int:
        return int(self.t.shape[0] if self.valid is None else self.valid.sum())

    @property
    def dt(self) -> float:
        """The analysis step (s): the median step between the valid samples."""
        return float(np.median(np.diff(self.t[: self.n_valid])))

    @property
    def rate(self) -> float:
        return 1.0 / self.dt


def bucket_size(n: int, step: int = 256) -> int:
    """Padded length for ``n`` samples: the next multiple of ``step``, so trials of
    similar length share one compiled program."""
    return int(step * max(1, -(-n // step)))


def pad_poses(poses: Poses, n_pad: int) -> Poses:
    """Pad poses to ``n_pad`` samples by repeating the last one; ``valid`` marks real samples."""
    n = poses.t.shape[0]
    k = n_pad - n
    dt = float(np.median(np.diff(poses.t))) if n > 1 else 1.0
    t = np.concatenate([poses.t, poses.t[-1] + dt * np.arange(1, k + 1)])
    p = np.concatenate([poses.p, np.repeat(poses.p[-1:], k, axis=0)])
    rot = np.concatenate([poses.rot, np.repeat(poses.rot[-1:], k, axis=0)])
    valid = np.arange(n_pad) < n
    return Poses(t=t, p=p, rot=rot, sample_to_pose=poses.sample_to_pose, block=poses.block, valid=valid)


def _average_quaternions(q: np.ndarray) -> np.ndarray:
    """Mean of (B, k, 4) quaternions per block, signs aligned to each block's first."""
    sign = np.sign(np.sum(q * q[:, :1, :], axis=-1, keepdims=True))
    sign[sign == 0] = 1.0
    m = np.mean(q * sign, axis=1)
    return m / np.linalg.norm(m, axis=-1, keepdims=True)


def _quat_to_rotmat_np(q: np.ndarray) -> np.ndarray:
    """numpy twin of :func:`geometry.quat_to_rotmat` for (N, 4) scalar-first quaternions."""
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return r.reshape(q.shape[:-1] + (3, 3))


def analysis_block(t: Float[np.ndarray, " T"], max_rate: float = 50.0) -> int:
    """Recorded samples averaged into one analysis sample for a recording with time stamps
    ``t`` (s) and the analysis rate cap ``max_rate`` (Hz): the whole recorded steps (the
    median of ``diff(t)``) within one step of ``1 / max_rate`` s, at least 1
    (:func:`steps.steps_within`).

    So a recording at or below ``max_rate`` is kept as it is (block 1), one at 100 Hz or 1 kHz
    is averaged in blocks of 2 or 20 (50 Hz), and one between ``max_rate`` and ``2 max_rate``
    (50.6 Hz, 75 Hz) is kept at its own rate: the analysis rate lies in ``[max_rate,
    2 max_rate)`` for recordings faster than ``max_rate``. A ratio within
    :data:`steps.TIE_STEPS` below a whole number counts as that number, so recordings at
    one nominal rate get one block whichever way their median step rounded: a 100 Hz clock
    running 0.1 ppm slow (median step 10,000,001 ns) is averaged to 50 Hz like any other
    100 Hz recording instead of being analysed at 100 Hz.

    **Returns:** the block length (samples), an int >= 1.
    """
    dt = float(np.median(np.diff(np.asarray(t, float))))
    return max(1, steps_within(1.0 / max_rate, dt))


def prepare_poses(trial: Trial, max_rate: float = 50.0) -> Poses:
    """Block-average a trial in blocks of :func:`analysis_block` samples (noise falls as
    1/sqrt(block)).

    Trials at or below ``max_rate`` are kept as they are, so 25 Hz and 1 kHz
    data give windows with comparable sample counts. The last partial block is
    averaged over what it has, never dropped.
    """
    t = np.asarray(trial.t, float)
    block = analysis_block(t, max_rate)
    T = t.shape[0]
    nb = int(np.ceil(T / block))
    pad = nb * block - T
    idx = np.concatenate([np.arange(T), np.full(pad, T - 1)]).reshape(nb, block)
    valid = np.concatenate([np.ones(T), np.zeros(pad)]).reshape(nb, block)
    w = valid / valid.sum(axis=1, keepdims=True)
    tb = np.sum(t[idx] * w, axis=1)
    pb = np.einsum("bk,bkj->bj", w, trial.position[idx])
    q = trial.quaternion[idx]
    qb = _average_quaternions(np.where(valid[..., None] > 0, q, q[:, :1, :]))
    # numpy, not jax: an eager jax call here would compile anew for every trial length
    rot = _quat_to_rotmat_np(qb)
    return Poses(t=tb, p=pb, rot=rot, sample_to_pose=np.arange(T) // block, block=block)


def window_indices(n: int, half: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices (n, 2 half + 1) of the window centred on each sample, and its validity mask."""
    offs = np.arange(-half, half + 1)
    idx = np.arange(n)[:, None] + offs[None, :]
    mask = (idx >= 0) & (idx < n)
    return np.clip(idx, 0, n - 1), mask


class Windows(eqx.Module):
    """Window data: ``p`` (W, M, 3), ``rot`` (W, M, 3, 3), ``mask`` (W, M) bool."""

    p: Float[Array, "W M 3"]
    rot: Float[Array, "W M 3 3"]
    mask: Bool[Array, "W M"]


def window_half(window_s: float, dt: float) -> int:
    """Samples on each side of a window's centre, for windows of ``window_s`` s at the analysis
    step ``dt`` (s): ``0.5 window_s / dt`` rounded to the nearest integer, at least 2; a window
    holds ``2 half + 1`` samples.

    Ties go up (:func:`steps.nearest_steps`), so trials recorded at one nominal rate get one
    window length whichever way their measured median step rounded: 0.5 s at 50 Hz is a tie
    (12.5), and ``round`` gave 27 or 25 samples from the last digits of the step, so one
    length bucket compiled its window fits twice.
    """
    return max(2, nearest_steps(0.5 * window_s, dt))


def make_windows(poses: Poses, window_s: float, step: int = 1) -> Windows:
    """Windows of ``window_s`` seconds (:func:`window_half`) centred on every ``step``-th
    analysis sample (samples ``0, step, 2 step, ...``; ``step=1``: every sample)."""
    half = window_half(window_s, poses.dt)
    idx, mask = window_indices(poses.t.shape[0], half)
    if step != 1:
        idx, mask = idx[::step], mask[::step]
    if poses.valid is not None:
        mask = mask & poses.valid[idx]
    return Windows(p=jnp.asarray(poses.p[idx]), rot=jnp.asarray(poses.rot[idx]), mask=jnp.asarray(mask))


def window_step(stride_s: float, dt: float) -> int:
    """Analysis samples between window centres for a stride of ``stride_s`` seconds at the
    analysis step ``dt`` (s): ``stride_s / dt`` rounded to the nearest integer, ties up
    (:func:`steps.nearest_steps`), at least 1; ``stride_s = 0``: 1."""
    return max(1, nearest_steps(stride_s, dt)) if stride_s > 0 else 1


def nearest_window(n: int, step: int, n_windows: int) -> np.ndarray:
    """Index (n,) of the window whose centre (samples ``0, step, 2 step, ...``) is nearest each
    of ``n`` samples (half-way ties to the even index, as ``np.rint``)."""
    return np.clip(np.rint(np.arange(n) / max(step, 1)).astype(int), 0, n_windows - 1)


def hold_nearest(values, step: int, n: int) -> np.ndarray:
    """Per-sample values (n, ...) from per-window values (windows every ``step`` samples):
    each sample takes its nearest window's (:func:`nearest_window`)."""
    values = np.asarray(values)
    if values.shape[0] == n:
        return values
    return values[nearest_window(n, step, values.shape[0])]


class WindowFit(eqx.Module):
    """Per-window fit of one model: parameters, RMS residual (m), condition number, status."""

    theta: Float[Array, "W P"]
    rms: Float[Array, " W"]
    cond: Float[Array, " W"]
    status: Int[Array, " W"]
    iterations: Int[Array, " W"]


def _rms(cost, n_res, n_par):
    return jnp.sqrt(2.0 * cost / jnp.maximum(n_res - n_par, 1.0))


# --------------------------------------------------------------------------- face model (pass 1)


def face_residuals(theta, args):
    """Model 2 with free plane, radius and length: theta = [beta1, beta2, d, R, L]."""
    n0, p, rot, mask = args
    n = normal_from_angles(theta[:2], n0)
    r = jax.vmap(contacts.face_gap, in_axes=(0, 0, None, None, None, None))(
        p, rot, n, theta[2], theta[3], theta[4]
    )
    return jnp.where(mask, r, 0.0)


def face_jacobian(theta: Float[Array, "5"], args) -> Float[Array, "M 5"]:
    """Jacobian of :func:`face_residuals` in closed form (what ``jax.jacfwd`` gives, up to rounding).

    With ``n = v / |v|``, ``v = n0 + beta1 e1 + beta2 e2``, ``u = n.a`` and
    ``s = sqrt(1 - u^2)`` the residual is ``n.p + L u - d - R s``, so
    ``d r / d beta_k = (p + (L + R u / s) a) . (e_k - n (n.e_k)) / |v|``,
    ``d r / d (d, R, L) = (-1, -s, u)``; at ``s = 0`` (peg along the normal) the ``u / s``
    term is zero, as :func:`contactjax.geometry.safe_sqrt`'s gradient. Masked rows are zero.
    For :func:`contactjax.lm.levenberg_marquardt`'s ``jac``: forward-mode autodiff of the
    face model costs five tangent passes over every sample per LM iteration.
    """
    n0, p, rot, mask = args
    a = rot[:, :, 2]
    return _face_jacobian_rows(theta, n0, lambda y: dot3(p, y), lambda y: dot3(a, y), mask)


def _face_jacobian_rows(theta, n0, p_dot, a_dot, mask):
    """:func:`face_jacobian`'s rows, given every sample's position and tool axis dotted with a
    vector (``p_dot(y)``, ``a_dot(y)``, (M,)): the one formula for both sample layouts."""
    e1, e2 = tangent_basis(n0)
    v = n0 + theta[0] * e1 + theta[1] * e2
    nv = jnp.sqrt(dot3(v, v))
    n = v / nv
    t1 = (e1 - dot3(n, e1) * n) / nv
    t2 = (e2 - dot3(n, e2) * n) / nv
    u = a_dot(n)
    x = 1.0 - u * u
    pos = x > 1e-30  # safe_sqrt's threshold
    s = jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)
    c = theta[4] + theta[3] * jnp.where(pos, u / jnp.where(pos, s, 1.0), 0.0)
    J = jnp.stack([p_dot(t1) + c * a_dot(t1), p_dot(t2) + c * a_dot(t2), -jnp.ones_like(u), -s, u], axis=1)
    return jnp.where(mask[:, None], J, 0.0)


def face_residuals_soa(theta: Float[Array, "5"], args) -> Float[Array, " M"]:
    """:func:`face_residuals` with the samples' positions and tool axes component-major:
    ``args = (n0 (3,), P (3, M) m, A (3, M), mask (M,))`` with ``P[k] = p[:, k]`` and
    ``A[k] = rot[:, k, 2]``. The same operations in the same order, so the same values, bit
    for bit.

    Under ``vmap`` (windows, hypotheses) each component is then a contiguous (M,) row instead
    of a stride-3 (positions) or stride-9 (axes inside the rotations) column, which the CPU's
    vector units load at a fraction of the cost (``benchmarks/README.md``).
    """
    n0, P, A, mask = args
    n = normal_from_angles(theta[:2], n0)
    na = n[0] * A[0] + n[1] * A[1] + n[2] * A[2]
    L = theta[4]
    b0, b1, b2 = P[0] + L * A[0], P[1] + L * A[1], P[2] + L * A[2]
    r = (n[0] * b0 + n[1] * b1 + n[2] * b2) - theta[2] - theta[3] * safe_sqrt(1.0 - na * na)
    return jnp.where(mask, r, 0.0)


def face_jacobian_soa(theta: Float[Array, "5"], args) -> Float[Array, "M 5"]:
    """:func:`face_jacobian` for :func:`face_residuals_soa`'s component-major ``args``
    (the same values, bit for bit)."""
    n0, P, A, mask = args

    def rows(X):  # every sample's dot3 with a vector y, as dot3(x, y) orders it
        return lambda y: X[0] * y[0] + X[1] * y[1] + X[2] * y[2]

    return _face_jacobian_rows(theta, n0, rows(P), rows(A), mask)


def face_soa(p: Float[Array, "M 3"], rot: Float[Array, "M 3 3"]):
    """Positions and tool axes component-major, ``(P (3, M), A (3, M))``, for :func:`face_residuals_soa`."""
    return p.T, rot[:, :, 2].T


def _cone_normals(n0: Float[Array, "3"], angles_deg=(0.0, 10.0, 20.0), n_az: int = 6):
    e1, e2 = tangent_basis(n0)
    out = [n0]
    for ang in angles_deg[1:]:
        for k in range(n_az):
            phi = 2 * np.pi * k / n_az + (0.5 * np.pi / n_az if ang > 10 else 0.0)
            a = np.deg2rad(ang)
            out.append(jnp.cos(a) * n0 + jnp.sin(a) * (np.cos(phi) * e1 + np.sin(phi) * e2))
    return jnp.stack(out)


#: the face start's normal equations count as singular when an elimination pivot is at most
#: this many units of rounding (of its diagonal entry): LAPACK's LU came out non-finite on
#: pivots up to ~1 unit, and between 1 and 8 its answer is noise as large as itself
START_RANK_ULPS = 8.0


def face_linear_init(n, p, rot, mask):
    """For a fixed normal the face gap is linear in (L, R, d): solve it exactly.

    NaN when the normal equations are singular to rounding (:data:`START_RANK_ULPS`).

    Returns ``(theta0 = [0, 0, d, R, L], sum of squared residuals)``.
    """
    return _face_linear_init_soa(n, *face_soa(p, rot), mask)


def _face_linear_init_soa(n, P, A, mask):
    """:func:`face_linear_init` on component-major samples (:func:`face_soa`), the same values."""
    na = A[0] * n[0] + A[1] * n[1] + A[2] * n[2]
    X = jnp.stack([na, -safe_sqrt(1.0 - na * na), -jnp.ones_like(na)], axis=-1)
    y = -(P[0] * n[0] + P[1] * n[1] + P[2] * n[2])
    w = mask.astype(X.dtype)
    A = (X * w[:, None]).T @ X + 1e-18 * jnp.eye(3)
    rhs = (X * w[:, None]).T @ y
    # unrolled elimination, not a LAPACK call per candidate; a pivot within a few roundings
    # of zero (the tool axis barely turns in the window) gives NaN, so the window has no
    # start, whichever way the rounding of A fell
    sol = solve_small(A, rhs, rank_rtol=START_RANK_ULPS * jnp.finfo(A.dtype).eps)
    res = (X @ sol - y) * w
    L, R, d = sol
    return jnp.stack([0.0, 0.0, d, R, L]), jnp.sum(res * res)


def _safe_unit(v, tiny):
    """``(v / |v|, |v|, ok)`` with ``ok = |v| > tiny``; zero vector (and zero gradient) when not ok."""
    nn = jnp.sum(v * v)
    ok = nn > tiny * tiny
    norm = jnp.sqrt(jnp.where(ok, nn, 1.0))
    return jnp.where(ok, v / norm, 0.0), jnp.where(ok, norm, 0.0), ok


def face_projection(beta, n0, p, rot, mask):
    """Variable projection of model 2: for the normal ``n(beta)`` solve (d, R, L) exactly.

    The face gap ``n.p + L n.a - d - R sqrt(1 - (n.a)^2)`` is linear in (d, R, L)
    for a fixed normal. ``d`` is eliminated by centring over the valid samples,
    then (L, R) by Gram-Schmidt (with re-orthogonalisation) of the centred
    columns, which stays accurate when R and L are nearly collinear (small tilt
    range: the flat valley that makes the 5-parameter LM slow). A direction at
    rounding level is left out (its parameter is 0).

    **Returns:** ``(projected residuals (M,) m, [d, R, L])``.
    """
    n = normal_from_angles(beta, n0)
    na = rot[:, :, 2] @ n
    s = safe_sqrt(1.0 - na * na)
    y = p @ n
    w = mask.astype(y.dtype)
    cnt = jnp.maximum(jnp.sum(w), 1.0)
    ym, um, vm = (jnp.sum(v * w) / cnt for v in (y, na, s))
    yc, uc, vc = (y - ym) * w, (na - um) * w, (s - vm) * w
    # r = yc + L uc - R vc
    q1, nu, _ = _safe_unit(uc, 1e-13)
    c12 = jnp.dot(q1, vc)
    v1 = vc - c12 * q1
    v1 = v1 - jnp.dot(q1, v1) * q1
    q2, nv, _ = _safe_unit(v1, 1e-12 * jnp.sqrt(jnp.sum(vc * vc)) + 1e-13)
    a1, a2 = jnp.dot(q1, yc), jnp.dot(q2, yc)
    res = yc - a1 * q1 - a2 * q2
    res = res - jnp.dot(q1, res) * q1 - jnp.dot(q2, res) * q2
    # yc ~ -L uc + R vc = (-L nu + R c12) q1 + R nv q2
    R = jnp.where(nv > 0, a2 / jnp.where(nv > 0, nv, 1.0), 0.0)
    L = jnp.where(nu > 0, (R * c12 - a1) / jnp.where(nu > 0, nu, 1.0), 0.0)
    d = ym + L * um - R * vm
    return res, jnp.stack([d, R, L])


def face_projected_residuals(beta, args):
    """Residuals of model 2 with (d, R, L) projected out: beta = [beta1, beta2] about ``n0``."""
    n0, p, rot, mask = args
    return face_projection(beta, n0, p, rot, mask)[0]


def cap_normals(n_c: Float[Array, "3"], n_points: int = 96, max_deg: float = 25.0) -> Float[Array, "G 3"]:
    """``n_points`` unit normals spread evenly (Fibonacci spiral) over the cap of
    half-angle ``max_deg`` around ``n_c``, ``n_c`` itself first."""
    e1, e2 = tangent_basis(n_c)
    k = np.arange(n_points)
    cos_t = 1.0 - (1.0 - np.cos(np.deg2rad(max_deg))) * k / max(n_points - 1, 1)
    sin_t = np.sqrt(np.maximum(1.0 - cos_t * cos_t, 0.0))
    phi = k * np.pi * (3.0 - np.sqrt(5.0))
    return (
        cos_t[:, None] * n_c[None, :]
        + (sin_t * np.cos(phi))[:, None] * e1[None, :]
        + (sin_t * np.sin(phi))[:, None] * e2[None, :]
    )


#: Initial search of the face fit: candidate normals within FACE_CAP_DEG of -mean(a)
#: (the same cap as :mod:`contactjax.facefit` scans).
FACE_CAP_POINTS, FACE_CAP_DEG = facefit.GRID_POINTS, facefit.GRID_DEG


def face_initial_normals(p, rot, mask, k: int = 1):
    """Reference normals for a window: the ``k`` best of ``FACE_CAP_POINTS`` normals around ``-mean(a)``.

    Each candidate is scored by its exact (projected) sum of squares, so the
    search is over the two angles only. The 2-parameter problem has shallow
    local minima in a broad valley, so the fit starts from several of them.

    **Returns:** (k, 3) unit normals, best first.
    """
    a_mean = jnp.sum(rot[:, :, 2] * mask[:, None], axis=0)
    n_c = -a_mean / jnp.linalg.norm(a_mean)
    cands = cap_normals(n_c, FACE_CAP_POINTS, FACE_CAP_DEG)
    zero = jnp.zeros(2, n_c.dtype)
    sse = jax.vmap(lambda n: jnp.sum(face_projected_residuals(zero, (n, p, rot, mask)) ** 2))(cands)
    _, idx = jax.lax.top_k(-jnp.where(jnp.isfinite(sse), sse, jnp.inf), k)
    return cands[idx]


def face_initial_normal(p, rot, mask):
    """The best candidate of :func:`face_initial_normals` (3,)."""
    return face_initial_normals(p, rot, mask, 1)[0]


FACE_STARTS = 3


#: initial damping of the face fit: the exact-Hessian model overshoots in the flat valley
_FACE_LAMBDA0 = 0.1
_FACE_HESSIAN = "exact"


def _face_lm5_start(p, rot, mask):
    """The start of :func:`fit_face_window_lm5` on one window: the best of a cone of normals
    with (d, R, L) solved linearly. **Returns:** ``(theta0 (5,), n0 (3,), P, A (3, M),
    undetermined)``; ``undetermined`` when no candidate has a start (then R = L = 0)."""
    a_mean = jnp.sum(rot[:, :, 2] * mask[:, None], axis=0)
    n_c = -a_mean / jnp.linalg.norm(a_mean)
    cands = _cone_normals(n_c)
    P, A = face_soa(p, rot)  # the values of face_residuals / face_jacobian, fetched faster
    thetas, sse = jax.vmap(lambda n: _face_linear_init_soa(n, P, A, mask))(cands)
    finite = jnp.isfinite(sse)
    k = jnp.argmin(jnp.where(finite, sse, jnp.inf))
    n0 = cands[k]
    # no candidate has a start (the tool axis does not turn in the window, so R and L are
    # not determined): fit from the plane through the tool points (R = L = 0) and report
    # the window as no face fit (rms and cond inf, status NONFINITE), finite throughout
    undetermined = ~jnp.any(finite)
    m = jnp.sum(mask)
    d0 = jnp.sum((P[0] * n0[0] + P[1] * n0[1] + P[2] * n0[2]) * mask) / jnp.maximum(m, 1)
    theta0 = jnp.where(undetermined, jnp.stack([0.0, 0.0, d0, 0.0, 0.0]), thetas[k])
    return theta0, n0, P, A, undetermined


def _face_lm5_mark(res, n0, undetermined, mask):
    """:func:`fit_face_window_lm5`'s output from its LM result: an undetermined window as no fit."""
    res = eqx.tree_at(lambda r: (r.cond, r.status), res, (
        jnp.where(undetermined, jnp.inf, res.cond), jnp.where(undetermined, NONFINITE, res.status)))
    return res, n0, jnp.where(undetermined, jnp.inf, _rms(res.cost, jnp.sum(mask), 5))


def fit_face_window_lm5(p, rot, mask, max_iter: int = 30):
    """Fit model 2 to one window by LM on all five parameters (the original path).

    From the best of a small cone of normals with (d, R, L) solved linearly. Fast
    but, in the flat (R, L) valley of a window with little tilt variation, it
    stops well short of the minimum within ``max_iter`` (see
    ``benchmarks/bench_estimator.py``). A window in which the tool axis does not turn
    (every candidate's linear solve singular to rounding, :data:`START_RANK_ULPS`) does
    not determine R and L: its fit is finite but reported with ``rms`` and ``cond`` inf and
    status ``NONFINITE``, so pass 1 does not grow a plane from it.
    :func:`fit_face_windows_lm5` runs the same fit on many windows at once.
    """
    theta0, n0, P, A, undetermined = _face_lm5_start(p, rot, mask)
    res = levenberg_marquardt(face_residuals_soa, theta0, (n0, P, A, mask), max_iter=max_iter, jac=face_jacobian_soa)
    return _face_lm5_mark(res, n0, undetermined, mask)


#: windows per block of the window fits on lanes (:func:`fit_face_windows_lm5` in
#: :func:`fit_face_windows`, :func:`fit_hole_windows`): a block's per-sample columns
#: (21 samples x 6 x 128 windows, 130 kB for the face) stay in the core's cache, where
#: all of a trial's 1,536 windows at once (1.5 MB) ran 1.3-2x slower, most with the other
#: core busy (``benchmarks/README.md``, session 24)
WINDOW_LANES = 128


def fit_face_windows_lm5(
    p: Float[Array, "B M 3"], rot: Float[Array, "B M 3 3"], mask: Bool[Array, "B M"], max_iter: int = 30
):
    """:func:`fit_face_window_lm5` on every window of a block, the LM with the windows in SIMD
    lanes (:func:`contactjax.facelm.face_lm_lanes`): the same starts, iteration and stopping
    tests, the iterates equal to rounding (its sums are taken in another order).
    **Returns:** ``(LMResult, n0 (B, 3), rms (B,) m)`` with a leading window axis, as
    ``vmap(fit_face_window_lm5)``; residuals, Jacobian and cost are evaluated at the solution.
    """
    theta0, n0, P, A, undetermined = jax.vmap(_face_lm5_start)(p, rot, mask)
    B = p.shape[0]
    pad = -B % lmlanes.LANE_MULTIPLE  # whole SIMD vectors (lmlanes.LANE_MULTIPLE)

    def lanes(x):  # (B, ...) -> (..., B + pad), the last window repeated
        return jnp.moveaxis(lmlanes.pad_lanes(x, pad, axis=0), 0, -1)

    x, it, status = facelm.face_lm_lanes(lanes(theta0), lanes(n0), lanes(P), lanes(A), lanes(mask), max_iter)
    x, it, status = x[:, :B], it[:B], status[:B]

    def result(x, it, status, n0, P, A, mask):
        args = (n0, P, A, mask)
        r, j = face_residuals_soa(x, args), face_jacobian_soa(x, args)
        return lm_result(x, 0.5 * jnp.dot(r, r), r, j, it, status)

    res = jax.vmap(result)(x.T, it, status, n0, P, A, mask)
    return jax.vmap(_face_lm5_mark)(res, n0, undetermined, mask)


#: ``method`` of :func:`fit_face_windows`: "varpro" (converged, batched closed-form Newton,
#: :mod:`contactjax.facefit`), "lm5" (original 5-parameter LM) or "varpro-lm" (the previous
#: per-window variable projection through :func:`levenberg_marquardt`, kept as a reference)
FACE_METHODS = ("varpro", "lm5", "varpro-lm")


def fit_face_window(p, rot, mask, max_iter: int = 30, method: str = "lm5"):
    """Fit model 2 (free plane, R, L) to one window.

    ``method="lm5"`` (default) runs :func:`fit_face_window_lm5`; ``method="varpro"`` the batched
    solver of :mod:`contactjax.facefit` on a batch of one (``x = [0, 0, d, R, L]`` about the
    fitted normal); ``method="varpro-lm"`` what follows (the previous variable projection).

    Variable projection: Levenberg–Marquardt over the two normal angles only,
    with (d, R, L) solved exactly at every step (:func:`face_projection`), and the
    exact Hessian (the residuals are at noise level but the valley is curved, so
    Gauss-Newton crawls), from the best ``FACE_STARTS`` of ``FACE_CAP_POINTS``
    grid normals, keeping the lowest cost. The returned :class:`~contactjax.lm.LMResult`
    is that of the full 5-parameter problem at the solution (``x = [beta1,
    beta2, d, R, L]``, its residuals, Jacobian and condition number); only
    ``iterations`` and ``status`` come from the 2-parameter solve.

    **Returns:** ``(LMResult, reference normal n0 (3,), rms (m))``.
    """
    if method not in FACE_METHODS:
        raise ValueError(f"method must be one of {FACE_METHODS}, got {method!r}")
    if method == "lm5":
        return fit_face_window_lm5(p, rot, mask, max_iter)
    if method == "varpro":
        # the batched solver works on windows in lanes; one window is a batch of one
        return jax.tree_util.tree_map(lambda x: x[0], _fit_face_varpro_batch(p[None], rot[None], mask[None]))
    starts = face_initial_normals(p, rot, mask, FACE_STARTS)

    def solve(n0):
        return levenberg_marquardt(
            face_projected_residuals, jnp.zeros(2, p.dtype), (n0, p, rot, mask), max_iter=max_iter,
            hessian=_FACE_HESSIAN, lambda0=_FACE_LAMBDA0,
        )

    vps = jax.vmap(solve)(starts)
    best = jnp.argmin(jnp.where(jnp.isfinite(vps.cost), vps.cost, jnp.inf))
    vp = jax.tree_util.tree_map(lambda v: v[best], vps)
    n0 = starts[best]
    args = (n0, p, rot, mask)
    _, lin = face_projection(vp.x, n0, p, rot, mask)
    theta = jnp.concatenate([vp.x, lin])
    r = face_residuals(theta, args)
    jac = jax.jacfwd(face_residuals)(theta, args)
    cost = 0.5 * jnp.dot(r, r)
    ok = jnp.isfinite(cost) & jnp.all(jnp.isfinite(theta))
    res = LMResult(
        x=theta,
        cost=cost,
        residuals=r,
        jac=jac,
        iterations=vp.iterations,
        status=jnp.where(ok, vp.status, NONFINITE),
        cond=condition_number(jac),
    )
    m = jnp.sum(mask)
    return res, n0, _rms(res.cost, m, 5)


def _fit_face_varpro_batch(p, rot, mask):
    """:func:`contactjax.facefit.fit_face_batch` packed as ``(LMResult, n0, rms)`` with a batch
    axis; the reference normal is the fitted one, so ``x = [0, 0, d, R, L]``."""
    out = facefit.fit_face_batch(p, rot, mask)
    zero = jnp.zeros_like(out["d"])
    theta = jnp.stack([zero, zero, out["d"], out["R"], out["L"]], axis=-1)
    status = jnp.where(
        out["finite"], jnp.where(out["converged"], CONVERGED, MAX_ITERATIONS), NONFINITE
    )
    m = jnp.sum(mask, axis=-1)
    res = LMResult(
        x=theta, cost=out["cost"], residuals=jnp.zeros(mask.shape, p.dtype),
        jac=jnp.zeros(mask.shape + (5,), p.dtype), iterations=out["accepted"], status=status,
        cond=out["cond"],
    )
    return res, out["n"], _rms(out["cost"], m, 5)


@batchable(static_argnames=("max_iter", "method"))
def fit_face_windows(win: Windows, max_iter: int = 30, method: str = "lm5"):
    """Model 2 with free plane/R/L on every window (pass 1).

    ``method``: ``"lm5"`` (default; LM on the five parameters, fast, often short
    of the minimum at ``max_iter=30``), ``"varpro"`` (:func:`contactjax.facefit.fit_face_batch`:
    variable projection, a 128-normal scan and closed-form exact-Newton steps from its 8
    best local minima; reaches the best known minimum on 99.5 % of true face-contact
    windows in ``benchmarks/bench_estimator.py``; ``max_iter`` does not apply, its
    ``iterations`` are the accepted Newton steps) or ``"varpro-lm"`` (the previous
    per-window variable projection through :func:`~contactjax.lm.levenberg_marquardt`).

    **Returns:** ``(WindowFit, normals (W, 3))`` with ``theta = [beta1, beta2, d, R, L]``
    relative to each window's reference normal (for ``"varpro"`` the fitted normal
    itself, so ``beta = 0``), and the fitted unit normals.
    """
    if method == "varpro":
        res, normals, rms = _fit_face_varpro_batch(win.p, win.rot, win.mask)
        fit = WindowFit(theta=res.x, rms=rms, cond=res.cond, status=res.status, iterations=res.iterations)
        return fit, normals
    # in blocks (lm5: WINDOW_LANES windows; the others: ROW_CHUNK): a long trial's fits would
    # hold every lane's LM intermediates at once (~25 kB a window: 1.3 GB for 50,000)
    if method == "lm5":  # the windows in SIMD lanes, WINDOW_LANES at a time
        res, n0, rms = map_blocks(
            lambda p, r, m: fit_face_windows_lm5(p, r, m, max_iter), (win.p, win.rot, win.mask), WINDOW_LANES
        )
    else:
        res, n0, rms = map_rows(
            lambda p, r, m: fit_face_window(p, r, m, max_iter, method), (win.p, win.rot, win.mask)
        )
    normals = jax.vmap(normal_from_angles)(res.x[:, :2], n0)
    fit = WindowFit(theta=res.x, rms=rms, cond=res.cond, status=res.status, iterations=res.iterations)
    return fit, normals


# --------------------------------------------------------------------------- hole models (pass 2)


class PegPlane(eqx.Module):
    """Fixed common parameters after pass 1: unit normal ``n``, offset ``d`` (m), ``R``, ``L`` (m)."""

    n: Float[Array, "3"]
    d: Float[Array, ""]
    R: Float[Array, ""]
    L: Float[Array, ""]


def hole_centre(geom: PegPlane, cu, cv):
    """Hole centre on the face from in-plane coordinates (m) in the face's tangent basis."""
    e1, e2 = tangent_basis(geom.n)
    return geom.d * geom.n + cu * e1 + cv * e2


def wall_residuals(theta, args):
    """Model 3 with fixed plane/peg: theta = [cu, cv, Rh]; residual radial(A) - Rh."""
    geom, p, rot, mask = args
    c = hole_centre(geom, theta[0], theta[1])
    r = jax.vmap(contacts.wall_gap, in_axes=(0, 0, None, None, None, None, None))(
        p, rot, geom.n, c, geom.R, geom.L, theta[2]
    )
    return jnp.where(mask, r, 0.0)


def inserted_residuals(theta, args):
    """Model 4 with fixed plane/peg: theta = [cu, cv]; residual = lateral offset of b (2 per sample)."""
    geom, p, rot, mask = args
    c = hole_centre(geom, theta[0], theta[1])
    e1, e2 = tangent_basis(geom.n)
    b = p + geom.L * rot[:, :, 2]
    lat = jax.vmap(contacts.lateral, in_axes=(0, None, None))(b, geom.n, c)
    r = jnp.stack([dot3(lat, e1), dot3(lat, e2)], axis=-1)
    return jnp.where(mask[:, None], r, 0.0).reshape(-1)


def hole_plane_coords(
    geom: PegPlane, p: Float[Array, "M 3"], rot: Float[Array, "M 3 3"]
) -> tuple[Float[Array, "M 2"], Float[Array, "M 2"]]:
    """Coordinates (m) in the face's tangent basis ``(e1, e2)`` of every sample's highest rim
    point ``A`` (model 3) and bottom centre ``b`` (model 4), the points whose distance from the
    hole axis the hole models measure.

    With the plane, R and L fixed these points do not depend on the hole parameters, and
    ``c = d n + cu e1 + cv e2`` puts the hole axis at ``(cu, cv)``: :func:`wall_residuals` is
    ``|qa - (cu, cv)| - Rh`` (a circle fit) and :func:`inserted_residuals` is ``qb - (cu, cv)``.
    **Returns:** ``(qa (M, 2), qb (M, 2))``.
    """
    e1, e2 = tangent_basis(geom.n)
    A = jax.vmap(contacts.highest_rim_point, in_axes=(0, 0, None, None, None))(p, rot, geom.n, geom.R, geom.L)
    b = p + geom.L * rot[:, :, 2]
    return (jnp.stack([dot3(A, e1), dot3(A, e2)], axis=1), jnp.stack([dot3(b, e1), dot3(b, e2)], axis=1))


def wall_circle_residuals(theta: Float[Array, "3"], args) -> Float[Array, " M"]:
    """:func:`wall_residuals` on :func:`hole_plane_coords`: ``|qa - (cu, cv)| - Rh`` (m).

    ``theta = [cu, cv, Rh]``, ``args = (qa (M, 2), mask (M,))``; masked samples give zero.
    """
    qa, mask = args
    du, dv = qa[:, 0] - theta[0], qa[:, 1] - theta[1]
    return jnp.where(mask, safe_sqrt(du * du + dv * dv) - theta[2], 0.0)


def wall_circle_jacobian(theta: Float[Array, "3"], args) -> Float[Array, "M 3"]:
    """Jacobian of :func:`wall_circle_residuals` in closed form: ``(-(qa - c) / |qa - c|, -1)``.

    On the axis (``|qa - c| = 0``) the first two columns are zero, as
    :func:`contactjax.geometry.safe_sqrt`'s gradient. Masked rows are zero.
    """
    qa, mask = args
    du, dv = qa[:, 0] - theta[0], qa[:, 1] - theta[1]
    rho2 = du * du + dv * dv
    pos = rho2 > 1e-30  # safe_sqrt's threshold
    inv = jnp.where(pos, 1.0 / jnp.sqrt(jnp.where(pos, rho2, 1.0)), 0.0)
    J = jnp.stack([-du * inv, -dv * inv, -jnp.ones_like(du)], axis=1)
    return jnp.where(mask[:, None], J, 0.0)


def inserted_plane_residuals(theta: Float[Array, "2"], args) -> Float[Array, " M2"]:
    """:func:`inserted_residuals` on :func:`hole_plane_coords`: ``qb - (cu, cv)`` (m), 2 per sample.

    ``theta = [cu, cv]``, ``args = (qb (M, 2), mask (M,))``; masked samples give zeros.
    """
    qb, mask = args
    return jnp.where(mask[:, None], qb - theta[None, :], 0.0).reshape(-1)


def inserted_plane_jacobian(theta: Float[Array, "2"], args) -> Float[Array, "M2 2"]:
    """Jacobian of :func:`inserted_plane_residuals`: ``-I`` per sample (zero where masked)."""
    qb, mask = args
    J = jnp.broadcast_to(-jnp.eye(2, dtype=qb.dtype), (qb.shape[0], 2, 2))
    return jnp.where(mask[:, None, None], J, 0.0).reshape(-1, 2)


def _lateral_mean(geom: PegPlane, p, rot, mask):
    e1, e2 = tangent_basis(geom.n)
    b = p + geom.L * rot[:, :, 2]
    w = mask / jnp.maximum(jnp.sum(mask), 1)
    bm = jnp.sum(b * w[:, None], axis=0)
    return jnp.dot(bm, e1), jnp.dot(bm, e2)


def _inserted_fit(c, qb, mask) -> LMResult:
    """Model 4's least-squares fit in closed form, as an :class:`~contactjax.lm.LMResult`.

    ``qb - (cu, cv)`` is linear in the hole position with the Jacobian ``-I`` at every sample,
    so the minimiser is the masked mean ``c`` of the bottom centres' plane coordinates ``qb``
    (M, 2) (:func:`_lateral_mean`), reached in no iteration, and the column-normalised
    Jacobian's condition number is 1 (``inf`` with no sample: zero columns). Levenberg–Marquardt
    from ``c`` stops there too (its gradient is zero to rounding), but spends an SVD per window.
    """
    args = (qb, mask)
    r = inserted_plane_residuals(c, args)
    cost = 0.5 * jnp.dot(r, r)
    finite = jnp.isfinite(cost) & jnp.all(jnp.isfinite(c))
    return LMResult(
        x=c, cost=cost, residuals=r, jac=inserted_plane_jacobian(c, args), iterations=jnp.asarray(0),
        status=jnp.where(finite, CONVERGED, NONFINITE),
        cond=jnp.where(jnp.any(mask), jnp.asarray(1.0, qb.dtype), jnp.inf),
    )


@batchable(static_argnames=("max_iter",))
def fit_hole_windows(win: Windows, geom: PegPlane, rh_ratio: float = 0.97, max_iter: int = 20):
    """Models 3 and 4 with the plane, R and L fixed, on every window (pass 2).

    Each window's rim points and bottom centres are put in the face's plane once
    (:func:`hole_plane_coords`); model 3 is then an LM fit of :func:`wall_circle_residuals`
    (the values of :func:`wall_residuals`) with its closed-form Jacobian, the windows in SIMD
    lanes (:mod:`contactjax.lmlanes`, :data:`WINDOW_LANES` at a time), and model 4's
    :func:`inserted_plane_residuals` (those of :func:`inserted_residuals`), linear in the hole
    position, is solved in closed form (:func:`_inserted_fit`; ``iterations`` 0, ``cond`` 1).

    **Returns:** ``(wall WindowFit with theta=[cu, cv, Rh], inserted WindowFit with theta=[cu, cv])``.
    """

    return map_blocks(lambda p, r, m: _fit_hole_block(p, r, m, geom, rh_ratio, max_iter),
                      (win.p, win.rot, win.mask), WINDOW_LANES)


def wall_circle_normal_equations(theta, data):
    """Cost, ``J^T J`` and ``J^T r`` of :func:`wall_circle_residuals` at ``theta`` (3, B) for
    every lane (window) of ``data = (qa (2, M, B), mask (M, B))``, for
    :mod:`contactjax.lmlanes` (rows as :func:`wall_circle_jacobian`)."""
    qa, mask = data
    du, dv = qa[0] - theta[0], qa[1] - theta[1]
    rho2 = du * du + dv * dv
    pos = rho2 > 1e-30  # safe_sqrt's threshold
    rho = jnp.where(pos, jnp.sqrt(jnp.where(pos, rho2, 1.0)), 0.0)
    inv = jnp.where(pos, 1.0 / jnp.sqrt(jnp.where(pos, rho2, 1.0)), 0.0)
    cols = jnp.stack([-du * inv, -dv * inv, -jnp.ones_like(du), rho - theta[2]], axis=1)  # (M, 4, B)
    return lmlanes.normal_equations(cols, mask)


def _fit_hole_block(p, rot, mask, geom, rh_ratio, max_iter):
    """:func:`fit_hole_windows` on a block of windows (B, M, ...), model 3's LM on lanes."""

    def prepare(p, rot, mask):
        cu, cv = _lateral_mean(geom, p, rot, mask)
        # the rim points and bottom centres do not move with the hole parameters: compute
        # them once, not in every LM iteration (and the Jacobians in closed form)
        qa, qb = hole_plane_coords(geom, p, rot)
        return jnp.stack([cu, cv, geom.R / rh_ratio]), qa, qb

    x0, qa, qb = jax.vmap(prepare)(p, rot, mask)
    B = p.shape[0]
    pad = -B % lmlanes.LANE_MULTIPLE  # whole SIMD vectors (lmlanes.LANE_MULTIPLE)

    def lanes(x):  # (B, ...) -> (..., B + pad)
        return jnp.moveaxis(lmlanes.pad_lanes(x, pad, axis=0), 0, -1)

    data = (jnp.moveaxis(lanes(qa), 1, 0), lanes(mask))  # qa (2, M, B + pad)
    out = lmlanes.lm_run(lmlanes.lm_init(lanes(x0), data, wall_circle_normal_equations), data, max_iter,
                         wall_circle_normal_equations)
    x, it, status = out["x"][:, :B].T, out["it"][:B], out["status"][:B]

    def result(x, it, status, c, qa, qb, mask):
        args = (qa, mask)
        r = wall_circle_residuals(x, args)
        r3 = lm_result(x, 0.5 * jnp.dot(r, r), r, wall_circle_jacobian(x, args), it, status)
        r4 = _inserted_fit(c, qb, mask)
        m = jnp.sum(mask)
        return r3, _rms(r3.cost, m, 3), r4, _rms(r4.cost, 2 * m, 2)

    r3, rms3, r4, rms4 = jax.vmap(result)(x, it, status, x0[:, :2], qa, qb, mask)
    f3 = WindowFit(theta=r3.x, rms=rms3, cond=r3.cond, status=r3.status, iterations=r3.iterations)
    f4 = WindowFit(theta=r4.x, rms=rms4, cond=r4.cond, status=r4.status, iterations=r4.iterations)
    return f3, f4


def sliding_min(z: np.ndarray, half: int) -> np.ndarray:
    """Minimum of ``z`` over the windows (centred, ``2 half + 1`` long) that cover each sample."""
    n = z.shape[0]
    zp = np.concatenate([np.full(half, np.inf), z, np.full(half, np.inf)])
    stack = np.stack([zp[k : k + n] for k in range(2 * half + 1)])
    return stack.min(axis=0)


# --------------------------------------------------------------------------- plane hypotheses (pass 1)


def _grow_one(theta, n0, p, rot, valid, sigma, rounds: int, max_iter: int, k_in: float):
    """Region growing from one window's face fit: inliers -> pooled LM -> inliers ..."""
    ones = jnp.ones(p.shape[0], bool)

    def body(_, th):
        g = face_residuals(th, (n0, p, rot, ones))
        n = normal_from_angles(th[:2], n0)
        into = -(rot[:, :, 2] @ n) > 0.5  # the rim rests on a face the peg points into
        inl = (jnp.abs(g) < k_in * sigma) & valid & into
        res = levenberg_marquardt(face_residuals, th, (n0, p, rot, inl), max_iter=max_iter)
        return jnp.where(jnp.all(jnp.isfinite(res.x)), res.x, th)

    theta = jax.lax.fori_loop(0, rounds, body, theta)
    g = face_residuals(theta, (n0, p, rot, ones))
    return theta, g


@batchable(static_argnames=("rounds", "max_iter"))
def grow_face_hypotheses(
    theta: Float[Array, "H 5"],
    n0: Float[Array, "H 3"],
    p: Float[Array, "N 3"],
    rot: Float[Array, "N 3 3"],
    valid: Bool[Array, " N"],
    sigma: float,
    rounds: int = 6,
    max_iter: int = 30,
    k_in: float = 3.0,
):
    """Grow each face hypothesis (a window fit) over the whole trial.

    Each hypothesis alternates between taking every sample within ``k_in * sigma``
    (m) of its plane as an inlier and refitting the plane, R and L to them, so a
    true face fit spreads over the whole face segment while a lucky fit to free
    motion stays confined to its window.

    **Returns:** ``(theta (H, 5), face gaps (H, N) m)`` of the grown hypotheses.
    """
    return jax.vmap(lambda th, n: _grow_one(th, n, p, rot, valid, sigma, rounds, max_iter, k_in))(
        theta, n0
    )
