"""Figures: residuals of each contact model over time and state bands (as the paper's Fig. 5/6)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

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
        # linear within a round power of ten above 4 sigma (keeps the 0 and decade ticks apart)
        lin = 10.0 ** np.ceil(np.log10(max(4 * float(d["noise_scale"]) * mm, 1e-3)))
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


# --------------------------------------------------------------------------- result and batch figures
# ``contactjax plot RESULT.json`` and ``contactjax plot SUMMARY.csv`` (see plots_cli.py)

#: figure sizes (inches) and resolution of the saved PNGs: 1200 x 900 and 1200 x 750 pixels
RESULT_FIGSIZE = (12.0, 9.0)
SUMMARY_FIGSIZE = (12.0, 7.5)
DPI = 100


class PlotError(ValueError):
    """A plot input is missing or is not what the plot needs (message names file and problem)."""


def load_result(path) -> dict:
    """Read a result JSON written by ``analyze``/``batch`` and check what :func:`result_figure` needs.

    Raises :class:`PlotError` naming the file for a missing or unreadable file, invalid JSON, a
    JSON object that is not a result (no ``states`` list of ints 1..4) and a result without
    ``diagnostics`` (written with ``--no-diagnostics``).
    """
    from .io import read_json

    path = Path(path)
    try:
        d = read_json(path)
    except Exception as e:  # ResultError: missing, unreadable, invalid JSON, not an object
        raise PlotError(" ".join(str(e).split())) from None
    states = d.get("states")
    if not isinstance(states, list) or not states or not all(isinstance(s, int) and 1 <= s <= 4 for s in states):
        raise PlotError(f"{path}: not a contactjax result JSON (key 'states': expected a list of states 1..4)")
    diag = d.get("diagnostics")
    if not isinstance(diag, dict) or "analysis_t" not in diag:
        raise PlotError(f"{path}: result has no diagnostics (key 'diagnostics'); re-run analyze/batch "
                        "without --no-diagnostics to plot it")
    n = len(diag["analysis_t"])
    for k in ("face_gap", "wall_gap", "window_rms_face", "window_rms_wall", "window_rms_inserted"):
        if k in diag and (not isinstance(diag[k], list) or len(diag[k]) != n):
            raise PlotError(f"{path}: key 'diagnostics.{k}': expected {n} values like 'analysis_t'")
    return d


def sample_times(result: dict, n: int | None = None) -> np.ndarray:
    """Approximate times (s) of the original samples of ``result`` when the trial is not at hand.

    The pipeline averages blocks of ``diagnostics.block`` original samples into one analysis
    sample at time ``analysis_t`` (the block's mean time); original sample ``k`` of block ``b``
    is placed at ``analysis_t[b] + (k - (block - 1) / 2) * dt / block``.
    """
    d = result["diagnostics"]
    ta = np.asarray(d["analysis_t"], float)
    n = len(result["states"]) if n is None else n
    block = max(int(d.get("block", 1) or 1), 1)
    dt = float(np.median(np.diff(ta))) / block if ta.size > 1 else 1.0
    k = np.arange(n)
    b = np.minimum(k // block, ta.size - 1)
    return ta[b] + (k - b * block - (block - 1) / 2) * dt


def _arr(d, k):
    return np.asarray([np.nan if v is None else v for v in d[k]], float)


def _state_rows(ax, t, rows):
    """Coloured state bands, one row per ``(label, states)`` from the top; labels as y ticks."""
    t = np.asarray(t, float)
    edges = np.concatenate([t[:1], 0.5 * (t[1:] + t[:-1]), t[-1:]])
    ys = []
    for i, (_label, st) in enumerate(rows):
        y = len(rows) - 1 - i
        ys.append(y)
        for s, a, b in _runs(st):
            ax.broken_barh([(edges[a], edges[b] - edges[a])], (y - 0.4, 0.8),
                           facecolor=STATE_COLORS.get(s, "k"), edgecolor="none")
    ax.set_yticks(ys, [label for label, _ in rows], fontsize=8)
    ax.set_ylim(-0.6, len(rows) - 0.4)
    ax.tick_params(axis="y", length=0)


def _mm(v, sd=None, digits=3):
    if v is None:
        return "—"
    s = f"{1e3 * v:.{digits}f}"
    return s + (f" ± {1e3 * sd:.{digits}f}" if sd is not None else "") + " mm"


def property_lines(result: dict, truth: dict | None = None) -> list[str]:
    """The property table of a result as monospace text lines: estimate ± 1σ, truth, error."""
    p, u = result.get("properties") or {}, result.get("uncertainties") or {}
    hdr = f"{'property':<13}{'estimate ± 1σ':<50}" + (f"{'truth':<32}{'error':<12}" if truth else "")
    lines = [hdr]
    for k, name in (("peg_radius", "peg radius"), ("peg_length", "peg length"), ("hole_radius", "hole radius")):
        line = f"{name:<13}{_mm(p.get(k), u.get(k), 3):<50}"
        if truth:
            tv = truth.get(k)
            err = "—" if p.get(k) is None or tv is None else f"{1e3 * (p[k] - tv):+.3f} mm"
            line += f"{_mm(tv):<32}{err:<12}"
        lines.append(line)
    c, csd = p.get("hole_center"), u.get("hole_center")
    cs = "—" if c is None else "[" + ", ".join(f"{1e3 * v:.2f}" for v in c) + "]"
    if c is not None and csd is not None:
        cs += " ± [" + ", ".join(f"{1e3 * v:.2f}" for v in csd) + "]"
    line = f"{'hole centre':<13}{(cs + ' mm') if c is not None else cs:<50}"
    if truth and truth.get("hole_center") is not None:
        tc = truth["hole_center"]
        err = "—" if c is None else f"{1e3 * float(np.linalg.norm(np.subtract(c, tc))):.3f} mm"
        line += f"{'[' + ', '.join(f'{1e3 * v:.2f}' for v in tc) + '] mm':<32}{err:<12}"
    lines.append(line)
    a, asd = p.get("hole_axis"), u.get("hole_axis_deg")
    as_ = "—" if a is None else "[" + ", ".join(f"{v:.4f}" for v in a) + "]"
    if a is not None and asd is not None:
        as_ += f" ± {asd:.3f}°"
    line = f"{'hole axis':<13}{as_:<50}"
    if truth and truth.get("hole_axis") is not None:
        ta = np.asarray(truth["hole_axis"], float)
        if a is None:
            err = "—"
        else:
            cosang = np.clip(np.dot(a, ta) / (np.linalg.norm(a) * np.linalg.norm(ta)), -1, 1)
            err = f"{np.degrees(np.arccos(cosang)):.3f}°"
        line += f"{'[' + ', '.join(f'{v:.4f}' for v in ta) + ']':<32}{err:<12}"
    lines.append(line)
    return lines


def result_figure(result: dict, trial=None, title: str | None = None):
    """Figure of one analysed trial; returns the matplotlib ``Figure`` (1200 x 900 px at :data:`DPI`).

    Panels from the top: the per-sample signed gaps of the face (ε2) and wall (ε3) models with the
    inserted model's window RMS (mm, symlog); the window RMS residual of each model's free fit
    (mm, log) with the noise scale; state bands (one row per segmentation pass, the final
    ``estimate``, and ``true`` from the trial's ``state`` labels when ``trial`` has them); the
    property table (estimate ± 1σ, and truth and error when ``trial.truth`` is set).

    **Arguments:** ``result`` a result dict (:func:`load_result` or ``Result.to_dict()``);
    ``trial`` an optional :class:`~contactjax.io.Trial` with the same number of samples
    (its times are used for the bands; without it, see :func:`sample_times`).
    """
    d = result["diagnostics"]
    states = np.asarray(result["states"], int)
    n = states.size
    if trial is not None and trial.t.shape[0] != n:
        raise PlotError(f"trial {trial.name!r} has {trial.t.shape[0]} samples but the result has {n} states")
    t = np.asarray(trial.t, float) if trial is not None else sample_times(result)
    ta = np.asarray(d["analysis_t"], float)
    truth_states = None if trial is None else trial.state
    truth = None if trial is None else trial.truth
    rows = []
    if truth_states is not None:
        rows.append(("true", np.asarray(truth_states, int)))
    for k in sorted((k for k in (result.get("passes") or {}) if k.startswith("hmm")), key=lambda k: int(k[3:] or 0)):
        rows.append((f"pass {k[3:]}", np.asarray(result["passes"][k], int)))
    rows.append(("estimate", states))

    fig = plt.figure(figsize=RESULT_FIGSIZE, dpi=DPI)
    gs = fig.add_gridspec(4, 1, height_ratios=[2.2, 1.6, 0.28 * len(rows) + 0.3, 1.15], hspace=0.35)
    ax_g, ax_w, ax_b, ax_t = (fig.add_subplot(gs[i]) for i in range(4))
    ax_w.sharex(ax_g)
    ax_b.sharex(ax_g)
    mm = 1e3
    sigma = d.get("noise_scale")
    if "face_gap" in d:
        ax_g.plot(ta, _arr(d, "face_gap") * mm, lw=0.8, color=STATE_COLORS[2], label="ε2 face gap (signed)")
        ax_g.plot(ta, _arr(d, "wall_gap") * mm, lw=0.8, color=STATE_COLORS[3], label="ε3 wall gap (signed)")
        ax_g.plot(ta, _arr(d, "window_rms_inserted") * mm, lw=0.8, color=STATE_COLORS[4],
                  label="ε4 inserted (window RMS)")
        ax_g.axhline(0.0, color="k", lw=0.5)
        if sigma:
            # linear within a round power of ten above 4 sigma, so 0 and the decades are ticked apart
            lin = 10.0 ** np.ceil(np.log10(max(4 * float(sigma) * mm, 1e-4)))
            ax_g.set_yscale("symlog", linthresh=lin)
        ax_g.legend(fontsize=7, loc="upper right", ncol=3)
    else:
        ax_g.text(0.5, 0.5, f"no residual traces: {d.get('warning', 'not in diagnostics')}",
                  transform=ax_g.transAxes, ha="center", va="center")
    ax_g.set_ylabel("penetration (mm)")
    acc = ""
    if truth_states is not None:
        from .metrics import frame_accuracy

        acc = f", frame accuracy {100 * frame_accuracy(truth_states, states):.1f}% (3 samples around true transitions excluded)"
    name = result.get("name") or (trial.name if trial is not None else "")
    ax_g.set_title(title or f"{name}: {n} samples{acc}", fontsize=10)

    for k, label, st in (("window_rms_face", "face model", 2), ("window_rms_wall", "wall model", 3),
                         ("window_rms_inserted", "inserted model", 4)):
        if k in d:
            v = _arr(d, k) * mm
            ax_w.plot(ta, np.where(v > 0, v, np.nan), lw=0.8, color=STATE_COLORS[st], label=label)
    if sigma:
        ax_w.axhline(float(sigma) * mm, color="k", lw=0.6, ls="--", label="noise scale σ")
    if ax_w.lines:
        ax_w.set_yscale("log")
        ax_w.legend(fontsize=7, loc="upper right", ncol=4)
    ax_w.set_ylabel("window RMS (mm)")

    _state_rows(ax_b, t, rows)
    ax_b.set_xlabel("time (s)")
    ax_g.set_xlim(t[0], t[-1])
    ax_b.legend(handles=legend_handles()[:4] + [Patch(facecolor="white", edgecolor="k", label="pass 1: not face")],
                loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=5, fontsize=8, frameon=False,
                borderaxespad=0.1)

    ax_t.axis("off")
    ax_t.text(0.0, 0.0, "\n".join(property_lines(result, truth)), family="monospace", fontsize=8.5,
              va="bottom", ha="left", transform=ax_t.transAxes)
    fig.subplots_adjust(left=0.08, right=0.98, top=0.96, bottom=0.03)
    return fig


def save_figure(fig, path) -> Path:
    """Save ``fig`` as a PNG at its own size and :data:`DPI` (folders created) and close it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


# ---- batch summary

_PROPS = (("peg_radius", "peg radius"), ("peg_length", "peg length"), ("hole_radius", "hole radius"))


def load_summary(path) -> list[dict]:
    """Rows of a ``summary.csv`` written by ``batch``; :class:`PlotError` when it is not one."""
    import csv

    path = Path(path)
    try:
        with open(path, newline="") as fh:
            reader = csv.DictReader(fh)
            fields = reader.fieldnames or []
            rows = list(reader)
    except FileNotFoundError:
        raise PlotError(f"{path}: file not found") from None
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise PlotError(f"{path}: cannot read ({e})") from None
    missing = [k for k in ("name", "status", "frame_accuracy", "peg_radius") if k not in fields]
    if missing:
        raise PlotError(f"{path}: not a batch summary.csv (missing columns {', '.join(missing)})")
    if not rows:
        raise PlotError(f"{path}: summary has no trials")
    return rows


def _num(row, k):
    try:
        v = float(row.get(k, "") or "nan")
    except ValueError:
        return float("nan")
    return v


def summary_errors(rows: list[dict], truths: dict[str, dict]) -> dict[str, np.ndarray]:
    """Per-row errors against truth (NaN where unknown): radii/length estimate − truth (m),
    hole centre distance (m) and hole axis angle (deg)."""
    out = {k: np.full(len(rows), np.nan) for k in ("peg_radius", "peg_length", "hole_radius", "hole_center", "hole_axis")}
    for i, r in enumerate(rows):
        tr = truths.get(r["name"])
        if not tr:
            continue
        for k, _ in _PROPS:
            if tr.get(k) is not None:
                out[k][i] = _num(r, k) - float(tr[k])
        c = np.array([_num(r, f"hole_center_{a}") for a in "xyz"])
        if tr.get("hole_center") is not None:
            out["hole_center"][i] = np.linalg.norm(c - np.asarray(tr["hole_center"], float))
        a = np.array([_num(r, f"hole_axis_{x}") for x in "xyz"])
        if tr.get("hole_axis") is not None and np.all(np.isfinite(a)):
            b = np.asarray(tr["hole_axis"], float)
            cosang = np.clip(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)), -1, 1)
            out["hole_axis"][i] = np.degrees(np.arccos(cosang))
    return out


