"""End-to-end tests of contactjax.segment.analyze against simulator ground truth.

Every analysis is computed once per session (``_analysis`` is cached) and shared
between the tests that inspect it. The default run does 8 analyses, most of
them of trials whose analysis-rate length falls in one padding bucket (so one
compiled program serves them); heavier sweeps are marked ``slow``.

Accuracy bounds are deliberately loose (a working estimator passes them with a
wide margin, a broken one cannot); the strict acceptance figures are measured
elsewhere.
"""

from __future__ import annotations

import functools
import json
import math
import os
import re

import numpy as np
import pytest

from contactjax.io import make_trial
from contactjax.metrics import frame_accuracy, property_errors, segments
from contactjax.results import Result
from contactjax.segment import AnalysisConfig, AnalysisError, analyze
from contactjax.simulate import SimConfig, simulate_many, simulate_trial

PROP_KEYS = ("peg_radius", "peg_length", "hole_radius", "hole_center", "hole_axis")

#: the likely sequence 1 2 3 4 1, medium noise, 100 Hz, fixed contact point
LIKELY_SEEDS = (0, 1)
UNEXPECTED_A = (1, 3, 4, 1, 2, 3, 4, 1)
UNEXPECTED_B = (1, 4, 3, 4, 1, 2, 3, 4, 1)
#: shorter segments for the 8-segment trials, so they last ~12-14 s like the others
SHORT = {"free_duration": (1.0, 1.5), "contact_duration": (1.5, 2.0)}


def _simulate(seed: int, rate: float = 100.0, sequence="likely", **kw):
    cfg = SimConfig.preset("medium", rate=rate, sequence=sequence, contact_point="fixed", **kw)
    return simulate_trial(np.random.default_rng(seed), cfg, name=f"sim_s{seed}_r{rate:g}")


def _build(case: tuple):
    kind, seed, *rest = case
    if kind == "likely":
        (rate,) = rest
        return _simulate(seed, rate)
    if kind == "unexpected":
        (seq,) = rest
        return _simulate(seed, 100.0, list(seq), **SHORT)
    if kind == "free":
        # the peg never leaves free space (~13.5 s at 100 Hz)
        return _simulate(seed, 100.0, [1], free_duration=(13.0, 14.0))
    raise ValueError(case)


@functools.lru_cache(maxsize=None)
def _analysis(case: tuple, preset: str = "flexible"):
    trial = _build(case)
    return trial, analyze(trial, AnalysisConfig(preset=preset))


def _likely(seed=0, rate=100.0, preset="flexible"):
    return _analysis(("likely", seed, float(rate)), preset)


def _run_sequence(states) -> list[int]:
    return [s for s, *_ in segments(states)]


def _is_subsequence(needle, hay) -> bool:
    it = iter(hay)
    return all(any(x == y for y in it) for x in needle)


def _summary(trial, res) -> str:
    errs = property_errors(res.properties, trial.truth)
    return (
        f"{trial.name}: accuracy {frame_accuracy(trial.state, res.states):.4f}, "
        f"runs {_run_sequence(res.states)} (true {trial.truth['sequence']}), "
        + ", ".join(f"{k} {v:.4g}" for k, v in errs.items())
        + f", warning {res.diagnostics.get('warning')!r}"
    )


def _strict_json(text: str):
    """json.loads that refuses NaN / Infinity (not valid JSON)."""

    def bad(c):
        raise ValueError(f"non-standard JSON constant {c}")

    return json.loads(text, parse_constant=bad)


def _assert_contract(d: dict, n_samples: int):
    """The public result contract on a JSON-decoded result."""
    assert isinstance(d, dict)
    assert "states" in d and "properties" in d
    states = d["states"]
    assert isinstance(states, list) and len(states) == n_samples
    assert all(type(s) is int and 1 <= s <= 4 for s in states)
    props = d["properties"]
    assert set(PROP_KEYS) <= set(props)
    for k in ("peg_radius", "peg_length", "hole_radius"):
        v = props[k]
        assert v is None or (isinstance(v, float) and math.isfinite(v) and v > 0), (k, v)
    for k in ("hole_center", "hole_axis"):
        v = props[k]
        assert v is None or (
            isinstance(v, list) and len(v) == 3 and all(isinstance(x, float) and math.isfinite(x) for x in v)
        ), (k, v)
    if props["hole_axis"] is not None:
        assert np.linalg.norm(props["hole_axis"]) == pytest.approx(1.0, abs=1e-6)


