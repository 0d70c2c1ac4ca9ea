"""``contactjax plot``: result and batch-summary figures (pixels and artists checked), errors exit 2.

The inputs are synthetic result dicts and summary rows (no analysis, so the tests are fast);
the notebooks test plots real results.
"""

from __future__ import annotations

import json

import matplotlib.image as mpimg
import numpy as np
import pytest
from matplotlib.colors import to_rgb

from contactjax import plot
from contactjax.batch import SUMMARY_FIELDS, write_summary
from contactjax.cli import main
from contactjax.io import make_trial, save_trial

DT0 = 0.02  # original sampling step (s)
BLOCK = 2
RUNS = [(1, 40), (2, 50), (3, 36), (4, 44), (1, 30)]  # (state, original samples)


def _synthetic(seed=0):
    """A result dict shaped like ``Result.to_dict()`` and its trial (true states shifted by 6)."""
    rng = np.random.default_rng(seed)
    states = np.concatenate([np.full(n, s) for s, n in RUNS])
    T = states.size
    t = np.arange(T) * DT0
    ta = t.reshape(-1, BLOCK).mean(axis=1)
    N = ta.size
    sig = 2e-5
    diag = {
        "analysis_t": ta.tolist(),
        "face_gap": (rng.normal(0, sig, N) + np.where(states[::BLOCK] == 2, 0, 3e-3)).tolist(),
        "wall_gap": (rng.normal(0, sig, N) - 1e-3).tolist(),
        "tilt": np.abs(rng.normal(0, 1e-2, N)).tolist(),
        "window_rms_face": np.abs(rng.normal(sig, sig / 3, N)).tolist(),
        "window_rms_wall": np.abs(rng.normal(2 * sig, sig / 3, N)).tolist(),
        "window_rms_inserted": np.abs(rng.normal(3 * sig, sig / 3, N)).tolist(),
        "noise_scale": sig,
        "block": BLOCK,
    }
    passes = {"hmm1": np.where(states == 2, 2, 0).tolist(), "hmm2": states.tolist(), "hmm3": states.tolist()}
    props = {"peg_radius": 0.0115, "peg_length": 0.122, "hole_radius": 0.0120,
             "hole_center": [0.25, -0.05, 0.19], "hole_axis": [0.0, 0.0, 1.0]}
    unc = {"peg_radius": 2e-5, "peg_length": 1e-4, "hole_radius": 3e-5,
           "hole_center": [5e-5, 5e-5, 3e-5], "hole_axis_deg": 0.05}
    res = {"name": "syn", "states": states.tolist(), "properties": props, "uncertainties": unc,
           "passes": passes, "diagnostics": diag, "config": {}, "timings": {}}
    truth = dict(props, peg_radius=0.0116, hole_center=[0.25, -0.05, 0.1905])
    true_states = np.roll(states, 6)
    quat = np.tile([1.0, 0, 0, 0], (T, 1))
    trial = make_trial(t=t, position=np.zeros((T, 3)), quaternion=quat, state=true_states,
                       name="syn", truth=truth)
    return res, trial


def _band_axes(fig):
    for ax in fig.axes:
        labels = [tl.get_text() for tl in ax.get_yticklabels()]
        if "estimate" in labels:
            return ax, {lab: y for lab, y in zip(labels, ax.get_yticks())}
    raise AssertionError("no state-band axes")


def _pixel(img, ax, x, y):
    """RGB of the saved PNG at data point (x, y) of ``ax`` (display origin is bottom-left)."""
    px, py = ax.transData.transform((x, y))
    return img[int(round(img.shape[0] - py)), int(round(px)), :3]


