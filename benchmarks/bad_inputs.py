"""Run ``contactjax analyze`` on a catalogue of bad inputs and tabulate what it says.

Each bad trial file is written to a temporary folder, analysed by the real
command line in a subprocess (``contactjax analyze FILE --out DIR``) and the
script prints a markdown table: input, the message on stderr, the exit status
and whether a Python traceback appeared. Every row should read exit status 2,
one clear line naming the file, key and problem, and no traceback.

    python benchmarks/bad_inputs.py            # the table on stdout
    python benchmarks/bad_inputs.py --keep DIR # keep the bad files in DIR

The script exits 1 if any case exits with a status other than 2, prints a
traceback, or prints more than one line of error text.
"""

from __future__ import annotations

import argparse
import io
import pickle
import shutil
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

import numpy as np

T = 200
RATE = 100.0


def good_arrays(n: int = T, rate: float = RATE) -> dict:
    """A valid trial (free-space wander above a plane): t, position (m), quaternion."""
    rng = np.random.default_rng(0)
    t = np.arange(n) / rate
    position = np.array([0.5, -0.1, 0.3]) + 0.002 * np.cumsum(rng.normal(size=(n, 3)), axis=0)
    q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)) + 0.01 * rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return {"t": t, "position": position, "quaternion": q, "state": np.ones(n, np.int64)}


def _npz(path: Path, **arrays) -> None:
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)


def _changed(**changes):
    """Builder: a good trial with keys replaced (``None`` drops the key)."""

    def build(path: Path) -> None:
        a = good_arrays()
        for k, v in changes.items():
            if v is None:
                a.pop(k, None)
            else:
                a[k] = v(a) if callable(v) else v
        _npz(path, **a)

    return build


def _bytes(data: bytes):
    def build(path: Path) -> None:
        path.write_bytes(data)

    return build


def _truncated(frac: float):
    def build(path: Path) -> None:
        buf = io.BytesIO()
        np.savez(buf, **good_arrays())
        b = buf.getvalue()
        path.write_bytes(b[: int(len(b) * frac)])

    return build


def _corrupt_member(path: Path) -> None:
    buf = io.BytesIO()
    np.savez_compressed(buf, **good_arrays())
    b = bytearray(buf.getvalue())
    # flip bytes in the middle of the first member's compressed data
    mid = 200
    for i in range(mid, mid + 64):
        b[i] ^= 0xFF
    path.write_bytes(bytes(b))


def _pickled_object_array(path: Path) -> None:
    a = good_arrays()
    obj = np.empty(T, dtype=object)
    obj[:] = [row for row in a["position"]]
    a["position"] = obj
    with open(path, "wb") as fh:
        np.savez(fh, **a)  # np.savez pickles object arrays


def _plain_pickle(path: Path) -> None:
    path.write_bytes(pickle.dumps(good_arrays()))


def _npy(path: Path) -> None:
    with open(path, "wb") as fh:
        np.save(fh, good_arrays()["position"])


def _zip_not_npz(path: Path) -> None:
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("readme.txt", "hello")


def _garbage_member(path: Path) -> None:
    a = good_arrays()
    with zipfile.ZipFile(path, "w") as z:
        for k in ("position", "quaternion"):
            b = io.BytesIO()
            np.save(b, a[k])
            z.writestr(f"{k}.npy", b.getvalue())
        z.writestr("t.npy", b"\x93NUMPY garbage header that is not a header")


def _with_truth(text: str):
    def build(path: Path) -> None:
        _npz(path, **good_arrays())
        path.with_name(path.stem + ".truth.json").write_text(text)

    return build


def _q_scaled(s: float, row: int = 17):
    def f(a):
        q = a["quaternion"].copy()
        q[row] *= s
        return q

    return f


def _set(key: str, row: int, value):
    def f(a):
        x = a[key].astype(float).copy()
        x[row] = value
        return x

    return f


def _jitter_t(a):
    t = a["t"].copy()
    t[100:] += 0.2  # one 0.21 s gap in 0.01 s sampling
    return t


