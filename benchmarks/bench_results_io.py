"""Writing result files: contactjax's writer against the standard library's, same run.

```
python benchmarks/bench_results_io.py [--trials 3] [--duration 60] [--rate 25] [--repeats 5]
                                      [--synthetic] [--json PATH]
```

A batch writes one result JSON per trial (``Result.to_dict`` then
``io.write_json_atomic``, ``indent=1``). With ``indent`` set, ``json.dump`` encodes in
pure Python, one call per number; ``io.dumps_indent1`` gives the same text with the C
encoder doing the long per-sample lists. This script times, per trial and with and
without the per-sample diagnostics:

- ``to_dict``: ``Result.to_dict`` (numpy arrays to plain lists, non-finite values to null);
- baseline: ``json.dump(d, fh, indent=1)`` of that dict to a file (the standard library);
- ours: ``io.write_json_atomic(path, d)`` (conversion check, encoding, fsync, rename).

It checks that both files are byte-identical. Results come from ``analyze`` on simulated
trials (compile time printed apart), or with ``--synthetic`` from a stand-in Result of the
same shape (random traces, a few NaN), which needs no analysis.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from contactjax.io import _json_default, write_json_atomic
from contactjax.results import Result

DIAG_TRACES = ("analysis_t", "face_gap", "wall_gap", "tilt", "window_rms_face", "window_rms_wall",
               "window_rms_inserted", "window_cond_face", "window_cond_wall")


def synthetic_result(rng, n: int, name: str) -> Result:
    """A Result shaped like ``analyze``'s for an ``n``-sample trial (values random)."""
    diag = {k: rng.normal(size=n) for k in DIAG_TRACES}
    diag["window_rms_wall"][rng.random(n) < 0.05] = np.inf  # rejected windows
    diag.update(noise_scale=1e-5, passes_run=5, converged=True, block=1)
    states = np.repeat([1, 2, 3, 4], -(-n // 4))[:n]
    return Result(
        name=name, states=states,
        properties={"peg_radius": 0.005, "peg_length": 0.1, "hole_radius": 0.0052,
                    "hole_center": np.array([0.5, 0.0, 0.1]), "hole_axis": np.array([0.0, 0.0, 1.0])},
        uncertainties={"peg_radius": 1e-6, "peg_length": 1e-5, "hole_radius": 1e-6,
                       "hole_center": np.array([1e-6, 1e-6, 1e-6]), "hole_axis_deg": 0.01},
        passes={f"hmm{k}": states.copy() for k in range(1, 6)},
        diagnostics=diag, config={"window_s": 0.5}, timings={"total_s": 0.3},
    )


def analysed_results(n: int, duration: float, rate: float):
    """``analyze`` on ``n`` simulated trials; returns (results, compile seconds)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_batch import make_trials  # noqa: E402  (benchmarks/ is not a package)

    from contactjax import analyze

    trials = make_trials(n, duration, rate, n)
    t0 = time.perf_counter()
    analyze(trials[0])
    t1 = time.perf_counter()
    analyze(trials[0])
    t2 = time.perf_counter()
    return [analyze(tr) for tr in trials], (t1 - t0) - (t2 - t1)


def best(fn, repeats: int) -> float:
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return min(ts)


def measure(results, repeats: int, folder: Path) -> list[dict]:
    rows = []
    for diag in (False, True):
        dicts = [r.to_dict(diagnostics=diag) for r in results]
        t_dict = best(lambda diag=diag: [r.to_dict(diagnostics=diag) for r in results], repeats) / len(results)

        def stdlib(dicts=dicts):
            for i, d in enumerate(dicts):
                with open(folder / f"std_{i}.json", "w", encoding="utf-8", newline="\n") as fh:
                    json.dump(d, fh, indent=1, default=_json_default)
                    fh.write("\n")

        def ours(dicts=dicts):
            for i, d in enumerate(dicts):
                write_json_atomic(folder / f"ours_{i}.json", d)

        t_std = best(stdlib, repeats) / len(results)
        t_ours = best(ours, repeats) / len(results)
        same = all((folder / f"std_{i}.json").read_bytes() == (folder / f"ours_{i}.json").read_bytes()
                   for i in range(len(results)))
        rows.append(dict(diagnostics=diag, bytes=(folder / "ours_0.json").stat().st_size,
                         to_dict_ms=1e3 * t_dict, stdlib_ms=1e3 * t_std, ours_ms=1e3 * t_ours,
                         ratio=t_std / t_ours, identical=same))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--duration", type=float, default=60.0, help="s per trial")
    ap.add_argument("--rate", type=float, default=25.0, help="Hz")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--synthetic", action="store_true", help="stand-in Results, no analysis")
    ap.add_argument("--json", type=Path, default=None, help="write the figures here")
    args = ap.parse_args(argv)
    if args.trials < 1 or args.repeats < 1:
        ap.error("--trials and --repeats must be >= 1")
    if args.synthetic:
        rng = np.random.default_rng(0)
        n = int(round(args.duration * args.rate))
        results, compile_s = [synthetic_result(rng, n, f"syn_{i}") for i in range(args.trials)], None
    else:
        results, compile_s = analysed_results(args.trials, args.duration, args.rate)
    with tempfile.TemporaryDirectory() as tmp:
        rows = measure(results, args.repeats, Path(tmp))
    head = {"machine": f"{platform.machine()} {platform.system()}", "python": platform.python_version(),
            "trials": args.trials, "trial": f"{args.duration:g} s at {args.rate:g} Hz",
            "results": "synthetic" if args.synthetic else "analyze", "compile_s": compile_s}
    print("# bench_results_io:", json.dumps(head))
    print("| diagnostics | file bytes | to_dict ms | json.dump(indent=1) ms | write_json_atomic ms | ratio | identical |")
    print("|---|---:|---:|---:|---:|---:|---|")
    for r in rows:
        print(f"| {'yes' if r['diagnostics'] else 'no'} | {r['bytes']} | {r['to_dict_ms']:.2f} | {r['stdlib_ms']:.2f} "
              f"| {r['ours_ms']:.2f} | {r['ratio']:.1f}x | {r['identical']} |")
    if args.json is not None:
        args.json.write_text(json.dumps({**head, "rows": rows}, indent=1))
    bad = [r for r in rows if not r["identical"]]
    if bad:
        print("FAILED: the files differ from json.dump(indent=1)'s", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
