"""Batch re-analysis of many trials: length buckets, lock-step batching, resume, summary.

:func:`run_batch` finds the trial files, loads each (a file that fails to load is
reported in the summary, the others go on), groups the trials by the padded
analysis length the pipeline would use (so they share compiled programs), and
analyses each bucket in chunks under a :class:`~contactjax.lockstep.Lockstep`:
every kernel call of the chunk's trials runs as one ``jit(vmap)`` batch, its
trial axis sharded over the given devices. Each trial's result JSON is written
atomically as soon as its chunk finishes, and ``summary.csv`` is rewritten
(atomically) after the first chunk, then every few seconds and at the end, so an
interrupted run loses at most one chunk of results and ``resume=True`` skips every
trial whose result file exists and is valid (and writes the whole summary again).
"""

from __future__ import annotations

import csv
import glob
import io as _io
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from . import metrics
from .estimate import analysis_block, bucket_size
from .io import Trial, TrialError, _atomic_write, load_trial, read_json, write_json_atomic
from .blas import with_single_threaded_blas
from .lockstep import Lockstep
from .mappings import release_compiled_programs
from .results import Result
from .segment import AnalysisConfig, AnalysisError, analyze

#: file suffixes a folder given to ``batch`` is searched for
TRIAL_SUFFIXES = (".npz",)

SUMMARY_FIELDS = (
    "name", "path", "status", "error", "samples", "duration_s", "rate_hz", "states_found",
    "peg_radius", "peg_radius_sd", "peg_length", "peg_length_sd", "hole_radius", "hole_radius_sd",
    "hole_center_x", "hole_center_y", "hole_center_z",
    "hole_center_sd_x", "hole_center_sd_y", "hole_center_sd_z",
    "hole_axis_x", "hole_axis_y", "hole_axis_z", "hole_axis_sd_deg",
    "frame_accuracy", "time_s", "bucket",
)


class BatchError(ValueError):
    """The batch cannot start (no inputs, bad output folder, bad device count)."""


def discover(inputs: Iterable[str | os.PathLike], suffixes: Sequence[str] = TRIAL_SUFFIXES) -> list[Path]:
    """Trial files from files, folders (their ``suffixes`` files, sorted) and globs, without duplicates.

    Raises :class:`BatchError` for an input that matches nothing.
    """
    out: list[Path] = []
    for item in inputs:
        s = os.fspath(item)
        p = Path(s)
        if p.is_dir():
            found = sorted(q for q in p.iterdir() if q.suffix in suffixes and q.is_file())
            if not found:
                raise BatchError(f"{p}: folder holds no trial files ({', '.join(suffixes)})")
            out.extend(found)
        elif any(ch in s for ch in "*?["):
            found = [Path(x) for x in sorted(glob.glob(s, recursive=True))]
            if not found:
                raise BatchError(f"{s}: pattern matches no files")
            out.extend(found)
        else:
            if not p.exists():
                raise BatchError(f"{p}: file not found")
            out.append(p)
    seen, unique = set(), []
    for p in out:
        key = p.resolve()
        if key not in seen:
            seen.add(key)
            unique.append(p)
    return unique


def result_path(out_dir: Path, trial_path: Path) -> Path:
    """Where the result of ``trial_path`` goes: ``out_dir/<stem>.json``."""
    return Path(out_dir) / f"{Path(trial_path).stem}.json"


def analysis_length(trial: Trial, max_rate: float) -> int:
    """Samples the pipeline analyses (after block-averaging to ``max_rate``), as in ``prepare_poses``."""
    block = analysis_block(trial.t, max_rate)
    return int(math.ceil(trial.t.shape[0] / block))


def valid_result(path: Path, n_samples: int) -> dict | None:
    """The result at ``path`` if it exists, parses and has ``n_samples`` states in 1..4, else ``None``."""
    if not path.is_file():
        return None
    try:
        d = read_json(path)
    except ValueError:
        return None
    st = d.get("states")
    if not isinstance(st, list) or len(st) != n_samples or not isinstance(d.get("properties"), dict):
        return None
    if not all(isinstance(s, int) and 1 <= s <= 4 for s in st):
        return None
    return d


