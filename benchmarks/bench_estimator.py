#!/usr/bin/env python
"""Benchmark the batched window estimator against a per-window scipy loop.

What it measures, in one run and on the same windows:

1. ours: ``estimate.fit_face_windows(win)`` (model 2, one jit call: vmap over
   windows, per-lane Levenberg-Marquardt with the multi-start linear init) and
   ``estimate.fit_hole_windows(win, geom)`` (models 3 and 4). Windows come in
   chunks of one trial each, so every chunk has its own true ``PegPlane``; the
   hole call is ``jax.jit(jax.vmap(fit_hole_windows))`` over the chunks (one
   call, one compile). Compile time = wall time of the first call; steady
   time = median of ``--repeats`` further calls.
2. scipy: a Python loop of ``scipy.optimize.least_squares(method="lm")`` over a
   subset of the same windows and the three models, from the same x0 our solver
   starts from (computed beforehand by ``jax.vmap`` of the same init helpers;
   this init time is *not* charged to scipy), with residuals and hand-derived
   analytic Jacobians in numpy (checked against ``jax.jacfwd`` at start-up).
3. ratio of fits/s (ours / scipy), per model group and overall.
4. convergence quality: fraction of (window, model) fits whose final cost is
   within 1e-6 relative (or 1e-12 absolute) of a tight scipy reference
   (xtol = ftol = gtol = 1e-15, max_nfev = 5000) started from the same x0, over
   all checked windows and over those whose true contact state is the model's
   own (face model on face-contact windows, and so on: the other windows are
   fits of a wrong model, often flat valleys that no solver finishes).
5. context rows: ``fit_face_windows(win, max_iter=200)`` (the library default is
   30), scipy on the face model with ``max_nfev=30`` (our iteration budget), and
   ``optimistix.LevenbergMarquardt`` under ``jax.jit(jax.vmap(...))`` on the face
   windows with the same init inside the jitted call (same work as ours).

A (window, model) pair counts as one fit. Run from the repository root::

    python benchmarks/bench_estimator.py            # default, ~1-3 min on 2 cores
    python benchmarks/bench_estimator.py --windows 600 --scipy-windows 100 --repeats 3
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
import warnings

import numpy as np

import contactjax  # noqa: F401  (enables float64)
import jax
import jax.numpy as jnp
import scipy
from scipy.optimize import least_squares

from contactjax import estimate as E
from contactjax import facefit
from contactjax.simulate import simulate_many

RH_RATIO = 0.97  # fit_hole_windows default
FACE_ITERS = 30  # fit_face_windows default max_iter
HOLE_ITERS = 20  # fit_hole_windows default max_iter
REL_TOL, ABS_TOL = 1e-6, 1e-12
TIGHT = dict(xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=5000)
MODELS = ("face", "wall", "inserted")
MACHINE_LIMIT_FPS = 2.6e6  # the estimate: ~49 kflop per five-parameter fit at ~130 GF/s
N_PARAMS = {"face": 5, "wall": 3, "inserted": 2}


# --------------------------------------------------------------------------- data


def window_state(trial, poses, W, M):
    """True contact state (1..4) of each window when all its valid samples share it, else 0."""
    first = np.searchsorted(
        poses.sample_to_pose, np.arange(W)
    )  # first original sample of each pose
    st = np.asarray(trial.state)[np.minimum(first, len(trial.state) - 1)]
    idx, mask = E.window_indices(W, (M - 1) // 2)
    s = st[idx]
    pure = np.all((s == st[:, None]) | ~mask, axis=1)
    return np.where(pure, st, 0)


def build_windows(
    n_windows: int, chunk: int, seed: int, rate: float, max_rate: float, window_s: float
):
    """Chunks of ``chunk`` consecutive windows, each from one simulated trial.

    Trials whose window length M differs from the first trial's are skipped (the
    half width rounds with the measured rate). Returns stacked numpy arrays
    ``p (K, C, M, 3)``, ``rot (K, C, M, 3, 3)``, ``mask (K, C, M)``, the per-chunk
    geometry ``(n (K, 3), d, R, L (K,))`` and bookkeeping.
    """
    n_chunks = max(1, math.ceil(n_windows / chunk))
    P, ROT, MASK, GN, GD, GR, GL, TR, ST = [], [], [], [], [], [], [], [], []
    M = None
    skipped, used, k, batch = [], 0, 0, 8
    while len(P) < n_chunks:
        if k > 2000:
            raise RuntimeError("could not collect enough windows")
        trials = simulate_many(k + batch, seed, rate=rate)[k:]
        for i, tr in enumerate(trials, start=k):
            if len(P) >= n_chunks:
                break
            poses = E.prepare_poses(tr, max_rate)
            win = E.make_windows(poses, window_s)
            W, Mi = win.mask.shape
            lab = window_state(tr, poses, W, Mi)
            if M is None:
                M = Mi
            if Mi != M:
                skipped.append((tr.name, Mi))
                continue
            used += 1
            tru = tr.truth
            n = np.asarray(tru["hole_axis"], float)
            c = np.asarray(tru["hole_center"], float)
            p, rot, mask = np.asarray(win.p), np.asarray(win.rot), np.asarray(win.mask)
            for j in range(W // chunk):
                if len(P) >= n_chunks:
                    break
                s = slice(j * chunk, (j + 1) * chunk)
                P.append(p[s]), ROT.append(rot[s]), MASK.append(mask[s]), ST.append(lab[s])
                (
                    GN.append(n),
                    GD.append(n @ c),
                    GR.append(tru["peg_radius"]),
                    GL.append(tru["peg_length"]),
                )
                TR.append(i)
        k += batch
    info = dict(
        M=int(M), trials_used=used, trials_skipped_other_M=len(skipped), chunk=chunk, chunks=len(P)
    )
    geom = (np.array(GN), np.array(GD), np.array(GR), np.array(GL))
    return np.array(P), np.array(ROT), np.array(MASK), geom, np.array(ST), info


# --------------------------------------------------------------------------- init (same code as estimate.py)


def _face_init_one(p, rot, mask):
    """The first start of ``estimate.fit_face_window``: the best grid normal, (d, R, L) exact for it.

    (Ours also starts from the next ``E.FACE_STARTS - 1`` grid normals and keeps the best.)
    """
    n0 = E.face_initial_normal(p, rot, mask)
    _, lin = E.face_projection(jnp.zeros(2, p.dtype), n0, p, rot, mask)
    return n0, jnp.concatenate([jnp.zeros(2, p.dtype), lin])


def _hole_init_one(geom, p, rot, mask):
    """The init lines of ``estimate.fit_hole_windows``."""
    cu, cv = E._lateral_mean(geom, p, rot, mask)
    return jnp.stack([cu, cv, geom.R / RH_RATIO]), jnp.stack([cu, cv])


face_init = jax.jit(jax.vmap(_face_init_one))
hole_init = jax.jit(jax.vmap(_hole_init_one))


# --------------------------------------------------------------------------- numpy problems


def np_tangent_basis(n):
    """numpy copy of ``geometry.tangent_basis``."""
    n = n / np.linalg.norm(n)
    h = np.eye(3)[int(np.argmin(np.abs(n)))]
    e1 = h - (h @ n) * n
    e1 = e1 / np.linalg.norm(e1)
    return e1, np.cross(n, e1)


class FaceProblem:
    """Model 2: theta = [b1, b2, d, R, L]; r = n.(p + L a) - d - R sqrt(1 - (n.a)^2), n = unit(n0 + b1 e1 + b2 e2)."""

    def __init__(self, n0, p, rot, mask):
        self.n0 = n0
        self.e1, self.e2 = np_tangent_basis(n0)
        self.p, self.a, self.w = p, rot[:, :, 2], mask.astype(float)

    def _n(self, th):
        v = self.n0 + th[0] * self.e1 + th[1] * self.e2
        nv = math.sqrt(v @ v)
        return v / nv, nv

    def fun(self, th):
        n, _ = self._n(th)
        na = self.a @ n
        q = 1.0 - na * na
        s = np.sqrt(np.where(q > 1e-30, q, 0.0))
        return (self.p @ n + th[4] * na - th[2] - th[3] * s) * self.w

    def jac(self, th):
        n, nv = self._n(th)
        na = self.a @ n
        q = 1.0 - na * na
        pos = q > 1e-30
        s = np.sqrt(np.where(pos, q, 0.0))
        ratio = np.where(pos, na / np.where(pos, s, 1.0), 0.0)  # -d sqrt(1-na^2)/d na
        g = self.p + (th[4] + th[3] * ratio)[:, None] * self.a  # dr/dn
        t1 = (self.e1 - (n @ self.e1) * n) / nv  # dn/db1
        t2 = (self.e2 - (n @ self.e2) * n) / nv
        J = np.empty((na.shape[0], 5))
        J[:, 0], J[:, 1], J[:, 2], J[:, 3], J[:, 4] = g @ t1, g @ t2, -1.0, -s, na
        return J * self.w[:, None]


class WallProblem:
    """Model 3: theta = [cu, cv, Rh]; r = |lateral(A - c)| - Rh, A the highest rim point, c = d n + cu e1 + cv e2."""

    def __init__(self, n, d, R, L, p, rot, mask):
        self.n, self.d = n, d
        self.e1, self.e2 = np_tangent_basis(n)
        a = rot[:, :, 2]
        wv = n[None, :] - (a @ n)[:, None] * a
        s = np.sum(wv * wv, axis=1)
        ok = s > 1e-24
        wdir = np.where(ok[:, None], wv, rot[:, :, 0]) / np.sqrt(np.where(ok, s, 1.0))[:, None]
        self.A = p + L * a + R * wdir
        self.w = mask.astype(float)
        self.t1 = self.e1 - (self.e1 @ n) * n
        self.t2 = self.e2 - (self.e2 @ n) * n

    def _u(self, th):
        v = self.A - (self.d * self.n + th[0] * self.e1 + th[1] * self.e2)
        u = v - (v @ self.n)[:, None] * self.n
        q = np.sum(u * u, axis=1)
        pos = q > 1e-30
        return u, np.sqrt(np.where(pos, q, 0.0)), pos

    def fun(self, th):
        _, rho, _ = self._u(th)
        return (rho - th[2]) * self.w

    def jac(self, th):
        u, rho, pos = self._u(th)
        inv = np.where(pos, 1.0 / np.where(pos, rho, 1.0), 0.0)
        J = np.empty((rho.shape[0], 3))
        J[:, 0], J[:, 1], J[:, 2] = -(u @ self.t1) * inv, -(u @ self.t2) * inv, -1.0
        return J * self.w[:, None]


class InsertedProblem:
    """Model 4: theta = [cu, cv]; r = (lateral(b - c).e1, lateral(b - c).e2) per sample (linear in theta)."""

    def __init__(self, n, d, R, L, p, rot, mask):
        self.n, self.d = n, d
        self.e1, self.e2 = np_tangent_basis(n)
        self.b = p + L * rot[:, :, 2]
        self.w = mask.astype(float)
        t1 = self.e1 - (self.e1 @ n) * n
        t2 = self.e2 - (self.e2 @ n) * n
        blk = -np.array([[t1 @ self.e1, t2 @ self.e1], [t1 @ self.e2, t2 @ self.e2]])
        self.J = (blk[None, :, :] * self.w[:, None, None]).reshape(-1, 2)

    def fun(self, th):
        v = self.b - (self.d * self.n + th[0] * self.e1 + th[1] * self.e2)
        lat = v - (v @ self.n)[:, None] * self.n
        return (np.stack([lat @ self.e1, lat @ self.e2], axis=-1) * self.w[:, None]).reshape(-1)

    def jac(self, th):
        return self.J


def make_problem(model, i, D):
    if model == "face":
        return FaceProblem(D["n0"][i], D["p"][i], D["rot"][i], D["mask"][i])
    cls = WallProblem if model == "wall" else InsertedProblem
    return cls(D["gn"][i], D["gd"][i], D["gR"][i], D["gL"][i], D["p"][i], D["rot"][i], D["mask"][i])


def cost_np(model, i, D, theta):
    r = make_problem(model, i, D).fun(np.asarray(theta, float))
    return 0.5 * float(r @ r)


def scipy_fit(model, i, D, x0, **kw):
    pr = make_problem(model, i, D)
    return least_squares(pr.fun, x0, jac=pr.jac, method="lm", **kw)


# --------------------------------------------------------------------------- helpers


def timed(fn, repeats):
    """(first call s, best steady s, all steady s, output): best of k (the machine is shared)."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return first, float(np.min(ts)), ts, out


