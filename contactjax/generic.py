"""General multiple-model engine for task files with any contact models (the paper's method).

For a :class:`~contactjax.taskfile.TaskSpec` whose states use arbitrary contact
models (``gap(params, p, rot)`` in ``jax.numpy``), :func:`analyze_task`:

1. turns the trial into analysis-rate poses and moving windows (seconds, stride);
2. fits every model to every window by Levenberg–Marquardt in one jit-compiled
   call (``vmap`` over windows, every model inside the same ``jit``; autodiff
   Jacobians; SVD condition numbers). Only a model's *free* parameters are fitted:
   its per-window ones and the common ones not yet fixed by a pooled fit.
   Windows whose condition number exceeds ``cond_max``, that do not converge to
   finite values or land outside the parameters' bounds are missing observations;
3. turns each model's window residual into a dimensionless feature
   (``log(RMS / noise)``, or once a model has no free parameter left, its signed
   per-sample gap ``asinh(gap / 4 noise)``) and decodes the states with a
   log-space Gaussian HMM by Viterbi (minimum durations as sub-state chains);
4. multi-pass: pools each state's samples to fit its still-free common
   parameters (best-determined state first, robust trimming), fixes those that
   are well conditioned and inside their bounds, and segments again, until the
   segmentation stops changing; the final properties come from one joint pooled
   fit of every parameter over every state, with Gauss–Newton uncertainties.

Per-window parameters are fitted in every window; in pooled fits each
contiguous segment of the state gets its own copy (the paper's anticipated path).
"""

from __future__ import annotations

import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from . import determinism, hmm, task
from .blas import with_single_threaded_blas
from .estimate import Poses, bucket_size, hold_nearest, make_windows, pad_poses, prepare_poses, window_half, window_step
from .io import Trial
from .lm import gram, levenberg_marquardt
from .results import Result
from .segment import AnalysisError
from .steps import nearest_steps, steps_within
from .taskfile import TaskSpec

_DEBUG = bool(os.environ.get("CONTACTJAX_DEBUG"))

# Emission tables (mean, sd) of the dimensionless features, per (own state, other state, free).
#: window feature log(RMS / noise): the own model fits at the noise level, others fit poorly
WINDOW_OWN, WINDOW_OTHER = (0.2, 0.45), (2.0, 1.5)
#: signed-gap feature asinh(gap / (4 noise)): zero in the own state, clearance when free
GAP_OWN, GAP_FREE, GAP_OTHER = (0.0, 0.4), (2.5, 1.5), (0.0, 3.0)
#: vector-residual feature log(|r| / noise + 0.1)
VEC_OWN, VEC_OTHER = (0.3, 0.6), (2.0, 1.5)
#: an ill-conditioned window fit still counts as evidence against its model when its
#: feature log(RMS / noise) exceeds this (more freedom than identifiable, and still a poor fit)
Z_POOR = 1.0
#: fewest samples of a state for a pooled fit, beyond its parameter count
MIN_POOL_EXTRA = 8


# --------------------------------------------------------------------------- parameter plumbing
#
# Every fit works on a model's full parameter vector with a traced boolean mask of the
# free entries: held entries pass through ``stop_gradient`` (zero Jacobian columns, so
# LM leaves them where they are), and one compiled program serves every pass,
# whichever parameters the pooled fits have fixed so far.


def _mkey(model):
    """Cache key of a model: its class and attributes, so reloading a task file reuses
    the compiled programs (a new instance with the same options fits the same way)."""
    return (type(model), tuple(sorted((k, repr(v)) for k, v in vars(model).items())))


def _hold_params(x, free_mask):
    return jnp.where(free_mask, x, jax.lax.stop_gradient(x))


def _model_gaps(model, params, p, rot):
    """Gaps (N, r) of one model at every pose, for one parameter dict."""
    return jax.vmap(lambda pp, rr: jnp.atleast_1d(model.gap(params, pp, rr)))(p, rot)


