"""Tests for contactjax.io: trial contract loading, validation and atomic writing."""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

import numpy as np
import pytest

from contactjax import io as cio
from contactjax.io import (
    ResultError,
    Trial,
    TrialError,
    load_trial,
    make_trial,
    read_json,
    save_trial,
    write_json_atomic,
)

T = 100
RATE = 100.0


def _arrays(n: int = T, rate: float = RATE, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate + 3.0
    position = np.array([0.5, -0.1, 0.3]) + 0.01 * np.cumsum(rng.normal(size=(n, 3)), axis=0) / n
    q = np.array([1.0, 0.0, 0.0, 0.0]) + 0.1 * rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    state = rng.integers(1, 5, size=n)
    return {"t": t, "position": position, "quaternion": q, "state": state}


def _save_raw(path, **arrays):
    """Write arrays straight to an npz (bypassing save_trial's validation)."""
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return path


def _load_error(path) -> str:
    with pytest.raises(TrialError) as exc:
        load_trial(path)
    return str(exc.value)


def _bad_file(tmp_path, fname, **changes) -> str:
    """Save a valid trial with some keys replaced (None = drop key); return the error text."""
    arrays = _arrays()
    for k, v in changes.items():
        if v is None:
            arrays.pop(k)
        else:
            arrays[k] = v
    path = _save_raw(tmp_path / fname, **arrays)
    return _load_error(path)


# ---------------------------------------------------------------------- good paths


def test_round_trip_equal_arrays(tmp_path):
    a = _arrays()
    tr = make_trial(a["t"], a["position"], a["quaternion"], a["state"],
                    truth={"peg_radius": 0.004, "hole": [0.5, -0.1, 0.2]})
    path = tmp_path / "run01.npz"
    save_trial(path, tr)
    back = load_trial(path)
    np.testing.assert_array_equal(back.t, tr.t)
    np.testing.assert_array_equal(back.position, tr.position)
    np.testing.assert_array_equal(back.quaternion, tr.quaternion)
    np.testing.assert_array_equal(back.state, tr.state)
    assert back.t.dtype == np.float64 and back.position.dtype == np.float64
    assert back.quaternion.dtype == np.float64 and back.state.dtype == np.int64
    assert back.truth == {"peg_radius": 0.004, "hole": [0.5, -0.1, 0.2]}
    assert back.name == "run01"
    assert back.source == str(path)
    assert (tmp_path / "run01.truth.json").exists()
    # only the two files, no temp files left over
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run01.npz", "run01.truth.json"]


def test_round_trip_without_state_or_truth(tmp_path):
    a = _arrays()
    tr = make_trial(a["t"], a["position"], a["quaternion"])
    path = tmp_path / "nostate.npz"
    save_trial(path, tr)
    with np.load(path) as data:
        assert sorted(data.files) == ["position", "quaternion", "t"]
    back = load_trial(path)
    assert back.state is None and back.truth is None
    np.testing.assert_array_equal(back.position, tr.position)
    assert not (tmp_path / "nostate.truth.json").exists()


def test_properties_and_dtypes():
    a = _arrays()
    tr = make_trial(a["t"], a["position"].astype(np.float32), a["quaternion"],
                    a["state"].astype(np.float64), name="x")
    assert isinstance(tr, Trial)
    assert tr.n_samples == T
    assert tr.duration == pytest.approx((T - 1) / RATE)
    assert tr.rate == pytest.approx(RATE)
    assert tr.position.dtype == np.float64
    assert tr.state.dtype == np.int64
    assert tr.name == "x" and tr.source is None
    with pytest.raises(ValueError):
        tr.position[0, 0] = 1.0  # read-only
    assert "n_samples=100" in repr(tr)


def test_quaternion_slightly_off_is_normalised(tmp_path):
    a = _arrays()
    q = a["quaternion"] * (1 + 5e-4)
    path = _save_raw(tmp_path / "nearunit.npz", t=a["t"], position=a["position"], quaternion=q)
    tr = load_trial(path)
    np.testing.assert_allclose(np.linalg.norm(tr.quaternion, axis=1), 1.0, atol=1e-15)
    np.testing.assert_allclose(tr.quaternion, a["quaternion"], atol=1e-12)
    # sign is preserved (no canonicalisation)
    tr2 = make_trial(a["t"], a["position"], -q)
    np.testing.assert_allclose(tr2.quaternion, -a["quaternion"], atol=1e-12)


def test_unknown_keys_ignored_even_if_pickled(tmp_path):
    a = _arrays()
    path = _save_raw(tmp_path / "extra.npz", **a, notes=np.array([{"x": 1}], dtype=object),
                     force=np.zeros((T, 6)))
    tr = load_trial(path)
    assert tr.n_samples == T


def test_joints_ignored_when_pose_present(tmp_path):
    a = _arrays()
    path = _save_raw(tmp_path / "both.npz", **a, joints=np.zeros((T, 7)))
    assert load_trial(path).n_samples == T


def test_two_samples_is_enough():
    tr = make_trial([0.0, 0.01], np.zeros((2, 3)), [[1, 0, 0, 0], [1, 0, 0, 0]])
    assert tr.n_samples == 2 and tr.rate == pytest.approx(100.0)


def test_accepts_path_strings(tmp_path):
    a = _arrays()
    p = str(tmp_path / "s.npz")
    save_trial(p, make_trial(a["t"], a["position"], a["quaternion"]))
    assert load_trial(p).source == p


# ---------------------------------------------------------------------- bad files


def test_missing_key(tmp_path):
    msg = _bad_file(tmp_path, "nopos.npz", position=None)
    assert "nopos.npz" in msg
    assert "key 'position'" in msg
    assert "missing" in msg


def test_missing_several_keys_named(tmp_path):
    path = _save_raw(tmp_path / "only_t.npz", t=np.arange(5.0))
    msg = _load_error(path)
    assert "only_t.npz" in msg and "'position'" in msg and "'quaternion'" in msg
    assert "missing" in msg


def test_wrong_shape(tmp_path):
    msg = _bad_file(tmp_path, "shape.npz", position=np.zeros((T, 2)))
    assert "shape.npz" in msg and "key 'position'" in msg
    assert "(T, 3)" in msg and "(100, 2)" in msg


def test_length_mismatch(tmp_path):
    msg = _bad_file(tmp_path, "len.npz", quaternion=np.tile([1.0, 0, 0, 0], (T - 1, 1)))
    assert "len.npz" in msg and "key 'quaternion'" in msg and "99 rows" in msg


def test_object_array_saved_with_pickle(tmp_path):
    pos = np.empty((T, 3), dtype=object)
    pos[:] = 0.1
    msg = _bad_file(tmp_path, "pickled.npz", position=pos)
    assert "pickled.npz" in msg and "key 'position'" in msg
    assert "pickled object array" in msg


def test_nan_position(tmp_path):
    pos = _arrays()["position"].copy()
    pos[17, 1] = np.nan
    msg = _bad_file(tmp_path, "nanpos.npz", position=pos)
    assert "nanpos.npz" in msg and "key 'position'" in msg
    assert "row 17" in msg and "not finite" in msg


def test_inf_t(tmp_path):
    t = _arrays()["t"].copy()
    t[42] = np.inf
    msg = _bad_file(tmp_path, "inft.npz", t=t)
    assert "inft.npz" in msg and "key 't'" in msg
    assert "row 42" in msg and "not finite" in msg


def test_non_increasing_t(tmp_path):
    t = _arrays()["t"].copy()
    t[30] = t[28]  # goes backwards at index 30 (t[30] < t[29])
    msg = _bad_file(tmp_path, "backwards.npz", t=t)
    assert "backwards.npz" in msg and "key 't'" in msg
    assert "not strictly increasing at index 30" in msg
    assert "duplicate" not in msg


def test_duplicated_stamp(tmp_path):
    t = _arrays()["t"].copy()
    t[61] = t[60]
    msg = _bad_file(tmp_path, "dup.npz", t=t)
    assert "dup.npz" in msg and "key 't'" in msg
    assert "duplicated time stamp at index 61" in msg


def test_zero_quaternion(tmp_path):
    q = _arrays()["quaternion"].copy()
    q[5] = 0.0
    msg = _bad_file(tmp_path, "zeroq.npz", quaternion=q)
    assert "zeroq.npz" in msg and "key 'quaternion'" in msg
    assert "row 5 is a zero quaternion" in msg


def test_half_norm_quaternion(tmp_path):
    q = _arrays()["quaternion"].copy()
    q[17] *= 0.5
    msg = _bad_file(tmp_path, "halfq.npz", quaternion=q)
    assert "halfq.npz" in msg and "key 'quaternion'" in msg
    assert "row 17 has norm 0.5 (expected 1 within 1e-3)" in msg


def test_millimetre_positions(tmp_path):
    msg = _bad_file(tmp_path, "mm.npz", position=_arrays()["position"] * 1000.0)
    assert "mm.npz" in msg and "key 'position'" in msg
    assert "millimetres" in msg


@pytest.mark.parametrize("bad", [0, 5])
def test_state_out_of_range(tmp_path, bad):
    s = _arrays()["state"].copy()
    s[9] = bad
    msg = _bad_file(tmp_path, f"state{bad}.npz", state=s)
    assert f"state{bad}.npz" in msg and "key 'state'" in msg
    assert f"row 9 is {bad}" in msg and "1..4" in msg


def test_state_not_integer(tmp_path):
    s = _arrays()["state"].astype(np.float64)
    s[3] = 1.5
    msg = _bad_file(tmp_path, "statefrac.npz", state=s)
    assert "statefrac.npz" in msg and "key 'state'" in msg and "row 3 is 1.5" in msg


def test_one_sample_trial(tmp_path):
    path = _save_raw(tmp_path / "one.npz", t=np.array([0.0]), position=np.zeros((1, 3)),
                     quaternion=np.array([[1.0, 0, 0, 0]]))
    msg = _load_error(path)
    assert "one.npz" in msg and "key 't'" in msg and "at least 2 samples" in msg


def test_truncated_file(tmp_path):
    a = _arrays()
    path = tmp_path / "cut.npz"
    save_trial(path, make_trial(a["t"], a["position"], a["quaternion"], a["state"]))
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])
    msg = _load_error(path)
    assert "cut.npz" in msg
    assert "truncated" in msg


