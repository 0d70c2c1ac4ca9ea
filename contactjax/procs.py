"""One batch over several JAX processes on this machine (``contactjax batch --processes N``).

On the CPU one process analyses one trial at a time, and XLA's intra-op threads
gain nothing on the pipeline's small kernels: a 60 s trial at 25 Hz takes about
as long pinned to one core as spread over two (``benchmarks/README.md``). Two
trials at once in one process hang in XLA's CPU runtime (``check_cpu_concurrency.py``).
So the cores are filled with processes: ``N`` copies of the same ``contactjax batch``
command, each a process of one JAX multi-process run (``jax.distributed``, the
multi-host mode, with all "hosts" on this machine), each pinned to its own share
of the cores and analysing its share of the trials (every ``N``-th file), writing
the same result files and its own summary, which the parent merges into
``summary.csv``. The parent shows one progress bar for all of them, fed through a
pipe per child.

Environment the children read (set by :func:`start`; ``--distributed`` runs on
real clusters read the first three as well):

- ``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID``: passed to
  :func:`jax.distributed.initialize` by :func:`initialize_distributed`;
- ``CONTACTJAX_CPUS``: comma-separated CPU ids the process pins itself to
  (:func:`pin_from_env`, before JAX starts its threads);
- ``CONTACTJAX_PROGRESS_FD``: a file descriptor on which the child writes one line
  ``<n>`` per ``n`` trials accounted for (:func:`progress_from_env`).
"""

from __future__ import annotations

import csv
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Callable, Sequence

#: environment variables of a child process (see the module docstring)
ENV_CPUS, ENV_PROGRESS_FD = "CONTACTJAX_CPUS", "CONTACTJAX_PROGRESS_FD"
ENV_COORDINATOR, ENV_NUM, ENV_ID = "JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"


def available_cpus() -> list[int]:
    """CPU ids this process may run on (all of ``os.cpu_count()`` where affinity is not supported)."""
    if hasattr(os, "sched_getaffinity"):
        return sorted(os.sched_getaffinity(0))
    return list(range(os.cpu_count() or 1))


def core_groups(n: int, cpus: Sequence[int] | None = None) -> list[list[int]] | None:
    """Split ``cpus`` (default: :func:`available_cpus`) into ``n`` contiguous groups, as even as
    possible; ``None`` when there are fewer CPUs than processes (then nobody is pinned)."""
    cpus = list(available_cpus() if cpus is None else cpus)
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if len(cpus) < n:
        return None
    k, extra = divmod(len(cpus), n)
    out, at = [], 0
    for i in range(n):
        size = k + (1 if i < extra else 0)
        out.append(cpus[at : at + size])
        at += size
    return out


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now (for the coordinator)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def pin_from_env() -> None:
    """Pin this process to ``$CONTACTJAX_CPUS`` (if set and supported). Call before JAX starts:
    threads inherit the affinity of the thread that creates them."""
    spec = os.environ.get(ENV_CPUS, "").strip()
    if not spec or not hasattr(os, "sched_setaffinity"):
        return
    try:
        cpus = {int(c) for c in spec.split(",") if c.strip()}
        os.sched_setaffinity(0, cpus)
        # threads started before this call keep their affinity (numpy's import starts
        # OpenBLAS's pool): pin them too, where Linux lists them
        for tid in (os.listdir("/proc/self/task") if os.path.isdir("/proc/self/task") else []):
            try:
                os.sched_setaffinity(int(tid), cpus)
            except OSError:
                pass  # a thread that has ended since
    except (ValueError, OSError) as e:
        print(f"warning: {ENV_CPUS}={spec!r}: cannot pin this process ({e}); running unpinned", file=sys.stderr)


def distributed_settings() -> dict:
    """``num_processes`` and ``process_id`` from ``$JAX_NUM_PROCESSES`` / ``$JAX_PROCESS_ID`` when set
    (:func:`jax.distributed.initialize` reads only ``$JAX_COORDINATOR_ADDRESS`` itself); empty
    otherwise, leaving them to JAX's cluster detection (SLURM, Open MPI, ...).
    Raises ``ValueError`` naming the variable when one is not an integer."""
    out = {}
    for var, key in ((ENV_NUM, "num_processes"), (ENV_ID, "process_id")):
        v = os.environ.get(var)
        if v is None or not v.strip():
            continue
        try:
            out[key] = int(v)
        except ValueError:
            raise ValueError(f"${var}={v!r}: must be an integer") from None
    return out


def initialize_distributed() -> None:
    """:func:`jax.distributed.initialize` with :func:`distributed_settings`."""
    import jax

    jax.distributed.initialize(**distributed_settings())


def progress_from_env() -> Callable[[int], None] | None:
    """The progress callback of a child started by :func:`start` (``None`` elsewhere): each call
    with ``n`` writes the line ``n`` to ``$CONTACTJAX_PROGRESS_FD``."""
    fd = os.environ.get(ENV_PROGRESS_FD)
    if not fd:
        return None
    try:
        stream = os.fdopen(int(fd), "w", buffering=1)
    except (ValueError, OSError):
        return None

    def report(n: int) -> None:
        try:
            stream.write(f"{int(n)}\n")
        except OSError:  # the parent went away: keep analysing, the results still count
            pass

    return report


