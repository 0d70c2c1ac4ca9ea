"""Tests of the tunable final-pass HMM (contactjax.hmm_model) and its tuning (contactjax.tune).

Oracles: segment.py's own matrices (the default must reproduce them), central
finite differences (float64), brute-force enumeration of every state path,
contactjax.hmm's dense forward algorithm on the expanded chain, and hmmlearn
(score, and Baum–Welch fit from the same starting point).
"""

from __future__ import annotations

import itertools
import json
import math

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import logsumexp

from contactjax import hmm, hmm_model, segment, task, tune
from contactjax.results import Result

DTS = (0.02, 1 / 48, 0.025, 1 / 33, 0.04, 0.0137, 1.2)
_dense_ll = jax.jit(hmm.log_likelihood)


# --------------------------------------------------------------------------- helpers


def perturbed(model: hmm_model.TaskHMM, seed: int, scale: float = 0.3) -> hmm_model.TaskHMM:
    """The model with every parameter moved by N(0, scale^2) (so tests are not at a symmetric point)."""
    rng = np.random.default_rng(seed)
    leaves, tree = jax.tree_util.tree_flatten(model)
    leaves = [leaf + scale * rng.normal(size=np.shape(leaf)) for leaf in leaves]
    return jax.tree_util.tree_unflatten(tree, leaves)


def small_model(min_duration: float) -> hmm_model.TaskHMM:
    return hmm_model.default_hmm(min_duration=min_duration)


@pytest.fixture(scope="module")
def mixed_data():
    """Three short trials at two time steps (chain lengths 3 and 2 at min_duration 0.06 s)."""
    gen = small_model(0.06)
    a = tune.sample_features(gen, 2, 40, 0.02, sigma=1e-4, seed=1)
    b = tune.sample_features(gen, 1, 31, 0.03, sigma=2e-4, seed=2)
    feats = [np.asarray(a.features[i]) for i in range(2)] + [np.asarray(b.features[0])]
    labels = [np.asarray(a.labels[0]), None, np.asarray(b.labels[0])]
    return tune.TuningSet.from_arrays(feats, [1e-4, 1e-4, 2e-4], [0.02, 0.02, 0.03], labels, pad_multiple=16)


def dense_log_lik(model, feat, sigma, dt, labels=None):
    """log p(obs) (or log p(labels, obs)) by contactjax.hmm on the dense expanded chain."""
    obs = model.observations(feat[:, 0], feat[:, 1], feat[:, 2], sigma)
    le = np.asarray(model.log_emissions(obs))
    li, lt, so = model.log_matrices(dt)
    le = le[:, so]
    if labels is not None:
        le = np.where((labels[:, None] < 0) | (so[None, :] == labels[:, None]), le, -np.inf)
    return float(_dense_ll(li, lt, jnp.asarray(le)))


# --------------------------------------------------------------------------- the default model


@pytest.mark.parametrize("preset", ["flexible", "rigid"])
def test_default_hmm_reproduces_segment_matrices(preset):
    cfg = segment.AnalysisConfig(preset=preset)
    model = hmm_model.default_hmm(preset, cfg.mean_duration, cfg.min_duration)
    for dt in DTS:
        li, lt, so = segment._hmm_matrices(preset, dt, cfg)
        mi, mt, mso = (np.asarray(v) for v in model.log_matrices(dt))
        assert mt.shape == lt.shape and np.array_equal(mso, so)
        assert np.array_equal(np.isneginf(mt), np.isneginf(lt)) and np.array_equal(np.isneginf(mi), np.isneginf(li))
        fin = np.isfinite(lt)
        np.testing.assert_allclose(mt[fin], lt[fin], rtol=0, atol=1e-12)
        np.testing.assert_allclose(mi[np.isfinite(li)], li[np.isfinite(li)], rtol=0, atol=1e-12)
    em = task.GaussianEmissions.from_table(task.PASS3_EMISSIONS)
    np.testing.assert_array_equal(model.means, em.means)
    np.testing.assert_array_equal(model.log_scales, em.log_scales)


def test_default_observations_match_segment_transform():
    rng = np.random.default_rng(0)
    g2, g3 = rng.normal(scale=1e-3, size=(2, 50))
    tl = np.abs(rng.normal(scale=0.1, size=50))
    sigma = 3e-5
    obs = np.asarray(hmm_model.default_hmm().observations(g2, g3, tl, sigma))
    ref = np.stack([np.arcsinh(g2 / (4 * sigma)), np.arcsinh(g3 / (4 * sigma)), segment._tilt_feature(tl)], axis=1)
    np.testing.assert_allclose(obs, ref, rtol=1e-13, atol=1e-13)


