"""contactjax.mappings: the process's memory mappings, and dropping compiled programs.

Reference: the kernel's own count (lines of /proc/self/maps) before and after compiling
programs that nothing else in the suite compiles.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import pytest

from contactjax import mappings

pytestmark = pytest.mark.skipif(mappings.map_count() is None, reason="needs /proc (Linux)")


def _compile_distinct_programs(n: int, offset: float) -> None:
    for i in range(n):
        f = jax.jit(lambda x, c=offset + i: jnp.sin(x) * c + jnp.cos(x) ** 2)
        f(jnp.ones(7 + i)).block_until_ready()  # a new shape: a new program each time


def test_compiled_programs_hold_mappings_and_release_drops_them():
    mappings.release_compiled_programs(limit=0)
    before = mappings.map_count()
    _compile_distinct_programs(150, 0.5)
    grown = mappings.map_count()
    assert grown - before >= 150, (before, grown)  # at least one mapping per program
    assert mappings.release_compiled_programs(limit=grown + 10_000) is False  # under the limit
    assert mappings.map_count() >= grown - 20  # nothing was dropped
    assert mappings.release_compiled_programs(limit=before) is True
    after = mappings.map_count()
    assert after - before < 0.2 * (grown - before), (before, grown, after)


def test_default_limit_is_half_the_kernel_cap(monkeypatch):
    cap = mappings.max_map_count()
    assert cap >= 1000
    calls = []
    monkeypatch.setattr(jax, "clear_caches", lambda: calls.append(1))
    monkeypatch.setattr(mappings, "map_count", lambda: int(cap * mappings.SHARE))
    assert mappings.release_compiled_programs() is False and not calls
    monkeypatch.setattr(mappings, "map_count", lambda: int(cap * mappings.SHARE) + 1)
    assert mappings.release_compiled_programs() is True and calls == [1]


def test_no_proc_means_nothing_to_release(monkeypatch):
    monkeypatch.setattr(mappings, "map_count", lambda: None)
    assert mappings.release_compiled_programs(limit=0) is False
