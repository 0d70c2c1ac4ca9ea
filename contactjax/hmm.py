"""Log-space hidden-Markov-model inference in JAX.

Used by the acceptance test of the contact-state estimator: Viterbi decoding,
forward / backward recursions, the log-likelihood and state posteriors of a
discrete-state HMM with arbitrary (log-space) emission scores.

Conventions shared by every function here:

- States are 0-based, `0 .. K-1`.
- `log_init[k] = log P(s_0 = k)`.
- `log_trans[i, j] = log P(s_{t+1} = j | s_t = i)`. Structural zeros are `-inf`.
- `log_emis[t, k] = log p(y_t | s_t = k)`. Rows need not be normalised.
- `mask[t] == False` marks the observation at `t` as *missing*: its emission
  contributes nothing (as if `log_emis[t]` were all 0, whatever it holds, NaN
  included), but the hidden chain still transitions through `t`.
- `length` (a Python int or a traced integer scalar; `None` means `T`) marks
  steps `t >= length` as *padding*: they contribute neither emission nor
  transition, so every result equals that of the unpadded length-`length`
  sequence (padded `log_emis` entries may hold anything, NaN included). A
  Python int must satisfy `1 <= length <= T` (else `ValueError`); a traced
  value is clipped to `[1, T]`.

Everything is `jax.jit`-compatible and `jax.vmap`-able (see `batched_viterbi`
and `batched_log_likelihood` for batches of trials with different lengths),
and `log_likelihood` / `forward` / `posteriors` are differentiable with respect
to `log_init`, `log_trans` and `log_emis` without NaNs, even with `-inf`
entries: every log-sum-exp over an all-`-inf` set returns `-inf` with a zero
gradient. If the observations are impossible under the model (e.g. a whole
emission row is `-inf`), the log-likelihood is `-inf`, the forward values are
`-inf` (never NaN) from that step on, gradients are zero and posteriors are
zero; `viterbi` then returns `log_prob = -inf` and an in-range (but
meaningless) path. That is the exact answer for the model as given. Callers
that would rather skip such samples -- treat an observation impossible under
every state, or a NaN emission row, as *missing* -- pass
`mask=observable_mask(log_emis, mask)`; the pipeline (`segment.analyze`) does
so, so one bad sample can never turn a whole segmentation into state 0.
"""

from __future__ import annotations

import numbers
from typing import Union

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from .chunking import map_blocks

__all__ = [
    "viterbi",
    "forward",
    "backward",
    "log_likelihood",
    "posteriors",
    "path_log_prob",
    "observable_mask",
    "gaussian_log_emissions",
    "batched_viterbi",
    "batched_viterbi_min_duration",
    "viterbi_min_duration",
    "batched_log_likelihood",
]

_LengthLike = Union[int, Int[ArrayLike, ""], None]


# ---------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------


def _safe_logsumexp(a: Array, axis: int) -> Array:
    """`logsumexp` along `axis` that returns `-inf` with a zero gradient (not
    NaN) when every entry is `-inf`."""
    m = jnp.max(a, axis=axis, keepdims=True)
    ok = m > -jnp.inf
    a_safe = jnp.where(ok, a, 0.0)
    out = jax.nn.logsumexp(a_safe, axis=axis)
    return jnp.where(jnp.squeeze(ok, axis=axis), out, -jnp.inf)


def _shape_str(x) -> str:
    return str(tuple(np.shape(x)))


def _prepare(log_init, log_trans, log_emis, mask, length, fn: str):
    """Validate static shapes; return float arrays, the effective emissions
    (missing and padded steps zeroed), the per-step "valid" flags and the
    (clipped) length."""
    log_init = jnp.asarray(log_init)
    log_trans = jnp.asarray(log_trans)
    log_emis = jnp.asarray(log_emis)
    if log_init.ndim != 1:
        raise ValueError(f"{fn}: log_init must have shape (K,), got {_shape_str(log_init)}.")
    K = log_init.shape[0]
    if K < 1:
        raise ValueError(f"{fn}: need at least one state (K >= 1), got K = 0.")
    if log_trans.shape != (K, K):
        raise ValueError(
            f"{fn}: log_trans must have shape (K, K) = ({K}, {K}) to match log_init, "
            f"got {_shape_str(log_trans)}."
        )
    if log_emis.ndim != 2:
        hint = " (use the batched_* functions for a batch)" if log_emis.ndim == 3 else ""
        raise ValueError(
            f"{fn}: log_emis must have shape (T, K), got {_shape_str(log_emis)}{hint}."
        )
    T = log_emis.shape[0]
    if log_emis.shape[1] != K:
        raise ValueError(
            f"{fn}: log_emis last dimension must be K = {K} (from log_init), "
            f"got shape {_shape_str(log_emis)}."
        )
    if T < 1:
        raise ValueError(f"{fn}: log_emis must have at least one time step, got T = 0.")

    dtype = jnp.result_type(log_init, log_trans, log_emis, jnp.float32)
    log_init = log_init.astype(dtype)
    log_trans = log_trans.astype(dtype)
    log_emis = log_emis.astype(dtype)

    if mask is None:
        mask = jnp.ones((T,), dtype=bool)
    else:
        mask = jnp.asarray(mask)
        if mask.shape != (T,):
            raise ValueError(
                f"{fn}: mask must have shape (T,) = ({T},) to match log_emis, "
                f"got {_shape_str(mask)}."
            )
        mask = mask.astype(bool)

    if length is None:
        length = T
    if isinstance(length, (numbers.Integral, np.integer)) and not isinstance(length, bool):
        length = int(length)
        if not 1 <= length <= T:
            raise ValueError(f"{fn}: length must satisfy 1 <= length <= T = {T}, got {length}.")
        length = jnp.asarray(length, dtype=jnp.int32)
    else:
        length = jnp.asarray(length)
        if length.shape != ():
            raise ValueError(
                f"{fn}: length must be a scalar (use the batched_* functions for per-trial "
                f"lengths), got shape {_shape_str(length)}."
            )
        if not jnp.issubdtype(length.dtype, jnp.integer):
            raise ValueError(f"{fn}: length must be an integer, got dtype {length.dtype}.")
        length = jnp.clip(length, 1, T)

    t_idx = jnp.arange(T)
    valid = t_idx < length  # (T,) True on real (non-padded) steps
    observed = mask & valid
    # jnp.where (not multiplication) so that NaN / -inf in missing or padded
    # entries neither leaks into values nor into gradients.
    emis = jnp.where(observed[:, None], log_emis, jnp.zeros((), dtype))
    return log_init, log_trans, emis, valid, length, T, K


