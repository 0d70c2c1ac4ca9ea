"""End-to-end batch re-analysis throughput, and one very long trial's time and peak memory.

What it measures (one run, same machine, ratios in the same run):

1. ``run_batch`` (lock-step batching, every trial's result JSON + summary.csv written)
   on N trials of ``--duration`` s at ``--rate`` Hz for each N in ``--sizes``: trials/s
   and seconds per trial, after a warm-up run that compiles every program (compile
   time reported apart). A plain loop of ``contactjax.analyze`` over the first
   ``--baseline`` trials is the baseline, timed in the same run.
2. ``--processes N`` (N >= 2): the same batch over N JAX processes on this machine, as
   ``contactjax batch --processes N`` runs it (:mod:`contactjax.procs`: one
   ``jax.distributed`` run, each process pinned to its share of the cores, taking every
   N-th trial). Each process first analyses two warm-up trials (its compile), waits until
   all have, then times its share; the figure is the span from the first start to the
   last end. Every trial's result must equal the one-process run's (bitwise, timings
   apart): the row lists the trials that differ, and the script then exits with status
   1. The command itself is also timed end to end, compile included (``--cli-too``).
3. ``--long``: one trial of ``--long-samples`` samples at ``--long-rate`` Hz analysed
   in a fresh subprocess: wall time and the process's peak resident memory
   (VmHWM from ``/proc/self/status``), so the figure is that trial's alone.

Trials are simulated (likely sequences repeated to fill the duration); beyond
``--distinct`` trials, copies get fresh measurement noise so no two are equal.

Usage::

    python benchmarks/bench_batch.py --sizes 1,10,100 --out bench_batch.json
    python benchmarks/bench_batch.py --sizes 1000 --devices 2
    python benchmarks/bench_batch.py --sizes 0 --long
    python benchmarks/bench_batch.py --sizes 1000 --processes 2 --cli-too
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _prelude_devices(argv):
    """``--devices N`` on the CPU needs N host devices before JAX starts."""
    if "--devices" in argv:
        n = argv[argv.index("--devices") + 1]
        flags = os.environ.get("XLA_FLAGS", "")
        if "xla_force_host_platform_device_count" not in flags and int(n) > 1:
            os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()


_prelude_devices(sys.argv)
# as the contactjax command runs (contactjax.cli.main): BLAS on one thread, set before
# numpy's and jaxlib's OpenBLAS start their pools (contactjax.blas)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax  # noqa: E402
import numpy as np  # noqa: E402

from contactjax import AnalysisConfig, analyze  # noqa: E402
from contactjax.batch import default_chunk, run_batch  # noqa: E402
from contactjax.io import make_trial, save_trial  # noqa: E402
from contactjax.lockstep import kernel_timer, local_devices  # noqa: E402
from contactjax.simulate import SimConfig, simulate_trial  # noqa: E402


def long_trial(duration: float, rate: float, seed: int, noise=(5e-5, 8.726646259971648e-4)):  # 0.05 mm, 0.05 deg
    """A simulated trial of exactly ``duration`` s: likely sequences repeated, then cropped."""
    rng = np.random.default_rng(seed)
    reps = max(1, int(np.ceil(duration / 6.0)) + 1)  # a 4-segment cycle lasts >= ~7 s
    seq = [1] + [2, 3, 4, 1] * reps
    cfg = SimConfig(rate=rate, noise_position=noise[0], noise_angle=noise[1], sequence=seq)
    tr = simulate_trial(rng, cfg, name=f"long_{seed:04d}")
    n = int(round(duration * rate))
    if tr.t.shape[0] < n:
        raise RuntimeError(f"simulated {tr.t.shape[0]} samples, wanted {n}; raise reps")
    return make_trial(tr.t[:n], tr.position[:n], tr.quaternion[:n], tr.state[:n], name=tr.name)


def make_trials(n: int, duration: float, rate: float, distinct: int, seed: int = 0):
    base = [long_trial(duration, rate, seed + i) for i in range(min(n, distinct))]
    rng = np.random.default_rng(seed + 10_000)
    out = list(base)
    for i in range(len(base), n):
        b = base[i % len(base)]
        p = b.position + 5e-5 * rng.standard_normal(b.position.shape)
        out.append(make_trial(b.t, p, b.quaternion, b.state, name=f"{b.name}_copy{i:05d}"))
    return out


def write_trials(trials, folder: Path):
    folder.mkdir(parents=True, exist_ok=True)
    for tr in trials:
        save_trial(folder / f"{tr.name}.npz", tr)


def time_batch(folder: Path, out: Path, devices, chunk: int, config=None, cpu: list | None = None) -> float:
    """Wall seconds of one `run_batch` over ``folder``; appends the process's CPU seconds
    (all threads, `time.process_time`) over the same span to ``cpu`` when given."""
    t0, c0 = time.perf_counter(), time.process_time()
    outcomes = run_batch([folder], out, config, devices=devices, chunk=chunk, progress=False, diagnostics=False)
    dt = time.perf_counter() - t0
    if cpu is not None:
        cpu.append(time.process_time() - c0)
    bad = [o for o in outcomes if o.status != "ok"]
    if bad:
        raise RuntimeError(f"{len(bad)} trials failed, first: {bad[0].error}")
    return dt


def run_worker(spec_path: str) -> int:
    """One process of ``--processes N``: warm up (compile) on all the warm-up trials,
    wait for the others, then time its share of the trials. Writes ``spec["result"]-<i>.json``."""
    from contactjax.batch import discover
    from contactjax.procs import initialize_distributed, pin_from_env

    pin_from_env()  # before JAX starts its threads (importing it starts none)
    spec = json.loads(Path(spec_path).read_text())
    initialize_distributed()
    i, n = jax.process_index(), jax.process_count()
    cfg = AnalysisConfig(**spec["config"])
    # every warm-up trial in every process: each compiles what the main warm-up compiled
    run_batch([spec["warm"]], Path(spec["out"]) / f"warm-{i}", cfg, progress=False, diagnostics=False)
    ready = Path(spec["out"]) / "ready"
    ready.mkdir(parents=True, exist_ok=True)
    (ready / str(i)).touch()
    while len(list(ready.iterdir())) < n:  # the timed part starts when every process has compiled
        time.sleep(0.01)
    mine = discover([spec["folder"]])[i::n]
    t0, c0 = time.time(), time.process_time()
    outcomes = run_batch(mine, Path(spec["out"]) / "results", cfg, progress=False, diagnostics=False)
    t1, c1 = time.time(), time.process_time()
    bad = [o.error for o in outcomes if o.status != "ok"]
    Path(f"{spec['result']}-{i}.json").write_text(json.dumps(
        {"process": i, "trials": len(mine), "start": t0, "end": t1, "cpu_s": c1 - c0, "failed": bad}))
    return 0


def time_processes(n_proc: int, warm: Path, folder: Path, tmp: Path, config: AnalysisConfig) -> dict:
    """Steady-state wall time of the batch in ``folder`` over ``n_proc`` processes (see the
    module docstring), and each process's share."""
    from contactjax.procs import run

    spec = {"warm": str(warm), "folder": str(folder), "out": str(tmp / f"procs_{folder.name}"),
            "result": str(tmp / f"procs_{folder.name}_timing"), "config": dict(config.__dict__)}
    spec_path = tmp / f"procs_{folder.name}.json"
    spec_path.write_text(json.dumps(spec))
    codes = run([sys.executable, os.path.abspath(__file__), "--worker", str(spec_path)], n_proc)
    if any(codes):
        raise RuntimeError(f"--processes {n_proc}: worker return codes {codes}")
    parts = [json.loads(Path(f"{spec['result']}-{i}.json").read_text()) for i in range(n_proc)]
    failed = [e for p in parts for e in p["failed"]]
    if failed:
        raise RuntimeError(f"{len(failed)} trials failed, first: {failed[0]}")
    span = max(p["end"] for p in parts) - min(p["start"] for p in parts)
    return {"seconds": span, "cpu_s": sum(p["cpu_s"] for p in parts), "processes": parts,
            "results": Path(spec["out"]) / "results"}


