"""Command-line interface: ``contactjax demo | simulate | analyze | convert``."""

from __future__ import annotations

import argparse
import glob
import sys
from pathlib import Path



def _expand(inputs: list[str]) -> list[Path]:
    out: list[Path] = []
    for item in inputs:
        p = Path(item)
        if p.is_dir() and (p / "metadata.yaml").is_file():
            out.append(p)  # a ROS 2 bag directory is one trial
        elif p.is_dir():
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


def cmd_convert(args) -> int:
    """Read any supported input and write it as an NPZ trial (+ truth JSON when present)."""
    from .io import TrialError, save_trial
    from .readers import load_from_args

    out = Path(args.out)
    if out.suffix.lower() != ".npz":
        print(f"error: --out {out}: must end in .npz", file=sys.stderr)
        return 2
    try:
        trial = load_from_args(args.input, args)
        save_trial(out, trial)
    except TrialError as e:
        print("error: " + " ".join(str(e).split()), file=sys.stderr)
        return 2
    except OSError as e:
        print(f"error: --out {out}: cannot write ({e.strerror or e})", file=sys.stderr)
        return 2
    labels = "with state labels" if trial.state is not None else "no state labels"
    print(f"wrote {out} ({trial.n_samples} samples, {trial.duration:.4g} s at {trial.rate:.4g} Hz, {labels})")
    return 0


def cmd_analyze(args) -> int:
    from .io import TrialError
    from .readers import load_from_args
    from .metrics import frame_accuracy
    from .segment import AnalysisConfig, AnalysisError, analyze

    paths = _expand(args.trials)
    if not paths:
        print("contactjax analyze: no trial files matched", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = AnalysisConfig(preset=args.preset, window_s=args.window)
    failures = 0
    for path in _progress(paths, len(paths), "analyze"):
        try:
            trial = load_from_args(path, args)
            res = analyze(trial, cfg)
        except (TrialError, AnalysisError) as e:
            print(f"error: {e}", file=sys.stderr)
            failures += 1
            continue
        except Exception as e:  # noqa: BLE001 - one trial's failure must not stop the others
            print(f"error: {path}: analysis failed: {type(e).__name__}: {e}", file=sys.stderr)
            failures += 1
            continue
        res.save(out / f"{path.stem}.json")
        msg = f"{path.name}: states {''.join(str(s) for s, *_ in _runs(res.states))}"
        if trial.state is not None:
            msg += f", frame accuracy {100 * frame_accuracy(trial.state, res.states):.1f}%"
        print(msg)
    if failures:
        print(f"{failures} of {len(paths)} trials failed", file=sys.stderr)
        return 2
    return 0


def _runs(states):
    from .metrics import segments

    return segments(states)


def cmd_demo(args) -> int:
    from .demo import run_demo

    return run_demo(out=Path(args.out), n=args.n, seed=args.seed, noise=args.noise)


def build_parser() -> argparse.ArgumentParser:
    from .readers import add_input_options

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
    a.add_argument(
        "trials", nargs="+",
        help="trial files (.npz, .csv, .bag, .db3, .mcap), ROS 2 bag folders, folders of .npz, or globs",
    )
    a.add_argument("--out", required=True, help="output folder for result JSON files")
    a.add_argument("--preset", default="flexible", choices=["flexible", "rigid"])
    a.add_argument("--window", type=float, default=0.5, help="window length (s)")
    add_input_options(a)
    a.set_defaults(func=cmd_analyze)

    c = sub.add_parser("convert", help="read a CSV, ROS bag or joint-angle trial and write it as an NPZ trial")
    c.add_argument("input", help="trial file (.npz, .csv, .bag, .db3, .mcap) or ROS 2 bag folder")
    c.add_argument("--out", required=True, help="output trial file (.npz); <stem>.truth.json is written beside it when the input has one")
    add_input_options(c)
    c.set_defaults(func=cmd_convert)
    return ap


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
