"""numpy's BLAS runs on one thread during an analysis (contactjax.blas), and the user's
setting is back afterwards."""

from __future__ import annotations

import numpy as np
import pytest
from threadpoolctl import ThreadpoolController, threadpool_info

from contactjax import segment
from contactjax.blas import single_threaded_blas
from contactjax.io import make_trial


def _blas_threads():
    return [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]


@pytest.fixture
def two_blas_threads():
    """BLAS on two threads around the test (whatever this machine's default), so that one
    thread inside is the limit's doing."""
    ctl = ThreadpoolController()
    if not ctl.select(user_api="blas").lib_controllers:
        pytest.skip("numpy has no BLAS that threadpoolctl controls")
    with ctl.limit(limits=2, user_api="blas"):
        assert set(_blas_threads()) == {2}
        yield


def test_single_threaded_blas_limits_and_restores(two_blas_threads):
    with single_threaded_blas():
        assert set(_blas_threads()) == {1}
        with single_threaded_blas():  # nested, as lock-step trial threads inside run_batch
            assert set(_blas_threads()) == {1}
        assert set(_blas_threads()) == {1}
    assert set(_blas_threads()) == {2}


def test_analyze_runs_with_one_blas_thread(two_blas_threads, monkeypatch):
    seen = []
    prepare = segment.prepare_poses

    def spy(*args, **kwargs):
        seen.append(_blas_threads())
        return prepare(*args, **kwargs)

    monkeypatch.setattr(segment, "prepare_poses", spy)
    t = np.arange(5) * 0.04
    q = np.tile([1.0, 0.0, 0.0, 0.0], (5, 1))
    tr = make_trial(t, np.zeros((5, 3)), q, name="short")
    with pytest.raises(segment.AnalysisError, match="too short"):  # stops before any compile
        segment.analyze(tr)
    assert seen and set(seen[0]) == {1}
    assert set(_blas_threads()) == {2}  # restored, also when the analysis raised


def test_the_library_scan_is_cached_and_restores_the_current_setting(monkeypatch):
    """The controller (a scan of the process's libraries) is made once, again only after an
    import, and restores the thread counts in force when a block starts, not those of when
    it was made."""
    import sys
    import types

    from contactjax.blas import _blas_controller

    ctl = ThreadpoolController()
    if not ctl.select(user_api="blas").lib_controllers:
        pytest.skip("numpy has no BLAS that threadpoolctl controls")
    first = _blas_controller()
    assert _blas_controller() is first
    monkeypatch.setitem(sys.modules, "_contactjax_test_new_module", types.ModuleType("x"))
    second = _blas_controller()
    assert second is not first and _blas_controller() is second
    with ctl.limit(limits=3, user_api="blas"):
        with single_threaded_blas():
            assert set(_blas_threads()) == {1}
        assert set(_blas_threads()) == {3}
