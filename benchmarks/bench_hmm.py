#!/usr/bin/env python
"""Benchmark HMM decoding: contactjax.hmm vs hmmlearn's C++ core vs dynamax.

What it measures, in one run and on the same log emissions:

- **Viterbi**: ours ``jax.jit(hmm.viterbi)`` (single sequence) and
  ``jax.jit(hmm.batched_viterbi)`` (batch), compiled with the pipeline's CPU options
  (``OURS_OPTIONS``); hmmlearn ``_hmmc.viterbi`` (the C++
  routine behind ``GaussianHMM.decode(algorithm="viterbi")``, fixed parameters, a
  Python loop over the batch); dynamax ``hmm_posterior_mode`` under
  ``jax.jit`` (single) and ``jax.jit(jax.vmap(...))`` (batch).
- **Forward-backward** (log-likelihood + posteriors): ours ``jax.jit(hmm.posteriors)``
  (vmapped for the batch); hmmlearn ``_hmmc.forward_log`` + ``_hmmc.backward_log``
  (what ``GaussianHMM.predict_proba`` / ``score_samples`` run); dynamax
  ``hmm_smoother`` (which also sums the two-slice marginals into a (K, K)
  matrix: its ``compute_trans_probs`` flag cannot be turned off under jit).

Models: the 4-state peg-in-hole chain (``task.transition_matrix("flexible")``,
structural zero 2 -> 4) and the pipeline's min-duration-expanded chain
(``task.expand_min_duration``, 4 x m sub-states, K = 48 for m = 12). Emissions:
a sequence sampled from the chain with unit-variance Gaussian observations
around state means, turned into log densities (every sub-state of a state shares
its state's emission). Paths are asserted identical across the three; log
likelihoods and posteriors within tolerance (printed).

With ``--devices N`` the K = 4 batch is also decoded by ``hmm.batched_viterbi`` with
its trials split over N devices by ``jax.shard_map`` (on the CPU: N host devices, set
before JAX starts), its paths checked against hmmlearn's.

For the K = 4 batch, a loop over time that only reads each step's emissions (no
decoding; `read_floor`) is timed too, on one device and on ``--devices``: the least a
decoder that steps through time spends on this input, beside the 10x target.

Timing: compile = first call minus the best steady call; steady = best of
``--repeats`` calls (the machine is shared; best-of-k is the least disturbed).
Ratios are from the same run. Run from the repository root::

    python benchmarks/bench_hmm.py                       # ~3-6 min on 2 cores
    python benchmarks/bench_hmm.py --quick --out hmm.json
    python benchmarks/bench_hmm.py --singles '' --singles-k48 '' --no-fb --devices 2
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import numpy as np


def _prelude_devices(argv):
    """``--devices N`` on the CPU needs N host devices before JAX starts."""
    try:
        n = int(argv[argv.index("--devices") + 1])
    except (ValueError, IndexError):  # absent or malformed: argparse says what is wrong
        return
    if n > 1:
        flags = os.environ.get("XLA_FLAGS", "")
        if "xla_force_host_platform_device_count" not in flags:
            os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()


_prelude_devices(sys.argv)

import contactjax  # noqa: E402, F401  (float64)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from jax.sharding import Mesh, NamedSharding, PartitionSpec  # noqa: E402

from contactjax import determinism, hmm, task  # noqa: E402

#: ours is compiled as the pipeline compiles its kernels, by contactjax.determinism.jit, whose
#: options these are (no YNNPACK fusions, 512-bit vectors where the CPU has them; 1.2x on the
#: K = 4 batch). dynamax runs under plain jax.jit: the same options made it ~10 % slower.
OURS_OPTIONS = determinism.compiler_options() or None


# --------------------------------------------------------------------------- models and data


def make_model(m: int, dt: float = 0.04):
    """(pi (K,), A (K, K), state_of (K,)) of the 4-state chain, min duration ``m`` steps (m=1: K=4)."""
    A = task.transition_matrix("flexible", dt)
    pi = task.initial_probabilities("flexible")
    if m <= 1:
        return pi, A, np.arange(4)
    pi_x, A_x, state_of = task.expand_min_duration(pi, A, m)
    return np.asarray(pi_x), np.asarray(A_x), np.asarray(state_of)


def sample_log_emissions(rng, pi, A, state_of, T: int, B: int | None = None, sep: float = 1.5):
    """Log emissions (T, K) (or (B, T, K)) of a chain sampled from (pi, A) with N(sep*state, 1) observations."""
    shape = (T,) if B is None else (B, T)
    n = int(np.prod(shape))
    K = pi.shape[0]
    cum = np.cumsum(A, axis=1)
    z = np.empty(shape, np.int64).reshape(-1, T)
    u = rng.random(z.shape)
    z[:, 0] = np.searchsorted(np.cumsum(pi), rng.random(z.shape[0]))
    for t in range(1, T):  # vectorised over the batch
        z[:, t] = np.minimum((u[:, t, None] > cum[z[:, t - 1]]).sum(axis=1), K - 1)
    s = state_of[z]
    y = sep * s + rng.standard_normal(s.shape)
    means = sep * state_of.astype(float)
    le = -0.5 * (y[..., None] - means) ** 2 - 0.5 * np.log(2 * np.pi)
    return le.reshape(*shape, K), n


# --------------------------------------------------------------------------- timing


def best_of(fn, repeats: int):
    """(first call s, best steady s, all steady s, output) with jax outputs blocked on."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return first, min(ts), ts, out


