"""CSV trials: a header row, then one row per sample (stdlib :mod:`csv` + numpy).

Default columns (names in the header, any order, extra columns ignored):

* pose trials: ``t, x, y, z, qw, qx, qy, qz`` (seconds, metres, scalar-first
  quaternion), or
* joint-angle trials: ``t, q1, ..., qJ`` (rad for revolute joints), turned into
  poses by a robot's forward kinematics (``robot=``);
* optional ``state`` (labels 1..4).

A file with both pose and joint columns is read as a pose trial (as in NPZ).
Lines before the header that start with ``#`` and blank lines are skipped.

``columns`` renames: a mapping from the names above to the file's names, plus
group keys ``position`` (3 names: x, y, z), ``quaternion`` (4 names, listed in
``quat_order``) and ``joints`` (J names, joint 1 first). ``quat_order="xyzw"``
means the ``quaternion`` group lists a scalar-last quaternion; columns named
``qw/qx/qy/qz`` are found by name whatever their order. ``units="mm"`` divides
positions by 1000.
"""

from __future__ import annotations

import csv
import io as _stdio
import os
import re
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from ..io import Trial, TrialError, joints_to_pose, make_trial
from ._common import ReaderError, read_truth

__all__ = ["read_csv", "parse_columns", "COLUMN_KEYS"]

_POSE = ("x", "y", "z", "qw", "qx", "qy", "qz")
_QUAT_ORDERS = {"wxyz": ("qw", "qx", "qy", "qz"), "xyzw": ("qx", "qy", "qz", "qw")}
_UNITS = {"m": 1.0, "mm": 1000.0}  # divisor to metres
_JOINT_RE = re.compile(r"^q([1-9][0-9]*)$")
#: Keys accepted in ``columns`` (besides ``q1``, ``q2``, ...).
COLUMN_KEYS = ("t", *_POSE, "state", "position", "quaternion", "joints")


def parse_columns(text: str) -> dict[str, str | list[str]]:
    """Parse the command-line form ``"t=time,position=px,py,pz,state=label"``.

    Entries are ``key=name``; a comma-separated item without ``=`` continues the
    list of the previous key (for the ``position``, ``quaternion`` and ``joints``
    groups).

    Raises:
        ReaderError: empty text, or a name before the first ``key=``.
    """
    out: dict[str, str | list[str]] = {}
    last: str | None = None
    for item in (x.strip() for x in text.split(",")):
        if not item:
            continue
        if "=" in item:
            key, value = (s.strip() for s in item.split("=", 1))
            if not key or not value:
                raise ReaderError(f"--columns: entry {item!r} must be KEY=NAME")
            out[key] = value
            last = key
        elif last is None:
            raise ReaderError(f"--columns: {item!r} comes before any KEY=NAME entry")
        else:
            prev = out[last]
            out[last] = (prev if isinstance(prev, list) else [prev]) + [item]
    if not out:
        raise ReaderError("--columns: no KEY=NAME entries given")
    return out


def _names(value: Any, key: str, n: int | None) -> list[str]:
    names = [value] if isinstance(value, str) else list(value)
    if not names or not all(isinstance(x, str) and x for x in names):
        raise ReaderError(f"columns: key '{key}': expected column name(s), got {value!r}")
    if n is not None and len(names) != n:
        raise ReaderError(f"columns: key '{key}': expected {n} column names, got {len(names)} ({names})")
    return names


