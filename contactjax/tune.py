"""Tuning the final-pass HMM (:class:`~contactjax.hmm_model.TaskHMM`) from recorded trials.

Training data is a :class:`TuningSet`: the per-analysis-sample features the
pipeline decodes in its final passes (signed face gap, signed wall gap, tilt),
each trial's noise scale and time step, padded to a common length, with
optional labels (the trial's ``state`` mapped to the analysis rate). Build it
from analysed trials with :func:`features_from_results`.

Objectives (all per analysis sample, batched with ``vmap`` over trials and
differentiated with ``jax.grad``; :func:`fit` minimises them with optax adam):

- ``"marginal"``: ``-sum log p(features) / samples`` by the forward algorithm
  over the duration-expanded chain (the density of the gaps in units of sigma,
  i.e. ``log p(obs)`` plus the log-Jacobian of the asinh transform, so that the
  transform's scale can be learnt too).
- ``"conditional"``: ``-sum log p(states | obs) / labelled samples`` on labelled
  trials, ``log p(states, obs) - log p(obs)``; the joint term is the forward
  algorithm with the emissions of sub-states that disagree with the label set to
  ``-inf`` (a clamped forward).
- ``"semi"``: the conditional term on labelled trials plus ``unlabelled_weight``
  times the marginal term on unlabelled ones, over all samples.

:func:`baum_welch_em` is the classical comparator: Baum–Welch for the plain
(un-expanded, ``m = 1``) HMM at a fixed observation transform, with the same
masks and structural zeros; its E-step statistics are gradients of the
log-likelihood (``d log p / d log A_ij`` = expected transition counts, ``d log p /
d log_emis[t, k]`` = state posteriors).

The forward recursion over the expanded chain exploits its structure
(``O(K^2 + K m)`` per step instead of ``O(K^2 m^2)``): every trial's chain is
padded to the batch's longest ``M`` sub-states, and a trial with ``m < M`` enters
each state at sub-state ``M - m``, so trials at different rates share one
compiled program. Tests check it against :func:`contactjax.hmm.log_likelihood`
on the dense expanded matrices.
"""

from __future__ import annotations

import math
import warnings
from typing import Callable, Iterable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
from jaxtyping import Array, Bool, Float, Int

from . import hmm, task
from .hmm import _safe_logsumexp
from .hmm_model import TaskHMM

__all__ = [
    "TuningSet",
    "OBJECTIVES",
    "PARAMETERS",
    "features_from_results",
    "labels_at_analysis_rate",
    "sample_features",
    "log_likelihoods",
    "objective_value",
    "check_labels",
    "baum_welch_em",
    "fit",
]

OBJECTIVES = ("marginal", "conditional", "semi")
#: the fields of TaskHMM that :func:`fit` can tune
PARAMETERS = ("init_logits", "trans_logits", "means", "log_scales", "log_gap_scale")


