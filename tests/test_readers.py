"""Trial readers (contactjax.readers): CSV, ROS 1 and ROS 2 bags onto one Trial.

The bags are real files written by rosbags' own writers (rosbags.rosbag1.Writer,
rosbags.rosbag2.Writer) with rosbags' serializers; no reader code is mocked. One
simulated trial is written in every format and must read back to the same arrays:
bit-identical where the format stores float64 (NPZ, CSV written with repr, bag
messages), within 1e-15 m for the millimetre CSV (x * 1000 / 1000 rounds).

Bag time stamps are integer nanoseconds, so the source trial's ``t`` is first
put on the nanosecond grid (``k / 1e9``) -- the only change made to it.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from contactjax.io import TrialError, load_trial, make_trial, save_trial, truth_path_for
from contactjax.readers import ReaderError, load_any, parse_columns, read_bag, read_csv
from contactjax.simulate import simulate_many

EPOCH_NS = 1_700_000_000_123_456_789  # absolute stamps as a real recording has them
TF_MSGDEF = "geometry_msgs/TransformStamped[] transforms"


# --------------------------------------------------------------------------- writers


def ns_grid_trial(trial):
    """The trial with ``t`` on the nanosecond grid (what a bag can store)."""
    t = np.round(np.asarray(trial.t) * 1e9).astype(np.int64) / 1e9
    return make_trial(t, trial.position, trial.quaternion, trial.state, name=trial.name,
                      truth=trial.truth)


def write_csv(path, trial, *, names=("t", "x", "y", "z", "qw", "qx", "qy", "qz"),
              quat_order="wxyz", mm=False, state=True, comment=None):
    """CSV with ``repr`` (shortest round-trip) numbers; ``names`` label t, x, y, z, q1..q4."""
    pos = np.asarray(trial.position) * (1000.0 if mm else 1.0)
    q = np.asarray(trial.quaternion)
    q = q[:, [1, 2, 3, 0]] if quat_order == "xyzw" else q
    cols = [np.asarray(trial.t), *pos.T, *q.T]
    header = list(names)
    if state and trial.state is not None:
        cols.append(np.asarray(trial.state))
        header.append("state")
    lines = [] if comment is None else [f"# {comment}"]
    lines.append(",".join(header))
    for row in zip(*cols):
        lines.append(",".join(repr(int(v)) if isinstance(v, np.integer) else repr(float(v)) for v in row))
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")


def _stamp(ts, k_ns):
    time_cls = ts.types["builtin_interfaces/msg/Time"]
    sec, nsec = divmod(EPOCH_NS + int(k_ns), 1_000_000_000)
    return time_cls(sec=sec, nanosec=nsec)


def _header(ts, k_ns, frame, ros1):
    h = ts.types["std_msgs/msg/Header"]
    if ros1:
        return h(seq=0, stamp=_stamp(ts, k_ns), frame_id=frame)
    return h(stamp=_stamp(ts, k_ns), frame_id=frame)


def _messages(ts, trial, kind, ros1, parent="world", child="tool", distractor=True):
    """Yield (msgtype, message, time_ns) for every sample of ``trial``."""
    T = ts.types
    ns = np.round(np.asarray(trial.t) * 1e9).astype(np.int64)
    for k in range(trial.n_samples):
        p = trial.position[k]
        w, x, y, z = (float(v) for v in trial.quaternion[k])
        hdr = _header(ts, ns[k], parent, ros1)
        if kind == "pose":
            msg = T["geometry_msgs/msg/PoseStamped"](
                header=hdr,
                pose=T["geometry_msgs/msg/Pose"](
                    position=T["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
                    orientation=T["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w),
                ),
            )
            yield "geometry_msgs/msg/PoseStamped", msg, EPOCH_NS + int(ns[k])
            continue
        tf = T["geometry_msgs/msg/TransformStamped"](
            header=hdr,
            child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
                rotation=T["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w),
            ),
        )
        if kind == "transform":
            yield "geometry_msgs/msg/TransformStamped", tf, EPOCH_NS + int(ns[k])
            continue
        items = [tf]
        if distractor:  # another frame pair on /tf that must not be picked
            other = T["geometry_msgs/msg/TransformStamped"](
                header=_header(ts, ns[k], "world", ros1),
                child_frame_id="camera",
                transform=T["geometry_msgs/msg/Transform"](
                    translation=T["geometry_msgs/msg/Vector3"](x=1.0, y=2.0, z=3.0),
                    rotation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0),
                ),
            )
            items = [other, tf] if k % 2 else [tf, other]
        yield "tf2_msgs/msg/TFMessage", T["tf2_msgs/msg/TFMessage"](transforms=items), EPOCH_NS + int(ns[k])


def _extra_topic(ts, ros1):
    """An unrelated topic (a String), so topic choice and type errors are exercised."""
    return "/chatter", "std_msgs/msg/String", ts.types["std_msgs/msg/String"](data="hello")


def write_bag1(path, trial, kind="pose", topic="/tool_pose", **kw):
    """ROS 1 bag written by rosbags.rosbag1.Writer."""
    ts = get_typestore(Stores.ROS1_NOETIC)
    if kind == "tf":  # not in rosbags' noetic store: register it from its .msg text
        ts.register(get_types_from_msg(TF_MSGDEF, "tf2_msgs/msg/TFMessage"))
    with Writer1(Path(path)) as w:
        conn = None
        for msgtype, msg, t_ns in _messages(ts, trial, kind, True, **kw):
            if conn is None:
                conn = w.add_connection(topic, msgtype, typestore=ts)
                etopic, etype, emsg = _extra_topic(ts, True)
                econn = w.add_connection(etopic, etype, typestore=ts)
                w.write(econn, t_ns, ts.serialize_ros1(emsg, etype))
            w.write(conn, t_ns, ts.serialize_ros1(msg, msgtype))


def write_bag2(path, trial, kind="pose", topic="/tool_pose", storage="sqlite3", **kw):
    """ROS 2 bag directory written by rosbags.rosbag2.Writer (format version 9)."""
    ts = get_typestore(Stores.ROS2_HUMBLE)
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    with Writer2(Path(path), version=9, storage_plugin=plugin) as w:
        conn = None
        for msgtype, msg, t_ns in _messages(ts, trial, kind, False, **kw):
            if conn is None:
                conn = w.add_connection(topic, msgtype, typestore=ts)
                etopic, etype, emsg = _extra_topic(ts, False)
                econn = w.add_connection(etopic, etype, typestore=ts)
                w.write(econn, t_ns, ts.serialize_cdr(emsg, etype))
            w.write(conn, t_ns, ts.serialize_cdr(msg, msgtype))


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def trial():
    (tr,) = simulate_many(1, seed=3, rate=50)  # sim_000 of the CLI tests: shares compiled code
    return ns_grid_trial(tr)


@pytest.fixture(scope="module")
def files(trial, tmp_path_factory):
    d = tmp_path_factory.mktemp("formats")
    out = {}
    out["npz"] = d / "trial.npz"
    save_trial(out["npz"], trial)
    out["csv"] = d / "trial.csv"
    write_csv(out["csv"], trial, comment="written by test_readers")
    out["csv_mm_xyzw"] = d / "trial_mm.csv"
    write_csv(out["csv_mm_xyzw"], trial, names=("time", "px", "py", "pz", "o1", "o2", "o3", "o4"),
              quat_order="xyzw", mm=True)
    out["csv_xyzw_named"] = d / "trial_named.csv"  # scalar-last order, found by name
    write_csv(out["csv_xyzw_named"], trial, names=("t", "x", "y", "z", "qx", "qy", "qz", "qw"),
              quat_order="xyzw")
    out["bag1"] = d / "trial.bag"
    write_bag1(out["bag1"], trial)
    out["bag1_tf"] = d / "trial_tf.bag"
    write_bag1(out["bag1_tf"], trial, kind="tf", topic="/tf", parent="/world", child="/tool")
    out["bag2"] = d / "trial_ros2"
    write_bag2(out["bag2"], trial)
    out["bag2_mcap_tf"] = d / "trial_mcap"
    write_bag2(out["bag2_mcap_tf"], trial, kind="tf", topic="/tf", storage="mcap")
    out["bag2_transform"] = d / "trial_transform"
    write_bag2(out["bag2_transform"], trial, kind="transform", topic="/tool_tf")
    return out


def _assert_same(a, b, *, pos_atol=0.0, state=True):
    np.testing.assert_array_equal(a.t, b.t)
    if pos_atol:
        np.testing.assert_allclose(a.position, b.position, rtol=0, atol=pos_atol)
    else:
        np.testing.assert_array_equal(a.position, b.position)
    np.testing.assert_array_equal(a.quaternion, b.quaternion)
    if state:
        np.testing.assert_array_equal(a.state, b.state)


# --------------------------------------------------------------------------- round trips


def test_npz_is_reference(trial, files):
    tr = load_any(files["npz"])
    _assert_same(tr, trial)
    assert tr.truth == json.loads(json.dumps(trial.truth))


def test_csv_round_trip(trial, files):
    _assert_same(load_any(files["csv"]), trial)
    _assert_same(load_any(files["csv_xyzw_named"]), trial)


def test_csv_mm_and_scalar_last(trial, files):
    cols = {"t": "time", "position": ["px", "py", "pz"], "quaternion": ["o1", "o2", "o3", "o4"]}
    tr = load_any(files["csv_mm_xyzw"], columns=cols, quat_order="xyzw", units="mm")
    # mm -> m divides by 1000: at most one rounding of the metre value (|x| < 1 m)
    _assert_same(tr, trial, pos_atol=2e-16)
    # the same file read as metres is refused as millimetres, not silently accepted
    with pytest.raises(TrialError, match="millimetres"):
        load_any(files["csv_mm_xyzw"], columns=cols, quat_order="xyzw")
    # scalar-first reading of scalar-last columns gives a different rotation
    wrong = load_any(files["csv_mm_xyzw"], columns=cols, units="mm")
    assert not np.allclose(np.abs(wrong.quaternion), np.abs(trial.quaternion))


@pytest.mark.parametrize(
    "key,options",
    [
        ("bag1", {"topic": "/tool_pose"}),
        ("bag1", {}),  # the only pose topic is found by itself
        ("bag1_tf", {"topic": "/tf", "parent": "world", "child": "tool"}),
        ("bag2", {"topic": "/tool_pose"}),
        ("bag2_mcap_tf", {"parent": "world", "child": "tool"}),
        ("bag2_transform", {"topic": "/tool_tf", "child": "tool"}),
    ],
)
def test_bag_round_trip(trial, files, key, options):
    tr = load_any(files[key], **options)
    _assert_same(tr, trial, state=False)
    assert tr.state is None and tr.source == str(files[key])


def test_ros2_storage_file_read_directly(trial, files):
    (db3,) = files["bag2"].glob("*.db3")
    _assert_same(read_bag(db3, topic="/tool_pose"), trial, state=False)
    (mcap,) = files["bag2_mcap_tf"].glob("*.mcap")
    _assert_same(load_any(mcap, topic="/tf", child="tool"), trial, state=False)


def test_bag_truth_file_beside(trial, files, tmp_path):
    bag = tmp_path / "rec.bag"
    write_bag1(bag, trial)
    truth_path_for(bag).write_text(json.dumps({"peg_radius": 0.01}))
    assert load_any(bag).truth == {"peg_radius": 0.01}


@pytest.mark.xdist_group("cli_trials")  # test_cli's trial lengths: one worker compiles them once
def test_analysis_identical_npz_and_ros2_bag(trial, files):
    from contactjax import AnalysisConfig, analyze

    cfg = AnalysisConfig()
    a = analyze(load_any(files["npz"]), cfg)
    b = analyze(load_any(files["bag2"], topic="/tool_pose"), cfg)
    np.testing.assert_array_equal(a.states, b.states)
    assert json.dumps(a.properties, sort_keys=True) == json.dumps(b.properties, sort_keys=True)
    # and the analysis is meaningful, not a trivially constant answer
    assert len(set(np.asarray(a.states).tolist())) >= 3
    assert np.mean(np.asarray(a.states) == trial.state) > 0.8


# --------------------------------------------------------------------------- CSV errors


def _err(fn, *args, **kw) -> str:
    with pytest.raises(TrialError) as ei:
        fn(*args, **kw)
    return str(ei.value)


def test_csv_missing_column(tmp_path):
    p = tmp_path / "a.csv"
    p.write_text("t,x,y,z,qw,qx,qy\n0,0,0,0,1,0,0\n0.1,0,0,0,1,0,0\n")
    msg = _err(read_csv, p)
    assert str(p) in msg and "column 'qz'" in msg and "missing" in msg and "qw" in msg


def test_csv_missing_time_column_with_rename(tmp_path):
    p = tmp_path / "a.csv"
    p.write_text("stamp,x,y,z,qw,qx,qy,qz\n0,0,0,0,1,0,0,0\n")
    msg = _err(read_csv, p, columns={"t": "time"})
    assert "column 'time'" in msg and "missing" in msg and "stamp" in msg


def test_csv_non_numeric_cell_names_line(tmp_path):
    p = tmp_path / "a.csv"
    p.write_text("# comment\nt,x,y,z,qw,qx,qy,qz\n0,0,0,0,1,0,0,0\n0.1,0,abc,0,1,0,0,0\n")
    msg = _err(read_csv, p)
    assert str(p) in msg and "column 'y'" in msg and "line 4" in msg and "'abc'" in msg


def test_csv_empty_cell_and_short_row(tmp_path):
    p = tmp_path / "a.csv"
    p.write_text("t,x,y,z,qw,qx,qy,qz\n0,0,0,0,1,0,0,0\n0.1,,0,0,1,0,0,0\n")
    assert "line 3: empty cell" in _err(read_csv, p)
    p.write_text("t,x,y,z,qw,qx,qy,qz\n0,0,0,0,1,0,0,0\n0.1,0,0\n")
    msg = _err(read_csv, p)
    assert "column 'z'" in msg and "line 3" in msg and "missing cell" in msg


def test_csv_empty_and_header_only(tmp_path):
    p = tmp_path / "e.csv"
    p.write_text("")
    assert "file is empty" in _err(read_csv, p)
    p.write_text("t,x,y,z,qw,qx,qy,qz\n")
    assert "no data rows" in _err(read_csv, p)
    assert "not found" in _err(read_csv, tmp_path / "ghost.csv")


def test_csv_values_validated_by_make_trial(tmp_path):
    p = tmp_path / "a.csv"
    p.write_text("t,x,y,z,qw,qx,qy,qz,state\n0,0,0,0,1,0,0,0,1\n0.1,0,0,0,1,0,0,0,7\n")
    msg = _err(read_csv, p)
    assert str(p) in msg and "key 'state'" in msg and "outside the labels" in msg
    assert "sample 1 is line 3 of the file" in msg
    p.write_text("t,x,y,z,qw,qx,qy,qz\n\n0,0,0,0,1,0,0,0\n0,0,0,0,1,0,0,0\n")
    msg = _err(read_csv, p)
    assert "duplicated time stamp" in msg and "sample 1 is line 4" in msg


def test_csv_joints_need_robot(tmp_path):
    p = tmp_path / "j.csv"
    p.write_text("t,q1,q2,q3,q4,q5,q6\n0,0,0,0,0,0,0\n0.1,0,0,0,0,0,0\n")
    msg = _err(read_csv, p)
    assert "forward kinematics" in msg and "--robot" in msg
    p.write_text("t,q1,q3\n0,0,0\n0.1,0,0\n")
    assert "column 'q2'" in _err(read_csv, p, robot="phantom")


def test_bad_columns_option():
    assert parse_columns("t=time,position=px,py,pz,state=lab") == {
        "t": "time", "position": ["px", "py", "pz"], "state": "lab"}
    with pytest.raises(ReaderError, match="before any"):
        parse_columns("time,t=x")
    with pytest.raises(ReaderError, match="unknown key"):
        read_csv("unused.csv", columns={"speed": "v"})
    with pytest.raises(ReaderError, match="expected 4 column names"):
        read_csv("unused.csv", columns={"quaternion": ["a", "b", "c"]})


# --------------------------------------------------------------------------- bag errors


def test_bag_topic_not_in_bag_lists_topics(files):
    msg = _err(load_any, files["bag1"], topic="/nope")
    assert "topic '/nope'" in msg and "not in the bag" in msg
    assert "/tool_pose (geometry_msgs/msg/PoseStamped)" in msg and "/chatter" in msg
    msg = _err(load_any, files["bag2"], topic="/nope")
    assert "/tool_pose" in msg and "/chatter" in msg


def test_bag_wrong_message_type(files):
    msg = _err(load_any, files["bag2"], topic="/chatter")
    assert "std_msgs/msg/String" in msg and "PoseStamped" in msg


def test_tf_frame_selection_errors(files):
    # two frame pairs on /tf and none chosen
    msg = _err(load_any, files["bag1_tf"], topic="/tf")
    assert "several frame pairs" in msg and "world -> camera" in msg and "world -> tool" in msg
    # no matching pair: the pairs present are listed
    msg = _err(load_any, files["bag2_mcap_tf"], topic="/tf", parent="world", child="gripper")
    assert "no transforms matching 'world' -> 'gripper'" in msg and "world -> tool" in msg
    # --child makes no sense for PoseStamped
    assert "PoseStamped" in _err(load_any, files["bag1"], child="tool")


def test_not_a_bag(tmp_path):
    p = tmp_path / "junk.bag"
    p.write_bytes(b"not a bag at all")
    msg = _err(load_any, p)
    assert str(p) in msg and "cannot be read as a ROS bag" in msg
    d = tmp_path / "folder"
    d.mkdir()
    assert "not a ROS 2 bag" in _err(load_any, d)


def test_dispatch_errors(tmp_path, files):
    (tmp_path / "a.txt").write_text("t,x\n")
    assert "unsupported input type '.txt'" in _err(load_any, tmp_path / "a.txt")
    assert "not found" in _err(load_any, tmp_path / "ghost.bag")
    assert "--topic does not apply to CSV" in _err(load_any, files["csv"], topic="/x")
    assert "--units does not apply to NPZ" in _err(load_any, files["npz"], units="mm")
    assert "--columns does not apply to ROS bag" in _err(load_any, files["bag1"], columns={"t": "x"})


def test_npz_joints_without_robot_is_refused(tmp_path):
    p = tmp_path / "arm.npz"
    np.savez(p, t=np.arange(5) * 0.1, joints=np.zeros((5, 6)))
    msg = _err(load_trial, p)
    assert "key 'joints'" in msg and "robot" in msg
    assert math.isclose(load_any(p, robot="phantom").position[0, 0], 0.14)


# --------------------------------------------------------------------------- JointState


def write_joint_bag(path, t, q, names, ros1, topic="/joint_states", order=None):
    """Bag of sensor_msgs/JointState; ``order`` permutes the joints inside each message."""
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    js = ts.types["sensor_msgs/msg/JointState"]
    mt = "sensor_msgs/msg/JointState"
    ns = np.round(np.asarray(t) * 1e9).astype(np.int64)
    order = np.arange(q.shape[1]) if order is None else np.asarray(order)
    ser = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    writer = Writer1(Path(path)) if ros1 else Writer2(Path(path), version=9)
    with writer as w:
        conn = w.add_connection(topic, mt, typestore=ts)
        for k in range(len(t)):
            pos = np.asarray(q[k])[order] if names else np.asarray(q[k])
            msg = js(header=_header(ts, ns[k], "", ros1), name=[names[i] for i in order] if names else [],
                     position=pos, velocity=np.zeros(0), effort=np.zeros(0))
            w.write(conn, EPOCH_NS + int(ns[k]), ser(msg, mt))


def test_joint_state_bags_through_fk(tmp_path):
    from contactjax.kinematics import phantom

    chain = phantom()
    t = np.arange(80) / 100.0
    q = 0.4 * np.sin(np.outer(t, [1.0, 2.0, 3.0, 1.5, 2.5, 0.5]) + 0.3)
    np.savez(tmp_path / "ref.npz", t=t, joints=q)
    ref = load_trial(tmp_path / "ref.npz", robot="phantom")
    # ROS 2: named joints in shuffled order plus one the robot does not have
    names = [*chain.joint_names, "gripper"]
    q7 = np.column_stack([q, np.full(len(t), 0.7)])
    write_joint_bag(tmp_path / "js2", t, q7, names, ros1=False, order=[6, 3, 0, 5, 1, 4, 2])
    got = load_any(tmp_path / "js2", robot="phantom")
    _assert_same(got, ref, state=False)
    # ROS 1: unnamed positions, taken in order
    write_joint_bag(tmp_path / "js1.bag", t, q, [], ros1=True)
    _assert_same(load_any(tmp_path / "js1.bag", robot=chain), ref, state=False)
    # errors: no robot; names that do not match the robot's
    assert "needs a robot model" in _err(load_any, tmp_path / "js1.bag")
    write_joint_bag(tmp_path / "bad", t, q, [f"j{i}" for i in range(6)], ros1=False)
    msg = _err(load_any, tmp_path / "bad", robot="phantom")
    assert "j0, j1" in msg and "base_yaw" in msg and "[[joint]]" in msg
