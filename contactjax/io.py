"""Reading, validating and writing recorded trials (numpy only).

A *trial* is one recording of a held peg's tool pose. On disk it is an ``.npz``
archive with these keys (the public trial contract):

==============  =========  ==========================================================
key             shape      meaning
==============  =========  ==========================================================
``t``           (T,)       time stamps in seconds, strictly increasing; any rate from
                           about 25 Hz to 1 kHz
``position``    (T, 3)     metres: tool-frame origin expressed in the world frame
``quaternion``  (T, 4)     scalar-first ``(w, x, y, z)`` unit quaternion giving the
                           tool orientation (rotates tool-frame vectors into world)
``joints``      (T, J)     optional *instead of* the pose: joint variables (rad for
                           revolute joints), turned into the pose by a robot's forward
                           kinematics (``load_trial(path, robot=...)``, see
                           :mod:`contactjax.kinematics`); ignored when the pose is
                           present
``state``       (T,)       optional integer contact-state labels in ``1..4``
==============  =========  ==========================================================

Keys not listed above are ignored (and never read, so they may hold anything).
Ground-truth properties may sit beside a trial as ``<stem>.truth.json``
(``trials/a.npz`` -> ``trials/a.truth.json``); it must hold one JSON object and is
kept as a plain ``dict`` in :attr:`Trial.truth`.

Validation (:func:`make_trial`, also applied by :func:`load_trial`) refuses, with a
:class:`TrialError` naming the file (or ``"<array input>"``), the key and the problem:

* non-numeric arrays (object, string, complex, boolean, datetime);
* wrong shapes or lengths that disagree with ``t``;
* fewer than 2 samples;
* NaN/inf values (the first bad row is named);
* ``t`` not strictly increasing (first offending index named; equal neighbouring
  stamps are reported as duplicates);
* irregular sampling: a step larger than 5x the median step (the gap is named).
  Such trials are *refused, never resampled*: interpolating poses across a gap
  would invent contact data. Jitter within the tolerance is accepted as is
  (windows count samples and block averaging averages the stamps too);
* a median sampling rate outside 5 Hz .. 100 kHz: time stamps that are not in
  seconds (milliseconds, microseconds or sample indices) are refused;
* a quaternion row whose norm is further than ``1e-3`` from 1, including zero
  quaternions (rows within tolerance are normalised silently; the sign of a
  quaternion is never changed);
* positions whose median absolute value exceeds 50 m, or that span more than
  10 m along any axis (they look like millimetres);
* ``state`` values that are not integers in ``1..4``.

:func:`load_trial` also refuses empty, truncated or corrupt files, files that
are not ``.npz`` archives (plain ``.npy``, pickles, other zips, text), pickled
object arrays (files are read with ``allow_pickle=False``) and members whose
header promises more data than the archive holds (checked before any array is
allocated). Every failure is a :class:`TrialError`; no other exception type
escapes :func:`load_trial` or :func:`make_trial` for bad data.

Files are written atomically: data go to a temporary file in the destination
directory, which is flushed, fsync'ed and then moved over the destination with
:func:`os.replace`, so readers never see a half-written file.
"""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

__all__ = [
    "TrialError",
    "ResultError",
    "Trial",
    "make_trial",
    "check_trial",
    "load_trial",
    "joints_to_pose",
    "save_trial",
    "write_json_atomic",
    "read_json",
    "truth_path_for",
    "QUAT_NORM_TOL",
    "MAX_GAP_RATIO",
    "MAX_MEDIAN_ABS_POSITION_M",
    "MAX_POSITION_SPAN_M",
    "MIN_RATE_HZ",
    "MAX_RATE_HZ",
    "N_STATES",
]

#: Largest accepted ``|‖q‖ - 1|`` before a quaternion row is refused.
QUAT_NORM_TOL = 1e-3
_QUAT_TOL_TXT = "1e-3"
#: Largest accepted ``max(dt) / median(dt)``.
MAX_GAP_RATIO = 5.0
#: Largest accepted median ``|position|`` in metres (larger looks like millimetres).
MAX_MEDIAN_ABS_POSITION_M = 50.0
#: Largest accepted range (max - min) of any position coordinate, in metres.
MAX_POSITION_SPAN_M = 10.0
#: Accepted median sampling rates (Hz); outside, ``t`` is probably not in seconds.
MIN_RATE_HZ = 5.0
MAX_RATE_HZ = 1e5
#: Contact-state labels run ``1..N_STATES``.
N_STATES = 4