def masked_condition_number(jac, free_mask):
    """Condition number of the column-normalised Jacobian restricted to the free columns.

    The normalised Gram matrix with held rows/columns replaced by the identity has the
    free block's eigenvalues plus ones, which lie between them (unit diagonal), so its
    extreme eigenvalues are the free block's. ``inf`` when rank deficient.
    """
    norms = jnp.linalg.norm(jac, axis=0)
    bad_col = free_mask & ~(norms > 0)
    js = jac / jnp.where(norms > 0, norms, 1.0)
    g = gram(js)
    both = free_mask[:, None] & free_mask[None, :]
    g = jnp.where(both, g, jnp.eye(g.shape[0], dtype=g.dtype))
    ev = jnp.linalg.eigvalsh(g)
    ok = (ev[0] > ev[-1] * 1e-24) & ~jnp.any(bad_col) & jnp.all(jnp.isfinite(ev)) & jnp.any(free_mask)
    ok = ok & (jac.shape[0] >= jnp.sum(free_mask))
    return jnp.where(ok, jnp.sqrt(ev[-1] / jnp.where(ok, ev[0], 1.0)), jnp.inf)


# --------------------------------------------------------------------------- window fits


def _window_start(model, x0, p, rot, mask, free_mask):
    """Start of one window's fit: ``x0``, with the model's optional data-driven guesses
    (``model.window_init(params, p, rot, mask) -> dict``) for its free parameters."""
    init = getattr(model, "window_init", None)
    if init is None:
        return x0
    guess = init(dict(zip(model.params, x0)), p, rot, mask)
    x = x0
    for i, n in enumerate(model.params):
        if n in guess:
            x = x.at[i].set(jnp.where(free_mask[i], jnp.asarray(guess[n], x0.dtype), x0[i]))
    return x


def _window_residuals(model):
    def fun(x, args):
        fm, pw, rw, mw = args
        g = _model_gaps(model, dict(zip(model.params, _hold_params(x, fm))), pw, rw)
        return jnp.where(mw[:, None], g, 0.0).reshape(-1)

    return fun


_WINDOW_CACHE: dict = {}


def _window_fitter(models, max_iter):
    """One jitted function fitting every model's free parameters to every window
    (``vmap`` over windows, all models in the same ``jit``)."""
    key = (tuple(_mkey(m) for m in models), max_iter)
    if key in _WINDOW_CACHE:
        return _WINDOW_CACHE[key]

    def one_model(model, x0, fm, p, rot, mask):
        fun = _window_residuals(model)

        def fit(pw, rw, mw):
            x0w = _window_start(model, x0, pw, rw, mw, fm)
            res = levenberg_marquardt(fun, x0w, (fm, pw, rw, mw), max_iter=max_iter)
            m = jnp.sum(mw) * res.residuals.shape[0] / mw.shape[0]
            rms = jnp.sqrt(2.0 * res.cost / jnp.maximum(m - jnp.sum(fm), 1.0))
            return res.x, rms, masked_condition_number(res.jac, fm)

        return jax.vmap(fit)(p, rot, mask)

    @determinism.jit
    def run(x0s, fms, p, rot, mask):
        return [one_model(m, x0, fm, p, rot, mask) for m, x0, fm in zip(models, x0s, fms)]

    _WINDOW_CACHE[key] = run
    return run


_PROBE_CACHE: dict = {}
#: windows probed for conditioning before a model's window fits
N_PROBE = 48


def _probe_fitter(models):
    """Jitted condition numbers of every model's window Jacobian at its start (no fit)."""
    key = tuple(_mkey(m) for m in models)
    if key in _PROBE_CACHE:
        return _PROBE_CACHE[key]

    def one_model(model, x0, fm, p, rot, mask):
        fun = _window_residuals(model)

        def cond(pw, rw, mw):
            x0w = _window_start(model, x0, pw, rw, mw, fm)
            return masked_condition_number(jax.jacfwd(fun)(x0w, (fm, pw, rw, mw)), fm)

        return jax.vmap(cond)(p, rot, mask)

    @determinism.jit
    def run(x0s, fms, p, rot, mask):
        return [one_model(m, x0, fm, p, rot, mask) for m, x0, fm in zip(models, x0s, fms)]

    _PROBE_CACHE[key] = run
    return run


@determinism.jit(static_argnums=(0,))
def _sample_gaps(model, params, p, rot):
    return _model_gaps(model, params, p, rot)


# --------------------------------------------------------------------------- pooled fits


_POOL_CACHE: dict = {}