def _resolve(
    columns: Mapping[str, Any] | None, quat_order: str
) -> tuple[dict[str, str], dict[str, bool], list[str] | None]:
    """Canonical key -> file column name, which were given explicitly, explicit joints."""
    names = {k: k for k in ("t", *_POSE, "state")}
    explicit = dict.fromkeys(names, False)
    joints: list[str] | None = None
    singles: dict[int, str] = {}
    for key, value in (columns or {}).items():
        m = _JOINT_RE.match(key)
        if key == "position":
            for k, v in zip(("x", "y", "z"), _names(value, key, 3)):
                names[k], explicit[k] = v, True
        elif key == "quaternion":
            for k, v in zip(_QUAT_ORDERS[quat_order], _names(value, key, 4)):
                names[k], explicit[k] = v, True
        elif key == "joints":
            joints = _names(value, key, None)
        elif m:
            singles[int(m.group(1))] = _names(value, key, 1)[0]
        elif key in names:
            names[key], explicit[key] = _names(value, key, 1)[0], True
        else:
            raise ReaderError(
                f"columns: unknown key {key!r} (allowed: {', '.join(COLUMN_KEYS)}, q1, q2, ...)"
            )
    if singles:
        if joints is not None:
            raise ReaderError("columns: give either 'joints' or 'q1', 'q2', ... keys, not both")
        if sorted(singles) != list(range(1, len(singles) + 1)):
            raise ReaderError(f"columns: joint keys must be q1..qJ without gaps, got "
                              f"{', '.join(f'q{i}' for i in sorted(singles))}")
        joints = [singles[i] for i in sorted(singles)]
    return names, explicit, joints