# ---------------------------------------------------------------------------
# Core recursions
# ---------------------------------------------------------------------------


def _forward_core(log_init, log_trans, emis, valid):
    alpha0 = log_init + emis[0]

    def step(alpha, inp):
        e_t, v_t = inp
        new = _safe_logsumexp(alpha[:, None] + log_trans, axis=0) + e_t
        alpha = jnp.where(v_t, new, alpha)
        return alpha, alpha

    alpha_last, alphas = jax.lax.scan(step, alpha0, (emis[1:], valid[1:]))
    log_alpha = jnp.concatenate([alpha0[None], alphas], axis=0)
    log_lik = _safe_logsumexp(alpha_last, axis=0)
    return log_alpha, log_lik


def _backward_core(log_trans, emis, valid):
    K = log_trans.shape[0]
    beta_last = jnp.zeros((K,), dtype=log_trans.dtype)

    def step(beta_next, inp):
        # Computes beta_t from beta_{t+1}; the transition t -> t+1 is real iff
        # step t+1 is not padding.
        e_next, v_next = inp
        new = _safe_logsumexp(log_trans + (e_next + beta_next)[None, :], axis=1)
        beta = jnp.where(v_next, new, beta_next)
        return beta, beta

    _, betas = jax.lax.scan(step, beta_last, (emis[1:], valid[1:]), reverse=True)
    return jnp.concatenate([betas, beta_last[None]], axis=0)


# ---------------------------------------------------------------------------
# Public API
# ---------------------------------------------------------------------------


def viterbi(
    log_init: Float[ArrayLike, " K"],
    log_trans: Float[ArrayLike, "K K"],
    log_emis: Float[ArrayLike, "T K"],
    mask: Bool[ArrayLike, " T"] | None = None,
    length: _LengthLike = None,
) -> tuple[Int[Array, " T"], Float[Array, ""]]:
    """Most probable state sequence (Viterbi / max-product algorithm).

    A forward `jax.lax.scan` stores back-pointers, a reverse `jax.lax.scan`
    backtraces them. Ties are broken towards the lower state index.

    **Arguments:**

    - `log_init`: `(K,)` log initial-state probabilities.
    - `log_trans`: `(K, K)` log transition matrix,
      `log_trans[i, j] = log P(s_{t+1} = j | s_t = i)`; `-inf` for structural zeros.
    - `log_emis`: `(T, K)` log emission scores `log p(y_t | s_t = k)`.
    - `mask`: optional `(T,)` boolean; `False` marks a missing observation
      (emission ignored, chain still transitions). `None` = all observed.
    - `length`: optional Python int or traced integer scalar; steps
      `t >= length` are padding. `None` = `T`.

    **Returns:**

    A tuple `(path, log_prob)`:

    - `path`: `(T,)` int32 best state sequence; `path[t] = path[length - 1]`
      for padded steps `t >= length`.
    - `log_prob`: scalar joint log-probability `log p(path, y)` of the best
      path and the (non-missing, non-padded) observations. If every path has
      probability zero, `log_prob = -inf` and `path` is unspecified (but
      in-range).
    """
    log_init, log_trans, emis, valid, _, T, K = _prepare(
        log_init, log_trans, log_emis, mask, length, "viterbi"
    )
    delta0 = log_init + emis[0]
    identity = jnp.arange(K, dtype=jnp.int32)

    def fwd(delta, inp):
        e_t, v_t = inp
        scores = delta[:, None] + log_trans  # (from, to)
        bp = jnp.argmax(scores, axis=0).astype(jnp.int32)
        new = jnp.max(scores, axis=0) + e_t
        delta = jnp.where(v_t, new, delta)
        # A padded step "stays put": identity back-pointers repeat the state.
        bp = jnp.where(v_t, bp, identity)
        return delta, bp

    delta_last, bps = jax.lax.scan(fwd, delta0, (emis[1:], valid[1:]))
    last_state = jnp.argmax(delta_last).astype(jnp.int32)
    log_prob = jnp.max(delta_last)

    def back(state, bp):
        prev = bp[state]
        return prev, prev

    _, prev_states = jax.lax.scan(back, last_state, bps, reverse=True)
    path = jnp.concatenate([prev_states, last_state[None]], axis=0)
    return path, log_prob


