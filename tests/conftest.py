import os
import tempfile

import jax

import contactjax  # noqa: F401  (enables float64)

jax.config.update("jax_enable_x64", True)

# Compiled programs go to a private on-disk cache for the whole run, written by this
# process and read by the subprocesses and notebook kernels the tests start (they get
# the folder through CONTACTJAX_CACHE_DIR, which the CLI reads), so a program the suite
# compiled once is not compiled again in a child process.
_CACHE = os.environ.setdefault("CONTACTJAX_CACHE_DIR", tempfile.mkdtemp(prefix="contactjax-test-cache-"))
if _CACHE.strip().lower() not in ("", "0", "off", "none", "false"):
    jax.config.update("jax_compilation_cache_dir", _CACHE)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
