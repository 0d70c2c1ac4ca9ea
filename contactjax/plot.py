"""Figures: residuals of each contact model over time and state bands (as the paper's Fig. 5/6)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from .task import STATE_NAMES  # noqa: E402

STATE_COLORS = {0: "#ffffff", 1: "#bdbdbd", 2: "#3182bd", 3: "#e6550d", 4: "#31a354"}


def _runs(states):
    s = np.asarray(states)
    cuts = np.flatnonzero(np.diff(s) != 0) + 1
    starts = np.concatenate([[0], cuts])
    stops = np.concatenate([cuts, [len(s)]])
    return [(int(s[a]), a, b) for a, b in zip(starts, stops)]


def _band(ax, t, states, y, label):
    t = np.asarray(t)
    edges = np.concatenate([t[:1], 0.5 * (t[1:] + t[:-1]), t[-1:]])
    for st, a, b in _runs(states):
        ax.broken_barh([(edges[a], edges[b] - edges[a])], (y - 0.4, 0.8), color=STATE_COLORS.get(st, "k"))
    ax.text(t[0] - 0.01 * (t[-1] - t[0]), y, label, ha="right", va="center", fontsize=8)


def plot_trial(axes, t, result, rigid=None, truth=None, title=""):
    """Draw one trial on two axes: residual traces (top) and state bands (bottom).

    **Arguments:** ``axes`` pair of matplotlib axes; ``t`` (T,) sample times (s);
    ``result`` the flexible-HMM :class:`~contactjax.results.Result`; ``rigid`` an
    optional rigid-HMM result; ``truth`` optional (T,) true states.
    """
    ax_r, ax_b = axes
    d = result.diagnostics
    ta = np.asarray(d["analysis_t"])
    mm = 1e3
    if "face_gap" in d:
        ax_r.plot(ta, np.asarray(d["face_gap"]) * mm, lw=0.8, label="ε2 face gap")
        ax_r.plot(ta, np.asarray(d["wall_gap"]) * mm, lw=0.8, label="ε3 wall gap")
        ax_r.plot(ta, np.asarray(d["window_rms_inserted"]) * mm, lw=0.8, label="ε4 inserted (window RMS)")
        ax_r.axhline(0.0, color="k", lw=0.5)
        lin = max(4 * float(d["noise_scale"]) * mm, 1e-3)
        ax_r.set_yscale("symlog", linthresh=lin)
    ax_r.set_ylabel("penetration (mm)")
    ax_r.set_title(title, fontsize=10)
    ax_r.legend(fontsize=7, loc="upper right", ncol=3)
    rows = []
    if truth is not None:
        rows.append(("truth", truth))
    if "hmm1" in result.passes:
        rows.append(("HMM-1", result.passes["hmm1"]))
    if rigid is not None:
        rows.append(("HMM-2r", rigid.states))
    rows.append(("HMM-2f", result.states))
    for i, (label, st) in enumerate(rows):
        _band(ax_b, t, st, len(rows) - 1 - i, label)
    ax_b.set_ylim(-0.6, len(rows) - 0.4)
    ax_b.set_yticks([])
    ax_b.set_xlabel("time (s)")
    ax_r.set_xlim(t[0], t[-1])
    ax_b.set_xlim(t[0], t[-1])


def legend_handles():
    hs = [Patch(color=STATE_COLORS[k], label=f"{k} {STATE_NAMES[k - 1]}") for k in range(1, 5)]
    hs.append(Patch(facecolor="white", edgecolor="k", label="HMM-1: not face"))
    return hs


def demo_figure(cases, path) -> Path:
    """Figure with one column per case ``(title, t, truth, flexible_result, rigid_result)``."""
    n = len(cases)
    fig, axes = plt.subplots(
        2, n, figsize=(6.5 * n, 6), gridspec_kw={"height_ratios": [2.2, 1]}, squeeze=False
    )
    for j, (title, t, truth, flex, rigid) in enumerate(cases):
        plot_trial(axes[:, j], t, flex, rigid=rigid, truth=truth, title=title)
    fig.legend(handles=legend_handles(), loc="lower center", ncol=5, fontsize=8)
    fig.tight_layout(rect=(0.03, 0.05, 1, 1))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path
