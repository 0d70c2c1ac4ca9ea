"""Numerical configuration applied when contactjax is imported.

contactjax works in float64 on the CPU (penetration distances are ~1e-5 m on
positions of ~1 m, so float32 loses most of the signal). Set the environment
variable ``CONTACTJAX_X64=0`` before import to leave JAX's default alone.
"""

import os

import jax

if os.environ.get("CONTACTJAX_X64", "1") != "0":
    jax.config.update("jax_enable_x64", True)
