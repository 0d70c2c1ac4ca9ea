"""Smoke test of the benchmark scripts' cores on tiny sizes, so the scripts cannot rot.

``benchmarks/bench_hmm.py``: one single-sequence and one batched case, K = 4 and the
min-duration-expanded chain (m = 2, K = 8), ours vs hmmlearn vs dynamax; the script's
own check (identical Viterbi paths, log-likelihoods within 1e-9 relative, posteriors
within 1e-6 / 1e-5) must pass and the markdown table must render. Timings are not
checked.
"""

from __future__ import annotations

import importlib.util
import json
import pathlib

import numpy as np
import pytest

import contactjax  # noqa: F401  (float64)

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _load(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("m", [1, 2])
def test_bench_hmm_core_agrees_with_references(m):
    pytest.importorskip("hmmlearn")
    pytest.importorskip("dynamax")
    B = _load("bench_hmm")
    rng = np.random.default_rng(m)
    pi, A, state_of = B.make_model(m)
    assert pi.shape[0] == 4 * m and np.allclose(A.sum(axis=1), 1.0)
    rows = []
    for batch in (None, 3):
        le, _ = B.sample_log_emissions(rng, pi, A, state_of, 80, batch)
        row = B.run_case("smoke", pi, A, le, repeats=1)
        assert B.check_row(row) == []
        assert row["viterbi_paths_equal_hmmlearn"] and row["viterbi_paths_equal_dynamax"]
        if batch:  # the read-only loop's running maximum is checked, and a wrong one reported
            assert row["read_floor_1"]["value_ok"] is True and row["read_floor_1"]["steady_s"] > 0
            bad = dict(row, read_floor_1=dict(row["read_floor_1"], value_ok=False))
            assert B.check_row(bad) == [f"smoke K={4 * m}: read_floor_1: wrong maximum"]
        else:
            assert not any(k.startswith("read_floor") for k in row)
        rows.append(row)
    table = B.table(rows)
    assert table.count("\n") == 1 + 2 * len(rows)


def test_check_cpu_concurrency_script_runs_and_reports(tmp_path):
    """`benchmarks/check_cpu_concurrency.py` on a size that has always run concurrently
    here (16 windows): both threads finish every call, the JSON says so, exit status 0."""
    import subprocess
    import sys

    out = tmp_path / "c.json"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "check_cpu_concurrency.py"), "--windows", "16",
         "--calls", "2", "--timeout", "120", "--json", str(out)],
        capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    rep = json.loads(out.read_text())
    assert rep == json.loads(proc.stdout.strip().splitlines()[-1])
    assert rep["mode"] == "threads" and rep["windows"] == 16 and not rep["hung"]
    assert rep["calls_done"] == [2, 2]


def test_bench_hmm_sharded_row_decodes_the_same_paths(tmp_path):
    """`bench_hmm.py --devices 2` (two CPU host devices, set before JAX starts in the
    script's own process): the K = 4 batch gets a sharded row whose paths equal
    hmmlearn's, and the script's checks pass (exit 0)."""
    pytest.importorskip("hmmlearn")
    import subprocess
    import sys

    out = tmp_path / "h.json"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "bench_hmm.py"), "--quick", "--devices", "2", "--no-fb",
         "--no-dynamax", "--singles", "", "--singles-k48", "", "--out", str(out)],
        capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    rows = json.loads(out.read_text())["rows"]
    k4 = [r for r in rows if r["case"].startswith("batch") and r["shape"][-1] == 4]
    assert len(k4) == 1 and k4[0]["viterbi_sharded"]["devices"] == 2
    assert k4[0]["viterbi_sharded_paths_equal_hmmlearn"] is True
    assert k4[0]["read_floor_2"]["devices"] == 2 and k4[0]["read_floor_2"]["value_ok"] is True
    assert "Viterbi, sharded" in proc.stdout and "only reads each step's emissions" in proc.stdout


