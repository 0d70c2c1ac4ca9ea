"""Write the notebooks of this folder (run ``python notebooks/make_notebooks.py``; outputs are not stored,
CI executes the notebooks: tests/test_notebooks.py)."""

from pathlib import Path

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

HERE = Path(__file__).parent


def _nb(cells):
    nb = new_notebook(cells=[new_markdown_cell(c[3:]) if c.startswith("md:") else new_code_cell(c.strip())
                             for c in cells])
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nb.metadata["language_info"] = {"name": "python"}
    return nb


PAPER = [
    """md:# The paper's experiment: rigid vs flexible HMM (Fig. 5 and 6)

Debus, Dupont and Howe segment a peg-in-hole trial into four contact states (1 free, 2 face,
3 tilted entry, 4 inserted) from tool poses alone. Fig. 5 shows the **most likely sequence**
1-2-3-4-1, Fig. 6 an **unexpected sequence**. A *rigid* HMM (transitions only along the expected
sequence are likely) does well on the first and fails on the second; the *flexible* HMM (every
allowed transition is plausible) segments both. This notebook reproduces that on simulated
trials with known truth, and tabulates the estimated geometry against the truth.""",
    """import numpy as np
from IPython.display import Image, display

from contactjax.evaluate import score_trial
from contactjax.plot import demo_figure, property_lines, result_figure, save_figure
from contactjax.segment import AnalysisConfig, analyze
from contactjax.simulate import SimConfig, simulate_trial""",
    """md:Two short trials at 25 Hz with low noise (20 µm, 0.02°) and a fixed contact point: the likely
sequence and the unexpected 1-4-3-4-1-2-3-4-1 (inserted straight from free space, pulled back to
tilted entry, ...).""",
    """rng = np.random.default_rng(7)
sim = dict(rate=25.0, noise_position=2e-5, noise_angle=np.radians(0.02), contact_point="fixed",
           free_duration=(0.8, 1.0), contact_duration=(1.0, 1.4))
sequences = {"most likely sequence 1-2-3-4-1": "likely",
             "unexpected sequence 1-4-3-4-1-2-3-4-1": [1, 4, 3, 4, 1, 2, 3, 4, 1]}
trials = {title: simulate_trial(rng, SimConfig(sequence=seq, **sim), name=f"fig{i + 5}")
          for i, (title, seq) in enumerate(sequences.items())}
for title, tr in trials.items():
    print(f"{tr.name}: {title}, {tr.n_samples} samples, {tr.duration:.1f} s")""",
    """md:Analyse each trial twice, with the flexible preset (HMM-2f) and the rigid one (HMM-2r). The first
call compiles the pipeline (the slow part); the others reuse it.""",
    """results = {}
for title, tr in trials.items():
    flex = analyze(tr, AnalysisConfig(preset="flexible"))
    rigid = analyze(tr, AnalysisConfig(preset="rigid"))
    results[title] = (flex, rigid)
    print(f"{title}: HMM-2f {100 * score_trial(tr, flex).accuracy:.1f}%, "
          f"HMM-2r {100 * score_trial(tr, rigid).accuracy:.1f}% frames correct")""",
    """md:The figure: per column one trial; top, the signed gaps of the face (ε2) and wall (ε3) models
and the inserted model's window RMS; bottom, state bands for the truth, pass 1 (face vs other),
the rigid and the flexible HMM.""",
    """cases = []
for title, tr in trials.items():
    flex, rigid = results[title]
    acc = f"HMM-2f {100 * score_trial(tr, flex).accuracy:.1f}%, HMM-2r {100 * score_trial(tr, rigid).accuracy:.1f}%"
    cases.append((f"{title}\\n{acc}", tr.t, tr.state, flex, rigid))
demo_figure(cases, "fig_paper.png")
display(Image("fig_paper.png"))""",
    """md:## Properties against truth
The geometry comes from pooled fits over all samples of each segmented state (flexible HMM),
with 1-σ uncertainties from the Gauss–Newton covariance.""",
    """for title, tr in trials.items():
    print(f"{tr.name} ({title})")
    print("\\n".join(property_lines(results[title][0].to_dict(), tr.truth)), end="\\n\\n")""",
    """md:The same result as `contactjax plot RESULT.json --trial TRIAL.npz` draws it: residuals per model,
the state bands of every pass against the truth, and the property table.""",
    """title, tr = list(trials.items())[1]
save_figure(result_figure(results[title][0].to_dict(), tr), "fig_unexpected_result.png")
display(Image("fig_unexpected_result.png"))""",
]