def forward(
    log_init: Float[ArrayLike, " K"],
    log_trans: Float[ArrayLike, "K K"],
    log_emis: Float[ArrayLike, "T K"],
    mask: Bool[ArrayLike, " T"] | None = None,
    length: _LengthLike = None,
) -> tuple[Float[Array, "T K"], Float[Array, ""]]:
    """Forward algorithm in log space.

    **Arguments:**

    - `log_init`: `(K,)` log initial-state probabilities.
    - `log_trans`: `(K, K)` log transition matrix (`[from, to]`).
    - `log_emis`: `(T, K)` log emission scores.
    - `mask`: optional `(T,)` boolean missing-observation mask (`False` = missing).
    - `length`: optional Python int or traced integer scalar; steps
      `t >= length` are padding. `None` = `T`.

    **Returns:**

    A tuple `(log_alpha, log_lik)`:

    - `log_alpha`: `(T, K)`, `log_alpha[t, k] = log p(y_0..y_t, s_t = k)`. At
      padded steps `t >= length` it repeats `log_alpha[length - 1]` (so
      `logsumexp(log_alpha[t]) = log_lik` for every `t >= length - 1`).
      Entries are `-inf` where unreachable, never NaN.
    - `log_lik`: scalar `log p(y)` (`-inf` if the observations are impossible).
    """
    log_init, log_trans, emis, valid, _, _, _ = _prepare(
        log_init, log_trans, log_emis, mask, length, "forward"
    )
    return _forward_core(log_init, log_trans, emis, valid)


def backward(
    log_init: Float[ArrayLike, " K"],
    log_trans: Float[ArrayLike, "K K"],
    log_emis: Float[ArrayLike, "T K"],
    mask: Bool[ArrayLike, " T"] | None = None,
    length: _LengthLike = None,
) -> Float[Array, "T K"]:
    """Backward algorithm in log space.

    **Arguments:**

    - `log_init`: `(K,)` log initial-state probabilities (only validated; the
      backward recursion does not depend on it).
    - `log_trans`: `(K, K)` log transition matrix (`[from, to]`).
    - `log_emis`: `(T, K)` log emission scores.
    - `mask`: optional `(T,)` boolean missing-observation mask (`False` = missing).
    - `length`: optional Python int or traced integer scalar; steps
      `t >= length` are padding. `None` = `T`.

    **Returns:**

    `log_beta`: `(T, K)`, `log_beta[t, k] = log p(y_{t+1}..y_{length-1} | s_t = k)`;
    `log_beta[t] = 0` for `t >= length - 1` (padded steps included).
    """
    _, log_trans, emis, valid, _, _, _ = _prepare(
        log_init, log_trans, log_emis, mask, length, "backward"
    )
    return _backward_core(log_trans, emis, valid)


def log_likelihood(
    log_init: Float[ArrayLike, " K"],
    log_trans: Float[ArrayLike, "K K"],
    log_emis: Float[ArrayLike, "T K"],
    mask: Bool[ArrayLike, " T"] | None = None,
    length: _LengthLike = None,
) -> Float[Array, ""]:
    """Log marginal likelihood `log p(y)` by the forward algorithm.

    Differentiable w.r.t. `log_init`, `log_trans` and `log_emis` with finite
    (never NaN) gradients, also with `-inf` entries; the gradient w.r.t.
    `log_emis[t]` is the posterior `gamma[t]` on observed steps and 0 on
    missing / padded steps. If `log_lik = -inf` all gradients are 0.

    **Arguments:**

    - `log_init`: `(K,)` log initial-state probabilities.
    - `log_trans`: `(K, K)` log transition matrix (`[from, to]`).
    - `log_emis`: `(T, K)` log emission scores.
    - `mask`: optional `(T,)` boolean missing-observation mask (`False` = missing).
    - `length`: optional Python int or traced integer scalar; steps
      `t >= length` are padding. `None` = `T`.

    **Returns:**

    Scalar `log p(y)`; `-inf` if the observations are impossible under the model.
    """
    log_init, log_trans, emis, valid, _, _, _ = _prepare(
        log_init, log_trans, log_emis, mask, length, "log_likelihood"
    )
    return _forward_core(log_init, log_trans, emis, valid)[1]


def posteriors(
    log_init: Float[ArrayLike, " K"],
    log_trans: Float[ArrayLike, "K K"],
    log_emis: Float[ArrayLike, "T K"],
    mask: Bool[ArrayLike, " T"] | None = None,
    length: _LengthLike = None,
) -> tuple[Float[Array, "T K"], Float[Array, ""]]:
    """Smoothed state marginals `P(s_t = k | y)` by forward–backward.

    **Arguments:**

    - `log_init`: `(K,)` log initial-state probabilities.
    - `log_trans`: `(K, K)` log transition matrix (`[from, to]`).
    - `log_emis`: `(T, K)` log emission scores.
    - `mask`: optional `(T,)` boolean missing-observation mask (`False` = missing).
    - `length`: optional Python int or traced integer scalar; steps
      `t >= length` are padding. `None` = `T`.

    **Returns:**

    A tuple `(gamma, log_lik)`:

    - `gamma`: `(T, K)` probabilities; rows sum to 1 for `t < length` and are
      all 0 at padded steps `t >= length`. All zeros if `log_lik = -inf`.
    - `log_lik`: scalar `log p(y)`.
    """
    log_init, log_trans, emis, valid, _, _, _ = _prepare(
        log_init, log_trans, log_emis, mask, length, "posteriors"
    )
    log_alpha, log_lik = _forward_core(log_init, log_trans, emis, valid)
    log_beta = _backward_core(log_trans, emis, valid)
    ok = valid[:, None] & (log_lik > -jnp.inf)
    # Guard before the subtraction: -inf - (-inf) would be NaN.
    log_gamma = jnp.where(ok, log_alpha + log_beta - jnp.where(ok, log_lik, 0.0), -jnp.inf)
    gamma = jnp.exp(log_gamma)
    return gamma, log_lik


