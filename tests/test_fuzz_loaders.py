"""Fuzz tests (hypothesis) of the trial loaders: bad bytes in, only documented errors out.

``load_trial`` (and ``make_trial``, and the CSV reader ``readers.read_csv``)
may either return a valid :class:`Trial` or raise :class:`TrialError` (the CSV
reader's ``ReaderError`` is a subclass). Any other exception is a bug. When a
trial is returned it must satisfy the contract: finite float64 arrays, ``t``
strictly increasing, unit quaternions, labels in 1..4.

Inputs: random bytes, random bytes behind a zip signature, real trial files cut
at random points or with random bytes overwritten, and random ``.npz``
contents (random keys, dtypes incl. object/str/complex/bool, shapes and values
incl. NaN/inf). Example counts are bounded so the file runs in a few seconds;
``benchmarks/fuzz_loaders.py`` runs the same generators for many more examples.
"""

from __future__ import annotations

import io
import os
import tempfile
import warnings
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from contactjax.io import QUAT_NORM_TOL, TrialError, load_trial, make_trial

#: ``CONTACTJAX_FUZZ_EXAMPLES=N`` (set by benchmarks/fuzz_loaders.py) runs N random
#: examples per test instead of the 60 fixed (derandomised) ones of the CI run.
_N_ENV = os.environ.get("CONTACTJAX_FUZZ_EXAMPLES")
SETTINGS = settings(
    max_examples=int(_N_ENV) if _N_ENV else 60,
    deadline=None,
    suppress_health_check=list(HealthCheck),
    derandomize=not _N_ENV,
    database=None,
)

#: outcome counts over the run: "trial" (accepted) or the error class name
OUTCOMES: Counter = Counter()

_TMP = Path(tempfile.mkdtemp(prefix="cj-fuzz-"))


# --------------------------------------------------------------------------- helpers


def good_arrays(n: int = 60, rate: float = 100.0, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate
    p = np.array([0.4, 0.1, 0.2]) + 1e-3 * np.cumsum(rng.normal(size=(n, 3)), axis=0)
    q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)) + 0.05 * rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return {"t": t, "position": p, "quaternion": q, "state": rng.integers(1, 5, n)}


def good_npz_bytes(compressed: bool = False) -> bytes:
    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **good_arrays())
    return buf.getvalue()


def check_contract(tr) -> None:
    """A returned trial must satisfy the documented contract."""
    T = tr.t.shape[0]
    assert T >= 2 and tr.t.dtype == np.float64
    assert tr.position.shape == (T, 3) and tr.quaternion.shape == (T, 4)
    assert np.all(np.isfinite(tr.t)) and np.all(np.isfinite(tr.position))
    assert np.all(np.isfinite(tr.quaternion))
    assert np.all(np.diff(tr.t) > 0)
    assert np.allclose(np.linalg.norm(tr.quaternion, axis=1), 1.0, atol=1e-12)
    if tr.state is not None:
        assert tr.state.shape == (T,) and np.all((tr.state >= 1) & (tr.state <= 4))


def load_bytes(data: bytes, suffix: str = ".npz"):
    """Write ``data`` to a fresh file and load it: a Trial, or None on TrialError."""
    fd, name = tempfile.mkstemp(dir=_TMP, suffix=suffix)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
    try:
        return load_path(Path(name))
    finally:
        os.unlink(name)


def load_path(path: Path, loader=load_trial):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a RuntimeWarning from numpy is a bug too
        try:
            tr = loader(path)
        except TrialError as e:
            msg = str(e)
            assert msg and str(path) in msg, msg  # the message names the file
            OUTCOMES[type(e).__name__] += 1
            return None
    check_contract(tr)
    OUTCOMES["trial"] += 1
    return tr


# --------------------------------------------------------------------------- strategies

_DTYPES = [
    np.float64, np.float32, np.float16, np.int64, np.int32, np.int8, np.uint8, np.uint64,
    np.bool_, np.complex128, "U8", "S4", object,
]
_SPECIALS = [np.nan, np.inf, -np.inf, 0.0, -0.0, 1e308, -1e308, 1e-310, 1.0, 1000.0]


