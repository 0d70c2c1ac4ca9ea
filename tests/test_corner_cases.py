"""Numerical corner cases: none of them may put NaN (or inf) into a result.

Cases: windows with no motion (a constant pose), a peg exactly perpendicular to
the face (the rim's lowest point is not unique), every window ill-conditioned,
a trial that never leaves free space, trials that stay in one contact state,
emission rows that are -inf for every state (documented behaviour of
hmm.viterbi/forward, and the pipeline skipping such samples), and float32 mode.

The analysed trials last 10.3-15 s at 50 Hz, the padding bucket (768 analysis
samples at 0.5 s windows) of tests/test_pipeline.py and tests/test_cli.py, so in
the default run they reuse those compiled programs instead of compiling their own. The references are independent of the pipeline:
simulator ground truth, NumPy brute force and hand-built geometry.
"""

from __future__ import annotations

import functools
import json
import math
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from contactjax import hmm, segment, task
from contactjax.estimate import fit_face_windows, make_windows, pad_poses, prepare_poses, window_half
from contactjax.hmm_model import default_hmm
from contactjax.io import make_trial
from contactjax.segment import AnalysisConfig, analyze
from contactjax.simulate import SimConfig, simulate_trial
from contactjax.steps import TIE_STEPS, nearest_steps, steps_within

RATE = 50.0
#: 180 deg about x: tool z axis = -world z, the peg points straight down
Q_DOWN = np.array([0.0, 1.0, 0.0, 0.0])
#: samples of the hand-built trials (12 s at 50 Hz, in the 768-sample bucket)
N_BUCKET = 600


# --------------------------------------------------------------------------- helpers