@pytest.mark.parametrize("frac", [0.1, 0.3, 0.5, 0.7, 0.9, 0.99])
def test_truncated_anywhere_gives_trial_error(tmp_path, frac):
    a = _arrays()
    path = tmp_path / "cut2.npz"
    save_trial(path, make_trial(a["t"], a["position"], a["quaternion"], a["state"]))
    raw = path.read_bytes()
    path.write_bytes(raw[: int(len(raw) * frac)])
    msg = _load_error(path)  # never a raw numpy/zipfile exception
    assert "cut2.npz" in msg


def test_corrupt_member_data(tmp_path):
    a = _arrays()
    path = tmp_path / "flip.npz"
    save_trial(path, make_trial(a["t"], a["position"], a["quaternion"]))
    raw = bytearray(path.read_bytes())
    i = raw.find(b"\x93NUMPY")  # first member's array header
    raw[i + 200: i + 260] = b"\xff" * 60  # clobber data bytes -> CRC mismatch
    path.write_bytes(bytes(raw))
    msg = _load_error(path)
    assert "flip.npz" in msg and "key '" in msg and "corrupt" in msg


def test_non_npz_text_file(tmp_path):
    path = tmp_path / "notes.npz"
    path.write_text("t,x,y,z\n0,1,2,3\n")
    msg = _load_error(path)
    assert "notes.npz" in msg and "not an .npz archive" in msg