class TuningSet(eqx.Module):
    """A padded batch of trials' final-pass features.

    - ``features`` (B, T, 3): per analysis sample ``[face_gap (m), wall_gap (m), tilt (rad)]``;
      padding holds zeros.
    - ``sigma`` (B,): noise scale (m) the pipeline divides the gaps by.
    - ``dt`` (B,): analysis time step (s).
    - ``lengths`` (B,): real samples per trial (>= 1).
    - ``labels`` (B, T): states 0..3 at the analysis rate, ``-1`` where unknown.
    - ``labelled`` (B,): the trial's labels are used by the supervised objectives.
    - ``names``: trial names (static).
    """

    features: Float[Array, "B T 3"]
    sigma: Float[Array, " B"]
    dt: Float[Array, " B"]
    lengths: Int[Array, " B"]
    labels: Int[Array, "B T"]
    labelled: Bool[Array, " B"]
    names: tuple = eqx.field(static=True, default=())

    @property
    def n_trials(self) -> int:
        return int(self.features.shape[0])

    @property
    def n_samples(self) -> int:
        return int(np.sum(np.asarray(self.lengths)))

    def valid(self) -> Bool[Array, "B T"]:
        return jnp.arange(self.features.shape[1])[None, :] < self.lengths[:, None]

    @classmethod
    def from_arrays(
        cls,
        features: Sequence[np.ndarray],
        sigma: Sequence[float],
        dt: Sequence[float],
        labels: Sequence[np.ndarray | None] | None = None,
        names: Sequence[str] | None = None,
        pad_multiple: int = 64,
    ) -> "TuningSet":
        """Pad per-trial ``(T_i, 3)`` feature arrays (and optional ``(T_i,)`` labels 0..3 or
        ``None``) into one batch; the common length is rounded up to ``pad_multiple``."""
        B = len(features)
        if B == 0:
            raise ValueError("TuningSet needs at least one trial")
        lens = np.array([np.shape(f)[0] for f in features], int)
        for i, f in enumerate(features):
            if np.ndim(f) != 2 or np.shape(f)[1] != 3:
                raise ValueError(f"trial {i}: features must have shape (T, 3), got {np.shape(f)}")
            if lens[i] < 1:
                raise ValueError(f"trial {i}: no samples")
            if not np.all(np.isfinite(f)):
                raise ValueError(f"trial {i}: features hold non-finite values")
        T = int(pad_multiple * -(-lens.max() // pad_multiple))
        X = np.zeros((B, T, 3))
        Y = np.full((B, T), -1, np.int32)
        lab = np.zeros(B, bool)
        for i, f in enumerate(features):
            X[i, : lens[i]] = f
            if labels is not None and labels[i] is not None:
                y = np.asarray(labels[i])
                if y.shape != (lens[i],):
                    raise ValueError(f"trial {i}: labels must have shape ({lens[i]},), got {y.shape}")
                if np.any((y < -1) | (y >= task.N_STATES)):
                    raise ValueError(f"trial {i}: labels must be 0..{task.N_STATES - 1} (or -1 unknown)")
                Y[i, : lens[i]] = y
                lab[i] = bool(np.any(y >= 0))
        sigma = np.asarray(sigma, float)
        dt = np.asarray(dt, float)
        if sigma.shape != (B,) or dt.shape != (B,):
            raise ValueError(f"sigma and dt must have shape ({B},), got {sigma.shape} and {dt.shape}")
        if np.any(~(sigma > 0)) or np.any(~(dt > 0)):
            raise ValueError("sigma and dt must be > 0")
        names = tuple(names) if names is not None else tuple(f"trial_{i}" for i in range(B))
        return cls(
            features=jnp.asarray(X),
            sigma=jnp.asarray(sigma),
            dt=jnp.asarray(dt),
            lengths=jnp.asarray(lens, jnp.int32),
            labels=jnp.asarray(Y),
            labelled=jnp.asarray(lab),
            names=names,
        )

    def without_labels(self) -> "TuningSet":
        return eqx.tree_at(lambda s: s.labelled, self, jnp.zeros_like(self.labelled))


def labels_at_analysis_rate(state: np.ndarray, block: int, n: int) -> np.ndarray:
    """Labels (n,) in 0..3 of the analysis samples from per-sample labels 1..4.

    Analysis sample ``i`` averages original samples ``i*block .. (i+1)*block - 1``
    (:func:`contactjax.estimate.prepare_poses`); it gets their most frequent label
    (ties to the lower state).
    """
    s = np.asarray(state, int) - 1
    T = s.shape[0]
    block = int(block)
    if int(math.ceil(T / block)) != n:
        raise ValueError(f"{T} samples in blocks of {block} give {math.ceil(T / block)} analysis samples, not {n}")
    idx = np.minimum(np.arange(n * block), T - 1).reshape(n, block)
    w = (np.arange(n * block) < T).reshape(n, block)
    counts = np.zeros((n, task.N_STATES))
    for k in range(task.N_STATES):
        counts[:, k] = np.sum((s[idx] == k) & w, axis=1)
    return np.argmax(counts, axis=1).astype(np.int32)


def features_from_results(trials, results, use_labels: bool = True) -> TuningSet:
    """Build a :class:`TuningSet` from trials and their :func:`~contactjax.segment.analyze` results.

    Uses ``result.diagnostics``: ``face_gap``, ``wall_gap``, ``tilt``, ``noise_scale``,
    ``analysis_t`` and ``block``. Trials with a ``state`` array are labelled (unless
    ``use_labels`` is false). Results without final-pass features (e.g. "no contact")
    are skipped with a warning.
    """
    feats, sig, dts, labs, names = [], [], [], [], []
    for tr, res in zip(trials, results):
        d = res.diagnostics
        if not all(k in d for k in ("face_gap", "wall_gap", "tilt", "noise_scale", "analysis_t")):
            warnings.warn(f"{tr.name}: result has no final-pass features ({d.get('warning', 'unknown')}); skipped", stacklevel=2)
            continue
        t = np.asarray(d["analysis_t"], float)
        f = np.stack([np.asarray(d[k], float) for k in ("face_gap", "wall_gap", "tilt")], axis=1)
        if f.shape[0] != t.shape[0] or t.shape[0] < 2:
            warnings.warn(f"{tr.name}: diagnostics have inconsistent lengths; skipped", stacklevel=2)
            continue
        feats.append(f)
        sig.append(float(d["noise_scale"]))
        dts.append(float(np.median(np.diff(t))))
        names.append(tr.name)
        if use_labels and tr.state is not None:
            labs.append(labels_at_analysis_rate(tr.state, int(d.get("block", 1)), t.shape[0]))
        else:
            labs.append(None)
    if not feats:
        raise ValueError("no trial has final-pass features to tune on")
    return TuningSet.from_arrays(feats, sig, dts, labs, names)


def sample_features(model: TaskHMM, n_trials: int, length: int, dt: float, sigma: float = 1e-4, seed: int = 0) -> TuningSet:
    """Simulate ``n_trials`` labelled trials of ``length`` samples at step ``dt`` (s) from ``model``
    (its duration-expanded chain and Gaussian emissions), expressed as raw features."""
    rng = np.random.default_rng(seed)
    li, lt, state_of = model.log_matrices(float(dt))
    pi, A = np.exp(np.asarray(li)), np.exp(np.asarray(lt))
    cum = np.cumsum(A, axis=1)
    cum[:, -1] = 1.0
    sub = np.empty((n_trials, length), int)
    sub[:, 0] = np.searchsorted(np.cumsum(pi), rng.random(n_trials) * np.sum(pi))
    for t in range(1, length):
        u = rng.random(n_trials)
        sub[:, t] = np.sum(cum[sub[:, t - 1]] < u[:, None], axis=1)
    states = np.asarray(state_of)[sub]
    mu, sd = np.asarray(model.means), np.exp(np.asarray(model.log_scales))
    obs = mu[states] + sd[states] * rng.normal(size=states.shape + (mu.shape[1],))
    s = np.exp(np.asarray(model.log_gap_scale)) * sigma
    feats = np.stack([np.sinh(obs[..., 0]) * s[0], np.sinh(obs[..., 1]) * s[1],
                      np.radians(np.exp(obs[..., 2]) - 0.1)], axis=-1)
    return TuningSet.from_arrays(list(feats), np.full(n_trials, sigma), np.full(n_trials, dt),
                                 list(states), pad_multiple=1)


# --------------------------------------------------------------------------- forward over the chain


def _chain_log_likelihood(log_pi, log_A, log_e, valid, entry, M: int):
    """``log p(y)`` of one trial under the min-duration chain with ``M`` (padded) sub-states.

    ``log_pi`` (K,), ``log_A`` (K, K) per-step, ``log_e`` (T, K) per-state emissions
    (0 on missing steps, ``-inf`` for clamped states), ``valid`` (T,) real steps,
    ``entry`` (traced int) the sub-state a state is entered at (``M - m``).
    """
    K = log_pi.shape[0]
    pos = jnp.arange(M)
    is_entry = (pos == entry)[None, :]
    is_last = (pos == M - 1)[None, :]
    ninf = jnp.full((), -jnp.inf, log_e.dtype)
    eye = jnp.eye(K, dtype=bool)
    off = jnp.where(eye, ninf, log_A)
    stay = jnp.diagonal(log_A)
    alpha0 = jnp.where(is_last, log_pi[:, None], ninf) + log_e[0][:, None]

    def step(alpha, inp):
        e_t, v_t = inp
        last = alpha[:, M - 1]
        enter = _safe_logsumexp(last[:, None] + off, axis=0)  # into state k from l != k
        shifted = jnp.concatenate([jnp.full((K, 1), ninf), alpha[:, :-1]], axis=1)
        cand = jnp.stack(
            [shifted, jnp.where(is_entry, enter[:, None], ninf), jnp.where(is_last, (last + stay)[:, None], ninf)]
        )
        new = _safe_logsumexp(cand, axis=0) + e_t[:, None]
        return jnp.where(v_t, new, alpha), None

    alpha, _ = jax.lax.scan(step, alpha0, (log_e[1:], valid[1:]))
    return _safe_logsumexp(alpha.reshape(-1), axis=0)


def _chain_layout(model: TaskHMM, data: TuningSet) -> tuple[np.ndarray, int]:
    """Per-trial entry sub-state ``M - m`` and the padded chain length ``M`` (Python int)."""
    m = np.array([model.chain_length(dt) for dt in np.asarray(data.dt)], int)
    M = int(m.max())
    return (M - m).astype(np.int32), M


def _per_trial(model: TaskHMM, data: TuningSet, entry, M: int, clamp: bool):
    """(B,) log p(obs) (or log p(labels, obs) if ``clamp``) and (B,) log-Jacobians."""
    valid = data.valid()

    def one(feat, sigma, dt, length_valid, labels, ent):
        obs = model.observations(feat[:, 0], feat[:, 1], feat[:, 2], sigma)
        le = model.log_emissions(obs)
        le = jnp.where(length_valid[:, None], le, 0.0)
        if clamp:
            ok = (labels[:, None] < 0) | (labels[:, None] == jnp.arange(le.shape[1])[None, :])
            le = jnp.where(ok, le, -jnp.inf)
        ll = _chain_log_likelihood(model.log_init(), model.log_trans(dt), le, length_valid, ent, M)
        jac = jnp.sum(jnp.where(length_valid, model.log_jacobian(feat[:, 0], feat[:, 1], sigma), 0.0))
        return ll, jac

    return jax.vmap(one)(data.features, data.sigma, data.dt, valid, data.labels, jnp.asarray(entry))


@eqx.filter_jit
def _log_likelihoods_jit(model, data, entry, M, clamp):
    return _per_trial(model, data, entry, M, clamp)


def log_likelihoods(model: TaskHMM, data: TuningSet, clamp: bool = False) -> Float[Array, " B"]:
    """Per-trial ``log p(obs)`` of the transformed features under the expanded chain
    (``clamp=True``: ``log p(labels, obs)``; unlabelled samples unconstrained). No Jacobian."""
    entry, M = _chain_layout(model, data)
    return _log_likelihoods_jit(model, data, entry, M, clamp)[0]


def _loss(model, data, entry, M, objective, unlabelled_weight):
    n = jnp.asarray(data.lengths, float)
    ll, jac = _per_trial(model, data, entry, M, clamp=False)
    if objective == "marginal":
        return -jnp.sum(ll + jac) / jnp.sum(n)
    llc, _ = _per_trial(model, data, entry, M, clamp=True)
    lab = data.labelled
    cond = jnp.where(lab, llc - ll, 0.0)
    if objective == "conditional":
        return -jnp.sum(cond) / jnp.maximum(jnp.sum(jnp.where(lab, n, 0.0)), 1.0)
    if objective == "semi":
        marg = jnp.where(lab, 0.0, ll + jac)
        return -(jnp.sum(cond) + unlabelled_weight * jnp.sum(marg)) / jnp.sum(n)
    raise ValueError(f"unknown objective {objective!r} (use one of {OBJECTIVES})")


@eqx.filter_jit
def _loss_jit(model, data, entry, M, objective, unlabelled_weight):
    return _loss(model, data, entry, M, objective, unlabelled_weight)


def objective_value(model: TaskHMM, data: TuningSet, objective: str = "marginal", unlabelled_weight: float = 1.0) -> float:
    """Value of ``objective`` (see the module docstring) for ``model`` on ``data``."""
    if objective not in OBJECTIVES:
        raise ValueError(f"unknown objective {objective!r} (use one of {OBJECTIVES})")
    entry, M = _chain_layout(model, data)
    return float(_loss_jit(model, data, entry, M, objective, float(unlabelled_weight)))


def check_labels(model: TaskHMM, data: TuningSet) -> tuple[TuningSet, list[str]]:
    """Unmark labelled trials whose labels the model's structure forbids (e.g. a 2 -> 4
    transition or a segment shorter than the minimum duration). **Returns:** the data
    and the names of the trials unmarked."""
    llc = np.asarray(log_likelihoods(model, data, clamp=True))
    lab = np.asarray(data.labelled)
    bad = lab & ~np.isfinite(llc)
    if not bad.any():
        return data, []
    names = [data.names[i] if i < len(data.names) else str(i) for i in np.flatnonzero(bad)]
    return eqx.tree_at(lambda s: s.labelled, data, jnp.asarray(lab & ~bad)), names


# --------------------------------------------------------------------------- gradient fitting


def _trainable_spec(model: TaskHMM, trainable: Iterable[str] | None):
    names = PARAMETERS if trainable is None else tuple(trainable)
    for n in names:
        if n not in PARAMETERS:
            raise ValueError(f"unknown parameter {n!r} (use some of {PARAMETERS})")
    spec = jax.tree_util.tree_map(lambda _: False, model)
    return eqx.tree_at(lambda m: [getattr(m, n) for n in names], spec, [True] * len(names))


def fit(
    model: TaskHMM,
    data: TuningSet,
    objective: str = "marginal",
    epochs: int = 100,
    lr: float = 0.05,
    callback: Callable[[int, float, TaskHMM], None] | None = None,
    trainable: Iterable[str] | None = None,
    reg: float = 0.0,
    unlabelled_weight: float = 1.0,
) -> tuple[TaskHMM, list[float]]:
    """Tune ``model`` on ``data`` by full-batch adam (one step per epoch) or Baum–Welch.

    **Arguments:**
    - `objective`: ``"marginal"``, ``"conditional"``, ``"semi"`` or ``"em"``
      (:func:`baum_welch_em`, ``epochs`` iterations; its history is the negative
      log-likelihood per sample).
    - `lr`: adam learning rate; `trainable`: fields of :data:`PARAMETERS` to tune (all by default).
    - `reg`: weight of ``sum (p - p_start)^2`` over the tuned parameters (pulls toward the start).
    - `callback(epoch, loss, model)`: called after every epoch.

    **Returns:** ``(model, history)``: the tuned model and the loss before each epoch's update.
    """
    if objective == "em":
        n = data.n_samples

        def cb(i, ll, m):
            if callback is not None:
                callback(i, -ll / n, m)

        model, hist = baum_welch_em(model, data, epochs, callback=cb)
        return model, [-v / n for v in hist]
    if objective not in OBJECTIVES:
        raise ValueError(f"unknown objective {objective!r} (use one of {OBJECTIVES} or 'em')")
    if objective in ("conditional", "semi"):
        data, dropped = check_labels(model, data)
        if dropped:
            warnings.warn(f"labels impossible under the HMM's structure, treated as unlabelled: {', '.join(dropped)}", stacklevel=2)
        if objective == "conditional" and not bool(np.any(np.asarray(data.labelled))):
            raise ValueError("the conditional objective needs labelled trials (none usable)")
    entry, M = _chain_layout(model, data)
    spec = _trainable_spec(model, trainable)
    params, static = eqx.partition(model, spec)
    start = params
    opt = optax.adam(lr)
    opt_state = opt.init(params)
    uw = float(unlabelled_weight)
    reg = float(reg)

    @eqx.filter_jit
    def step(params, opt_state, data, entry):
        def f(p):
            loss = _loss(eqx.combine(p, static), data, entry, M, objective, uw)
            if reg:
                sq = jax.tree_util.tree_map(lambda a, b: jnp.sum((a - b) ** 2), p, start)
                loss = loss + reg * sum(jax.tree_util.tree_leaves(sq))
            return loss

        loss, g = jax.value_and_grad(f)(params)
        updates, opt_state = opt.update(g, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    history = []
    for epoch in range(int(epochs)):
        params, opt_state, loss = step(params, opt_state, data, entry)
        history.append(float(loss))
        if callback is not None:
            callback(epoch, history[-1], eqx.combine(params, static))
    return eqx.combine(params, static), history


# --------------------------------------------------------------------------- Baum–Welch


def rereference(model: TaskHMM, dt_ref: float) -> TaskHMM:
    """The same model with its transition logits referred to step ``dt_ref`` (s)."""
    lt = np.asarray(model.log_trans(float(dt_ref)))
    logits = np.where(model.allowed_mask, lt, 0.0)
    return TaskHMM(
        init_logits=model.init_logits, trans_logits=jnp.asarray(logits), means=model.means,
        log_scales=model.log_scales, log_gap_scale=model.log_gap_scale, dt_ref=float(dt_ref),
        min_duration=model.min_duration, allowed=model.allowed, init_allowed=model.init_allowed,
    )


@eqx.filter_jit
def _em_estep(model: TaskHMM, data: TuningSet):
    valid = data.valid()
    obs = jax.vmap(model.observations)(data.features[..., 0], data.features[..., 1], data.features[..., 2], data.sigma)
    le = jax.vmap(model.log_emissions)(obs)
    lt = jax.vmap(model.log_trans)(data.dt)
    li = model.log_init()

    def f(li, lt, le, length):
        return hmm.log_likelihood(li, lt, le, None, length)

    ll, (g0, gA, gE) = jax.vmap(jax.value_and_grad(f, argnums=(0, 1, 2)), in_axes=(None, 0, 0, 0))(
        li, lt, le, data.lengths
    )
    gE = jnp.where(valid[..., None], gE, 0.0)
    post = jnp.sum(gE, axis=(0, 1))
    s1 = jnp.einsum("btk,btd->kd", gE, obs)
    s2 = jnp.einsum("btk,btd->kd", gE, obs * obs)
    return jnp.sum(ll), jnp.sum(g0, axis=0), jnp.sum(gA, axis=0), post, s1, s2


def baum_welch_em(
    model: TaskHMM,
    data: TuningSet,
    n_iter: int = 10,
    min_var: float = 1e-6,
    callback: Callable[[int, float, TaskHMM], None] | None = None,
) -> tuple[TaskHMM, list[float]]:
    """Baum–Welch EM of the plain (un-expanded) HMM at the model's fixed observation transform.

    The E-step ignores the minimum-duration chain (``m = 1``); structural zeros of
    the initial and transition probabilities stay exact zeros. Each trial uses the
    transition matrix at its own ``dt``; the pooled transition counts are taken as
    counts at the length-weighted mean step, which becomes the returned model's
    ``dt_ref`` (exact when all trials share one ``dt``). Variances are floored at
    ``min_var``. ``log_gap_scale`` is not changed.

    **Returns:** ``(model, history)`` with ``history[i]`` the total log-likelihood
    ``sum_b log p(obs_b)`` computed in iteration ``i``'s E-step (before its M-step),
    as hmmlearn's ``monitor_.history``.
    """
    lens = np.asarray(data.lengths, float)
    dt_em = float(np.sum(np.asarray(data.dt) * lens) / np.sum(lens))
    model = rereference(model, dt_em)
    history = []
    for i in range(int(n_iter)):
        ll, *stats = (np.asarray(v) for v in _em_estep(model, data))
        history.append(float(ll))
        model = _em_mstep(model, *stats, min_var=min_var)
        if callback is not None:
            callback(i, history[-1], model)
    return model, history


def _em_mstep(model: TaskHMM, c0, cA, post, s1, s2, min_var: float = 1e-6) -> TaskHMM:
    """M-step from pooled statistics: start counts (K,), transition counts (K, K), state
    occupancies (K,), first and second moments (K, D). Structural zeros stay zeros."""
    allowed = model.allowed_mask
    init_ok = np.asarray(model.init_allowed, bool)
    tiny = 1e-300
    start = np.where(init_ok, c0, 0.0)
    start = start / start.sum()
    A = np.where(allowed, cA, 0.0)
    A = A / A.sum(axis=1, keepdims=True)
    denom = np.maximum(post, tiny)[:, None]
    mu = s1 / denom
    var = (s2 - 2 * mu * s1 + mu**2 * post[:, None]) / denom
    var = np.maximum(var, min_var)
    return TaskHMM(
        init_logits=jnp.asarray(np.where(init_ok, np.log(np.maximum(start, tiny)), 0.0)),
        trans_logits=jnp.asarray(np.where(allowed, np.log(np.maximum(A, tiny)), 0.0)),
        means=jnp.asarray(mu),
        log_scales=jnp.asarray(0.5 * np.log(var)),
        log_gap_scale=model.log_gap_scale,
        dt_ref=model.dt_ref,
        min_duration=model.min_duration,
        allowed=model.allowed,
        init_allowed=model.init_allowed,
    )
