"""Tests of batch re-analysis: lock-step batching, sharding, buckets, summary, resume, SIGKILL.

References: the lock-step executor against direct calls of the same kernels; the
batch pipeline against :func:`contactjax.analyze` run trial by trial; a run killed
with SIGKILL and resumed against an uninterrupted run.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from contactjax import analyze
from contactjax.batch import BatchError, discover, run_batch, valid_result
from contactjax.io import load_trial, save_trial
from contactjax.lm import levenberg_marquardt
from contactjax.lockstep import Lockstep, batchable, local_devices
from contactjax.simulate import simulate_many

# ---------------------------------------------------------------- lock-step executor


def _exp_residuals(x, args):
    t, y = args
    return x[0] * jnp.exp(-x[1] * t) - y


@batchable(static_argnames=("max_iter",))
def _fit(x0, t, y, max_iter=40):
    res = levenberg_marquardt(_exp_residuals, x0, (t, y), max_iter=max_iter)
    return res.x, res.cost


def _problem(seed, m):
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 2.0, m)
    a, k = 1.0 + rng.random(), 0.5 + rng.random()
    return t, a * np.exp(-k * t) + 0.01 * rng.standard_normal(m)


def _job(seed, m):
    """Python control flow around two kernel calls, as the pipeline does."""

    def run():
        t, y = _problem(seed, m)
        x, c = _fit(jnp.array([1.0, 1.0]), t, y)
        if float(c) > 1.0:  # data-dependent branch between kernel calls
            raise AssertionError("unexpected")
        x2, c2 = _fit(x * 0.9, t, y, max_iter=10)
        if seed == 3:
            raise RuntimeError("job 3 fails on purpose")
        return np.asarray(x2), float(c2)

    return run


def _lockstep_check():
    sizes = [30, 30, 30, 30, 45, 45, 30]
    direct = []
    for s, m in enumerate(sizes):
        try:
            direct.append(_job(s, m)())
        except RuntimeError as e:
            direct.append(e)
    ex = Lockstep()
    out = ex.run([_job(s, m) for s, m in enumerate(sizes)])
    for s, (d, o) in enumerate(zip(direct, out)):
        if s == 3:
            assert isinstance(o, RuntimeError) and "on purpose" in str(o)
            continue
        np.testing.assert_allclose(o[0], d[0], rtol=1e-12, atol=1e-14)
        assert o[1] == pytest.approx(d[1], rel=1e-10, abs=1e-16)
    # calls were grouped: 7 jobs x 2 kernel calls in far fewer groups, split by shape and static args
    assert ex.stats["lanes"] == 2 * len(sizes) - 1 or ex.stats["lanes"] == 2 * len(sizes)
    assert ex.stats["groups"] <= 6
    print("LOCKSTEP OK")


def test_lockstep_matches_direct_calls_and_isolates_failures():
    """In a child process: JAX driven from several Python threads at once stays out of the
    test run's own process (XLA's CPU client was seen to wedge later in such a process)."""
    code = f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); import test_batch as tb; tb._lockstep_check()"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "LOCKSTEP OK" in proc.stdout


def test_lockstep_outside_a_batch_is_plain_jit():
    t, y = _problem(0, 20)
    x, c = _fit(jnp.array([1.0, 1.0]), t, y)
    x_ref, c_ref = _fit.jitted(jnp.array([1.0, 1.0]), t, y)
    np.testing.assert_array_equal(np.asarray(x), np.asarray(x_ref))



def _sum_sq(x):
    return jnp.sum(x * x, axis=0)


def test_lockstep_groups_keep_the_kernels_vector_width_cap(monkeypatch):
    """A kernel's ``max_vector_width`` (``batchable``) also caps the vmapped program a
    Lockstep group runs it in, not only its single-trial ``jit`` (stop 27's 'lockstep
    programs do not get the width cap'). The width is set to 512 through the environment,
    so the check runs on machines without AVX-512 too; the group is executed directly, in
    this thread (no Lockstep worker threads)."""
    from contactjax import determinism
    from contactjax.lockstep import _Request

    monkeypatch.setenv(determinism.VECTOR_ENV, "512")
    determinism.compiler_options.cache_clear()
    try:
        if determinism.VECTOR_OPTION not in determinism.compiler_options():
            pytest.skip("this jaxlib does not take the vector-width option")
        capped = batchable(_sum_sq, max_vector_width=256)
        free = batchable(lambda x: _sum_sq(x))
        xs = [np.random.default_rng(i).normal(size=(21, 40)) for i in range(3)]
        for kern, want in ((capped, "256"), (free, "512")):
            ex = Lockstep()
            reqs = [_Request(fn=kern.raw, jitted=kern.jitted, args=(x,), static=()) for x in xs]
            out = ex._execute(reqs)
            assert ex.stats == {"groups": 1, "lanes": 3, "padded_lanes": 1}
            (prog,) = ex._compiled.values()
            assert prog.options()[determinism.VECTOR_OPTION] == want
            for x, o in zip(xs, out):
                np.testing.assert_allclose(np.asarray(o), np.sum(x * x, axis=0), rtol=1e-13)
    finally:
        determinism.compiler_options.cache_clear()  # recomputed from the restored environment


def test_kernel_timer_counts_calls_and_keeps_results():
    from contactjax.lockstep import _local, kernel_timer

    t, y = _problem(1, 25)
    ref = _fit.jitted(jnp.array([1.0, 1.0]), t, y)
    with kernel_timer() as totals:
        out = _fit(jnp.array([1.0, 1.0]), t, y)
        _fit(jnp.array([1.0, 1.0]), t, y, max_iter=5)
    np.testing.assert_array_equal(np.asarray(out[0]), np.asarray(ref[0]))
    (name, (seconds, calls)), = totals.items()
    assert name.endswith("_fit") and calls == 2 and seconds > 0
    assert getattr(_local, "lockstep", None) is None  # the thread is back to plain jit


def test_local_devices_error_names_the_flag():
    with pytest.raises(ValueError, match="xla_force_host_platform_device_count"):
        local_devices(len(jax.local_devices()) + 1)


SHARD_SCRIPT = textwrap.dedent(
    """
    import sys, numpy as np, jax
    sys.path.insert(0, {tests!r})
    import test_batch as tb
    from contactjax.lockstep import Lockstep
    assert len(jax.local_devices()) == 4, jax.local_devices()
    jobs = lambda: [tb._job(s, m) for s, m in enumerate([30] * 6 + [45] * 3)]
    one = Lockstep(jax.local_devices()[:1]).run(jobs())
    four = Lockstep(jax.local_devices()).run(jobs())
    for a, b in zip(one, four):
        if isinstance(a, Exception):
            assert type(a) is type(b)
            continue
        assert np.array_equal(a[0], b[0]) and a[1] == b[1], (a, b)
    print("IDENTICAL")
    """
)


def test_sharded_over_four_host_devices_is_identical_to_one():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4")
    code = SHARD_SCRIPT.format(tests=str(Path(__file__).parent))
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "IDENTICAL" in proc.stdout


# ---------------------------------------------------------------- batch pipeline

PROPS = ("peg_radius", "peg_length", "hole_radius", "hole_center", "hole_axis")


def _same_result(a: dict, b: dict, rtol=1e-7, atol=1e-9):
    """Same states; properties equal to 1e-9 m. Not bitwise: a trial batched with other
    trials runs its kernels in a different vmap group, which reorders floating-point
    work; the LM stops at its tolerance, so results differ in the last ~7 digits."""
    assert a["states"] == b["states"]
    for k in PROPS:
        x, y = a["properties"][k], b["properties"][k]
        assert (x is None) == (y is None), k
        if x is not None:
            np.testing.assert_allclose(x, y, rtol=rtol, atol=atol, err_msg=k)


# On test_cli's worker (xdist group, conftest.py): these are test_cli's two trials (seed 3,
# 50 Hz) and a third in the first one's length bucket (600 and 706 samples: 768; 1201:
# 1280), so whichever of the files runs first compiles the two buckets' programs and the
# other reuses them (each new bucket is ~3 min of CPU on a 2-core machine, the suite's
# main cost).
pytestmark = pytest.mark.xdist_group("cli_trials")


@pytest.fixture(scope="module")
def trial_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("batch") / "trials"
    d.mkdir()
    for tr in simulate_many(3, seed=3, noise="medium", rate=50.0):
        save_trial(d / f"{tr.name}.npz", tr)
    (d / "zz_broken.npz").write_bytes(b"PK\x03\x04 truncated")
    return d


@pytest.fixture(scope="module")
def batch_run(trial_dir):
    out = trial_dir.parent / "out"
    outcomes = run_batch([trial_dir], out, progress=False)  # the CPU default: one trial at a time
    return out, outcomes


def test_batch_writes_results_summary_and_isolates_a_broken_file(trial_dir, batch_run):
    out, outcomes = batch_run
    status = {o.name: o.status for o in outcomes}
    assert status == {"sim_000": "ok", "sim_001": "ok", "sim_002": "ok", "zz_broken": "failed"}
    broken = [o for o in outcomes if o.name == "zz_broken"][0]
    assert "zz_broken.npz" in broken.error
    rows = list(csv.DictReader((out / "summary.csv").open()))
    assert [r["name"] for r in rows] == ["sim_000", "sim_001", "sim_002", "zz_broken"]
    for r in rows[:3]:
        assert r["status"] == "ok" and r["error"] == ""
        tr = load_trial(trial_dir / f"{r['name']}.npz")
        assert int(r["samples"]) == tr.n_samples
        assert r["states_found"].startswith(str(json.loads((out / f"{r['name']}.json").read_text())["states"][0]))
        assert 0.0 <= float(r["frame_accuracy"]) <= 1.0, r
        assert float(r["time_s"]) > 0, r
        res = json.loads((out / f"{r['name']}.json").read_text())
        radius = res["properties"]["peg_radius"]
        assert r["peg_radius"] == ("" if radius is None else f"{radius:.9g}"), r
    assert sum(r["peg_radius"] != "" for r in rows[:3]) >= 2, rows
    assert rows[3]["status"] == "failed" and "zz_broken.npz" in rows[3]["error"]
    assert not [p for p in out.iterdir() if p.suffix == ".tmp" or p.name.startswith(".")]


def test_batch_results_equal_trial_by_trial_analysis(trial_dir, batch_run):
    out, _ = batch_run
    for name in ("sim_000", "sim_002"):
        ref = analyze(load_trial(trial_dir / f"{name}.npz")).to_dict()
        got = json.loads((out / f"{name}.json").read_text())
        _same_result(got, ref)


def test_resume_skips_valid_results_and_redoes_bad_ones(trial_dir, batch_run, tmp_path):
    out, _ = batch_run
    res = tmp_path / "out"
    res.mkdir()
    for name in ("sim_000", "sim_001"):
        (res / f"{name}.json").write_text((out / f"{name}.json").read_text())
    (res / "sim_001.json").write_text('{"states": [1, 2')  # a result cut off mid-write
    outcomes = run_batch([trial_dir], res, resume=True, progress=False)
    status = {o.name: o.status for o in outcomes}
    assert status == {"sim_000": "resumed", "sim_001": "ok", "sim_002": "ok", "zz_broken": "failed"}
    for name in ("sim_000", "sim_001", "sim_002"):
        _same_result(json.loads((res / f"{name}.json").read_text()), json.loads((out / f"{name}.json").read_text()))
    rows = {r["name"]: r for r in csv.DictReader((res / "summary.csv").open())}
    assert rows["sim_000"]["status"] == "resumed" and rows["sim_000"]["peg_radius"]


def test_compiled_programs_are_released_between_buckets(trial_dir, batch_run, tmp_path, monkeypatch):
    """run_batch offers to drop compiled programs before each length bucket (a batch over
    many buckets would otherwise pass Linux's cap on memory mappings, contactjax.mappings);
    here the second bucket's offer really clears the caches (the first's would make both
    buckets compile again, ~3 min of CPU each), and the results stay the same."""
    import contactjax.batch as batch_mod
    from contactjax import mappings

    out, _ = batch_run
    calls, cleared = [], []

    def release():
        calls.append(mappings.map_count())
        if len(calls) == 2:
            cleared.append(mappings.release_compiled_programs(limit=0))
        return bool(cleared)

    monkeypatch.setattr(batch_mod, "release_compiled_programs", release)
    res = tmp_path / "out"
    run_batch([trial_dir / "sim_000.npz", trial_dir / "sim_001.npz"], res, progress=False)
    rows = list(csv.DictReader((res / "summary.csv").open()))
    assert [r["status"] for r in rows] == ["ok", "ok"]
    assert len(calls) == len({r["bucket"] for r in rows}) == 2 and cleared == [True]
    for r in rows:
        _same_result(json.loads((res / f"{r['name']}.json").read_text()),
                     json.loads((out / f"{r['name']}.json").read_text()))


def test_summary_is_written_after_the_first_chunk_then_every_few_seconds(trial_dir, tmp_path, monkeypatch):
    """summary.csv is rewritten whole; after every one of many trials that is quadratic work.
    The analysis is replaced by a stand-in Result, so only run_batch's bookkeeping runs."""
    import contactjax.batch as batch_mod
    from contactjax.results import Result

    def fake_job(trial, cfg, hmm):
        n = trial.t.shape[0]
        return lambda: Result(name=trial.name, states=np.ones(n, int), properties={}, uncertainties={})

    written = []
    real_write = batch_mod.write_summary
    monkeypatch.setattr(batch_mod, "_job", fake_job)
    monkeypatch.setattr(batch_mod, "write_summary", lambda path, rows: (written.append(len(rows)), real_write(path, rows)))
    trials = [trial_dir / f"sim_00{i}.npz" for i in range(3)]
    for every, want in ((1e9, [1, 3]), (0.0, [1, 2, 3, 3])):
        written.clear()
        monkeypatch.setattr(batch_mod, "SUMMARY_EVERY_S", every)
        out = tmp_path / f"every_{every:g}"
        outcomes = run_batch(trials, out, progress=False)
        assert [o.status for o in outcomes] == ["ok"] * 3
        assert written == want, (every, written)
        rows = list(csv.DictReader((out / "summary.csv").open()))
        assert [r["name"] for r in rows] == ["sim_000", "sim_001", "sim_002"]
        assert sorted(p.name for p in out.glob("*.json")) == ["sim_000.json", "sim_001.json", "sim_002.json"]


def test_trials_past_the_memory_cap_are_loaded_again_for_their_analysis(trial_dir, tmp_path, monkeypatch):
    """With KEEP_LOADED_BYTES = 0 every trial is let go after discovery and loaded again when
    its chunk runs: each is loaded twice, each analysis sees its own trial, and a file that
    breaks in between is reported as failed while the others finish."""
    import contactjax.batch as batch_mod
    from contactjax.results import Result

    seen = []

    def fake_job(trial, cfg, hmm):
        seen.append(trial.name)
        # the stand-in result carries the trial's own labels: the summary's accuracy is 1
        return lambda: Result(name=trial.name, states=trial.state, properties={}, uncertainties={})

    trials = tmp_path / "trials"
    trials.mkdir()
    for name in ("sim_000", "sim_001", "sim_002"):
        shutil.copy(trial_dir / f"{name}.npz", trials / f"{name}.npz")
    loads = []

    def loader(path):
        loads.append(path.stem)
        if path.stem == "sim_001" and loads.count("sim_001") == 2:
            path.write_bytes(b"PK\x03\x04 truncated")  # broken after discovery
        return load_trial(path)

    monkeypatch.setattr(batch_mod, "_job", fake_job)
    monkeypatch.setattr(batch_mod, "KEEP_LOADED_BYTES", 0)
    outcomes = run_batch([trials], tmp_path / "out", progress=False, loader=loader)
    status = {o.name: o.status for o in outcomes}
    assert status == {"sim_000": "ok", "sim_001": "failed", "sim_002": "ok"}
    assert "when loaded again" in [o for o in outcomes if o.name == "sim_001"][0].error
    assert sorted(loads) == ["sim_000", "sim_000", "sim_001", "sim_001", "sim_002", "sim_002"]
    assert sorted(seen) == ["sim_000", "sim_002"]
    rows = {r["name"]: r for r in csv.DictReader((tmp_path / "out" / "summary.csv").open())}
    assert rows["sim_001"]["status"] == "failed"
    for name in ("sim_000", "sim_002"):
        assert float(rows[name]["frame_accuracy"]) == 1.0
        assert int(rows[name]["samples"]) == load_trial(trial_dir / f"{name}.npz").n_samples
    # under the cap (the default, 1 GiB) each trial is loaded once
    loads.clear()
    monkeypatch.setattr(batch_mod, "KEEP_LOADED_BYTES", 1 << 30)
    run_batch([trial_dir / "sim_000.npz", trial_dir / "sim_002.npz"], tmp_path / "out2", progress=False,
              loader=loader)
    assert sorted(loads) == ["sim_000", "sim_002"]


def test_valid_result_checks_length_and_labels(tmp_path):
    p = tmp_path / "r.json"
    p.write_text(json.dumps({"states": [1, 2, 2], "properties": {}}))
    assert valid_result(p, 3) is not None
    assert valid_result(p, 4) is None
    p.write_text(json.dumps({"states": [1, 5, 2], "properties": {}}))
    assert valid_result(p, 3) is None
    assert valid_result(tmp_path / "missing.json", 3) is None


def test_discover_errors_and_dedup(trial_dir, tmp_path):
    files = discover([trial_dir, trial_dir / "sim_000.npz", str(trial_dir / "sim_*.npz")])
    assert [f.name for f in files] == ["sim_000.npz", "sim_001.npz", "sim_002.npz", "zz_broken.npz"]
    with pytest.raises(BatchError, match="matches no files"):
        discover([str(tmp_path / "*.npz")])
    with pytest.raises(BatchError, match="file not found"):
        discover([tmp_path / "nope.npz"])
    with pytest.raises(BatchError, match="no trial files"):
        discover([tmp_path])


def test_sigkill_then_resume_equals_uninterrupted_run(trial_dir, batch_run, tmp_path):
    """Kill ``contactjax batch`` with SIGKILL after its first chunk, resume, compare.

    Same (default) ``--chunk`` as the uninterrupted run, so every trial runs in the same
    lock-step group as there (resume regroups each bucket's remaining trials from its start)."""
    ref, _ = batch_run
    # three trials of one length bucket (sim_003 a copy of sim_002) and the broken file: each
    # of the two processes then traces one bucket's programs (their compiled code comes from
    # the run's disk cache), and the kill may land after the first or the second chunk
    trials = tmp_path / "trials"
    trials.mkdir()
    for src, name in (("sim_000", "sim_000"), ("sim_002", "sim_002"), ("sim_002", "sim_003"), ("zz_broken", "zz_broken")):
        shutil.copy(trial_dir / f"{src}.npz", trials / f"{name}.npz")
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "contactjax.cli", "batch", str(trials), "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 900  # a bound on a hung child, not a speed limit
        while time.monotonic() < deadline and proc.poll() is None:
            if (out / "summary.csv").is_file():  # written after each chunk's results
                break
            time.sleep(0.05)
        assert proc.poll() is None, "the run ended before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    done_before = sorted(p.stem for p in out.glob("sim_*.json"))
    assert done_before in (["sim_000"], ["sim_000", "sim_002"])
    rc = subprocess.run(cmd + ["--resume"], capture_output=True, text=True, timeout=900)
    assert rc.returncode == 2, rc.stderr[-2000:]  # the broken file still fails, and says so
    assert "zz_broken.npz" in rc.stderr
    rows = {r["name"]: r for r in csv.DictReader((out / "summary.csv").open())}
    for name in done_before:
        assert rows[name]["status"] == "resumed"
    for name, src in (("sim_000", "sim_000"), ("sim_002", "sim_002"), ("sim_003", "sim_002")):
        _same_result(json.loads((out / f"{name}.json").read_text()), json.loads((ref / f"{src}.json").read_text()))


# slow (2.5 min on a 2-core machine without AVX-512: each pinned process traces its bucket's
# programs again). Also run by: python benchmarks/bench_batch.py --processes 2 --cli-too (the
# worker path, every trial's result checked against one process's, then this command end to end)
# and the slow test_bench_smoke.py::test_bench_batch_over_two_processes_gives_the_one_process_results
@pytest.mark.slow
def test_two_processes_give_the_one_process_results_and_one_summary(trial_dir, batch_run, tmp_path):
    """``contactjax batch --processes 2``: two pinned JAX processes (jax.distributed on this
    machine), each taking every second file, against the one-process run: the same result
    files (bitwise, timings apart: each trial runs the same programs alone), one summary
    in input order, the per-process summaries gone, the broken file reported. Two trials of
    one length bucket and the broken file, so each process traces one bucket's programs."""
    ref, _ = batch_run
    trials = tmp_path / "trials"
    trials.mkdir()
    names = ("sim_000", "sim_001", "zz_broken")
    for name in names:
        shutil.copy(trial_dir / f"{name}.npz", trials / f"{name}.npz")
    out = tmp_path / "two"
    cmd = [sys.executable, "-m", "contactjax.cli", "batch", str(trials), "--out", str(out), "--processes", "2"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)  # a hang guard
    assert proc.returncode == 2, proc.stderr[-3000:]  # the broken file fails, the others do not
    assert "zz_broken.npz" in proc.stderr
    assert "2 analysed, 0 resumed, 1 failed" in proc.stdout
    assert sorted(p.name for p in out.iterdir()) == ["sim_000.json", "sim_001.json", "summary.csv"]
    for name in names[:2]:
        got, want = (json.loads((d / f"{name}.json").read_text()) for d in (out, ref))
        got.pop("timings"), want.pop("timings")
        assert got == want, name
    rows = list(csv.DictReader((out / "summary.csv").open()))
    ref_rows = {r["name"]: r for r in csv.DictReader((ref / "summary.csv").open())}
    assert [r["name"] for r in rows] == list(names)
    assert rows[2]["status"] == "failed" and str(trials / "zz_broken.npz") in rows[2]["error"]
    for r in rows:
        q = ref_rows[r["name"]]
        for row in (r, q):
            row.pop("time_s"), row.pop("path"), row.pop("error")  # other folder: other path
        assert r == q


@pytest.mark.slow  # also run by: python benchmarks/bench_batch.py --chunk 16
def test_lockstep_pipeline_in_chunks_of_two_equals_one_at_a_time(trial_dir, batch_run, tmp_path):
    out, _ = batch_run
    res = tmp_path / "chunked"
    outcomes = run_batch([trial_dir], res, chunk=2, progress=False)
    assert [o.status for o in outcomes] == ["ok", "ok", "ok", "failed"]
    for name in ("sim_000", "sim_001", "sim_002"):
        _same_result(json.loads((res / f"{name}.json").read_text()), json.loads((out / f"{name}.json").read_text()))