def differing_results(a: Path, b: Path) -> list[str]:
    """Names of the trials whose result JSONs differ between folders ``a`` and ``b`` (their
    ``timings`` apart), or that only one of them holds."""
    names = sorted({f.name for f in a.glob("*.json")} | {f.name for f in b.glob("*.json")})
    bad = []
    for name in names:
        fa, fb = a / name, b / name
        if not (fa.is_file() and fb.is_file()):
            bad.append(Path(name).stem)
            continue
        ra, rb = json.loads(fa.read_text()), json.loads(fb.read_text())
        ra.pop("timings", None), rb.pop("timings", None)
        if ra != rb:
            bad.append(Path(name).stem)
    return bad


def time_cli(n_proc: int, folder: Path, out: Path) -> float:
    """Wall seconds of ``contactjax batch folder --processes n_proc`` in a fresh process, compile included."""
    cmd = [sys.executable, "-m", "contactjax.cli", "batch", str(folder), "--out", str(out), "--no-diagnostics"]
    if n_proc > 1:
        cmd += ["--processes", str(n_proc)]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    dt = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: exit {proc.returncode}: {proc.stderr[-1500:]}")
    # what the command must leave: a result per trial and one summary in input order, every
    # trial ok (the processes' own summaries merged and gone)
    names = sorted(p.stem for p in folder.glob("*.npz"))
    left = sorted(p.name for p in out.iterdir())
    if left != sorted([f"{n}.json" for n in names] + ["summary.csv"]):
        raise RuntimeError(f"{' '.join(cmd)}: {out} holds {left[:6]}..., not one result per trial and summary.csv")
    with (out / "summary.csv").open() as f:
        rows = list(csv.DictReader(f))
    if [r["name"] for r in rows] != names or any(r["status"] != "ok" for r in rows):
        raise RuntimeError(f"{' '.join(cmd)}: {out / 'summary.csv'} does not list every trial once, ok, in input order")
    return dt