def machine_info():
    try:
        aff = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover
        aff = os.cpu_count()
    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:  # pragma: no cover
        pass
    try:
        load = os.getloadavg()[0]
    except OSError:  # pragma: no cover
        load = float("nan")
    vers = {"jax": jax.__version__, "numpy": np.__version__}
    for mod in ("hmmlearn", "dynamax"):
        try:
            vers[mod] = __import__(mod).__version__
        except Exception:  # pragma: no cover
            vers[mod] = None
    return dict(
        platform=platform.platform(), cpu=cpu, cpu_count=os.cpu_count(), cpus_usable=aff,
        load_avg_1min=load, python=platform.python_version(), devices=[str(d) for d in jax.devices()],
        ours_compiler_options=OURS_OPTIONS,
        **vers,
    )


# --------------------------------------------------------------------------- the three implementations


def ours_structured_fns(m: int):
    """Ours for the duration-expanded chain: the structured decoder on the 4-state model."""
    vit = determinism.jit(lambda li, lt, le: hmm.viterbi_min_duration(li, lt, le, m, substates=True))
    bvit = determinism.jit(lambda li, lt, le: hmm.batched_viterbi_min_duration(li, lt, le, m, substates=True))
    return vit, bvit


def ours_fns():
    vit = determinism.jit(hmm.viterbi)
    bvit = determinism.jit(hmm.batched_viterbi)
    post = determinism.jit(hmm.posteriors)
    bpost = determinism.jit(jax.vmap(hmm.posteriors, in_axes=(None, None, 0)))
    return vit, bvit, post, bpost


def split_trials(fn, n_devices: int, n_shared: int = 0):
    """``(jit(shard_map(fn)), put)`` over the first ``n_devices`` devices: ``fn``'s first
    ``n_shared`` arguments are replicated, the rest and every output are split along the trial
    axis (each device runs ``fn`` on its share); ``put`` shards a (B, ...) array that way."""
    devs = jax.devices()[:n_devices]
    if len(devs) < n_devices:
        raise SystemExit(f"--devices {n_devices}: JAX sees {len(jax.devices())} device(s)")
    mesh = Mesh(np.array(devs), ("trials",))
    spec = PartitionSpec("trials")
    fn = determinism.jit(jax.shard_map(fn, mesh=mesh, in_specs=(PartitionSpec(),) * n_shared + (spec,),
                                       out_specs=spec, check_vma=False))
    return fn, lambda x: jax.device_put(x, NamedSharding(mesh, spec))


