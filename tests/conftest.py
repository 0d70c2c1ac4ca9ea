import os

# XLA's CPU runtime has been seen to wedge (a computation's result never arrives) while
# materialising vmapped window-fit results when Eigen runs multi-threaded; a known
# upstream problem with vmapped graphs. Single-threaded Eigen avoids it; set before JAX
# starts (subprocesses and notebook kernels inherit it).
if "xla_cpu_multi_thread_eigen" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false").strip()
# no on-disk compile cache in tests: JAX writes its entries in place, and the SIGKILL test
# kills a process that may be writing one
os.environ.setdefault("CONTACTJAX_CACHE_DIR", "off")

import jax  # noqa: E402

import contactjax  # noqa: E402, F401  (enables float64)

jax.config.update("jax_enable_x64", True)

import pytest  # noqa: E402

from contactjax.mappings import release_compiled_programs  # noqa: E402


@pytest.fixture(autouse=True)
def _bounded_compile_caches():
    """The default suite compiles thousands of programs in one process; past Linux's cap
    on memory mappings (vm.max_map_count) XLA's CPU compiler dies with SIGSEGV (CI, stop
    10: test 573 of 577). Drop the compile caches after a test once half the cap is used;
    later tests recompile what they need (contactjax.mappings)."""
    yield
    release_compiled_programs()