def test_expansion_matches_task_numpy():
    rng = np.random.default_rng(1)
    A = rng.random((4, 4)) * task.ALLOWED
    A /= A.sum(1, keepdims=True)
    pi = rng.dirichlet(np.ones(4))
    for m in (1, 2, 5):
        pe, Ae, so = task.expand_min_duration(pi, A, m)
        lpe, lAe, lso = hmm_model.expand_log_min_duration(task.safe_log(pi), task.safe_log(A), m)
        np.testing.assert_allclose(np.exp(np.asarray(lAe)), Ae, atol=1e-15)
        np.testing.assert_allclose(np.exp(np.asarray(lpe)), pe, atol=1e-15)
        assert np.array_equal(lso, so)


# --------------------------------------------------------------------------- likelihoods


def test_chain_forward_matches_dense_forward(mixed_data):
    model = perturbed(small_model(0.06), 3)
    ll = np.asarray(tune.log_likelihoods(model, mixed_data))
    llc = np.asarray(tune.log_likelihoods(model, mixed_data, clamp=True))
    for i in range(mixed_data.n_trials):
        n = int(mixed_data.lengths[i])
        f = np.asarray(mixed_data.features[i, :n])
        s, dt = float(mixed_data.sigma[i]), float(mixed_data.dt[i])
        assert ll[i] == pytest.approx(dense_log_lik(model, f, s, dt), rel=1e-12)
        lab = np.asarray(mixed_data.labels[i, :n])
        assert llc[i] == pytest.approx(dense_log_lik(model, f, s, dt, lab), rel=1e-12)


def test_marginal_matches_hmmlearn_score():
    hmmlearn = pytest.importorskip("hmmlearn.hmm")
    model = perturbed(small_model(0.0), 4, 0.2)  # m = 1: the plain HMM hmmlearn knows
    data = tune.sample_features(model, 3, 60, 0.025, sigma=1e-4, seed=5)
    ll = np.asarray(tune.log_likelihoods(model, data))
    dt = 0.025
    ref = hmmlearn.GaussianHMM(4, covariance_type="diag", init_params="", params="")
    ref.startprob_ = model.init_probabilities()
    ref.transmat_ = model.transition_matrix(dt)
    ref.means_ = np.asarray(model.means)
    ref.covars_ = np.exp(2 * np.asarray(model.log_scales))
    for i in range(3):
        obs = np.asarray(model.observations(*np.asarray(data.features[i]).T, 1e-4))
        assert ll[i] == pytest.approx(ref.score(obs), rel=1e-10)


def test_padding_changes_nothing(mixed_data):
    model = perturbed(small_model(0.06), 6)
    i = 2
    n = int(mixed_data.lengths[i])
    one = tune.TuningSet.from_arrays([np.asarray(mixed_data.features[i, :n])], [float(mixed_data.sigma[i])],
                                     [float(mixed_data.dt[i])], [np.asarray(mixed_data.labels[i, :n])], pad_multiple=1)
    a = np.asarray(tune.log_likelihoods(model, mixed_data, clamp=True))[i]
    b = float(tune.log_likelihoods(model, one, clamp=True)[0])
    # the padded batch also shares its chain length M with longer-chained trials
    assert a == pytest.approx(b, rel=1e-12)


def _brute(model, obs, dt, labels):
    """log p(obs) and log p(labels, obs) by enumerating all 4^T state paths (m = 1)."""
    li = np.asarray(model.log_init())
    lt = np.asarray(model.log_trans(dt))
    le = np.asarray(model.log_emissions(obs))
    T = obs.shape[0]
    lps, consistent = [], []
    for path in itertools.product(range(4), repeat=T):
        lp = li[path[0]] + sum(lt[a, b] for a, b in zip(path[:-1], path[1:])) + sum(le[t, s] for t, s in enumerate(path))
        lps.append(lp)
        consistent.append(all(lab < 0 or lab == s for lab, s in zip(labels, path)))
    lps = np.array(lps)
    return logsumexp(lps), logsumexp(lps[np.array(consistent)])