def path_log_prob(
    log_init: Float[ArrayLike, " K"],
    log_trans: Float[ArrayLike, "K K"],
    log_emis: Float[ArrayLike, "T K"],
    path: Int[ArrayLike, " T"],
    mask: Bool[ArrayLike, " T"] | None = None,
    length: _LengthLike = None,
) -> Float[Array, ""]:
    """Joint log-probability `log p(path, y)` of a given state sequence.

    **Arguments:**

    - `log_init`: `(K,)` log initial-state probabilities.
    - `log_trans`: `(K, K)` log transition matrix (`[from, to]`).
    - `log_emis`: `(T, K)` log emission scores.
    - `path`: `(T,)` integer states in `0 .. K-1`; entries at padded steps
      `t >= length` are ignored.
    - `mask`: optional `(T,)` boolean missing-observation mask (`False` = missing).
    - `length`: optional Python int or traced integer scalar; steps
      `t >= length` are padding. `None` = `T`.

    **Returns:**

    Scalar `log P(s_0) + sum_t log p(y_t | s_t) + sum_t log P(s_t | s_{t-1})`
    over real steps (`-inf` if the path uses a structurally forbidden
    transition or state).
    """
    log_init, log_trans, emis, valid, _, T, _ = _prepare(
        log_init, log_trans, log_emis, mask, length, "path_log_prob"
    )
    path = jnp.asarray(path)
    if path.shape != (T,):
        raise ValueError(
            f"path_log_prob: path must have shape (T,) = ({T},), got {_shape_str(path)}."
        )
    if not jnp.issubdtype(path.dtype, jnp.integer):
        raise ValueError(f"path_log_prob: path must be integer, got dtype {path.dtype}.")
    e_terms = jnp.take_along_axis(emis, path[:, None], axis=1)[:, 0]  # 0 where missing/padded
    tr_terms = log_trans[path[:-1], path[1:]]
    tr_terms = jnp.where(valid[1:], tr_terms, jnp.zeros((), tr_terms.dtype))
    return log_init[path[0]] + jnp.sum(e_terms) + jnp.sum(tr_terms)


def observable_mask(
    log_emis: Float[ArrayLike, "T K"], mask: Bool[ArrayLike, " T"] | None = None
) -> Bool[Array, " T"]:
    """Observation mask with uninformative emission rows marked missing.

    A row is kept when it is observed in `mask` (all observed if `None`), holds
    no NaN and gives at least one state a finite score. Rows where every state
    is `-inf` (an observation impossible under the model) or any entry is NaN
    become missing, so `viterbi` / `forward` skip them instead of returning a
    `-inf` likelihood (or NaN).

    **Arguments:**

    - `log_emis`: `(T, K)` log emission scores.
    - `mask`: optional `(T,)` boolean, `False` = already missing.

    **Returns:** `(T,)` boolean mask, `False` where the observation is missing.
    """
    log_emis = jnp.asarray(log_emis)
    if log_emis.ndim != 2:
        raise ValueError(f"observable_mask: log_emis must be (T, K), got {_shape_str(log_emis)}.")
    T = log_emis.shape[0]
    ok = jnp.any(log_emis > -jnp.inf, axis=1) & ~jnp.any(jnp.isnan(log_emis), axis=1)
    if mask is not None:
        mask = jnp.asarray(mask)
        if mask.shape != (T,):
            raise ValueError(
                f"observable_mask: mask must have shape (T,) = ({T},), got {_shape_str(mask)}."
            )
        ok = ok & mask.astype(bool)
    return ok