def test_npy_file_refused(tmp_path):
    path = tmp_path / "single.npz"
    with open(path, "wb") as fh:
        np.save(fh, np.zeros(3))
    msg = _load_error(path)
    assert "single.npz" in msg and ".npy" in msg


def test_empty_file(tmp_path):
    path = tmp_path / "empty.npz"
    path.write_bytes(b"")
    msg = _load_error(path)
    assert "empty.npz" in msg and "empty" in msg


def test_missing_file(tmp_path):
    msg = _load_error(tmp_path / "ghost.npz")
    assert "ghost.npz" in msg and "not found" in msg


def test_directory_refused(tmp_path):
    d = tmp_path / "adir.npz"
    d.mkdir()
    msg = _load_error(d)
    assert "adir.npz" in msg and "directory" in msg


def test_joints_only_file(tmp_path):
    a = _arrays()
    path = _save_raw(tmp_path / "arm.npz", t=a["t"], joints=np.zeros((T, 7)))
    msg = _load_error(path)
    assert "arm.npz" in msg and "key 'joints'" in msg
    assert "forward kinematics" in msg and "robot" in msg  # no robot= given


def test_bad_truth_json(tmp_path):
    a = _arrays()
    path = _save_raw(tmp_path / "peg.npz", **a)
    (tmp_path / "peg.truth.json").write_text('{"radius": 0.004,,}')
    msg = _load_error(path)
    assert "peg.truth.json" in msg and "invalid JSON" in msg and "line 1" in msg
    assert "peg.npz" in msg and "'truth'" in msg