def face_cost_at_normal(i, D, normal, theta):
    """Face cost of window i with the fitted unit normal and theta[2:] = (d, R, L)."""
    pr = FaceProblem(np.asarray(normal, float), D["p"][i], D["rot"][i], D["mask"][i])
    r = pr.fun(np.r_[0.0, 0.0, np.asarray(theta, float)[2:]])
    return 0.5 * float(r @ r)


def polish(model, i, D, theta, normal=None):
    """Cost after a tight scipy run started from a solution (face: about its fitted normal)."""
    if model == "face":
        pr = FaceProblem(np.asarray(normal, float), D["p"][i], D["rot"][i], D["mask"][i])
        x = np.r_[0.0, 0.0, np.asarray(theta, float)[2:]]
    else:
        pr, x = make_problem(model, i, D), np.asarray(theta, float)
    return least_squares(pr.fun, x, jac=pr.jac, method="lm", **TIGHT).cost


def quality(c, ref):
    """Fractions: matched (c <= ref + max(rel |ref|, abs)), worse beyond that, better beyond that.

    ``ref`` is the best known minimum (the lowest of the tight scipy runs), so "better" can
    only be rounding; a fit "reaches the minimum" when it is no worse than that.
    """
    c, ref = np.asarray(c), np.asarray(ref)
    if c.size == 0:  # e.g. no window of the model's own state among the checked ones
        nan = float("nan")
        return dict(n=0, match=nan, worse=nan, better=nan, max_rel_excess=nan, median_rel_excess=nan)
    tol = np.maximum(REL_TOL * np.abs(ref), ABS_TOL)
    diff = c - ref
    ok = np.isfinite(c) & (diff <= tol)
    return dict(
        n=int(c.size),
        match=float(np.mean(ok)),
        worse=float(np.mean(~ok & ~(diff < 0))),
        better=float(np.mean(~ok & (diff < 0))),
        max_rel_excess=float(np.nanmax(diff / np.maximum(np.abs(ref), 1e-300))),
        median_rel_excess=float(np.nanmedian(diff / np.maximum(np.abs(ref), 1e-300))),
    )


