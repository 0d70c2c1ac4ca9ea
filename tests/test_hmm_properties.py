"""Property-based tests (hypothesis) of the log-space HMM in contactjax.hmm.

References are independent: a NumPy brute force over all K**T state paths for
tiny T and K (max-product and sum-product by enumeration), and algebraic
identities that must hold for any model (adding a per-sample constant to the
emissions leaves the Viterbi path's score unchanged relative to every other
path and shifts the log-likelihood by the sum of the constants).

Each test is bounded by ``max_examples``; together they take a few seconds
(shapes are tiny, so the compiled programs are reused across examples).
"""

from __future__ import annotations

import itertools

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from contactjax import hmm

SETTINGS = settings(
    max_examples=30,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    derandomize=True,  # CI runs the same examples every time
)

_viterbi = jax.jit(hmm.viterbi)
_ll = jax.jit(hmm.log_likelihood)
_plp = jax.jit(hmm.path_log_prob)
_fwd = jax.jit(hmm.forward)
_bviterbi = jax.jit(hmm.batched_viterbi)
_bll = jax.jit(hmm.batched_log_likelihood)


# --------------------------------------------------------------------------- strategies


def _log_probs(draw, shape, p_zero):
    """Log of a row-stochastic-ish array: uniform logs in [-6, 0] with some -inf."""
    vals = np.asarray(
        draw(st.lists(st.floats(-6.0, 0.0), min_size=int(np.prod(shape)), max_size=int(np.prod(shape))))
    ).reshape(shape)
    zeros = np.asarray(
        draw(st.lists(st.floats(0.0, 1.0), min_size=vals.size, max_size=vals.size))
    ).reshape(shape) < p_zero
    return np.where(zeros, -np.inf, vals)


@st.composite
def hmm_problem(draw, max_T=5, max_K=3, p_zero=0.15, allow_impossible_rows=True):
    """(log_init (K,), log_trans (K, K), log_emis (T, K), mask (T,), length)."""
    K = draw(st.integers(1, max_K))
    T = draw(st.integers(1, max_T))
    li = _log_probs(draw, (K,), p_zero)
    lt = _log_probs(draw, (K, K), p_zero)
    le = np.asarray(
        draw(st.lists(st.floats(-30.0, 10.0), min_size=T * K, max_size=T * K))
    ).reshape(T, K)
    le = np.where(_log_probs(draw, (T, K), p_zero) == -np.inf, -np.inf, le)
    if allow_impossible_rows and draw(st.booleans()) and T > 1:
        le[draw(st.integers(0, T - 1))] = -np.inf  # observation impossible in every state
    mask = np.asarray(draw(st.lists(st.booleans(), min_size=T, max_size=T)))
    length = draw(st.integers(1, T))
    return li, lt, le, mask, length


# --------------------------------------------------------------------------- brute force


def _brute(li, lt, le, mask, length):
    """All path scores (K**L,) of the first ``length`` steps, and the paths."""
    K = li.shape[0]
    eff = np.where(mask[:, None], le, 0.0)
    paths = np.array(list(itertools.product(range(K), repeat=length)), dtype=int)
    scores = li[paths[:, 0]].copy()
    for t in range(length):
        scores = scores + eff[t, paths[:, t]]
        if t > 0:
            scores = scores + lt[paths[:, t - 1], paths[:, t]]
    return scores, paths


def _logsumexp(x):
    m = np.max(x)
    if m == -np.inf:
        return -np.inf
    return float(m + np.log(np.sum(np.exp(x - m))))


def _close(a, b, tol=1e-9):
    if a == -np.inf or b == -np.inf:
        return a == b
    return abs(a - b) <= tol * max(1.0, abs(a), abs(b))


# --------------------------------------------------------------------------- properties


@SETTINGS
@given(hmm_problem())
def test_viterbi_is_the_brute_force_maximum(prob):
    li, lt, le, mask, length = prob
    path, logp = _viterbi(li, lt, le, mask, length)
    path, logp = np.asarray(path), float(logp)
    scores, _ = _brute(li, lt, le, mask, length)
    assert not np.isnan(logp)
    assert _close(logp, float(np.max(scores)))
    K = li.shape[0]
    assert np.all((path >= 0) & (path < K))
    # padded steps repeat the last real state
    assert np.all(path[length:] == path[length - 1])


