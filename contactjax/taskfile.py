"""Task description files (TOML): contact states, their models, the HMM and the analysis settings.

A task file says which contact states a task has, which contact model each state
uses (a built-in one or a user-defined Python class, see :mod:`contactjax.tasks.models`
and ``docs/tasks.md``), which model parameters are common (pooled over all samples
of a state and shared by name between models) and which are per window, the
allowed transitions, the transition matrix (explicit or from a preset and mean
durations), the initial probabilities and the window / conditioning / pass settings.

:func:`load_task` reads and validates a file (stdlib ``tomllib``, a safe loader) and
returns a :class:`TaskSpec`. Every problem raises :class:`TaskFileError` naming the
file, the key and the problem. The built-in peg-in-hole task is the file
``contactjax/tasks/peg_in_hole.toml`` (:func:`builtin_task_path`).
"""

from __future__ import annotations

import importlib
import importlib.util
import math
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .estimate import window_half

#: models that stand for "no contact": no penetration function, no parameters.
NO_MODEL = ("none", "free")
#: built-in model names usable as ``model = "builtin:<name>"``.
BUILTIN_MODELS = {
    "face": "contactjax.tasks.models:RimOnPlane",
    "tilted_entry": "contactjax.tasks.models:RimOnWall",
    "inserted": "contactjax.tasks.models:BottomInHole",
}
#: the built-in peg-in-hole pipeline (:func:`contactjax.segment.analyze`) runs exactly these.
PEG_IN_HOLE_MODELS = ("none", "builtin:face", "builtin:tilted_entry", "builtin:inserted")
#: tolerance on transition-matrix row sums and probability vectors.
PROB_TOL = 1e-6
ENGINES = ("generic", "peg_in_hole")
PRESETS = ("flexible", "rigid")

_TOP_KEYS = {"task", "analysis", "hmm", "states", "parameters"}
_TASK_KEYS = {"name", "description", "engine"}
_ANALYSIS_KEYS = {
    "window_s", "stride_s", "max_rate", "cond_max", "passes", "min_duration",
    "pool_margin_s", "lm_iterations", "rh_ratio", "grow_method",
}
_HMM_KEYS = {
    "preset", "mean_duration", "likely_share", "likely_next", "forbidden", "matrix",
    "matrix_dt", "initial",
}
_STATE_KEYS = {"name", "model", "common", "per_window", "options"}
_PARAM_KEYS = {"init", "bounds"}


class TaskFileError(ValueError):
    """Bad task file: the message is ``<file>: key '<key>': <problem>``."""


@dataclass(frozen=True)
class AnalysisSettings:
    """Window, conditioning and pass settings (SI units); defaults equal :class:`segment.AnalysisConfig`'s.

    ``stride_s = 0`` means a window centred on every analysis sample.
    ``rh_ratio`` and ``grow_method`` are used by the built-in peg-in-hole engine only.
    """

    window_s: float = 0.5
    stride_s: float = 0.0
    max_rate: float = 50.0
    cond_max: float = 1e4
    passes: int = 5
    min_duration: float = 0.25
    pool_margin_s: float = 0.1
    lm_iterations: int = 30
    rh_ratio: float = 0.97
    grow_method: str = "lm"


@dataclass
class StateSpec:
    """One contact state: its name, model reference, model instance (``None`` = free) and parameter split."""

    name: str
    model_ref: str
    model: Any = None
    common: tuple[str, ...] = ()
    per_window: tuple[str, ...] = ()

    @property
    def params(self) -> tuple[str, ...]:
        return tuple(self.model.params) if self.model is not None else ()


