"""The batched and the structured (minimum-duration) Viterbi decoders of contactjax.hmm.

References: `jax.vmap(hmm.viterbi)` on the dense duration-expanded chain of
`task.expand_min_duration` (itself checked against brute force in
test_hmm_properties.py), hmmlearn's C++ Viterbi on that chain, and a brute-force
maximum over every state sequence scored in the expanded chain.
"""

from __future__ import annotations

import itertools

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from contactjax import hmm, task

SETTINGS = settings(
    max_examples=25,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
    derandomize=True,
)

_dense = jax.jit(jax.vmap(hmm.viterbi, in_axes=(None, None, 0, 0, 0)))
_bvit = jax.jit(hmm.batched_viterbi)
_struct = jax.jit(hmm.batched_viterbi_min_duration, static_argnums=(3,), static_argnames=("substates",))


def _expanded(li, lt, m):
    """Log (pi_e, A_e, state_of) of the expanded chain, from log 4-state inputs."""
    pe, Ae, so = task.expand_min_duration(np.exp(li), np.exp(lt), m)
    return task.safe_log(pe), task.safe_log(Ae), so


@st.composite
def problem(draw, max_K=3, max_m=4, max_T=7, max_B=3):
    K = draw(st.integers(2, max_K))
    m = draw(st.integers(1, max_m))
    T = draw(st.integers(1, max_T))
    B = draw(st.integers(1, max_B))
    # quantised values make exact ties common: the tie order must match the dense chain's
    q = st.sampled_from([-3.0, -2.0, -1.0, -0.5, 0.0])
    li = np.asarray(draw(st.lists(q, min_size=K, max_size=K)))
    lt = np.asarray(draw(st.lists(q, min_size=K * K, max_size=K * K))).reshape(K, K)
    if draw(st.booleans()):
        lt[draw(st.integers(0, K - 1)), draw(st.integers(0, K - 1))] = -np.inf  # a forbidden move
    le = np.asarray(
        draw(st.lists(st.sampled_from([-4.0, -1.0, 0.0, 1.0, 2.5]), min_size=B * T * K, max_size=B * T * K))
    ).reshape(B, T, K)
    mask = np.asarray(draw(st.lists(st.booleans(), min_size=B * T, max_size=B * T))).reshape(B, T)
    lengths = np.asarray(draw(st.lists(st.integers(1, T), min_size=B, max_size=B)))
    # the log inputs need not be normalised: exp() of them only builds the expanded chain
    return li, lt, le, mask, lengths, m


@SETTINGS
@given(problem())
def test_structured_equals_dense_expanded_chain(prob):
    li, lt, le, mask, lengths, m = prob
    lpe, lAe, so = _expanded(li, lt, m)
    p_ref, lp_ref = _dense(lpe, lAe, le[:, :, so], mask, lengths)
    p_sub, lp = _struct(li, lt, le, m, mask, lengths, substates=True)
    p_st, lp2 = _struct(li, lt, le, m, mask, lengths)
    p_ref, lp_ref, p_sub, p_st = (np.asarray(x) for x in (p_ref, lp_ref, p_sub, p_st))
    np.testing.assert_array_equal(np.asarray(lp), lp_ref)  # same additions: bitwise
    np.testing.assert_array_equal(np.asarray(lp2), lp_ref)
    K = li.shape[0]
    assert p_sub.min() >= 0 and p_sub.max() < K * m
    for b in range(le.shape[0]):
        if np.isfinite(lp_ref[b]):  # an impossible trial's path is unspecified
            np.testing.assert_array_equal(p_sub[b], p_ref[b])
            np.testing.assert_array_equal(p_st[b], so[p_ref[b]])


def _substate_path(states, m):
    """Sub-states of a state sequence in the expanded chain (first segment starts in its last sub-state)."""
    sub = np.empty(len(states), int)
    j = m - 1
    for t, s in enumerate(states):
        if t > 0 and s != states[t - 1]:
            j = 0
        elif t > 0 and j < m - 1:
            j += 1
        sub[t] = s * m + j
    return sub


def _expanded_score(sub, lpe, lAe, le_e):
    score = lpe[sub[0]] + le_e[0, sub[0]]
    for t in range(1, len(sub)):
        score = score + lAe[sub[t - 1], sub[t]] + le_e[t, sub[t]]
    return score


