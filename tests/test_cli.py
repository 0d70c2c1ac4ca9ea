"""Tests of the command line (contactjax.cli): simulate, analyze, demo.

The two simulated trials are written once per module and analysed once by the
glob form; later tests reuse the compiled programs, so each further analysis
costs about a second.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from contactjax import cli
from contactjax.io import load_trial

PROP_KEYS = ("peg_radius", "peg_length", "hole_radius", "hole_center", "hole_axis")
STEMS = ["sim_000", "sim_001"]


def _strict_json_file(path: Path):
    def bad(c):
        raise ValueError(f"{path}: non-standard JSON constant {c}")

    return json.loads(path.read_text(encoding="utf-8"), parse_constant=bad)


def _assert_contract(d: dict, n_samples: int):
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
        assert v is None or (isinstance(v, list) and len(v) == 3 and all(math.isfinite(x) for x in v)), (k, v)
    if props["hole_axis"] is not None:
        assert np.linalg.norm(props["hole_axis"]) == pytest.approx(1.0, abs=1e-6)


# one worker for this file and the tests that analyse trials of the same lengths (test_batch,
# test_cli_readers, test_cli_tune, and one test each in test_bench_smoke, test_kinematics,
# test_readers, test_taskfile): conftest.py
pytestmark = pytest.mark.xdist_group("cli_trials")


def _no_temp_files(folder: Path):
    left = [p.name for p in folder.iterdir() if p.name.startswith(".") or p.suffix == ".tmp"]
    assert not left, left


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli") / "trials"
    rc = cli.main(["simulate", "--out", str(d), "--n", "2", "--seed", "3", "--rate", "50"])
    assert rc == 0
    return d


@pytest.fixture(scope="module")
def analyzed(sim_dir):
    """``analyze DIR/*.npz --out r`` (the glob is expanded by contactjax, not a shell)."""
    r = sim_dir.parent / "results_glob"
    rc = cli.main(["analyze", str(sim_dir / "*.npz"), "--out", str(r)])
    return rc, r


@pytest.fixture
def corrupt(tmp_path):
    bad = tmp_path / "broken_trial.npz"
    bad.write_text("this is a text file, not a numpy archive\n")
    return bad


# --------------------------------------------------------------------------- simulate


def test_simulate_writes_trials_and_truth(sim_dir):
    npz = sorted(p.name for p in sim_dir.glob("*.npz"))
    truth = sorted(p.name for p in sim_dir.glob("*.truth.json"))
    assert npz == [f"{s}.npz" for s in STEMS]
    assert truth == [f"{s}.truth.json" for s in STEMS]
    assert sorted(p.name for p in sim_dir.iterdir()) == sorted(npz + truth)
    for s in STEMS:
        tr = load_trial(sim_dir / f"{s}.npz")
        assert tr.rate == pytest.approx(50.0)
        assert tr.state is not None and tr.truth is not None
        assert set(PROP_KEYS) <= set(tr.truth)
        assert tr.truth["rate"] == 50.0


def test_simulate_is_reproducible(sim_dir, tmp_path):
    rc = cli.main(["simulate", "--out", str(tmp_path), "--n", "1", "--seed", "3", "--rate", "50"])
    assert rc == 0
    a, b = load_trial(tmp_path / "sim_000.npz"), load_trial(sim_dir / "sim_000.npz")
    np.testing.assert_array_equal(a.position, b.position)
    np.testing.assert_array_equal(a.state, b.state)


# --------------------------------------------------------------------------- analyze


def test_analyze_glob_writes_one_result_per_trial(sim_dir, analyzed, capsys):
    rc, r = analyzed
    assert rc == 0
    assert sorted(p.name for p in r.iterdir()) == [f"{s}.json" for s in STEMS]
    for s in STEMS:
        tr = load_trial(sim_dir / f"{s}.npz")
        d = _strict_json_file(r / f"{s}.json")
        _assert_contract(d, tr.n_samples)


def test_analyze_folder_matches_the_glob_form(sim_dir, analyzed, tmp_path, capsys):
    _, r_glob = analyzed
    out = tmp_path / "res"
    assert cli.main(["analyze", str(sim_dir), "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == [f"{s}.json" for s in STEMS]
    stdout = capsys.readouterr().out
    for s in STEMS:
        assert f"{s}.npz" in stdout
        d = _strict_json_file(out / f"{s}.json")
        _assert_contract(d, load_trial(sim_dir / f"{s}.npz").n_samples)
        assert d["states"] == _strict_json_file(r_glob / f"{s}.json")["states"]  # deterministic


def test_analyze_preset_rigid(sim_dir, tmp_path):
    out = tmp_path / "rigid"
    rc = cli.main(["analyze", str(sim_dir / "sim_000.npz"), "--out", str(out), "--preset", "rigid"])
    assert rc == 0
    assert [p.name for p in out.iterdir()] == ["sim_000.json"]
    d = _strict_json_file(out / "sim_000.json")
    _assert_contract(d, load_trial(sim_dir / "sim_000.npz").n_samples)
    assert d["config"]["preset"] == "rigid"


@pytest.mark.parametrize("command", ["analyze", "batch"])
@pytest.mark.parametrize("flag, value, key", [("--stride", "-0.1", "stride_s"), ("--window", "-1", "window_s")])
def test_impossible_setting_exits_2_naming_the_key(command, flag, value, key, tmp_path, capsys):
    """No traceback: the message names the AnalysisConfig key; nothing is analysed or written."""
    out = tmp_path / "res"
    rc = cli.main([command, str(tmp_path / "none.npz"), "--out", str(out), flag, value])
    assert rc == 2
    err = capsys.readouterr().err
    assert f"key '{key}'" in err and "Traceback" not in err, err
    assert not out.exists() or not any(out.iterdir())


def test_analyze_corrupt_file_exits_2_naming_it(corrupt, tmp_path, capsys):
    out = tmp_path / "res"
    rc = cli.main(["analyze", str(corrupt), "--out", str(out)])
    assert rc == 2
    err = capsys.readouterr().err
    assert "broken_trial.npz" in err
    assert "Traceback" not in err
    assert not (out / "broken_trial.json").exists()


def test_analyze_corrupt_file_in_a_subprocess(corrupt, tmp_path):
    out = tmp_path / "res"
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    proc = subprocess.run(
        [sys.executable, "-m", "contactjax.cli", "analyze", str(corrupt), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert str(corrupt) in proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    assert not (out / "broken_trial.json").exists()


def test_analyze_good_and_corrupt_together(sim_dir, corrupt, tmp_path, capsys):
    out = tmp_path / "res"
    rc = cli.main(["analyze", str(sim_dir / "sim_000.npz"), str(corrupt), "--out", str(out)])
    assert rc == 2  # one trial failed
    assert [p.name for p in out.iterdir()] == ["sim_000.json"]  # the good one is still written
    _no_temp_files(out)
    err = capsys.readouterr().err
    assert "broken_trial.npz" in err and "Traceback" not in err


def test_analyze_no_match_exits_2(tmp_path, capsys):
    rc = cli.main(["analyze", str(tmp_path / "nothing" / "*.npz"), "--out", str(tmp_path / "res")])
    assert rc == 2
    assert capsys.readouterr().err.strip()


def test_results_written_without_temp_files(analyzed):
    _, r = analyzed
    _no_temp_files(r)


# --------------------------------------------------------------------------- demo


def test_demo(tmp_path):
    pytest.importorskip("contactjax.demo")
    out = tmp_path / "demo"
    assert cli.main(["demo", "--out", str(out), "--n", "1"]) == 0
    results = sorted((out / "results").glob("*.json"))
    assert [p.name for p in results] == ["sim_000.json"]
    from contactjax.simulate import simulate_many

    (tr,) = simulate_many(1, 0)
    _assert_contract(_strict_json_file(results[0]), tr.n_samples)
    json.loads((out / "summary.json").read_text())
    fig = out / "fig_segmentation.png"
    assert fig.exists() and fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_every_option_of_every_command_says_what_it_is():
    """``contactjax CMD --help`` lists each option with a line of help: an option added without
    one (as ``simulate --n``/``--seed`` and the ``--preset`` and ``--noise`` choices were) fails."""
    import argparse

    parser = cli.build_parser()
    (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    assert set(sub.choices) >= {"demo", "simulate", "analyze", "convert", "batch", "tune", "plot"}
    missing = [
        f"{name} {'/'.join(a.option_strings) or a.dest}"
        for name, p in sub.choices.items()
        for a in p._actions
        if not isinstance(a, argparse._HelpAction) and not (a.help or "").strip()
    ]
    assert missing == []