def jac_check(D, x0s, idx):
    """Max relative error of the numpy residuals / Jacobians vs the JAX residuals and jax.jacfwd."""
    jfun = {"face": E.face_residuals, "wall": E.wall_residuals, "inserted": E.inserted_residuals}
    jj = {m: jax.jit(jax.jacfwd(f)) for m, f in jfun.items()}
    rng = np.random.default_rng(0)
    err_r, err_j = 0.0, 0.0
    for i in idx:
        for m in MODELS:
            if m == "face":
                args = (jnp.asarray(D["n0"][i]), D["p"][i], D["rot"][i], D["mask"][i])
            else:
                g = E.PegPlane(
                    n=jnp.asarray(D["gn"][i]),
                    d=jnp.asarray(D["gd"][i]),
                    R=jnp.asarray(D["gR"][i]),
                    L=jnp.asarray(D["gL"][i]),
                )
                args = (g, D["p"][i], D["rot"][i], D["mask"][i])
            x0 = x0s[m][i]
            for x in (
                x0,
                x0 * (1 + 1e-2 * rng.standard_normal(x0.shape))
                + 1e-3 * rng.standard_normal(x0.shape),
            ):
                pr = make_problem(m, i, D)
                r_j, J_j = (
                    np.asarray(jfun[m](jnp.asarray(x), args)),
                    np.asarray(jj[m](jnp.asarray(x), args)),
                )
                err_r = max(
                    err_r, np.max(np.abs(pr.fun(x) - r_j)) / max(np.max(np.abs(r_j)), 1e-300)
                )
                err_j = max(
                    err_j, np.max(np.abs(pr.jac(x) - J_j)) / max(np.max(np.abs(J_j)), 1e-300)
                )
    return float(err_r), float(err_j)


def machine_info():
    try:
        aff = len(os.sched_getaffinity(0))
    except AttributeError:
        aff = os.cpu_count()
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return dict(
        platform=platform.platform(),
        cpu=cpu,
        cpu_count=os.cpu_count(),
        cpus_usable=aff,
        python=platform.python_version(),
        jax=jax.__version__,
        devices=[str(d) for d in jax.devices()],
        x64=bool(jax.config.jax_enable_x64),
        numpy=np.__version__,
        scipy=scipy.__version__,
    )


# --------------------------------------------------------------------------- main

OWN_STATE = {"face": 2, "wall": 3, "inserted": 4}  # the true contact state each model describes


def qual_pair(c, ref, lab, model):
    """Quality on all given windows and on those whose true state is the model's own."""
    own = lab == OWN_STATE[model]
    return dict(all=quality(c, ref), own=quality(c[own], ref[own]))