def gaussian_log_emissions(
    obs: Float[ArrayLike, "T D"],
    obs_mask: Bool[ArrayLike, "T D"] | None,
    means: Float[ArrayLike, "K D"],
    log_scales: Float[ArrayLike, "K D"],
) -> Float[Array, "T K"]:
    """Diagonal-Gaussian log densities of each observation under each state.

    `out[t, k] = sum_{d observed} log N(obs[t, d]; means[k, d], exp(log_scales[k, d])^2)`.
    Unobserved dims (`obs_mask[t, d] == False`) contribute 0, so a fully
    unobserved row gives an all-zero row (equivalent to a missing step). Values
    of `obs` in unobserved entries (NaN included) never leak into the output
    or its gradients.

    **Arguments:**

    - `obs`: `(T, D)` observations.
    - `obs_mask`: `(T, D)` boolean, `True` where observed; `None` = all
      observed (then NaNs in `obs` do propagate).
    - `means`: `(K, D)` per-state means.
    - `log_scales`: `(K, D)` per-state log standard deviations.

    **Returns:**

    `(T, K)` log emission scores, suitable as `log_emis`.
    """
    obs = jnp.asarray(obs)
    means = jnp.asarray(means)
    log_scales = jnp.asarray(log_scales)
    if obs.ndim != 2:
        raise ValueError(f"gaussian_log_emissions: obs must be (T, D), got {_shape_str(obs)}.")
    T, D = obs.shape
    if means.ndim != 2 or means.shape[1] != D:
        raise ValueError(
            f"gaussian_log_emissions: means must be (K, D) with D = {D}, got {_shape_str(means)}."
        )
    if log_scales.shape != means.shape:
        raise ValueError(
            "gaussian_log_emissions: log_scales must have the same shape (K, D) as means "
            f"{_shape_str(means)}, got {_shape_str(log_scales)}."
        )
    dtype = jnp.result_type(obs, means, log_scales, jnp.float32)
    obs = obs.astype(dtype)
    means = means.astype(dtype)
    log_scales = log_scales.astype(dtype)
    if obs_mask is None:
        obs_mask = jnp.ones((T, D), dtype=bool)
    else:
        obs_mask = jnp.asarray(obs_mask)
        if obs_mask.shape != (T, D):
            raise ValueError(
                f"gaussian_log_emissions: obs_mask must have shape (T, D) = ({T}, {D}), "
                f"got {_shape_str(obs_mask)}."
            )
        obs_mask = obs_mask.astype(bool)
    obs_safe = jnp.where(obs_mask, obs, jnp.zeros((), dtype))
    z = (obs_safe[:, None, :] - means[None, :, :]) * jnp.exp(-log_scales)[None, :, :]
    terms = -0.5 * z**2 - log_scales[None, :, :] - 0.5 * jnp.log(2.0 * jnp.pi).astype(dtype)
    terms = jnp.where(obs_mask[:, None, :], terms, jnp.zeros((), dtype))
    return jnp.sum(terms, axis=-1)


def _prepare_batch(log_emis, mask, lengths, fn: str):
    log_emis = jnp.asarray(log_emis)
    if log_emis.ndim != 3:
        raise ValueError(f"{fn}: log_emis must have shape (B, T, K), got {_shape_str(log_emis)}.")
    B, T, _ = log_emis.shape
    if mask is not None:
        mask = jnp.asarray(mask)
        if mask.shape != (B, T):
            raise ValueError(
                f"{fn}: mask must have shape (B, T) = ({B}, {T}), got {_shape_str(mask)}."
            )
    if lengths is not None:
        lengths = jnp.asarray(lengths)
        if lengths.shape != (B,):
            raise ValueError(
                f"{fn}: lengths must have shape (B,) = ({B},), got {_shape_str(lengths)}."
            )
        if not jnp.issubdtype(lengths.dtype, jnp.integer):
            raise ValueError(f"{fn}: lengths must be integer, got dtype {lengths.dtype}.")
    in_axes = (None, None, 0, None if mask is None else 0, None if lengths is None else 0)
    return log_emis, mask, lengths, in_axes


#: Trials per block of the batched Viterbi: a block's stored deltas (T x block x K)
#: stay in cache and are reused block after block (a fresh (T, B, K) buffer's page
#: faults cost more than the recursion at K = 4); 40 was fastest on 2 CPU cores.
VITERBI_BLOCK = 40


def _argmax_chain(scores):
    """``(max, argmax)`` over the last axis (static size) by compare/select, ties to the lower index."""
    best = scores[..., 0]
    arg = jnp.zeros(best.shape, jnp.int32)
    for i in range(1, scores.shape[-1]):
        better = scores[..., i] > best
        best = jnp.where(better, scores[..., i], best)
        arg = jnp.where(better, i, arg)
    return best, arg


def _batch_emissions(log_init, log_trans, log_emis, mask, lengths, fn):
    """Batched twin of `_prepare`: (log_init, log_trans, emis (B, T, K), valid (B, T))."""
    log_init, log_trans, log_emis, mask, lengths = _batch_inputs(
        log_init, log_trans, log_emis, mask, lengths, fn
    )
    return (log_init, log_trans) + _mask_emissions(log_emis, mask, lengths)


def _mask_emissions(log_emis, mask, lengths):
    """(emis (B, T, K) with missing and padded steps zeroed, valid (B, T)) of validated inputs."""
    B, T, K = log_emis.shape
    if lengths is None:
        valid = jnp.ones((B, T), bool)
    else:
        valid = jnp.arange(T)[None, :] < jnp.clip(lengths, 1, T)[:, None]
    observed = valid if mask is None else valid & mask.astype(bool)
    emis = jnp.where(observed[:, :, None], log_emis, jnp.zeros((), log_emis.dtype))
    return emis, valid


def _batch_inputs(log_init, log_trans, log_emis, mask, lengths, fn):
    """Validated batch inputs, emissions cast to the model's dtype, nothing masked yet."""
    log_emis, mask, lengths, _ = _prepare_batch(log_emis, mask, lengths, fn)
    # validates log_init / log_trans against K (one row is enough)
    log_init, log_trans, _, _, _, _, _ = _prepare(log_init, log_trans, log_emis[0], None, None, fn)
    return log_init, log_trans, log_emis.astype(log_init.dtype), mask, lengths


#: Largest K for `batched_viterbi`'s packed path (back-pointers of ceil(log2 K)
#: bits, one word per trial and step, at most 24 bits so that the word is exact
#: in a float32 carry).
_PACKED_MAX_K = 8


