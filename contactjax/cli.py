"""Command-line interface: ``contactjax demo | simulate | analyze``."""

from __future__ import annotations

import argparse
import glob
import sys
from pathlib import Path



def _expand(inputs: list[str]) -> list[Path]:
    out: list[Path] = []
    for item in inputs:
        p = Path(item)
        if p.is_dir():
            out.extend(sorted(p.glob("*.npz")))
        elif any(ch in item for ch in "*?["):
            out.extend(Path(x) for x in sorted(glob.glob(item)))
        else:
            out.append(p)
    return out


def _progress(iterable, total, desc):
    try:
        from tqdm import tqdm

        return tqdm(iterable, total=total, desc=desc, unit="trial", file=sys.stderr)
    except ImportError:  # pragma: no cover - tqdm is a dependency
        return iterable


def _error(msg) -> None:
    """One line on stderr (newlines folded), on its own line even under a progress bar."""
    line = " ".join(str(msg).split())
    try:
        from tqdm import tqdm

        tqdm.write(line, file=sys.stderr)
    except ImportError:  # pragma: no cover - tqdm is a dependency
        print(line, file=sys.stderr)


def cmd_simulate(args) -> int:
    from .io import save_trial
    from .simulate import simulate_many

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    trials = simulate_many(args.n, args.seed, noise=args.noise, rate=args.rate)
    for tr in _progress(trials, len(trials), "simulate"):
        save_trial(out / f"{tr.name}.npz", tr)
    print(f"wrote {len(trials)} trials (+ .truth.json) to {out}/")
    return 0


def cmd_analyze(args) -> int:
    from .io import TrialError, load_trial
    from .metrics import frame_accuracy
    from .segment import AnalysisConfig, AnalysisError, analyze

    paths = _expand(args.trials)
    if not paths:
        print("contactjax analyze: no trial files matched", file=sys.stderr)
        return 2
    out = Path(args.out)
    try:
        cfg = AnalysisConfig(preset=args.preset, window_s=args.window)
        out.mkdir(parents=True, exist_ok=True)
    except (ValueError, OSError) as e:
        _error(f"error: {e}" if isinstance(e, ValueError) else f"error: --out {out}: {e.strerror or e}")
        return 2
    failures = 0
    for path in _progress(paths, len(paths), "analyze"):
        try:
            trial = load_trial(path)
            res = analyze(trial, cfg)
        except (TrialError, AnalysisError) as e:
            _error(f"error: {e}")
            failures += 1
            continue
        except Exception as e:  # noqa: BLE001 - one trial's failure must not stop the others
            _error(f"error: {path}: analysis failed: {type(e).__name__}: {e}")
            failures += 1
            continue
        try:
            res.save(out / f"{path.stem}.json")
        except OSError as e:
            _error(f"error: {out / f'{path.stem}.json'}: cannot write result ({e.strerror or e})")
            failures += 1
            continue
        msg = f"{path.name}: states {''.join(str(s) for s, *_ in _runs(res.states))}"
        if trial.state is not None:
            msg += f", frame accuracy {100 * frame_accuracy(trial.state, res.states):.1f}%"
        print(msg)
    if failures:
        if len(paths) > 1:
            _error(f"{failures} of {len(paths)} trials failed")
        return 2
    return 0


def _runs(states):
    from .metrics import segments

    return segments(states)


def cmd_demo(args) -> int:
    from .demo import run_demo

    return run_demo(out=Path(args.out), n=args.n, seed=args.seed, noise=args.noise)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="contactjax",
        description="Contact states and contact geometry of a held peg from recorded tool poses.",
    )
    sub = ap.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demo", help="simulate trials, analyse them, print accuracy against truth, write a figure")
    d.add_argument("--out", default="contactjax-demo", help="output folder (figure, results)")
    d.add_argument("--n", type=int, default=4, help="number of simulated trials")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--noise", default="medium", choices=["low", "medium", "high"])
    d.set_defaults(func=cmd_demo)

    s = sub.add_parser("simulate", help="write synthetic trials with ground truth")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--n", type=int, default=20)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--noise", default="medium", choices=["low", "medium", "high"])
    s.add_argument("--rate", type=float, default=None, help="sampling rate (Hz); random 25..1000 if omitted")
    s.set_defaults(func=cmd_simulate)

    a = sub.add_parser("analyze", help="segment trials and estimate geometry; writes DIR/<stem>.json")
    a.add_argument("trials", nargs="+", help="trial files (.npz), folders or globs")
    a.add_argument("--out", required=True, help="output folder for result JSON files")
    a.add_argument("--preset", default="flexible", choices=["flexible", "rigid"])
    a.add_argument("--window", type=float, default=0.5, help="window length (s)")
    a.set_defaults(func=cmd_analyze)
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
