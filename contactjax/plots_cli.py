"""``contactjax plot``: a figure of one result JSON or of a batch ``summary.csv``.

- ``contactjax plot RESULT.json [--trial TRIAL.npz] --out fig.png``: residuals of each contact
  model over time, state bands per pass (and the true states when the trial has labels),
  property estimates with their 1-sigma uncertainty (:func:`contactjax.plot.result_figure`).
- ``contactjax plot SUMMARY.csv [--trials DIR] --out summary.png``: distributions of frame
  accuracy and of the property estimates, or of their errors against ``DIR/<name>.truth.json``
  (:func:`contactjax.plot.summary_figure`).

User errors (missing file, not a result or summary, result without diagnostics, a trial that
does not match the result) print one ``error:`` line on stderr and return exit status 2.
"""

from __future__ import annotations

import sys
from pathlib import Path


def add_plot_parser(sub) -> None:
    """Register the ``plot`` subcommand on an argparse subparsers object."""
    p = sub.add_parser(
        "plot",
        help="draw a result JSON (residuals, state bands, properties) or a batch summary.csv as a PNG",
    )
    p.add_argument("input", help="result JSON from analyze/batch, or summary.csv from batch")
    p.add_argument("--out", required=True, help="output PNG file")
    p.add_argument("--trial", default=None,
                   help="result plots: the analysed trial (.npz); its times, true states and truth JSON are used")
    p.add_argument("--trials", default=None,
                   help="summary plots: folder with the trials' <name>.truth.json, to plot errors against truth")
    p.set_defaults(func=cmd_plot)


def _fail(msg: str) -> int:
    print("error: " + " ".join(str(msg).split()), file=sys.stderr)
    return 2


def cmd_plot(args) -> int:
    from . import plot

    src, out = Path(args.input), Path(args.out)
    if out.suffix.lower() != ".png":
        return _fail(f"--out {out}: must end in .png")
    try:
        if src.suffix.lower() == ".csv":
            if args.trial:
                return _fail("--trial is for result plots; give --trials DIR with a summary.csv")
            rows = plot.load_summary(src)
            truths = _truths(Path(args.trials), rows) if args.trials else {}
            fig = plot.summary_figure(rows, truths, title=str(src))
            what = f"{len(rows)} trials" + (f", {len(truths)} with truth" if args.trials else "")
        else:
            if args.trials:
                return _fail("--trials is for summary.csv plots; give --trial FILE with a result JSON")
            result = plot.load_result(src)
            trial = None
            if args.trial:
                from .io import TrialError, load_trial

                try:
                    trial = load_trial(args.trial)
                except TrialError as e:
                    return _fail(str(e))
                except OSError as e:
                    return _fail(f"{args.trial}: cannot read ({e.strerror or e})")
            fig = plot.result_figure(result, trial)
            what = f"{len(result['states'])} samples"
        plot.save_figure(fig, out)
    except plot.PlotError as e:
        return _fail(str(e))
    except OSError as e:
        return _fail(f"--out {out}: cannot write ({e.strerror or e})")
    print(f"wrote {out} ({what})")
    return 0


def _truths(folder: Path, rows: list[dict]) -> dict[str, dict]:
    from .io import read_json

    from .plot import PlotError

    if not folder.is_dir():
        raise PlotError(f"--trials {folder}: not a folder")
    out = {}
    for r in rows:
        p = folder / f"{r['name']}.truth.json"
        if p.is_file():
            try:
                out[r["name"]] = read_json(p)
            except Exception as e:  # ResultError: invalid JSON
                raise PlotError(str(e)) from None
    if not out:
        raise PlotError(f"--trials {folder}: no <name>.truth.json for any trial in the summary")
    return out