def _strip(ax, vals, sds, names, xlabel):
    """One dot per trial (with ±1σ bar where given), jittered vertically; median line."""
    ok = np.isfinite(vals)
    y = np.linspace(-0.3, 0.3, max(int(ok.sum()), 1)) if ok.sum() > 1 else np.zeros(int(ok.sum()))
    if ok.any():
        ax.errorbar(vals[ok], y, xerr=np.where(np.isfinite(sds[ok]), sds[ok], 0.0), fmt="o", ms=4,
                    color="#3182bd", ecolor="#9ecae1", capsize=2, lw=1)
        ax.axvline(float(np.median(vals[ok])), color="k", lw=0.8, ls="--")
    else:
        ax.text(0.5, 0.5, "no values", transform=ax.transAxes, ha="center", va="center")
    if 0 < ok.sum() <= 25:  # few trials: name each dot
        ax.set_yticks(y, [n for n, k in zip(names, ok) if k], fontsize=6)
        ax.tick_params(axis="y", length=0)
    else:
        ax.set_yticks([])
    ax.set_ylim(-0.4 - 0.2, 0.4 + 0.2)
    ax.ticklabel_format(axis="x", useOffset=False, style="plain")
    ax.xaxis.set_major_locator(MaxNLocator(5))
    ax.set_xlabel(xlabel + " (dashed: median)", fontsize=8)