def test_conditional_equals_brute_force():
    model = perturbed(small_model(0.0), 7, 0.4)
    dt = 0.02
    gen = tune.sample_features(model, 3, 5, dt, seed=8)
    labels = np.asarray(gen.labels).copy()
    labels[1, 2] = -1  # one unknown label: the clamped forward sums over it
    labels[2] = [0, 1, 2, 1, 0]  # an unlikely but possible sequence
    data = tune.TuningSet.from_arrays(list(np.asarray(gen.features)), [1e-4] * 3, [dt] * 3, list(labels), pad_multiple=1)
    ll = np.asarray(tune.log_likelihoods(model, data))
    llc = np.asarray(tune.log_likelihoods(model, data, clamp=True))
    cond = []
    for i in range(3):
        obs = np.asarray(model.observations(*np.asarray(data.features[i]).T, 1e-4))
        lo, lj = _brute(model, obs, dt, labels[i])
        assert ll[i] == pytest.approx(lo, rel=1e-12)
        assert llc[i] == pytest.approx(lj, rel=1e-12)
        cond.append(lj - lo)
    n_lab = 15
    assert tune.objective_value(model, data, "conditional") == pytest.approx(-sum(cond) / n_lab, rel=1e-10)
    # a forbidden 2 -> 4 label sequence has probability zero and is flagged
    bad = labels.copy()
    bad[0] = [1, 1, 3, 3, 3]
    data_bad = tune.TuningSet.from_arrays(list(np.asarray(gen.features)), [1e-4] * 3, [dt] * 3, list(bad), pad_multiple=1)
    _, dropped = tune.check_labels(model, data_bad)
    assert dropped == [data_bad.names[0]]


# --------------------------------------------------------------------------- gradients


@pytest.mark.parametrize("objective", ["marginal", "conditional", "semi"])
def test_gradients_match_finite_differences(objective, mixed_data):
    model = perturbed(small_model(0.06), 9, 0.2)
    entry, M = tune._chain_layout(model, mixed_data)
    params, static = eqx.partition(model, eqx.is_inexact_array)
    flat, unravel = jax.flatten_util.ravel_pytree(params)

    def f(x):
        return tune._loss(eqx.combine(unravel(x), static), mixed_data, entry, M, objective, 0.7)

    g = np.asarray(jax.jit(jax.grad(f))(flat))
    assert np.all(np.isfinite(g))
    fj = jax.jit(f)
    rng = np.random.default_rng(10)
    h = 1e-5
    for _ in range(4):
        v = rng.normal(size=flat.shape)
        fd = (float(fj(flat + h * v)) - float(fj(flat - h * v))) / (2 * h)
        assert g @ v == pytest.approx(fd, rel=1e-6, abs=1e-9)
    # the forbidden 2 -> 4 logit has no influence at all
    off = PARAM_OFFSETS(params)["trans_logits"]
    assert g[off + 1 * 4 + 3] == 0.0


def PARAM_OFFSETS(params):
    """Offset of each field in ravel_pytree's flat vector (fields in declaration order)."""
    out, pos = {}, 0
    for name in tune.PARAMETERS:
        out[name] = pos
        pos += int(np.size(getattr(params, name)))
    return out


# --------------------------------------------------------------------------- tuning


def test_structural_zeros_exact_after_tuning(mixed_data):
    # the rigid preset has zeros in the initial probabilities and in 8 transitions (2 -> 4 among them)
    start = hmm_model.default_hmm("rigid", min_duration=0.06)
    zero_t = ~start.allowed_mask
    assert zero_t[1, 3] and zero_t.sum() == 8
    model, hist = tune.fit(start, mixed_data, "semi", epochs=15, lr=0.3)
    assert np.all(np.isfinite(hist)) and hist[-1] < hist[0]
    for dt in (0.02, 0.03, 0.5):
        A = model.transition_matrix(dt)
        assert np.all(A[zero_t] == 0.0) and np.all(A[~zero_t] > 0)
        np.testing.assert_allclose(A.sum(1), 1.0, atol=1e-12)
        li, lt, _ = model.log_matrices(dt)
        l0, lt0, _ = start.log_matrices(dt)
        assert np.array_equal(np.isneginf(np.asarray(lt)), np.isneginf(np.asarray(lt0)))
        assert np.array_equal(np.isneginf(np.asarray(li)), np.isneginf(np.asarray(l0)))
    p0 = model.init_probabilities()
    assert np.all((p0 == 0) == ~np.asarray(start.init_allowed)) and (p0 == 0).sum() == 3
    # the unused logits never moved, the used ones did
    np.testing.assert_array_equal(np.asarray(model.trans_logits)[zero_t], np.asarray(start.trans_logits)[zero_t])
    assert not np.allclose(np.asarray(model.trans_logits)[~zero_t], np.asarray(start.trans_logits)[~zero_t])