_ARRAY_INPUT = "<array input>"
_NUMERIC_KINDS = "iuf"  # signed int, unsigned int, float


class TrialError(ValueError):
    """Bad trial input (file or arrays).

    The message always names the source (file path or ``"<array input>"``), the
    key concerned where there is one, and the problem, e.g.
    ``trials/a.npz: key 'quaternion': row 17 has norm 0.52 (expected 1 within 1e-3)``.
    """


class ResultError(ValueError):
    """Bad JSON result/property file read with :func:`read_json`.

    The message names the file and the problem.
    """


def _msg(source: str, key: str | None, problem: str) -> str:
    if key is None:
        return f"{source}: {problem}"
    return f"{source}: key '{key}': {problem}"


def _fmt(x: float) -> str:
    """Compact, readable number for messages."""
    return f"{float(x):.6g}"


# --------------------------------------------------------------------------- Trial


@dataclass(frozen=True, eq=False)
class Trial:
    """One validated recording of tool poses.

    Build with :func:`make_trial` or :func:`load_trial` (they validate and
    normalise); constructing ``Trial(...)`` directly performs no checks. The
    arrays are read-only copies. Equality is identity (``eq=False``) because
    array fields have no single truth value; compare fields with numpy.

    Attributes:
        t: ``(T,)`` float64, seconds, strictly increasing.
        position: ``(T, 3)`` float64, metres, tool-frame origin in the world frame.
        quaternion: ``(T, 4)`` float64, scalar-first ``(w, x, y, z)`` unit
            quaternions (tool -> world), normalised row by row.
        state: ``(T,)`` int64 contact-state labels in ``1..4``, or ``None``.
        name: short name (file stem for loaded trials).
        source: where the trial came from (file path as ``str``) or ``None``.
        truth: ground-truth properties from ``<stem>.truth.json`` or ``None``.
    """

    t: np.ndarray
    position: np.ndarray
    quaternion: np.ndarray
    state: np.ndarray | None = None
    name: str = "trial"
    source: str | None = None
    truth: dict | None = None

    @property
    def n_samples(self) -> int:
        """Number of samples ``T``."""
        return int(self.t.shape[0])

    @property
    def duration(self) -> float:
        """``t[-1] - t[0]`` in seconds."""
        return float(self.t[-1] - self.t[0])

    @property
    def rate(self) -> float:
        """Median sampling rate in Hz (``1 / median(diff(t))``)."""
        return float(1.0 / np.median(np.diff(self.t)))

    def __repr__(self) -> str:
        return (
            f"Trial(name={self.name!r}, n_samples={self.n_samples}, "
            f"duration={self.duration:.4g} s, rate={self.rate:.4g} Hz, "
            f"state={'yes' if self.state is not None else 'no'}, "
            f"truth={'yes' if self.truth is not None else 'no'}, source={self.source!r})"
        )


# ---------------------------------------------------------------------- validation


def _as_numeric(value: Any, key: str, src: str) -> np.ndarray:
    try:
        arr = np.asarray(value)
    except Exception as exc:  # ragged nested lists etc.
        raise TrialError(_msg(src, key, f"cannot be converted to an array ({exc})")) from None
    if arr.dtype.kind not in _NUMERIC_KINDS:
        what = {
            "O": "object array",
            "U": "string array",
            "S": "bytes array",
            "c": "complex array",
            "b": "boolean array",
            "M": "datetime array",
            "m": "timedelta array",
            "V": "structured/void array",
        }.get(arr.dtype.kind, "non-numeric array")
        raise TrialError(
            _msg(src, key, f"has dtype {arr.dtype} ({what}); expected real numbers (int or float)")
        )
    return arr


