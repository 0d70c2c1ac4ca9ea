import jax

import contactjax  # noqa: F401  (enables float64)

jax.config.update("jax_enable_x64", True)

import os  # noqa: E402
import tempfile  # noqa: E402

# the CLI keeps compiled programs on disk; in tests use a private folder (shared with
# the subprocesses the tests start, so they skip compiles the suite already paid for)
os.environ.setdefault("CONTACTJAX_CACHE_DIR", tempfile.mkdtemp(prefix="contactjax-test-cache-"))
