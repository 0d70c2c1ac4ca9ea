"""Keep a long-running process under Linux's cap on memory mappings.

Every program XLA compiles for the CPU keeps about three memory mappings (its JIT code
and data) for as long as one of JAX's caches holds it. Linux caps a process at
``vm.max_map_count`` mappings (65,530 by default). Past the cap an ``mmap`` inside
LLVM's JIT fails during compilation, and the process dies with SIGSEGV in
``backend_compile_and_load`` rather than with an error. One trial length bucket of the
pipeline costs about 2,700 mappings (the first about 8,000), so a batch spanning some
25 buckets (10 s to 5 min at 25 Hz, 256-sample buckets) would reach the cap; so did the
default test suite, which compiles thousands of programs in one process.

`release_compiled_programs` drops JAX's compile caches once the process holds more than
a share of the cap; what is needed later compiles again.
"""

from __future__ import annotations

import gc

#: Share of ``vm.max_map_count`` above which `release_compiled_programs` clears caches.
SHARE = 0.5

#: Linux's default ``vm.max_map_count``, used when the setting cannot be read.
DEFAULT_MAX_MAP_COUNT = 65_530


def map_count() -> int | None:
    """Memory mappings this process holds now (lines of ``/proc/self/maps``); ``None``
    where there is no ``/proc`` (not Linux: no such cap to stay under)."""
    try:
        with open("/proc/self/maps", "rb") as f:
            return sum(1 for _ in f)
    except OSError:
        return None


def max_map_count() -> int:
    """The kernel's cap on mappings per process (``/proc/sys/vm/max_map_count``)."""
    try:
        with open("/proc/sys/vm/max_map_count") as f:
            return int(f.read().strip())
    except (OSError, ValueError):
        return DEFAULT_MAX_MAP_COUNT


def release_compiled_programs(limit: int | None = None) -> bool:
    """Clear JAX's caches of compiled programs if this process holds more than ``limit``
    memory mappings (default: `SHARE` of `max_map_count`).

    Call it between independent pieces of work (a finished length bucket, a test), never
    inside a traced function. **Returns** whether the caches were cleared.
    """
    n = map_count()
    if n is None:
        return False
    if limit is None:
        limit = int(SHARE * max_map_count())
    if n <= limit:
        return False
    import jax

    jax.clear_caches()
    gc.collect()
    return True
