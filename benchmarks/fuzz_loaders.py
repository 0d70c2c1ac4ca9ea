"""Longer fuzz run over the trial loaders (hypothesis): many random examples, a summary.

Runs the hypothesis tests of ``tests/test_fuzz_loaders.py`` (random bytes, zip
signatures, truncated and overwritten real files, random ``.npz`` contents,
``make_trial`` on random arrays, and the CSV reader) with ``N`` random examples
each instead of the fixed 60 of the CI run, and prints per test the examples
run, the time, and whether anything other than a documented ``TrialError`` (or
a trial that breaks the contract) came out. atheris is not used: hypothesis is
installed and drives the same generators.

    python benchmarks/fuzz_loaders.py            # 2000 examples per test
    python benchmarks/fuzz_loaders.py --n 20000

Exits 1 if any test found a failure (hypothesis prints the shrunk example).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import time
import traceback
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2000, help="random examples per test")
    ap.add_argument("-k", default="", help="only tests whose name contains this")
    args = ap.parse_args()
    os.environ["CONTACTJAX_FUZZ_EXAMPLES"] = str(args.n)
    path = Path(__file__).resolve().parents[1] / "tests" / "test_fuzz_loaders.py"
    spec = importlib.util.spec_from_file_location("fuzz_tests", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    tests = [(name, fn) for name, fn in vars(mod).items()
             if name.startswith("test_") and hasattr(fn, "hypothesis") and args.k in name]
    print(f"fuzzing {len(tests)} loader tests, {args.n} random examples each\n")
    print(f"{'test':48s} {'result':8s} {'seconds':>8s}  outcomes")
    failed = 0
    for name, fn in tests:
        before = dict(mod.OUTCOMES)
        t0 = time.perf_counter()
        try:
            fn()
            result = "ok"
        except Exception:  # noqa: BLE001 - report every failing generator, keep going
            failed += 1
            result = "FAILED"
            traceback.print_exc()
        dt = time.perf_counter() - t0
        delta = {k: v - before.get(k, 0) for k, v in mod.OUTCOMES.items() if v - before.get(k, 0)}
        print(f"{name:48s} {result:8s} {dt:8.1f}  {delta}")
    total = dict(mod.OUTCOMES)
    print(f"\nall outcomes: {total}")
    print(f"{len(tests) - failed} of {len(tests)} fuzz tests found no crash "
          "other than the documented TrialError/ReaderError")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