BATCH = [
    """md:# Batch re-analysis and HMM tuning

Users re-analyse many recorded trials at once (`contactjax batch`, or `run_batch` from Python)
and tune the final-pass HMM on labelled trials (`contactjax tune`, or `contactjax.tune.fit`).
This notebook does both on three small simulated trials (10–13 s at 25 Hz; they fall into one
length bucket, so the pipeline compiles once).""",
    """import csv
import json
from pathlib import Path

import numpy as np
from IPython.display import Image, display

from contactjax import tune
from contactjax.batch import run_batch
from contactjax.hmm_model import default_hmm, save_hmm
from contactjax.io import load_trial, save_trial
from contactjax.plot import load_summary, save_figure, summary_figure
from contactjax.results import Result
from contactjax.segment import AnalysisConfig
from contactjax.simulate import simulate_many""",
    """md:## Trials on disk
`simulate_many` gives trials with state labels and ground truth; `save_trial` writes the NPZ
contract (`t`, `position`, `quaternion`, `state`) and `<stem>.truth.json` beside it.""",
    """Path("trials").mkdir(exist_ok=True)
for tr in simulate_many(3, seed=0, noise="low", rate=25.0):
    save_trial(f"trials/{tr.name}.npz", tr)
    print(tr.name, tr.n_samples, "samples", tr.truth["sequence"])""",
    """md:## Batch re-analysis
`run_batch` groups the trials by padded length (a group shares compiled programs), analyses
them (on a GPU in lock step: one `jit(vmap)` call per kernel for all trials of a chunk; on the
CPU one trial at a time, where batching does not pay), writes one result JSON per trial
atomically and `summary.csv` after every chunk. A trial that fails is reported, not fatal;
`resume=True` skips finished trials.""",
    """outcomes = run_batch(["trials"], "batch_default", AnalysisConfig(), progress=False)
for o in outcomes:
    print(o.name, o.status, o.error)
rows = load_summary("batch_default/summary.csv")
for r in rows:
    print(r["name"], r["states_found"], f"accuracy {float(r['frame_accuracy']):.3f}",
          f"peg radius {1e3 * float(r['peg_radius']):.3f} ± {1e3 * float(r['peg_radius_sd']):.3f} mm")""",
    """md:The summary figure (`contactjax plot batch_default/summary.csv --trials trials --out summary.png`):
frame accuracy, and the errors of each property against the truth files.""",
    """truths = {p.name.removesuffix(".truth.json"): json.loads(p.read_text()) for p in Path("trials").glob("*.truth.json")}
save_figure(summary_figure(rows, truths, title="default HMM"), "summary_default.png")
display(Image("summary_default.png"))""",
    """md:## Tuning the HMM
The final passes decode per-sample features (signed face gap, signed wall gap, tilt) with a
`TaskHMM` (`default_hmm()` is the hand-set one). `features_from_results` turns analysed trials
into a padded `TuningSet`, with their `state` labels at the analysis rate; `fit` tunes the
model's logits and emissions by gradient (optax adam) on a marginal, conditional or
semi-supervised objective, or by Baum–Welch (`"em"`).""",
    """trials = [load_trial(p) for p in sorted(Path("trials").glob("*.npz"))]
results = []
for tr in trials:
    d = json.loads(Path(f"batch_default/{tr.name}.json").read_text())
    results.append(Result(name=d["name"], states=np.asarray(d["states"]), properties=d["properties"],
                          uncertainties=d["uncertainties"], diagnostics=d["diagnostics"]))
data = tune.features_from_results(trials, results)
print(data.n_trials, "trials,", data.n_samples, "analysis samples, labelled:", np.asarray(data.labelled))""",
    """start = default_hmm()
model, history = tune.fit(start, data, objective="conditional", epochs=15, lr=0.05)
print(f"conditional loss per labelled sample: {history[0]:.4f} -> {history[-1]:.4f}")
save_hmm("tuned_hmm.json", model)""",
    """import matplotlib.pyplot as plt
fig, ax = plt.subplots(figsize=(5, 3))
ax.plot(history, marker=".")
ax.set_xlabel("epoch"); ax.set_ylabel("-log p(states | features) per sample")
fig.tight_layout(); fig.savefig("tuning_loss.png", dpi=100); plt.close(fig)
display(Image("tuning_loss.png"))""",
    """md:Re-analyse with the tuned model: `run_batch(..., hmm=model)` (or `analyze(trial, hmm=model)`,
or `contactjax batch --hmm tuned_hmm.json` on the command line). On real data, tune on some trials
and judge on others; here the three trials are too few to split, and 15 epochs on them show the
mechanics, not a better model (the accuracy may go either way by a few samples).""",
    """run_batch(["trials"], "batch_tuned", AnalysisConfig(), hmm=model, progress=False)
tuned_rows = load_summary("batch_tuned/summary.csv")
for a, b in zip(rows, tuned_rows):
    print(f"{a['name']}: default {100 * float(a['frame_accuracy']):.1f}%, tuned {100 * float(b['frame_accuracy']):.1f}%")""",
]


if __name__ == "__main__":
    for name, cells in (("paper_experiment.ipynb", PAPER), ("batch_and_tuning.ipynb", BATCH)):
        nbformat.write(_nb(cells), HERE / name)
        print("wrote", HERE / name)
