"""The peg-in-hole task: contact-state network and HMM parameters.

States (1-based in results, 0-based inside the HMM): 1 free, 2 face,
3 tilted entry, 4 inserted. A direct 2 -> 4 transition is impossible and is a
structural zero (``-inf`` in log space) in every preset.

Transition probabilities are built per analysis time step ``dt`` from rates:
``P(leave state i in one step) = dt / mean_duration`` so data at any rate gets
the same expected segment durations.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

STATE_NAMES = ("free", "face", "tilted entry", "inserted")
N_STATES = 4

#: allowed[i, j]: transition from state i+1 to j+1 is physically possible.
ALLOWED = np.array(
    [
        [1, 1, 1, 1],
        [1, 1, 1, 0],  # never 2 -> 4
        [1, 1, 1, 1],
        [1, 1, 1, 1],
    ],
    dtype=bool,
)
#: the most likely successor of each state (1 -> 2 -> 3 -> 4 -> 1).
LIKELY_NEXT = np.array([1, 2, 3, 0])


def transition_matrix(
    preset: str, dt: float, mean_duration: float = 2.0, likely_share: float = 0.7
) -> np.ndarray:
    """Transition probabilities (4, 4) per step of ``dt`` seconds.

    **Arguments:**
    - `preset`: ``"flexible"`` (HMM-2f: every physically possible transition,
      the most likely successor gets ``likely_share`` of the leaving mass) or
      ``"rigid"`` (HMM-2r: only 1 -> 2 -> 3 -> 4 -> 1).
    - `dt`: time step (s); `mean_duration`: expected time in a state (s).

    **Returns:** row-stochastic (4, 4) numpy array with exact zeros where forbidden.
    """
    p_leave = min(0.5, dt / mean_duration)
    A = np.zeros((N_STATES, N_STATES))
    for i in range(N_STATES):
        nxt = LIKELY_NEXT[i]
        others = [j for j in range(N_STATES) if j != i and j != nxt and ALLOWED[i, j]]
        if preset == "rigid":
            A[i, nxt] = p_leave
        elif preset == "flexible":
            A[i, nxt] = p_leave * likely_share
            for j in others:
                A[i, j] = p_leave * (1.0 - likely_share) / len(others)
        else:
            raise ValueError(f"unknown transition preset {preset!r} (use 'flexible' or 'rigid')")
        A[i, i] = 1.0 - A[i].sum()
    return A


def initial_probabilities(preset: str) -> np.ndarray:
    """Initial-state probabilities: the rigid preset starts in free space for sure."""
    if preset == "rigid":
        return np.array([1.0, 0.0, 0.0, 0.0])
    return np.array([0.7, 0.1, 0.1, 0.1])


def safe_log(x) -> np.ndarray:
    """``log(x)`` with exact zeros mapped to ``-inf`` (structural zeros) without warnings."""
    x = np.asarray(x, float)
    out = np.full(x.shape, -np.inf)
    np.log(x, out=out, where=x > 0)
    return out


class GaussianEmissions(eqx.Module):
    """Diagonal Gaussian emission parameters: ``means`` and ``log_scales`` (K states, D features).

    Features are dimensionless (see :mod:`contactjax.segment` for each pass's
    features), so one set of parameters works across noise levels and rates.
    """

    means: Float[Array, "K D"]
    log_scales: Float[Array, "K D"]

    @classmethod
    def from_table(cls, table) -> "GaussianEmissions":
        """Build from ``[[(mean, sd), ...per feature], ...per state]``."""
        means, log_scales = cls.table_arrays(table)
        return cls(means=jnp.asarray(means), log_scales=jnp.asarray(log_scales))

    @staticmethod
    def table_arrays(table) -> tuple[np.ndarray, np.ndarray]:
        """``(means (K, D), log_scales (K, D))`` of a ``from_table`` table, as numpy arrays
        (for passing straight to a jitted kernel: a ``jnp.asarray`` each costs an eager dispatch)."""
        arr = np.asarray(table, float)
        return arr[..., 0], np.log(arr[..., 1])


# Pass 1: one feature, z = log(RMS of the free-plane face fit / noise scale); states (other, face).
PASS1_EMISSIONS = [
    [(2.0, 1.5)],  # other: the face model fits poorly (or by luck)
    [(0.1, 0.35)],  # face: residual at the noise level
]

# Passes >= 2. Features: [asinh(face gap / 4 s), hole feature, log(tilt in degrees + 0.1)].
# In pass 2 the hole feature is z3 = log(RMS of the wall-model window fit / s);
# in later passes it is asinh(wall gap / 4 s) with the pooled hole fixed.
PASS2_EMISSIONS = [
    [(2.5, 1.5), (2.5, 1.5), (1.8, 1.2)],  # free
    [(0.0, 0.4), (2.5, 1.5), (1.8, 1.2)],  # face
    [(-2.5, 1.3), (0.5, 0.8), (1.25, 0.5)],  # tilted entry
    [(-3.5, 1.5), (1.0, 1.2), (-0.36, 0.7)],  # inserted
]
PASS3_EMISSIONS = [
    [(2.5, 1.5), (3.0, 2.0), (1.8, 1.2)],
    [(0.0, 0.4), (3.0, 2.0), (1.8, 1.2)],
    [(-2.5, 1.3), (0.0, 0.45), (1.25, 0.5)],
    [(-3.5, 1.5), (-1.0, 1.2), (-0.36, 0.7)],
]


def expand_min_duration(pi: np.ndarray, A: np.ndarray, m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Give every state a minimum duration of ``m`` steps by a chain of ``m`` sub-states.

    Entering state ``k`` leads to its first sub-state; sub-states advance one per
    step; only the last one may stay (``A[k, k]``) or leave (``A[k, l]``, into the
    first sub-state of ``l``). A trial may start in the last sub-state (the state
    was entered before recording began). Structural zeros stay exact zeros.

    **Returns:** ``(pi_e (K m,), A_e (K m, K m), state_of (K m,))`` with ``state_of``
    mapping each sub-state to its state.
    """
    K = A.shape[0]
    if m <= 1:
        return pi, A, np.arange(K)
    Ke = K * m
    Ae = np.zeros((Ke, Ke))
    pe = np.zeros(Ke)
    for k in range(K):
        base = k * m
        for j in range(m - 1):
            Ae[base + j, base + j + 1] = 1.0
        last = base + m - 1
        Ae[last, last] = A[k, k]
        for l in range(K):
            if l != k:
                Ae[last, l * m] = A[k, l]
        pe[last] = pi[k]
    return pe, Ae, np.repeat(np.arange(K), m)
