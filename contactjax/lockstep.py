"""Run many trials' analyses in lock step so their heavy kernels execute as one batch.

The pipeline (:func:`contactjax.segment.analyze`) is ordinary Python control flow
around a dozen jit-compiled kernels (window fits, pooled fits, Viterbi). To
analyse a bucket of trials together without rewriting that control flow, each
trial runs in its own thread; a kernel marked :func:`batchable` does not run at
once but waits until every live trial thread is waiting on a kernel too. The
calls are then grouped by kernel, static arguments and argument shapes, stacked
along a new leading *trial* axis, and executed by ``jit(vmap(kernel))`` — with
that axis sharded over a :class:`jax.sharding.Mesh` when several devices are
given. Each thread gets its own slice back and carries on.

Because every trial makes the same sequence of calls it would make alone, the
per-trial results are those of the single-trial pipeline; only the grouping
(and so the order of floating-point work across trials) changes. Batch sizes
are padded to powers of two so a bucket compiles a handful of programs, not
one per group size, and a group of one runs the single-trial program itself.

On the CPU this does not pay (the kernels are compute-bound, so a group costs the sum
of its lanes; see ``benchmarks/bench_batch.py``), and XLA's CPU runtime has been seen to
hang now and then while materialising the result of a large vmapped program run from a
worker thread; :func:`contactjax.batch.default_chunk` therefore batches only on
accelerators, and a chunk of one trial runs in the calling thread.

Outside :meth:`Lockstep.run` a batchable kernel is a plain ``jax.jit`` function.
"""

from __future__ import annotations

import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import wraps
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from . import determinism

_local = threading.local()


def batchable(fn: Callable | None = None, *, static_argnames: Sequence[str] = (),
              max_vector_width: int | None = None):
    """Decorator: ``jax.jit(fn)`` (:func:`contactjax.determinism.jit`: the same values on any
    number of CPU threads) that joins the current :class:`Lockstep` batch, if any.

    Dynamic arguments must be positional; keyword arguments are static (they take part
    in grouping and are passed to ``fn`` unchanged). ``max_vector_width``: as
    :func:`contactjax.determinism.jit`'s.
    """
    if fn is None:
        return lambda f: batchable(f, static_argnames=static_argnames, max_vector_width=max_vector_width)
    jitted = determinism.jit(fn, static_argnames=tuple(static_argnames), max_vector_width=max_vector_width)

    @wraps(fn)
    def wrapper(*args, **kwargs):
        ctx = getattr(_local, "lockstep", None)
        if ctx is None:
            return jitted(*args, **kwargs)
        return ctx.submit(fn, jitted, args, kwargs)

    wrapper.raw = fn  # type: ignore[attr-defined]
    wrapper.jitted = jitted  # type: ignore[attr-defined]
    return wrapper


@dataclass(eq=False)
class _Request:
    fn: Callable
    jitted: Callable
    args: tuple
    static: tuple
    done: bool = False
    value: Any = None
    error: BaseException | None = None
    key: Any = field(default=None)


def _leaf_sig(x) -> tuple:
    if isinstance(x, (bool, int, float, complex)) and not isinstance(x, np.ndarray):
        return ("py", type(x).__name__)
    a = np.asarray(x) if not hasattr(x, "shape") else x
    return (tuple(a.shape), str(a.dtype))


def _next_pow2(n: int) -> int:
    return 1 << max(0, (n - 1).bit_length())