def ours_sharded(n_devices: int):
    """``(jit(shard_map(hmm.batched_viterbi)), put)`` over the first ``n_devices`` devices:
    each device decodes its share of the trials; ``put`` shards a (B, T, K) array."""
    return split_trials(hmm.batched_viterbi, n_devices, n_shared=2)


def read_floor(devices: int = 1):
    """``(jit(f), put)``: ``f(le)`` runs a loop over time that only reads each step's (B, K)
    emissions from the (B, T, K) input, in time order as a decoder must, and keeps their
    running maximum (so nothing is optimised away; it returns ``le.max(axis=1)``). Its time
    bounds any decoder that steps through time on this input; ``devices > 1`` splits the
    trials over that many devices as ``ours_sharded`` does."""

    def f(le):
        def body(t, acc):
            return jnp.maximum(acc, jax.lax.dynamic_index_in_dim(le, t, 1, keepdims=False))

        return jax.lax.fori_loop(1, le.shape[1], body, le[:, 0])

    if devices <= 1:
        return determinism.jit(f), jnp.asarray
    return split_trials(f, devices)


def dynamax_fns():
    from dynamax.hidden_markov_model import hmm_posterior_mode, hmm_smoother

    def sm(pi, A, le):
        p = hmm_smoother(pi, A, le)  # (its compute_trans_probs flag is traced under jit: default)
        return p.smoothed_probs, p.marginal_loglik

    vit = jax.jit(hmm_posterior_mode)
    bvit = jax.jit(jax.vmap(hmm_posterior_mode, in_axes=(None, None, 0)))
    post = jax.jit(sm)
    bpost = jax.jit(jax.vmap(sm, in_axes=(None, None, 0)))
    return vit, bvit, post, bpost


def hmmlearn_viterbi(pi, A, le):
    from hmmlearn import _hmmc

    if le.ndim == 2:
        lp, path = _hmmc.viterbi(pi, A, le)
        return path, lp
    out = [_hmmc.viterbi(pi, A, x) for x in le]
    return np.stack([o[1] for o in out]), np.array([o[0] for o in out])


def hmmlearn_posteriors(pi, A, le):
    from hmmlearn import _hmmc

    def one(x):
        lp, fwd = _hmmc.forward_log(pi, A, x)
        bwd = _hmmc.backward_log(pi, A, x)
        g = fwd + bwd - lp
        return np.exp(g), lp

    if le.ndim == 2:
        return one(le)
    out = [one(x) for x in le]
    return np.stack([o[0] for o in out]), np.array([o[1] for o in out])


# --------------------------------------------------------------------------- one case


