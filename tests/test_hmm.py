"""Tests for contactjax.hmm against independent references.

References used (never the module against itself):

- brute-force enumeration of all K^T state paths in NumPy (small K, T);
- hmmlearn's compiled recursions (`hmmlearn._hmmc.viterbi / forward_log /
  backward_log`) for long sequences;
- closed forms (prior marginals for a fully masked trial, the identity
  d log p(y) / d log_emis[t, k] = P(s_t = k | y), expected transition counts,
  central finite differences);
- scipy.stats.norm.logpdf for the Gaussian emissions.

Tolerances: everything runs in float64. Small brute-force problems agree to
~1e-14, so 1e-10 (relative) / 1e-12 (absolute) leaves room for summation-order
differences only. Long sequences accumulate O(T) rounding in the log-likelihood
(|log p| ~ 1e3..1e5), hence 1e-8 relative there.
"""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.special
import scipy.stats

from contactjax import hmm

# Brute force vs module, float64, T <= 6: only summation order differs.
RTOL = 1e-10
ATOL = 1e-12


# ---------------------------------------------------------------------------
# Independent NumPy references
# ---------------------------------------------------------------------------


def _random_model(rng, K, trans_zeros=(), init_zeros=()):
    """Random normalised (log_init, log_trans) with structural zeros."""
    init = rng.dirichlet(np.ones(K))
    trans = rng.dirichlet(np.ones(K), size=K)
    for k in init_zeros:
        init[k] = 0.0
    for i, j in trans_zeros:
        trans[i, j] = 0.0
    init /= init.sum()
    trans /= trans.sum(axis=1, keepdims=True)
    with np.errstate(divide="ignore"):
        return np.log(init), np.log(trans)


def _brute(log_init, log_trans, log_emis, mask=None):
    """Enumerate all K^T paths. Returns dict with the Viterbi path, its joint
    log-prob, log Z, posteriors gamma (T, K) and expected transition counts
    (K, K)."""
    T, K = log_emis.shape
    paths = np.array(list(itertools.product(range(K), repeat=T)))  # (N, T)
    e = log_emis if mask is None else np.where(np.asarray(mask)[:, None], log_emis, 0.0)
    joint = (
        log_init[paths[:, 0]]
        + e[np.arange(T)[None, :], paths].sum(axis=1)
        + log_trans[paths[:, :-1], paths[:, 1:]].sum(axis=1)
    )
    logZ = scipy.special.logsumexp(joint)
    w = np.exp(joint - logZ)  # (N,)
    gamma = np.zeros((T, K))
    for t in range(T):
        np.add.at(gamma[t], paths[:, t], w)
    counts = np.zeros((K, K))
    for t in range(T - 1):
        np.add.at(counts, (paths[:, t], paths[:, t + 1]), w)
    best = int(np.argmax(joint))
    return dict(
        path=paths[best],
        log_prob=joint[best],
        logZ=logZ,
        gamma=gamma,
        counts=counts,
        paths=paths,
        joint=joint,
    )


# Brute-force cases: (name, K, T, trans_zeros, init_zeros, mask)
_CASES = [
    ("dense", 3, 6, (), (), None),
    ("structural_zeros", 4, 5, ((1, 3), (2, 0), (3, 3)), (2,), None),
    # state 2 can never be entered: a whole log_trans column and log_init[2] are -inf,
    # so every log-sum-exp into state 2 is over an all -inf set.
    ("unreachable_state", 3, 6, ((0, 2), (1, 2), (2, 2)), (2,), None),
    # left-to-right chain: lots of -inf, some states unreachable early on.
    (
        "left_to_right",
        4,
        6,
        ((1, 0), (2, 0), (2, 1), (3, 0), (3, 1), (3, 2), (0, 2), (0, 3), (1, 3)),
        (1, 2, 3),
        None,
    ),
    ("missing_obs", 3, 6, ((0, 1),), (), np.array([True, False, True, False, False, True])),
    ("all_missing", 3, 5, ((2, 1),), (), np.zeros(5, dtype=bool)),
]


