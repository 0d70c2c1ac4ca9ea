"""Evaluate the estimator against simulator ground truth (used by the demo and benchmarks)."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .io import Trial
from .metrics import frame_accuracy, property_errors, segments, segments_found
from .segment import AnalysisConfig, analyze


@dataclass
class TrialScore:
    name: str
    sequence: str
    rate: float
    accuracy: float
    segments_found: float
    all_found: bool
    errors: dict
    seconds: float


def score_trial(trial: Trial, result) -> TrialScore:
    """Frame accuracy (transitions +-3 samples excluded), segment recall and property errors."""
    found = segments_found(trial.state, result.states)
    seq = "".join(str(s) for s, *_ in segments(trial.state))
    return TrialScore(
        name=trial.name,
        sequence=seq,
        rate=trial.rate,
        accuracy=frame_accuracy(trial.state, result.states),
        segments_found=float(np.mean(found)),
        all_found=bool(all(found)),
        errors=property_errors(result.properties, trial.truth or {}),
        seconds=float(result.timings.get("total_s", np.nan)),
    )


def evaluate(trials, config: AnalysisConfig | None = None, progress=None):
    """Analyse labelled trials and score them. **Returns:** ``(scores, results, summary dict)``."""
    scores, results = [], []
    it = trials if progress is None else progress(trials)
    for tr in it:
        t0 = time.perf_counter()
        res = analyze(tr, config)
        res.timings["wall_s"] = time.perf_counter() - t0
        results.append(res)
        scores.append(score_trial(tr, res))
    return scores, results, summarize(scores)


def summarize(scores) -> dict:
    """Medians over trials, and the share of trials in which every true segment was found."""
    def med(key):
        v = np.array([s.errors[key] for s in scores], float)
        return float(np.nanmedian(v)) if np.isfinite(v).any() else float("nan")

    return {
        "trials": len(scores),
        "median_frame_accuracy": float(np.median([s.accuracy for s in scores])),
        "min_frame_accuracy": float(np.min([s.accuracy for s in scores])),
        "share_all_segments_found": float(np.mean([s.all_found for s in scores])),
        "median_peg_radius_rel": med("peg_radius_rel"),
        "median_peg_length_rel": med("peg_length_rel"),
        "median_hole_radius_rel": med("hole_radius_rel"),
        "median_hole_center_mm": 1e3 * med("hole_center_m"),
        "median_hole_axis_deg": med("hole_axis_deg"),
    }


def format_table(scores, summary) -> str:
    """Plain-text table of per-trial scores and the summary."""
    lines = [
        f"{'trial':<9} {'rate':>6} {'sequence':<12} {'acc%':>6} {'segs':>5} {'R%':>6} {'L%':>6} "
        f"{'Rh%':>6} {'c mm':>6} {'n deg':>6}"
    ]
    for s in scores:
        e = s.errors
        lines.append(
            f"{s.name:<9} {s.rate:>6.0f} {s.sequence:<12} {100 * s.accuracy:>6.2f} "
            f"{100 * s.segments_found:>4.0f}% {100 * e['peg_radius_rel']:>6.2f} {100 * e['peg_length_rel']:>6.2f} "
            f"{100 * e['hole_radius_rel']:>6.2f} {1e3 * e['hole_center_m']:>6.3f} {e['hole_axis_deg']:>6.3f}"
        )
    m = summary
    lines.append(
        f"median: frame accuracy {100 * m['median_frame_accuracy']:.2f}% (min {100 * m['min_frame_accuracy']:.2f}%), "
        f"all segments found in {100 * m['share_all_segments_found']:.0f}% of trials, "
        f"R {100 * m['median_peg_radius_rel']:.2f}%, L {100 * m['median_peg_length_rel']:.2f}%, "
        f"Rh {100 * m['median_hole_radius_rel']:.2f}%, centre {m['median_hole_center_mm']:.3f} mm, "
        f"axis {m['median_hole_axis_deg']:.3f} deg"
    )
    return "\n".join(lines)
