"""Readers onto the one in-memory :class:`contactjax.io.Trial`.

:func:`load_any` picks the reader from the path:

==========================  =====================================================
input                       reader
==========================  =====================================================
``*.npz``                   :func:`contactjax.io.load_trial` (the reference format)
``*.csv``                   :func:`read_csv` (header row; pose or ``q1..qJ`` columns)
``*.bag``                   :func:`read_bag` (ROS 1)
ROS 2 bag directory,        :func:`read_bag` (ROS 2, sqlite3 or mcap storage)
``*.db3``, ``*.mcap``
==========================  =====================================================

Every reader ends in :func:`contactjax.io.make_trial`, so validation is the same
for all formats. :func:`add_input_options` / :func:`load_from_args` give command
lines (``analyze``, ``convert``, ``batch``) the same reader options.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any, Mapping

from ..io import Trial, load_trial
from ._common import ReaderError
from .csvfile import COLUMN_KEYS, parse_columns, read_csv
from .rosbag import is_ros2_bag_dir, read_bag

__all__ = [
    "ReaderError",
    "load_any",
    "read_csv",
    "read_bag",
    "parse_columns",
    "is_input",
    "is_ros2_bag_dir",
    "add_input_options",
    "load_from_args",
    "options_from_args",
    "SUFFIXES",
    "COLUMN_KEYS",
]

#: File suffixes :func:`load_any` reads (plus ROS 2 bag directories).
SUFFIXES = (".npz", ".csv", ".bag", ".db3", ".mcap")
_BAG_SUFFIXES = (".bag", ".db3", ".mcap")
_CSV_OPTIONS = ("columns", "quat_order", "units")
_BAG_OPTIONS = ("topic", "parent", "child")
_FLAG = {
    "columns": "--columns", "quat_order": "--quat-order", "units": "--units",
    "topic": "--topic", "parent": "--parent", "child": "--child", "robot": "--robot",
}


def is_input(path: str | os.PathLike) -> bool:
    """``True`` when ``path`` looks like something :func:`load_any` reads."""
    p = Path(path)
    return is_ros2_bag_dir(p) or (p.suffix.lower() in SUFFIXES and not p.is_dir())


def _refuse(src: str, kind: str, options: dict, names: tuple[str, ...]) -> None:
    given = [k for k in names if options.get(k) is not None]
    if given:
        raise ReaderError(
            f"{src}: option {_FLAG.get(given[0], given[0])} does not apply to {kind} input"
        )


def load_any(
    path: str | os.PathLike,
    *,
    robot: Any = None,
    topic: str | None = None,
    parent: str | None = None,
    child: str | None = None,
    columns: Mapping[str, Any] | None = None,
    quat_order: str | None = None,
    units: str | None = None,
    name: str | None = None,
) -> Trial:
    """Read any supported trial file (see the module docstring) into a :class:`Trial`.

    Args:
        path: ``.npz``, ``.csv``, ``.bag``, ``.db3``, ``.mcap`` or a ROS 2 bag directory.
        robot: robot for joint-angle trials (NPZ ``joints``, CSV ``q1..qJ``, bag
            ``sensor_msgs/JointState`` topics): a
            :class:`contactjax.kinematics.Chain`, a robot TOML path or ``"phantom"``.
            Pose trials ignore it.
        topic, parent, child: bag options (see :func:`read_bag`).
        columns, quat_order, units: CSV options (see :func:`read_csv`).
        name: trial name (default: the file stem).

    Options of another format (e.g. ``topic`` for a CSV file) are refused rather
    than ignored, since they would change how the numbers are read.

    Raises:
        ReaderError / TrialError: unsupported input, bad options, or the reader's
            errors (they name the file and the column, key or topic).
    """
    p = Path(path)
    src = str(path)
    opts = {"topic": topic, "parent": parent, "child": child, "columns": columns,
            "quat_order": quat_order, "units": units}
    suffix = p.suffix.lower()
    if p.is_dir() and not is_ros2_bag_dir(p):
        raise ReaderError(
            f"{src}: is a directory but not a ROS 2 bag (no metadata.yaml); give a trial file "
            f"({', '.join(SUFFIXES)}) or a ROS 2 bag directory"
        )
    if suffix == ".npz":
        _refuse(src, "NPZ", opts, _CSV_OPTIONS + _BAG_OPTIONS)
        trial = load_trial(p, robot=robot)
        if name is not None:
            from dataclasses import replace

            trial = replace(trial, name=name)
        return trial
    if suffix == ".csv":
        _refuse(src, "CSV", opts, _BAG_OPTIONS)
        return read_csv(
            p, columns=columns, quat_order=quat_order or "wxyz", units=units or "m",
            robot=robot, name=name,
        )
    if suffix in _BAG_SUFFIXES or is_ros2_bag_dir(p):
        _refuse(src, "ROS bag", opts, _CSV_OPTIONS)
        return read_bag(p, topic=topic, parent=parent, child=child, robot=robot, name=name)
    if not p.exists():
        raise ReaderError(f"{src}: file not found")
    raise ReaderError(
        f"{src}: unsupported input type {suffix or '(no suffix)'!r}; supported: "
        f"{', '.join(SUFFIXES)} and ROS 2 bag directories"
    )


def add_input_options(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the reader options (``--topic --parent --child --columns --quat-order --units --robot``).

    They go into an "input options" group of ``parser``; pair with
    :func:`load_from_args`. Returns ``parser``.
    """
    g = parser.add_argument_group(
        "input options", "how CSV files, ROS bags and joint-angle trials are read"
    )
    g.add_argument("--topic", help="bag topic with the tool pose (PoseStamped, TransformStamped, /tf) or JointState (with --robot)")
    g.add_argument("--parent", help="parent frame id (TransformStamped, /tf; PoseStamped header.frame_id)")
    g.add_argument("--child", help="child frame id (TransformStamped, /tf)")
    g.add_argument(
        "--columns", type=_columns_arg, metavar="KEY=NAME[,...]",
        help="CSV column names, e.g. 't=time,position=px,py,pz,quaternion=ox,oy,oz,ow,state=label' "
        f"(keys: {', '.join(COLUMN_KEYS)}, q1..qJ)",
    )
    g.add_argument(
        "--quat-order", choices=["wxyz", "xyzw"], default=None,
        help="order of the names in --columns quaternion=... (default wxyz, scalar first)",
    )
    g.add_argument("--units", choices=["m", "mm"], default=None, help="CSV position units (default m)")
    g.add_argument(
        "--robot", metavar="FILE|phantom",
        help="robot for joint-angle trials (NPZ 'joints', CSV q1..qJ, bag JointState): a DH TOML file or 'phantom'",
    )
    return parser


def _columns_arg(text: str) -> dict:
    try:
        return parse_columns(text)
    except ReaderError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def options_from_args(args: argparse.Namespace) -> dict:
    """The :func:`load_any` keyword options held by parsed ``args``.

    The robot file is read once here, so a batch shares one chain.
    """
    from ..kinematics import resolve_robot

    robot = getattr(args, "robot", None)
    return {
        "robot": None if robot is None else resolve_robot(robot),
        "topic": getattr(args, "topic", None),
        "parent": getattr(args, "parent", None),
        "child": getattr(args, "child", None),
        "columns": getattr(args, "columns", None),
        "quat_order": getattr(args, "quat_order", None),
        "units": getattr(args, "units", None),
    }


def load_from_args(path: str | os.PathLike, args: argparse.Namespace) -> Trial:
    """:func:`load_any` with the options added by :func:`add_input_options`."""
    return load_any(path, **options_from_args(args))