def summary_figure(rows: list[dict], truths: dict[str, dict] | None = None, title: str = ""):
    """Figure of a batch ``summary.csv``; returns the ``Figure`` (1200 x 750 px at :data:`DPI`).

    Panels: histogram of frame accuracy (trials with labels); for peg radius, peg length and hole
    radius one dot per trial with its ±1σ bar — the estimate (mm), or with ``truths``
    (``name -> truth dict``) the error estimate − truth (mm); hole centre: the error distance
    (mm) with truth, else the 1σ of x/y/z; hole axis: the angle to the true axis (deg) with
    truth, else its 1σ (deg). Failed trials are counted in the title.
    """
    truths = truths or {}
    ok = [r for r in rows if r.get("status") in ("ok", "resumed")]
    n_fail = sum(r.get("status") == "failed" for r in rows)
    fig, axes = plt.subplots(2, 3, figsize=SUMMARY_FIGSIZE, dpi=DPI)
    ax = axes[0, 0]
    acc = np.array([_num(r, "frame_accuracy") for r in ok]) * 100
    acc = acc[np.isfinite(acc)]
    if acc.size:
        ax.hist(acc, bins=np.linspace(min(50.0, np.floor(acc.min() / 5) * 5), 100, 11), color="#31a354",
                edgecolor="k", lw=0.5)
        ax.axvline(float(np.mean(acc)), color="k", lw=0.8, ls="--")
        ax.set_title(f"frame accuracy: mean {np.mean(acc):.1f}%, min {np.min(acc):.1f}%", fontsize=9)
    else:
        ax.text(0.5, 0.5, "no state labels", transform=ax.transAxes, ha="center", va="center")
        ax.set_title("frame accuracy", fontsize=9)
    ax.set_xlabel("frame accuracy (%)", fontsize=8)
    ax.set_ylabel("trials", fontsize=8)
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    have_truth = any(r["name"] in truths for r in ok)
    err = summary_errors(ok, truths) if have_truth else None
    names = [r["name"] for r in ok]
    panels = [axes[0, 1], axes[0, 2], axes[1, 0]]
    for a, (k, label) in zip(panels, _PROPS):
        sd = np.array([_num(r, f"{k}_sd") for r in ok]) * 1e3
        if have_truth:
            _strip(a, err[k] * 1e3, sd, names, "estimate − truth (mm)")
            a.axvline(0.0, color="#e6550d", lw=0.8)
            a.set_title(f"{label} error", fontsize=9)
        else:
            _strip(a, np.array([_num(r, k) for r in ok]) * 1e3, sd, names, "estimate ± 1σ (mm)")
            a.set_title(label, fontsize=9)
    a = axes[1, 1]
    if have_truth:
        _strip(a, err["hole_center"] * 1e3, np.full(len(ok), np.nan), names, "distance to true centre (mm)")
        a.set_title("hole centre error", fontsize=9)
    else:
        sds = np.array([[_num(r, f"hole_center_sd_{x}") for x in "xyz"] for r in ok]).reshape(-1, 3) * 1e3
        _strip(a, np.linalg.norm(sds, axis=1), np.full(len(ok), np.nan), names, "‖1σ‖ of x, y, z (mm)")
        a.set_title("hole centre uncertainty", fontsize=9)
    a = axes[1, 2]
    if have_truth:
        _strip(a, err["hole_axis"], np.array([_num(r, "hole_axis_sd_deg") for r in ok]), names,
               "angle to true axis (deg)")
        a.set_title("hole axis error", fontsize=9)
    else:
        _strip(a, np.array([_num(r, "hole_axis_sd_deg") for r in ok]), np.full(len(ok), np.nan), names,
               "1σ (deg)")
        a.set_title("hole axis uncertainty", fontsize=9)
    head = title or "batch summary"
    fig.suptitle(f"{head}: {len(rows)} trials, {len(ok)} analysed, {n_fail} failed"
                 + (", errors against truth" if have_truth else ""), fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    return fig