# Peak memory is this process's VmHWM (/proc/self/status), not ru_maxrss: Linux keeps
# ru_maxrss across fork + exec, so a child of a large benchmark process reports the
# parent's resident size (1.9 GB "while loading" a 64 MB trial).
LONG_CHILD = """
import sys, time, json
import numpy as np
from contactjax import analyze, load_trial
def hwm_mb():
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
tr = load_trial({path!r})
rss_data = hwm_mb()
t0 = time.perf_counter()
res = analyze(tr)
dt = time.perf_counter() - t0
acc = float(np.mean(res.states == tr.state))
print(json.dumps({{"samples": int(tr.t.shape[0]), "seconds": dt,
                  "peak_rss_mb": hwm_mb(),
                  "rss_after_loading_mb": rss_data, "raw_accuracy": acc,
                  "timings": res.timings}}))
"""


def run_long(samples: int, rate: float, folder: Path) -> dict:
    """Simulate here, analyse in a fresh process that only loads the NPZ, so its peak
    resident memory is the analysis's (plus JAX itself), not the simulator's."""
    path = folder / "long_trial.npz"
    save_trial(path, long_trial(samples / rate, rate, 7))
    code = LONG_CHILD.format(path=str(path))
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    if proc.returncode != 0:
        return {"error": proc.stderr[-2000:], "samples": samples}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--worker"]:
        return run_worker(argv[1])
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="1,10,100", help="comma-separated trial counts (0: none)")
    ap.add_argument("--duration", type=float, default=60.0, help="seconds per trial")
    ap.add_argument("--rate", type=float, default=25.0, help="Hz")
    ap.add_argument("--distinct", type=int, default=32, help="distinct simulated trials (the rest are noisy copies)")
    ap.add_argument("--baseline", type=int, default=4, help="trials in the plain analyze() loop baseline")
    ap.add_argument("--devices", type=int, default=None, help="devices to shard over (CPU: host devices)")
    ap.add_argument("--chunk", type=int, default=None, help="lock-step chunk (default: run_batch's, 1 on the CPU)")
    ap.add_argument("--grow-method", default="lm", choices=["lm", "newton"],
                    help="AnalysisConfig.grow_method of every analysis (batch and baseline)")
    ap.add_argument("--stride", type=float, default=0.0,
                    help="AnalysisConfig.stride_s of every analysis: time (s) between window centres "
                    "(0: a window on every analysis sample)")
    ap.add_argument("--baseline-stride", type=float, default=None,
                    help="stride_s of the plain analyze() loop baseline (default: --stride), e.g. "
                    "--stride 0.08 --baseline-stride 0 times a stride against every-sample windows")
    ap.add_argument("--kernels", type=int, default=0,
                    help="also time each pipeline kernel over this many trials (analyze() loop, "
                    "after a pass that compiles them; 0 = skip)")
    ap.add_argument("--processes", type=int, default=1,
                    help="also time each size over this many JAX processes on this machine (each pinned "
                    "to its share of the cores), as `contactjax batch --processes N` runs it")
    ap.add_argument("--cli-too", action="store_true",
                    help="with --processes: also time the `contactjax batch --processes N` command end to "
                    "end in a fresh process (compile included)")
    ap.add_argument("--long", action="store_true", help="also time one long trial (subprocess, peak RSS)")
    ap.add_argument("--long-samples", type=int, default=1_000_000)
    ap.add_argument("--long-rate", type=float, default=1000.0)
    ap.add_argument("--out", default=None, help="write the figures as JSON here")
    args = ap.parse_args(argv)

    sizes = [int(s) for s in args.sizes.split(",") if int(s) > 0]
    devices = local_devices(args.devices)
    info = {
        "machine": f"{platform.machine()} {os.cpu_count()} cpus, {platform.system()}",
        "jax": jax.__version__, "backend": jax.default_backend(), "devices": len(devices),
        "trial": f"{args.duration:g} s at {args.rate:g} Hz", "chunk": args.chunk or default_chunk(devices),
        "grow_method": args.grow_method, "stride_s": args.stride,
        "baseline_stride_s": args.stride if args.baseline_stride is None else args.baseline_stride,
    }
    cfg = AnalysisConfig(grow_method=args.grow_method, stride_s=args.stride)
    base_cfg = AnalysisConfig(grow_method=args.grow_method, stride_s=info["baseline_stride_s"])
    print("# bench_batch:", json.dumps(info))
    report: dict = {"info": info, "rows": []}
    with tempfile.TemporaryDirectory(prefix="bench_batch_") as tmp:
        tmp = Path(tmp)
        if sizes:
            n_max = max(sizes)
            t0 = time.perf_counter()
            trials = make_trials(n_max, args.duration, args.rate, args.distinct)
            print(f"simulated {n_max} trials in {time.perf_counter() - t0:.1f} s")
            # warm-up: compile every program a chunk of this bucket uses (full chunk and lone calls)
            chunk = args.chunk or default_chunk(devices)
            warm = tmp / "warm"
            write_trials(trials[: min(max(chunk, 2), n_max)], warm)
            t0 = time.perf_counter()
            time_batch(warm, tmp / "warm_out", devices, chunk, cfg)
            t_first = time.perf_counter() - t0
            t_again = time_batch(warm, tmp / "warm_out2", devices, chunk, cfg)
            compile_s = max(t_first - t_again, 0.0)
            report["compile_s"] = compile_s
            print(f"compile (first minus second run of the warm-up trials): {compile_s:.1f} s")
            # baseline: analyze() one trial after another (its programs compiled first)
            nb = min(args.baseline, n_max)
            analyze(trials[0], base_cfg)
            t0 = time.perf_counter()
            for tr in trials[:nb]:
                analyze(tr, base_cfg)
            base_per_trial = (time.perf_counter() - t0) / nb
            report["baseline_s_per_trial"] = base_per_trial
            if args.kernels:
                kt = trials[: min(args.kernels, n_max)]
                for tr in kt:  # compile every program these trials meet
                    analyze(tr, cfg)
                t0 = time.perf_counter()
                with kernel_timer() as totals:
                    for tr in kt:
                        analyze(tr, cfg)
                wall = (time.perf_counter() - t0) / len(kt)
                report["kernels"] = {"trials": len(kt), "wall_s_per_trial": wall,
                                     "ms_per_trial": {k: 1e3 * v[0] / len(kt) for k, v in totals.items()},
                                     "calls_per_trial": {k: v[1] / len(kt) for k, v in totals.items()}}
            for n in sizes:
                folder = tmp / f"n{n}"
                write_trials(trials[:n], folder)
                cpu = []
                dt = time_batch(folder, tmp / f"out{n}", devices, chunk, cfg, cpu)
                row = {"trials": n, "seconds": dt, "trials_per_s": n / dt, "s_per_trial": dt / n,
                       "speedup_vs_loop": base_per_trial / (dt / n), "cores_used": cpu[0] / dt}
                report["rows"].append(row)
                print(f"  {n} trials: {dt:.1f} s", flush=True)
                if args.processes > 1:
                    pr = time_processes(args.processes, warm, folder, tmp, cfg)
                    dt = pr["seconds"]
                    row = {"trials": n, "processes": args.processes, "seconds": dt, "trials_per_s": n / dt,
                           "s_per_trial": dt / n, "speedup_vs_loop": base_per_trial / (dt / n),
                           "cores_used": pr["cpu_s"] / dt, "per_process": pr["processes"]}
                    # the processes must compute what the one process did (bitwise, timings apart)
                    differ = differing_results(tmp / f"out{n}", pr["results"])
                    row["results_differ_from_one_process"] = differ
                    report["rows"].append(row)
                    print(f"  {n} trials over {args.processes} processes: {dt:.1f} s; results "
                          + (f"DIFFER from one process's for {len(differ)} trials" if differ
                             else "identical to one process's"), flush=True)
                    if args.cli_too:
                        dt = time_cli(args.processes, folder, tmp / f"cli{n}")
                        report.setdefault("cli_end_to_end", []).append(
                            {"trials": n, "processes": args.processes, "seconds_with_compile": dt})
                        print(f"  {n} trials, contactjax batch --processes {args.processes}, compile "
                              f"included: {dt:.1f} s", flush=True)
        if args.long:
            print(f"long trial: {args.long_samples} samples at {args.long_rate:g} Hz (subprocess) ...", flush=True)
            report["long"] = run_long(args.long_samples, args.long_rate, tmp)

    print()
    if report["rows"]:
        print(f"plain analyze() loop baseline (stride_s {info['baseline_stride_s']:g} s): "
              f"{report['baseline_s_per_trial']:.2f} s/trial; "
              f"compile {report['compile_s']:.1f} s (apart)")
        print(f"| trials | processes | wall (s) | trials/s | s/trial | vs analyze() loop | cores used (CPU s / wall s, of {os.cpu_count()}) |")
        print("|---:|---:|---:|---:|---:|---:|---:|")
        for r in report["rows"]:
            print(f"| {r['trials']} | {r.get('processes', 1)} | {r['seconds']:.1f} | {r['trials_per_s']:.3f} | "
                  f"{r['s_per_trial']:.2f} | {r['speedup_vs_loop']:.2f}x | {r['cores_used']:.2f} |")
        for c in report.get("cli_end_to_end", []):
            print(f"`contactjax batch --processes {c['processes']}` on {c['trials']} trials, fresh process, "
                  f"compile included: {c['seconds_with_compile']:.1f} s")
        r1000 = sorted((r for r in report["rows"] if r["trials"] >= 1000), key=lambda r: r["seconds"])
        target = "1,000 trials in <= 60 s after compile"
        if r1000:
            print(f"target {target}: {'met' if r1000[0]['seconds'] <= 60 else 'NOT met'} ({r1000[0]['seconds']:.0f} s)")
        else:
            last = report["rows"][-1]
            print(f"target {target}: at the measured {last['s_per_trial']:.2f} s/trial, 1,000 trials take "
                  f"~{1000 * last['s_per_trial']:.0f} s (extrapolated, not measured)")
    if "kernels" in report:
        kr = report["kernels"]
        print(f"\nper kernel, analyze() loop over {kr['trials']} trials after compiling "
              f"(each call waited for): {kr['wall_s_per_trial']:.3f} s per trial")
        print("| kernel | ms per trial | calls per trial |")
        print("|---|---:|---:|")
        for k, v in sorted(kr["ms_per_trial"].items(), key=lambda kv: -kv[1]):
            print(f"| {k} | {v:.1f} | {kr['calls_per_trial'][k]:.1f} |")
        print(f"| (kernels together) | {sum(kr['ms_per_trial'].values()):.1f} | |")
    if "long" in report:
        lg = report["long"]
        if "error" in lg:
            print("long trial FAILED:", lg["error"][-500:])
        else:
            print(f"long trial: {lg['samples']} samples analysed in {lg['seconds']:.1f} s, peak RSS "
                  f"{lg['peak_rss_mb']:.0f} MB (target <= 2048 MB: {'met' if lg['peak_rss_mb'] <= 2048 else 'NOT met'})")
    if args.out:
        Path(args.out).write_text(json.dumps(report, indent=2))
    bad_rows = [r for r in report["rows"] if r.get("results_differ_from_one_process")]
    for r in bad_rows:
        print(f"CHECK FAILED: over {r['processes']} processes, {len(r['results_differ_from_one_process'])} of "
              f"{r['trials']} trials' results differ from one process's, first: {r['results_differ_from_one_process'][0]}")
    return 1 if bad_rows else 0


if __name__ == "__main__":
    sys.exit(main())