def _run_mid_times(states, t):
    out, i = [], 0
    for s, n in RUNS:
        out.append((s, t[i + n // 2]))
        i += n
    return out


def test_result_figure_pixels_match_states(tmp_path):
    res, trial = _synthetic()
    fig = plot.result_figure(res, trial)
    png = plot.save_figure(fig, tmp_path / "r.png")
    img = mpimg.imread(png)
    assert img.shape[:2] == (900, 1200)
    ax, rows = _band_axes(fig)
    assert list(rows) == ["true", "pass 1", "pass 2", "pass 3", "estimate"]
    t = np.asarray(trial.t)
    for s, tm in _run_mid_times(res["states"], t):
        np.testing.assert_allclose(_pixel(img, ax, tm, rows["estimate"]), to_rgb(plot.STATE_COLORS[s]), atol=0.02)
        exp_hmm1 = 2 if s == 2 else 0
        np.testing.assert_allclose(_pixel(img, ax, tm, rows["pass 1"]), to_rgb(plot.STATE_COLORS[exp_hmm1]), atol=0.02)
    # the true row is the labels, shifted by 6 samples: just after each estimated change it
    # still shows the previous state
    true = np.asarray(trial.state)
    for k in (41, 92, 128, 172):
        np.testing.assert_allclose(_pixel(img, ax, t[k] , rows["true"]), to_rgb(plot.STATE_COLORS[int(true[k])]),
                                   atol=0.02)
        assert true[k] != res["states"][k]
    text = "\n".join(txt.get_text() for a in fig.axes for txt in a.texts)
    assert "11.500 ± 0.020 mm" in text  # peg radius estimate ± 1 sigma
    assert "-0.100 mm" in text  # peg radius error against truth
    assert "frame accuracy" in fig.axes[0].get_title()


def test_result_figure_without_trial_uses_block_times():
    res, trial = _synthetic()
    # original sample times reconstructed from analysis_t and block match the trial's
    np.testing.assert_allclose(plot.sample_times(res), np.asarray(trial.t), atol=1e-12)
    fig = plot.result_figure(res)
    _, rows = _band_axes(fig)
    assert "true" not in rows and "estimate" in rows
    assert "truth" not in "\n".join(t.get_text() for a in fig.axes for t in a.texts)


def test_result_figure_line_data_are_the_diagnostics():
    res, _ = _synthetic()
    fig = plot.result_figure(res)
    ax = fig.axes[0]
    face = [ln for ln in ax.lines if ln.get_label().startswith("ε2")][0]
    np.testing.assert_allclose(face.get_xdata(), res["diagnostics"]["analysis_t"])
    np.testing.assert_allclose(face.get_ydata(), np.asarray(res["diagnostics"]["face_gap"]) * 1e3)


def _summary(tmp_path, with_truth=True):
    rows, truths = [], {}
    rng = np.random.default_rng(1)
    for i in range(5):
        name = f"sim_{i:03d}"
        r = {k: "" for k in SUMMARY_FIELDS}
        est = {"peg_radius": 0.01 + 1e-3 * i, "peg_length": 0.12, "hole_radius": 0.0105 + 1e-3 * i}
        r.update(name=name, path=str(tmp_path / f"{name}.npz"), status="ok", frame_accuracy=0.9 + 0.02 * i,
                 time_s=1.0, **{k: v for k, v in est.items()},
                 **{f"{k}_sd": 1e-5 for k in est}, hole_center_x=0.3, hole_center_y=0.0, hole_center_z=0.2,
                 hole_center_sd_x=1e-5, hole_center_sd_y=1e-5, hole_center_sd_z=1e-5,
                 hole_axis_x=0.0, hole_axis_y=0.0, hole_axis_z=1.0, hole_axis_sd_deg=0.1)
        rows.append(r)
        tr = {k: v + rng.normal(0, 1e-4) for k, v in est.items()}
        tr.update(hole_center=[0.3, 0.0, 0.2 + 1e-3 * i], hole_axis=[0.0, np.sin(np.radians(i)), np.cos(np.radians(i))])
        truths[name] = tr
        if with_truth:
            (tmp_path / f"{name}.truth.json").write_text(json.dumps(tr))
    bad = {k: "" for k in SUMMARY_FIELDS}
    bad.update(name="broken", status="failed", error="broken.npz: key 't': NaN")
    rows.append(bad)
    write_summary(tmp_path / "summary.csv", rows)
    return rows, truths


def _ax(fig, title_start):
    return [a for a in fig.axes if a.get_title().startswith(title_start)][0]


def test_summary_plot_cli_with_truth(tmp_path, capsys):
    rows, truths = _summary(tmp_path)
    out = tmp_path / "summary.png"
    assert main(["plot", str(tmp_path / "summary.csv"), "--trials", str(tmp_path), "--out", str(out)]) == 0
    img = mpimg.imread(out)
    assert img.shape[:2] == (750, 1200) and img[..., :3].std() > 0.05
    fig = plot.summary_figure(plot.load_summary(tmp_path / "summary.csv"), truths)
    acc = _ax(fig, "frame accuracy")
    assert sum(p.get_height() for p in acc.patches) == 5
    assert "1 failed" in fig._suptitle.get_text()
    err = _ax(fig, "peg radius error").containers[0].lines[0].get_xdata()
    expected = [1e3 * (float(r["peg_radius"]) - truths[r["name"]]["peg_radius"]) for r in rows[:5]]
    np.testing.assert_allclose(err, expected, rtol=1e-6)
    ang = _ax(fig, "hole axis error").containers[0].lines[0].get_xdata()
    np.testing.assert_allclose(ang, np.arange(5), atol=1e-6)
    dist = _ax(fig, "hole centre error").containers[0].lines[0].get_xdata()
    np.testing.assert_allclose(dist, np.arange(5), atol=1e-9)


def test_summary_plot_without_truth(tmp_path):
    _summary(tmp_path, with_truth=False)
    fig = plot.summary_figure(plot.load_summary(tmp_path / "summary.csv"))
    vals = _ax(fig, "peg length").containers[0].lines[0].get_xdata()
    np.testing.assert_allclose(vals, 120.0)


def test_plot_cli_result_with_trial(tmp_path, capsys):
    res, trial = _synthetic()
    (tmp_path / "r.json").write_text(json.dumps(res))
    save_trial(tmp_path / "syn.npz", trial)
    out = tmp_path / "fig.png"
    assert main(["plot", str(tmp_path / "r.json"), "--trial", str(tmp_path / "syn.npz"), "--out", str(out)]) == 0
    assert mpimg.imread(out).shape[:2] == (900, 1200)
    assert "wrote" in capsys.readouterr().out


@pytest.mark.parametrize("case", ["missing", "not_json", "not_result", "no_diagnostics", "trial_mismatch",
                                  "bad_trial", "csv_not_summary", "csv_missing", "out_not_png", "no_truths"])
def test_plot_errors_exit_2(tmp_path, capsys, case):
    res, trial = _synthetic()
    src = tmp_path / "r.json"
    src.write_text(json.dumps(res))
    args = ["plot", str(src), "--out", str(tmp_path / "f.png")]
    expect = str(src)
    if case == "missing":
        args[1] = expect = str(tmp_path / "nope.json")
    elif case == "not_json":
        src.write_text("{not json")
    elif case == "not_result":
        src.write_text(json.dumps({"peg_radius": 1}))
        expect = "not a contactjax result"
    elif case == "no_diagnostics":
        src.write_text(json.dumps({k: v for k, v in res.items() if k != "diagnostics"}))
        expect = "no diagnostics"
    elif case == "trial_mismatch":
        short = make_trial(t=trial.t[:50], position=trial.position[:50], quaternion=trial.quaternion[:50], name="s")
        save_trial(tmp_path / "s.npz", short)
        args += ["--trial", str(tmp_path / "s.npz")]
        expect = "50 samples"
    elif case == "bad_trial":
        (tmp_path / "b.npz").write_bytes(b"garbage")
        args += ["--trial", str(tmp_path / "b.npz")]
        expect = "b.npz"
    elif case == "csv_not_summary":
        (tmp_path / "x.csv").write_text("a,b\n1,2\n")
        args[1] = str(tmp_path / "x.csv")
        expect = "not a batch summary.csv"
    elif case == "csv_missing":
        args[1] = expect = str(tmp_path / "none.csv")
    elif case == "out_not_png":
        args[3] = str(tmp_path / "f.pdf")
        expect = "must end in .png"
    elif case == "no_truths":
        _summary(tmp_path, with_truth=False)
        (tmp_path / "empty").mkdir()
        args = ["plot", str(tmp_path / "summary.csv"), "--trials", str(tmp_path / "empty"), "--out", str(tmp_path / "f.png")]
        expect = "no <name>.truth.json"
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and expect in err and "Traceback" not in err
    assert not (tmp_path / "f.png").exists()


def test_result_without_traces_still_plots_bands(tmp_path):
    """A "no contact" result keeps only analysis_t and a warning: bands and table, a note instead of traces."""
    res, _ = _synthetic()
    res["diagnostics"] = {"analysis_t": res["diagnostics"]["analysis_t"], "block": BLOCK, "warning": "no contact found"}
    res["states"] = [1] * len(res["states"])
    res["passes"] = {}
    (tmp_path / "r.json").write_text(json.dumps(res))
    fig = plot.result_figure(plot.load_result(tmp_path / "r.json"))
    assert "no contact found" in fig.axes[0].texts[0].get_text()
    _, rows = _band_axes(fig)
    assert list(rows) == ["estimate"]