def _packed_viterbi(log_init, log_trans, log_emis, mask, lengths):
    """`batched_viterbi` for K <= `_PACKED_MAX_K`: back-pointers packed into one word.

    A `fori_loop` over time reads each step's (B, K) emissions straight from the
    (B, T, K) input (no transposed or masked copy of it), keeps the K maxima with
    their arguments (compare/select, ties to the lower index: `viterbi`'s
    additions and order) and stores the K back-pointers of a trial as one
    unsigned word per step. The backtrace shifts the taken state's pointer out
    of that word. Working memory is (T, B) words and the (B, T) path, not a
    (T, B, K) float array: at K = 4 a fresh 48 MB buffer per call cost more in
    page faults than the whole recursion.

    The step's packed word rides in the carry as a (K+1)-th float column
    (exact: at most 24 bits) and is stored at the next step. Returned as a
    second carry, XLA's CPU code computed the K^2 compare/selects twice, once
    for the maxima and once for the word (1.5x slower at K = 4).
    """
    B, T, K = log_emis.shape
    dtype = log_emis.dtype
    bits = max(1, (K - 1).bit_length())
    word = next(d for d in (jnp.uint8, jnp.uint16, jnp.uint32) if jnp.iinfo(d).bits >= K * bits)
    identity = float(sum(j << (bits * j) for j in range(K)))  # a padded step stays put
    zero = jnp.zeros((), dtype)
    if lengths is not None:
        lengths = jnp.clip(lengths, 1, T)
    if mask is not None:
        mask = mask.astype(bool)

    def emission(t):
        e_t = jax.lax.dynamic_index_in_dim(log_emis, t, 1, keepdims=False)
        observed = None
        if mask is not None:
            observed = jax.lax.dynamic_index_in_dim(mask, t, 1, keepdims=False)
        if lengths is not None:
            real = t < lengths
            observed = real if observed is None else observed & real
        return e_t if observed is None else jnp.where(observed[:, None], e_t, zero)

    def store(codes, carry, t):
        return jax.lax.dynamic_update_index_in_dim(codes, carry[:, K].astype(word), t, 0)

    def fwd(t, state):
        carry, codes = state
        codes = store(codes, carry, t - 1)  # the previous step's word
        delta = carry[:, :K]
        best_all, code = [], None
        for j in range(K):
            best = delta[:, 0] + log_trans[0, j]
            arg = jnp.zeros((B,), dtype)
            for i in range(1, K):
                score = delta[:, i] + log_trans[i, j]
                better = score > best
                best = jnp.where(better, score, best)
                arg = jnp.where(better, jnp.asarray(i << (bits * j), dtype), arg)
            best_all.append(best)
            code = arg if j == 0 else code + arg
        new = jnp.stack(best_all, axis=1) + emission(t)
        if lengths is not None:
            real = t < lengths
            new = jnp.where(real[:, None], new, delta)
            code = jnp.where(real, code, jnp.asarray(identity, dtype))
        return jnp.concatenate([new, code[:, None]], axis=1), codes

    carry0 = jnp.concatenate([log_init[None, :] + emission(0), jnp.zeros((B, 1), dtype)], axis=1)
    carry, codes = jax.lax.fori_loop(1, T, fwd, (carry0, jnp.zeros((T, B), word)))
    codes = store(codes, carry, T - 1)
    delta_last = carry[:, :K]
    last = jnp.argmax(delta_last, axis=1).astype(jnp.int32)
    width = (1 << bits) - 1

    def back(k, state):
        s, path = state
        t = T - 1 - k
        code = jax.lax.dynamic_index_in_dim(codes, t, 0, keepdims=False)
        prev = ((code >> (bits * s).astype(word)) & width).astype(jnp.int32)
        return prev, jax.lax.dynamic_update_index_in_dim(path, prev, t - 1, 1)

    path = jnp.zeros((B, T), jnp.int32).at[:, T - 1].set(last)
    _, path = jax.lax.fori_loop(0, T - 1, back, (last, path))
    return path, jnp.max(delta_last, axis=1)