@st.composite
def random_array(draw, n_hint: int):
    """A random array: shape often (n,), (n, 3) or (n, 4); values mixed with specials."""
    dtype = draw(st.sampled_from(_DTYPES))
    n = draw(st.sampled_from([n_hint, n_hint, 0, 1, 2, n_hint - 1]))
    shape = draw(
        st.sampled_from([(n,), (n, 3), (n, 4), (n, 1), (), (n, 3, 1), (n, 2)])
    )
    size = int(np.prod(shape))
    vals = draw(
        st.lists(
            st.one_of(st.floats(-2.0, 2.0), st.sampled_from(_SPECIALS), st.integers(-5, 300)),
            min_size=size, max_size=size,
        )
    )
    base = np.asarray(vals, dtype=np.float64).reshape(shape)
    if dtype is object:
        a = np.empty(shape, dtype=object)
        a.reshape(-1)[:] = list(base.reshape(-1))
        return a
    with np.errstate(all="ignore"):
        if np.dtype(dtype).kind in "iub":
            return np.nan_to_num(base, nan=0, posinf=1, neginf=-1).astype(np.int64).astype(dtype)
        return base.astype(dtype)


@st.composite
def mutated_good(draw):
    """A valid trial with one or two keys replaced by random arrays or dropped."""
    a = good_arrays(n=draw(st.integers(2, 40)))
    n = a["t"].shape[0]
    for _ in range(draw(st.integers(1, 2))):
        key = draw(st.sampled_from(["t", "position", "quaternion", "state", "joints", "extra"]))
        action = draw(st.sampled_from(["replace", "drop", "tweak"]))
        if action == "drop":
            a.pop(key, None)
        elif action == "replace":
            a[key] = draw(random_array(n))
        elif key in a and np.asarray(a[key]).dtype.kind in "iuf":
            x = np.array(a[key], dtype=np.float64)
            if x.size:
                i = draw(st.integers(0, x.size - 1))
                x.reshape(-1)[i] = draw(st.sampled_from(_SPECIALS + [x.reshape(-1)[i] * 1.5]))
            a[key] = x
    return a


# --------------------------------------------------------------------------- tests


@SETTINGS
@given(st.binary(max_size=600))
def test_random_bytes(data):
    assert load_bytes(data) is None


@SETTINGS
@given(st.binary(max_size=400))
def test_random_bytes_behind_zip_signature(data):
    assert load_bytes(b"PK\x03\x04" + data) is None


@SETTINGS
@given(st.floats(0.0, 1.0, exclude_max=True), st.booleans())
def test_truncated_real_files(frac, compressed):
    b = good_npz_bytes(compressed)
    assert load_bytes(b[: int(len(b) * frac)]) is None


@SETTINGS
@given(st.data(), st.booleans())
def test_overwritten_bytes_in_real_files(data, compressed):
    """Random bytes written over a real file: a Trial (if the damage missed the data,
    or produced valid values) or a TrialError, never anything else."""
    b = bytearray(good_npz_bytes(compressed))
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(b) - 1))
        chunk = data.draw(st.binary(min_size=1, max_size=16))
        b[i : i + len(chunk)] = chunk
    load_bytes(bytes(b[: len(good_npz_bytes(compressed)) + 8]))


@SETTINGS
@given(mutated_good())
def test_random_npz_contents(arrays):
    fd, name = tempfile.mkstemp(dir=_TMP, suffix=".npz")
    with os.fdopen(fd, "wb") as fh:
        np.savez(fh, **arrays)  # pickles object arrays: the loader must refuse them
    try:
        tr = load_path(Path(name))
    finally:
        os.unlink(name)
    if tr is not None:
        ref = {k: np.asarray(arrays[k], dtype=np.float64) for k in ("t", "position")}
        np.testing.assert_array_equal(tr.t, ref["t"])
        np.testing.assert_array_equal(tr.position, ref["position"])


@SETTINGS
@given(mutated_good())
def test_make_trial_on_random_arrays(arrays):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            tr = make_trial(
                arrays.get("t"), arrays.get("position"), arrays.get("quaternion"), arrays.get("state")
            )
        except TrialError as e:
            assert "<array input>" in str(e)
            OUTCOMES[type(e).__name__] += 1
            return
    check_contract(tr)
    OUTCOMES["trial"] += 1


def test_object_array_never_unpickled(tmp_path):
    """A pickle payload inside the npz must not run: loading refuses before unpickling."""
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    a = good_arrays()
    obj = np.empty(a["t"].shape[0], dtype=object)
    obj[:] = [Evil()] + [0.0] * (obj.shape[0] - 1)
    a["t"] = obj
    path = tmp_path / "evil.npz"
    with open(path, "wb") as fh:
        np.savez(fh, **a)
    with pytest.raises(TrialError, match="pickled object array"):
        load_trial(path)
    assert not marker.exists()