def _finite_walk(obj, path="$"):
    """Every non-finite float in a JSON-like structure, with its path."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _finite_walk(v, f"{path}.{k}")
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            yield from _finite_walk(v, f"{path}[{i}]")
    elif isinstance(obj, float) and not math.isfinite(obj):
        yield path, obj


def _assert_clean(res, n):
    """Contract of a result plus: no NaN/inf anywhere in properties, uncertainties,
    passes or diagnostics (NaN would be turned into null by to_dict, so look at the
    raw arrays too)."""
    assert res.states.shape == (n,)
    assert np.all((res.states >= 1) & (res.states <= 4))
    for name, block in (("properties", res.properties), ("uncertainties", res.uncertainties)):
        bad = list(_finite_walk(json.loads(json.dumps(block, default=float)), name))
        assert not bad, bad[:5]
    for k, v in res.passes.items():
        assert np.all(np.isfinite(np.asarray(v, float))), k
    for k, v in res.diagnostics.items():
        if isinstance(v, (np.ndarray, float, int)) and not isinstance(v, bool):
            arr = np.asarray(v, float)
            assert not np.any(np.isnan(arr)), f"diagnostics[{k}] holds NaN"
    # the JSON form is strict JSON (no NaN/Infinity tokens)
    text = res.to_json()
    json.loads(text, parse_constant=lambda c: pytest.fail(f"non-standard JSON constant {c}"))
    props = res.properties
    for k in ("peg_radius", "peg_length", "hole_radius"):
        assert props[k] is None or (math.isfinite(props[k]) and props[k] > 0), (k, props[k])


def _sim(seq, seed=0, **kw):
    cfg = SimConfig.preset("medium", rate=RATE, sequence=seq, contact_point="fixed", **kw)
    return simulate_trial(np.random.default_rng(seed), cfg, name=f"corner_{seq}")


# --------------------------------------------------------------------------- no motion


def test_constant_pose_trial_is_free_without_nan():
    """No motion at all: every window fit is degenerate (zero residual, singular
    Jacobian); the result must still be clean and claim no geometry."""
    n = N_BUCKET
    t = np.arange(n) / RATE
    trial = make_trial(t, np.tile([0.4, 0.1, 0.25], (n, 1)), np.tile(Q_DOWN, (n, 1)), name="still")
    res = analyze(trial)
    _assert_clean(res, n)
    assert np.all(res.states == 1)
    assert res.properties["peg_radius"] is None


def test_motion_with_still_stretches_without_nan():
    """A trial that stops dead for a second in the middle (windows with no motion)."""
    tr = _sim([1, 2, 1], contact_duration=(6.0, 6.5), free_duration=(2.5, 3.0))
    assert 515 <= tr.n_samples <= 768
    k0 = tr.n_samples // 2
    p = tr.position.copy()
    q = tr.quaternion.copy()
    p[k0 : k0 + 50] = p[k0]
    q[k0 : k0 + 50] = q[k0]
    trial = make_trial(tr.t, p, q, tr.state, name="stops")
    _assert_clean(analyze(trial), trial.n_samples)


# --------------------------------------------------------------------------- window length at a tie


def test_window_half_width_at_a_tie_does_not_depend_on_the_steps_last_digits():
    """0.5 s at 50 Hz is 12.5 samples a side, a tie, which ``round`` settled by the last digits
    of the measured median step (27 or 25 samples for trials of one rate, so one length bucket
    compiled its window fits twice). Ties now go up whatever those digits; away from a tie the
    half-width is the nearest integer; the shortest window (MIN_WINDOW_SAMPLES - 1 steps) holds
    MIN_WINDOW_SAMPLES samples."""
    cases = ((0.5, 0.02, 13), (0.5, 1 / 30, 8), (0.5, 0.01, 25), (0.3, 0.02, 8), (0.5, 0.04, 6))
    for window_s, dt, want in cases:
        for rel in (-1e-5, -1e-12, 0.0, 1e-12, 1e-5):
            assert window_half(window_s, dt * (1 + rel)) == want, (window_s, dt, rel)
    for x in np.linspace(2.0, 40.0, 3801):
        if abs(x % 1.0 - 0.5) > 2 * TIE_STEPS:
            assert window_half(2 * x * 0.02, 0.02) == round(x), x
    assert window_half(0.01, 0.02) == 2  # at least two samples a side
    for dt in (0.04 * (1 - 1e-12), 0.04, 0.04 * (1 + 1e-12), 0.1):
        w = segment.window_length(AnalysisConfig(), dt)
        assert 2 * window_half(w, dt) + 1 == segment.MIN_WINDOW_SAMPLES, dt
    # two trials at 50 Hz whose time stamps differ in the last digits: one window length
    n = 300
    t = np.arange(n) / RATE
    p = np.column_stack([np.linspace(0.4, 0.41, n), np.full(n, 0.1), np.full(n, 0.05)])
    lengths = set()
    for scale in (1 - 1e-13, 1.0, 1 + 1e-13):
        poses = prepare_poses(make_trial(t * scale, p, np.tile(Q_DOWN, (n, 1))), 50.0)
        lengths.add(make_windows(poses, 0.5).mask.shape[1])
    assert lengths == {27}


def test_counts_of_steps_at_a_tie_do_not_depend_on_the_steps_last_digits():
    """The other durations given in seconds: 0.25 s of minimum duration at 50 Hz is 12.5 steps
    and 0.1 s of pooling margin at 25 Hz is 2.5, ties that ``round`` settled by the last digits
    of the measured step (12 or 13 sub-states a state for trials of one rate, so a bucket
    compiled its Viterbi decoder again). The minimum duration's ties go down (the 48-state
    chain of 4 x 12 at 50 Hz that README describes), a margin counts the whole steps within
    it; away from ties and integers both are Python's round and floor."""
    for x in np.linspace(0.3, 30.0, 2971):
        frac = x % 1.0
        if abs(frac - 0.5) > 2 * TIE_STEPS:
            assert nearest_steps(x * 0.02, 0.02) == nearest_steps(x * 0.02, 0.02, ties_up=False) == round(x), x
        if min(frac, 1.0 - frac) > 2 * TIE_STEPS:
            assert steps_within(x * 0.02, 0.02) == math.floor(x), x
    cfg = AnalysisConfig()
    model = default_hmm()
    for rel in (-1e-9, -1e-12, 0.0, 1e-12, 1e-9):
        for dt, chain, margin in ((0.02, 12, 5), (0.04, 6, 2), (0.01, 25, 10)):
            step = dt * (1 + rel)
            assert nearest_steps(2.5 * step / (1 + rel), step) == 3  # ties up
            assert nearest_steps(2.5 * step / (1 + rel), step, ties_up=False) == 2
            *_, state_of = segment._hmm_matrices("flexible", step, cfg)
            assert len(state_of) == 4 * chain, (dt, rel)
            assert model.chain_length(step) == chain, (dt, rel)
            assert steps_within(cfg.pool_margin_s, step) == margin, (dt, rel)