def _case_data(K, T, trans_zeros, init_zeros, seed):
    rng = np.random.default_rng(seed)
    log_init, log_trans = _random_model(rng, K, trans_zeros, init_zeros)
    log_emis = rng.normal(scale=1.5, size=(T, K))
    return log_init, log_trans, log_emis


@pytest.mark.parametrize("case", _CASES, ids=[c[0] for c in _CASES])
def test_brute_force(case):
    name, K, T, tz, iz, mask = case
    log_init, log_trans, log_emis = _case_data(K, T, tz, iz, seed=sum(map(ord, name)))
    if mask is not None:
        log_emis[~mask] = np.nan  # missing entries must not leak
    ref = _brute(log_init, log_trans, log_emis, mask)

    path, log_prob = hmm.viterbi(log_init, log_trans, log_emis, mask)
    assert path.dtype == jnp.int32 and path.shape == (T,)
    np.testing.assert_array_equal(np.asarray(path), ref["path"])
    np.testing.assert_allclose(log_prob, ref["log_prob"], rtol=RTOL, atol=ATOL)

    ll = hmm.log_likelihood(log_init, log_trans, log_emis, mask)
    np.testing.assert_allclose(ll, ref["logZ"], rtol=RTOL, atol=ATOL)

    gamma, ll2 = hmm.posteriors(log_init, log_trans, log_emis, mask)
    np.testing.assert_allclose(ll2, ref["logZ"], rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(gamma, ref["gamma"], rtol=RTOL, atol=ATOL)

    # alpha + beta = log of the unnormalised marginal (brute force: log Z + log gamma).
    log_alpha, ll3 = hmm.forward(log_init, log_trans, log_emis, mask)
    log_beta = hmm.backward(log_init, log_trans, log_emis, mask)
    assert not np.any(np.isnan(log_alpha)) and not np.any(np.isnan(log_beta))
    np.testing.assert_allclose(ll3, ref["logZ"], rtol=RTOL, atol=ATOL)
    with np.errstate(divide="ignore"):
        expect = ref["logZ"] + np.log(ref["gamma"])
    np.testing.assert_allclose(np.asarray(log_alpha + log_beta), expect, rtol=RTOL, atol=1e-10)
    # alpha[t] itself: brute force over the prefix y_0..y_t, grouped by s_t.
    for t in (0, T // 2, T - 1):
        pre_mask = None if mask is None else mask[: t + 1]
        pre = _brute(log_init, log_trans, log_emis[: t + 1], pre_mask)
        for k in range(K):
            sel = pre["paths"][:, -1] == k
            want = scipy.special.logsumexp(pre["joint"][sel])
            np.testing.assert_allclose(log_alpha[t, k], want, rtol=RTOL, atol=ATOL)

    # path_log_prob of arbitrary paths equals the enumerated joint.
    rng = np.random.default_rng(1)
    for idx in rng.choice(len(ref["paths"]), size=8, replace=False):
        lp = hmm.path_log_prob(log_init, log_trans, log_emis, ref["paths"][idx], mask)
        np.testing.assert_allclose(lp, ref["joint"][idx], rtol=RTOL, atol=ATOL)


@pytest.mark.parametrize("length", [1, 3, 5])
def test_length_padding_equals_truncated(length):
    K, T = 4, 6
    tz = ((1, 3), (3, 0))
    log_init, log_trans, log_emis = _case_data(K, T, tz, (0,), seed=10 + length)
    mask = np.array([True, False, True, True, False, True])
    ref = _brute(log_init, log_trans, log_emis[:length], mask[:length])
    padded = log_emis.copy()
    padded[length:] = np.nan  # padding must not leak, whatever it holds

    for L in (length, jnp.asarray(length)):  # python int and array scalar
        path, log_prob = hmm.viterbi(log_init, log_trans, padded, mask, L)
        np.testing.assert_array_equal(np.asarray(path[:length]), ref["path"])
        np.testing.assert_array_equal(np.asarray(path[length:]), ref["path"][-1])
        np.testing.assert_allclose(log_prob, ref["log_prob"], rtol=RTOL, atol=ATOL)

        ll = hmm.log_likelihood(log_init, log_trans, padded, mask, L)
        np.testing.assert_allclose(ll, ref["logZ"], rtol=RTOL, atol=ATOL)

        gamma, _ = hmm.posteriors(log_init, log_trans, padded, mask, L)
        np.testing.assert_allclose(gamma[:length], ref["gamma"], rtol=RTOL, atol=ATOL)
        np.testing.assert_array_equal(np.asarray(gamma[length:]), 0.0)

        log_alpha, _ = hmm.forward(log_init, log_trans, padded, mask, L)
        log_beta = hmm.backward(log_init, log_trans, padded, mask, L)
        # Documented padding semantics: alpha repeats alpha[length-1], beta = 0.
        np.testing.assert_array_equal(
            np.asarray(log_alpha[length:]),
            np.broadcast_to(np.asarray(log_alpha[length - 1]), (T - length, K)),
        )
        np.testing.assert_array_equal(np.asarray(log_beta[length - 1 :]), 0.0)
        # Unpadded results on the truncated sequence: bitwise-level agreement.
        la_trunc, _ = hmm.forward(log_init, log_trans, log_emis[:length], mask[:length])
        lb_trunc = hmm.backward(log_init, log_trans, log_emis[:length], mask[:length])
        np.testing.assert_allclose(log_alpha[:length], la_trunc, rtol=1e-14, atol=0)
        np.testing.assert_allclose(log_beta[:length], lb_trunc, rtol=1e-14, atol=0)

        lp = hmm.path_log_prob(log_init, log_trans, padded, path, mask, L)
        np.testing.assert_allclose(lp, ref["log_prob"], rtol=RTOL, atol=ATOL)


def test_padding_repeats_last_state_on_alternating_chain():
    # A strongly alternating chain: if padded steps were treated as real transitions
    # the padded tail (and the backtrace into the real part) would alternate.
    log_init = np.log([0.5, 0.5])
    log_trans = np.log([[0.01, 0.99], [0.99, 0.01]])
    T, L = 8, 3
    log_emis = np.zeros((T, 2))
    log_emis[0] = np.log([0.9, 0.1])
    log_emis[L:] = np.nan
    ref = _brute(log_init, log_trans, log_emis[:L])
    np.testing.assert_array_equal(ref["path"], [0, 1, 0])
    path, lp = hmm.viterbi(log_init, log_trans, log_emis, None, L)
    np.testing.assert_array_equal(np.asarray(path), [0, 1, 0, 0, 0, 0, 0, 0])
    np.testing.assert_allclose(lp, ref["log_prob"], rtol=RTOL, atol=ATOL)
    ll = hmm.log_likelihood(log_init, log_trans, log_emis, None, L)
    np.testing.assert_allclose(ll, ref["logZ"], rtol=RTOL, atol=ATOL)


# ---------------------------------------------------------------------------
# hmmlearn reference on a long sequence
# ---------------------------------------------------------------------------


def _hmmlearn_model(K=4, seed=0):
    rng = np.random.default_rng(seed)
    init = rng.dirichlet(np.ones(K))
    trans = rng.dirichlet(np.ones(K) * 2.0, size=K)
    trans[1, 3] = 0.0  # structural zero: 1 -> 3 impossible
    trans /= trans.sum(axis=1, keepdims=True)
    return init, trans


def _hmmc():
    return pytest.importorskip("hmmlearn._hmmc")


def test_hmmlearn_long_sequence():
    _hmmc_mod = _hmmc()
    K, T = 4, 2000
    init, trans = _hmmlearn_model(K)
    rng = np.random.default_rng(3)
    log_emis = rng.normal(scale=2.0, size=(T, K))
    with np.errstate(divide="ignore"):
        log_init, log_trans = np.log(init), np.log(trans)

    ref_lp, ref_path = _hmmc_mod.viterbi(init, trans, log_emis)
    ref_ll, ref_fwd = _hmmc_mod.forward_log(init, trans, log_emis)
    ref_bwd = _hmmc_mod.backward_log(init, trans, log_emis)

    path, lp = jax.jit(hmm.viterbi)(log_init, log_trans, log_emis)
    np.testing.assert_array_equal(np.asarray(path), np.asarray(ref_path))
    # |log p| ~ 5e3: O(T) rounding in both implementations -> 1e-8 relative.
    np.testing.assert_allclose(lp, ref_lp, rtol=1e-8)

    log_alpha, ll = jax.jit(hmm.forward)(log_init, log_trans, log_emis)
    np.testing.assert_allclose(ll, ref_ll, rtol=1e-8)
    np.testing.assert_allclose(log_alpha, ref_fwd, rtol=1e-8)
    log_beta = jax.jit(hmm.backward)(log_init, log_trans, log_emis)
    np.testing.assert_allclose(log_beta, ref_bwd, rtol=1e-8, atol=1e-8)

    gamma, _ = jax.jit(hmm.posteriors)(log_init, log_trans, log_emis)
    ref_gamma = np.exp(ref_fwd + ref_bwd - ref_ll)
    # Probabilities from exp(a + b - ll) with |a|, |ll| ~ 5e3: abs error ~ 1e-12 * 5e3.
    np.testing.assert_allclose(gamma, ref_gamma, atol=1e-8)
    np.testing.assert_allclose(gamma.sum(axis=1), 1.0, atol=1e-10)

    # The decoded path never uses the forbidden transition.
    p = np.asarray(path)
    assert not np.any((p[:-1] == 1) & (p[1:] == 3))


# ---------------------------------------------------------------------------
# Masks
# ---------------------------------------------------------------------------


def test_fully_masked_trial_is_prior():
    K, T = 4, 7
    log_init, log_trans, log_emis = _case_data(K, T, ((0, 3), (2, 2)), (1,), seed=5)
    log_emis[:] = np.nan
    mask = np.zeros(T, dtype=bool)
    # Sum over paths of prior path probabilities = 1 -> log-likelihood 0.
    ll = hmm.log_likelihood(log_init, log_trans, log_emis, mask)
    np.testing.assert_allclose(ll, 0.0, atol=1e-13)
    # Posteriors = prior marginals init @ P^t.
    gamma, _ = hmm.posteriors(log_init, log_trans, log_emis, mask)
    p = np.exp(log_init)
    P = np.exp(log_trans)
    for t in range(T):
        np.testing.assert_allclose(gamma[t], p, atol=1e-13)
        p = p @ P
    # Viterbi = most probable prior path (brute force with zero emissions).
    ref = _brute(log_init, log_trans, np.zeros((T, K)))
    path, lp = hmm.viterbi(log_init, log_trans, log_emis, mask)
    np.testing.assert_array_equal(np.asarray(path), ref["path"])
    np.testing.assert_allclose(lp, ref["log_prob"], rtol=RTOL, atol=ATOL)


def test_mask_equals_zero_emission():
    K, T = 4, 40
    log_init, log_trans, log_emis = _case_data(K, T, ((1, 3),), (), seed=6)
    rng = np.random.default_rng(7)
    mask = rng.random(T) > 0.4
    zeroed = np.where(mask[:, None], log_emis, 0.0)
    nanned = np.where(mask[:, None], log_emis, np.nan)
    # Exact equality: the module's where() produces exactly the zeroed array.
    for fn in (hmm.viterbi, hmm.log_likelihood, hmm.posteriors, hmm.forward, hmm.backward):
        a = fn(log_init, log_trans, nanned, mask)
        b = fn(log_init, log_trans, zeroed)
        for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


# ---------------------------------------------------------------------------
# vmap / jit
# ---------------------------------------------------------------------------


def test_batched_matches_per_trial_and_jit():
    K, T, B = 4, 12, 5
    log_init, log_trans, _ = _case_data(K, T, ((1, 3), (0, 2)), (3,), seed=8)
    rng = np.random.default_rng(9)
    lengths = np.array([12, 7, 1, 9, 3])
    log_emis = rng.normal(scale=1.5, size=(B, T, K))
    mask = rng.random((B, T)) > 0.3
    for b, L in enumerate(lengths):
        log_emis[b, L:] = np.nan

    paths, lps = hmm.batched_viterbi(log_init, log_trans, log_emis, mask, lengths)
    lls = hmm.batched_log_likelihood(log_init, log_trans, log_emis, mask, lengths)
    jpaths, jlps = jax.jit(hmm.batched_viterbi)(log_init, log_trans, log_emis, mask, lengths)
    jlls = jax.jit(hmm.batched_log_likelihood)(log_init, log_trans, log_emis, mask, lengths)
    assert paths.shape == (B, T) and lps.shape == (B,) and lls.shape == (B,)
    np.testing.assert_array_equal(np.asarray(jpaths), np.asarray(paths))
    np.testing.assert_allclose(jlps, lps, rtol=1e-14)
    np.testing.assert_allclose(jlls, lls, rtol=1e-14)

    for b, L in enumerate(lengths):
        # Reference: unpadded per-trial call on the truncated sequence, and brute force
        # for the short ones.
        p, lp = hmm.viterbi(log_init, log_trans, log_emis[b, :L], mask[b, :L])
        ll = hmm.log_likelihood(log_init, log_trans, log_emis[b, :L], mask[b, :L])
        np.testing.assert_array_equal(np.asarray(paths[b, :L]), np.asarray(p))
        np.testing.assert_array_equal(np.asarray(paths[b, L:]), int(p[-1]))
        np.testing.assert_allclose(lps[b], lp, rtol=1e-13)
        np.testing.assert_allclose(lls[b], ll, rtol=1e-13)
        if L <= 5:
            ref = _brute(log_init, log_trans, log_emis[b, :L], mask[b, :L])
            np.testing.assert_array_equal(np.asarray(paths[b, :L]), ref["path"])
            np.testing.assert_allclose(lls[b], ref["logZ"], rtol=RTOL, atol=ATOL)

    # No lengths / no mask: plain vmap over full sequences.
    full = rng.normal(size=(B, T, K))
    lls_full = hmm.batched_log_likelihood(log_init, log_trans, full)
    for b in range(B):
        np.testing.assert_allclose(
            lls_full[b], hmm.log_likelihood(log_init, log_trans, full[b]), rtol=1e-13
        )


def test_jit_traced_length_matches_eager():
    K, T = 3, 6
    log_init, log_trans, log_emis = _case_data(K, T, ((0, 1),), (), seed=11)
    mask = np.array([True, True, False, True, True, True])
    jv = jax.jit(hmm.viterbi)
    jp = jax.jit(hmm.posteriors)
    for L in (2, 6):
        ref = _brute(log_init, log_trans, log_emis[:L], mask[:L])
        path, lp = jv(log_init, log_trans, log_emis, mask, jnp.asarray(L))
        gamma, ll = jp(log_init, log_trans, log_emis, mask, jnp.asarray(L))
        ep, elp = hmm.viterbi(log_init, log_trans, log_emis, mask, L)
        np.testing.assert_array_equal(np.asarray(path), np.asarray(ep))
        np.testing.assert_allclose(lp, elp, rtol=1e-14)
        np.testing.assert_array_equal(np.asarray(path[:L]), ref["path"])
        np.testing.assert_allclose(ll, ref["logZ"], rtol=RTOL, atol=ATOL)
        np.testing.assert_allclose(gamma[:L], ref["gamma"], rtol=RTOL, atol=ATOL)


# ---------------------------------------------------------------------------
# Gradients
# ---------------------------------------------------------------------------

_grad_ll = jax.jit(jax.grad(hmm.log_likelihood, argnums=(0, 1, 2)))


@pytest.mark.parametrize("case", [_CASES[1], _CASES[2], _CASES[3]], ids=lambda c: c[0])
def test_grad_identities_with_structural_zeros(case):
    name, K, T, tz, iz, _ = case
    log_init, log_trans, log_emis = _case_data(K, T, tz, iz, seed=20)
    mask = np.ones(T, dtype=bool)
    mask[2] = False
    length = T - 1
    ref = _brute(log_init, log_trans, log_emis[:length], mask[:length])

    g_init, g_trans, g_emis = _grad_ll(log_init, log_trans, log_emis, mask, length)
    for g in (g_init, g_trans, g_emis):
        assert np.all(np.isfinite(np.asarray(g)))

    # d log p(y) / d log_emis[t, k] = gamma[t, k] on observed steps, 0 on missing/padded.
    want = np.where(mask[:length, None], ref["gamma"], 0.0)
    np.testing.assert_allclose(g_emis[:length], want, rtol=RTOL, atol=ATOL)
    np.testing.assert_array_equal(np.asarray(g_emis[length:]), 0.0)
    # d/d log_trans[i, j] = expected number of i -> j transitions; 0 for structural zeros.
    np.testing.assert_allclose(g_trans, ref["counts"], rtol=RTOL, atol=ATOL)
    # d/d log_init[k] = gamma[0, k].
    np.testing.assert_allclose(g_init, ref["gamma"][0], rtol=RTOL, atol=ATOL)

    # Central finite differences w.r.t. finite log_trans entries. h = 1e-5 gives
    # truncation ~h^2 ~ 1e-10 and rounding ~eps*|f|/h ~ 1e-10, far below 1e-6.
    f = jax.jit(lambda lt: hmm.log_likelihood(log_init, lt, log_emis, mask, length))
    h = 1e-5
    for i, j in itertools.product(range(K), range(K)):
        if not np.isfinite(log_trans[i, j]):
            continue
        d = np.zeros((K, K))
        d[i, j] = h
        fd = (f(log_trans + d) - f(log_trans - d)) / (2 * h)
        np.testing.assert_allclose(g_trans[i, j], fd, atol=1e-6)


def test_impossible_observation_no_nan():
    K, T = 3, 6
    log_init, log_trans, log_emis = _case_data(K, T, ((0, 2),), (), seed=21)
    log_emis[3] = -np.inf  # observation impossible under every state
    ll = hmm.log_likelihood(log_init, log_trans, log_emis)
    assert ll == -np.inf
    log_alpha, _ = hmm.forward(log_init, log_trans, log_emis)
    log_beta = hmm.backward(log_init, log_trans, log_emis)
    assert not np.any(np.isnan(log_alpha)) and not np.any(np.isnan(log_beta))
    assert np.all(np.isfinite(np.asarray(log_alpha[:3])))
    assert np.all(np.asarray(log_alpha[3:]) == -np.inf)
    gamma, _ = hmm.posteriors(log_init, log_trans, log_emis)
    np.testing.assert_array_equal(np.asarray(gamma), 0.0)  # documented
    grads = _grad_ll(log_init, log_trans, log_emis, None, None)
    for g in grads:
        np.testing.assert_array_equal(np.asarray(g), 0.0)  # documented: zero, never NaN
    _, lp = hmm.viterbi(log_init, log_trans, log_emis)
    assert lp == -np.inf


# ---------------------------------------------------------------------------
# Stability on a very long sequence
# ---------------------------------------------------------------------------


def test_long_sequence_stability():
    K, T = 4, 100_000
    init, trans = _hmmlearn_model(K, seed=1)
    trans[2, 0] = 0.0  # a second structural zero
    trans /= trans.sum(axis=1, keepdims=True)
    with np.errstate(divide="ignore"):
        log_init, log_trans = np.log(init), np.log(trans)
    rng = np.random.default_rng(12)
    log_emis = rng.normal(scale=2.0, size=(T, K))

    ll = jax.jit(hmm.log_likelihood)(log_init, log_trans, log_emis)
    path, lp = jax.jit(hmm.viterbi)(log_init, log_trans, log_emis)

    assert np.isfinite(float(ll)) and np.isfinite(float(lp))
    assert float(lp) <= float(ll)
    p = np.asarray(path)
    assert p.min() >= 0 and p.max() < K
    assert np.all(np.isfinite(log_trans[p[:-1], p[1:]])), "path uses a forbidden transition"
    assert np.isfinite(log_init[p[0]])
    # The reported log_prob is the joint of the reported path (|lp| ~ 2e5: 1e-9 relative).
    lp_path = hmm.path_log_prob(log_init, log_trans, log_emis, path)
    np.testing.assert_allclose(lp_path, lp, rtol=1e-9)

    # Cross-check with hmmlearn (O(T) rounding in both -> 1e-8 relative).
    _hmmc_mod = _hmmc()
    ref_lp, ref_path = _hmmc_mod.viterbi(init, trans, log_emis)
    ref_ll, _ = _hmmc_mod.forward_log(init, trans, log_emis)
    np.testing.assert_allclose(ll, ref_ll, rtol=1e-8)
    np.testing.assert_allclose(lp, ref_lp, rtol=1e-8)
    np.testing.assert_array_equal(p, np.asarray(ref_path))


# ---------------------------------------------------------------------------
# Gaussian emissions
# ---------------------------------------------------------------------------


def test_gaussian_log_emissions_vs_scipy():
    rng = np.random.default_rng(13)
    T, D, K = 30, 3, 4
    obs = rng.normal(size=(T, D))
    means = rng.normal(size=(K, D))
    log_scales = rng.normal(scale=0.5, size=(K, D))
    obs_mask = rng.random((T, D)) > 0.3
    obs_mask[0] = False  # fully unobserved row -> all-zero row
    obs_nan = np.where(obs_mask, obs, np.nan)

    out = hmm.gaussian_log_emissions(obs_nan, obs_mask, means, log_scales)
    assert out.shape == (T, K)
    ref = np.zeros((T, K))
    for t in range(T):
        for k in range(K):
            d = obs_mask[t]
            ref[t, k] = scipy.stats.norm.logpdf(
                obs[t, d], loc=means[k, d], scale=np.exp(log_scales[k, d])
            ).sum()
    np.testing.assert_allclose(out, ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(out[0]), 0.0)

    full = hmm.gaussian_log_emissions(obs, None, means, log_scales)
    ref_full = scipy.stats.norm.logpdf(
        obs[:, None, :], loc=means[None], scale=np.exp(log_scales)[None]
    ).sum(-1)
    np.testing.assert_allclose(full, ref_full, rtol=1e-12, atol=1e-12)

    # NaN in masked entries never reaches gradients.
    def loss(m, s):
        le = hmm.gaussian_log_emissions(obs_nan, obs_mask, m, s)
        return hmm.log_likelihood(jnp.log(jnp.ones(K) / K), jnp.log(jnp.ones((K, K)) / K), le)

    gm, gs = jax.grad(loss, argnums=(0, 1))(means, log_scales)
    assert np.all(np.isfinite(np.asarray(gm))) and np.all(np.isfinite(np.asarray(gs)))


# ---------------------------------------------------------------------------
# Validation
# ---------------------------------------------------------------------------


def test_shape_validation():
    K, T = 3, 5
    li, lt, le = np.zeros(K), np.zeros((K, K)), np.zeros((T, K))
    with pytest.raises(ValueError, match="log_trans must have shape"):
        hmm.viterbi(li, np.zeros((K, K + 1)), le)
    with pytest.raises(ValueError, match="last dimension must be K"):
        hmm.log_likelihood(li, lt, np.zeros((T, K + 1)))
    with pytest.raises(ValueError, match="log_init must have shape"):
        hmm.forward(np.zeros((K, 1)), lt, le)
    with pytest.raises(ValueError, match="batched"):
        hmm.posteriors(li, lt, np.zeros((2, T, K)))
    with pytest.raises(ValueError, match="mask must have shape"):
        hmm.backward(li, lt, le, np.ones(T + 1, dtype=bool))
    with pytest.raises(ValueError, match="length must satisfy"):
        hmm.viterbi(li, lt, le, None, T + 1)
    with pytest.raises(ValueError, match="length must satisfy"):
        hmm.viterbi(li, lt, le, None, 0)
    with pytest.raises(ValueError, match="path must have shape"):
        hmm.path_log_prob(li, lt, le, np.zeros(T - 1, dtype=int))
    with pytest.raises(ValueError, match=r"\(B, T, K\)"):
        hmm.batched_viterbi(li, lt, le)
    with pytest.raises(ValueError, match="lengths must have shape"):
        hmm.batched_log_likelihood(li, lt, np.zeros((2, T, K)), None, np.array([1, 2, 3]))
    with pytest.raises(ValueError, match="log_scales"):
        hmm.gaussian_log_emissions(np.zeros((T, 2)), None, np.zeros((K, 2)), np.zeros((K, 3)))