def batched_viterbi(
    log_init: Float[ArrayLike, " K"],
    log_trans: Float[ArrayLike, "K K"],
    log_emis: Float[ArrayLike, "B T K"],
    mask: Bool[ArrayLike, "B T"] | None = None,
    lengths: Int[ArrayLike, " B"] | None = None,
) -> tuple[Int[Array, "B T"], Float[Array, " B"]]:
    """`viterbi` for a batch of trials sharing `log_init`/`log_trans`.

    Same answer as `jax.vmap(viterbi)` (same additions in the same order, ties
    to the lower index), computed faster. For K <= 8 (`_packed_viterbi`): one
    `fori_loop` over time on the whole batch, each trial's K back-pointers
    packed into one unsigned word per step. For 8 < K <= 64: time-major over
    blocks of `VITERBI_BLOCK` trials, a forward pass of maxima only that keeps
    each step's deltas, and a backtrace that recomputes only the back-pointer of
    the state taken (storing int32 back-pointers for every state cost three
    times the recursion in XLA's CPU code). Above 64: `jax.vmap(viterbi)`.

    **Arguments:**

    - `log_init`: `(K,)` log initial-state probabilities.
    - `log_trans`: `(K, K)` log transition matrix (`[from, to]`).
    - `log_emis`: `(B, T, K)` log emission scores, padded to a common `T`.
    - `mask`: optional `(B, T)` boolean missing-observation mask.
    - `lengths`: optional `(B,)` integer true lengths (clipped to `[1, T]`);
      `None` = all `T`.

    **Returns:**

    A tuple `(paths, log_probs)` of shapes `(B, T)` (int32) and `(B,)`, each
    row as `viterbi` would return for that trial.
    """
    log_init, log_trans, log_emis, mask, lengths = _batch_inputs(
        log_init, log_trans, log_emis, mask, lengths, "batched_viterbi"
    )
    if log_init.shape[0] <= _PACKED_MAX_K:
        return _packed_viterbi(log_init, log_trans, log_emis, mask, lengths)
    emis, valid = _mask_emissions(log_emis, mask, lengths)
    B, T, K = emis.shape
    if K > 64:
        return jax.vmap(viterbi, in_axes=(None, None, 0, None, 0))(
            log_init, log_trans, emis, None, jnp.sum(valid, axis=1)
        )
    trans_to = log_trans.T  # [to, from]

    def block(e, v):  # (b, T, K), (b, T)
        e = jnp.swapaxes(e, 0, 1)  # time-major: each step reads one (b, K) slab
        v = jnp.swapaxes(v, 0, 1)

        # forward: max only, keeping each step's predecessor deltas
        def fwd(delta, inp):
            e_t, v_t = inp
            best = delta[:, 0:1] + log_trans[0][None, :]
            for i in range(1, K):
                best = jnp.maximum(best, delta[:, i : i + 1] + log_trans[i][None, :])
            return jnp.where(v_t[:, None], best + e_t, delta), delta

        delta_last, prev_delta = jax.lax.scan(fwd, log_init[None, :] + e[0], (e[1:], v[1:]))
        last = jnp.argmax(delta_last, axis=1).astype(jnp.int32)

        # backtrace: the back-pointer of the state taken, recomputed from the stored
        # deltas with the forward's own additions (so the same maximum and tie order)
        def back(s, inp):
            d_prev, v_t = inp
            _, arg = _argmax_chain(d_prev + trans_to[s])
            prev = jnp.where(v_t, arg, s)  # a padded step stays put
            return prev, prev

        _, prev = jax.lax.scan(back, last, (prev_delta, v[1:]), reverse=True)
        path = jnp.concatenate([prev, last[None]], axis=0)
        return jnp.swapaxes(path, 0, 1), jnp.max(delta_last, axis=1)

    return map_blocks(block, (emis, valid), VITERBI_BLOCK)


def _min_duration_core(log_init, log_trans, emis, valid, m: int):
    """Structured Viterbi of the duration-expanded chain over one (b, T, K) block.

    The chain of :func:`contactjax.task.expand_min_duration`: state ``k`` has
    sub-states ``(k, 0) .. (k, m-1)``; ``(k, j) -> (k, j+1)`` with probability 1,
    only ``(k, m-1)`` stays (``A[k, k]``) or leaves into ``(l, 0)`` (``A[k, l]``),
    and the trial starts in a last sub-state. Per step O(K m + K^2) instead of
    the dense chain's O(K^2 m^2), with the dense recursion's additions (adding
    ``log 1 = 0`` is exact) and tie order (lower expanded index first), so the
    path is the dense one.

    **Returns:** ``(sub-state paths (b, T) as k * m + j, log_probs (b,))``.
    """
    b, T, K = emis.shape
    dtype = emis.dtype
    e = jnp.swapaxes(emis, 0, 1)
    v = jnp.swapaxes(valid, 0, 1)
    neg = jnp.asarray(-jnp.inf, dtype)
    # delta (b, K, m); the trial starts in the last sub-states
    delta0 = jnp.full((b, K, m), neg).at[:, :, m - 1].set(log_init[None, :] + e[0])
    diag = jnp.diagonal(log_trans)

    def fwd(delta, inp):
        e_t, v_t = inp
        last = delta[:, :, m - 1]
        # entry into (k, 0) from the last sub-state of l != k, l ascending
        entry, earg = [], []
        for k in range(K):
            src = [l for l in range(K) if l != k]
            best = last[:, src[0]] + log_trans[src[0], k]
            arg = jnp.full((b,), src[0], jnp.int8)
            for l in src[1:]:
                s = last[:, l] + log_trans[l, k]
                better = s > best
                best = jnp.where(better, s, best)
                arg = jnp.where(better, jnp.int8(l), arg)
            entry.append(best)
            earg.append(arg)
        entry = jnp.stack(entry, axis=1)
        earg = jnp.stack(earg, axis=1)
        # last sub-state: from (k, m-2) (lower index: wins ties) or stay
        stay_s = last + diag[None, :]
        stay = stay_s > delta[:, :, m - 2]
        new_last = jnp.where(stay, stay_s, delta[:, :, m - 2])
        new = jnp.concatenate(
            [entry[:, :, None], delta[:, :, : m - 2], new_last[:, :, None]], axis=2
        ) + e_t[:, :, None]
        vt = v_t[:, None]
        return jnp.where(vt[:, :, None], new, delta), (earg, stay & vt)

    delta_last, (eargs, stays) = jax.lax.scan(fwd, delta0, (e[1:], v[1:]))
    flat = delta_last.reshape(b, K * m)
    idx = jnp.argmax(flat, axis=1).astype(jnp.int32)
    k0, j0 = idx // m, idx % m

    def back(carry, inp):
        k, j = carry
        earg, stay, v_t = inp
        ek = jnp.take_along_axis(earg, k[:, None], axis=1)[:, 0].astype(jnp.int32)
        sk = jnp.take_along_axis(stay, k[:, None], axis=1)[:, 0]
        pk = jnp.where(j == 0, ek, k)
        pj = jnp.where(j == 0, m - 1, jnp.where(j == m - 1, jnp.where(sk, m - 1, m - 2), j - 1))
        pk = jnp.where(v_t, pk, k)
        pj = jnp.where(v_t, pj, j)
        return (pk, pj), pk * m + pj

    _, prev = jax.lax.scan(back, (k0, j0), (eargs, stays, v[1:]), reverse=True)
    path = jnp.concatenate([prev, idx[None]], axis=0)
    return jnp.swapaxes(path, 0, 1), jnp.max(flat, axis=1)