def test_truth_json_not_object(tmp_path):
    a = _arrays()
    path = _save_raw(tmp_path / "peg2.npz", **a)
    (tmp_path / "peg2.truth.json").write_text("[1, 2]")
    msg = _load_error(path)
    assert "peg2.truth.json" in msg and "JSON object" in msg


def test_big_gap_in_sampling(tmp_path):
    t = _arrays()["t"].copy()
    t[50:] += 0.5  # 0.51 s step at index 49 -> 50 with a 0.01 s median step
    msg = _bad_file(tmp_path, "gap.npz", t=t)
    assert "gap.npz" in msg and "key 't'" in msg
    assert "irregular sampling" in msg and "t[49]" in msg and "t[50]" in msg
    assert "51x" in msg


def test_moderate_jitter_accepted():
    a = _arrays()
    t = a["t"].copy()
    t[50:] += 0.03  # step 4x the median: allowed
    assert make_trial(t, a["position"], a["quaternion"]).n_samples == T


# ---------------------------------------------------------------------- in-memory inputs


@pytest.mark.parametrize(
    "key,value,needle",
    [
        ("position", np.full((T, 3), "a"), "string array"),
        ("quaternion", np.ones((T, 4), dtype=complex), "complex array"),
        ("t", np.array([object()] * T), "object array"),
        ("position", np.ones((T, 3), dtype=bool), "boolean array"),
        ("state", np.array(["1"] * T), "string array"),
    ],
)
def test_make_trial_rejects_non_numeric(key, value, needle):
    a = _arrays()
    a[key] = value
    with pytest.raises(TrialError) as exc:
        make_trial(a["t"], a["position"], a["quaternion"], a["state"])
    msg = str(exc.value)
    assert msg.startswith("<array input>: ")
    assert f"key '{key}'" in msg and needle in msg


def test_make_trial_uses_source_in_messages():
    a = _arrays()
    with pytest.raises(TrialError) as exc:
        make_trial(a["t"], a["position"] * 1000, a["quaternion"], source="lab/x.npz")
    assert str(exc.value).startswith("lab/x.npz: key 'position': ")


def test_make_trial_t_wrong_ndim():
    a = _arrays()
    with pytest.raises(TrialError, match=r"<array input>: key 't': expected shape \(T,\)"):
        make_trial(a["t"][:, None], a["position"], a["quaternion"])


def test_make_trial_truth_must_be_dict():
    a = _arrays()
    with pytest.raises(TrialError, match="key 'truth'"):
        make_trial(a["t"], a["position"], a["quaternion"], truth=[1, 2])