def _check_shape(arr: np.ndarray, key: str, src: str, n: int, width: int | None) -> None:
    if width is None:
        if arr.ndim != 1:
            raise TrialError(_msg(src, key, f"expected shape (T,), got {arr.shape}"))
        if arr.shape[0] != n:
            raise TrialError(
                _msg(src, key, f"has {arr.shape[0]} samples but 't' has {n} (shape {arr.shape})")
            )
    else:
        if arr.ndim != 2 or arr.shape[1] != width:
            raise TrialError(_msg(src, key, f"expected shape (T, {width}), got {arr.shape}"))
        if arr.shape[0] != n:
            raise TrialError(
                _msg(src, key, f"has {arr.shape[0]} rows but 't' has {n} samples "
                     f"(shape {arr.shape})")
            )


def _check_finite(arr: np.ndarray, key: str, src: str) -> None:
    ok = np.isfinite(arr)
    if arr.ndim == 2:
        ok = ok.all(axis=1)
    if not ok.all():
        i = int(np.flatnonzero(~ok)[0])
        n_bad = int((~ok).sum())
        row = arr[i].tolist() if arr.ndim == 2 else float(arr[i])
        raise TrialError(
            _msg(src, key, f"row {i} is not finite ({row}); {n_bad} non-finite row(s) in total")
        )