def test_fit_recovers_generating_parameters():
    """Marginal tuning from the default moves toward the generator (and lowers the loss)."""
    gen = perturbed(small_model(0.06), 11, 0.3)
    data = tune.sample_features(gen, 4, 300, 0.02, seed=12)
    start = small_model(0.06)
    model, hist = tune.fit(start, data, "marginal", epochs=60, lr=0.05, trainable=("means", "log_scales"))
    assert hist[-1] < hist[0]
    err0 = np.abs(np.asarray(start.means) - np.asarray(gen.means)).mean()
    err1 = np.abs(np.asarray(model.means) - np.asarray(gen.means)).mean()
    assert err1 < 0.5 * err0
    # untouched fields stay as they were
    np.testing.assert_array_equal(model.trans_logits, start.trans_logits)


def test_em_matches_hmmlearn():
    hmmlearn = pytest.importorskip("hmmlearn.hmm")
    dt = 0.02
    gen = perturbed(small_model(0.0), 13, 0.3)
    d = tune.sample_features(gen, 3, 120, dt, seed=14)
    lens = [120, 90, 57]
    feats = [np.asarray(d.features[i, :n]) for i, n in enumerate(lens)]
    data = tune.TuningSet.from_arrays(feats, [1e-4] * 3, [dt] * 3, pad_multiple=64)
    start = perturbed(small_model(0.0), 15, 0.2)
    start = tune.rereference(start, dt)
    n_iter = 6
    model, hist = tune.baum_welch_em(start, data, n_iter, min_var=1e-12)
    ref = hmmlearn.GaussianHMM(4, covariance_type="diag", init_params="", params="stmc", min_covar=1e-12,
                               covars_prior=0.0, n_iter=n_iter, tol=-np.inf)
    ref.startprob_ = start.init_probabilities()
    ref.transmat_ = start.transition_matrix(dt)
    ref.means_ = np.asarray(start.means)
    ref.covars_ = np.exp(2 * np.asarray(start.log_scales))
    X = np.concatenate([np.asarray(start.observations(*f.T, 1e-4)) for f in feats])
    ref.fit(X, lengths=lens)
    href = np.asarray(ref.monitor_.history)
    assert len(href) == n_iter
    np.testing.assert_allclose(hist, href, rtol=1e-6)
    assert np.all(np.diff(hist) > -1e-9)  # EM never decreases the likelihood
    np.testing.assert_allclose(model.transition_matrix(dt), ref.transmat_, atol=1e-8)
    np.testing.assert_allclose(model.means, ref.means_, atol=1e-8)
    np.testing.assert_allclose(np.exp(2 * np.asarray(model.log_scales)), ref.covars_[:, np.arange(3), np.arange(3)],
                               rtol=1e-7)
    assert model.transition_matrix(dt)[1, 3] == 0.0


# --------------------------------------------------------------------------- data from results


def test_labels_at_analysis_rate():
    state = np.array([1, 1, 2, 2, 2, 3, 3, 4, 4, 4, 4])
    np.testing.assert_array_equal(tune.labels_at_analysis_rate(state, 3, 4), [0, 1, 3, 3])
    np.testing.assert_array_equal(tune.labels_at_analysis_rate(state, 1, 11), state - 1)
    with pytest.raises(ValueError):
        tune.labels_at_analysis_rate(state, 3, 5)


