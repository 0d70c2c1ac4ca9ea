"""The task's HMM structure: presets, structural zeros, minimum-duration expansion."""

import jax.numpy as jnp
import numpy as np
import pytest

from contactjax import hmm, task


@pytest.mark.parametrize("preset", ["flexible", "rigid"])
@pytest.mark.parametrize("dt", [0.001, 0.02, 0.04])
def test_transition_matrix_rows_and_zeros(preset, dt):
    A = task.transition_matrix(preset, dt, mean_duration=2.0)
    np.testing.assert_allclose(A.sum(axis=1), 1.0, atol=1e-15)
    assert A[1, 3] == 0.0  # never face -> inserted
    np.testing.assert_allclose(np.diag(A), 1.0 - dt / 2.0, rtol=1e-12)
    if preset == "rigid":
        allowed = {(0, 1), (1, 2), (2, 3), (3, 0)}
        for i in range(4):
            for j in range(4):
                if i != j:
                    assert (A[i, j] > 0) == ((i, j) in allowed)
    else:
        assert np.all((A > 0) == task.ALLOWED)


def test_unknown_preset_is_refused():
    with pytest.raises(ValueError, match="preset"):
        task.transition_matrix("loose", 0.02)


def test_min_duration_expansion_is_stochastic_and_keeps_zeros():
    A = task.transition_matrix("flexible", 0.02)
    pi = task.initial_probabilities("flexible")
    pe, Ae, state_of = task.expand_min_duration(pi, A, 5)
    assert Ae.shape == (20, 20) and pe.shape == (20,)
    np.testing.assert_allclose(Ae.sum(axis=1), 1.0, atol=1e-15)
    np.testing.assert_allclose(pe.sum(), 1.0)
    # no sub-state of state 2 (index 1) ever leads into state 4 (index 3)
    assert np.all(Ae[np.ix_(state_of == 1, state_of == 3)] == 0.0)
    # state marginal of the expanded chain's stationary-free step equals A for the last sub-state
    assert Ae[4, 4] == A[0, 0] and Ae[4, 5] == A[0, 1]


def test_min_duration_forbids_short_detours_brute_force():
    """Emissions that favour a 2-step excursion into state 1: with a 4-step minimum
    duration the Viterbi path must either skip it or stay at least 4 steps."""
    A = task.transition_matrix("flexible", 0.02)
    pi = np.array([1.0, 0.0, 0.0, 0.0])
    m = 4
    pe, Ae, state_of = task.expand_min_duration(pi, A, m)
    T = 30
    le = np.full((T, 4), -20.0)
    le[:, 0] = 0.0
    le[14:16, 0] = -20.0
    le[14:16, 1] = 0.0  # two samples that look like face contact
    path, _ = hmm.viterbi(jnp.asarray(task.safe_log(pe)), jnp.asarray(task.safe_log(Ae)),
                          jnp.asarray(le[:, state_of]))
    states = state_of[np.asarray(path)]
    runs = np.split(states, np.flatnonzero(np.diff(states)) + 1)
    assert all(len(r) >= m for r in runs[1:-1]), [len(r) for r in runs]
    # without the expansion the detour is taken
    path1, _ = hmm.viterbi(jnp.asarray(task.safe_log(pi)), jnp.asarray(task.safe_log(A)), jnp.asarray(le))
    assert np.any(np.asarray(path1) == 1)


def test_emission_table_arrays_are_the_table_means_and_log_sds():
    """`table_arrays` (what the pipeline hands its kernels) against the table itself, and
    `from_table` holds the same numbers."""
    table = [[(2.0, 1.5), (0.1, 0.5)], [(-1.0, 0.25), (3.0, 2.0)]]
    means, log_scales = task.GaussianEmissions.table_arrays(table)
    assert isinstance(means, np.ndarray) and isinstance(log_scales, np.ndarray)
    np.testing.assert_array_equal(means, [[2.0, 0.1], [-1.0, 3.0]])
    np.testing.assert_allclose(np.exp(log_scales), [[1.5, 0.5], [0.25, 2.0]], rtol=1e-15)
    em = task.GaussianEmissions.from_table(table)
    np.testing.assert_array_equal(np.asarray(em.means), means)
    np.testing.assert_array_equal(np.asarray(em.log_scales), log_scales)
