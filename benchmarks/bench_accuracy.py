"""Accuracy of the estimator against simulator ground truth (the issue's acceptance figures).

Simulates N trials (half most-likely, half unexpected sequences; fixed and moving
contact points; rates log-uniform in 25..1000 Hz), analyses each with the default
(flexible) HMM and prints per-trial frame accuracy (samples within 3 samples of a true
transition excluded), segment recall and property errors, then the medians. Also
exercises what the ``slow`` tests in tests/test_pipeline.py check across many seeds.

    python benchmarks/bench_accuracy.py --n 20 --noise medium --seed 1 --json acc.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import time

import jax

import contactjax  # noqa: F401
from contactjax import AnalysisConfig
from contactjax.evaluate import evaluate, format_table
from contactjax.simulate import simulate_many


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--noise", default="medium", choices=["low", "medium", "high"])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--stride", type=float, default=0.0,
                    help="time (s) between window centres (AnalysisConfig.stride_s; 0: every sample)")
    ap.add_argument("--json", default=None, help="write per-trial scores and the summary here")
    args = ap.parse_args()
    print(f"contactjax accuracy benchmark: {args.n} trials, {args.noise} noise, seed {args.seed}, "
          f"window stride {args.stride:g} s; "
          f"{platform.platform()}, jax {jax.__version__} {jax.devices()}")
    t0 = time.perf_counter()
    trials = simulate_many(args.n, args.seed, noise=args.noise)
    scores, results, summary = evaluate(trials, AnalysisConfig(stride_s=args.stride))
    summary["seconds"] = time.perf_counter() - t0
    print(format_table(scores, summary))
    print(f"total {summary['seconds']:.0f} s (includes JIT compilation for each new length bucket)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"summary": summary, "trials": [dataclasses.asdict(s) for s in scores]}, f, indent=1)


if __name__ == "__main__":
    main()
