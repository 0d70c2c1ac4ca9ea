"""Does this jaxlib run two of the pipeline's kernels at once on the CPU without hanging?

Why it matters: one trial's analysis keeps about 1.45 of 2 cores busy (XLA splits the
large fusions, the Python between kernels runs on one), so running two trials at once
(two threads, or ``--devices 2`` host devices) could fill the rest. With jaxlib 0.10.2
both ways deadlock in the first kernel, ``fit_face_windows`` on a 60 s trial's 1,536
windows: every thread waits in ``BlockUntilReady`` at 0 % CPU (``benchmarks/README.md``,
"A hang seen on the CPU"). This script is the check to rerun after upgrading jaxlib.

It simulates one 60 s trial at 25 Hz, builds the pipeline's windows and runs
``fit_face_windows`` ``--calls`` times from each of two threads, either on one device
(``--mode threads``) or each thread on its own host device (``--mode devices``). A
thread that has not finished after ``--timeout`` seconds counts as hung. One line of
JSON goes to stdout (and to ``--json``); the exit status is 0 when both threads
finished, 1 when they hung (the hung threads are abandoned: the process exits with
``os._exit``).

Usage::

    python benchmarks/check_cpu_concurrency.py                    # 2 threads, 1 device
    python benchmarks/check_cpu_concurrency.py --mode devices     # 2 host devices
    python benchmarks/check_cpu_concurrency.py --windows 64       # a size that has run
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time


def _prelude(argv):
    """``--mode devices`` needs two host devices before JAX starts."""
    if "devices" in argv or "--mode=devices" in argv:
        flags = os.environ.get("XLA_FLAGS", "")
        if "xla_force_host_platform_device_count" not in flags:
            os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count=2".strip()


_prelude(sys.argv)

import jax  # noqa: E402
import numpy as np  # noqa: E402

from contactjax import AnalysisConfig, estimate, segment  # noqa: E402
from contactjax.simulate import SimConfig, simulate_trial  # noqa: E402


def trial_windows(windows: int, seed: int = 0):
    """The pipeline's windows (``estimate.Windows``) of a simulated 25 Hz trial, the first ``windows`` of them."""
    cfg = AnalysisConfig()
    rng = np.random.default_rng(seed)
    tr = simulate_trial(rng, SimConfig(rate=25.0, sequence=[1] + [2, 3, 4, 1] * 12), name="concurrency")
    poses0 = segment.prepare_poses(tr, cfg.max_rate)
    n = poses0.t.shape[0]
    dt = float(np.median(np.diff(poses0.t)))
    win = estimate.make_windows(segment.pad_poses(poses0, segment.bucket_size(n)), segment.window_length(cfg, dt))
    if windows > win.p.shape[0]:
        raise SystemExit(f"--windows {windows}: the simulated trial has only {win.p.shape[0]} windows")
    return jax.tree_util.tree_map(lambda x: x[:windows], win)


def run(mode: str, windows: int, calls: int, timeout: float) -> dict:
    win = trial_windows(windows)
    devices = jax.local_devices()[:2] if mode == "devices" else [jax.local_devices()[0]] * 2
    if mode == "devices" and len(devices) < 2:
        raise SystemExit("--mode devices: JAX sees one device; XLA_FLAGS was set too late")
    fit = jax.jit(lambda w: estimate.fit_face_windows(w)[0].rms)
    args = [jax.device_put(win, d) for d in devices]
    t0 = time.perf_counter()
    for a in args:  # compile (once per device) and run each alone first
        np.asarray(fit(a))
    compile_s = time.perf_counter() - t0
    done = [0, 0]

    def work(k):
        for _ in range(calls):
            np.asarray(fit(args[k]))
            done[k] += 1

    threads = [threading.Thread(target=work, args=(k,), daemon=True) for k in range(2)]
    t0 = time.perf_counter()
    for th in threads:
        th.start()
    deadline = t0 + timeout
    for th in threads:
        th.join(timeout=max(0.0, deadline - time.perf_counter()))
    hung = any(th.is_alive() for th in threads)
    return {
        "jax": jax.__version__, "mode": mode, "devices": [str(d) for d in devices], "windows": windows,
        "calls_per_thread": calls, "calls_done": done, "hung": hung,
        "seconds": time.perf_counter() - t0, "compile_s": compile_s,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--mode", choices=("threads", "devices"), default="threads",
                    help="two threads on one device, or each thread on its own host device")
    ap.add_argument("--windows", type=int, default=1536, help="windows per call (1,536: one 60 s trial at 25 Hz)")
    ap.add_argument("--calls", type=int, default=10, help="calls per thread")
    ap.add_argument("--timeout", type=float, default=60.0, help="seconds before the threads count as hung")
    ap.add_argument("--json", help="also write the result to this file")
    a = ap.parse_args(argv)
    out = run(a.mode, a.windows, a.calls, a.timeout)
    line = json.dumps(out)
    print(line, flush=True)
    if a.json:
        with open(a.json, "w") as f:
            f.write(line + "\n")
    return 1 if out["hung"] else 0


if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    os._exit(code)  # a hung thread would block the interpreter's exit