def test_bench_results_io_writes_the_same_bytes_as_the_standard_library(tmp_path, capsys):
    """`benchmarks/bench_results_io.py --synthetic` on a short stand-in trial: both writers'
    files are byte-identical (the script's own check, exit status 0) and the table renders."""

    B = _load("bench_results_io")
    out = tmp_path / "io.json"
    assert B.main(["--synthetic", "--trials", "2", "--duration", "8", "--repeats", "1", "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert [r["diagnostics"] for r in rep["rows"]] == [False, True]
    assert all(r["identical"] for r in rep["rows"])
    assert rep["rows"][1]["bytes"] > rep["rows"][0]["bytes"]
    assert capsys.readouterr().out.count("\n| ") == 3


# on test_cli's worker (conftest.py), after test_batch's trials: the programs of their 768
# bucket are then in the run's disk cache when this runs (14-22 s), not compiled again
# alongside (~90 s, whenever this ran before them on another worker)
@pytest.mark.xdist_group("cli_trials")
def test_bench_batch_runs_the_batch_and_reports_its_rows(tmp_path, capsys):
    """`benchmarks/bench_batch.py` on two short trials, one process: the warm-up, the plain
    analyze() loop baseline and the timed `run_batch` (which raises if any trial fails) all run,
    and the JSON and the table report what was timed. Timings are not checked, only that they
    are consistent with each other (the headline figures in README come from this script)."""

    B = _load("bench_batch")
    out = tmp_path / "bb.json"
    # 14 s at 50 Hz: 700 samples, the length bucket (768) of test_cli's first trial, so the
    # pipeline's programs are compiled once for both (through the run's disk cache), whichever
    # test runs first
    args = ["--sizes", "2", "--baseline", "1", "--duration", "14", "--rate", "50", "--distinct", "1"]
    assert B.main(args + ["--out", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["info"]["trial"] == "14 s at 50 Hz" and rep["info"]["devices"] == 1
    (row,) = rep["rows"]
    assert row["trials"] == 2 and "processes" not in row
    assert row["seconds"] > 0 and row["trials_per_s"] == pytest.approx(2 / row["seconds"])
    assert row["speedup_vs_loop"] == pytest.approx(rep["baseline_s_per_trial"] / (row["seconds"] / 2))
    assert rep["compile_s"] >= 0 and rep["baseline_s_per_trial"] > 0
    text = capsys.readouterr().out
    assert "| 2 | 1 |" in text and "target 1,000 trials" in text


def test_bench_estimator_runs_and_its_own_checks_hold(tmp_path, capsys):
    """bench_estimator.py end to end on 64 windows (no optimistix, no scaling table): its JSON
    holds every row, the hand-written numpy Jacobians agree with jax.jacfwd, our costs
    recomputed in numpy agree with the solvers' rms, and the closed-form inserted model is at
    the tight scipy reference's minimum on every checked window."""
    pytest.importorskip("scipy")
    B = _load("bench_estimator")
    out = tmp_path / "est.json"
    B.main(["--windows", "64", "--chunk", "32", "--quality-windows", "16", "--scipy-windows", "4",
            "--repeats", "1", "--scipy-repeats", "1", "--face-iters-extra", "0", "--scaling", "",
            "--no-optimistix", "--out", str(out)])
    text = capsys.readouterr().out
    assert "| ours fit_face_windows varpro (m2) |" in text and "| scipy lm loop (m2) |" in text
    d = json.loads(out.read_text())
    assert d["windows"]["N"] == 64
    assert d["jacobian"]["max_rel_err_vs_jacfwd"] < 1e-8
    ours = d["ours"]
    assert ours["cost_vs_rms_max_rel"]["face"] < 1e-6
    assert max(ours["cost_vs_rms_max_rel"]["wall"], ours["cost_vs_rms_max_rel"]["inserted"]) < 1e-9
    assert ours["normal_check_max_abs"] < 1e-12
    assert ours["quality"]["inserted"]["all"]["n"] == 16
    assert ours["quality"]["inserted"]["all"]["match"] == 1.0
    for row in ("face", "hole", "total"):
        assert ours[row]["fits_per_s"] > 0 and ours[row]["ratio_vs_scipy"] > 0


@pytest.mark.slow  # bench_batch.py --processes 2 runs the same path on 1,000 trials
def test_bench_batch_over_two_processes_gives_the_one_process_results(tmp_path, capsys):
    """`benchmarks/bench_batch.py --processes 2` on four short trials: two pinned JAX
    processes each warm up, wait for the other and time their half. The row accounts for
    every trial in the two shares, its span covers both, and every result equals the
    one-process run's (the script's own check; it would exit 1 otherwise)."""

    B = _load("bench_batch")
    out = tmp_path / "bb.json"
    args = ["--sizes", "4", "--baseline", "1", "--duration", "8", "--distinct", "2", "--processes", "2"]
    assert B.main(args + ["--out", str(out)]) == 0
    rep = json.loads(out.read_text())
    one, two = rep["rows"]
    assert "processes" not in one and two["processes"] == 2 and two["trials"] == 4
    parts = two["per_process"]
    assert sorted(p["process"] for p in parts) == [0, 1]
    assert [p["trials"] for p in parts] == [2, 2] and all(p["failed"] == [] for p in parts)
    span = max(p["end"] for p in parts) - min(p["start"] for p in parts)
    assert two["seconds"] == pytest.approx(span)
    assert two["results_differ_from_one_process"] == []
    assert "identical to one process's" in capsys.readouterr().out


def test_bench_batch_differing_results_names_the_trials(tmp_path):
    """bench_batch's check of the processes' results against one process's: equal files but
    for their timings pass; a changed state, a missing file and an extra file are named."""

    B = _load("bench_batch")
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    base = {"name": "x", "states": [1, 2, 2], "timings": {"total_s": 1.0}}
    for name in ("t0", "t1", "t2"):
        (a / f"{name}.json").write_text(json.dumps(dict(base, name=name)))
        (b / f"{name}.json").write_text(json.dumps(dict(base, name=name, timings={"total_s": 2.0})))
    assert B.differing_results(a, b) == []
    (b / "t1.json").write_text(json.dumps(dict(base, name="t1", states=[1, 2, 3])))
    (b / "t2.json").unlink()
    (b / "t3.json").write_text(json.dumps(dict(base, name="t3")))
    assert B.differing_results(a, b) == ["t1", "t2", "t3"]