def _pool_fitter(models, names, per_seg, n_segs, max_iter=60):
    """Jitted joint LM over the selected samples of every contact state.

    ``names``: the task's common parameter names (the first entries of the vector,
    free ones by a traced mask); ``per_seg[k]``: model k's per-window names, one copy
    per segment (``n_segs[k]`` segments) after them. Residuals are each state's gaps
    over its mask, divided by that state's scale.
    """
    key = (tuple(_mkey(m) for m in models), names, per_seg, n_segs, max_iter)
    if key in _POOL_CACHE:
        return _POOL_CACHE[key]
    offs = np.cumsum([len(names)] + [len(pw) * s for pw, s in zip(per_seg, n_segs)])

    def residuals(x, args):
        fm, seg_ids, masks, scales, p, rot = args
        x = _hold_params(x, fm)
        base = {n: x[i] for i, n in enumerate(names)}
        out = []
        for k, m in enumerate(models):
            npw = len(per_seg[k])
            if npw:
                seg_par = x[offs[k] : offs[k + 1]].reshape(n_segs[k], npw)

                def g_one(pp, rr, sid, seg_par=seg_par, m=m, k=k):
                    prm = dict(base)
                    prm.update({n: seg_par[sid, j] for j, n in enumerate(per_seg[k])})
                    return jnp.atleast_1d(m.gap(prm, pp, rr))

                g = jax.vmap(g_one)(p, rot, seg_ids[k])
            else:
                g = _model_gaps(m, base, p, rot)
            out.append((jnp.where(masks[k][:, None], g, 0.0) / scales[k]).reshape(-1))
        return jnp.concatenate(out)

    @determinism.jit
    def run(x0, fm, seg_ids, masks, scales, p, rot):
        args = (fm, seg_ids, masks, scales, p, rot)
        res = levenberg_marquardt(residuals, x0, args, max_iter=max_iter)
        ones = tuple(jnp.ones_like(mk) for mk in masks)
        r_all = residuals(res.x, (fm, seg_ids, ones, jnp.ones_like(scales), p, rot))
        return res, r_all, masked_condition_number(res.jac, fm)

    _POOL_CACHE[key] = (run, offs)
    return run, offs


def _segment_ids(mask: np.ndarray) -> tuple[np.ndarray, int]:
    """Run index (0..S-1) of each sample in ``mask`` (0 elsewhere) and the run count S."""
    m = mask.astype(int)
    starts = np.diff(np.concatenate([[0], m])) == 1
    ids = np.cumsum(starts) - 1
    return np.where(mask, np.maximum(ids, 0), 0), int(starts.sum())


def _robust_scale(r: np.ndarray) -> float:
    if r.size == 0:
        return float("nan")
    return float(1.4826 * np.median(np.abs(r - np.median(r))))


def _erode(mask: np.ndarray, k: int) -> np.ndarray:
    """Drop ``k`` samples at both ends of every run of ``mask`` (runs shorter than ``2 k + 8`` kept whole)."""
    if k <= 0 or not mask.any():
        return mask
    out = mask.copy()
    m = np.concatenate([[False], mask, [False]]).astype(int)
    for a, b in zip(np.flatnonzero(np.diff(m) == 1), np.flatnonzero(np.diff(m) == -1)):
        if b - a >= 2 * k + 8:
            out[a : a + k] = False
            out[b - k : b] = False
    return out