def _walk_floats(obj, path="$"):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _walk_floats(v, f"{path}.{k}")
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            yield from _walk_floats(v, f"{path}[{i}]")
    elif isinstance(obj, (float, np.floating)):
        yield path, float(obj)
    elif isinstance(obj, np.ndarray):
        for i, v in enumerate(obj.ravel().tolist()):
            yield from _walk_floats(v, f"{path}[{i}]")


# --------------------------------------------------------------------------- result contract


def test_states_per_sample_in_1_to_4():
    trial, res = _likely(0)
    assert isinstance(res, Result)
    states = np.asarray(res.states)
    assert states.shape == (trial.n_samples,)
    assert np.issubdtype(states.dtype, np.integer)
    assert set(np.unique(states).tolist()) <= {1, 2, 3, 4}
    assert res.name == trial.name


def test_json_round_trip_follows_the_contract():
    trial, res = _likely(0)
    d = _strict_json(res.to_json())
    _assert_contract(d, trial.n_samples)
    assert d["states"] == [int(s) for s in res.states]
    # a trial that touches everything has every property observable
    for k in PROP_KEYS:
        assert d["properties"][k] is not None, k
    assert d["properties"]["hole_axis"] == pytest.approx(list(res.properties["hole_axis"]), abs=1e-12)
    assert d["properties"]["peg_length"] == pytest.approx(res.properties["peg_length"], rel=1e-12)
    # the dict form is the same object json.loads gives back
    assert _strict_json(json.dumps(res.to_dict())) == d


def test_save_writes_valid_json_atomically(tmp_path):
    trial, res = _likely(0)
    out = tmp_path / "res.json"
    out.write_text("stale")  # an existing file is replaced whole
    ret = res.save(out)
    assert os.fspath(ret) == os.fspath(out)
    d = _strict_json(out.read_text(encoding="utf-8"))
    _assert_contract(d, trial.n_samples)
    assert d["states"] == [int(s) for s in res.states]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["res.json"]  # no temp files left
    res.save(tmp_path / "second.json")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["res.json", "second.json"]


def test_per_pass_segmentations_have_the_trial_length():
    trial, res = _likely(0)
    assert "hmm1" in res.passes and "hmm2" in res.passes
    for name, seg in res.passes.items():
        seg = np.asarray(seg)
        assert seg.shape == (trial.n_samples,), name
        allowed = {0, 2} if name == "hmm1" else {1, 2, 3, 4}
        assert set(np.unique(seg).tolist()) <= allowed, name
    d = _strict_json(res.to_json())
    for name, seg in d["passes"].items():
        assert len(seg) == trial.n_samples, name


# --------------------------------------------------------------------------- accuracy vs truth


@pytest.mark.parametrize("seed", LIKELY_SEEDS)
def test_accuracy_on_the_likely_sequence(seed):
    trial, res = _likely(seed)
    assert trial.truth["sequence"] == [1, 2, 3, 4, 1]
    _assert_likely_sequence_recovered(trial, res)


def _assert_likely_sequence_recovered(trial, res):
    """The default run's bounds against the simulator's truth (likely sequence 1 2 3 4 1)."""
    msg = _summary(trial, res)
    assert frame_accuracy(trial.state, res.states) >= 0.95, msg
    assert _is_subsequence([1, 2, 3, 4], _run_sequence(res.states)), msg
    errs = property_errors(res.properties, trial.truth)
    assert errs["peg_length_rel"] <= 0.05, msg
    assert errs["hole_axis_deg"] <= 1.5, msg
    assert errs["hole_center_m"] <= 2e-3, msg


# slow: each rate is its own compiled pipeline (~3 min of CPU on a slow CI machine);
# benchmarks/bench_accuracy.py draws its trials' rates from 25..1000 Hz and reports each
@pytest.mark.slow
@pytest.mark.parametrize("rate", [25.0, 500.0])
def test_accuracy_does_not_depend_on_the_sampling_rate(rate):
    trial, res = _likely(0, rate)
    ref, _ = _likely(0, 100.0)
    # same seed: same geometry and sequence, only the sampling differs
    assert trial.truth["peg_length"] == ref.truth["peg_length"]
    assert trial.truth["sequence"] == ref.truth["sequence"]
    assert trial.rate == pytest.approx(rate)
    assert res.states.shape == (trial.n_samples,)
    assert frame_accuracy(trial.state, res.states) >= 0.93, _summary(trial, res)


# --------------------------------------------------------------------------- rigid vs flexible