@SETTINGS
@given(hmm_problem())
def test_viterbi_score_equals_recomputed_joint(prob):
    li, lt, le, mask, length = prob
    path, logp = _viterbi(li, lt, le, mask, length)
    if float(logp) == -np.inf:
        return  # every path impossible: the path is unspecified (in range, checked above)
    # independent recomputation of log p(path, y) in NumPy, and the library's own
    p = np.asarray(path)[:length]
    eff = np.where(mask[:, None], le, 0.0)
    joint = li[p[0]] + sum(eff[t, p[t]] for t in range(length)) + sum(
        lt[p[t - 1], p[t]] for t in range(1, length)
    )
    assert _close(float(logp), float(joint))
    assert _close(float(_plp(li, lt, le, path, mask, length)), float(joint))


@SETTINGS
@given(hmm_problem(), st.data())
def test_viterbi_beats_any_other_path(prob, data):
    li, lt, le, mask, length = prob
    T, K = le.shape
    _, logp = _viterbi(li, lt, le, mask, length)
    other = np.asarray(data.draw(st.lists(st.integers(0, K - 1), min_size=T, max_size=T)))
    lp_other = float(_plp(li, lt, le, other, mask, length))
    assert not np.isnan(lp_other)
    assert float(logp) >= lp_other - 1e-9 * max(1.0, abs(lp_other))


@SETTINGS
@given(hmm_problem())
def test_log_likelihood_is_brute_force_sum_and_bounds_viterbi(prob):
    li, lt, le, mask, length = prob
    ll = float(_ll(li, lt, le, mask, length))
    _, logp = _viterbi(li, lt, le, mask, length)
    scores, _ = _brute(li, lt, le, mask, length)
    assert not np.isnan(ll)
    assert _close(ll, _logsumexp(scores))
    assert ll >= float(logp) - 1e-9 * max(1.0, abs(ll))
    # ... and by at most log(number of paths) above it
    if ll > -np.inf:
        assert ll <= float(logp) + length * np.log(li.shape[0]) + 1e-9


@SETTINGS
@given(hmm_problem(max_T=6), st.data())
def test_per_sample_constants_shift_scores_not_the_path(prob, data):
    li, lt, le, mask, length = prob
    T, _ = le.shape
    c = np.asarray(data.draw(st.lists(st.floats(-50.0, 50.0), min_size=T, max_size=T)))
    path0, logp0 = _viterbi(li, lt, le, mask, length)
    path1, logp1 = _viterbi(li, lt, le + c[:, None], mask, length)
    shift = float(np.sum(np.where(mask, c, 0.0)[:length]))  # missing/padded steps ignore c
    ll0 = float(_ll(li, lt, le, mask, length))
    ll1 = float(_ll(li, lt, le + c[:, None], mask, length))
    if ll0 == -np.inf:
        assert ll1 == -np.inf and float(logp1) == -np.inf
        return
    assert _close(ll1, ll0 + shift, 1e-9)
    assert _close(float(logp1), float(logp0) + shift, 1e-9)
    # the new path is optimal for the original emissions too (ties may pick another
    # path of equal score, so compare scores, not indices)
    assert _close(float(_plp(li, lt, le, path1, mask, length)), float(logp0), 1e-9)
    scores, _ = _brute(li, lt, le, mask, length)
    if np.sum(scores >= np.max(scores) - 1e-6 * max(1.0, abs(np.max(scores)))) == 1:
        np.testing.assert_array_equal(np.asarray(path1)[:length], np.asarray(path0)[:length])


@SETTINGS
@given(hmm_problem())
def test_mask_equals_zeroed_emissions_and_length_equals_truncation(prob):
    li, lt, le, mask, length = prob
    zeroed = np.where(mask[:, None], le, 0.0)
    # garbage in missing and padded entries must not matter
    garbage = np.where(mask[:, None], le, np.nan)
    garbage[length:] = np.nan
    p_m, lp_m = _viterbi(li, lt, garbage, mask, length)
    p_z, lp_z = _viterbi(li, lt, zeroed[:length], None, None)
    assert _close(float(lp_m), float(lp_z))
    if float(lp_z) > -np.inf:
        assert _close(float(_plp(li, lt, zeroed[:length], np.asarray(p_m)[:length])), float(lp_z))
    ll_m = float(_ll(li, lt, garbage, mask, length))
    ll_z = float(_ll(li, lt, zeroed[:length]))
    assert _close(ll_m, ll_z)
    alpha, _ = _fwd(li, lt, garbage, mask, length)
    assert not np.any(np.isnan(np.asarray(alpha)))