def test_trial_error_is_value_error():
    assert issubclass(TrialError, ValueError) and issubclass(ResultError, ValueError)


# ---------------------------------------------------------------------- JSON helpers


def test_write_json_atomic_converts_numpy(tmp_path):
    path = tmp_path / "res.json"
    obj = {
        "a": np.float32(1.5),
        "b": np.int64(3),
        "c": np.arange(3),
        "d": [np.bool_(True), (np.float64(2.0), np.zeros((2, 2)))],
        np.int64(7): "numpy key",
    }
    write_json_atomic(path, obj)
    text = path.read_text()
    assert text.startswith("{\n \"a\"")  # indent=1
    back = json.loads(text)
    assert back == {"a": 1.5, "b": 3, "c": [0, 1, 2], "d": [True, [2.0, [[0.0, 0.0], [0.0, 0.0]]]],
                    "7": "numpy key"}
    assert read_json(path) == back
    assert [p.name for p in tmp_path.iterdir()] == ["res.json"]


def _random_json_value(rng, depth=0):
    """Nested dicts and lists of everything write_json_atomic may meet (numpy values too)."""
    k = rng.integers(0, 12 if depth < 4 else 6)
    if k == 0:
        return float(rng.choice([0.0, -0.0, 1e-300, 1e300, np.nan, np.inf, -np.inf, rng.normal()]))
    if k == 1:
        return int(rng.integers(-10**12, 10**12))
    if k == 2:
        return [True, False, None, "a, b", "new\nline", "\u00e9\u2603 \"q\""][rng.integers(0, 6)]
    if k == 3:
        return np.float64(rng.normal()) if rng.random() < 0.5 else np.int64(rng.integers(-9, 9))
    if k == 4:
        return rng.normal(size=rng.integers(0, 4)).round(3)
    if k == 5:
        return np.float32(rng.normal())
    if k in (6, 7):  # a long list of plain numbers, NaN among them, as a per-sample trace
        x = rng.normal(size=rng.integers(0, 40)) * 10.0 ** rng.integers(-9, 9)
        x[rng.random(x.shape) < 0.1] = np.nan
        out = x.tolist()
        return out + [1, True, None] if rng.random() < 0.5 else out
    n = int(rng.integers(0, 5))
    if k in (8, 9):
        return [_random_json_value(rng, depth + 1) for _ in range(n)] if k == 8 else tuple(
            _random_json_value(rng, depth + 1) for _ in range(n))
    keys = [f"k{i}" for i in range(n)] + ([3, 1.5, True, None] if k == 11 else [])
    return {key: _random_json_value(rng, depth + 1) for key in keys}


def test_dumps_indent1_is_json_dumps_indent1_character_for_character():
    """The fast writer against the standard library's own ``indent=1`` output."""
    rng = np.random.default_rng(0)
    values = [_random_json_value(rng) for _ in range(300)]
    values += [{}, [], (), {"a": {}}, {"a": []}, [[], {}], 1.0, "x", None, [1.5, -2, False],
               {"deep": {"er": [[1.0, 2.0], [3.0, float("nan")]]}}]
    kinds = set()
    for v in values:
        kinds.add(type(v).__name__)
        assert cio.dumps_indent1(v) == json.dumps(v, indent=1, default=cio._json_default), v
    assert {"dict", "list", "tuple", "float"} <= kinds