@dataclass
class TaskSpec:
    """A validated task file.

    - `states`: :class:`StateSpec` per state (state ``k`` in results is ``states[k - 1]``).
    - `allowed`: (K, K) bool, ``allowed[i, j]``: transition i -> j possible.
    - `preset`, `mean_duration` (K,) s, `likely_share`, `likely_next` (K,) indices or -1:
      how :meth:`transition_matrix` builds the matrix when `matrix` is ``None``.
    - `matrix`, `matrix_dt`: an explicit transition matrix per step of ``matrix_dt`` seconds.
    - `initial`: (K,) initial probabilities or ``None`` (derived from the preset).
    - `init`, `bounds`: per parameter name, initial guess and (lo, hi) plausibility bounds.
    """

    path: str
    name: str
    engine: str
    description: str
    analysis: AnalysisSettings
    states: list[StateSpec]
    allowed: np.ndarray
    preset: str = "flexible"
    mean_duration: np.ndarray = field(default_factory=lambda: np.array([2.0]))
    likely_share: float = 0.7
    likely_next: np.ndarray = field(default_factory=lambda: np.array([-1]))
    matrix: np.ndarray | None = None
    matrix_dt: float | None = None
    initial: np.ndarray | None = None
    init: dict = field(default_factory=dict)
    bounds: dict = field(default_factory=dict)

    @property
    def n_states(self) -> int:
        return len(self.states)

    @property
    def state_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.states)

    @property
    def param_names(self) -> tuple[str, ...]:
        """Every parameter of every model, in first-use order (shared names appear once)."""
        out: list[str] = []
        for s in self.states:
            for p in s.params:
                if p not in out:
                    out.append(p)
        return tuple(out)

    def transition_matrix(self, dt: float, mean_duration: np.ndarray | None = None) -> np.ndarray:
        """Row-stochastic (K, K) transition matrix per step of ``dt`` seconds.

        An explicit matrix is rescaled from ``matrix_dt`` to ``dt`` (leaving
        probabilities scale with the step, capped at 0.5). Otherwise the preset:
        ``P(leave i) = min(0.5, dt / mean_duration[i])``; ``"rigid"`` sends all of
        it to ``likely_next[i]``, ``"flexible"`` gives ``likely_share`` of it to
        ``likely_next[i]`` and spreads the rest evenly over the other allowed
        successors (all of it evenly when ``likely_next[i]`` is unset). For the
        built-in file this is exactly :func:`contactjax.task.transition_matrix`.
        Forbidden transitions are exact zeros.
        """
        K = self.n_states
        A = np.zeros((K, K))
        if self.matrix is not None:
            off = self.matrix * (dt / self.matrix_dt)
            np.fill_diagonal(off, 0.0)
            leave = off.sum(axis=1)
            scale = np.where(leave > 0.5, 0.5 / np.maximum(leave, 1e-300), 1.0)
            A = off * scale[:, None]
            A[np.diag_indices(K)] = 1.0 - A.sum(axis=1)
            return A
        md = self.mean_duration if mean_duration is None else np.broadcast_to(mean_duration, (K,))
        for i in range(K):
            p_leave = min(0.5, dt / float(md[i]))
            nxt = int(self.likely_next[i])
            others = [j for j in range(K) if j != i and j != nxt and self.allowed[i, j]]
            if self.preset == "rigid":
                A[i, nxt] = p_leave
            elif nxt >= 0:
                A[i, nxt] = p_leave * (self.likely_share if others else 1.0)
                for j in others:
                    A[i, j] = p_leave * (1.0 - self.likely_share) / len(others)
            elif others:
                for j in others:
                    A[i, j] = p_leave / len(others)
            A[i, i] = 1.0 - A[i].sum()
        return A

    def initial_probabilities(self) -> np.ndarray:
        """(K,) initial probabilities: the file's, else the preset's (rigid: the first state
        for sure; flexible: 0.7 on the first state, the rest shared evenly), as
        :func:`contactjax.task.initial_probabilities` for the built-in task."""
        if self.initial is not None:
            return self.initial.copy()
        K = self.n_states
        if self.preset == "rigid" or K == 1:
            return np.eye(K)[0]
        # rounded to 15 digits so four states give task.initial_probabilities' exact 0.1
        return np.concatenate([[0.7], np.full(K - 1, float(f"{0.3 / (K - 1):.15g}"))])

    def analysis_config(self):
        """:class:`contactjax.segment.AnalysisConfig` with this file's settings (built-in engine)."""
        from .segment import AnalysisConfig

        a = self.analysis
        md = self.mean_duration
        if not np.allclose(md, md[0]):
            raise TaskFileError(_msg(self.path, "hmm.mean_duration", "the peg_in_hole engine takes one mean duration for all states"))
        return AnalysisConfig(
            window_s=a.window_s, max_rate=a.max_rate, cond_max=a.cond_max, preset=self.preset,
            mean_duration=float(md[0]), min_duration=a.min_duration, pool_margin_s=a.pool_margin_s,
            max_passes=a.passes, rh_ratio=a.rh_ratio, lm_iterations=a.lm_iterations,
            grow_method=a.grow_method, stride_s=a.stride_s,
        )


