"""Time per epoch of HMM tuning: gradient objectives and Baum–Welch EM vs hmmlearn, in one run.

Data: ``--n-trials`` (default 1000) trials x ``--length`` (default 1500) analysis
samples at 50 Hz, drawn from the default final-pass HMM (``tune.sample_features``:
its min-duration chain and Gaussian emissions, turned back into raw gaps and
tilts). Synthetic features are used because the cost of an epoch depends only on
the array shapes (trials, samples, chain length), not on where the numbers came
from, and analysing 1,000 real trials first would take hours on a laptop CPU.

Measured, per epoch over all trials (a full pass; trials are processed in chunks
of ``--chunk`` to bound memory, gradients summed):

- ``marginal``: value and gradient of ``-log p(features)`` over the duration-expanded
  chain (m = 12 sub-states per state at 50 Hz, structured forward).
- ``conditional``: value and gradient of ``-log p(states | features)`` (two forward
  passes: free and clamped).
- ``em (jax)``: one Baum–Welch iteration of the plain 4-state HMM (E-step by the
  gradient of the forward algorithm, pooled statistics, M-step).
- ``hmmlearn fit``: ``GaussianHMM(4, "diag").fit`` with ``n_iter=1`` on the same
  observations (the plain HMM, C++ forward–backward), with ``lengths``.
- ``dense marginal`` (``--dense``): the marginal gradient with
  ``contactjax.hmm.log_likelihood`` on the dense 48-state expanded matrices, to
  show what the structured recursion saves.

Compile time (first call minus a steady call) is reported apart. Prints a table
and writes JSON (``--out``).

Usage: ``python benchmarks/bench_tuning.py [--n-trials 1000] [--length 1500]
[--chunk 250] [--repeats 3] [--dense] [--out bench_tuning.json]``
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from contactjax import hmm, hmm_model, tune
from contactjax.io import write_json_atomic


def chunks(data: tune.TuningSet, size: int) -> list[tune.TuningSet]:
    """Equal-size chunks of the trial axis (main makes ``size`` divide the trial count)."""
    B = data.n_trials
    out = []
    for a in range(0, B, size):
        sl = slice(a, a + size)
        out.append(jax.tree_util.tree_map(lambda x, sl=sl: x[sl], data))
    return out


def timed(fn, repeats: int):
    t0 = time.perf_counter()
    fn()
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    steady = float(np.median(times))
    return {"first_s": first, "epoch_s": steady, "compile_s": max(first - steady, 0.0), "runs": times}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-trials", type=int, default=1000)
    ap.add_argument("--length", type=int, default=1500)
    ap.add_argument("--chunk", type=int, default=250, help="trials per gradient call (memory bound)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--dense", action="store_true", help="also time the dense expanded-chain gradient")
    ap.add_argument("--no-hmmlearn", action="store_true")
    ap.add_argument("--out", default="bench_tuning.json")
    args = ap.parse_args(argv)
    if args.n_trials % args.chunk:
        args.chunk = int(np.gcd(args.n_trials, args.chunk)) or args.n_trials
    dt = 0.02
    model = hmm_model.default_hmm()
    t0 = time.perf_counter()
    data = tune.sample_features(model, args.n_trials, args.length, dt, seed=0)
    t_sim = time.perf_counter() - t0
    parts = chunks(data, args.chunk)
    entry, M = tune._chain_layout(model, parts[0])
    n_total = data.n_samples
    print(f"{args.n_trials} trials x {args.length} samples ({n_total} samples, chain {M} sub-states/state), "
          f"chunks of {args.chunk}; data drawn in {t_sim:.1f} s")
    params, static = eqx.partition(model, eqx.is_inexact_array)

    def grad_fn(objective):
        @eqx.filter_jit
        def g(p, d):
            def f(p):
                # per-chunk sum (the loss is a per-sample mean): weights add up to the epoch's loss
                return tune._loss(eqx.combine(p, static), d, entry, M, objective, 1.0) * jnp.sum(d.lengths)

            return jax.value_and_grad(f)(p)

        def epoch():
            tot = 0.0
            acc = None
            for d in parts:
                v, gr = g(params, d)
                tot += v
                acc = gr if acc is None else jax.tree_util.tree_map(jnp.add, acc, gr)
            jax.block_until_ready(acc)
            return float(tot) / n_total

        return epoch

    rows = {}
    for name in ("marginal", "conditional"):
        print(f"timing {name} ...", flush=True)
        rows[name] = timed(grad_fn(name), args.repeats)

    def em_epoch():
        stats = None
        for d in parts:
            s = [np.asarray(v) for v in tune._em_estep(model, d)]
            stats = s if stats is None else [a + b for a, b in zip(stats, s)]
        return tune._em_mstep(model, *stats[1:])

    print("timing em (jax) ...", flush=True)
    rows["em (jax)"] = timed(em_epoch, args.repeats)

    if args.dense:
        li, lt, so = model.log_matrices(dt)

        @jax.jit
        def dense_g(p, d):
            def f(p):
                m = eqx.combine(p, static)
                li, lt, _ = m.log_matrices(dt)
                obs = jax.vmap(m.observations)(d.features[..., 0], d.features[..., 1], d.features[..., 2], d.sigma)
                le = jax.vmap(m.log_emissions)(obs)[:, :, np.asarray(so)]
                return -jnp.sum(hmm.batched_log_likelihood(li, lt, le, None, d.lengths))

            return jax.value_and_grad(f)(p)

        def dense_epoch():
            acc = None
            for d in parts:
                _, gr = dense_g(params, d)
                acc = gr if acc is None else jax.tree_util.tree_map(jnp.add, acc, gr)
            jax.block_until_ready(acc)

        print("timing dense marginal ...", flush=True)
        rows["dense marginal"] = timed(dense_epoch, args.repeats)

    if not args.no_hmmlearn:
        from hmmlearn.hmm import GaussianHMM

        X = np.asarray(jax.vmap(model.observations)(data.features[..., 0], data.features[..., 1],
                                                   data.features[..., 2], data.sigma)).reshape(-1, 3)
        lengths = np.asarray(data.lengths)

        def hl_epoch():
            h = GaussianHMM(4, covariance_type="diag", init_params="", params="stmc", n_iter=1, tol=-np.inf,
                            min_covar=1e-12, covars_prior=0.0)
            h.startprob_ = model.init_probabilities()
            h.transmat_ = model.transition_matrix(dt)
            h.means_ = np.asarray(model.means)
            h.covars_ = np.exp(2 * np.asarray(model.log_scales))
            h.fit(X, lengths=lengths)

        print("timing hmmlearn fit (1 iteration) ...", flush=True)
        rows["hmmlearn fit"] = timed(hl_epoch, args.repeats)

    print(f"\n{'method':<16} {'epoch (s)':>10} {'samples/s':>12} {'compile (s)':>12}")
    for name, r in rows.items():
        print(f"{name:<16} {r['epoch_s']:>10.3f} {n_total / r['epoch_s']:>12.3g} {r['compile_s']:>12.2f}")
    report = {
        "n_trials": args.n_trials, "length": args.length, "chunk": args.chunk, "dt": dt, "chain_substates": M,
        "samples": n_total, "results": rows, "jax": jax.__version__, "backend": jax.default_backend(),
        "cpu": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
        "load_avg_1min": os.getloadavg()[0],
        "note": "synthetic features from the default HMM; marginal/conditional use the min-duration chain, "
                "EM and hmmlearn the plain 4-state HMM",
    }
    write_json_atomic(args.out, report)
    print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