def _read_rows(path: Path, src: str, delimiter: str) -> tuple[list[str], list[tuple[int, list[str]]]]:
    if not path.exists():
        raise ReaderError(f"{src}: file not found")
    if path.is_dir():
        raise ReaderError(f"{src}: is a directory, expected a CSV file")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ReaderError(f"{src}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except OSError as exc:
        raise ReaderError(f"{src}: cannot be read ({exc.strerror or exc})") from None
    if not text.strip():
        raise ReaderError(f"{src}: file is empty, expected a header row and data rows")
    reader = csv.reader(_stdio.StringIO(text, newline=""), delimiter=delimiter)
    header: list[str] | None = None
    rows: list[tuple[int, list[str]]] = []
    try:
        for row in reader:
            line = reader.line_num
            if not row or all(not c.strip() for c in row):
                continue
            if header is None:
                if row[0].lstrip().startswith("#"):
                    continue
                header = [c.strip() for c in row]
                continue
            rows.append((line, row))
    except csv.Error as exc:
        raise ReaderError(f"{src}: line {reader.line_num}: malformed CSV ({exc})") from None
    if header is None:
        raise ReaderError(f"{src}: no header row found (only comments)")
    dupes = sorted({h for h in header if header.count(h) > 1})
    if dupes:
        raise ReaderError(f"{src}: column '{dupes[0]}': appears more than once in the header")
    if not rows:
        raise ReaderError(f"{src}: has a header ({', '.join(header)}) but no data rows")
    return header, rows


def _column(src: str, header: list[str], rows: list[tuple[int, list[str]]], name: str) -> np.ndarray:
    j = header.index(name)
    out = np.empty(len(rows), dtype=np.float64)
    for i, (line, row) in enumerate(rows):
        if j >= len(row):
            raise ReaderError(
                f"{src}: column '{name}': line {line}: missing cell (row has {len(row)} "
                f"field(s), header has {len(header)})"
            )
        cell = row[j].strip()
        if not cell:
            raise ReaderError(f"{src}: column '{name}': line {line}: empty cell, expected a number")
        try:
            out[i] = float(cell)
        except ValueError:
            raise ReaderError(
                f"{src}: column '{name}': line {line}: non-numeric value {cell!r}"
            ) from None
    return out


def read_csv(
    path: str | os.PathLike,
    *,
    columns: Mapping[str, Any] | None = None,
    quat_order: str = "wxyz",
    units: str = "m",
    robot: Any = None,
    delimiter: str = ",",
    name: str | None = None,
) -> Trial:
    """Read a CSV trial (see the module docstring for the format).

    Args:
        path: the ``.csv`` file.
        columns: renames, e.g. ``{"t": "time", "position": ["px", "py", "pz"]}``.
        quat_order: ``"wxyz"`` (scalar first, default) or ``"xyzw"``: the order of
            the names in ``columns["quaternion"]``.
        units: ``"m"`` or ``"mm"`` for the position columns.
        robot: robot for joint-angle files (:class:`contactjax.kinematics.Chain`,
            TOML path or ``"phantom"``).
        delimiter: field separator.
        name: trial name (default: file stem).

    Returns:
        A validated :class:`contactjax.io.Trial`; ``truth`` from
        ``<stem>.truth.json`` beside the file when present.

    Raises:
        ReaderError: file missing, empty, header only, missing column, empty or
            non-numeric cell (file, column and line named), bad options.
        TrialError: invalid values (see :func:`contactjax.io.make_trial`).
    """
    p = Path(path)
    src = str(path)
    if quat_order not in _QUAT_ORDERS:
        raise ReaderError(f"quat_order must be 'wxyz' or 'xyzw', got {quat_order!r}")
    if units not in _UNITS:
        raise ReaderError(f"units must be 'm' or 'mm', got {units!r}")
    names, explicit, joint_names = _resolve(columns, quat_order)
    header, rows = _read_rows(p, src, delimiter)
    present = set(header)

    def missing(col: str, what: str) -> ReaderError:
        return ReaderError(
            f"{src}: column '{col}': missing ({what}; columns present: {', '.join(header)}). "
            "Other names map with --columns on the command line (columns= in read_csv), e.g. "
            "--columns t=time,position=px,py,pz"
        )

    pose_cols = [names[k] for k in _POSE]
    if joint_names is None and not any(explicit[k] for k in _POSE):
        if not all(c in present for c in pose_cols):
            found = sorted(
                (int(m.group(1)), h) for h in header if (m := _JOINT_RE.match(h))
            )
            if found:
                idx = [i for i, _ in found]
                if idx != list(range(1, len(idx) + 1)):
                    gap = next(i for i in range(1, len(idx) + 2) if i not in idx)
                    raise missing(f"q{gap}", f"joint columns must run q1..qJ without gaps, found "
                                  f"{', '.join(h for _, h in found)}")
                joint_names = [h for _, h in found]
    if names["t"] not in present:
        raise missing(names["t"], "time stamps in seconds")
    t = _column(src, header, rows, names["t"])
    state = None
    if names["state"] in present:
        state = _column(src, header, rows, names["state"])
    elif explicit["state"]:
        raise missing(names["state"], "state labels 1..4 named in columns")

    if joint_names is not None:
        if units != "m":
            raise ReaderError(
                f"{src}: units={units!r} applies to x, y, z position columns; joint-angle "
                "columns are read as rad (revolute) or m (prismatic)"
            )
        for c in joint_names:
            if c not in present:
                raise missing(c, "joint column")
        if robot is None:
            raise ReaderError(
                f"{src}: columns {', '.join(joint_names)}: joint-angle trial: forward kinematics "
                "needs a robot model; pass robot= (a robot TOML file or 'phantom'), or "
                "--robot FILE|phantom on the command line"
            )
        q = np.column_stack([_column(src, header, rows, c) for c in joint_names])
        position, quaternion = joints_to_pose(t, q, robot, src)
    else:
        for k, c in zip(_POSE, pose_cols):
            if c not in present:
                hint = "position in " + ("mm" if units == "mm" else "m") if k in "xyz" else (
                    "quaternion component; or give joint angles as q1..qJ with a robot"
                )
                raise missing(c, hint)
        position = np.column_stack([_column(src, header, rows, names[k]) for k in "xyz"])
        if units != "m":
            position = position / _UNITS[units]
        quaternion = np.column_stack(
            [_column(src, header, rows, names[k]) for k in ("qw", "qx", "qy", "qz")]
        )
    truth = read_truth(p, src)
    try:
        return make_trial(
            t, position, quaternion, state,
            name=name if name is not None else p.stem, source=src, truth=truth,
        )
    except TrialError as exc:
        # make_trial counts samples from 0; name the line of the file as well
        m = re.search(r"\b(?:row|index) (\d+)\b", str(exc))
        if m is None or not 0 <= int(m.group(1)) < len(rows):
            raise
        raise TrialError(f"{exc} [sample {m.group(1)} is line {rows[int(m.group(1))][0]} of the file]") from None
