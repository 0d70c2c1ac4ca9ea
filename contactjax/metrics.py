"""Accuracy of a segmentation and of property estimates against ground truth."""

from __future__ import annotations

import numpy as np


def transition_mask(true: np.ndarray, exclude: int = 3) -> np.ndarray:
    """True for samples more than ``exclude`` samples away from every true transition.

    A transition sits between samples ``k-1`` and ``k``; samples ``k-exclude .. k+exclude-1``
    (``exclude`` on each side) are left out of the accuracy.
    """
    true = np.asarray(true)
    keep = np.ones(true.shape[0], bool)
    for k in np.flatnonzero(np.diff(true) != 0) + 1:
        keep[max(0, k - exclude) : k + exclude] = False
    return keep


def frame_accuracy(true, est, exclude: int = 3) -> float:
    """Fraction of samples labelled correctly, transitions' neighbourhoods excluded."""
    true, est = np.asarray(true), np.asarray(est)
    keep = transition_mask(true, exclude)
    if not keep.any():
        return float("nan")
    return float(np.mean(true[keep] == est[keep]))


def segments(states) -> list[tuple[int, int, int]]:
    """Runs of equal labels as ``(state, start, stop)`` with ``stop`` exclusive."""
    s = np.asarray(states)
    if s.shape[0] == 0:
        return []
    cuts = np.flatnonzero(np.diff(s) != 0) + 1
    starts = np.concatenate([[0], cuts])
    stops = np.concatenate([cuts, [s.shape[0]]])
    return [(int(s[a]), int(a), int(b)) for a, b in zip(starts, stops)]


def segments_found(true, est, min_overlap: float = 0.5) -> list[bool]:
    """For each true segment: did the estimate give its state to at least ``min_overlap`` of it?"""
    est = np.asarray(est)
    return [bool(np.mean(est[a:b] == st) >= min_overlap) for st, a, b in segments(true)]


def property_errors(props: dict, truth: dict) -> dict:
    """Errors of estimated properties: relative for radii/length, metres for the centre, degrees for the axis."""
    out = {}
    for k in ("peg_radius", "peg_length", "hole_radius"):
        if props.get(k) is not None and truth.get(k):
            out[k + "_rel"] = abs(props[k] - truth[k]) / truth[k]
        else:
            out[k + "_rel"] = float("nan")
    if props.get("hole_center") is not None:
        out["hole_center_m"] = float(np.linalg.norm(np.subtract(props["hole_center"], truth["hole_center"])))
    else:
        out["hole_center_m"] = float("nan")
    if props.get("hole_axis") is not None:
        a = np.asarray(props["hole_axis"], float)
        b = np.asarray(truth["hole_axis"], float)
        cosang = np.clip(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)), -1.0, 1.0)
        out["hole_axis_deg"] = float(np.degrees(np.arccos(cosang)))
    else:
        out["hole_axis_deg"] = float("nan")
    return out