def test_flexible_beats_rigid_on_an_unexpected_sequence():
    trial, flex = _analysis(("unexpected", 0, UNEXPECTED_A), "flexible")
    _, rigid = _analysis(("unexpected", 0, UNEXPECTED_A), "rigid")
    assert trial.truth["sequence"] == list(UNEXPECTED_A)
    a_flex = frame_accuracy(trial.state, flex.states)
    a_rigid = frame_accuracy(trial.state, rigid.states)
    msg = f"flexible: {_summary(trial, flex)}\nrigid: {_summary(trial, rigid)}"
    _assert_rigid_missegments(trial, flex, rigid, a_flex, a_rigid, msg)


def _assert_rigid_missegments(trial, flex, rigid, a_flex, a_rigid, msg):
    """The paper's Fig. 6: the rigid HMM (only 1->2->3->4->1) cannot follow an unexpected
    sequence and reports segments that never happened; the flexible one recovers it.
    (Our rigid HMM's detours last the minimum state duration, so its frame accuracy
    drops by a few per cent, not by the paper's margin.)"""
    truth_runs = _run_sequence(trial.state)
    assert a_flex >= 0.9, msg
    assert _run_sequence(flex.states) == truth_runs, msg
    assert _run_sequence(rigid.states) != truth_runs, msg
    assert a_flex >= a_rigid, msg


def test_flexible_recovers_the_unexpected_sequence():
    trial, flex = _analysis(("unexpected", 0, UNEXPECTED_A), "flexible")
    assert _run_sequence(flex.states) == list(UNEXPECTED_A), _summary(trial, flex)


def test_both_presets_work_on_the_likely_sequence():
    trial, flex = _likely(0, preset="flexible")
    _, rigid = _likely(0, preset="rigid")
    assert frame_accuracy(trial.state, flex.states) >= 0.9, _summary(trial, flex)
    assert frame_accuracy(trial.state, rigid.states) >= 0.9, _summary(trial, rigid)
    assert rigid.config["preset"] == "rigid" and flex.config["preset"] == "flexible"


def test_a_late_face_contact_is_not_mistaken_for_a_plane_through_the_tilted_entry():
    """The known failure mode of a short or late face contact: ``simulate_many(10, 1)``'s
    trial 9 (medium noise, 117 Hz, 1 4 1 3 1 3 4 2 1) touches the face only at its end, for
    1.8 s, while its 4.6 s of tilted entry fit a plane 37 deg off the face with a 19 mm peg.
    Pass 1 ranked that plane first and took it (37 % of the frames right). Comparing the
    pooled fits of the best-ranked planes rules it out: the in-hole samples lean 30-37 deg
    from its normal, and a peg in a hole is aligned with it to within a few degrees."""
    trial = simulate_many(10, 1, noise="medium")[9]
    assert trial.truth["sequence"] == [1, 4, 1, 3, 1, 3, 4, 2, 1]
    res = analyze(trial)
    msg = _summary(trial, res)
    assert frame_accuracy(trial.state, res.states) >= 0.9, msg
    errs = property_errors(res.properties, trial.truth)
    assert errs["peg_radius_rel"] <= 0.1, msg
    assert errs["hole_axis_deg"] <= 1.5, msg


# --------------------------------------------------------------------------- degenerate trials


def test_trial_that_never_touches_is_all_free_without_nan():
    trial, res = _analysis(("free", 0))
    assert set(trial.state.tolist()) == {1}
    assert res.states.shape == (trial.n_samples,)
    n_free = int(np.sum(res.states == 1))
    assert n_free == trial.n_samples, (
        f"{n_free}/{trial.n_samples} samples free; runs {_run_sequence(res.states)}; "
        f"properties {res.properties}"
    )
    d = res.to_dict()
    bad = [(p, v) for p, v in _walk_floats(d) if not math.isfinite(v)]
    assert not bad, bad[:5]
    _assert_contract(_strict_json(res.to_json()), trial.n_samples)


@pytest.mark.parametrize("source", [None, "recordings/tiny_trial.npz"])
def test_trial_shorter_than_one_window_raises_naming_it(source):
    full = _simulate(0)
    k = 20  # 0.19 s at 100 Hz, window is 0.5 s
    trial = make_trial(
        full.t[:k], full.position[:k], full.quaternion[:k], full.state[:k], name="tiny_trial", source=source
    )
    with pytest.raises(AnalysisError) as exc:
        analyze(trial, AnalysisConfig())
    assert (source or "tiny_trial") in str(exc.value)