@pytest.mark.parametrize("dt", [0.02, 0.03, 1.2])
def test_decode_equals_dense_expanded_chain(dt):
    """hmm_model.decode (structured min-duration decoder) gives the dense expanded chain's
    Viterbi path, chain lengths 3, 2 and 1; features quantised so exact ties occur."""
    model = perturbed(small_model(0.06), 5)
    rng = np.random.default_rng(7)
    n = 57
    m = model.chain_length(dt)
    # runs of exactly m samples off and on the face: the minimum duration binds
    on = (np.arange(n) // m) % 2 == 1
    face = np.where(on, 0.0, 3e-3) + np.round(rng.normal(0, 3e-4, n), 4)
    wall = np.round(rng.normal(0, 3e-4, n), 4)
    tilt = np.abs(np.round(rng.normal(0, 0.05, n), 2))
    face[20:30] = face[20]  # a run of identical samples
    li, lt, so = model.log_matrices(dt)
    le = np.asarray(model.log_emissions(model.observations(face, wall, tilt, 1e-4)))[:, so]
    for length in (None, 41):
        want, _ = hmm.viterbi(li, lt, jnp.asarray(le), None, length)
        got = hmm_model.decode(model, face, wall, tilt, 1e-4, dt, length)
        assert np.array_equal(got, np.asarray(so)[np.asarray(want)])


def test_features_from_results():
    from contactjax.io import make_trial

    rng = np.random.default_rng(16)
    T, block = 40, 2
    q = np.tile([1.0, 0, 0, 0], (T, 1))
    tr = make_trial(t=np.arange(T) / 100.0, position=np.zeros((T, 3)), quaternion=q,
                    state=np.repeat([1, 2, 3, 4], 10), name="a")
    n = T // block
    diag = {"analysis_t": np.arange(n) / 50.0, "face_gap": rng.normal(size=n), "wall_gap": rng.normal(size=n),
            "tilt": rng.random(n), "noise_scale": 1e-4, "block": block}
    res = Result(name="a", states=np.ones(T, int), properties={}, uncertainties={}, diagnostics=diag)
    res2 = Result(name="b", states=np.ones(T, int), properties={}, uncertainties={},
                  diagnostics={"analysis_t": np.arange(n) / 50.0, "warning": "no contact"})
    with pytest.warns(UserWarning, match="no final-pass features"):
        data = tune.features_from_results([tr, tr], [res, res2])
    assert data.n_trials == 1 and int(data.lengths[0]) == n and bool(data.labelled[0])
    assert float(data.dt[0]) == pytest.approx(0.02) and float(data.sigma[0]) == 1e-4
    np.testing.assert_array_equal(np.asarray(data.labels[0, :n]), np.repeat([0, 1, 2, 3], 5))
    np.testing.assert_array_equal(np.asarray(data.features[0, :n, 0]), diag["face_gap"])


# --------------------------------------------------------------------------- JSON


def test_save_load_roundtrip(tmp_path):
    model = perturbed(hmm_model.default_hmm("rigid"), 17)
    p = hmm_model.save_hmm(tmp_path / "m.json", model)
    back = hmm_model.load_hmm(p)
    for name in tune.PARAMETERS:
        np.testing.assert_array_equal(getattr(back, name), getattr(model, name))
    assert (back.dt_ref, back.min_duration, back.allowed, back.init_allowed) == (
        model.dt_ref, model.min_duration, model.allowed, model.init_allowed)
    json.loads(p.read_text())  # strict JSON


@pytest.mark.parametrize(
    "edit, key, problem",
    [
        (lambda d: d.pop("means"), "means", "missing"),
        (lambda d: d.__setitem__("log_scales", [[0.0] * 3] * 3), "log_scales", "shape"),
        (lambda d: d["trans_logits"][0].__setitem__(1, None), "trans_logits", "non-finite"),
        (lambda d: d.__setitem__("dt_ref", -1), "dt_ref", "> 0"),
        (lambda d: d["allowed"][2].__setitem__(2, False), "allowed", "diagonal"),
        (lambda d: d.__setitem__("format", "x"), "format", "not a contactjax HMM"),
    ],
)
def test_load_errors_name_file_key_problem(tmp_path, edit, key, problem):
    p = hmm_model.save_hmm(tmp_path / "m.json", hmm_model.default_hmm())
    d = json.loads(p.read_text())
    edit(d)
    p.write_text(json.dumps(d))
    with pytest.raises(hmm_model.HMMFileError) as e:
        hmm_model.load_hmm(p)
    msg = str(e.value)
    assert str(p) in msg and f"'{key}'" in msg and problem in msg, msg


def test_load_not_json(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text("{not json")
    with pytest.raises(hmm_model.HMMFileError, match="bad.json"):
        hmm_model.load_hmm(p)
    with pytest.raises(hmm_model.HMMFileError, match="missing.json"):
        hmm_model.load_hmm(tmp_path / "missing.json")


def test_rate_model_caps_leaving_probability():
    model = perturbed(hmm_model.default_hmm(), 18)
    A1 = model.transition_matrix(0.02)
    A2 = model.transition_matrix(0.04)
    off = ~np.eye(4, dtype=bool)
    np.testing.assert_allclose(A2[off], 2 * A1[off], rtol=1e-12)
    big = model.transition_matrix(50.0)
    np.testing.assert_allclose(np.diag(big), 1 - hmm_model.MAX_LEAVE, rtol=1e-12)
    assert math.isclose(big.sum(), 4.0, rel_tol=1e-12)