def run_case(name, pi, A, le, repeats, do_dynamax=True, do_fb=True, skip_slow_s=None, base=None, devices=1):
    """Time Viterbi (and forward-backward) for one (T, K) or (B, T, K) emission array.

    ``base = (pi4, A4, m)``: the chain is ``task.expand_min_duration(pi4, A4, m)``;
    then ours is also timed with the structured decoder
    (``hmm.viterbi_min_duration`` on the 4-state model and per-state emissions),
    its sub-state paths compared with hmmlearn's.
    """
    batch = le.ndim == 3
    lpi = np.where(pi > 0, np.log(np.where(pi > 0, pi, 1.0)), -np.inf)
    lA = np.where(A > 0, np.log(np.where(A > 0, A, 1.0)), -np.inf)
    jle, jlpi, jlA, jpi, jA = (jnp.asarray(x) for x in (le, lpi, lA, pi, A))
    o_vit, o_bvit, o_post, o_bpost = ours_fns()
    row = dict(case=name, shape=list(le.shape))

    # ---- Viterbi
    f_ours = (lambda: o_bvit(jlpi, jlA, jle)) if batch else (lambda: o_vit(jlpi, jlA, jle))
    c, t, ts, (p_ours, lp_ours) = best_of(f_ours, repeats)
    row["viterbi_ours"] = dict(compile_s=c - t, steady_s=t, all_s=ts)
    c, t, ts, (p_hl, lp_hl) = best_of(lambda: hmmlearn_viterbi(pi, A, le), repeats)
    row["viterbi_hmmlearn"] = dict(compile_s=None, steady_s=t, all_s=ts)
    p_ours, p_hl = np.asarray(p_ours), np.asarray(p_hl)
    same_hl = bool(np.array_equal(p_ours, p_hl))
    row["viterbi_paths_equal_hmmlearn"] = same_hl
    row["viterbi_logp_maxdiff_hmmlearn"] = float(np.max(np.abs(np.asarray(lp_ours) - lp_hl)))
    if batch and devices > 1 and base is None:
        # the same batched_viterbi, the trials split over `devices` devices by shard_map;
        # the emissions are put sharded beforehand, as the one-device input is put on its device
        if le.shape[0] % devices:
            raise SystemExit(f"--devices {devices}: the batch of {le.shape[0]} trials does not split evenly")
        f_sh, put = ours_sharded(devices)
        sle = put(le)
        c, t, ts, (p_sh, _) = best_of(lambda: f_sh(jlpi, jlA, sle), repeats)
        row["viterbi_sharded"] = dict(compile_s=c - t, steady_s=t, all_s=ts, devices=devices)
        row["viterbi_sharded_paths_equal_hmmlearn"] = bool(np.array_equal(np.asarray(p_sh), p_hl))
    if batch and base is None:
        # the least any time-stepped decoder spends on this input: reading it, step by step
        for n_dev in sorted({1, devices}):
            f_fl, put = read_floor(n_dev)
            x = put(le)
            c, t, ts, mx = best_of(lambda f_fl=f_fl, x=x: f_fl(x), repeats)
            row[f"read_floor_{n_dev}"] = dict(steady_s=t, all_s=ts, devices=n_dev,
                                              value_ok=bool(np.array_equal(np.asarray(mx), le.max(axis=1))))
    if base is not None:
        pi4, A4, m = base
        s_vit, s_bvit = ours_structured_fns(m)
        jle4 = jnp.asarray(le[..., ::m])  # every sub-state carries its state's emission
        jlpi4, jlA4 = jnp.asarray(task.safe_log(pi4)), jnp.asarray(task.safe_log(A4))
        f_s = (lambda: s_bvit(jlpi4, jlA4, jle4)) if batch else (lambda: s_vit(jlpi4, jlA4, jle4))
        c, t, ts, (p_s, lp_s) = best_of(f_s, repeats)
        row["viterbi_structured"] = dict(compile_s=c - t, steady_s=t, all_s=ts)
        row["viterbi_structured_paths_equal_hmmlearn"] = bool(np.array_equal(np.asarray(p_s), p_hl))
        row["viterbi_structured_logp_maxdiff_hmmlearn"] = float(np.max(np.abs(np.asarray(lp_s) - lp_hl)))
    if do_dynamax:
        d_vit, d_bvit, d_post, d_bpost = dynamax_fns()
        f_d = (lambda: d_bvit(jpi, jA, jle)) if batch else (lambda: d_vit(jpi, jA, jle))
        c, t, ts, p_dx = best_of(f_d, repeats)
        row["viterbi_dynamax"] = dict(compile_s=c - t, steady_s=t, all_s=ts)
        row["viterbi_paths_equal_dynamax"] = bool(np.array_equal(p_ours, np.asarray(p_dx)))

    # ---- forward-backward
    if do_fb:
        f_ours = (lambda: o_bpost(jlpi, jlA, jle)) if batch else (lambda: o_post(jlpi, jlA, jle))
        c, t, ts, (g_ours, ll_ours) = best_of(f_ours, repeats)
        row["fb_ours"] = dict(compile_s=c - t, steady_s=t, all_s=ts)
        c, t, ts, (g_hl, ll_hl) = best_of(lambda: hmmlearn_posteriors(pi, A, le), repeats)
        row["fb_hmmlearn"] = dict(compile_s=None, steady_s=t, all_s=ts)
        g_ours, ll_ours = np.asarray(g_ours), np.asarray(ll_ours)
        row["fb_loglik_maxreldiff_hmmlearn"] = float(
            np.max(np.abs(ll_ours - ll_hl) / np.maximum(np.abs(ll_hl), 1.0))
        )
        row["fb_post_maxabsdiff_hmmlearn"] = float(np.max(np.abs(g_ours - g_hl)))
        if do_dynamax:
            f_d = (lambda: d_bpost(jpi, jA, jle)) if batch else (lambda: d_post(jpi, jA, jle))
            c, t, ts, (g_dx, ll_dx) = best_of(f_d, repeats)
            row["fb_dynamax"] = dict(compile_s=c - t, steady_s=t, all_s=ts)
            row["fb_loglik_maxreldiff_dynamax"] = float(
                np.max(np.abs(ll_ours - np.asarray(ll_dx)) / np.maximum(np.abs(np.asarray(ll_dx)), 1.0))
            )
            row["fb_post_maxabsdiff_dynamax"] = float(np.max(np.abs(g_ours - np.asarray(g_dx))))
    return row