def qstr(q):
    return f"{q['all']['match']:.3f}/{q['own']['match']:.3f}"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--windows",
        type=int,
        default=3000,
        help="windows fitted by the batched solvers (rounded up to whole chunks)",
    )
    ap.add_argument(
        "--scipy-windows",
        type=int,
        default=300,
        help="windows in the timed scipy loop (evenly spaced, inside the quality set)",
    )
    ap.add_argument(
        "--quality-windows",
        type=int,
        default=600,
        help="windows checked against the tight scipy reference (evenly spaced; 0 = all, slow: ~0.1 s per window)",
    )
    ap.add_argument(
        "--repeats",
        type=int,
        default=5,
        help="steady-state repeats for the batched solvers (median)",
    )
    ap.add_argument(
        "--scipy-repeats", type=int, default=3, help="repeats of the scipy loop (median)"
    )
    ap.add_argument(
        "--face-iters-extra",
        type=int,
        default=30,
        help="also run fit_face_windows(method='lm5') with this max_iter (0 = skip); the library default is lm5, 30",
    )
    ap.add_argument("--face-method", default="varpro", choices=list(E.FACE_METHODS), help="our face fit")
    ap.add_argument(
        "--chunk",
        type=int,
        default=250,
        help="windows per chunk (one trial, one PegPlane per chunk)",
    )
    ap.add_argument(
        "--rate",
        type=float,
        default=50.0,
        help="simulated sample rate (Hz), the same for every trial",
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-optimistix", action="store_true", help="skip the optimistix rows")
    ap.add_argument(
        "--optimistix",
        default="1e-10,1e-14,128;1e-8,1e-8,256;1e-13,1e-18,1024",
        help="optimistix LevenbergMarquardt settings 'rtol,atol,max_steps[,starts];...', one row each; the "
        "first is the reference of the 'vs optimistix' column. starts > 1: optimistix from that many of "
        "our own cap-scan start normals (facefit.start_normals), the lowest cost kept",
    )
    ap.add_argument("--out", "--json", dest="json", type=str, default=None, help="write all figures to this JSON file")
    ap.add_argument(
        "--scaling",
        default="1,10,100,1000,10000,150000",
        help="window counts for the scaling table of fit_face_windows + fit_hole_windows ('' = skip); "
        "counts above --scaling-chunk run as sequential chunks of that size (bounded memory)",
    )
    ap.add_argument("--scaling-chunk", type=int, default=10000)
    args = ap.parse_args(argv)
    assert args.repeats >= 1 and args.scipy_repeats >= 1
    t_start = time.perf_counter()

    mi = machine_info()
    print("contactjax estimator benchmark")
    print(
        f"  machine : {mi['platform']} | {mi['cpu']} | cpu_count={mi['cpu_count']} usable={mi['cpus_usable']}"
    )
    print(
        f"  software: python {mi['python']}, jax {mi['jax']} (x64={mi['x64']}), numpy {mi['numpy']}, scipy {mi['scipy']}"
    )
    print(f"  devices : {', '.join(mi['devices'])}")

    # ---- windows
    P, ROT, MASK, (GN, GD, GR, GL), ST, info = build_windows(
        args.windows, args.chunk, args.seed, args.rate, 50.0, 0.5
    )
    K, C, M = MASK.shape
    N = K * C
    LAB = ST.reshape(N)
    counts = {int(k): int(v) for k, v in zip(*np.unique(LAB, return_counts=True))}
    print(
        f"  windows : {N} ({K} chunks x {C} windows, one trial and its true PegPlane per chunk; M={M} samples; "
        f"{info['trials_used']} trials at {args.rate:g} Hz, {info['trials_skipped_other_M']} skipped for another M)"
    )
    print(f"            true state of the windows (0 = mixed): {counts}")
    win_k = E.Windows(p=jnp.asarray(P), rot=jnp.asarray(ROT), mask=jnp.asarray(MASK))
    geom_k = E.PegPlane(n=jnp.asarray(GN), d=jnp.asarray(GD), R=jnp.asarray(GR), L=jnp.asarray(GL))
    win = E.Windows(
        p=win_k.p.reshape(N, M, 3), rot=win_k.rot.reshape(N, M, 3, 3), mask=win_k.mask.reshape(N, M)
    )
    rep = lambda x: np.repeat(x, C, axis=0)  # noqa: E731
    D = dict(
        p=P.reshape(N, M, 3),
        rot=ROT.reshape(N, M, 3, 3),
        mask=MASK.reshape(N, M),
        gn=rep(GN),
        gd=rep(GD),
        gR=rep(GR),
        gL=rep(GL),
    )
    geom_w = E.PegPlane(
        n=jnp.asarray(D["gn"]),
        d=jnp.asarray(D["gd"]),
        R=jnp.asarray(D["gR"]),
        L=jnp.asarray(D["gL"]),
    )
    n_active = D["mask"].sum(axis=1)

    # ---- x0: the same init as our solver
    n0, th0 = face_init(win.p, win.rot, win.mask)
    x3, x4 = hole_init(geom_w, win.p, win.rot, win.mask)
    D["n0"] = np.asarray(n0)
    X0 = {"face": np.asarray(th0), "wall": np.asarray(x3), "inserted": np.asarray(x4)}

    qn = N if args.quality_windows <= 0 else min(args.quality_windows, N)
    qidx = np.unique(np.linspace(0, N - 1, qn).round().astype(int))
    ns = min(args.scipy_windows, len(qidx))
    sub_q = np.unique(
        np.linspace(0, len(qidx) - 1, ns).round().astype(int)
    )  # positions inside qidx
    sub = qidx[sub_q]
    ns = len(sub)
    err_r, err_j = jac_check(D, X0, sub[:: max(1, ns // 10)][:10])
    print(
        f"  scipy   : least_squares(method='lm', default tolerances and scaling) in a Python loop over {ns} windows "
        f"x {len(MODELS)} models; x0 precomputed (init time not charged to scipy)"
    )
    print(
        f"  jacobian: hand-derived analytic, in numpy; vs jax.jacfwd max rel err {err_j:.1e} (residuals {err_r:.1e})"
    )

    # ---- ours
    face_fn = lambda: E.fit_face_windows(win, method=args.face_method)  # noqa: E731
    hole_vm = jax.jit(jax.vmap(lambda w, g: E.fit_hole_windows(w, g), in_axes=(0, 0)))
    hole_fn = lambda: hole_vm(win_k, geom_k)  # noqa: E731
    f_first, f_med, f_ts, (fit2, normals) = timed(face_fn, args.repeats)
    h_first, h_med, h_ts, (fit3, fit4) = timed(hole_fn, args.repeats)
    theta = {
        "face": np.asarray(fit2.theta),
        "wall": np.asarray(fit3.theta).reshape(N, 3),
        "inserted": np.asarray(fit4.theta).reshape(N, 2),
    }
    rms = {
        "face": np.asarray(fit2.rms),
        "wall": np.asarray(fit3.rms).reshape(N),
        "inserted": np.asarray(fit4.rms).reshape(N),
    }
    iters = {
        "face": np.asarray(fit2.iterations),
        "wall": np.asarray(fit3.iterations).reshape(N),
        "inserted": np.asarray(fit4.iterations).reshape(N),
    }
    status = {
        "face": np.asarray(fit2.status),
        "wall": np.asarray(fit3.status).reshape(N),
        "inserted": np.asarray(fit4.status).reshape(N),
    }

    # our costs, recomputed in numpy at our theta; they must equal the cost implied by the
    # solver's own rms, which checks the x0 / n0 replication and the numpy residuals
    cost_ours, rms_consistency = {}, {}
    nrm = np.asarray(normals)
    for m in MODELS:
        if m == "face":
            c = np.array([face_cost_at_normal(i, D, nrm[i], theta[m][i]) for i in qidx])
        else:
            c = np.array([cost_np(m, i, D, theta[m][i]) for i in qidx])
        nres = n_active[qidx] * (2 if m == "inserted" else 1)
        c_rms = 0.5 * rms[m][qidx] ** 2 * np.maximum(nres - N_PARAMS[m], 1)
        cost_ours[m] = c
        ok = np.isfinite(c) & np.isfinite(c_rms)
        rms_consistency[m] = (
            float(np.max(np.abs(c[ok] - c_rms[ok]) / np.maximum(c_rms[ok], 1e-300)))
            if ok.any()
            else float("nan")
        )
    normal_err = float(np.max(np.abs(np.linalg.norm(np.asarray(normals), axis=1) - 1.0)))

    extra = None
    if args.face_iters_extra > 0:
        e_first, e_med, e_ts, (fit2e, nrm_e) = timed(
            lambda: E.fit_face_windows(win, max_iter=args.face_iters_extra, method="lm5"), args.repeats
        )
        the = np.asarray(fit2e.theta)
        extra = dict(
            max_iter=args.face_iters_extra,
            first_s=e_first,
            steady_s=e_med,
            steady_all_s=e_ts,
            fits=N,
            fits_per_s=N / e_med,
            cost=np.array([face_cost_at_normal(i, D, np.asarray(nrm_e)[i], the[i]) for i in qidx]),
            iterations=np.asarray(fit2e.iterations),
            status=np.asarray(fit2e.status),
        )

    # ---- scipy timed loop (default tolerances), plus face with our iteration budget
    sc_time, sc_nfev, sc_cost = {}, {}, {}
    runs = [(m, m, {}) for m in MODELS] + [("face_budget", "face", {"max_nfev": FACE_ITERS})]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for key, m, kw in runs:
            ts = []
            for _ in range(args.scipy_repeats):
                t0 = time.perf_counter()
                res = [scipy_fit(m, i, D, X0[m][i], **kw) for i in sub]
                ts.append(time.perf_counter() - t0)
            sc_time[key] = float(np.median(ts))
            sc_nfev[key] = np.array([r.nfev for r in res])
            sc_cost[key] = np.array([r.cost for r in res])

        # ---- tight references on the quality windows: scipy from the common x0, the same run
        # continued where it hit max_nfev, and scipy polishing our solution; the best known
        # minimum is the lowest of the three
        t0 = time.perf_counter()
        ref, ref_x0, ref_cont = {}, {}, {}
        for m in MODELS:
            r0 = [scipy_fit(m, i, D, X0[m][i], **TIGHT) for i in qidx]
            c0 = np.array([r.cost for r in r0])
            cc = np.array(
                [
                    scipy_fit(m, i, D, r.x, **TIGHT).cost if r.status == 0 else r.cost
                    for i, r in zip(qidx, r0)
                ]
            )
            cp = np.array(
                [polish(m, i, D, theta[m][i], nrm[i] if m == "face" else None) for i in qidx]
            )
            ref_x0[m], ref_cont[m] = c0, cc
            ref[m] = np.minimum(np.minimum(c0, cc), cp)
        t_ref = time.perf_counter() - t0
    lab_q, lab_s = LAB[qidx], LAB[sub]

    q_ours = {m: qual_pair(cost_ours[m], ref[m], lab_q, m) for m in MODELS}
    # scipy's own convergence: the tight run from x0 vs the best known minimum and vs its continuation
    q_scipy_tight = {m: qual_pair(ref_x0[m], ref[m], lab_q, m) for m in MODELS}
    q_scipy_cont = {m: qual_pair(ref_x0[m], ref_cont[m], lab_q, m) for m in MODELS}
    q_scipy = {key: qual_pair(sc_cost[key], ref[m][sub_q], lab_s, m) for key, m, _ in runs}
    if extra:
        extra["quality"] = qual_pair(extra["cost"], ref["face"], lab_q, "face")

    # ---- optimistix (optional)
    # one row per setting; the first is the reference of the "vs optimistix" column
    oxs = []
    if not args.no_optimistix:
        try:
            import optimistix as optx

            for spec in args.optimistix.split(";"):
                if not spec.strip():
                    continue
                fields = [float(v) for v in spec.split(",")]
                ox_rtol, ox_atol, ox_steps = fields[:3]
                ox_steps = int(ox_steps)
                ox_starts = int(fields[3]) if len(fields) > 3 else 1
                solver = optx.LevenbergMarquardt(rtol=ox_rtol, atol=ox_atol)

                def ox_solve(nn, x0, p, rot, mask, solver=solver, ox_steps=ox_steps):
                    sol = optx.least_squares(
                        E.face_residuals,
                        solver,
                        x0,
                        args=(nn, p, rot, mask),
                        max_steps=ox_steps,
                        throw=False,
                    )
                    return sol.value, sol.result == optx.RESULTS.successful, sol.stats["num_steps"]

                def ox_one(p, rot, mask):
                    nn, x0 = _face_init_one(p, rot, mask)
                    return (nn,) + ox_solve(nn, x0, p, rot, mask)

                def ox_multi(p, rot, mask, ox_starts=ox_starts):
                    # the same starts as ours (facefit's cap scan), each solved to optimistix's
                    # tolerance about its own normal, the lowest final cost kept
                    starts = facefit.start_normals(p, rot, mask, starts=ox_starts)  # (W, S, 3)

                    def per_window(ns, p, rot, mask):
                        def per_start(nn):
                            _, lin = E.face_projection(jnp.zeros(2, p.dtype), nn, p, rot, mask)
                            x0 = jnp.concatenate([jnp.zeros(2, p.dtype), lin])
                            x, ok, steps = ox_solve(nn, x0, p, rot, mask)
                            r = E.face_residuals(x, (nn, p, rot, mask))
                            return x, ok, steps, 0.5 * jnp.dot(r, r)

                        xs, oks, steps, costs = jax.vmap(per_start)(ns)
                        b = jnp.argmin(jnp.where(jnp.isfinite(costs), costs, jnp.inf))
                        return ns[b], xs[b], oks[b], jnp.sum(steps)

                    return jax.vmap(per_window)(starts, p, rot, mask)

                ox_vm = jax.jit(jax.vmap(ox_one)) if ox_starts == 1 else jax.jit(ox_multi)
                o_first, o_med, o_ts, (o_n, o_x, o_ok, o_steps) = timed(
                    lambda ox_vm=ox_vm: ox_vm(win.p, win.rot, win.mask), args.repeats
                )
                o_x, o_n = np.asarray(o_x), np.asarray(o_n)
                # optimistix's x0 normal is its own (the same grid code), cost evaluated about it
                o_cost = np.array(
                    [cost_np("face", i, dict(D, n0=o_n), o_x[i]) for i in qidx]
                )
                oxs.append(dict(
                    version=optx.__version__,
                    rtol=ox_rtol,
                    atol=ox_atol,
                    max_steps=ox_steps,
                    starts=ox_starts,
                    first_s=o_first,
                    steady_s=o_med,
                    steady_all_s=o_ts,
                    fits=N,
                    fits_per_s=N / o_med,
                    successful=float(np.mean(np.asarray(o_ok))),
                    steps_median=float(np.median(np.asarray(o_steps))),
                    steps_max=int(np.max(np.asarray(o_steps))),
                    quality=qual_pair(o_cost, ref["face"], lab_q, "face"),
                ))
        except ImportError as e:  # pragma: no cover
            print(f"  optimistix skipped: {e}")
    ox = oxs[0] if oxs else None

    # ---- figures
    sc_fps = {k: ns / t for k, t in sc_time.items()}
    sc_hole_fps = 2 * ns / (sc_time["wall"] + sc_time["inserted"])
    sc_all_fps = 3 * ns / sum(sc_time[m] for m in MODELS)
    ours_face_fps = N / f_med
    ours_hole_fps = 2 * N / h_med
    ours_all_fps = 3 * N / (f_med + h_med)

    def qmean(qs):  # pooled over models (each model has the same windows for "all")
        a = float(np.mean([q["all"]["match"] for q in qs]))
        n_own = sum(q["own"]["n"] for q in qs)
        o = sum(q["own"]["match"] * q["own"]["n"] for q in qs) / max(n_own, 1)
        return f"{a:.3f}/{o:.3f}"

    rows = [
        (
            f"ours fit_face_windows {args.face_method} (m2)",
            N,
            f_first,
            f_med,
            ours_face_fps,
            ours_face_fps / sc_fps["face"],
            qstr(q_ours["face"]),
        )
    ]
    if extra:
        rows.append(
            (
                f"ours fit_face_windows lm5, max_iter={extra['max_iter']}",
                N,
                extra["first_s"],
                extra["steady_s"],
                extra["fits_per_s"],
                extra["fits_per_s"] / sc_fps["face"],
                qstr(extra["quality"]),
            )
        )
    rows += [
        (
            "ours fit_hole_windows (m3+m4)",
            2 * N,
            h_first,
            h_med,
            ours_hole_fps,
            ours_hole_fps / sc_hole_fps,
            f"m3 {qstr(q_ours['wall'])}  m4 {qstr(q_ours['inserted'])}",
        ),
        (
            f"ours total ({args.face_method} + holes)",
            3 * N,
            f_first + h_first,
            f_med + h_med,
            ours_all_fps,
            ours_all_fps / sc_all_fps,
            qmean([q_ours[m] for m in MODELS]),
        ),
    ]
    for o in oxs:
        rows.append(
            (
                f"optimistix LM jit(vmap) (m2) rtol={o['rtol']:g} atol={o['atol']:g} max_steps={o['max_steps']}"
                + (f", our {o['starts']} scan starts" if o["starts"] > 1 else ""),
                N,
                o["first_s"],
                o["steady_s"],
                o["fits_per_s"],
                o["fits_per_s"] / sc_fps["face"],
                qstr(o["quality"]),
            )
        )
    rows += [
        (
            "scipy lm loop (m2)",
            ns,
            None,
            sc_time["face"],
            sc_fps["face"],
            1.0,
            qstr(q_scipy["face"]),
        ),
        (
            f"  same, max_nfev={FACE_ITERS}",
            ns,
            None,
            sc_time["face_budget"],
            sc_fps["face_budget"],
            sc_fps["face_budget"] / sc_fps["face"],
            qstr(q_scipy["face_budget"]),
        ),
        (
            "scipy lm loop (m3)",
            ns,
            None,
            sc_time["wall"],
            sc_fps["wall"],
            1.0,
            qstr(q_scipy["wall"]),
        ),
        (
            "scipy lm loop (m4)",
            ns,
            None,
            sc_time["inserted"],
            sc_fps["inserted"],
            1.0,
            qstr(q_scipy["inserted"]),
        ),
        (
            "scipy lm loop total",
            3 * ns,
            None,
            sum(sc_time[m] for m in MODELS),
            sc_all_fps,
            1.0,
            qmean([q_scipy[m] for m in MODELS]),
        ),
    ]

    rows += [
        ("scipy lm tight (m2) vs best known", len(qidx), None, None, None, None, qstr(q_scipy_tight["face"])),
        ("scipy lm tight (m3) vs best known", len(qidx), None, None, None, None, qstr(q_scipy_tight["wall"])),
        ("scipy lm tight (m4) vs best known", len(qidx), None, None, None, None, qstr(q_scipy_tight["inserted"])),
    ]
    print()
    print("| method | fits | compile s | steady s | fits/s | vs scipy | vs optimistix | of machine limit | quality all/own |")
    print("|---|---|---|---|---|---|---|---|---|")
    ox_fps = ox["fits_per_s"] if ox else None
    for name, fits, comp, st, fps, ratio, q in rows:
        cs = f"{comp:.2f}" if comp is not None else "-"
        sts = f"{st:.3f}" if st is not None else "-"
        fs = f"{fps:.0f}" if fps is not None else "-"
        rs = f"{ratio:.1f}x" if ratio is not None else "-"
        ro = f"{fps / ox_fps:.1f}x" if (ox_fps and fps is not None) else "-"
        lim = f"{fps / MACHINE_LIMIT_FPS:.2%}" if fps is not None else "-"
        print(f"| {name.strip()} | {fits} | {cs} | {sts} | {fs} | {rs} | {ro} | {lim} | {q} |")
    print()
    print(
        f"machine limit: {MACHINE_LIMIT_FPS:.2g} five-parameter window fits/s (~49 kflop per fit at ~130 GF/s, "
        f"the issue's figure); ours total is {ours_all_fps / MACHINE_LIMIT_FPS:.2%} of it on a machine with "
        f"1-min load {os.getloadavg()[0]:.1f} on {mi['cpus_usable']} cores."
    )
    for o in oxs:
        print(
            f"ours face vs optimistix rtol={o['rtol']:g} atol={o['atol']:g} max_steps={o['max_steps']} (same windows, "
            f"{'our ' + str(o['starts']) + ' scan starts' if o['starts'] > 1 else 'init'} and model; its quality own {o['quality']['own']['match']:.3f}): {ours_face_fps / o['fits_per_s']:.1f}x "
            f"(target >= 20x at the same accuracy)"
        )
    print(
        f"ours face vs scipy loop: {ours_face_fps / sc_fps['face']:.1f}x, ours total vs "
        f"scipy total: {ours_all_fps / sc_all_fps:.1f}x (target >= 100x)"
    )
    print(
        f"fits = (window, model) pairs. compile s = wall time of the first call (trace + compile + one run); "
        f"steady s = best of {args.repeats} calls; scipy: median of {args.scipy_repeats} loops over {ns} "
        f"windows, fits/s scales to any count. vs scipy = fits/s over scipy's default-tolerance fits/s for the "
        f"same model(s); ours/scipy at scipy max_nfev={FACE_ITERS} (face): "
        f"{ours_face_fps / sc_fps['face_budget']:.1f}x."
    )
    print(
        f"quality = fraction of fits whose final cost is at most {REL_TOL:g} relative (or {ABS_TOL:g} absolute) "
        f"above the best known minimum: the lowest of scipy lm tight (xtol=ftol=gtol=1e-15, max_nfev=5000) from "
        f"the common x0, that run continued where it hit max_nfev, and scipy lm tight started from our "
        f"solution (so a fit that scipy can still improve fails); 'all' over {len(qidx)} "
        f"evenly spaced windows (scipy rows: the {ns} timed ones), 'own' over those whose true state is the "
        f"model's own (m2: state 2, m3: 3, m4: 4). Reference took {t_ref:.1f} s."
    )
    for m in MODELS:
        qo = q_ours[m]["all"]
        print(
            f"  ours {m:<8}: all {qo['match']:.3f} (worse {qo['worse']:.3f}, better {qo['better']:.3f}), "
            f"own {q_ours[m]['own']['match']:.3f} of {q_ours[m]['own']['n']} (median cost excess "
            f"{q_ours[m]['own']['median_rel_excess']:.1e}); iterations median "
            f"{np.median(iters[m]):.0f} max {iters[m].max()}; status conv/maxit/nonfinite/stalled = "
            f"{np.bincount(status[m], minlength=4).tolist()}; scipy nfev median {np.median(sc_nfev[m]):.0f}"
        )
    if extra:
        qo = extra["quality"]["all"]
        print(
            f"  ours face, max_iter={extra['max_iter']}: all {qo['match']:.3f} (worse {qo['worse']:.3f}, better "
            f"{qo['better']:.3f}), own {extra['quality']['own']['match']:.3f} (median cost excess "
            f"{extra['quality']['own']['median_rel_excess']:.1e}); iterations median {np.median(extra['iterations']):.0f}; status "
            f"{np.bincount(extra['status'], minlength=4).tolist()}"
        )
    for ox in oxs:
        qo = ox["quality"]["all"]
        print(
            f"  optimistix {ox['version']}: rtol={ox['rtol']:g} atol={ox['atol']:g} max_steps={ox['max_steps']}, "
            f"{'the best of our ' + str(ox['starts']) + ' scan starts (steps summed over them)' if ox['starts'] > 1 else 'init'} inside the jitted call; all {qo['match']:.3f} (worse {qo['worse']:.3f}, better {qo['better']:.3f}), "
            f"own {ox['quality']['own']['match']:.3f} of {ox['quality']['own']['n']}; "
            f"RESULTS.successful {ox['successful']:.3f}; steps median {ox['steps_median']:.0f} max {ox['steps_max']}"
        )
    print(
        "checks: our cost (numpy at our theta) vs cost implied by our rms, max rel diff "
        + ", ".join(f"{m} {rms_consistency[m]:.1e}" for m in MODELS)
        + f"; returned normals: max | |n| - 1 | {normal_err:.1e}"
    )
    # ---- scaling: windows/s of fit_face_windows + fit_hole_windows (one PegPlane) vs window count
    scaling = []
    sizes = [int(x) for x in args.scaling.split(",") if x.strip()]
    if sizes:
        g0 = E.PegPlane(n=geom_k.n[0], d=geom_k.d[0], R=geom_k.R[0], L=geom_k.L[0])

        def windows_of(n):
            ix = jnp.asarray(np.arange(n) % N)
            return E.Windows(p=win.p[ix], rot=win.rot[ix], mask=win.mask[ix])

        print()
        print("| windows | calls x chunk | compile s | steady s | windows/s | fits/s (3 models) | of machine limit |")
        print("|---|---|---|---|---|---|---|")
        for n in sizes:
            ch = min(n, args.scaling_chunk)
            w = windows_of(ch)
            calls = -(-n // ch)
            reps = 1 if n >= 100000 else args.repeats

            def run_all(w=w, calls=calls):
                out = None
                for _ in range(calls):
                    out = (E.fit_face_windows(w, method=args.face_method), E.fit_hole_windows(w, g0))
                return out

            first, best, ts, _ = timed(run_all, reps)
            compile_s = max(first - best / calls, 0.0) if calls == 1 else max(first - best, 0.0)
            wps = n / best
            scaling.append(dict(windows=n, chunk=ch, calls=calls, first_s=first, compile_s=compile_s,
                                steady_s=best, steady_all_s=ts, windows_per_s=wps, fits_per_s=3 * wps))
            print(f"| {n} | {calls} x {ch} | {compile_s:.2f} | {best:.3f} | {wps:.0f} | {3 * wps:.0f} "
                  f"| {3 * wps / MACHINE_LIMIT_FPS:.2%} |", flush=True)
        print("compile s = first call minus one steady call (a new chunk shape compiles anew); windows beyond "
              "the chunk size run as sequential calls of the same compiled program.")

    total = time.perf_counter() - t_start
    print(f"total wall time {total:.1f} s")

    if args.json:

        def clean(d):
            return {k: v for k, v in d.items() if k not in ("cost", "iterations", "status")}

        out = dict(
            machine=mi,
            args=vars(args),
            windows=dict(N=N, state_counts=counts, **info),
            total_wall_s=total,
            jacobian=dict(
                kind="hand-derived analytic (numpy)",
                max_rel_err_vs_jacfwd=err_j,
                residual_rel_err=err_r,
            ),
            ours=dict(
                face=dict(
                    fits=N,
                    first_s=f_first,
                    steady_s=f_med,
                    steady_all_s=f_ts,
                    fits_per_s=ours_face_fps,
                    ratio_vs_scipy=ours_face_fps / sc_fps["face"],
                    ratio_vs_scipy_budget=ours_face_fps / sc_fps["face_budget"],
                    max_iter=FACE_ITERS,
                ),
                hole=dict(
                    fits=2 * N,
                    first_s=h_first,
                    steady_s=h_med,
                    steady_all_s=h_ts,
                    fits_per_s=ours_hole_fps,
                    ratio_vs_scipy=ours_hole_fps / sc_hole_fps,
                    max_iter=HOLE_ITERS,
                ),
                total=dict(
                    fits=3 * N,
                    first_s=f_first + h_first,
                    steady_s=f_med + h_med,
                    fits_per_s=ours_all_fps,
                    ratio_vs_scipy=ours_all_fps / sc_all_fps,
                ),
                face_extra=None
                if extra is None
                else dict(
                    clean(extra),
                    ratio_vs_scipy=extra["fits_per_s"] / sc_fps["face"],
                    iterations_median=float(np.median(extra["iterations"])),
                    status_counts=np.bincount(extra["status"], minlength=4).tolist(),
                ),
                quality=q_ours,
                iterations={
                    m: dict(median=float(np.median(iters[m])), max=int(iters[m].max()))
                    for m in MODELS
                },
                status_counts={m: np.bincount(status[m], minlength=4).tolist() for m in MODELS},
                cost_vs_rms_max_rel=rms_consistency,
                normal_check_max_abs=normal_err,
            ),
            scipy=dict(
                windows=ns,
                repeats=args.scipy_repeats,
                steady_s=sc_time,
                fits_per_s=sc_fps,
                hole_fits_per_s=sc_hole_fps,
                total_fits_per_s=sc_all_fps,
                face_budget_max_nfev=FACE_ITERS,
                nfev_median={k: float(np.median(v)) for k, v in sc_nfev.items()},
                quality=q_scipy,
                reference=dict(windows=int(len(qidx)), wall_s=t_ref, tol=1e-15, max_nfev=5000),
            ),
            optimistix=oxs,
            scipy_tight_vs_best=q_scipy_tight,
            scipy_tight_vs_continued=q_scipy_cont,
            machine_limit_fits_per_s=MACHINE_LIMIT_FPS,
            scaling=scaling,
        )
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2, default=float)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