# --------------------------------------------------------------------------- helpers


def _msg(src: str, key: str | None, problem: str) -> str:
    return f"{src}: {problem}" if key is None else f"{src}: key '{key}': {problem}"


def builtin_task_path(name: str = "peg_in_hole") -> Path:
    """Path of a task file shipped in ``contactjax/tasks/``."""
    return Path(__file__).parent / "tasks" / f"{name}.toml"


def _number(src, key, v, *, lo=None, hi=None, lo_open=False, integer=False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise TaskFileError(_msg(src, key, f"expected a number, got {v!r}"))
    v = float(v)
    if not math.isfinite(v):
        raise TaskFileError(_msg(src, key, f"must be finite, got {v}"))
    if integer and v != int(v):
        raise TaskFileError(_msg(src, key, f"expected an integer, got {v}"))
    if lo is not None and (v < lo or (lo_open and v == lo)):
        raise TaskFileError(_msg(src, key, f"must be {'>' if lo_open else '>='} {lo:g}, got {v:g}"))
    if hi is not None and v > hi:
        raise TaskFileError(_msg(src, key, f"must be <= {hi:g}, got {v:g}"))
    return v


def _unknown(src, where, d, allowed):
    extra = sorted(set(d) - set(allowed))
    if extra:
        raise TaskFileError(
            _msg(src, f"{where}{'.' if where else ''}{extra[0]}", f"unknown key (allowed: {', '.join(sorted(allowed))})")
        )


def _prob_vector(src, key, v, K) -> np.ndarray:
    if not isinstance(v, list) or len(v) != K:
        raise TaskFileError(_msg(src, key, f"expected a list of {K} probabilities (one per state), got {v!r}"))
    a = np.array([_number(src, f"{key}[{i}]", x) for i, x in enumerate(v)])
    bad = np.flatnonzero((a < 0) | (a > 1))
    if bad.size:
        raise TaskFileError(_msg(src, f"{key}[{bad[0]}]", f"probability {a[bad[0]]:g} outside [0, 1]"))
    return a


def load_model(ref: str, base_dir: Path | None = None, options: dict | None = None, *, src: str = "<task>", key: str = "model"):
    """Instantiate a contact model from ``"module:Class"``, ``"path/to/file.py:Class"`` or ``"builtin:<name>"``.

    A file path is resolved relative to ``base_dir`` (the task file's folder).
    The class is called with ``options`` as keyword arguments and checked for the
    model interface (``params``, ``gap``). **Returns:** the model instance.
    """
    if not isinstance(ref, str) or not ref:
        raise TaskFileError(_msg(src, key, f"expected a model reference string, got {ref!r}"))
    if ref.startswith("builtin:"):
        name = ref.split(":", 1)[1]
        if name not in BUILTIN_MODELS:
            raise TaskFileError(_msg(src, key, f"unknown built-in model {name!r} (known: {', '.join(BUILTIN_MODELS)})"))
        ref = BUILTIN_MODELS[name]
    if ":" not in ref:
        raise TaskFileError(_msg(src, key, f"unknown model {ref!r}: use 'none', 'builtin:<name>', 'module:Class' or 'file.py:Class'"))
    target, cls_name = ref.rsplit(":", 1)
    if target.endswith(".py"):
        path = Path(target)
        if not path.is_absolute() and base_dir is not None:
            path = base_dir / path
        if not path.is_file():
            raise TaskFileError(_msg(src, key, f"model file {str(path)!r} not found"))
        mod_name = f"contactjax_user_model_{abs(hash(str(path.resolve())))}"
        module = sys.modules.get(mod_name)
        if module is None:
            spec = importlib.util.spec_from_file_location(mod_name, path)
            module = importlib.util.module_from_spec(spec)
            sys.modules[mod_name] = module
            try:
                spec.loader.exec_module(module)
            except Exception as e:  # noqa: BLE001 - user code: report it at the boundary
                del sys.modules[mod_name]
                raise TaskFileError(_msg(src, key, f"importing {str(path)!r} failed: {type(e).__name__}: {e}")) from e
    else:
        try:
            module = importlib.import_module(target)
        except Exception as e:  # noqa: BLE001
            raise TaskFileError(_msg(src, key, f"cannot import module {target!r}: {type(e).__name__}: {e}")) from e
    cls = getattr(module, cls_name, None)
    if cls is None:
        raise TaskFileError(_msg(src, key, f"{target!r} has no class {cls_name!r}"))
    try:
        model = cls(**(options or {}))
    except Exception as e:  # noqa: BLE001
        raise TaskFileError(_msg(src, key, f"{cls_name}({options or {}}) failed: {type(e).__name__}: {e}")) from e
    params = getattr(model, "params", None)
    if not isinstance(params, (tuple, list)) or not params or not all(isinstance(p, str) for p in params):
        raise TaskFileError(_msg(src, key, f"{cls_name}.params must be a non-empty tuple of parameter names"))
    if len(set(params)) != len(params):
        raise TaskFileError(_msg(src, key, f"{cls_name}.params has repeated names: {list(params)}"))
    if not callable(getattr(model, "gap", None)):
        raise TaskFileError(_msg(src, key, f"{cls_name} has no gap(params, p, rot) method"))
    return model


# --------------------------------------------------------------------------- loading


def load_task(path) -> TaskSpec:
    """Read and validate a task file. **Returns:** a :class:`TaskSpec`.

    **Raises:** :class:`TaskFileError` naming the file, the key and the problem
    (missing file, TOML syntax, unknown keys / states / models / parameters,
    probabilities outside [0, 1], rows not summing to 1, a forbidden transition
    with nonzero probability, a window too short for a model's parameter count, ...).
    """
    p = Path(path)
    src = str(path)
    if not p.is_file():
        raise TaskFileError(_msg(src, None, "task file not found"))
    try:
        with open(p, "rb") as fh:
            doc = tomllib.load(fh)
    except tomllib.TOMLDecodeError as e:
        raise TaskFileError(_msg(src, None, f"not valid TOML: {e}")) from None
    except (OSError, UnicodeDecodeError) as e:
        raise TaskFileError(_msg(src, None, f"cannot be read: {e}")) from None
    return parse_task(doc, src, base_dir=p.parent)


def parse_task(doc: dict, src: str = "<task>", base_dir: Path | None = None) -> TaskSpec:
    """Validate an already-parsed task document (the dict ``tomllib`` returns)."""
    _unknown(src, "", doc, _TOP_KEYS)
    task = doc.get("task", {})
    if not isinstance(task, dict):
        raise TaskFileError(_msg(src, "task", "expected a table"))
    _unknown(src, "task", task, _TASK_KEYS)
    name = task.get("name", Path(src).stem)
    engine = task.get("engine", "generic")
    if engine not in ENGINES:
        raise TaskFileError(_msg(src, "task.engine", f"unknown engine {engine!r} (use {' or '.join(map(repr, ENGINES))})"))

    # ---- analysis settings
    a = doc.get("analysis", {})
    if not isinstance(a, dict):
        raise TaskFileError(_msg(src, "analysis", "expected a table"))
    _unknown(src, "analysis", a, _ANALYSIS_KEYS)
    d = AnalysisSettings()
    kw = {}
    checks = {
        "window_s": dict(lo=0.0, lo_open=True), "stride_s": dict(lo=0.0), "max_rate": dict(lo=0.0, lo_open=True),
        "cond_max": dict(lo=1.0, lo_open=True), "passes": dict(lo=2, integer=True),
        "min_duration": dict(lo=0.0), "pool_margin_s": dict(lo=0.0), "lm_iterations": dict(lo=1, integer=True),
        "rh_ratio": dict(lo=0.0, lo_open=True, hi=1.0),
    }
    for k, c in checks.items():
        if k in a:
            v = _number(src, f"analysis.{k}", a[k], **c)
            kw[k] = int(v) if c.get("integer") else v
    if "grow_method" in a:
        from .hypotheses import GROW_METHODS

        if a["grow_method"] not in GROW_METHODS:
            raise TaskFileError(_msg(src, "analysis.grow_method", f"{a['grow_method']!r} is not one of {GROW_METHODS}"))
        kw["grow_method"] = a["grow_method"]
    settings = AnalysisSettings(**{**d.__dict__, **kw})

    # ---- states and models
    states_doc = doc.get("states")
    if not isinstance(states_doc, list) or len(states_doc) < 2:
        raise TaskFileError(_msg(src, "states", "expected at least two [[states]] tables"))
    states: list[StateSpec] = []
    for i, sd in enumerate(states_doc):
        key = f"states[{i}]"
        if not isinstance(sd, dict):
            raise TaskFileError(_msg(src, key, "expected a table"))
        _unknown(src, key, sd, _STATE_KEYS)
        sname = sd.get("name")
        if not isinstance(sname, str) or not sname:
            raise TaskFileError(_msg(src, f"{key}.name", "every state needs a name"))
        if sname in [s.name for s in states]:
            raise TaskFileError(_msg(src, f"{key}.name", f"state {sname!r} is declared twice"))
        ref = sd.get("model", "none")
        opts = sd.get("options", {})
        if not isinstance(opts, dict):
            raise TaskFileError(_msg(src, f"{key}.options", "expected a table of keyword arguments"))
        if ref in NO_MODEL:
            if "common" in sd or "per_window" in sd or opts:
                raise TaskFileError(_msg(src, key, f"state {sname!r} has no model: it takes no parameters or options"))
            states.append(StateSpec(name=sname, model_ref="none"))
            continue
        model = load_model(ref, base_dir, opts, src=src, key=f"{key}.model")
        params = tuple(model.params)
        per_window = sd.get("per_window", [])
        common = sd.get("common", [q for q in params if q not in per_window])
        for k2, lst in (("common", common), ("per_window", per_window)):
            if not isinstance(lst, list) or not all(isinstance(x, str) for x in lst):
                raise TaskFileError(_msg(src, f"{key}.{k2}", "expected a list of parameter names"))
            for x in lst:
                if x not in params:
                    raise TaskFileError(_msg(src, f"{key}.{k2}", f"{x!r} is not a parameter of {ref} (its parameters: {', '.join(params)})"))
        both = set(common) & set(per_window)
        if both:
            raise TaskFileError(_msg(src, key, f"parameter {sorted(both)[0]!r} is listed as both common and per_window"))
        missing = [q for q in params if q not in common and q not in per_window]
        if missing:
            raise TaskFileError(_msg(src, key, f"parameter {missing[0]!r} of {ref} is neither common nor per_window"))
        states.append(StateSpec(name=sname, model_ref=ref, model=model, common=tuple(common), per_window=tuple(per_window)))
    K = len(states)
    names = [s.name for s in states]
    index = {n: i for i, n in enumerate(names)}
    if all(s.model is None for s in states):
        raise TaskFileError(_msg(src, "states", "no state has a contact model"))
    # a parameter shared by name must be common (pooled) wherever it appears
    kinds: dict[str, str] = {}
    for s in states:
        for q in s.params:
            kd = "per_window" if q in s.per_window else "common"
            if kinds.setdefault(q, kd) != kd:
                raise TaskFileError(_msg(src, f"states.{s.name}", f"parameter {q!r} is common in one state and per_window in another"))
    if any(s.per_window for s in states):
        shared = [q for q in kinds if kinds[q] == "per_window" and sum(q in s.params for s in states) > 1]
        if shared:
            raise TaskFileError(_msg(src, "states", f"per_window parameter {shared[0]!r} is used by several states"))

    def state_index(key, v):
        if v not in index:
            raise TaskFileError(_msg(src, key, f"unknown state {v!r} (states: {', '.join(names)})"))
        return index[v]

    # ---- parameters (init guesses and bounds), defaults from the model classes
    init: dict[str, float] = {}
    bounds: dict[str, tuple[float, float]] = {}
    for s in states:
        if s.model is None:
            continue
        mi = getattr(s.model, "init", {}) or {}
        mb = getattr(s.model, "bounds", {}) or {}
        for q in s.params:
            if q in mi and q not in init:
                init[q] = _number(src, f"{s.model_ref}.init[{q!r}]", mi[q])
            if q in mb and q not in bounds:
                lo, hi = mb[q]
                bounds[q] = (float(lo), float(hi))
    pdoc = doc.get("parameters", {})
    if not isinstance(pdoc, dict):
        raise TaskFileError(_msg(src, "parameters", "expected a table of [parameters.<name>] tables"))
    all_params = [q for s in states for q in s.params]
    for q, pd in pdoc.items():
        key = f"parameters.{q}"
        if q not in all_params:
            raise TaskFileError(_msg(src, key, f"unknown parameter {q!r} (the models' parameters: {', '.join(dict.fromkeys(all_params))})"))
        if not isinstance(pd, dict):
            raise TaskFileError(_msg(src, key, "expected a table with init and/or bounds"))
        _unknown(src, key, pd, _PARAM_KEYS)
        if "init" in pd:
            init[q] = _number(src, f"{key}.init", pd["init"])
        if "bounds" in pd:
            b = pd["bounds"]
            if not isinstance(b, list) or len(b) != 2:
                raise TaskFileError(_msg(src, f"{key}.bounds", f"expected [lo, hi], got {b!r}"))
            lo, hi = (_number(src, f"{key}.bounds", x) for x in b)
            if not lo < hi:
                raise TaskFileError(_msg(src, f"{key}.bounds", f"lower bound {lo:g} is not below upper bound {hi:g}"))
            bounds[q] = (lo, hi)
    for q in dict.fromkeys(all_params):
        if q not in init:
            raise TaskFileError(_msg(src, f"parameters.{q}.init", f"no initial guess for {q!r} (give one in the model class or the task file)"))
        lo, hi = bounds.get(q, (-math.inf, math.inf))
        if not lo <= init[q] <= hi:
            raise TaskFileError(_msg(src, f"parameters.{q}.init", f"initial guess {init[q]:g} outside its bounds [{lo:g}, {hi:g}]"))

    # ---- HMM
    h = doc.get("hmm", {})
    if not isinstance(h, dict):
        raise TaskFileError(_msg(src, "hmm", "expected a table"))
    _unknown(src, "hmm", h, _HMM_KEYS)
    preset = h.get("preset", "flexible")
    if preset not in PRESETS:
        raise TaskFileError(_msg(src, "hmm.preset", f"unknown preset {preset!r} (use 'flexible' or 'rigid')"))
    allowed = np.ones((K, K), bool)
    forb = h.get("forbidden", [])
    if not isinstance(forb, list):
        raise TaskFileError(_msg(src, "hmm.forbidden", "expected a list of [from, to] state-name pairs"))
    for j, pair in enumerate(forb):
        key = f"hmm.forbidden[{j}]"
        if not isinstance(pair, list) or len(pair) != 2:
            raise TaskFileError(_msg(src, key, f"expected a [from, to] pair of state names, got {pair!r}"))
        a_, b_ = (state_index(key, x) for x in pair)
        if a_ == b_:
            raise TaskFileError(_msg(src, key, f"a state cannot be forbidden from staying in itself ({pair[0]!r})"))
        allowed[a_, b_] = False
    md = h.get("mean_duration", 2.0)
    if isinstance(md, list):
        if len(md) != K:
            raise TaskFileError(_msg(src, "hmm.mean_duration", f"expected one number or {K} (one per state), got {len(md)}"))
        mean_duration = np.array([_number(src, f"hmm.mean_duration[{i}]", x, lo=0.0, lo_open=True) for i, x in enumerate(md)])
    else:
        mean_duration = np.full(K, _number(src, "hmm.mean_duration", md, lo=0.0, lo_open=True))
    likely_share = _number(src, "hmm.likely_share", h.get("likely_share", 0.7), lo=0.0, hi=1.0)
    likely_next = np.full(K, -1)
    ln = h.get("likely_next", {})
    if not isinstance(ln, dict):
        raise TaskFileError(_msg(src, "hmm.likely_next", "expected a table {state = next_state}"))
    for k_, v_ in ln.items():
        i = state_index(f"hmm.likely_next.{k_}", k_)
        j = state_index(f"hmm.likely_next.{k_}", v_)
        if i == j or not allowed[i, j]:
            raise TaskFileError(_msg(src, f"hmm.likely_next.{k_}", f"transition {k_} -> {v_} is {'a self-transition' if i == j else 'forbidden'}"))
        likely_next[i] = j
    matrix = matrix_dt = None
    if "matrix" in h:
        m = h["matrix"]
        if not isinstance(m, list) or len(m) != K or not all(isinstance(r, list) and len(r) == K for r in m):
            raise TaskFileError(_msg(src, "hmm.matrix", f"expected {K} rows of {K} probabilities (states in file order)"))
        matrix = np.array([_prob_vector(src, f"hmm.matrix[{i}]", r, K) for i, r in enumerate(m)])
        sums = matrix.sum(axis=1)
        bad = np.flatnonzero(np.abs(sums - 1.0) > PROB_TOL)
        if bad.size:
            raise TaskFileError(_msg(src, f"hmm.matrix[{bad[0]}]", f"row of state {names[bad[0]]!r} sums to {sums[bad[0]]:.9g}, not 1 (tolerance {PROB_TOL:g})"))
        viol = np.argwhere(~allowed & (matrix > 0))
        if viol.size:
            i, j = viol[0]
            raise TaskFileError(_msg(src, f"hmm.matrix[{i}][{j}]", f"forbidden transition {names[i]} -> {names[j]} has probability {matrix[i, j]:g} (must be 0)"))
        if "matrix_dt" not in h:
            raise TaskFileError(_msg(src, "hmm.matrix_dt", "an explicit matrix needs matrix_dt: the step (s) its probabilities are for"))
        matrix_dt = _number(src, "hmm.matrix_dt", h["matrix_dt"], lo=0.0, lo_open=True)
        allowed = allowed & ((matrix > 0) | np.eye(K, dtype=bool))
    elif "matrix_dt" in h:
        raise TaskFileError(_msg(src, "hmm.matrix_dt", "given without hmm.matrix"))
    if matrix is None and preset == "rigid":
        miss = [names[i] for i in range(K) if likely_next[i] < 0]
        if miss:
            raise TaskFileError(_msg(src, "hmm.likely_next", f"the rigid preset needs a likely next state for every state; missing for {miss[0]!r}"))
    initial = None
    if "initial" in h:
        initial = _prob_vector(src, "hmm.initial", h["initial"], K)
        if abs(initial.sum() - 1.0) > PROB_TOL:
            raise TaskFileError(_msg(src, "hmm.initial", f"probabilities sum to {initial.sum():.9g}, not 1 (tolerance {PROB_TOL:g})"))

    spec = TaskSpec(
        path=src, name=str(name), engine=engine, description=str(task.get("description", "")),
        analysis=settings, states=states, allowed=allowed, preset=preset, mean_duration=mean_duration,
        likely_share=likely_share, likely_next=likely_next, matrix=matrix, matrix_dt=matrix_dt,
        initial=initial, init=init, bounds=bounds,
    )

    # ---- window long enough for every model's window fit
    n_win = 2 * window_half(settings.window_s, 1.0 / settings.max_rate) + 1  # the most: at max_rate
    for s in states:
        if s.model is None:
            continue
        P = len(s.params)
        m_res = int(getattr(s.model, "residuals_per_sample", 1))
        if n_win * m_res < P + 2:
            raise TaskFileError(_msg(
                src, "analysis.window_s",
                f"a {settings.window_s:g} s window holds at most {n_win} samples at max_rate {settings.max_rate:g} Hz, "
                f"too few to fit the {P} parameters of state {s.name!r} (needs at least {P + 2} residuals)",
            ))

    if engine == "peg_in_hole":
        refs = tuple(s.model_ref for s in states)
        if refs != PEG_IN_HOLE_MODELS:
            raise TaskFileError(_msg(src, "task.engine", f"the peg_in_hole engine runs exactly the states with models {list(PEG_IN_HOLE_MODELS)}, got {list(refs)}; use engine = 'generic'"))
        if matrix is not None or initial is not None:
            raise TaskFileError(_msg(src, "hmm.matrix" if matrix is not None else "hmm.initial", "the peg_in_hole engine builds its HMM from preset and mean_duration; use engine = 'generic' for an explicit matrix"))
        if not np.allclose(mean_duration, mean_duration[0]):
            raise TaskFileError(_msg(src, "hmm.mean_duration", "the peg_in_hole engine takes one mean duration for all states"))
        if likely_share != 0.7:
            raise TaskFileError(_msg(src, "hmm.likely_share", "the peg_in_hole engine's flexible preset uses 0.7; use engine = 'generic' for another share"))
        expect = np.ones((4, 4), bool)
        expect[1, 3] = False
        if not np.array_equal(allowed, expect) or list(likely_next) != [1, 2, 3, 0]:
            raise TaskFileError(_msg(src, "hmm", "the peg_in_hole engine has fixed transitions (never face -> inserted; likely free -> face -> tilted_entry -> inserted -> free)"))
    return spec
