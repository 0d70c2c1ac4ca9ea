"""Tests of contactjax.metrics on hand-built label arrays with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from contactjax.metrics import (
    frame_accuracy,
    property_errors,
    segments,
    segments_found,
    transition_mask,
)

# --------------------------------------------------------------------------- transition_mask


def test_transition_mask_excludes_three_samples_each_side():
    true = np.array([1] * 10 + [2] * 10)  # transition between samples 9 and 10
    keep = transition_mask(true)
    expected = np.ones(20, bool)
    expected[[7, 8, 9, 10, 11, 12]] = False  # 3 before (7, 8, 9), 3 after (10, 11, 12)
    np.testing.assert_array_equal(keep, expected)


def test_transition_mask_several_transitions_and_edges():
    # transitions at k = 1 (near the start), k = 8 and k = 10 (overlapping zones), k = 19 (near the end)
    true = np.array([1] + [2] * 7 + [3] * 2 + [4] * 9 + [1])
    assert true.shape == (20,)
    keep = transition_mask(true)
    excluded = set()
    for k in (1, 8, 10, 19):
        excluded |= {i for i in range(k - 3, k + 3) if 0 <= i < 20}
    expected = np.array([i not in excluded for i in range(20)])
    np.testing.assert_array_equal(keep, expected)
    # only samples 4 and 13..15 survive
    assert np.flatnonzero(keep).tolist() == [4, 13, 14, 15]


def test_transition_mask_custom_exclude_and_constant():
    true = np.array([3] * 6 + [4] * 6)
    np.testing.assert_array_equal(np.flatnonzero(~transition_mask(true, exclude=1)), [5, 6])
    np.testing.assert_array_equal(np.flatnonzero(~transition_mask(true, exclude=0)), [])
    assert transition_mask(np.full(7, 2)).all()


# --------------------------------------------------------------------------- frame_accuracy


def test_frame_accuracy_ignores_errors_inside_the_excluded_zone():
    true = np.array([1] * 10 + [2] * 10)
    est = true.copy()
    est[7:13] = 4  # every excluded sample wrong
    assert frame_accuracy(true, est) == 1.0


@pytest.mark.parametrize("wrong", [6, 13, 0, 19])
def test_frame_accuracy_counts_errors_just_outside_the_zone(wrong):
    true = np.array([1] * 10 + [2] * 10)
    est = true.copy()
    est[7:13] = 4  # ignored
    est[wrong] = 3  # counted: 14 samples are kept, one of them wrong
    assert frame_accuracy(true, est) == pytest.approx(13 / 14, abs=1e-12)


def test_frame_accuracy_known_fraction_without_transitions():
    true = np.full(8, 4)
    est = np.array([4, 4, 1, 4, 4, 2, 4, 4])
    assert frame_accuracy(true, est) == pytest.approx(6 / 8, abs=1e-12)
    assert frame_accuracy(list(true), list(est)) == pytest.approx(0.75, abs=1e-12)


def test_frame_accuracy_with_several_transitions():
    true = np.array([1] * 10 + [2] * 10 + [3] * 10 + [4] * 10 + [1] * 10)
    est = np.roll(true, 2)  # estimate lags by 2 samples: all errors fall in the excluded zones
    assert frame_accuracy(true, est) == 1.0
    est = np.roll(true, 4)  # lag of 4: one wrong kept sample after each of the 4 transitions
    kept = 50 - 4 * 6
    assert frame_accuracy(true, est) == pytest.approx((kept - 4) / kept, abs=1e-12)
    assert frame_accuracy(true, np.full(50, 1)) == pytest.approx(
        np.mean(true[transition_mask(true)] == 1), abs=1e-12
    )


def test_frame_accuracy_nan_when_everything_is_excluded():
    assert math.isnan(frame_accuracy(np.array([1, 2, 1, 2]), np.array([1, 2, 1, 2])))


# --------------------------------------------------------------------------- segments


def test_segments_hand_built():
    s = np.array([1, 1, 2, 2, 2, 4, 1])
    assert segments(s) == [(1, 0, 2), (2, 2, 5), (4, 5, 6), (1, 6, 7)]
    assert segments([3]) == [(3, 0, 1)]
    assert segments(np.full(5, 2)) == [(2, 0, 5)]
    assert segments([1, 2, 1, 2]) == [(1, 0, 1), (2, 1, 2), (1, 2, 3), (2, 3, 4)]


def test_segments_cover_the_array_with_plain_ints():
    rng = np.random.default_rng(0)
    s = np.repeat(rng.integers(1, 5, size=30), rng.integers(1, 6, size=30))
    segs = segments(s)
    assert segs[0][1] == 0 and segs[-1][2] == s.shape[0]
    for (st, a, b), nxt in zip(segs, segs[1:] + [None]):
        assert all(type(v) is int for v in (st, a, b))
        assert a < b and np.all(s[a:b] == st)
        if nxt is not None:
            assert nxt[1] == b and nxt[0] != st


def test_segments_of_an_empty_array_is_empty():
    assert segments(np.array([], dtype=int)) == []


# --------------------------------------------------------------------------- segments_found


def test_segments_found_hand_built():
    true = np.array([1] * 4 + [2] * 4 + [3] * 4 + [4] * 4)
    est = np.array([1] * 4 + [2, 2, 1, 1] + [1] * 4 + [4, 4, 4, 3])
    assert segments_found(true, est) == [True, True, False, True]  # half of segment 2 counts
    assert segments_found(true, est, min_overlap=0.6) == [True, False, False, True]
    assert segments_found(true, true) == [True] * 4
    # returning to a state is a new segment with its own verdict
    true2 = np.array([1, 1, 2, 2, 1, 1])
    assert segments_found(true2, np.array([1, 1, 2, 2, 2, 2])) == [True, True, False]


# --------------------------------------------------------------------------- property_errors

TRUTH = {
    "peg_radius": 0.008,
    "peg_length": 0.1,
    "hole_radius": 0.0082,
    "hole_center": [0.4, -0.1, 0.2],
    "hole_axis": [0.0, 0.0, 1.0],
}
KEYS = {"peg_radius_rel", "peg_length_rel", "hole_radius_rel", "hole_center_m", "hole_axis_deg"}


def test_property_errors_known_values():
    ang = np.radians(2.0)
    props = {
        "peg_radius": 0.0088,  # +10 %
        "peg_length": 0.095,  # -5 % (relative errors are magnitudes)
        "hole_radius": 0.0082,
        "hole_center": [0.403, -0.096, 0.2],  # 3-4-5 triangle: 5 mm
        "hole_axis": [0.0, 2.0 * np.sin(ang), 2.0 * np.cos(ang)],  # 2 deg, not unit length
    }
    e = property_errors(props, TRUTH)
    assert set(e) == KEYS
    assert e["peg_radius_rel"] == pytest.approx(0.1, rel=1e-9)
    assert e["peg_length_rel"] == pytest.approx(0.05, rel=1e-9)
    assert e["hole_radius_rel"] == pytest.approx(0.0, abs=1e-12)
    assert e["hole_center_m"] == pytest.approx(0.005, rel=1e-9)
    assert e["hole_axis_deg"] == pytest.approx(2.0, rel=1e-6)


def test_property_errors_flipped_axis_is_180_degrees():
    props = dict(TRUTH, hole_axis=[0.0, 0.0, -1.0])
    assert property_errors(props, TRUTH)["hole_axis_deg"] == pytest.approx(180.0, abs=1e-9)


def test_property_errors_exact_estimate_is_zero():
    e = property_errors(dict(TRUTH), TRUTH)
    for k in KEYS:
        assert e[k] == pytest.approx(0.0, abs=1e-9), k


def test_property_errors_none_gives_nan():
    props = {k: None for k in TRUTH}
    e = property_errors(props, TRUTH)
    assert set(e) == KEYS
    assert all(math.isnan(v) for v in e.values())
    # only the unobservable ones are nan
    e = property_errors(dict(TRUTH, hole_radius=None, hole_center=None), TRUTH)
    assert math.isnan(e["hole_radius_rel"]) and math.isnan(e["hole_center_m"])
    assert e["peg_radius_rel"] == 0.0 and e["hole_axis_deg"] == pytest.approx(0.0, abs=1e-9)