class _Engine:
    """State of one analysis: the task, poses, current parameter values and fixed set."""

    def __init__(self, spec: TaskSpec, poses: Poses, N: int):
        self.spec = spec
        self.poses = poses
        self.N = N
        self.p = jnp.asarray(poses.p)
        self.rot = jnp.asarray(poses.rot)
        self.values = {n: float(spec.init[n]) for n in spec.param_names}
        self.fixed: set[str] = set()
        self.fix_order: list[str] = []
        self.skipped: list[str] = []
        self.contact = [k for k, s in enumerate(spec.states) if s.model is not None]
        self.scales = {k: np.nan for k in self.contact}
        self.common = tuple(n for n in spec.param_names if not _is_per_window(spec, n))

    # ---- helpers
    def free_of(self, k):
        s = self.spec.states[k]
        return tuple(n for n in s.params if n in s.per_window or n not in self.fixed)

    def in_bounds(self, name, v) -> np.ndarray:
        lo, hi = self.spec.bounds.get(name, (-np.inf, np.inf))
        return (v >= lo) & (v <= hi)

    def plausible(self, vals: dict) -> bool:
        return all(np.isfinite(v) and bool(self.in_bounds(n, v)) for n, v in vals.items())

    # ---- window features
    def window_features(self, win, centres, sigma0):
        """Fit every model's free parameters in every window (those whose probe
        windows are all ill-conditioned at the start are skipped this pass)."""
        spec = self.spec
        models = tuple(spec.states[k].model for k in self.contact)
        x0s = [jnp.asarray([self.values[n] for n in m.params]) for m in models]
        fms = [np.array([n in self.free_of(k) for n in spec.states[k].params]) for k in self.contact]
        out = {}
        if not any(fm.any() for fm in fms):
            return out
        valid_c = np.flatnonzero(self.poses.valid[centres])
        probe = centres[valid_c[:: max(1, valid_c.size // N_PROBE)][:N_PROBE]]
        probe = np.resize(probe, N_PROBE)  # fixed count: one compiled program
        conds = _probe_fitter(models)(x0s, [jnp.asarray(f) for f in fms], win.p[probe], win.rot[probe], win.mask[probe])
        self.skipped = []
        for j, k in enumerate(self.contact):
            if fms[j].any() and not np.any(np.asarray(conds[j]) < spec.analysis.cond_max):
                self.skipped.append(spec.states[k].name)
                fms[j] = np.zeros_like(fms[j])  # nothing to fit: LM stops at once
        if not any(fm.any() for fm in fms):
            return out
        run = _window_fitter(models, spec.analysis.lm_iterations)
        fits = run(x0s, [jnp.asarray(f) for f in fms], win.p[centres], win.rot[centres], win.mask[centres])
        for j, (k, (x, rms, cond)) in enumerate(zip(self.contact, fits)):
            if not fms[j].any():
                continue
            s = spec.states[k]
            x, rms, cond = np.asarray(x), np.asarray(rms), np.asarray(cond)
            fr = tuple(n for n, f in zip(s.params, fms[j]) if f)
            idx = [s.params.index(n) for n in fr]
            x = x[:, idx]
            ok = np.isfinite(rms) & np.all(np.isfinite(x), axis=1) & (cond < spec.analysis.cond_max)
            for jj, n in enumerate(fr):
                ok &= self.in_bounds(n, x[:, jj])
            out[k] = dict(theta=x, rms=rms, cond=cond, ok=ok, free=fr)
        return out

    def sample_gaps(self, k):
        s = self.spec.states[k]
        params = {n: jnp.asarray(self.values[n]) for n in s.params}
        return np.asarray(_sample_gaps(s.model, params, self.p, self.rot))

    # ---- pooled estimation
    def pooled(self, ks, masks, free, rounds=3, kk=4.0):
        """Joint robust LM of the common names ``free`` (plus per-segment copies of the
        per-window names of states ``ks``) over the masked samples of states ``ks``.

        **Returns:** ``(values of free names, LMResult, per-state scales, inlier masks,
        residual count, condition number of the free columns)``.
        """
        spec = self.spec
        contact = self.contact
        models = tuple(spec.states[k].model for k in contact)
        per_seg = tuple(spec.states[k].per_window for k in contact)
        Np = self.p.shape[0]
        full = {k: np.zeros(Np, bool) for k in contact}
        for k, m in zip(ks, masks):
            full[k] = m.copy()
        inl = dict(full)
        scales = np.array([self.scales[k] if np.isfinite(self.scales[k]) else self.sigma0 for k in contact])
        x_common = np.array([self.values[n] for n in self.common])
        fm_common = np.array([n in free for n in self.common])
        res = cond = None
        for _ in range(rounds):
            ids, nsegs = [], []
            for k in contact:
                i, n = _segment_ids(inl[k]) if spec.states[k].per_window else (np.zeros(Np, int), 0)
                ids.append(i)
                nsegs.append(max(n, 1) if spec.states[k].per_window else 0)
            run, offs = _pool_fitter(models, self.common, per_seg, tuple(nsegs))
            seg_x = [np.tile([self.values[n] for n in pw], ns) for pw, ns in zip(per_seg, nsegs)]
            fm_seg = [np.full(len(pw) * ns, k in ks) for k, pw, ns in zip(contact, per_seg, nsegs)]
            x0 = np.concatenate([x_common, *seg_x])
            fm = np.concatenate([fm_common, *fm_seg]).astype(bool)
            res, r_all, cond = run(
                jnp.asarray(x0), jnp.asarray(fm), tuple(jnp.asarray(i) for i in ids),
                tuple(jnp.asarray(inl[k]) for k in contact), jnp.asarray(scales), self.p, self.rot,
            )
            x = np.asarray(res.x)
            if not np.all(np.isfinite(x)):
                break
            x_common = x[: len(self.common)]
            r_all = np.asarray(r_all)
            pos, changed = 0, False
            for j, k in enumerate(contact):
                m_r = int(getattr(spec.states[k].model, "residuals_per_sample", 1))
                r = r_all[pos : pos + Np * m_r].reshape(Np, m_r)
                pos += Np * m_r
                if k not in ks:
                    continue
                r1 = r[:, 0] if m_r == 1 else np.linalg.norm(r, axis=1) / np.sqrt(m_r)
                sel = full[k]
                if m_r == 1:
                    s = _robust_scale(r1[sel])
                    dev = np.abs(r1 - np.median(r1[sel]))
                else:
                    s = float(np.sqrt(np.median(r1[sel] ** 2)))
                    dev = r1
                s = max(s, 1e-9)
                keep = sel & (dev < kk * s)
                scales[j] = s
                if keep.sum() >= max(len(free) + 2, sel.sum() // 2) and not np.array_equal(keep, inl[k]):
                    inl[k] = keep
                    changed = True
            if not changed:
                break
        n_res = int(sum(inl[k].sum() * int(getattr(spec.states[k].model, "residuals_per_sample", 1)) for k in ks))
        vals = {n: float(v) for n, v in zip(self.common, x_common) if n in free}
        sc = [float(scales[contact.index(k)]) for k in ks]
        return vals, res, sc, [inl[k] for k in ks], n_res, float(cond) if cond is not None else np.inf


def _decode(obs, obs_mask, means, sds, log_init, log_trans, m_dur, length):
    """Viterbi states (indices into the sub-HMM's states) of the chain with a minimum
    duration of ``m_dur`` steps per state (:func:`task.expand_min_duration`), decoded in
    its K-state form by the structured decoder (the dense chain's path)."""
    le = hmm.gaussian_log_emissions(jnp.asarray(obs), jnp.asarray(obs_mask), jnp.asarray(means), jnp.log(jnp.asarray(sds)))
    mask = jnp.asarray(obs_mask.any(axis=1))
    path, _ = _viterbi_md(jnp.asarray(log_init), jnp.asarray(log_trans), le, min_duration=int(m_dur), mask=mask, length=length)
    return np.asarray(path)


_viterbi_md = determinism.jit(hmm.viterbi_min_duration, static_argnames=("min_duration", "substates"))


def _sub_hmm(A, pi, active, use_other, dt, mean_duration):
    """Log initial / transition matrices of the HMM over the ``active`` states (and an
    "other" state collecting the inactive ones when ``use_other``), before the minimum
    duration expansion (`_decode` decodes that chain). Rows are renormalised over what
    remains; structural zeros stay."""
    K = A.shape[0]
    inactive = [j for j in range(K) if j not in active]
    As = A[np.ix_(active, active)].copy()
    ps = pi[active].copy()
    if use_other:
        to_other = A[np.ix_(active, inactive)].sum(axis=1)
        p_leave = min(0.5, dt / float(np.mean(mean_duration)))
        n = len(active)
        As = np.block([[As, to_other[:, None]], [np.full((1, n), p_leave / n), np.array([[1.0 - p_leave]])]])
        ps = np.concatenate([ps, [pi[inactive].sum()]])
    As = As / As.sum(axis=1, keepdims=True)
    ps = ps / ps.sum() if ps.sum() > 0 else np.full(ps.shape, 1.0 / ps.size)
    return task.safe_log(ps), task.safe_log(As)


def _hold(values: np.ndarray, centres: np.ndarray, n: int) -> np.ndarray:
    """Per-sample values from window-centre values: each sample takes its nearest centre's."""
    if centres.shape[0] == n:
        return values
    return hold_nearest(values, int(centres[1] - centres[0]), n)


# --------------------------------------------------------------------------- pipeline


@with_single_threaded_blas
def analyze_task(trial: Trial, spec: TaskSpec) -> Result:
    """Segment ``trial`` into the states of ``spec`` and estimate the models' parameters.

    **Arguments:**
    - `trial`: a validated :class:`~contactjax.io.Trial`.
    - `spec`: a :class:`~contactjax.taskfile.TaskSpec` (from :func:`~contactjax.taskfile.load_task`).

    **Returns:** a :class:`~contactjax.results.Result`: ``states`` (T,) in 1..K (state k is
    ``spec.states[k - 1]``) per original sample, ``properties`` the pooled parameters by
    name (plus each model's ``derived`` properties; ``None`` for parameters no segment
    determined), ``uncertainties`` their 1-sigma Gauss–Newton standard deviations,
    ``passes`` the per-pass segmentations and ``diagnostics`` the features.

    **Raises:** :class:`~contactjax.segment.AnalysisError` when the trial is too short
    for one window or a window cannot hold enough samples for a model's parameters.
    """
    t0 = time.perf_counter()
    a = spec.analysis
    src = trial.source or trial.name
    poses0 = prepare_poses(trial, a.max_rate)
    N = poses0.t.shape[0]
    if N < 3:
        raise AnalysisError(f"{src}: only {N} analysis samples")
    dt = poses0.dt
    half = window_half(a.window_s, dt)
    n_win = 2 * half + 1
    for s in spec.states:
        if s.model is not None:
            need = len(s.params) + 2
            if n_win * int(getattr(s.model, "residuals_per_sample", 1)) < need:
                raise AnalysisError(
                    f"{spec.path}: key 'analysis.window_s': a {a.window_s:g} s window holds {n_win} samples of "
                    f"{src} ({1 / dt:.3g} Hz), too few for the {len(s.params)} parameters of state {s.name!r}"
                )
    if N < n_win:
        raise AnalysisError(f"{src}: trial lasts {trial.duration:.3g} s, shorter than one {a.window_s:g} s window")
    poses = pad_poses(poses0, bucket_size(N))
    Np = poses.t.shape[0]
    valid = poses.valid
    win = make_windows(poses, a.window_s)
    stride = window_step(a.stride_s, dt)
    centres = np.arange(0, Np, stride)
    eng = _Engine(spec, poses, N)
    K = spec.n_states
    names = spec.state_names

    # HMM matrices (minimum durations as sub-state chains are added per pass)
    m_dur = max(1, nearest_steps(a.min_duration, dt, ties_up=False))
    A_full = spec.transition_matrix(dt, np.maximum(spec.mean_duration - a.min_duration, dt))
    pi_full = spec.initial_probabilities()
    erode = steps_within(a.pool_margin_s, dt)

    passes: dict[str, np.ndarray] = {}
    diag: dict = {"analysis_t": poses.t[:N], "features": {}, "active_states": {}}
    path = None
    converged = False
    eng.sigma0 = np.nan
    for k_pass in range(1, a.passes + 1):
        wf = eng.window_features(win, centres, eng.sigma0)
        if k_pass == 1:
            good = np.concatenate([f["rms"][f["ok"] & valid[centres]] for f in wf.values()] or [np.zeros(0)])
            if good.size == 0:
                return _all_free(trial, spec, poses, "no window fits any contact model well conditioned", t0)
            eng.sigma0 = max(float(np.quantile(good, 0.1)), 1e-9)
        # states decodable in this pass: no-contact states, fully fixed models, and models
        # with enough well-conditioned good window fits; the others wait for a later pass
        active = []
        zs = {}
        for k in range(K):
            st = spec.states[k]
            if st.model is None:
                active.append(k)
            elif k in wf:
                f = wf[k]
                zs[k] = np.log(np.maximum(f["rms"], 1e-300) / eng.sigma0)
                n_good = int(np.sum(f["ok"] & (zs[k] < Z_POOR) & valid[centres]))
                if n_good >= max(MIN_POOL_EXTRA, 0.01 * N / stride):
                    active.append(k)
            elif not eng.free_of(k):
                active.append(k)
        if not any(spec.states[k].model is not None for k in active):
            if path is None:
                return _all_free(trial, spec, poses, "no contact model is identifiable from the windows", t0)
            break
        use_other = len(active) < K and all(spec.states[k].model is not None for k in active)
        hstates = active + ([-1] if use_other else [])
        li, lt = _sub_hmm(A_full, pi_full, active, use_other, dt, spec.mean_duration)
        diag["active_states"][f"pass{k_pass}"] = [spec.states[k].name for k in active]
        cols, cmask, means, sds, kinds = [], [], [], [], []
        for k in active:
            st = spec.states[k]
            if st.model is None:
                continue
            free_like = [j == -1 or spec.states[j].model is None for j in hstates]
            if k in wf:
                f, z = wf[k], zs[k]
                # ill-conditioned but poor fits are evidence against the model; ill-conditioned
                # good fits say nothing (the parameters are not identifiable)
                seen = (f["ok"] | (np.isfinite(z) & (z > Z_POOR)))
                cols.append(_hold(np.where(seen, z, 0.0), centres, Np))
                cmask.append(_hold(seen, centres, Np) & valid)
                tab = [WINDOW_OWN if j == k else WINDOW_OTHER for j in hstates]
                kinds.append(("window", st.name))
            else:
                g = eng.sample_gaps(k)
                sc = eng.scales[k] if np.isfinite(eng.scales[k]) else eng.sigma0
                if g.shape[1] == 1:
                    cols.append(np.arcsinh(g[:, 0] / (4 * sc)))
                    tab = [GAP_OWN if j == k else (GAP_FREE if fl else GAP_OTHER) for j, fl in zip(hstates, free_like)]
                    kinds.append(("gap", st.name))
                else:
                    cols.append(np.log(np.linalg.norm(g, axis=1) / np.sqrt(g.shape[1]) / sc + 0.1))
                    tab = [VEC_OWN if j == k else VEC_OTHER for j in hstates]
                    kinds.append(("vector_gap", st.name))
                cmask.append(valid.copy())
            means.append([t_[0] for t_ in tab])
            sds.append([t_[1] for t_ in tab])
        obs = np.stack(cols, axis=1)
        om = np.stack(cmask, axis=1)
        sub = _decode(obs, om, np.array(means).T, np.array(sds).T, li, lt, m_dur, N)
        new_path = np.asarray(hstates)[sub]
        passes[f"hmm{k_pass}"] = np.where(new_path >= 0, new_path + 1, 0)
        diag["features"][f"pass{k_pass}"] = {f"{kd}:{nm}": obs[:N, j] for j, (kd, nm) in enumerate(kinds)}
        all_fixed = all(n in eng.fixed for n in spec.param_names if not _is_per_window(spec, n))
        if path is not None and np.array_equal(new_path, path) and all_fixed:
            converged = True
            break
        path = new_path
        # ---- pooled estimation of the still-free common parameters, best-determined state first
        progress = True
        while progress:
            progress = False
            order = sorted(
                (k for k in eng.contact if any(n not in eng.fixed for n in spec.states[k].common)),
                key=lambda k: sum(n not in eng.fixed for n in spec.states[k].common),
            )
            for k in order:
                s = spec.states[k]
                free = tuple(n for n in s.common if n not in eng.fixed)
                sel = _erode((path == k) & valid, erode)
                if sel.sum() < len(free) + MIN_POOL_EXTRA:
                    continue
                if k in wf:
                    # start from the median of the state's good window estimates
                    f = wf[k]
                    in_state = f["ok"] & ((path == k) & valid)[centres]
                    if in_state.sum() >= 3:
                        for j, n in enumerate(f["free"]):
                            if n in free:
                                eng.values[n] = float(np.median(f["theta"][in_state, j]))
                saved = dict(eng.values)
                vals, res, scales, inl, n_res, cond = eng.pooled([k], [sel], free)
                if _DEBUG:
                    print(f"  pass {k_pass} pool {s.name}: {sel.sum()} samples, cond {cond:.3g}, {vals}")
                if res is not None and eng.plausible(vals) and cond < a.cond_max:
                    eng.values.update(vals)
                    eng.scales[k] = float(scales[0]) * 1.0
                    eng.fixed.update(free)
                    eng.fix_order.append(f"pass {k_pass}: {s.name} -> {', '.join(free)}")
                    progress = True
                else:
                    eng.values = saved
        # ---- all fixed: refine everything jointly on the current segmentation
        if all(n in eng.fixed for n in spec.param_names if not _is_per_window(spec, n)):
            _joint_refine(eng, path, valid, erode)

    path = np.where(path >= 0, path, 0)  # samples only an "other" state explained: first state
    props, unc, used = _final(eng, path, valid, erode)
    to_samples = poses.sample_to_pose
    diag.update(
        noise_scale=eng.sigma0,
        residual_scales={spec.states[k].name: eng.scales[k] for k in eng.contact},
        fixed_order=eng.fix_order,
        skipped_window_fits=getattr(eng, "skipped", []),
        passes_run=len(passes),
        converged=converged,
        block=poses.block,
        samples_used=used,
    )
    return Result(
        name=trial.name,
        states=(path[:N] + 1)[to_samples].astype(int),
        properties=props,
        uncertainties=unc,
        passes={k: np.asarray(v)[:N][to_samples] for k, v in passes.items()},
        diagnostics=diag,
        config={"task": spec.name, "task_file": spec.path, "engine": "generic", "states": list(names), **a.__dict__},
        timings={"total_s": time.perf_counter() - t0},
    )


def _is_per_window(spec: TaskSpec, name: str) -> bool:
    return any(name in s.per_window for s in spec.states)


def _joint_masks(eng, path, valid, erode):
    ks, masks = [], []
    for k in eng.contact:
        sel = _erode((path == k) & valid, erode)
        if sel.sum() >= MIN_POOL_EXTRA:
            ks.append(k)
            masks.append(sel)
    return ks, masks


def _joint_refine(eng, path, valid, erode):
    ks, masks = _joint_masks(eng, path, valid, erode)
    if not ks:
        return None
    free = tuple(dict.fromkeys(n for k in ks for n in eng.spec.states[k].common))
    vals, res, scales, inl, n_res, cond = eng.pooled(ks, masks, free)
    if res is None or not eng.plausible(vals):
        return None
    eng.values.update(vals)
    for j, k in enumerate(ks):
        eng.scales[k] = float(scales[j])
    return ks, free, res, inl, n_res


def _final(eng, path, valid, erode):
    """Properties and 1-sigma uncertainties from the joint pooled fit on the final segmentation."""
    spec = eng.spec
    out = _joint_refine(eng, path, valid, erode)
    props: dict = {}
    unc: dict = {}
    determined = set(eng.fixed)
    used = {}
    if out is not None:
        ks, free, res, inl, n_res = out
        J = np.asarray(res.jac)
        P = int(np.sum(np.linalg.norm(J, axis=0) > 0))
        s2 = 2.0 * float(res.cost) / max(n_res - P, 1)
        # residuals are scaled per state: the scales come back through s2 ~ 1
        cov = s2 * np.linalg.pinv(J.T @ J)
        std = np.sqrt(np.clip(np.diag(cov), 0.0, None))
        for n in free:
            unc[n] = float(std[eng.common.index(n)])
        determined |= set(free)
        used = {spec.states[k].name: int(m.sum()) for k, m in zip(ks, inl)}
    for n in spec.param_names:
        if _is_per_window(spec, n):
            continue
        props[n] = eng.values[n] if n in determined else None
        unc.setdefault(n, None)
    for k in eng.contact:
        s = spec.states[k]
        derive = getattr(s.model, "derived", None)
        if derive is None or not all(n in determined for n in s.common):
            continue
        d = derive({n: jnp.asarray(eng.values[n]) for n in s.params})
        for key, v in d.items():
            props.setdefault(key, np.asarray(v).tolist())
    return props, unc, used


def _all_free(trial, spec, poses, why, t0):
    T = trial.t.shape[0]
    props = {n: None for n in spec.param_names}
    return Result(
        name=trial.name,
        states=np.ones(T, int),
        properties=props,
        uncertainties={n: None for n in spec.param_names},
        passes={},
        diagnostics={"analysis_t": poses.t[: poses.n_valid], "warning": why},
        config={"task": spec.name, "task_file": spec.path, "engine": "generic", **spec.analysis.__dict__},
        timings={"total_s": time.perf_counter() - t0},
    )