class Lockstep:
    """Executor that runs callables in threads and batches their kernel calls.

    **Arguments:**
    - `devices`: devices to shard the trial axis over (default: the first local device).
      The padded batch is a multiple of their number.

    Use :meth:`run`; :attr:`stats` counts kernel groups and lanes executed.
    """

    def __init__(self, devices: Sequence[Any] | None = None):
        self.devices = list(devices) if devices else [jax.local_devices()[0]]
        self.mesh = Mesh(np.array(self.devices), ("trials",)) if len(self.devices) > 1 else None
        self._cond = threading.Condition()
        self._active = 0
        self._pending: list[_Request] = []
        self._compiled: dict = {}
        self.stats = {"groups": 0, "lanes": 0, "padded_lanes": 0}

    # -- public -------------------------------------------------------------------------
    def run(self, jobs: Sequence[Callable[[], Any]]) -> list[Any]:
        """Run every job (a no-argument callable) in its own thread; kernel calls are batched.

        **Returns:** one entry per job, its return value or the exception it raised.
        """
        out: list[Any] = [None] * len(jobs)
        if len(jobs) == 1:
            # nothing to batch with: run in the calling thread, exactly as without Lockstep
            try:
                out[0] = jobs[0]()
            except Exception as e:  # noqa: BLE001 - handed back to the caller per job
                out[0] = e
            return out
        with self._cond:
            self._active = len(jobs)

        def worker(i: int, job: Callable[[], Any]) -> None:
            _local.lockstep = self
            try:
                out[i] = job()
            except BaseException as e:  # noqa: BLE001 - handed back to the caller per job
                out[i] = e
            finally:
                _local.lockstep = None
                self._leave()

        threads = [threading.Thread(target=worker, args=(i, j), daemon=True) for i, j in enumerate(jobs)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        return out

    # -- called from trial threads --------------------------------------------------------
    def submit(self, fn: Callable, jitted: Callable, args: tuple, kwargs: dict) -> Any:
        req = _Request(fn=fn, jitted=jitted, args=args, static=tuple(sorted(kwargs.items())))
        leaves, treedef = jax.tree_util.tree_flatten(args)
        req.key = (fn, req.static, treedef, tuple(_leaf_sig(x) for x in leaves))
        with self._cond:
            self._pending.append(req)
            if len(self._pending) >= self._active:
                self._flush()
            while not req.done:
                self._cond.wait()
        if req.error is not None:
            raise req.error
        return req.value

    def _leave(self) -> None:
        with self._cond:
            self._active -= 1
            if self._pending and len(self._pending) >= self._active:
                self._flush()

    # -- batching (runs with the lock held, every live thread waiting) ---------------------
    def _flush(self) -> None:
        groups: dict = {}
        for r in self._pending:
            groups.setdefault(r.key, []).append(r)
        self._pending = []
        for reqs in groups.values():
            try:
                values = self._execute(reqs)
                for r, v in zip(reqs, values):
                    r.value = v
            except Exception as e:  # noqa: BLE001 - every caller of the group sees it
                for r in reqs:
                    r.error = e
            for r in reqs:
                r.done = True
        self._cond.notify_all()

    def _program(self, fn: Callable, static: tuple, max_vector_width: int | None = None):
        """The vmapped (and, over several devices, sharded) program of ``fn``'s group, compiled
        with the options of the kernel's own ``jit``, its vector-width cap included."""
        key = (fn, static)
        prog = self._compiled.get(key)
        if prog is None:
            kw = dict(static)
            body = jax.vmap(lambda *a: fn(*a, **kw))
            if self.mesh is not None:
                # each device runs its own shard: under plain jit the partitioner turns a
                # vmapped while loop's "any lane still running" into a cross-device
                # all-reduce per iteration, which deadlocked on 2 CPU host devices
                spec = PartitionSpec("trials")
                body = jax.shard_map(body, mesh=self.mesh, in_specs=spec, out_specs=spec, check_vma=False)
            prog = determinism.jit(body, max_vector_width=max_vector_width)
            self._compiled[key] = prog
        return prog

    def _execute(self, reqs: list[_Request]) -> list[Any]:
        n = len(reqs)
        if n == 1:
            # a lone call runs as the single-trial program (shares its compile cache)
            self.stats["groups"] += 1
            self.stats["lanes"] += 1
            # no default_device context here: it is part of jit's cache key, so it
            # would compile every kernel again instead of reusing analyze()'s programs
            return [reqs[0].jitted(*reqs[0].args, **dict(reqs[0].static))]
        nd = len(self.devices)
        b = _next_pow2(n)
        b = ((b + nd - 1) // nd) * nd
        lanes = reqs + [reqs[0]] * (b - n)
        flat = [jax.tree_util.tree_flatten(r.args)[0] for r in lanes]
        treedef = jax.tree_util.tree_structure(reqs[0].args)
        stacked = [np.stack([np.asarray(f[i]) for f in flat]) for i in range(len(flat[0]))]
        if self.mesh is not None:
            sh = NamedSharding(self.mesh, PartitionSpec("trials"))
            stacked = [jax.device_put(x, sh) for x in stacked]
        else:
            stacked = [jax.device_put(x, self.devices[0]) for x in stacked]
        cap = reqs[0].jitted.max_vector_width  # a batchable kernel's determinism.jit
        out = self._program(reqs[0].fn, reqs[0].static, cap)(*jax.tree_util.tree_unflatten(treedef, stacked))
        out_leaves, out_def = jax.tree_util.tree_flatten(out)
        host = [np.asarray(x) for x in out_leaves]
        self.stats["groups"] += 1
        self.stats["lanes"] += n
        self.stats["padded_lanes"] += b - n
        return [
            jax.tree_util.tree_unflatten(out_def, [jnp.asarray(h[i]) for h in host]) for i in range(n)
        ]


class _KernelTimer:
    """Stands in for a :class:`Lockstep` in one thread: runs each kernel alone, waits
    for its result and adds the wall time to ``totals[name] = [seconds, calls]``."""

    def __init__(self):
        self.totals: dict[str, list] = {}

    def submit(self, fn: Callable, jitted: Callable, args: tuple, kwargs: dict) -> Any:
        t0 = time.perf_counter()
        out = jax.block_until_ready(jitted(*args, **kwargs))
        tot = self.totals.setdefault(fn.__qualname__, [0.0, 0])
        tot[0] += time.perf_counter() - t0
        tot[1] += 1
        return out


@contextmanager
def kernel_timer():
    """Time every :func:`batchable` kernel called in this thread (for benchmarks).

    Each call blocks until its result is ready, so the figures are the kernels' own
    wall times (compile included on a first call). Not for use inside a :class:`Lockstep` run.
    **Yields:** a dict ``kernel name -> [seconds, calls]``, filled as the kernels run.
    """
    prev = getattr(_local, "lockstep", None)
    timer = _KernelTimer()
    _local.lockstep = timer
    try:
        yield timer.totals
    finally:
        _local.lockstep = prev


def local_devices(n: int | None = None) -> list:
    """The first ``n`` local devices (all when ``None``); raises ``ValueError`` if fewer exist."""
    devs = jax.local_devices()
    if n is None:
        return devs
    if n < 1 or n > len(devs):
        raise ValueError(
            f"--devices {n}: this process sees {len(devs)} device(s) ({devs[0].platform}); on the CPU, "
            f"set XLA_FLAGS=--xla_force_host_platform_device_count={n} before starting"
        )
    return devs[:n]
