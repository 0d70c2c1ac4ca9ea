"""``contactjax demo``: simulate trials, analyse them, score against truth, draw the paper's figure."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from .evaluate import format_table, score_trial, summarize
from .plot import demo_figure
from .segment import AnalysisConfig, analyze
from .simulate import SimConfig, simulate_many, simulate_trial


def run_demo(out: Path, n: int = 4, seed: int = 0, noise: str = "medium") -> int:
    """Run the demo; writes ``out/results/*.json``, ``out/summary.json`` and ``out/fig_segmentation.png``."""
    out = Path(out)
    (out / "results").mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    print(f"contactjax demo: {n} simulated trials at {noise} noise (seed {seed}); the first "
          "analysis includes JIT compilation", flush=True)
    trials = simulate_many(n, seed, noise=noise)
    scores, results = [], []
    for tr in trials:
        res = analyze(tr)
        res.save(out / "results" / f"{tr.name}.json")
        sc = score_trial(tr, res)
        scores.append(sc)
        results.append(res)
        print(f"  {tr.name}: {tr.rate:.0f} Hz, true sequence {sc.sequence}, frame accuracy "
              f"{100 * sc.accuracy:.1f}% ({res.timings['total_s']:.1f} s)", flush=True)
    summary = summarize(scores)
    print()
    print(format_table(scores, summary))

    # the paper's Fig. 5/6: a most-likely and an unexpected sequence, rigid vs flexible HMM
    rng = np.random.default_rng(seed + 1000)
    sp, sa = {"low": (2e-5, 0.02), "medium": (5e-5, 0.05), "high": (2e-4, 0.2)}[noise]
    cases = []
    for title, seq in (("most likely sequence 1-2-3-4-1", "likely"),
                       ("unexpected sequence 1-4-3-4-1-2-3-4-1", [1, 4, 3, 4, 1, 2, 3, 4, 1])):
        tr = simulate_trial(rng, SimConfig(rate=50.0, noise_position=sp, noise_angle=np.radians(sa),
                                           sequence=seq, contact_point="fixed"), name="fig")
        flex = analyze(tr, AnalysisConfig(preset="flexible"))
        rigid = analyze(tr, AnalysisConfig(preset="rigid"))
        acc_f = score_trial(tr, flex).accuracy
        acc_r = score_trial(tr, rigid).accuracy
        print(f"figure, {title}: HMM-2f accuracy {100 * acc_f:.1f}%, HMM-2r accuracy {100 * acc_r:.1f}%")
        cases.append((f"{title}\nHMM-2f {100 * acc_f:.1f}%, HMM-2r {100 * acc_r:.1f}%", tr.t, tr.state, flex, rigid))
    fig = demo_figure(cases, out / "fig_segmentation.png")
    summary["figure"] = str(fig)
    summary["seconds"] = time.perf_counter() - t0
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    print(f"\nwrote {fig}, {out / 'summary.json'} and {len(results)} result files in {out / 'results'} "
          f"({summary['seconds']:.0f} s)")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(run_demo(Path("contactjax-demo")))
