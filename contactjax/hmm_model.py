"""The tunable HMM of the pipeline's final passes (passes >= 3 of :mod:`contactjax.segment`).

:class:`TaskHMM` holds every parameter the final decode uses, as unconstrained
arrays so that optax can move them freely:

- ``init_logits`` (K,): initial-state logits; a softmax over the *allowed*
  initial states only (``init_allowed``), the others are exact zeros.
- ``trans_logits`` (K, K): per-step transition logits at the reference step
  ``dt_ref``; a row-wise softmax over the allowed entries only (``allowed``,
  :data:`contactjax.task.ALLOWED` by default: never 2 -> 4). Forbidden entries are
  exactly 0 probability (``-inf`` in log space) whatever the logits hold.
- ``means`` (K, D), ``log_scales`` (K, D): diagonal-Gaussian emissions of the
  three dimensionless features (see :meth:`TaskHMM.observations`).
- ``log_gap_scale`` (2,): log of the scale (in units of the trial's noise scale
  ``sigma``) of the asinh transform of the face and wall gaps (4 in segment.py).

For a trial analysed at time step ``dt`` the off-diagonal transition
probabilities scale linearly with ``dt / dt_ref`` (a rate model), the diagonal is
one minus the row sum, and the leaving probability of a row is capped at
:data:`MAX_LEAVE` (as :func:`contactjax.task.transition_matrix` caps it). Each
state then becomes a chain of ``m`` sub-states, ``min_duration / dt`` rounded with ties down
(:func:`contactjax.task.expand_min_duration`, here in ``jax.numpy`` so it is
differentiable). :func:`default_hmm` reproduces the hand-set HMM the pipeline
decodes with today.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from . import determinism, hmm, task
from .io import read_json, write_json_atomic
from .steps import nearest_steps

__all__ = [
    "TaskHMM",
    "HMMFileError",
    "default_hmm",
    "save_hmm",
    "load_hmm",
    "decode",
    "expand_log_min_duration",
    "GAP_SCALE",
    "MAX_LEAVE",
]

#: asinh scale of the gap features in units of the noise scale (segment.py's ``4 * sigma``)
GAP_SCALE = 4.0
#: tilt feature offset (degrees): ``log(degrees(tilt) + 0.1)``
TILT_OFFSET_DEG = 0.1
#: largest per-step probability of leaving a state (as in task.transition_matrix)
MAX_LEAVE = 0.5
#: default reference time step (s): the 50 Hz analysis rate
DT_REF = 0.02

FORMAT = "contactjax.TaskHMM"
FORMAT_VERSION = 1


class HMMFileError(ValueError):
    """Bad HMM JSON file; the message names the file, the key and the problem."""


def _masked_log_softmax(logits: Array, allowed: np.ndarray, axis: int = -1) -> Array:
    """Log-softmax over the ``allowed`` entries only; forbidden entries are exactly ``-inf``."""
    allowed = jnp.asarray(allowed)
    x = jnp.where(allowed, logits, -jnp.inf)
    lse = jax.nn.logsumexp(x, axis=axis, keepdims=True)
    # where before the subtraction: forbidden entries never see logits (no NaN gradients)
    return jnp.where(allowed, jnp.where(allowed, logits, 0.0) - lse, -jnp.inf)


def expand_log_min_duration(
    log_pi: Float[ArrayLike, " K"], log_A: Float[ArrayLike, "K K"], m: int
) -> tuple[Float[Array, " Km"], Float[Array, "Km Km"], np.ndarray]:
    """Log-space, differentiable :func:`contactjax.task.expand_min_duration`.

    **Arguments:** ``log_pi`` (K,), ``log_A`` (K, K) log probabilities, ``m`` a Python
    int (sub-states per state).

    **Returns:** ``(log_pi_e (K m,), log_A_e (K m, K m), state_of (K m,) numpy int)``;
    every entry the chain does not use is exactly ``-inf``.
    """
    log_pi = jnp.asarray(log_pi)
    log_A = jnp.asarray(log_A)
    K = log_A.shape[0]
    m = int(m)
    if m <= 1:
        return log_pi, log_A, np.arange(K)
    Ke = K * m
    ninf = jnp.full((), -jnp.inf, log_A.dtype)
    Ae = jnp.full((Ke, Ke), ninf)
    base = np.arange(K) * m
    last = base + m - 1
    # chain advance base+j -> base+j+1 with probability 1 (log 0)
    src = (base[:, None] + np.arange(m - 1)[None, :]).ravel()
    Ae = Ae.at[src, src + 1].set(0.0)
    # the last sub-state stays (A[k, k]) or leaves into the first sub-state of l (A[k, l])
    rows = np.repeat(last, K)
    cols = np.tile(base, K)
    kk = np.repeat(np.arange(K), K)
    ll = np.tile(np.arange(K), K)
    cols = np.where(kk == ll, rows, cols)
    Ae = Ae.at[rows, cols].set(log_A[kk, ll])
    pe = jnp.full((Ke,), ninf).at[last].set(log_pi)
    return pe, Ae, np.repeat(np.arange(K), m)


class TaskHMM(eqx.Module):
    """Tunable HMM of the final passes (see the module docstring for the parametrisation).

    Static fields: ``dt_ref`` (s) the step the transition logits refer to,
    ``min_duration`` (s) the shortest state duration, ``allowed`` (K x K tuple of
    bools) and ``init_allowed`` (K tuple of bools) the structural non-zeros.
    """

    init_logits: Float[Array, " K"]
    trans_logits: Float[Array, "K K"]
    means: Float[Array, "K D"]
    log_scales: Float[Array, "K D"]
    log_gap_scale: Float[Array, " 2"]
    dt_ref: float = eqx.field(static=True, default=DT_REF)
    min_duration: float = eqx.field(static=True, default=0.25)
    allowed: tuple = eqx.field(static=True, default=tuple(map(tuple, task.ALLOWED.tolist())))
    init_allowed: tuple = eqx.field(static=True, default=(True,) * task.N_STATES)

    @property
    def n_states(self) -> int:
        return int(self.init_logits.shape[0])

    @property
    def allowed_mask(self) -> np.ndarray:
        return np.asarray(self.allowed, bool)

    def chain_length(self, dt: float) -> int:
        """Sub-states per state at time step ``dt`` (s): ``min_duration / dt`` rounded to the
        nearest integer, ties down (:func:`steps.nearest_steps`; 12 for 0.25 s at 50 Hz, as
        the pipeline's chain), at least 1."""
        return max(1, nearest_steps(self.min_duration, float(dt), ties_up=False))

    # ------------------------------------------------------------------ probabilities

    def log_init(self) -> Float[Array, " K"]:
        """Log initial-state probabilities (forbidden states exactly ``-inf``)."""
        return _masked_log_softmax(self.init_logits, np.asarray(self.init_allowed, bool))

    def log_trans_ref(self) -> Float[Array, "K K"]:
        """Log per-step transition matrix at ``dt_ref`` (rows: masked softmax of the logits)."""
        return _masked_log_softmax(self.trans_logits, self.allowed_mask, axis=1)

    def log_trans(self, dt) -> Float[Array, "K K"]:
        """Log per-step transition matrix at step ``dt`` (s; a Python float or traced scalar).

        Off-diagonal probabilities are those at ``dt_ref`` times ``dt / dt_ref``; a
        row whose leaving probability would exceed :data:`MAX_LEAVE` is scaled down
        to it; the diagonal is one minus the row sum. Forbidden entries are ``-inf``.
        """
        K = self.n_states
        allowed = self.allowed_mask
        eye = np.eye(K, dtype=bool)
        off_ok = allowed & ~eye
        lref = self.log_trans_ref()
        log_off = jnp.where(off_ok, jnp.where(off_ok, lref, 0.0) + jnp.log(dt / self.dt_ref), -jnp.inf)
        leave = jnp.sum(jnp.exp(log_off), axis=1)
        # cap the leaving mass (the rate model must stay a probability at large dt)
        log_cap = jnp.where(leave > MAX_LEAVE, jnp.log(MAX_LEAVE) - jnp.log(jnp.maximum(leave, MAX_LEAVE)), 0.0)
        log_off = jnp.where(off_ok, log_off + log_cap[:, None], -jnp.inf)
        leave = jnp.minimum(leave, MAX_LEAVE)
        log_stay = jnp.log1p(-leave)
        return jnp.where(eye, log_stay[:, None], log_off)

    def log_matrices(self, dt: float):
        """Duration-expanded ``(log_pi_e, log_A_e, state_of)`` for a trial at step ``dt`` (s).

        ``dt`` must be a Python float (the chain length is a shape).
        """
        return expand_log_min_duration(self.log_init(), self.log_trans(dt), self.chain_length(dt))

    # ------------------------------------------------------------------ observations

    def observations(
        self,
        face_gap: Float[ArrayLike, " T"],
        wall_gap: Float[ArrayLike, " T"],
        tilt: Float[ArrayLike, " T"],
        sigma,
    ) -> Float[Array, "T 3"]:
        """Dimensionless features from per-sample signed gaps (m), tilt (rad) and the noise scale (m).

        ``[asinh(face_gap / (s0 sigma)), asinh(wall_gap / (s1 sigma)), log(degrees(tilt) + 0.1)]``
        with ``(s0, s1) = exp(log_gap_scale)``.
        """
        s = jnp.exp(self.log_gap_scale) * sigma
        return jnp.stack(
            [
                jnp.arcsinh(jnp.asarray(face_gap) / s[0]),
                jnp.arcsinh(jnp.asarray(wall_gap) / s[1]),
                jnp.log(jnp.degrees(jnp.asarray(tilt)) + TILT_OFFSET_DEG),
            ],
            axis=-1,
        )

    def log_jacobian(self, face_gap, wall_gap, sigma) -> Float[Array, " T"]:
        """Per-sample ``log |d obs / d (gap / sigma)|`` of the two gap features.

        Added to ``log p(obs)`` it gives the density of the gaps in units of sigma,
        which is what makes likelihoods comparable across values of ``log_gap_scale``.
        """
        s_rel = jnp.exp(self.log_gap_scale)
        out = 0.0
        for g, sr in ((face_gap, s_rel[0]), (wall_gap, s_rel[1])):
            u = jnp.asarray(g) / (sr * sigma)
            out = out - jnp.log(sr) - 0.5 * jnp.log1p(u * u)
        return out

    def log_emissions(self, obs: Float[ArrayLike, "T D"]) -> Float[Array, "T K"]:
        """Diagonal-Gaussian log densities ``(T, K)`` of the features ``obs``."""
        return hmm.gaussian_log_emissions(obs, None, self.means, self.log_scales)

    # ------------------------------------------------------------------ readable summaries

    def init_probabilities(self) -> np.ndarray:
        return np.exp(np.asarray(self.log_init()))

    def transition_matrix(self, dt: float) -> np.ndarray:
        """Per-step (un-expanded) transition probabilities at step ``dt`` (s)."""
        return np.exp(np.asarray(self.log_trans(dt)))


def default_hmm(
    preset: str = "flexible",
    mean_duration: float = 2.0,
    min_duration: float = 0.25,
    dt_ref: float = DT_REF,
) -> TaskHMM:
    """The hand-set HMM that :func:`contactjax.segment.analyze` decodes passes >= 3 with.

    Transitions ``task.transition_matrix(preset, dt, max(mean_duration - min_duration, dt))``,
    ``task.initial_probabilities(preset)``, emissions ``task.PASS3_EMISSIONS``, gap
    scale 4, expanded for ``min_duration`` (s). Reproduces those matrices at every
    ``dt`` with ``dt <= mean_duration - min_duration`` (the rate model is linear in
    ``dt`` up to the leaving-probability cap, as the preset is).
    """
    if not mean_duration - min_duration >= dt_ref:
        raise ValueError(
            f"mean_duration - min_duration = {mean_duration - min_duration:g} s must be >= dt_ref = {dt_ref:g} s"
        )
    A = task.transition_matrix(preset, dt_ref, max(mean_duration - min_duration, dt_ref))
    pi = task.initial_probabilities(preset)
    allowed = A > 0
    em = task.GaussianEmissions.from_table(task.PASS3_EMISSIONS)
    return TaskHMM(
        init_logits=jnp.asarray(np.where(pi > 0, task.safe_log(pi), 0.0)),
        trans_logits=jnp.asarray(np.where(allowed, task.safe_log(A), 0.0)),
        means=jnp.asarray(em.means, float),
        log_scales=jnp.asarray(em.log_scales, float),
        log_gap_scale=jnp.full((2,), math.log(GAP_SCALE)),
        dt_ref=float(dt_ref),
        min_duration=float(min_duration),
        allowed=tuple(map(tuple, allowed.tolist())),
        init_allowed=tuple(bool(v) for v in pi > 0),
    )


# --------------------------------------------------------------------------- decoding

_viterbi_md = determinism.jit(hmm.viterbi_min_duration, static_argnames=("min_duration", "substates"))


@eqx.filter_jit
def _decode_log_emis(model: TaskHMM, face_gap, wall_gap, tilt, sigma):
    return model.log_emissions(model.observations(face_gap, wall_gap, tilt, sigma))


def decode(
    model: TaskHMM,
    face_gap: Float[ArrayLike, " N"],
    wall_gap: Float[ArrayLike, " N"],
    tilt: Float[ArrayLike, " N"],
    sigma: float,
    dt: float,
    length: int | None = None,
) -> Int[np.ndarray, " N"]:
    """Viterbi states (0-based, numpy) of one trial's per-sample features under ``model``.

    **Arguments:** signed face and wall gaps (m), tilt (rad), noise scale ``sigma``
    (m), analysis step ``dt`` (s), ``length`` real samples (the rest is padding).
    """
    le = _decode_log_emis(model, jnp.asarray(face_gap), jnp.asarray(wall_gap), jnp.asarray(tilt), sigma)
    # the duration-expanded chain of log_matrices(dt), decoded in its K-state form by the
    # structured decoder: the dense chain's path at O(K m) instead of O((K m)^2) per step
    m = model.chain_length(float(dt))
    path, _ = _viterbi_md(model.log_init(), model.log_trans(float(dt)), le, min_duration=m, mask=None, length=length)
    return np.asarray(path)


# --------------------------------------------------------------------------- JSON


def _model_dict(model: TaskHMM) -> dict:
    return {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "states": list(task.STATE_NAMES),
        "features": ["asinh(face_gap / (gap_scale[0] sigma))", "asinh(wall_gap / (gap_scale[1] sigma))",
                     "log(degrees(tilt) + 0.1)"],
        "dt_ref": float(model.dt_ref),
        "min_duration": float(model.min_duration),
        "allowed": [[bool(v) for v in row] for row in model.allowed],
        "init_allowed": [bool(v) for v in model.init_allowed],
        "init_logits": np.asarray(model.init_logits, float),
        "trans_logits": np.asarray(model.trans_logits, float),
        "means": np.asarray(model.means, float),
        "log_scales": np.asarray(model.log_scales, float),
        "log_gap_scale": np.asarray(model.log_gap_scale, float),
        # readable, ignored on load
        "readable": {
            "init_probabilities": model.init_probabilities(),
            "transitions_at_dt_ref": model.transition_matrix(model.dt_ref),
            "scales": np.exp(np.asarray(model.log_scales)),
            "gap_scale": np.exp(np.asarray(model.log_gap_scale)),
        },
    }


def save_hmm(path: str | os.PathLike, model: TaskHMM) -> Path:
    """Write ``model`` as JSON atomically (see :func:`load_hmm`). **Returns:** the path."""
    path = Path(path)
    write_json_atomic(path, _model_dict(model))
    return path


def load_hmm(path: str | os.PathLike) -> TaskHMM:
    """Read a :class:`TaskHMM` written by :func:`save_hmm`.

    Raises :class:`HMMFileError` naming the file, the key and the problem (missing
    key, wrong shape, non-finite value, forbidden diagonal, ...).
    """
    from .io import ResultError

    try:
        d = read_json(path)
    except ResultError as e:
        raise HMMFileError(str(e)) from None

    def fail(key, problem):
        raise HMMFileError(f"{path}: key '{key}': {problem}")

    if d.get("format") != FORMAT:
        fail("format", f"expected {FORMAT!r}, got {d.get('format')!r} (not a contactjax HMM file)")
    if d.get("version") != FORMAT_VERSION:
        fail("version", f"expected {FORMAT_VERSION}, got {d.get('version')!r}")

    def arr(key, shape, kind=float):
        if key not in d:
            fail(key, "missing")
        try:
            a = np.asarray(d[key], dtype=kind)
        except (TypeError, ValueError):
            fail(key, f"must be an array of {kind.__name__}s of shape {shape}")
        if a.shape != shape:
            fail(key, f"shape {a.shape}, expected {shape}")
        if kind is float and not np.all(np.isfinite(a)):
            fail(key, "holds non-finite values (null, NaN or inf)")
        return a

    def boolarr(key, shape):
        if key not in d:
            fail(key, "missing")
        a = np.asarray(d[key], dtype=object)
        if a.shape != shape or not all(isinstance(v, bool) for v in a.ravel()):
            fail(key, f"must be an array of true/false of shape {shape}")
        return a.astype(bool)

    K, D = task.N_STATES, 3
    scalars = {}
    for key in ("dt_ref", "min_duration"):
        if key not in d:
            fail(key, "missing")
        v = d[key]
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
            fail(key, f"must be a finite number of seconds, got {v!r}")
        scalars[key] = float(v)
    if scalars["dt_ref"] <= 0:
        fail("dt_ref", f"must be > 0 s, got {scalars['dt_ref']}")
    if scalars["min_duration"] < 0:
        fail("min_duration", f"must be >= 0 s, got {scalars['min_duration']}")
    allowed = boolarr("allowed", (K, K))
    init_allowed = boolarr("init_allowed", (K,))
    if not np.all(np.diag(allowed)):
        fail("allowed", "every state must be allowed to stay (diagonal true)")
    if not init_allowed.any():
        fail("init_allowed", "at least one initial state must be allowed")
    return TaskHMM(
        init_logits=jnp.asarray(arr("init_logits", (K,))),
        trans_logits=jnp.asarray(arr("trans_logits", (K, K))),
        means=jnp.asarray(arr("means", (K, D))),
        log_scales=jnp.asarray(arr("log_scales", (K, D))),
        log_gap_scale=jnp.asarray(arr("log_gap_scale", (2,))),
        dt_ref=scalars["dt_ref"],
        min_duration=scalars["min_duration"],
        allowed=tuple(map(tuple, allowed.tolist())),
        init_allowed=tuple(bool(v) for v in init_allowed),
    )
