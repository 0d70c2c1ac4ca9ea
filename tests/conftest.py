import os
import shutil
import tempfile

# XLA's CPU runtime has been seen to wedge (a computation's result never arrives) while
# materialising vmapped window-fit results when Eigen runs multi-threaded; a known
# upstream problem with vmapped graphs. Single-threaded Eigen avoids it; set before JAX
# starts (subprocesses and notebook kernels inherit it).
if "xla_cpu_multi_thread_eigen" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false").strip()
# Most of the suite's time on a 2-core machine is XLA compiling pipeline programs (~3 min
# of CPU for each new trial length on a slow day). LLVM's -O1 instead of -O2 compiles them
# ~20 % faster and runs them as fast (one simulated trial, 1,226 samples: 143 s against
# 179 s, then 1.1 s against 1.0 s per analysis); same states, properties within 1e-10 m
# and 3e-9 in the axis, far inside every test's tolerance.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ["XLA_FLAGS"] + " --xla_backend_optimization_level=1").strip()
# One on-disk JAX compile cache for the whole run, shared by the pytest-xdist workers,
# the CLI subprocesses and notebook kernels the tests start (all inherit the variables),
# and by later tests after _bounded_compile_caches drops the in-memory caches: on a
# 2-core machine most of the suite's time is XLA compiling the same pipeline programs
# again in every process. The controller (or a plain pytest process) makes the folder
# and removes it at the end. JAX writes entries in place, so a reader can meet one that
# is still being written (or that the SIGKILL test cut short); JAX then warns and
# compiles instead, so such an entry costs time, never a result.
_OWN_CACHE = "JAX_COMPILATION_CACHE_DIR" not in os.environ
if _OWN_CACHE:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="contactjax-test-cache-")
    # every program, however quick to compile: a CLI subprocess or notebook kernel that
    # analyses trials another process already did then compiles nothing (a warm two-trial
    # `contactjax batch`: 49 s against 55 s with the 0.2 s default, most of it tracing)
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
# the CLI's own cache option stays off (JAX_COMPILATION_CACHE_DIR above takes precedence)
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


def pytest_collection_modifyitems(config, items):
    """``--dist loadgroup`` (addopts): every test file is one group, sent whole to one worker as
    ``--dist loadfile`` would, unless its tests name a group of their own
    (``@pytest.mark.xdist_group``): tests that analyse the same trials share a worker, so
    the second compiles nothing (test_cli and test_taskfile's task-file equality)."""
    for item in items:
        if item.get_closest_marker("xdist_group") is None:
            item.add_marker(pytest.mark.xdist_group(item.nodeid.split("::")[0]))


def pytest_sessionfinish(session, exitstatus):
    # xdist workers inherit the folder from the controller; only its maker removes it
    if _OWN_CACHE and not hasattr(session.config, "workerinput"):
        shutil.rmtree(os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)