@settings(SETTINGS, max_examples=20)
@given(hmm_problem(max_T=5, p_zero=0.0, allow_impossible_rows=False), st.data())
def test_batched_equals_one_by_one(prob, data):
    li, lt, le, _, _ = prob
    T, K = le.shape
    B = 3
    les = np.stack([le + b for b in range(B)])
    masks = np.asarray(data.draw(st.lists(st.booleans(), min_size=B * T, max_size=B * T))).reshape(B, T)
    lengths = np.asarray(data.draw(st.lists(st.integers(1, T), min_size=B, max_size=B)))
    paths, lps = _bviterbi(li, lt, les, masks, lengths)
    lls = _bll(li, lt, les, masks, lengths)
    for b in range(B):
        p1, lp1 = _viterbi(li, lt, les[b], masks[b], int(lengths[b]))
        np.testing.assert_array_equal(np.asarray(paths[b]), np.asarray(p1))
        assert _close(float(lps[b]), float(lp1))
        assert _close(float(lls[b]), float(_ll(li, lt, les[b], masks[b], int(lengths[b]))))


# --------------------------------------------------------------------------- impossible samples


@SETTINGS
@given(hmm_problem(p_zero=0.0, allow_impossible_rows=False), st.data())
def test_observable_mask_turns_impossible_rows_into_missing(prob, data):
    """Documented behaviour: viterbi/forward on a sample impossible in every state
    give -inf (never NaN); hmm.observable_mask marks such samples (and NaN rows)
    missing, after which the path is the one of the trial without those samples."""
    li, lt, le, mask, length = prob
    T, _ = le.shape
    t_bad = data.draw(st.integers(0, T - 1))
    bad = le.copy()
    bad[t_bad] = data.draw(st.sampled_from([-np.inf, np.nan]))
    obs = np.asarray(hmm.observable_mask(bad, mask))
    assert not obs[t_bad]
    np.testing.assert_array_equal(np.delete(obs, t_bad), np.delete(mask, t_bad))
    if mask[t_bad] and t_bad < length and np.isneginf(bad[t_bad]).all():
        _, lp = _viterbi(li, lt, bad, mask, length)
        assert float(lp) == -np.inf
        assert float(_ll(li, lt, bad, mask, length)) == -np.inf
    p1, lp1 = _viterbi(li, lt, bad, obs, length)
    p2, lp2 = _viterbi(li, lt, le, obs, length)
    assert _close(float(lp1), float(lp2)) and not np.isnan(float(lp1))
    np.testing.assert_array_equal(np.asarray(p1), np.asarray(p2))


def test_observable_mask_keeps_partly_impossible_rows():
    le = np.array([[0.0, -np.inf], [-np.inf, -np.inf], [np.nan, 0.0], [-1.0, -2.0]])
    np.testing.assert_array_equal(np.asarray(hmm.observable_mask(le)), [True, False, False, True])
    np.testing.assert_array_equal(
        np.asarray(hmm.observable_mask(le, np.array([False, True, True, True]))),
        [False, False, False, True],
    )
    with pytest.raises(ValueError):
        hmm.observable_mask(le, np.ones(3, bool))


def test_brute_force_reference_sanity():
    """The brute force itself on a case worked by hand."""
    li = np.log([0.5, 0.5])
    lt = np.log([[0.9, 0.1], [0.2, 0.8]])
    le = np.log([[0.7, 0.1], [0.2, 0.6]])
    scores, paths = _brute(li, lt, le, np.ones(2, bool), 2)
    # path (1, 1): 0.5 * 0.1 * 0.8 * 0.6 = 0.024; (0, 0): 0.5 * 0.7 * 0.9 * 0.2 = 0.063
    d = {tuple(p): np.exp(s) for p, s in zip(paths, scores)}
    assert d[(0, 0)] == pytest.approx(0.063) and d[(1, 1)] == pytest.approx(0.024)
    path, logp = _viterbi(li, lt, le)
    assert np.exp(float(logp)) == pytest.approx(max(d.values()))
    assert tuple(np.asarray(path)) == max(d, key=d.get)