@dataclass
class TrialOutcome:
    """One trial's line of the batch summary."""

    name: str
    path: str
    status: str  # "ok", "resumed", "failed"
    error: str = ""
    row: dict = field(default_factory=dict)


def _fmt(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return "" if not np.isfinite(v) else f"{v:.9g}"
    return str(v)


def summary_row(name: str, path: Path, status: str, trial: Trial | None, result: dict | None,
                error: str = "", elapsed: float | None = None, bucket: int | None = None) -> dict:
    """The ``summary.csv`` fields of one trial (empty strings where not known)."""
    row = {k: "" for k in SUMMARY_FIELDS}
    row.update(name=name, path=str(path), status=status, error=error)
    if trial is not None:
        row.update(samples=trial.t.shape[0], duration_s=_fmt(float(trial.duration)), rate_hz=_fmt(float(trial.rate)))
    if bucket is not None:
        row["bucket"] = bucket
    if elapsed is not None:
        row["time_s"] = f"{elapsed:.3f}"
    if result is not None:
        states = np.asarray(result["states"], int)
        row["states_found"] = "-".join(str(s) for s, *_ in metrics.segments(states))
        props, unc = result.get("properties") or {}, result.get("uncertainties") or {}
        for k in ("peg_radius", "peg_length", "hole_radius"):
            row[k] = _fmt(props.get(k))
            row[f"{k}_sd"] = _fmt(unc.get(k))
        for k, vec in (("hole_center", props.get("hole_center")), ("hole_center_sd", unc.get("hole_center")),
                       ("hole_axis", props.get("hole_axis"))):
            for ax, v in zip("xyz", vec or [None] * 3):
                row[f"{k}_{ax}"] = _fmt(v)
        row["hole_axis_sd_deg"] = _fmt(unc.get("hole_axis_deg"))
        if trial is not None and trial.state is not None:
            row["frame_accuracy"] = _fmt(metrics.frame_accuracy(trial.state, states))
    return row


def write_summary(path: Path, rows: Sequence[dict]) -> None:
    """Write ``summary.csv`` atomically (temp file + rename), rows in input order."""
    buf = _io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(SUMMARY_FIELDS), lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow(r)
    text = buf.getvalue()
    _atomic_write(Path(path), lambda fh: fh.write(text), "w")


#: what a loader raises for a file it cannot read (the trial is reported as failed)
_LOAD_ERRORS = (TrialError, OSError, ValueError)

#: loaded trials kept in memory between discovery and analysis, in bytes of their arrays;
#: the others are loaded again when their chunk runs (so a batch's memory stays bounded)
KEEP_LOADED_BYTES = 1 << 30

#: seconds between rewrites of ``summary.csv`` while a batch runs (it is also written
#: after the first chunk and at the end)
SUMMARY_EVERY_S = 5.0


@with_single_threaded_blas  # around the whole loop: lock-step trial threads nest their limits in it
def run_batch(
    inputs: Iterable[str | os.PathLike],
    out_dir: str | os.PathLike,
    config: AnalysisConfig | None = None,
    *,
    hmm: Any = None,
    devices: Sequence[Any] | None = None,
    resume: bool = False,
    chunk: int | None = None,
    loader: Callable[[Path], Trial] = load_trial,
    progress: bool | Callable[[int], None] = True,
    diagnostics: bool = True,
    on_chunk: Callable[[list[TrialOutcome]], None] | None = None,
    summary_name: str = "summary.csv",
) -> list[TrialOutcome]:
    """Analyse every trial found in ``inputs``; write ``<out_dir>/<stem>.json`` and ``summary.csv``.

    **Arguments:**
    - `inputs`: files, folders and glob patterns (see :func:`discover`).
    - `out_dir`: output folder (created).
    - `config`: :class:`~contactjax.segment.AnalysisConfig` for every trial.
    - `hmm`: optional tuned HMM passed to :func:`~contactjax.segment.analyze`.
    - `devices`: devices to shard each chunk's trial axis over (default: one device).
    - `resume`: skip trials whose result file exists and is valid (same sample count).
    - `chunk`: trials analysed together in lock step (at most; a bucket's last chunk is
      smaller). Default :func:`default_chunk`: 1 on the CPU, 16 on accelerators.
    - `loader`: ``path -> Trial`` (default :func:`~contactjax.io.load_trial`). Every trial is
      loaded once to find its length bucket; past ``KEEP_LOADED_BYTES`` (1 GiB) of loaded
      arrays the rest are let go and loaded again when their chunk runs.
    - `progress`: a progress bar on stderr (trials/s, ETA), or a callable given the number of
      trials accounted for each time some are (what ``contactjax batch --processes`` uses to
      show one bar for all its processes).
    - `diagnostics`: keep per-sample diagnostics in the result files.
    - `summary_name`: file name of the summary in ``out_dir`` (one per process in multi-host runs).
      It is written after the first chunk, then at most every ``SUMMARY_EVERY_S`` seconds
      and at the end; the result files are written as each chunk finishes (what
      ``resume`` reads).

    **Returns:** one :class:`TrialOutcome` per input file, in input order. A trial that
    fails to load or analyse is reported with ``status="failed"`` and its error; the
    others are unaffected.
    """
    cfg = config or AnalysisConfig()
    paths = discover(inputs)
    if not paths:
        raise BatchError("no trial files given")
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise BatchError(f"{out}: cannot create output folder ({e.strerror or e})") from None
    if chunk is None:
        chunk = default_chunk(devices)
    if chunk < 1:
        raise BatchError(f"chunk must be >= 1, got {chunk}")
    summary_path = out / summary_name
    rows: list[dict | None] = [None] * len(paths)
    outcomes: list[TrialOutcome | None] = [None] * len(paths)
    todo: dict[int, list[tuple[int, Path, Trial]]] = {}

    bar = _progress_bar(len(paths), progress)
    kept_bytes = 0
    for i, path in enumerate(paths):
        name = path.stem
        try:
            trial = loader(path)
        except _LOAD_ERRORS as e:
            outcomes[i] = TrialOutcome(name, str(path), "failed", str(e))
            rows[i] = summary_row(name, path, "failed", None, None, error=str(e))
            bar.update(1)
            continue
        if resume:
            prev = valid_result(result_path(out, path), trial.t.shape[0])
            if prev is not None:
                outcomes[i] = TrialOutcome(name, str(path), "resumed")
                rows[i] = summary_row(name, path, "resumed", trial, prev,
                                      elapsed=(prev.get("timings") or {}).get("total_s"))
                bar.update(1)
                continue
        b = bucket_size(analysis_length(trial, cfg.max_rate))
        # keep loaded trials while they fit in KEEP_LOADED_BYTES; beyond, drop each after
        # reading its length and load it again when its chunk runs, so a batch of thousands
        # of long trials does not hold them all in memory at once
        size = trial_nbytes(trial)
        if kept_bytes + size <= KEEP_LOADED_BYTES:
            kept_bytes += size
        else:
            trial = None
        todo.setdefault(b, []).append((i, path, trial))

    executor = Lockstep(devices)
    t_start = time.perf_counter()
    t_summary = None
    done_trials = 0
    for b in sorted(todo):
        # a finished bucket's programs are not needed again: past half the process's
        # cap on memory mappings, drop them before compiling the next bucket's
        release_compiled_programs()
        items = todo[b]
        for c0 in range(0, len(items), chunk):
            part, failed = _reload(items[c0 : c0 + chunk], loader)
            for i, path, err in failed:  # changed or removed since it was first read
                outcomes[i] = TrialOutcome(path.stem, str(path), "failed", err)
                rows[i] = summary_row(path.stem, path, "failed", None, None, error=err, bucket=b)
            bar.update(len(failed))
            if not part:
                continue
            t0 = time.perf_counter()
            jobs = [_job(trial, cfg, hmm) for _, _, trial in part]
            res_list = executor.run(jobs)
            elapsed = (time.perf_counter() - t0) / len(part)
            finished = []
            for (i, path, trial), res in zip(part, res_list):
                name = path.stem
                if isinstance(res, Result):
                    d = res.to_dict(diagnostics=diagnostics)
                    write_json_atomic(result_path(out, path), d)
                    outcomes[i] = TrialOutcome(name, str(path), "ok")
                    rows[i] = summary_row(name, path, "ok", trial, d, elapsed=elapsed, bucket=b)
                else:
                    msg = _error_text(path, res)
                    outcomes[i] = TrialOutcome(name, str(path), "failed", msg)
                    rows[i] = summary_row(name, path, "failed", trial, None, error=msg, bucket=b)
                finished.append(outcomes[i])
            done_trials += len(part)
            # the summary of every trial so far, rewritten whole: after the first chunk,
            # then at most every SUMMARY_EVERY_S (each rewrite costs ~10 us a row, and
            # after every one of 1,000 trials that adds up to seconds)
            now = time.perf_counter()
            if t_summary is None or now - t_summary >= SUMMARY_EVERY_S:
                write_summary(summary_path, [r for r in rows if r is not None])
                t_summary = now
            rate = done_trials / max(time.perf_counter() - t_start, 1e-9)
            bar.set_postfix_str(f"bucket {b}, {rate:.2f} analysed/s")
            bar.update(len(part))
            if on_chunk is not None:
                on_chunk(finished)
    bar.close()
    write_summary(summary_path, [r for r in rows if r is not None])
    return [o for o in outcomes if o is not None]


def trial_nbytes(trial: Trial) -> int:
    """Bytes of a trial's arrays (time stamps, pose, labels)."""
    return sum(a.nbytes for a in (trial.t, trial.position, trial.quaternion, trial.state) if a is not None)


def _reload(part, loader):
    """``part`` with every dropped trial (``None``) loaded again; **returns** ``(part, failed)``,
    ``failed`` as ``(index, path, error text)`` for those that no longer load."""
    ready, failed = [], []
    for i, path, trial in part:
        if trial is None:
            try:
                trial = loader(path)
            except _LOAD_ERRORS as e:
                failed.append((i, path, f"{e} (when loaded again for its analysis)"))
                continue
        ready.append((i, path, trial))
    return ready, failed


def default_chunk(devices: Sequence[Any] | None = None) -> int:
    """Trials per lock-step chunk: 1 on the CPU, 16 on GPUs/TPUs.

    On the CPU the pipeline's kernels are compute-bound: a vmapped group costs about
    the sum of its lanes (and lanes wait for the slowest LM in the group), so joining
    trials buys nothing and every new group size compiles anew (measured in
    ``benchmarks/bench_batch.py``). On an accelerator a lone trial leaves the device
    mostly idle, and batching is what fills it.
    """
    import jax

    dev = (list(devices) or [None])[0] if devices else jax.local_devices()[0]
    platform = getattr(dev, "platform", "cpu")
    return 1 if platform == "cpu" else 16


def _job(trial: Trial, cfg: AnalysisConfig, hmm: Any):
    if hmm is None:
        return lambda: analyze(trial, cfg)
    return lambda: analyze(trial, cfg, hmm=hmm)


def _error_text(path: Path, err: BaseException) -> str:
    if isinstance(err, (TrialError, AnalysisError)):
        return str(err)
    return f"{path}: analysis failed: {type(err).__name__}: {err}"


class _NullBar:
    def update(self, n=1):
        pass

    def set_postfix_str(self, s):
        pass

    def close(self):
        pass


class _CallbackBar(_NullBar):
    def __init__(self, report: Callable[[int], None]):
        self.report = report

    def update(self, n=1):
        if n:
            self.report(n)


def _progress_bar(total: int, enabled):
    if callable(enabled):
        return _CallbackBar(enabled)
    if not enabled:
        return _NullBar()
    import sys

    from tqdm import tqdm

    return tqdm(total=total, desc="batch", unit="trial", file=sys.stderr, smoothing=0.1)