@SETTINGS
@given(problem(max_K=3, max_m=3, max_T=6, max_B=1))
def test_structured_is_the_brute_force_maximum(prob):
    li, lt, le, mask, lengths, m = prob
    L = int(lengths[0])
    lpe, lAe, so = _expanded(li, lt, m)
    le_e = np.where(mask[0, :L, None], le[0, :L], 0.0)[:, so]
    K = li.shape[0]
    best = max(
        _expanded_score(_substate_path(seq, m), lpe, lAe, le_e)
        for seq in itertools.product(range(K), repeat=L)
    )
    p_sub, lp = _struct(li, lt, le, m, mask, lengths, substates=True)
    assert float(lp[0]) == pytest.approx(best, abs=1e-12) or (best == -np.inf and lp[0] == -np.inf)
    if np.isfinite(best):
        path = np.asarray(p_sub[0, :L])
        assert _expanded_score(path, lpe, lAe, le_e) == pytest.approx(best, abs=1e-12)
        # padded steps repeat the last state
        np.testing.assert_array_equal(np.asarray(p_sub[0, L:]), path[-1])


def test_structured_matches_hmmlearn_on_the_pipeline_chain():
    """The pipeline's chain (4 states, 12 sub-states each = 48) against hmmlearn's dense Viterbi."""
    _hmmc = pytest.importorskip("hmmlearn._hmmc")
    rng = np.random.default_rng(3)
    m, B, T = 12, 4, 400
    pi = task.initial_probabilities("flexible")
    A = task.transition_matrix("flexible", 0.04)
    pe, Ae, so = task.expand_min_duration(pi, A, m)
    # piecewise-constant states with noisy Gaussian scores
    z = np.repeat(rng.integers(0, 4, (B, T // 20)), 20, axis=1)
    y = z + 0.8 * rng.standard_normal((B, T))
    le = -0.5 * (y[..., None] - np.arange(4.0)) ** 2
    p_sub, lp = _struct(task.safe_log(pi), task.safe_log(A), le, m, None, None, substates=True)
    for b in range(B):
        ref_lp, ref_path = _hmmc.viterbi(pe, Ae, le[b][:, so])
        np.testing.assert_array_equal(np.asarray(p_sub[b]), ref_path)
        assert float(lp[b]) == pytest.approx(ref_lp, rel=1e-12)


@pytest.mark.parametrize("B,K", [(1, 4), (39, 4), (40, 4), (41, 4), (300, 4), (45, 20)])
def test_batched_viterbi_equals_one_by_one_across_block_boundaries(B, K):
    """`batched_viterbi` runs blocks of VITERBI_BLOCK (40) trials, padding the last: rows as `viterbi`."""
    rng = np.random.default_rng(B)
    T = 23
    li = np.log(rng.dirichlet(np.ones(K)))
    lt = np.log(rng.dirichlet(np.ones(K), K))
    lt[1, 3] = -np.inf
    le = 2.0 * rng.standard_normal((B, T, K))
    mask = rng.random((B, T)) > 0.2
    lengths = rng.integers(1, T + 1, B)
    p, lp = _bvit(li, lt, le, mask, lengths)
    p_ref, lp_ref = _dense(li, lt, le, mask, lengths)
    np.testing.assert_array_equal(np.asarray(p), np.asarray(p_ref))
    np.testing.assert_array_equal(np.asarray(lp), np.asarray(lp_ref))


@pytest.mark.parametrize("K", [1, 3, 8, 9])  # one state, an odd count, the 24-bit limit, the blocked path
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_batched_viterbi_packed_pointers_equal_vmap(K, dtype):
    """K <= 8 packs each step's K back-pointers into one word carried as a float: every
    pointer value in every slot (K = 8: 24 bits, the float32 limit), exact ties, forbidden
    moves, missing samples and clipped lengths give `viterbi`'s rows. K = 9 takes the
    blocked path."""
    rng = np.random.default_rng(100 + K)
    B, T = 57, 31
    q = np.array([-3.0, -2.0, -1.0, -0.5, 0.0])
    for quantised in (False, True):
        if quantised:  # exact ties everywhere: the lower index must win, as in viterbi
            li, lt, le = rng.choice(q, K), rng.choice(q, (K, K)), rng.choice(q, (B, T, K))
        else:
            li = np.log(rng.dirichlet(np.ones(K)))
            lt = np.log(rng.dirichlet(np.ones(K), K))
            le = 2.0 * rng.standard_normal((B, T, K))
        if K > 2:
            lt[0, K - 1] = lt[K - 1, 1] = -np.inf
        li, lt, le = (x.astype(dtype) for x in (li, lt, le))
        mask = rng.random((B, T)) > 0.2
        lengths = rng.integers(-2, T + 4, B)  # clipped to [1, T]
        p, lp = _bvit(li, lt, le, mask, lengths)
        p_ref, lp_ref = _dense(li, lt, le, mask, np.clip(lengths, 1, T))
        assert p.dtype == np.int32 and lp.dtype == dtype
        np.testing.assert_array_equal(np.asarray(p), np.asarray(p_ref))
        np.testing.assert_array_equal(np.asarray(lp), np.asarray(lp_ref))
        p, lp = _bvit(li, lt, le)
        p_ref, lp_ref = _dense(li, lt, le, np.ones((B, T), bool), np.full(B, T))
        np.testing.assert_array_equal(np.asarray(p), np.asarray(p_ref))
        np.testing.assert_array_equal(np.asarray(lp), np.asarray(lp_ref))
        # the reference paths enter every state, so pointers to each of them are decoded
        assert len(np.unique(np.asarray(p_ref))) == K


def test_batched_viterbi_many_states_falls_back_to_vmap():
    rng = np.random.default_rng(0)
    K, T, B = 130, 4, 2
    li = np.log(rng.dirichlet(np.ones(K)))
    lt = np.log(rng.dirichlet(np.ones(K), K))
    le = rng.standard_normal((B, T, K))
    p, lp = hmm.batched_viterbi(li, lt, le, None, np.array([4, 2]))
    p_ref, lp_ref = _dense(li, lt, le, np.ones((B, T), bool), np.array([4, 2]))
    np.testing.assert_array_equal(np.asarray(p), np.asarray(p_ref))
    np.testing.assert_allclose(np.asarray(lp), np.asarray(lp_ref), rtol=0, atol=0)


def test_single_sequence_wrapper_and_errors():
    rng = np.random.default_rng(1)
    li = np.log(np.full(3, 1 / 3))
    lt = np.log(rng.dirichlet(np.ones(3), 3))
    le = rng.standard_normal((9, 3))
    mask = np.arange(9) != 4
    p, lp = hmm.viterbi_min_duration(li, lt, le, 2, mask, 7)
    pb, lpb = hmm.batched_viterbi_min_duration(li, lt, le[None], 2, mask[None], np.array([7]))
    np.testing.assert_array_equal(np.asarray(p), np.asarray(pb[0]))
    assert float(lp) == float(lpb[0])
    with pytest.raises(ValueError, match="min_duration must be >= 1"):
        hmm.viterbi_min_duration(li, lt, le, 0)
    with pytest.raises(ValueError, match="log_emis last dimension"):
        hmm.viterbi_min_duration(li, lt, le[:, :2], 2)
    with pytest.raises(ValueError, match="need 2 <= K"):
        hmm.batched_viterbi_min_duration(li[:1], lt[:1, :1], le[None, :, :1], 3)


@pytest.mark.parametrize("K,m", [(2, 2), (3, 3), (2, 4)])
def test_structured_tie_order_on_many_quantised_problems(K, m):
    """Exact ties everywhere (values on a coarse grid): paths equal the dense chain's, row by row.

    One batched call per (K, m) over many small problems sharing the model but
    with emissions drawn from five values, so stay-vs-advance and entry ties occur.
    """
    rng = np.random.default_rng(10 * K + m)
    B, T = 400, 7
    grid = np.array([-2.0, -1.0, 0.0])
    for _ in range(3):
        li = rng.choice(grid, K)
        lt = rng.choice(grid, (K, K))
        le = rng.choice(np.array([-1.0, 0.0, 1.0]), (B, T, K))
        lengths = rng.integers(1, T + 1, B)
        mask = rng.random((B, T)) > 0.1
        lpe, lAe, so = _expanded(li, lt, m)
        p_ref, lp_ref = _dense(lpe, lAe, le[:, :, so], mask, lengths)
        p_sub, lp = _struct(li, lt, le, m, mask, lengths, substates=True)
        np.testing.assert_array_equal(np.asarray(lp), np.asarray(lp_ref))
        np.testing.assert_array_equal(np.asarray(p_sub), np.asarray(p_ref))