def check_row(row, ll_rtol=1e-9, post_atol=1e-6, post_atol_dynamax=1e-5):
    """Problems (empty list = pass): paths identical, likelihoods/posteriors within tolerance.

    dynamax filters in probability space with per-step normalisation, so its
    posteriors carry ~1e-6 rounding for the 48-state chain; ours and hmmlearn's are
    both log-space and agree to ~1e-12 for short sequences. Posterior tolerances
    grow with T beyond 10^4 (x T / 10^4): the forward/backward log messages reach
    |log p(y)| ~ T, and their rounding (ulp ~ eps T) accumulates over T steps.
    """
    T = row["shape"][-2]
    grow = max(1.0, T / 1e4)
    post_atol, post_atol_dynamax = post_atol * grow, post_atol_dynamax * grow
    bad = []
    for k in [k for k in row if k.startswith("read_floor_") and not row[k]["value_ok"]]:
        bad.append(f"{k}: wrong maximum")
    for k in ("viterbi_paths_equal_hmmlearn", "viterbi_paths_equal_dynamax",
              "viterbi_structured_paths_equal_hmmlearn", "viterbi_sharded_paths_equal_hmmlearn"):
        if k in row and not row[k]:
            bad.append(k)
    for k, tol in (
        ("fb_loglik_maxreldiff_hmmlearn", ll_rtol), ("fb_loglik_maxreldiff_dynamax", ll_rtol),
        ("fb_post_maxabsdiff_hmmlearn", post_atol), ("fb_post_maxabsdiff_dynamax", post_atol_dynamax),
    ):
        if k in row and not row[k] <= tol:
            bad.append(f"{k}={row[k]:.2e}")
    return [f"{row['case']} K={row['shape'][-1]}: {b}" for b in bad]


# --------------------------------------------------------------------------- table


def fmt_s(x):
    if x is None:
        return "-"
    if x < 0:  # compile = first - best call came out negative: timing noise on a shared machine
        return "noise"
    return f"{x * 1e3:.2f} ms" if x < 1 else f"{x:.2f} s"


ALG_NAMES = {"viterbi": "Viterbi", "structured": "Viterbi, structured chain", "sharded": "Viterbi, sharded",
             "fb": "fwd-bwd"}


