"""Tests of ``contactjax tune`` and ``contactjax analyze --hmm`` (contactjax.cli).

Uses the same two simulated trials as tests/test_cli.py (``--n 2 --seed 3 --rate
50``) and runs on test_cli's worker (xdist group ``cli_trials``, conftest.py), so the
analysis programs are compiled once for both files; the tuning itself runs for a few
epochs only.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from contactjax import cli, hmm_model
from contactjax.io import load_trial

pytestmark = pytest.mark.xdist_group("cli_trials")


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli_tune") / "trials"
    assert cli.main(["simulate", "--out", str(d), "--n", "2", "--seed", "3", "--rate", "50"]) == 0
    return d


@pytest.fixture(scope="module")
def tuned(sim_dir):
    out = sim_dir.parent / "models" / "hmm.json"
    rc = cli.main(["tune", str(sim_dir), "--out", str(out), "--objective", "conditional", "--epochs", "4", "--lr", "0.05"])
    return rc, out


def test_tune_writes_model_and_convergence_plot(tuned, capsys):
    rc, out = tuned
    assert rc == 0
    model = hmm_model.load_hmm(out)
    default = hmm_model.default_hmm()
    # tuned: the parameters moved, the structural zero did not
    assert not np.allclose(np.asarray(model.means), np.asarray(default.means))
    assert model.transition_matrix(0.02)[1, 3] == 0.0
    png = out.with_name("hmm.convergence.png")
    head = png.read_bytes()[:8]
    assert head == b"\x89PNG\r\n\x1a\n"
    d = json.loads(out.read_text())
    assert d["format"] == "contactjax.TaskHMM" and len(d["means"]) == 4


def test_analyze_with_tuned_hmm(tuned, sim_dir, tmp_path):
    rc, model_path = tuned
    assert rc == 0
    trial = sim_dir / "sim_000.npz"
    assert cli.main(["analyze", str(trial), "--out", str(tmp_path), "--hmm", str(model_path)]) == 0
    states = json.loads((tmp_path / "sim_000.json").read_text())["states"]
    assert len(states) == load_trial(trial).n_samples and set(states) <= {1, 2, 3, 4}


def test_analyze_bad_hmm_file(sim_dir, tmp_path, capsys):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": "contactjax.TaskHMM", "version": 1}))
    rc = cli.main(["analyze", str(sim_dir / "sim_000.npz"), "--out", str(tmp_path / "r"), "--hmm", str(bad)])
    assert rc == 2
    err = capsys.readouterr().err
    assert "bad.json" in err and "missing" in err and "Traceback" not in err


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--out", "{tmp}/m.txt"], "must end in .json"),
        (["--out", "{tmp}/m.json", "--epochs", "0"], "--epochs 0"),
        (["--out", "{tmp}/m.json", "--lr", "-1"], "--lr -1"),
        (["--out", "{tmp}/m.json", "--start", "{tmp}/nope.json"], "nope.json"),
    ],
)
def test_tune_user_errors_exit_2(sim_dir, tmp_path, capsys, extra, needle):
    args = ["tune", str(sim_dir / "sim_000.npz")] + [a.format(tmp=tmp_path) for a in extra]
    assert cli.main(args) == 2
    assert needle in capsys.readouterr().err


def test_tune_no_matching_trials(tmp_path, capsys):
    assert cli.main(["tune", str(tmp_path / "*.npz"), "--out", str(tmp_path / "m.json")]) == 2
    assert "no trial files matched" in capsys.readouterr().err