def start(cmd: Sequence[str], n: int, *, pin: bool = True, env: dict | None = None) -> tuple[list[subprocess.Popen], list[int]]:
    """Start ``n`` copies of ``cmd`` as processes ``0..n-1`` of one JAX multi-process run.

    Each gets the coordinator address (a free port on 127.0.0.1), its id, its CPU group
    (:func:`core_groups`, when ``pin`` and there are enough CPUs) and a progress pipe.
    **Returns:** ``(processes, read ends of their progress pipes)``.
    """
    groups = core_groups(n) if pin else None
    address = f"127.0.0.1:{free_port()}"
    procs, reads = [], []
    try:
        for i in range(n):
            r, w = os.pipe()
            e = dict(os.environ if env is None else env)
            e.update({ENV_COORDINATOR: address, ENV_NUM: str(n), ENV_ID: str(i), ENV_PROGRESS_FD: str(w)})
            if groups is not None:
                e[ENV_CPUS] = ",".join(str(c) for c in groups[i])
                # a BLAS pool of one thread per core of the machine would spin on the others' cores
                e.setdefault("OPENBLAS_NUM_THREADS", str(len(groups[i])))
            else:
                e.pop(ENV_CPUS, None)
            try:
                procs.append(subprocess.Popen(list(cmd), env=e, pass_fds=(w,)))
            finally:
                os.close(w)
            reads.append(r)
    except BaseException:
        for p in procs:
            p.kill()
        for r in reads:
            os.close(r)
        raise
    return procs, reads


class Terminated(Exception):
    """This process was asked to terminate (SIGTERM) while its children ran; they were stopped."""


def run(cmd: Sequence[str], n: int, on_progress: Callable[[int], None] | None = None, **kw) -> list[int]:
    """:func:`start` then :func:`wait`, with SIGTERM to this process (when it runs in the main
    thread) raising :class:`Terminated` once the children are stopped, so that none is left
    running on its own. ``kw`` goes to :func:`start`. **Returns:** the return codes."""
    def terminate(signum, frame):
        raise Terminated(f"terminated by signal {signum}")

    main = threading.current_thread() is threading.main_thread()
    old = signal.signal(signal.SIGTERM, terminate) if main else None
    try:
        children, reads = start(cmd, n, **kw)
        return wait(children, reads, on_progress)
    finally:
        if main:
            signal.signal(signal.SIGTERM, old)


def wait(procs: list[subprocess.Popen], reads: list[int], on_progress: Callable[[int], None] | None = None,
         poll_s: float = 0.2) -> list[int]:
    """Wait for every process, feeding their progress lines to ``on_progress``.

    If one exits with an error other than 2 (``contactjax batch``'s "some trials failed") or is
    killed, the others are stopped (SIGTERM, then SIGKILL after 10 s: JAX's multi-process
    runtime catches SIGTERM): a process that died would leave them waiting at the
    multi-process run's shutdown barrier. On Ctrl-C the children (same terminal, same
    signal) get 30 s to stop by themselves, on any other exception none; then they are
    stopped and the exception is raised again.
    **Returns:** the return codes, in process order.
    """
    lock = threading.Lock()

    def pump(fd):
        with os.fdopen(fd, "r") as fh:
            for line in fh:
                try:
                    k = int(line)
                except ValueError:
                    continue
                if on_progress is not None:
                    with lock:
                        on_progress(k)

    pumps = [threading.Thread(target=pump, args=(r,), daemon=True) for r in reads]
    for t in pumps:
        t.start()
    stopping = False
    try:
        while True:
            codes = [p.poll() for p in procs]
            if all(c is not None for c in codes):
                break
            bad = [c for c in codes if c is not None and c not in (0, 2)]
            if bad and not stopping:
                stopping = True
                _stop([p for p in procs if p.poll() is None])
            time.sleep(poll_s)
    except BaseException as e:
        deadline = time.monotonic() + (30.0 if isinstance(e, KeyboardInterrupt) else 0.0)
        for p in procs:
            try:
                p.wait(timeout=max(deadline - time.monotonic(), 0.0))
            except subprocess.TimeoutExpired:
                pass
        _stop([p for p in procs if p.poll() is None])
        raise
    for t in pumps:
        t.join(timeout=5)
    return [p.returncode for p in procs]


def _stop(procs: list[subprocess.Popen], grace_s: float = 10.0) -> None:
    for p in procs:
        p.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    for p in procs:
        try:
            p.wait(timeout=max(deadline - time.monotonic(), 0.0))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def part_summary_name(i: int) -> str:
    """The summary file of process ``i`` of a multi-process run."""
    return f"summary-{i:03d}.csv"


def merge_summaries(out_dir: Path, paths: Sequence[Path], n: int, write: Callable[[Path, list], None],
                    name: str = "summary.csv") -> list[dict]:
    """Join the ``n`` processes' summaries in ``out_dir`` into ``name``, rows in the order of
    ``paths`` (the batch's discovery order), and remove the parts. A part that is missing (its
    process died before writing it) is skipped: its trials have no row.
    ``write(path, rows)`` writes the summary (:func:`contactjax.batch.write_summary`).
    **Returns:** the merged rows."""
    out_dir = Path(out_dir)
    by_path: dict[str, dict] = {}
    parts = [out_dir / part_summary_name(i) for i in range(n)]
    for part in parts:
        if part.is_file():
            with part.open(newline="") as fh:
                for row in csv.DictReader(fh):
                    by_path[row["path"]] = row
    rows = [by_path[str(p)] for p in paths if str(p) in by_path]
    write(out_dir / name, rows)
    for part in parts:
        part.unlink(missing_ok=True)
    return rows