def table(rows):
    hdr = (
        "| case | K | algorithm | ours | hmmlearn | dynamax | ours vs hmmlearn | ours vs dynamax "
        "| ours compile | dynamax compile | paths equal / max diff |"
    )
    lines = [hdr, "|" + "---|" * (hdr.count("|") - 1)]
    for r in rows:
        K = r["shape"][-1]
        for alg in ("viterbi", "structured", "sharded", "fb"):
            if alg in ("structured", "sharded"):
                o, h, d = r.get(f"viterbi_{alg}"), r.get("viterbi_hmmlearn"), r.get("viterbi_dynamax")
            else:
                o, h, d = r.get(f"{alg}_ours"), r.get(f"{alg}_hmmlearn"), r.get(f"{alg}_dynamax")
            if o is None:
                continue
            rh = h["steady_s"] / o["steady_s"]
            rd = d["steady_s"] / o["steady_s"] if d else None
            if alg == "viterbi":
                eq = "yes" if r["viterbi_paths_equal_hmmlearn"] else "NO"
                if "viterbi_paths_equal_dynamax" in r:
                    eq += "/" + ("yes" if r["viterbi_paths_equal_dynamax"] else "NO")
            elif alg == "structured":
                eq = ("yes" if r["viterbi_structured_paths_equal_hmmlearn"] else "NO") + " (sub-states, vs hmmlearn)"
            elif alg == "sharded":
                eq = ("yes" if r["viterbi_sharded_paths_equal_hmmlearn"] else "NO") + f" (on {o['devices']} devices, vs hmmlearn)"
            else:
                eq = f"loglik {r['fb_loglik_maxreldiff_hmmlearn']:.0e}, post {r['fb_post_maxabsdiff_hmmlearn']:.0e}"
            lines.append(
                f"| {r['case']} | {K} | {ALG_NAMES[alg]} | {fmt_s(o['steady_s'])} "
                f"| {fmt_s(h['steady_s'])} | {fmt_s(d['steady_s'] if d else None)} | {rh:.1f}x "
                f"| {'-' if rd is None else f'{rd:.1f}x'} | {fmt_s(o['compile_s'])} "
                f"| {fmt_s(d['compile_s'] if d else None)} | {eq} |"
            )
    return "\n".join(lines)