def batched_viterbi_min_duration(
    log_init: Float[ArrayLike, " K"],
    log_trans: Float[ArrayLike, "K K"],
    log_emis: Float[ArrayLike, "B T K"],
    min_duration: int,
    mask: Bool[ArrayLike, "B T"] | None = None,
    lengths: Int[ArrayLike, " B"] | None = None,
    substates: bool = False,
) -> tuple[Int[Array, "B T"], Float[Array, " B"]]:
    """Viterbi with a minimum duration of ``min_duration`` steps per state, for a batch.

    Equals `batched_viterbi` on the chain of
    :func:`contactjax.task.expand_min_duration` (``K * min_duration`` sub-states,
    every sub-state with its state's emission), path mapped to states, but
    exploits that chain's structure: O(K m + K^2) work per step instead of
    O((K m)^2), so the pipeline's 48-sub-state decoder costs about as much as a
    dense 7-state chain.

    **Arguments:**

    - `log_init`, `log_trans`: `(K,)` and `(K, K)` log probabilities of the
      4-state (K-state) chain before expansion (`log_trans[k, k]` is the stay
      probability of a state's last sub-state).
    - `log_emis`: `(B, T, K)` log emission scores per state.
    - `min_duration`: sub-states per state, `m >= 1` (static; `1` is plain Viterbi).
    - `mask`, `lengths`: as `batched_viterbi`.
    - `substates`: return the expanded path (`k * m + j`) instead of states.

    **Returns:** `(paths (B, T) int32, log_probs (B,))`; `log_prob` is the
    expanded chain's best joint log probability.
    """
    m = int(min_duration)
    if m < 1:
        raise ValueError(f"batched_viterbi_min_duration: min_duration must be >= 1, got {min_duration}.")
    if m == 1:
        return batched_viterbi(log_init, log_trans, log_emis, mask, lengths)
    log_init, log_trans, emis, valid = _batch_emissions(
        log_init, log_trans, log_emis, mask, lengths, "batched_viterbi_min_duration"
    )
    B, T, K = emis.shape
    if K < 2 or K > 127:
        raise ValueError(f"batched_viterbi_min_duration: need 2 <= K <= 127 states, got K = {K}.")

    def block(e, v):
        return _min_duration_core(log_init, log_trans, e, v, m)

    paths, lps = map_blocks(block, (emis, valid), VITERBI_BLOCK)
    return (paths if substates else paths // m), lps


def viterbi_min_duration(
    log_init: Float[ArrayLike, " K"],
    log_trans: Float[ArrayLike, "K K"],
    log_emis: Float[ArrayLike, "T K"],
    min_duration: int,
    mask: Bool[ArrayLike, " T"] | None = None,
    length: _LengthLike = None,
    substates: bool = False,
) -> tuple[Int[Array, " T"], Float[Array, ""]]:
    """`viterbi` with a minimum duration per state: see `batched_viterbi_min_duration`.

    **Returns:** `(path (T,) int32 states (sub-states if `substates`), log_prob)`.
    """
    log_init, log_trans, emis, valid, length, T, K = _prepare(
        log_init, log_trans, log_emis, mask, length, "viterbi_min_duration"
    )
    paths, lps = batched_viterbi_min_duration(
        log_init, log_trans, emis[None], min_duration, None, length[None], substates
    )
    return paths[0], lps[0]


def batched_log_likelihood(
    log_init: Float[ArrayLike, " K"],
    log_trans: Float[ArrayLike, "K K"],
    log_emis: Float[ArrayLike, "B T K"],
    mask: Bool[ArrayLike, "B T"] | None = None,
    lengths: Int[ArrayLike, " B"] | None = None,
) -> Float[Array, " B"]:
    """`log_likelihood` vmapped over a batch of trials sharing `log_init`/`log_trans`.

    **Arguments:**

    - `log_init`: `(K,)` log initial-state probabilities.
    - `log_trans`: `(K, K)` log transition matrix (`[from, to]`).
    - `log_emis`: `(B, T, K)` log emission scores, padded to a common `T`.
    - `mask`: optional `(B, T)` boolean missing-observation mask.
    - `lengths`: optional `(B,)` integer true lengths (clipped to `[1, T]`);
      `None` = all `T`.

    **Returns:**

    `(B,)` per-trial log-likelihoods.
    """
    log_emis, mask, lengths, in_axes = _prepare_batch(
        log_emis, mask, lengths, "batched_log_likelihood"
    )
    return jax.vmap(log_likelihood, in_axes=in_axes)(log_init, log_trans, log_emis, mask, lengths)