def _swap_t(a):
    t = a["t"].copy()
    t[50], t[51] = t[51], t[50]
    return t


def _dup_t(a):
    t = a["t"].copy()
    t[60] = t[59]
    return t


def _csv(text: str):
    def build(path: Path) -> None:
        path.write_text(text)

    build.suffix = ".csv"
    return build


def _good_csv(n: int = T, scale: float = 1.0) -> str:
    a = good_arrays(n)
    a["position"] = a["position"] * scale
    rows = ["t,x,y,z,qw,qx,qy,qz"]
    for i in range(n):
        rows.append(",".join(f"{v:.10g}" for v in (a["t"][i], *a["position"][i], *a["quaternion"][i])))
    return "\n".join(rows) + "\n"


#: (label, builder, extra CLI args); builders write one file at the path given
CASES = [
    ("zero-byte file", _bytes(b""), []),
    ("random bytes", _bytes(np.random.default_rng(1).bytes(300)), []),
    ("text file named .npz", _bytes(b"t,x,y,z\n0,1,2,3\n"), []),
    ("plain pickle of a dict", _plain_pickle, []),
    ("single .npy array", _npy, []),
    ("zip without .npy members", _zip_not_npz, []),
    ("npz truncated to 50%", _truncated(0.5), []),
    ("npz truncated to 99%", _truncated(0.99), []),
    ("npz with corrupted compressed data", _corrupt_member, []),
    ("npz member with garbage .npy header", _garbage_member, []),
    ("pickled object array in 'position'", _pickled_object_array, []),
    ("missing key 'quaternion'", _changed(quaternion=None), []),
    ("empty npz (no keys)", _changed(t=None, position=None, quaternion=None, state=None), []),
    ("joints only, no pose", _changed(position=None, quaternion=None, joints=np.zeros((T, 7))), []),
    ("'position' shape (T, 2)", _changed(position=lambda a: a["position"][:, :2]), []),
    ("'quaternion' one row short", _changed(quaternion=lambda a: a["quaternion"][:-1]), []),
    ("'t' is 2-D", _changed(t=lambda a: a["t"][:, None]), []),
    ("'t' is a scalar", _changed(t=np.float64(1.0)), []),
    ("zero samples", _changed(t=np.zeros(0), position=np.zeros((0, 3)), quaternion=np.zeros((0, 4)), state=None), []),
    ("'t' string dtype", _changed(t=lambda a: a["t"].astype(str)), []),
    ("'quaternion' complex dtype", _changed(quaternion=lambda a: a["quaternion"].astype(complex)), []),
    ("'state' boolean", _changed(state=np.ones(T, bool)), []),
    ("NaN in 'position'", _changed(position=_set("position", 42, np.nan)), []),
    ("inf in 't'", _changed(t=_set("t", 7, np.inf)), []),
    ("NaN in 'quaternion'", _changed(quaternion=_set("quaternion", 3, np.nan)), []),
    ("'t' not increasing (swapped stamps)", _changed(t=_swap_t), []),
    ("duplicated time stamp", _changed(t=_dup_t), []),
    ("gap of 21x the median step", _changed(t=_jitter_t), []),
    ("'t' in milliseconds", _changed(t=lambda a: a["t"] * 1000.0), []),
    ("'t' in microseconds", _changed(t=lambda a: a["t"] * 1e6), []),
    ("zero quaternion row", _changed(quaternion=_q_scaled(0.0)), []),
    ("quaternion row of norm 0.5", _changed(quaternion=_q_scaled(0.5)), []),
    ("quaternion row of norm 1.01", _changed(quaternion=_q_scaled(1.01)), []),
    ("positions in millimetres", _changed(position=lambda a: a["position"] * 1000.0), []),
    ("millimetres near the origin", _changed(position=lambda a: (a["position"] - a["position"].mean(0)) * 1000.0 * 5), []),
    ("'state' label 0", _changed(state=_set("state", 5, 0)), []),
    ("'state' label 5", _changed(state=_set("state", 5, 5)), []),
    ("'state' label 2.5", _changed(state=_set("state", 5, 2.5)), []),
    ("'state' wrong length", _changed(state=np.ones(T + 3, np.int64)), []),
    ("trial shorter than one window (0.15 s)",
     _changed(t=lambda a: a["t"][:15], position=lambda a: a["position"][:15],
              quaternion=lambda a: a["quaternion"][:15], state=None), []),
    ("truth JSON invalid", _with_truth("{not json"), []),
    ("truth JSON not an object", _with_truth("[1, 2, 3]"), []),
    ("file does not exist", None, []),
    ("good file, --window 0", _changed(), ["--window", "0"]),
    ("good file, --window -1", _changed(), ["--window", "-1"]),
    ("good file, --window nan", _changed(), ["--window", "nan"]),
    ("CSV: empty file", _csv(""), []),
    ("CSV: header only", _csv("t,x,y,z,qw,qx,qy,qz\n"), []),
    ("CSV: missing column 'qz'", _csv(_good_csv().replace(",qz", ",quat_z")), []),
    ("CSV: non-numeric cell", _csv(_good_csv().replace("\n0.05,", "\nabc,", 1)), []),
    ("CSV: NaN cell in x", _csv("\n".join(
        ln if i != 10 else ",".join(["nan" if j == 1 else c for j, c in enumerate(ln.split(","))])
        for i, ln in enumerate(_good_csv().splitlines())) + "\n"), []),
    ("CSV: truncated mid-row", _csv(_good_csv()[: len(_good_csv()) // 2]), []),
    ("CSV: positions in millimetres (no --units mm)", _csv(_good_csv(scale=1000.0)), []),
]


def _command() -> list[str]:
    exe = shutil.which("contactjax")
    if exe:
        return [exe]
    return [sys.executable, "-c", "import sys; from contactjax.cli import main; sys.exit(main())"]


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ⏎ ").strip()


def run(keep: Path | None = None) -> int:
    base = Path(keep) if keep else Path(tempfile.mkdtemp(prefix="cj-bad-"))
    base.mkdir(parents=True, exist_ok=True)
    cmd = _command()
    rows, bad = [], 0
    for i, (label, build, extra) in enumerate(CASES):
        path = base / f"case{i:02d}{getattr(build, 'suffix', '.npz')}"
        if build is not None:
            build(path)
        out = base / f"out{i:02d}"
        proc = subprocess.run(
            [*cmd, "analyze", str(path), "--out", str(out), *extra],
            capture_output=True,
            text=True,
        )
        # tqdm redraws its bar with carriage returns; keep everything else
        frags = [f.strip() for ln in proc.stderr.split("\n") for f in ln.split("\r")]
        err_lines = [f for f in frags if f and not f.startswith("analyze:")]
        # the summary line "k of n trials failed" only comes with several trials
        msg_lines = [ln for ln in err_lines if not ln.endswith("trials failed")]
        tb = "Traceback" in proc.stderr
        ok = proc.returncode == 2 and not tb and len(msg_lines) == 1
        bad += not ok
        msg = " ⏎ ".join(msg_lines).replace(str(base) + "/", "")
        rows.append((label, msg, proc.returncode, "yes" if tb else "no", "" if ok else " **!**"))
    print("| # | input | message (stderr) | exit | traceback? |")
    print("|---|---|---|---|---|")
    for i, (label, msg, rc, tb, flag) in enumerate(rows):
        print(f"| {i + 1} | {_cell(label)} | `{_cell(msg)}` | {rc}{flag} | {tb} |")
    print(f"\n{len(rows)} bad inputs, {len(rows) - bad} handled cleanly (exit 2, one line, no traceback)")
    if not keep:
        shutil.rmtree(base, ignore_errors=True)
    return 1 if bad else 0


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--keep", default=None, help="write the bad files here and keep them")
    sys.exit(run(ap.parse_args().keep))