# --------------------------------------------------------------------------- main


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--singles", default="1000,10000,100000,1000000", help="single-sequence lengths T (K=4)")
    ap.add_argument("--singles-k48", default="1000,10000,100000", help="single-sequence lengths T for the K=48 chain")
    ap.add_argument("--batch", default="1000x1500", help="batch BxT (both chains)")
    ap.add_argument("--min-duration", type=int, default=12, help="sub-states per state of the expanded chain (K = 4 m)")
    ap.add_argument("--repeats", type=int, default=3, help="steady calls per measurement (best of)")
    ap.add_argument("--large", type=float, default=2e7, help="cases with at least this many emission entries run once")
    ap.add_argument("--no-dynamax", action="store_true")
    ap.add_argument("--no-fb", action="store_true", help="Viterbi only")
    ap.add_argument("--quick", action="store_true", help="tiny sizes (smoke run)")
    ap.add_argument("--devices", type=int, default=1,
                    help="also time the K=4 batch Viterbi with its trials sharded over N devices "
                         "(on the CPU: N host devices, one per core)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", "--json", dest="out", default=None, help="write all figures to this JSON file")
    args = ap.parse_args(argv)
    if args.quick:
        args.singles, args.singles_k48, args.batch, args.repeats = "200", "200", "8x100", 1
    t_start = time.perf_counter()
    mi = machine_info()
    print("contactjax HMM benchmark")
    print(f"- machine: {mi['platform']} | {mi['cpu']} | cpu_count={mi['cpu_count']} usable={mi['cpus_usable']} "
          f"| 1-min load {mi['load_avg_1min']:.1f}")
    print(f"- software: python {mi['python']}, jax {mi['jax']} ({', '.join(mi['devices'])}), "
          f"hmmlearn {mi['hmmlearn']}, dynamax {mi['dynamax']}, numpy {mi['numpy']}")
    print(f"- ours compiled with {OURS_OPTIONS} (contactjax.determinism.compiler_options, as the pipeline); "
          "dynamax under plain jax.jit")
    rng = np.random.default_rng(args.seed)
    rows = []
    cases = []
    for mdur, spec in ((1, args.singles), (args.min_duration, args.singles_k48)):
        for T in [int(x) for x in spec.split(",") if x]:
            cases.append((mdur, None, T))
    Bb, Tb = (int(x) for x in args.batch.lower().split("x"))
    for mdur in (1, args.min_duration):
        cases.append((mdur, Bb, Tb))
    for mdur, B, T in cases:
        pi, A, state_of = make_model(mdur)
        le, _ = sample_log_emissions(rng, pi, A, state_of, T, B)
        name = f"single T={T:g}" if B is None else f"batch {B}x{T}"
        t0 = time.perf_counter()
        # large cases (hmmlearn's K=48 batch takes minutes per call): best of 1
        reps = args.repeats if le.size < args.large else 1
        base = None
        if mdur > 1:
            base = (task.initial_probabilities("flexible"), task.transition_matrix("flexible", 0.04), mdur)
        row = run_case(name, pi, A, le, reps, do_dynamax=not args.no_dynamax, do_fb=not args.no_fb, base=base,
                       devices=args.devices)
        row["repeats"] = reps
        row["min_duration"] = mdur
        rows.append(row)
        problems = check_row(row)
        row["problems"] = problems
        print(f"  {name} K={pi.shape[0]}: done in {time.perf_counter() - t0:.1f} s"
              + (f"; FAILED: {problems}" if problems else ""), flush=True)
        if args.out:  # after every case, so a long run that is stopped keeps what it measured
            with open(args.out, "w") as f:
                json.dump(dict(machine=mi, args=vars(args), rows=rows, partial=True), f, indent=1)
    print()
    print(table(rows))
    print()
    print("steady = best of", args.repeats, f"calls (1 for cases with >= {args.large:g} emission entries); compile = first call - best steady call. Paths: ours vs "
          "hmmlearn / vs dynamax, asserted identical; fwd-bwd: max relative log-likelihood difference and max "
          "absolute posterior difference vs hmmlearn (asserted <= 1e-9 / 1e-6; vs dynamax 1e-9 / 1e-5).")
    bat = [r for r in rows if r["case"].startswith("batch")]
    for r in bat:
        o, h = r["viterbi_ours"]["steady_s"], r["viterbi_hmmlearn"]["steady_s"]
        msg = f"- {r['case']} K={r['shape'][-1]} Viterbi: {h / o:.1f}x hmmlearn (target >= 10x)"
        if "viterbi_dynamax" in r:
            msg += f", {r['viterbi_dynamax']['steady_s'] / o:.1f}x dynamax (target >= 5x)"
        B, T = r["shape"][0], r["shape"][1]
        msg += f"; {B * T / o / 1e6:.1f} M samples/s"
        print(msg)
        if "viterbi_sharded" in r:
            o = r["viterbi_sharded"]["steady_s"]
            msg = (f"- {r['case']} K={r['shape'][-1]} Viterbi on {r['viterbi_sharded']['devices']} devices: "
                   f"{h / o:.1f}x hmmlearn (target >= 10x)")
            if "viterbi_dynamax" in r:
                msg += f", {r['viterbi_dynamax']['steady_s'] / o:.1f}x dynamax (target >= 5x)"
            print(msg + f"; {B * T / o / 1e6:.1f} M samples/s")
        for k in [k for k in r if k.startswith("read_floor_")]:
            fl = r[k]["steady_s"]
            print(f"- {r['case']} K={r['shape'][-1]}: a loop that only reads each step's emissions takes "
                  f"{fl * 1e3:.2f} ms on {r[k]['devices']} device(s); 10x hmmlearn would be "
                  f"{h / 10 * 1e3:.2f} ms, i.e. {h / 10 / fl:.1f}x that reading time")
        if "viterbi_structured" in r:
            o = r["viterbi_structured"]["steady_s"]
            msg = f"- {r['case']} K={r['shape'][-1]} Viterbi, structured min-duration decoder: {h / o:.1f}x hmmlearn"
            if "viterbi_dynamax" in r:
                msg += f", {r['viterbi_dynamax']['steady_s'] / o:.1f}x dynamax"
            print(msg + f"; {B * T / o / 1e6:.1f} M samples/s")
    total = time.perf_counter() - t_start
    print(f"total wall time {total:.1f} s")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(dict(machine=mi, args=vars(args), rows=rows, total_wall_s=total), f, indent=1)
        print(f"wrote {args.out}")
    problems = [p for r in rows for p in r["problems"]]
    if problems:
        print("FAILED checks:\n  " + "\n  ".join(problems))
        return 1
    print("all checks passed (paths identical, likelihoods and posteriors within tolerance)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
