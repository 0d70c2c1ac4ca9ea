"""Command line with the readers: ``contactjax convert`` and the input options of ``analyze``.

Bags are written by rosbags' own writers (helpers in test_readers.py). The one
analysis here reuses the trial of test_cli / test_readers (sim_000, seed 3, 50 Hz),
and the file runs on test_cli's worker (xdist group ``cli_trials``, conftest.py), so its
programs are compiled once for all of them.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_readers import ns_grid_trial, write_bag1, write_bag2, write_csv

from contactjax import cli
from contactjax.io import load_trial, save_trial
from contactjax.simulate import simulate_many

pytestmark = pytest.mark.xdist_group("cli_trials")


@pytest.fixture(scope="module")
def trial():
    (tr,) = simulate_many(1, seed=3, rate=50)
    return ns_grid_trial(tr)


@pytest.fixture(scope="module")
def data(trial, tmp_path_factory):
    d = tmp_path_factory.mktemp("cli_readers")
    save_trial(d / "ref.npz", trial)
    write_csv(d / "mm.csv", trial, names=("time", "px", "py", "pz", "a", "b", "c", "w"),
              quat_order="xyzw", mm=True)
    write_bag1(d / "rec.bag", trial, kind="tf", topic="/tf")
    write_bag1(d / "other.bag", trial, topic="/other_pose")
    write_bag2(d / "rec_ros2", trial, topic="/tool_pose")
    return d


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err
    lines = [x for x in err.splitlines() if x.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def _assert_same(a, b, pos_atol=0.0):
    np.testing.assert_array_equal(a.t, b.t)
    np.testing.assert_allclose(a.position, b.position, rtol=0, atol=pos_atol)
    np.testing.assert_array_equal(a.quaternion, b.quaternion)


def test_convert_csv_with_options(data, trial, tmp_path, capsys):
    out = tmp_path / "from_csv.npz"
    rc = cli.main(["convert", str(data / "mm.csv"), "--out", str(out),
                   "--columns", "t=time,position=px,py,pz,quaternion=a,b,c,w",
                   "--quat-order", "xyzw", "--units", "mm"])
    assert rc == 0
    assert f"wrote {out}" in capsys.readouterr().out
    got = load_trial(out)
    _assert_same(got, trial, pos_atol=2e-16)
    np.testing.assert_array_equal(got.state, trial.state)


def test_convert_bags(data, trial, tmp_path):
    out1 = tmp_path / "from_ros1.npz"
    assert cli.main(["convert", str(data / "rec.bag"), "--out", str(out1),
                     "--topic", "/tf", "--parent", "world", "--child", "tool"]) == 0
    _assert_same(load_trial(out1), trial)
    out2 = tmp_path / "from_ros2.npz"
    assert cli.main(["convert", str(data / "rec_ros2"), "--out", str(out2)]) == 0
    _assert_same(load_trial(out2), trial)


def test_convert_joint_csv_with_builtin_robot(tmp_path):
    from contactjax.kinematics import phantom, poses_from_joints

    t = np.arange(50) / 50.0
    q = 0.3 * np.sin(np.outer(t, np.arange(1, 7)))
    lines = ["t," + ",".join(f"q{j}" for j in range(1, 7))]
    lines += [",".join(repr(float(v)) for v in (tk, *qk)) for tk, qk in zip(t, q)]
    (tmp_path / "arm.csv").write_text("\n".join(lines) + "\n")
    out = tmp_path / "arm.npz"
    assert cli.main(["convert", str(tmp_path / "arm.csv"), "--out", str(out), "--robot", "phantom"]) == 0
    pos, _ = poses_from_joints(phantom(), q)
    assert np.abs(load_trial(out).position - pos).max() < 1e-12


def test_convert_joint_state_bag(tmp_path, capsys):
    from test_readers import write_joint_bag

    from contactjax.kinematics import phantom

    t = np.arange(40) / 50.0
    q = 0.3 * np.cos(np.outer(t, np.arange(1, 7)))
    write_joint_bag(tmp_path / "js", t, q, list(phantom().joint_names), ros1=False)
    np.savez(tmp_path / "ref.npz", t=t, joints=q)
    out = tmp_path / "js.npz"
    assert cli.main(["convert", str(tmp_path / "js"), "--out", str(out), "--robot", "phantom"]) == 0
    _assert_same(load_trial(out), load_trial(tmp_path / "ref.npz", robot="phantom"))
    assert cli.main(["convert", str(tmp_path / "js"), "--out", str(out)]) == 2
    assert "--robot" in _one_line_error(capsys)


@pytest.mark.parametrize(
    "argv,expect",
    [
        (["rec.bag", "--topic", "/nope"], "topic '/nope': not in the bag; topics: /chatter"),
        (["rec.bag", "--topic", "/chatter"], "std_msgs/msg/String"),
        (["rec.bag", "--parent", "world", "--child", "gripper"], "frames present: world -> camera, world -> tool"),
        (["mm.csv"], "column 't': missing"),
        (["mm.csv", "--topic", "/tf"], "--topic does not apply to CSV"),
        (["ref.npz", "--robot", "nowhere.toml"], "robot file not found"),
        (["missing.csv"], "file not found"),
    ],
)
def test_convert_errors_one_line_exit_2(data, tmp_path, capsys, argv, expect):
    rc = cli.main(["convert", str(data / argv[0]), *argv[1:], "--out", str(tmp_path / "x.npz")])
    assert rc == 2
    line = _one_line_error(capsys)
    assert line.startswith("error: ") and expect in line, line
    assert not (tmp_path / "x.npz").exists()


def test_convert_out_must_be_npz(data, tmp_path, capsys):
    assert cli.main(["convert", str(data / "ref.npz"), "--out", str(tmp_path / "x.csv")]) == 2
    assert "must end in .npz" in _one_line_error(capsys)


def test_bad_columns_option_is_usage_error(data, tmp_path, capsys):
    with pytest.raises(SystemExit) as ei:
        cli.main(["convert", str(data / "mm.csv"), "--out", str(tmp_path / "x.npz"), "--columns", "time,t=x"])
    assert ei.value.code == 2
    assert "--columns" in capsys.readouterr().err


def test_analyze_bag_with_topic_and_isolated_failure(data, trial, tmp_path, capsys):
    out = tmp_path / "res"
    rc = cli.main(["analyze", str(data / "rec_ros2"), str(data / "other.bag"),
                   "--topic", "/tool_pose", "--out", str(out)])
    assert rc == 2  # other.bag has no /tool_pose; rec_ros2 is still analysed
    captured = capsys.readouterr()
    assert "other.bag: topic '/tool_pose': not in the bag" in captured.err
    assert "Traceback" not in captured.err
    res = json.loads((out / "rec_ros2.json").read_text())
    assert len(res["states"]) == trial.n_samples
    assert np.mean(np.asarray(res["states"]) == trial.state) > 0.8
    assert not (out / "other.json").exists()