def test_quaternion_tolerance_boundary():
    """Rows just inside the tolerance are normalised, just outside refused."""
    a = good_arrays()
    for s, ok in ((1 + 0.9 * QUAT_NORM_TOL, True), (1 + 1.1 * QUAT_NORM_TOL, False),
                  (1 - 0.9 * QUAT_NORM_TOL, True), (1 - 1.1 * QUAT_NORM_TOL, False)):
        q = a["quaternion"].copy()
        q[5] *= s
        if ok:
            check_contract(make_trial(a["t"], a["position"], q))
        else:
            with pytest.raises(TrialError, match=r"key 'quaternion': row 5 has norm"):
                make_trial(a["t"], a["position"], q)


def test_huge_header_refused_before_allocation(tmp_path):
    """A member whose header promises terabytes is refused without allocating them."""
    import zipfile

    raw = io.BytesIO()
    np.save(raw, np.zeros(10))
    hdr = raw.getvalue().replace(b"(10,)", b"(10000000000000,)")
    path = tmp_path / "bomb.npz"
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("t.npy", hdr)
        z.writestr("position.npy", raw.getvalue())
        z.writestr("quaternion.npy", raw.getvalue())
    with pytest.raises(TrialError, match=r"key 't': corrupt or truncated data: header promises"):
        load_trial(path)


# --------------------------------------------------------------------------- CSV reader

readers = pytest.importorskip("contactjax.readers")

_CSV_HEADER = "t,x,y,z,qw,qx,qy,qz,state"


def good_csv_text(n: int = 40) -> str:
    a = good_arrays(n)
    rows = [_CSV_HEADER]
    for i in range(n):
        vals = [a["t"][i], *a["position"][i], *a["quaternion"][i]]
        rows.append(",".join(f"{v:.17g}" for v in vals) + f",{a['state'][i]}")
    return "\n".join(rows) + "\n"


def load_csv_text(text: str | bytes):
    data = text.encode("utf-8", "surrogatepass") if isinstance(text, str) else text
    fd, name = tempfile.mkstemp(dir=_TMP, suffix=".csv")
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
    try:
        return load_path(Path(name), readers.read_csv)
    finally:
        os.unlink(name)


_CELLS = st.one_of(
    st.sampled_from(["nan", "inf", "-inf", "", " ", "1e999", "0x1p3", "1,5", '"', "NaN", "1e-320",
                     "abc", "1.0.0", "+", "-", "1_000", "∞", "\x00", "4", "0", "5", "2.5"]),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.text(max_size=6),
)


@SETTINGS
@given(st.binary(max_size=400))
def test_csv_random_bytes(data):
    load_csv_text(data)  # a Trial or a TrialError, nothing else


@SETTINGS
@given(st.text(max_size=300))
def test_csv_random_text(text):
    load_csv_text(text)


@SETTINGS
@given(st.data())
def test_csv_cells_and_lines_mutated(data):
    lines = good_csv_text().splitlines()
    for _ in range(data.draw(st.integers(1, 3))):
        i = data.draw(st.integers(0, len(lines) - 1))
        what = data.draw(st.sampled_from(["cell", "drop_line", "cut_line", "drop_column"]))
        if what == "cell":
            cells = lines[i].split(",")
            j = data.draw(st.integers(0, len(cells) - 1))
            cells[j] = data.draw(_CELLS)
            lines[i] = ",".join(cells)
        elif what == "drop_line" and len(lines) > 1:
            lines.pop(i)
        elif what == "cut_line":
            lines[i] = lines[i][: data.draw(st.integers(0, len(lines[i])))]
        else:
            j = data.draw(st.integers(0, 8))
            lines = [",".join(c for k, c in enumerate(ln.split(",")) if k != j) for ln in lines]
    load_csv_text("\n".join(lines) + "\n")


@SETTINGS
@given(st.floats(0.0, 1.0, exclude_max=True))
def test_csv_truncated(frac):
    text = good_csv_text()
    load_csv_text(text[: int(len(text) * frac)])


def test_csv_missing_column_named():
    text = good_csv_text().replace("qz", "quat_z")
    with pytest.raises(TrialError, match="qz"):
        load_csv_text_raising(text)


def load_csv_text_raising(text: str):
    fd, name = tempfile.mkstemp(dir=_TMP, suffix=".csv")
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    try:
        return readers.read_csv(name)
    finally:
        os.unlink(name)