def test_result_to_dict_turns_numpy_into_plain_json_and_non_finite_into_null():
    """Result.to_dict against an element-by-element conversion written here."""
    from contactjax.results import Result

    def reference(x):
        if isinstance(x, dict):
            return {str(k): reference(v) for k, v in x.items()}
        if isinstance(x, (list, tuple, np.ndarray)):
            return [reference(v) for v in x]
        if isinstance(x, (bool, np.bool_)):
            return bool(x)
        if isinstance(x, (int, np.integer)):
            return int(x)
        if isinstance(x, (float, np.floating)):
            return float(x) if np.isfinite(x) else None
        return x

    rng = np.random.default_rng(1)
    trace = rng.normal(size=50)
    trace[[3, 17]] = [np.nan, -np.inf]
    diag = {
        "face_gap": trace, "finite": rng.normal(size=(4, 3)), "f32": trace.astype(np.float32),
        "nested_bad": np.array([[1.0, np.inf], [np.nan, 2.0]]), "ints": np.arange(5, dtype=np.int32),
        "flags": np.array([True, False]), "scalar": np.float64(np.nan), "n": np.int64(4),
        "list": [1.0, float("nan"), 2, None, np.float32(3.0), "s"], "empty": np.zeros(0),
    }
    res = Result(name="t", states=np.array([1, 2, 2, 4]), properties={"peg_radius": np.float64(0.005),
                 "hole_center": np.array([0.1, np.nan, 0.3])}, uncertainties={"peg_radius": float("inf")},
                 passes={"hmm1": np.array([0, 2, 2, 0])}, diagnostics=diag, config={"window_s": 0.5})
    got = res.to_dict()
    want = reference({"name": "t", "states": [1, 2, 2, 4], "properties": res.properties,
                      "uncertainties": res.uncertainties, "passes": res.passes, "config": res.config,
                      "timings": {}, "diagnostics": diag})
    assert got == want
    assert got["diagnostics"]["face_gap"][3] is None and got["diagnostics"]["nested_bad"][1][0] is None
    # plain Python types only: what json writes without a default hook
    assert json.loads(json.dumps(got, allow_nan=False)) == got
    assert type(got["diagnostics"]["ints"][0]) is int and type(got["diagnostics"]["flags"][0]) is bool
    assert "diagnostics" not in res.to_dict(diagnostics=False)