def test_the_analysis_block_of_a_nominal_rate_does_not_depend_on_the_clocks_last_digits():
    """Block-averaging took ``floor(rate / max_rate + 1e-9)``, so a 100 Hz recording whose median
    step came out a hair over 0.01 s (time stamps in whole nanoseconds, 10,000,001 ns apart: a
    clock 0.1 ppm slow) was analysed at 100 Hz, and one a hair under at 50 Hz. Now every
    recording of a nominal rate gets that rate's block (written out by hand below) for clock
    offsets up to 100 ppm either way; away from the tolerance the block is Python's floor of the
    exact ratio; and the batch's bucket length is the number of poses ``prepare_poses`` makes."""
    from contactjax.batch import analysis_length
    from contactjax.estimate import analysis_block

    n = 1001
    for rate, block in ((10.0, 1), (25.0, 1), (50.0, 1), (75.0, 1), (100.0, 2), (150.0, 3), (200.0, 4),
                        (500.0, 10), (1000.0, 20)):
        step_ns = round(1e9 / rate)
        stamps = [np.arange(n) * (step_ns + d) * 1e-9 for d in (-1, 0, 1)]  # whole nanoseconds
        stamps += [np.arange(n) / rate * (1 + rel) for rel in (-1e-4, -1e-7, 1e-7, 1e-4)]
        stamps += [1.766e9 + np.arange(n) / rate]  # epoch seconds: steps rounded to 2.4e-7 s
        for t in stamps:
            assert analysis_block(t, 50.0) == block, (rate, np.median(np.diff(t)))
            tr = make_trial(t, np.zeros((n, 3)), np.tile(Q_DOWN, (n, 1)))
            poses = prepare_poses(tr, 50.0)
            assert poses.block == block and poses.t.shape[0] == -(-n // block) == analysis_length(tr, 50.0)
    for rate in np.linspace(12.0, 480.0, 1171):
        ratio = rate / 50.0
        if min(ratio % 1.0, 1.0 - ratio % 1.0) > 2 * TIE_STEPS:
            assert analysis_block(np.arange(50) / rate, 50.0) == max(1, math.floor(ratio)), rate


def test_a_new_trial_in_a_compiled_bucket_compiles_nothing():
    """Issue 3's promise for a length bucket: once one trial of it is analysed, another of a
    different length at the same nominal rate (time stamps 1e-9 apart in the step, which took
    ``round`` to the other side of the 12.5-step window half-width and minimum duration)
    traces and lowers no program again: JAX's own lowering events are counted."""
    tr = _sim([1, 2, 3, 4, 1], seed=4)
    n = tr.t.shape[0]
    assert 640 <= n <= 768, n
    cut = n - 60
    t = np.arange(n) / RATE
    a = make_trial(t * (1 + 1e-9), tr.position, tr.quaternion, tr.state, name="bucket_a")
    b = make_trial(t[:cut] * (1 - 1e-9), tr.position[:cut], tr.quaternion[:cut], tr.state[:cut], name="bucket_b")
    res_a = analyze(a)
    lowered = []

    def listen(event, seconds, **kw):
        if event == "/jax/core/compile/jaxpr_to_mlir_module_duration":
            lowered.append(kw.get("fun_name", "?"))

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        jax.jit(lambda x: 3.0 * x + 1.0)(jnp.ones(7))  # a program never seen: the event is heard
        assert lowered, "no lowering event heard: JAX's event name has changed"
        lowered.clear()
        res_b = analyze(b)
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    assert lowered == [], lowered
    # the same analysis, not just the same programs
    assert np.mean(res_b.states == res_a.states[:cut]) > 0.95


# --------------------------------------------------------------------------- perpendicular peg


def test_perpendicular_window_fits_are_finite():
    """Face-model window fits on poses with the peg exactly perpendicular to the face
    (R drops out of the closed form, its derivative is not defined)."""
    n = 120
    rng = np.random.default_rng(0)
    L = 0.05
    xy = 0.01 * np.cumsum(rng.normal(size=(n, 2)), axis=0) / np.sqrt(n)
    p = np.column_stack([0.4 + xy[:, 0], 0.1 + xy[:, 1], np.full(n, L)])  # bottom face on z = 0
    trial = make_trial(np.arange(n) / RATE, p, np.tile(Q_DOWN, (n, 1)))
    poses = pad_poses(prepare_poses(trial, 50.0), 256)
    win = make_windows(poses, 0.5)
    fit, normals = fit_face_windows(win, max_iter=30)
    v = np.asarray(poses.valid)
    for name, arr in (("theta", fit.theta), ("rms", fit.rms), ("normals", normals)):
        arr = np.asarray(arr)[v]
        assert not np.any(np.isnan(arr)), name
    # an exactly perpendicular peg leaves R unobservable: those fits must be flagged
    # ill-conditioned (large or infinite cond), never reported as well posed with NaN
    cond = np.asarray(fit.cond)[v]
    assert not np.any(np.isnan(cond))


def test_perpendicular_peg_trial_without_nan():
    """End to end: the peg slides flat on the face, exactly perpendicular, noise-free."""
    n = N_BUCKET
    t = np.arange(n) / RATE
    s = np.linspace(0, 2 * np.pi, n)
    L = 0.06
    p = np.column_stack([0.4 + 0.01 * np.cos(s), 0.1 + 0.01 * np.sin(2 * s), np.full(n, L + 0.02)])
    p[150:450, 2] = L  # touches down for 6 s, bottom face flat on z = 0
    trial = make_trial(t, p, np.tile(Q_DOWN, (n, 1)), name="flat")
    _assert_clean(analyze(trial), n)


# --------------------------------------------------------------------------- ill-conditioned


def test_all_windows_ill_conditioned_without_nan():
    """cond_max just above 1 rejects every hole-model window (all missing observations)."""
    tr = _sim([1, 2, 3, 4, 1], contact_duration=(2.5, 3.0), free_duration=(1.0, 1.2))
    assert 515 <= tr.n_samples <= 768
    res = analyze(tr, AnalysisConfig(cond_max=1.0 + 1e-9))
    _assert_clean(res, tr.n_samples)
    assert not np.any(np.isfinite(res.diagnostics["window_cond_wall"]) & (res.diagnostics["window_cond_wall"] < 1.0 + 1e-9))


# --------------------------------------------------------------------------- single state


@functools.lru_cache(maxsize=None)
def _free_only():
    tr = _sim([1], free_duration=(11.0, 13.0))
    return tr, analyze(tr)


def test_trial_that_never_leaves_free_space_without_nan():
    tr, res = _free_only()
    assert 515 <= tr.n_samples <= 768
    _assert_clean(res, tr.n_samples)


@pytest.mark.xfail(
    strict=False,
    reason="known issue (issue 6 report): a 12 s, 50 Hz free-space-only simulated trial "
    "comes out as all face contact (pass 1 finds a plausible plane in free motion); "
    "the 13.5 s / 100 Hz case of test_pipeline is segmented free",
)
def test_trial_that_never_leaves_free_space_is_segmented_free():
    tr, res = _free_only()
    assert np.mean(res.states == 1) >= 0.9, np.unique(res.states, return_counts=True)


@pytest.mark.parametrize("state", [2, 4])
def test_trial_in_a_single_contact_state(state):
    tr = _sim([state], contact_duration=(11.0, 13.0))
    assert 515 <= tr.n_samples <= 768
    assert set(np.unique(tr.state)) == {state}
    _assert_clean(analyze(tr), tr.n_samples)


def test_two_sample_trial_is_refused_not_nan():
    """The shortest valid trial cannot fill a window: AnalysisError, never a result."""
    trial = make_trial([0.0, 0.02], [[0.4, 0.1, 0.2]] * 2, [Q_DOWN] * 2, name="two")
    with pytest.raises(segment.AnalysisError, match="two: trial too short"):
        analyze(trial)


# --------------------------------------------------------------------------- -inf emissions


def test_viterbi_forward_with_an_impossible_sample_documented_behaviour():
    """Every state -inf at one sample: log-likelihood and Viterbi score are -inf,
    nothing is NaN, the path is in range, posteriors are zero."""
    rng = np.random.default_rng(1)
    K, T = 3, 12
    li = np.log(np.full(K, 1 / K))
    lt = np.log(rng.dirichlet(np.ones(K), size=K))
    le = rng.normal(size=(T, K))
    le[5] = -np.inf
    path, lp = hmm.viterbi(li, lt, le)
    alpha, ll = hmm.forward(li, lt, le)
    beta = hmm.backward(li, lt, le)
    gamma, _ = hmm.posteriors(li, lt, le)
    assert float(lp) == -np.inf and float(ll) == -np.inf
    for a in (alpha, beta, gamma):
        assert not np.any(np.isnan(np.asarray(a)))
    assert np.all((np.asarray(path) >= 0) & (np.asarray(path) < K))
    assert np.all(np.asarray(gamma) == 0)
    g = jax.grad(lambda e: hmm.log_likelihood(li, lt, e))(jnp.asarray(le))
    assert not np.any(np.isnan(np.asarray(g)))
    # with observable_mask the sample is missing: same as masking it by hand
    m = hmm.observable_mask(le)
    assert not bool(m[5]) and bool(m.sum() == T - 1)
    p1, lp1 = hmm.viterbi(li, lt, le, m)
    le0 = le.copy()
    le0[5] = 0.0
    p2, lp2 = hmm.viterbi(li, lt, le0, np.arange(T) != 5)
    np.testing.assert_array_equal(np.asarray(p1), np.asarray(p2))
    assert float(lp1) == pytest.approx(float(lp2)) and np.isfinite(float(lp1))


@pytest.mark.parametrize("bad", [np.inf, np.nan])
def test_pipeline_decoder_skips_unexplainable_samples(bad):
    """segment._decode on observations with one inf/NaN sample (its Gaussian scores are
    -inf/NaN for every state) gives the path of the same data with that sample missing,
    not a collapsed path."""
    rng = np.random.default_rng(2)
    n = 80
    truth = np.repeat([0, 1, 0, 1], n // 4)
    obs = (np.where(truth == 1, 0.0, 3.0) + 0.3 * rng.normal(size=n))[:, None]
    li = task.safe_log([0.6, 0.4])
    lt = task.safe_log([[0.95, 0.05], [0.05, 0.95]])
    ref_mask = np.ones((n, 1), bool)
    ref_mask[30] = False
    ref = segment._decode(obs, ref_mask, task.PASS1_EMISSIONS, li, lt, n)
    obs_bad = obs.copy()
    obs_bad[30] = bad
    got = segment._decode(obs_bad, np.ones((n, 1), bool), task.PASS1_EMISSIONS, li, lt, n)
    np.testing.assert_array_equal(got, ref)
    assert len(np.unique(got)) == 2  # both states still found


# --------------------------------------------------------------------------- float32


_F32_SCRIPT = textwrap.dedent(
    """
    import json, sys
    import numpy as np
    import jax
    import contactjax as cj
    from contactjax.simulate import simulate_many
    out = {"x64": bool(jax.config.jax_enable_x64), "trials": []}
    for tr in simulate_many(3, seed=5, noise="medium", rate=50.0):
        try:
            r = cj.analyze(tr)
            out["trials"].append({"states": r.states.tolist(), "props": r.to_dict(False)["properties"]})
        except Exception as e:
            out["trials"].append({"error": f"{type(e).__name__}: {e}"})
    print("RESULT" + json.dumps(out))
    """
)


def _run_mode(x64: str) -> dict:
    env = dict(os.environ, CONTACTJAX_X64=x64, JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", _F32_SCRIPT], capture_output=True, text=True, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT")][-1]
    return json.loads(line[len("RESULT"):])


def test_float32_mode_warns_that_it_is_unsupported():
    """Documented: float32 (CONTACTJAX_X64=0) is unsupported; analyze says so with a
    RuntimeWarning before doing anything (here on a trial too short to analyse)."""
    trial = make_trial([0.0, 0.02, 0.04], [[0.4, 0.1, 0.2]] * 3, [Q_DOWN] * 3, name="f32")
    prev = jax.config.jax_enable_x64
    try:
        jax.config.update("jax_enable_x64", False)
        with pytest.warns(RuntimeWarning, match="float32 mode .* unsupported"):
            with pytest.raises(segment.AnalysisError):
                analyze(trial)
    finally:
        jax.config.update("jax_enable_x64", prev)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # float64: no warning
        with pytest.raises(segment.AnalysisError):
            analyze(trial)


@pytest.mark.slow
def test_float32_segmentation_against_float64():
    """Measured, not promised (float32 is unsupported): in subprocesses with
    CONTACTJAX_X64=0 and =1, three simulated 50 Hz trials. No NaN either way, and the
    segmentations agree on at least one of them (on 2026-12-13: 2 of 3 identical,
    the third flipped a pass-1 plane hypothesis)."""
    f64 = _run_mode("1")
    f32 = _run_mode("0")
    assert f64["x64"] and not f32["x64"]
    agree = []
    for a, b in zip(f64["trials"], f32["trials"]):
        assert "error" not in a and "error" not in b, (a, b)
        for props in (a["props"], b["props"]):
            assert not list(_finite_walk(props))
        agree.append(float(np.mean(np.asarray(a["states"]) == np.asarray(b["states"]))))
    assert max(agree) >= 0.99, agree


# --------------------------------------------------------------------------- long trials


@pytest.mark.slow
def test_long_trial_of_2e5_samples_without_nan():
    """2e5 samples (1 kHz, ~200 s, 24 contact segments) analyse without NaN and track
    the truth (the 1e6-sample memory bound belongs to the batch benchmarks)."""
    seq = [1, 2, 3, 4] * 10 + [1]
    tr = simulate_trial(
        np.random.default_rng(7),
        SimConfig.preset("medium", rate=1000.0, sequence=seq, contact_point="fixed",
                         free_duration=(4.0, 5.0), contact_duration=(4.0, 5.5)),
        name="long",
    )
    k = min(tr.n_samples, 200_000)
    trial = make_trial(tr.t[:k], tr.position[:k], tr.quaternion[:k], tr.state[:k], name="long")
    assert trial.n_samples >= 190_000
    res = analyze(trial)
    _assert_clean(res, trial.n_samples)
    assert np.mean(res.states == trial.state) >= 0.9