def make_trial(
    t: Any,
    position: Any,
    quaternion: Any,
    state: Any = None,
    *,
    name: str = "trial",
    source: str | None = None,
    truth: dict | None = None,
) -> Trial:
    """Validate in-memory arrays and return a :class:`Trial`.

    Args:
        t: ``(T,)`` seconds, strictly increasing, ``T >= 2``, with no step larger
            than 5x the median step.
        position: ``(T, 3)`` metres, tool-frame origin in the world frame.
        quaternion: ``(T, 4)`` scalar-first ``(w, x, y, z)``; rows with norm within
            ``1e-3`` of 1 are normalised, others are refused.
        state: optional ``(T,)`` integer-valued labels in ``1..4``.
        name: trial name.
        source: origin used in error messages (``"<array input>"`` when ``None``)
            and stored on the trial.
        truth: optional dict of ground-truth properties.

    Returns:
        A :class:`Trial` with float64 ``t``/``position``/``quaternion`` and int64
        ``state`` (read-only copies).

    Raises:
        TrialError: for any invalid input; the message names the source, key and
            problem.
    """
    src = source if source is not None else _ARRAY_INPUT

    t_arr = _as_numeric(t, "t", src)
    p_arr = _as_numeric(position, "position", src)
    q_arr = _as_numeric(quaternion, "quaternion", src)
    s_arr = None if state is None else _as_numeric(state, "state", src)

    if t_arr.ndim != 1:
        raise TrialError(_msg(src, "t", f"expected shape (T,), got {t_arr.shape}"))
    n = int(t_arr.shape[0])
    if n < 2:
        raise TrialError(
            _msg(src, "t", f"has {n} sample(s); a trial needs at least 2 samples")
        )
    _check_shape(p_arr, "position", src, n, 3)
    _check_shape(q_arr, "quaternion", src, n, 4)
    if s_arr is not None:
        _check_shape(s_arr, "state", src, n, None)

    t_arr = t_arr.astype(np.float64)
    p_arr = p_arr.astype(np.float64)
    q_arr = q_arr.astype(np.float64)

    _check_finite(t_arr, "t", src)
    _check_finite(p_arr, "position", src)
    _check_finite(q_arr, "quaternion", src)

    # --- time stamps: strictly increasing, no large gaps
    with np.errstate(over="ignore", invalid="ignore"):
        dt = np.diff(t_arr)
    if not np.all(np.isfinite(dt)):
        i = int(np.flatnonzero(~np.isfinite(dt))[0]) + 1
        raise TrialError(
            _msg(src, "t", f"step t[{i}] - t[{i - 1}] overflows ({_fmt(t_arr[i])} - "
                 f"{_fmt(t_arr[i - 1])} s); time stamps must be seconds")
        )
    bad = np.flatnonzero(dt <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        if dt[i - 1] == 0:
            problem = (
                f"duplicated time stamp at index {i}: t[{i}] == t[{i - 1}] == {_fmt(t_arr[i])} s "
                f"(t must be strictly increasing; {bad.size} non-increasing step(s) in total)"
            )
        else:
            problem = (
                f"not strictly increasing at index {i}: t[{i}] = {_fmt(t_arr[i])} s < "
                f"t[{i - 1}] = {_fmt(t_arr[i - 1])} s ({bad.size} non-increasing step(s) in total)"
            )
        raise TrialError(_msg(src, "t", problem))
    med = float(np.median(dt))
    rate = 1.0 / med
    if not MIN_RATE_HZ <= rate <= MAX_RATE_HZ:
        hint = (
            "time stamps look like milliseconds, microseconds or sample indices"
            if rate < MIN_RATE_HZ
            else "time stamps look like minutes or hours"
        )
        raise TrialError(
            _msg(src, "t", f"median sampling rate is {rate:.3g} Hz (median step {_fmt(med)} s), "
                 f"outside {MIN_RATE_HZ:g} Hz .. {MAX_RATE_HZ:g} Hz: {hint}; t must be in "
                 f"seconds")
        )
    j = int(np.argmax(dt))
    ratio = float(dt[j]) / med
    if ratio > MAX_GAP_RATIO:
        raise TrialError(
            _msg(
                src,
                "t",
                f"irregular sampling: gap of {_fmt(dt[j])} s between t[{j}] = {_fmt(t_arr[j])} s "
                f"and t[{j + 1}] = {_fmt(t_arr[j + 1])} s is {ratio:.3g}x the median step "
                f"{_fmt(med)} s (limit {MAX_GAP_RATIO:g}x); split the trial at the gap or "
                f"resample it (no resampling is done on load)",
            )
        )

    # --- quaternions: unit within tolerance, then normalise
    with np.errstate(over="ignore"):  # huge rows give norm inf, refused below
        norms = np.linalg.norm(q_arr, axis=1)
    off = np.abs(norms - 1.0) > QUAT_NORM_TOL
    if off.any():
        i = int(np.flatnonzero(off)[0])
        n_bad = int(off.sum())
        if norms[i] == 0.0:
            problem = f"row {i} is a zero quaternion (norm 0, expected 1 within {_QUAT_TOL_TXT})"
        else:
            problem = (
                f"row {i} has norm {norms[i]:.3g} (expected 1 within {_QUAT_TOL_TXT})"
            )
        raise TrialError(
            _msg(src, "quaternion", f"{problem}; {n_bad} row(s) out of tolerance")
        )
    # Rows already unit to rounding precision are kept bit-exact, so that
    # save_trial -> load_trial round trips exactly (normalising is idempotent).
    scale = np.where(np.abs(norms - 1.0) <= 8 * np.finfo(np.float64).eps, 1.0, norms)
    q_arr = q_arr / scale[:, None]

    # --- positions in metres
    med_abs = float(np.median(np.abs(p_arr)))
    if med_abs > MAX_MEDIAN_ABS_POSITION_M:
        raise TrialError(
            _msg(
                src,
                "position",
                f"median |value| is {_fmt(med_abs)} m (limit {MAX_MEDIAN_ABS_POSITION_M:g} m): "
                f"positions look like millimetres; positions must be in metres "
                f"(divide by 1000)",
            )
        )
    with np.errstate(over="ignore", invalid="ignore"):
        span = np.ptp(p_arr, axis=0)
    axis = int(np.argmax(span))
    if span[axis] > MAX_POSITION_SPAN_M:
        raise TrialError(
            _msg(
                src,
                "position",
                f"coordinate {'xyz'[axis]} spans {_fmt(span[axis])} m (limit "
                f"{MAX_POSITION_SPAN_M:g} m): positions look like millimetres; positions "
                f"must be in metres (divide by 1000)",
            )
        )

    # --- state labels
    s_out = None
    if s_arr is not None:
        if s_arr.dtype.kind == "f":
            _check_finite(s_arr, "state", src)
            frac = s_arr != np.round(s_arr)
            if frac.any():
                i = int(np.flatnonzero(frac)[0])
                raise TrialError(
                    _msg(src, "state", f"row {i} is {_fmt(s_arr[i])}, not an integer label "
                         f"(expected 1..{N_STATES})")
                )
        out_of_range = (s_arr < 1) | (s_arr > N_STATES)
        if out_of_range.any():
            i = int(np.flatnonzero(out_of_range)[0])
            v = s_arr[i]
            v_txt = str(int(v)) if s_arr.dtype.kind in "iu" else _fmt(v)
            raise TrialError(
                _msg(src, "state", f"row {i} is {v_txt}, outside the labels 1..{N_STATES} "
                     f"({int(out_of_range.sum())} row(s) out of range)")
            )
        s_out = s_arr.astype(np.int64)

    if truth is not None and not isinstance(truth, dict):
        raise TrialError(
            _msg(src, "truth", f"expected a dict of properties, got {type(truth).__name__}")
        )

    def _frozen(a: np.ndarray) -> np.ndarray:
        a = np.array(a, copy=True, order="C")
        a.setflags(write=False)
        return a

    return Trial(
        t=_frozen(t_arr),
        position=_frozen(p_arr),
        quaternion=_frozen(q_arr),
        state=None if s_out is None else _frozen(s_out),
        name=str(name),
        source=source,
        truth=truth,
    )


def check_trial(trial: Any) -> Trial:
    """Validate a :class:`Trial` (e.g. one constructed directly, which skips checks).

    Returns a validated copy (the same data, quaternions normalised); raises :class:`TrialError` naming the
    trial's source, the key and the problem, or ``TypeError`` if ``trial`` is not
    a :class:`Trial`.
    """
    if not isinstance(trial, Trial):
        raise TypeError(f"expected a contactjax Trial, got {type(trial).__name__}")
    return make_trial(
        trial.t,
        trial.position,
        trial.quaternion,
        trial.state,
        name=trial.name,
        source=trial.source,
        truth=trial.truth,
    )


# ---------------------------------------------------------------------- JSON files


def _read_json(path: str | os.PathLike, error: Callable[[str], Exception]) -> dict:
    p = Path(path)
    if not p.exists():
        raise error(f"{p}: file not found")
    if p.is_dir():
        raise error(f"{p}: is a directory, expected a JSON file")
    try:
        text = p.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise error(f"{p}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except OSError as exc:
        raise error(f"{p}: cannot be read ({exc.strerror or exc})") from None
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise error(
            f"{p}: invalid JSON at line {exc.lineno} column {exc.colno}: {exc.msg}"
        ) from None
    if not isinstance(obj, dict):
        raise error(f"{p}: expected a JSON object at the top level, got {type(obj).__name__}")
    return obj


def read_json(path: str | os.PathLike) -> dict:
    """Read a JSON file holding one object and return it as a ``dict``.

    Raises:
        ResultError: file missing/unreadable, invalid JSON (line and column named)
            or a top-level value that is not an object; the message names the file.
    """
    return _read_json(path, ResultError)


#: JSON scalars the encoders write as they are (exact types: numpy scalars are not among them)
_PLAIN_SCALARS = frozenset({int, float, bool, str, type(None)})
_NUMBERS = frozenset({int, float, bool, type(None)})


def dumps_indent1(obj: Any) -> str:
    """``json.dumps(obj, indent=1, default=...)``, character for character, but fast on long
    lists of numbers.

    With ``indent`` set, the standard library encodes in pure Python, one call per
    element: ~20 ms for a 60 s result file with its per-sample diagnostics.
    Here a list of plain numbers (``int``, ``float``, ``bool``, ``None``) goes through
    the C encoder in one call and is laid out one element a line as ``indent=1`` does;
    dicts with string keys are laid out here; anything else (numpy values, non-string
    keys, nested lists) is encoded by ``json.dumps(..., indent=1)`` itself, shifted to
    its depth. NaN and infinities are written as ``json.dumps`` writes them.
    """
    parts: list[str] = []
    _encode_indent1(obj, 0, parts)
    return "".join(parts)


def _encode_indent1(obj: Any, level: int, parts: list[str]) -> None:
    t = type(obj)
    if t is dict and obj and all(type(k) is str for k in obj):
        inner = "\n" + " " * (level + 1)
        sep = "{" + inner
        for k, v in obj.items():
            parts.append(sep + json.dumps(k) + ": ")
            _encode_indent1(v, level + 1, parts)
            sep = "," + inner
        parts.append("\n" + " " * level + "}")
    elif t in (list, tuple) and obj and all(type(v) in _NUMBERS for v in obj):
        inner = "\n" + " " * (level + 1)
        # numbers hold no commas: the compact encoding splits into its elements
        body = json.dumps(list(obj), separators=(",", ":"))[1:-1]
        parts.append("[" + inner + ("," + inner).join(body.split(",")) + "\n" + " " * level + "]")
    else:
        # JSON text has no raw newlines inside strings: every one is layout, shifted here
        text = json.dumps(obj, indent=1, default=_json_default)
        parts.append(text.replace("\n", "\n" + " " * level) if level else text)


def _to_jsonable(obj: Any) -> Any:
    """Recursively convert numpy (and array-like) values to plain JSON types."""
    if isinstance(obj, dict):
        return {_json_key(k): _to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        # plain scalars (most of a result's per-sample lists) need no call each
        return [v if type(v) in _PLAIN_SCALARS else _to_jsonable(v) for v in obj]
    if isinstance(obj, (np.ndarray, np.generic)):
        return obj.tolist()
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    return obj


def _json_key(k: Any) -> Any:
    if isinstance(k, np.generic):
        return k.item()
    return k


def _json_default(obj: Any) -> Any:
    """``json.dump`` hook: numpy scalars/arrays (and anything with ``__array__``)."""
    if isinstance(obj, (np.ndarray, np.generic)):
        return obj.tolist()
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if hasattr(obj, "__array__"):  # e.g. jax arrays, without importing jax
        return np.asarray(obj).tolist()
    raise TypeError(f"Object of type {type(obj).__name__} is not JSON serializable")


def _fsync_dir(directory: Path) -> None:
    if os.name != "posix":
        return
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _atomic_write(path: Path, write: Callable[[Any], None], mode: str) -> None:
    """Write via ``write(fileobj)`` to a temp file beside ``path``, fsync, replace."""
    directory = path.parent if str(path.parent) else Path(".")
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=f".{path.name}.", suffix=".tmp")
    try:
        kwargs = {"encoding": "utf-8", "newline": "\n"} if "b" not in mode else {}
        with os.fdopen(fd, mode, **kwargs) as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    _fsync_dir(directory)


def write_json_atomic(path: str | os.PathLike, obj: Any) -> None:
    """Write ``obj`` as JSON (``indent=1``) to ``path`` atomically.

    numpy scalars and arrays (and other array-likes such as jax arrays) are
    converted to plain numbers/lists. The data go to a temporary file in the
    same directory, which is fsync'ed and then moved over ``path`` with
    :func:`os.replace`; on failure ``path`` is left untouched and the temporary
    file removed.
    """
    p = Path(path)
    data = _to_jsonable(obj)

    text = dumps_indent1(data) + "\n"

    def _write(fh: Any) -> None:
        fh.write(text)

    _atomic_write(p, _write, "w")


# ---------------------------------------------------------------------- npz files


def truth_path_for(path: str | os.PathLike) -> Path:
    """Path of the ground-truth JSON beside a trial: ``a/b.npz`` -> ``a/b.truth.json``."""
    p = Path(path)
    return p.with_name(p.stem + ".truth.json")


_REQUIRED = ("t", "position", "quaternion")


def _np_load_closing(p: Path) -> tuple[Any, Any]:
    """``np.load`` (``allow_pickle=False``) on a handle we own: closed if loading fails
    (numpy leaks its own handle when the zip directory is unreadable)."""
    fh = open(p, "rb")
    try:
        return np.load(fh, allow_pickle=False), fh
    except BaseException:
        fh.close()
        raise


def _check_member_header(data: Any, key: str, src: str) -> None:
    """Refuse an npz member whose ``.npy`` header is unreadable, holds objects, or
    promises more bytes than the member has -- before numpy allocates the array
    (a corrupt or hostile header could otherwise ask for terabytes)."""
    zf = getattr(data, "zip", None)
    name = f"{key}.npy"
    if zf is None or name not in zf.namelist():
        return  # not a .npy member: numpy returns raw bytes, refused as a bytes array
    size = zf.getinfo(name).file_size
    with zf.open(name) as fh:
        version = np.lib.format.read_magic(fh)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
        else:
            shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
        header_len = fh.tell()
    if dtype.hasobject:
        raise TrialError(
            _msg(src, key, "holds a pickled object array, which is refused for safety; "
                 "save plain numeric arrays")
        )
    need = int(np.prod(shape, dtype=object)) * dtype.itemsize
    have = size - header_len
    if need > have:
        raise TrialError(
            _msg(src, key, f"corrupt or truncated data: header promises shape {shape} "
                 f"{dtype} ({need} bytes) but the member holds {have} bytes")
        )


def joints_to_pose(t: Any, joints: Any, robot: Any, source: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Tool poses of a joint-angle trial through the robot's forward kinematics.

    Args:
        t: ``(T,)`` time stamps (only their count is used here).
        joints: ``(T, J)`` joint variables (rad for revolute, m for prismatic joints).
        robot: a :class:`contactjax.kinematics.Chain`, a robot TOML path or a
            built-in name (``"phantom"``).
        source: origin named in error messages.

    Returns:
        ``(position (T, 3) m, quaternion (T, 4))`` as float64 numpy arrays.

    Raises:
        TrialError: non-numeric, wrong-shaped or non-finite joints, or a joint
            count that differs from the robot's (key ``'joints'``).
        contactjax.kinematics.RobotError: an invalid robot file.
    """
    from .kinematics import poses_from_joints, resolve_robot

    src = source if source is not None else _ARRAY_INPUT
    chain = resolve_robot(robot)
    t_arr = _as_numeric(t, "t", src)
    q_arr = _as_numeric(joints, "joints", src)
    if t_arr.ndim != 1:
        raise TrialError(_msg(src, "t", f"expected shape (T,), got {t_arr.shape}"))
    n = int(t_arr.shape[0])
    if q_arr.ndim != 2:
        raise TrialError(_msg(src, "joints", f"expected shape (T, J), got {q_arr.shape}"))
    if q_arr.shape[0] != n:
        raise TrialError(
            _msg(src, "joints", f"has {q_arr.shape[0]} rows but 't' has {n} samples "
                 f"(shape {q_arr.shape})")
        )
    if q_arr.shape[1] != chain.n_joints:
        raise TrialError(
            _msg(src, "joints", f"has {q_arr.shape[1]} joint column(s) but robot "
                 f"'{chain.name}' has {chain.n_joints} joints")
        )
    q_arr = q_arr.astype(np.float64)
    _check_finite(q_arr, "joints", src)
    return poses_from_joints(chain, q_arr)


def load_trial(path: str | os.PathLike, robot: Any = None) -> Trial:
    """Load and validate a trial ``.npz`` (see the module docstring for the contract).

    Reads ``<stem>.truth.json`` beside the file when present. The returned trial
    has ``name`` = file stem and ``source`` = ``str(path)``. Unknown keys are
    ignored. Trials holding ``joints`` but no pose are turned into poses by the
    forward kinematics of ``robot`` (a :class:`contactjax.kinematics.Chain`, a
    robot TOML path or ``"phantom"``); without ``robot`` they are refused.

    Raises:
        TrialError: missing file, not an npz archive, truncated/corrupt archive,
            pickled object arrays, missing keys, invalid arrays (see
            :func:`make_trial`) or an invalid truth JSON; the message names the
            file, the key (where there is one) and the problem.
    """
    p = Path(path)
    src = str(path)
    if not p.exists():
        raise TrialError(_msg(src, None, "file not found"))
    if p.is_dir():
        raise TrialError(_msg(src, None, "is a directory, expected an .npz trial file"))

    try:
        with open(p, "rb") as fh:
            magic = fh.read(6)
    except OSError as exc:
        raise TrialError(_msg(src, None, f"cannot be read ({exc.strerror or exc})")) from None
    if not magic:
        raise TrialError(_msg(src, None, "file is empty, expected an .npz trial archive"))
    if magic.startswith(b"\x93NUMPY"):
        raise TrialError(
            _msg(src, None, "is a single .npy array, expected an .npz archive with keys "
                 "'t', 'position', 'quaternion'")
        )
    if not magic.startswith(b"PK"):
        raise TrialError(
            _msg(src, None, f"not an .npz archive (not a zip file; starts with {magic[:4]!r}); "
                 "expected an .npz with keys 't', 'position', 'quaternion'")
        )

    try:
        data, fh = _np_load_closing(p)
    except ValueError as exc:
        raise TrialError(_msg(src, None, f"not a valid .npz archive ({exc})")) from None
    except zipfile.BadZipFile as exc:
        raise TrialError(
            _msg(src, None, f"corrupt or truncated .npz archive ({exc})")
        ) from None
    except EOFError:
        raise TrialError(_msg(src, None, "file is empty or truncated")) from None
    except OSError as exc:
        raise TrialError(
            _msg(src, None, f"cannot be read ({exc.strerror or exc})")
        ) from None
    except Exception as exc:  # anything else numpy/zipfile may raise
        raise TrialError(
            _msg(src, None, f"cannot be read as .npz ({type(exc).__name__}: {exc})")
        ) from None

    if not hasattr(data, "files"):  # pragma: no cover  (magic check makes this unlikely)
        raise TrialError(_msg(src, None, "expected an .npz archive of named arrays"))

    arrays: dict[str, np.ndarray] = {}
    wanted: tuple[str, ...] = (*_REQUIRED, "state")
    with fh, data:
        keys = list(data.files)
        missing = [k for k in _REQUIRED if k not in keys]
        has_pose = "position" in keys or "quaternion" in keys
        if missing and "joints" in keys and "t" in keys and not has_pose:
            if robot is None:
                raise TrialError(
                    _msg(src, "joints", "joint-angle trial (no 'position'/'quaternion'): forward "
                         "kinematics needs a robot model; pass robot= (a robot TOML file, "
                         "'phantom' or a kinematics.Chain), or --robot FILE|phantom on the "
                         "command line")
                )
            wanted, missing = ("t", "joints", "state"), []
        if missing:
            listed = ", ".join(f"'{k}'" for k in missing)
            present = ", ".join(f"'{k}'" for k in keys) or "none"
            raise TrialError(
                _msg(src, missing[0], f"missing (required key(s) {listed} not found; "
                     f"keys present: {present})")
            )
        for k in wanted:
            if k not in keys:
                continue
            try:
                _check_member_header(data, k, src)
                arrays[k] = data[k]
            except TrialError:
                raise
            except ValueError as exc:
                if "pickle" in str(exc).lower() or "object" in str(exc).lower():
                    problem = ("holds a pickled object array, which is refused for safety; "
                               "save plain numeric arrays")
                else:
                    problem = f"cannot be read ({exc})"
                raise TrialError(_msg(src, k, problem)) from None
            except Exception as exc:  # truncated member, bad CRC, zlib errors, ...
                raise TrialError(
                    _msg(src, k, f"corrupt or truncated data ({type(exc).__name__}: {exc})")
                ) from None

    truth = None
    tp = truth_path_for(p)
    if tp.exists():
        def _terr(message: str) -> TrialError:
            return TrialError(f"{message} (truth file of {src}, key 'truth')")

        truth = _read_json(tp, _terr)

    if "joints" in arrays:
        arrays["position"], arrays["quaternion"] = joints_to_pose(
            arrays["t"], arrays["joints"], robot, src
        )
    return make_trial(
        arrays["t"],
        arrays["position"],
        arrays["quaternion"],
        arrays.get("state"),
        name=p.stem,
        source=src,
        truth=truth,
    )


def save_trial(path: str | os.PathLike, trial: Trial) -> None:
    """Write ``trial`` to ``path`` following the npz contract, atomically.

    Writes keys ``t``, ``position``, ``quaternion`` (and ``state`` when set) to
    exactly ``path`` (no suffix is added; use ``.npz``). When ``trial.truth`` is
    set, it is written to ``<stem>.truth.json`` beside it (also atomically). An
    existing truth file is left in place when ``trial.truth`` is ``None``.
    """
    p = Path(path)
    arrays = {
        "t": np.asarray(trial.t, dtype=np.float64),
        "position": np.asarray(trial.position, dtype=np.float64),
        "quaternion": np.asarray(trial.quaternion, dtype=np.float64),
    }
    if trial.state is not None:
        arrays["state"] = np.asarray(trial.state, dtype=np.int64)

    def _write(fh: Any) -> None:
        np.savez(fh, **arrays)

    _atomic_write(p, _write, "wb")
    if trial.truth is not None:
        write_json_atomic(truth_path_for(p), trial.truth)