def test_write_json_atomic_failure_keeps_old_file(tmp_path):
    path = tmp_path / "keep.json"
    write_json_atomic(path, {"v": 1})

    class Unserialisable:
        pass

    with pytest.raises(TypeError):
        write_json_atomic(path, {"v": Unserialisable()})
    assert read_json(path) == {"v": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["keep.json"]


def test_save_trial_failure_keeps_old_file(tmp_path, monkeypatch):
    a = _arrays()
    tr = make_trial(a["t"], a["position"], a["quaternion"])
    path = tmp_path / "atomic.npz"
    save_trial(path, tr)
    before = path.read_bytes()

    def boom(fh, **arrays):
        fh.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(cio.np, "savez", boom)
    with pytest.raises(OSError, match="disk full"):
        save_trial(path, tr)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["atomic.npz"]


def test_save_trial_uses_os_replace(tmp_path, monkeypatch):
    calls = []
    real = os.replace

    def spy(src, dst):
        calls.append((os.path.dirname(os.fspath(src)), os.fspath(dst)))
        return real(src, dst)

    monkeypatch.setattr(cio.os, "replace", spy)
    a = _arrays()
    path = tmp_path / "r.npz"
    save_trial(path, make_trial(a["t"], a["position"], a["quaternion"], truth={"k": 1}))
    assert calls == [(str(tmp_path), str(path)), (str(tmp_path), str(tmp_path / "r.truth.json"))]


def test_read_json_errors(tmp_path):
    with pytest.raises(ResultError, match="nothere.json: file not found"):
        read_json(tmp_path / "nothere.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{\n \"a\": nope\n}")
    with pytest.raises(ResultError, match=r"bad\.json: invalid JSON at line 2 column 7"):
        read_json(bad)
    arr = tmp_path / "arr.json"
    arr.write_text("[1]")
    with pytest.raises(ResultError, match=r"arr\.json: expected a JSON object"):
        read_json(arr)


# ---------------------------------------------------------------------- hardening (issue 6)


@pytest.mark.parametrize("scale,needle", [(1000.0, "milliseconds"), (1e6, "milliseconds"),
                                          (1e-4, "minutes or hours")])
def test_time_not_in_seconds_refused(tmp_path, scale, needle):
    msg = _bad_file(tmp_path, "units.npz", t=_arrays()["t"] * scale)
    assert "units.npz" in msg and "key 't'" in msg and "median sampling rate" in msg
    assert needle in msg and "seconds" in msg


def test_rate_limits_are_inclusive_of_the_contract_range():
    a = _arrays()
    for rate in (cio.MIN_RATE_HZ * 1.01, 25.0, 1000.0, cio.MAX_RATE_HZ * 0.99):
        t = np.arange(T) / rate
        assert make_trial(t, a["position"], a["quaternion"]).rate == pytest.approx(rate)


def test_time_step_overflow_refused():
    a = _arrays(n=3)
    with pytest.raises(TrialError, match=r"key 't': step t\[1\] - t\[0\] overflows"):
        make_trial([-1e308, 1e308, 1.5e308], a["position"], a["quaternion"])


def test_millimetres_near_origin_refused_by_span(tmp_path):
    p = _arrays()["position"]
    p = (p - p.mean(axis=0)) * 1000.0 * 20  # median |x| small, but spans tens of "metres"
    assert np.median(np.abs(p)) < cio.MAX_MEDIAN_ABS_POSITION_M
    msg = _bad_file(tmp_path, "mm0.npz", position=p)
    assert "key 'position'" in msg and "spans" in msg and "millimetres" in msg


def test_huge_position_values_refused_without_warnings():
    a = _arrays()
    p = a["position"].copy()
    p[:, 0] = np.where(np.arange(T) % 2, 1e308, -1e308)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(TrialError, match="key 'position'"):
            make_trial(a["t"], p, a["quaternion"])


def test_check_trial_validates_a_directly_built_trial():
    a = _arrays()
    good = Trial(t=a["t"], position=a["position"], quaternion=a["quaternion"] * 1.0005,
                 name="raw", source="raw.npz")
    out = cio.check_trial(good)
    np.testing.assert_allclose(np.linalg.norm(out.quaternion, axis=1), 1.0, atol=1e-12)
    assert out.source == "raw.npz" and out.name == "raw"
    bad = Trial(t=a["t"][::-1].copy(), position=a["position"], quaternion=a["quaternion"],
                source="raw.npz")
    with pytest.raises(TrialError, match=r"raw\.npz: key 't': not strictly increasing"):
        cio.check_trial(bad)
    with pytest.raises(TypeError, match="expected a contactjax Trial"):
        cio.check_trial({"t": a["t"]})


def test_header_promising_more_data_than_stored(tmp_path):
    import io as stdio
    import zipfile

    a = _arrays()
    raw = stdio.BytesIO()
    np.save(raw, a["t"])
    b = raw.getvalue().replace(f"({T},)".encode(), f"({T * 1000},)".encode())
    path = tmp_path / "short_member.npz"
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("t.npy", b)
        for k in ("position", "quaternion"):
            m = stdio.BytesIO()
            np.save(m, a[k])
            z.writestr(f"{k}.npy", m.getvalue())
    msg = _load_error(path)
    assert "short_member.npz" in msg and "key 't'" in msg and "header promises" in msg


def _open_files_on(path) -> int:
    fd_dir = Path("/proc/self/fd")
    return sum(1 for f in fd_dir.iterdir() if os.path.realpath(f) == os.path.realpath(path))


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="needs /proc/self/fd")
def test_failed_loads_close_the_file(tmp_path):
    """numpy leaks its handle on an unreadable zip directory; load_trial must not."""
    good = tmp_path / "g.npz"
    save_trial(good, make_trial(**{k: v for k, v in _arrays().items() if k != "state"}))
    data = good.read_bytes()
    bad = tmp_path / "cut.npz"
    bad.write_bytes(data[: len(data) // 2])
    errors = []
    for _ in range(3):
        try:
            load_trial(bad)
        except TrialError as e:
            errors.append(e)  # keep the exceptions (and their frames) alive
    assert len(errors) == 3 and "corrupt or truncated" in str(errors[0])
    assert _open_files_on(bad) == 0
