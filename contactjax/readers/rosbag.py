"""ROS 1 and ROS 2 bags through the ``rosbags`` library (no ROS installation needed).

Readable inputs: a ROS 1 ``.bag`` file, a ROS 2 bag directory (with
``metadata.yaml``), or a single ROS 2 storage file (``.db3`` or ``.mcap``).
Supported message types on the chosen topic:

* ``geometry_msgs/msg/PoseStamped``: the pose of the tool frame in
  ``header.frame_id``;
* ``geometry_msgs/msg/TransformStamped``: ``header.frame_id`` (parent) ->
  ``child_frame_id`` (child);
* ``tf2_msgs/msg/TFMessage`` (``/tf``; also ROS 1's old ``tf/tfMessage``): the
  transforms from ``parent`` to ``child``; when only one frame pair is on the
  topic it is chosen by itself;
* ``sensor_msgs/msg/JointState``: joint positions, turned into tool poses by a
  robot's forward kinematics (``robot=``). Joints are matched by the names of the
  robot file's ``[[joint]]`` tables; messages without names must hold exactly J
  positions, taken in order.

Time is the message *header* stamp (not the recording time), relative to the
first sample: ``t = (stamp_ns - first_stamp_ns) / 1e9`` in exact integer
nanoseconds, so absolute epoch stamps keep their sub-microsecond resolution.
Samples are sorted by stamp. Positions are metres (REP 103); ROS quaternions
``(x, y, z, w)`` become scalar-first ``(w, x, y, z)``. Leading ``/`` in frame ids
(ROS 1 style) are ignored when matching frames.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from ..io import Trial, joints_to_pose, make_trial
from ._common import ReaderError, read_truth

__all__ = ["read_bag", "is_ros2_bag_dir", "POSE_STAMPED", "TRANSFORM_STAMPED", "TF_MESSAGE", "JOINT_STATE"]

POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TRANSFORM_STAMPED = "geometry_msgs/msg/TransformStamped"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
JOINT_STATE = "sensor_msgs/msg/JointState"
_TF_TYPES = (TF_MESSAGE, "tf/msg/tfMessage")  # the second: ROS 1 before Hydro
_SUPPORTED = (POSE_STAMPED, TRANSFORM_STAMPED, *_TF_TYPES, JOINT_STATE)


def is_ros2_bag_dir(path: str | os.PathLike) -> bool:
    """``True`` for a directory holding a ROS 2 bag (``metadata.yaml``)."""
    p = Path(path)
    return p.is_dir() and (p / "metadata.yaml").is_file()


def _frame(s: str) -> str:
    return s.lstrip("/")


def _topic_list(topics: dict) -> str:
    if not topics:
        return "none (the bag is empty)"
    return ", ".join(f"{k} ({v.msgtype})" for k, v in sorted(topics.items()))


def _choose_topic(src: str, topics: dict, topic: str | None) -> str:
    if topic is not None:
        if topic not in topics:
            raise ReaderError(f"{src}: topic '{topic}': not in the bag; topics: {_topic_list(topics)}")
        msgtype = topics[topic].msgtype
        if msgtype not in _SUPPORTED:
            raise ReaderError(
                f"{src}: topic '{topic}': has message type {msgtype}; expected one of "
                f"{', '.join(_SUPPORTED)}"
            )
        return topic
    cands = [k for k, v in sorted(topics.items()) if v.msgtype in _SUPPORTED and k != "/tf_static"]
    if len(cands) == 1:
        return cands[0]
    if not cands:
        raise ReaderError(
            f"{src}: no topic with a pose message type ({', '.join(_SUPPORTED)}); "
            f"topics: {_topic_list(topics)}"
        )
    raise ReaderError(
        f"{src}: several pose topics ({', '.join(cands)}); choose one with --topic (topic=)"
    )


def _typestore(is_ros1: bool):
    from rosbags.typesys import Stores, get_typestore

    # used only when a bag carries no message definitions (older ROS 2 recorders)
    return get_typestore(Stores.ROS1_NOETIC if is_ros1 else Stores.ROS2_HUMBLE)


def read_bag(
    path: str | os.PathLike,
    *,
    topic: str | None = None,
    parent: str | None = None,
    child: str | None = None,
    robot: Any = None,
    name: str | None = None,
) -> Trial:
    """Read the tool pose from one topic of a ROS 1 or ROS 2 bag.

    Args:
        path: ``.bag`` file, ROS 2 bag directory, or ``.db3`` / ``.mcap`` file.
        topic: topic to read; optional when the bag has exactly one topic of a
            supported type (``/tf_static`` is not considered).
        parent, child: frame ids for ``TransformStamped`` and ``/tf`` topics
            (``parent`` also filters ``PoseStamped`` by ``header.frame_id``).
        robot: robot for ``JointState`` topics (a
            :class:`contactjax.kinematics.Chain`, TOML path or ``"phantom"``).
        name: trial name (default: file or directory stem).

    Returns:
        A validated :class:`contactjax.io.Trial` (no ``state``); ``truth`` from
        ``<stem>.truth.json`` beside the bag when present.

    Raises:
        ReaderError: unreadable bag, topic not in the bag (the topics present are
            listed), unsupported message type, no messages or no matching frames
            (the frame pairs present are listed), duplicate stamps.
    """
    from rosbags.highlevel import AnyReader

    p = Path(path)
    src = str(path)
    if not p.exists():
        raise ReaderError(f"{src}: file not found")
    if p.is_dir() and not is_ros2_bag_dir(p):
        raise ReaderError(f"{src}: is a directory but not a ROS 2 bag (no metadata.yaml)")
    stamps: list[int] = []
    poses: list[tuple[float, ...]] = []
    pairs: dict[tuple[str, str], int] = {}
    want_p = None if parent is None else _frame(parent)
    want_c = None if child is None else _frame(child)
    try:
        with AnyReader([p], default_typestore=_typestore(p.suffix == ".bag")) as reader:
            topics = reader.topics
            chosen = _choose_topic(src, topics, topic)
            msgtype = topics[chosen].msgtype
            rows = []
            if msgtype == JOINT_STATE and (parent is not None or child is not None):
                raise ReaderError(
                    f"{src}: topic '{chosen}': --parent/--child do not apply to {JOINT_STATE}"
                )
            if msgtype == POSE_STAMPED and child is not None:
                raise ReaderError(
                    f"{src}: topic '{chosen}': child= (--child) applies to TransformStamped and "
                    f"/tf topics; {POSE_STAMPED} has only a parent frame (header.frame_id)"
                )
            conns = [c for c in reader.connections if c.topic == chosen]
            for conn, _, raw in reader.messages(connections=conns):
                msg = reader.deserialize(raw, conn.msgtype)
                if msgtype == JOINT_STATE:
                    st = msg.header.stamp
                    rows.append((int(st.sec) * 1_000_000_000 + int(st.nanosec), tuple(msg.name),
                                 np.asarray(msg.position, dtype=np.float64)))
                    continue
                if msgtype == POSE_STAMPED:
                    items = [(msg.header, None, msg.pose.position, msg.pose.orientation)]
                elif msgtype == TRANSFORM_STAMPED:
                    tr = msg.transform
                    items = [(msg.header, msg.child_frame_id, tr.translation, tr.rotation)]
                else:
                    items = [
                        (x.header, x.child_frame_id, x.transform.translation, x.transform.rotation)
                        for x in msg.transforms
                    ]
                for header, child_id, pos, ori in items:
                    pair = (_frame(header.frame_id), None if child_id is None else _frame(child_id))
                    pairs[pair] = pairs.get(pair, 0) + 1
                    if want_p is not None and pair[0] != want_p:
                        continue
                    if want_c is not None and pair[1] != want_c:
                        continue
                    stamps.append(int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec))
                    poses.append((pair, pos.x, pos.y, pos.z, ori.w, ori.x, ori.y, ori.z))
    except ReaderError:
        raise
    except Exception as exc:  # rosbags raises several unrelated types for bad files
        detail = " ".join(str(exc).split())  # rosbags messages may span lines
        raise ReaderError(f"{src}: cannot be read as a ROS bag ({type(exc).__name__}: {detail})") from None

    if msgtype == JOINT_STATE:
        return _joint_trial(src, p, chosen, rows, robot, name)

    def pair_txt(pr):
        return pr[0] if pr[1] is None else f"{pr[0]} -> {pr[1]}"

    if not pairs:
        raise ReaderError(f"{src}: topic '{chosen}': has no messages")
    if not poses:
        wanted = f"parent '{want_p}'" if want_c is None else (
            f"child '{want_c}'" if want_p is None else f"'{want_p}' -> '{want_c}'"
        )
        raise ReaderError(
            f"{src}: topic '{chosen}': no transforms matching {wanted}; frames present: "
            f"{', '.join(pair_txt(k) for k in sorted(pairs, key=str))}"
        )
    matched = sorted({x[0] for x in poses}, key=str)
    if len(matched) > 1:
        raise ReaderError(
            f"{src}: topic '{chosen}': several frame pairs ({', '.join(pair_txt(k) for k in matched)}); "
            "choose one with --parent and --child (parent=, child=)"
        )
    t, order = _times(src, chosen, stamps)
    data = np.asarray([x[1:] for x in poses], dtype=np.float64)[order]
    return make_trial(
        t, data[:, 0:3], data[:, 3:7],
        name=name if name is not None else p.stem, source=src, truth=read_truth(p, src),
    )


def _times(src: str, topic: str, stamps: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """Seconds since the first stamp (exact integer ns arithmetic) and the sort order."""
    ns = np.asarray(stamps, dtype=np.int64)
    order = np.argsort(ns, kind="stable")
    ns = ns[order]
    dup = np.flatnonzero(np.diff(ns) == 0)
    if dup.size:
        i = int(dup[0]) + 1
        extra = " (are the header stamps set?)" if ns[0] == ns[-1] else ""
        raise ReaderError(
            f"{src}: topic '{topic}': duplicate header stamp {ns[i] / 1e9:.9f} s at samples "
            f"{i - 1} and {i} ({dup.size} duplicate(s) in total){extra}"
        )
    return (ns - ns[0]).astype(np.float64) / 1e9, order


def _joint_trial(src: str, p: Path, topic: str, rows: list, robot: Any, name: str | None) -> Trial:
    """A trial from ``JointState`` rows ``(stamp_ns, names, positions)`` through FK."""
    from ..kinematics import resolve_robot

    if not rows:
        raise ReaderError(f"{src}: topic '{topic}': has no messages")
    if robot is None:
        raise ReaderError(
            f"{src}: topic '{topic}': {JOINT_STATE} needs a robot model for forward kinematics; "
            "pass robot= (a robot TOML file or 'phantom'), or --robot FILE|phantom"
        )
    chain = resolve_robot(robot)
    want = chain.joint_names
    q = np.empty((len(rows), len(want)))
    for k, (_, names, pos) in enumerate(rows):
        if names:
            if len(names) != len(pos) or not set(want) <= set(names):
                raise ReaderError(
                    f"{src}: topic '{topic}': message {k} has joints {', '.join(names)} "
                    f"({len(pos)} position(s)); robot '{chain.name}' needs {', '.join(want)} "
                    "(name the robot file's [[joint]] tables as in the bag)"
                )
            q[k] = pos[[names.index(n) for n in want]]
        elif pos.shape[0] == len(want):
            q[k] = pos
        else:
            raise ReaderError(
                f"{src}: topic '{topic}': message {k} has {pos.shape[0]} unnamed position(s); "
                f"robot '{chain.name}' has {len(want)} joints"
            )
    t, order = _times(src, topic, [r[0] for r in rows])
    position, quaternion = joints_to_pose(t, q[order], chain, src)
    return make_trial(
        t, position, quaternion,
        name=name if name is not None else p.stem, source=src, truth=read_truth(p, src),
    )