def test_stride_of_two_samples_fits_every_other_window_and_keeps_accuracy():
    """``stride_s`` of two analysis samples (0.04 s at the 50 Hz analysis rate) against the
    simulator's truth (same bounds as the default run), and its per-sample window diagnostics
    against the default run's: each sample carries the face fit of the window centred on the
    nearest even sample."""
    trial, res1 = _likely(0)
    res2 = analyze(trial, AnalysisConfig(stride_s=0.04))
    assert res2.config["stride_s"] == 0.04 and res1.config["stride_s"] == 0.0
    _assert_likely_sequence_recovered(trial, res2)
    f1, f2 = (np.asarray(r.diagnostics["window_rms_face"]) for r in (res1, res2))
    n = f1.shape[0]
    # the nearest even sample, half-way ties to the even window index (np.rint): 0 0 2 4 4 4 6 8 ...
    nearest = np.minimum(2 * np.rint(np.arange(n) / 2).astype(int), (n - 1) // 2 * 2)
    assert list(nearest[:8]) == [0, 0, 2, 4, 4, 4, 6, 8]
    # the face fits do not depend on pass 1's outcome: each window is fitted from the same data
    np.testing.assert_allclose(f2, f1[nearest], rtol=1e-9, atol=0)
    assert not np.allclose(f2[1::2], f1[1::2], rtol=1e-9, atol=0)


@pytest.mark.parametrize("stride", [-0.02, float("nan"), True, 0.4])
def test_bad_stride_raises_naming_it(stride):
    """Not a finite number >= 0 (AnalysisConfig), or more than half a window for this trial
    (analyze: 0.4 s is 20 samples at the 50 Hz analysis rate, a 0.5 s window about 25)."""
    trial = _simulate(0)
    with pytest.raises(AnalysisError, match="stride_s") as exc:
        analyze(trial, AnalysisConfig(stride_s=stride))
    if stride == 0.4:
        assert re.search(r"20 samples between window centres, more than half a window \(1[23] samples of 2[57]",
                         str(exc.value)), str(exc.value)
        assert trial.name in str(exc.value)


# --------------------------------------------------------------------------- heavier sweeps


#: seeds whose frame accuracy is below 0.95 (0.947 and 0.762 at 100 Hz, the same at the
#: commit before the 2026-12-13 afternoon's speed work): known pipeline misses, kept strict so
#: a fix shows up as an XPASS
_KNOWN_MISSES = {
    4: "accuracy 0.947: 76 of 269 inserted samples labelled tilted entry (insertion found late)",
    5: "accuracy 0.762: 287 of 313 tilted-entry samples labelled inserted",
}


@pytest.mark.slow
@pytest.mark.parametrize(
    "seed",
    [
        pytest.param(s, marks=pytest.mark.xfail(strict=True, reason=_KNOWN_MISSES[s])) if s in _KNOWN_MISSES else s
        for s in range(2, 10)
    ],
)
def test_accuracy_on_the_likely_sequence_more_seeds(seed):
    test_accuracy_on_the_likely_sequence(seed)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2])
@pytest.mark.parametrize("rate", [25.0, 500.0])
def test_rate_more_seeds(seed, rate):
    trial, res = _likely(seed, rate)
    assert frame_accuracy(trial.state, res.states) >= 0.93, _summary(trial, res)


@pytest.mark.slow
@pytest.mark.parametrize("seq", [UNEXPECTED_A, UNEXPECTED_B])
@pytest.mark.parametrize("seed", [1, 2])
def test_flexible_beats_rigid_more_cases(seq, seed):
    trial, flex = _analysis(("unexpected", seed, seq), "flexible")
    _, rigid = _analysis(("unexpected", seed, seq), "rigid")
    a_flex = frame_accuracy(trial.state, flex.states)
    a_rigid = frame_accuracy(trial.state, rigid.states)
    msg = f"flexible: {_summary(trial, flex)}\nrigid: {_summary(trial, rigid)}"
    _assert_rigid_missegments(trial, flex, rigid, a_flex, a_rigid, msg)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2])
def test_never_touching_more_seeds(seed):
    trial, res = _analysis(("free", seed))
    assert np.all(res.states == 1), _run_sequence(res.states)


@pytest.mark.slow
def test_trial_of_just_over_one_window_is_analysed():
    full = _simulate(0)
    k = 60  # 0.6 s at 100 Hz: longer than one 0.5 s window
    trial = make_trial(full.t[:k], full.position[:k], full.quaternion[:k], full.state[:k], name="short")
    res = analyze(trial, AnalysisConfig())
    _assert_contract(_strict_json(res.to_json()), k)
