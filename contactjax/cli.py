"""Command-line interface: ``contactjax demo | simulate | analyze | convert``."""

from __future__ import annotations

import argparse
import glob
import os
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


def _error(msg) -> None:
    """One line on stderr (newlines folded), on its own line even under a progress bar."""
    _line(msg, sys.stderr)


def _line(msg, file) -> None:
    """One line on ``file`` (newlines folded), on its own line even under a progress bar."""
    line = " ".join(str(msg).split())
    try:
        from tqdm import tqdm

        tqdm.write(line, file=file)
    except ImportError:  # pragma: no cover - tqdm is a dependency
        print(line, file=file)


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
    try:
        cfg = AnalysisConfig(preset=args.preset, window_s=args.window, stride_s=args.stride)
        out.mkdir(parents=True, exist_ok=True)
    except (ValueError, OSError) as e:
        _error(f"error: {e}" if isinstance(e, ValueError) else f"error: --out {out}: {e.strerror or e}")
        return 2
    try:
        hmm = _load_hmm_arg(args.hmm)
    except ValueError as e:
        _error(f"error: {e}")
        return 2
    task_spec = None
    if getattr(args, "task", None):
        # a task file's settings replace --preset/--window; user-defined models run
        # through the generic engine, the built-in task through segment.analyze
        from .taskfile import TaskFileError, load_task

        try:
            task_spec = load_task(args.task)
        except TaskFileError as e:
            _error(f"error: {e}")
            return 2
        if task_spec.engine == "peg_in_hole":
            cfg = task_spec.analysis_config()
        elif hmm is not None:
            _error(f"error: --hmm tunes the built-in peg-in-hole HMM; {args.task} uses the generic engine")
            return 2
    failures = 0
    for path in _progress(paths, len(paths), "analyze"):
        try:
            trial = load_from_args(path, args)
            if task_spec is not None and task_spec.engine == "generic":
                from .generic import analyze_task

                res = analyze_task(trial, task_spec)
            else:
                res = analyze(trial, cfg, hmm=hmm)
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
        _line(msg, sys.stdout)
    if failures:
        if len(paths) > 1:
            _error(f"{failures} of {len(paths)} trials failed")
        return 2
    return 0


def _runs(states):
    from .metrics import segments

    return segments(states)


def _load_hmm_arg(path):
    """The ``--hmm FILE`` model, or None; raises ValueError with the file's problem."""
    if not path:
        return None
    from .hmm_model import load_hmm

    return load_hmm(path)


def cmd_tune(args) -> int:
    """Analyse trials with the default HMM, tune the final-pass HMM on them, write JSON + PNG."""
    import warnings

    from . import hmm_model, tune
    from .io import TrialError
    from .readers import load_from_args
    from .segment import AnalysisConfig, AnalysisError, analyze

    out = Path(args.out)
    if out.suffix.lower() != ".json":
        _error(f"error: --out {out}: must end in .json")
        return 2
    if args.epochs < 1:
        _error(f"error: --epochs {args.epochs}: must be >= 1")
        return 2
    if not args.lr > 0:
        _error(f"error: --lr {args.lr}: must be > 0")
        return 2
    paths = _expand(args.trials)
    if not paths:
        _error("contactjax tune: no trial files matched")
        return 2
    try:
        cfg = AnalysisConfig(preset=args.preset)
        start = _load_hmm_arg(args.start) or hmm_model.default_hmm(args.preset, cfg.mean_duration, cfg.min_duration)
    except ValueError as e:
        _error(f"error: {e}")
        return 2
    trials, results, failures = [], [], 0
    for path in _progress(paths, len(paths), "analyze"):
        try:
            trial = load_from_args(path, args)
            res = analyze(trial, cfg)
        except (TrialError, AnalysisError) as e:
            _error(f"error: {e}")
            failures += 1
            continue
        except Exception as e:  # noqa: BLE001 - one trial's failure must not stop the others
            _error(f"error: {path}: analysis failed: {type(e).__name__}: {e}")
            failures += 1
            continue
        trials.append(trial)
        results.append(res)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            data = tune.features_from_results(trials, results) if results else None
        except ValueError as e:
            _error(f"error: {e}")
            return 2
    for w in caught:
        _error(f"warning: {w.message}")
    if data is None:
        _error("error: no trial could be analysed, nothing to tune on")
        return 2
    n_lab = int(sum(bool(v) for v in data.labelled))
    if args.objective in ("conditional", "semi") and n_lab == 0:
        _error(f"error: --objective {args.objective} needs labelled trials (a 'state' key); none of {data.n_trials} has one")
        return 2
    print(f"tuning on {data.n_trials} trials ({data.n_samples} analysis samples, {n_lab} labelled), "
          f"objective {args.objective}, {args.epochs} epochs")
    try:
        from tqdm import tqdm

        bar = tqdm(total=args.epochs, desc=f"tune {args.objective}", unit="epoch", file=sys.stderr)
    except ImportError:  # pragma: no cover
        bar = None

    def progress(epoch, loss, model):
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{loss:.5g}")

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            model, hist = tune.fit(start, data, args.objective, epochs=args.epochs, lr=args.lr, callback=progress)
        except ValueError as e:
            _error(f"error: {e}")
            return 2
        finally:
            if bar is not None:
                bar.close()
    for w in caught:
        _error(f"warning: {w.message}")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        hmm_model.save_hmm(out, model)
        png = out.with_name(out.stem + ".convergence.png")
        _convergence_plot(png, hist, args.objective, data)
    except OSError as e:
        _error(f"error: --out {out}: cannot write ({e.strerror or e})")
        return 2
    print(f"wrote {out} and {png}: loss {hist[0]:.6g} -> {hist[-1]:.6g}")
    if failures:
        _error(f"{failures} of {len(paths)} trials could not be analysed and were left out")
    return 0


def _convergence_plot(path, hist, objective, data) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, ax = plt.subplots(figsize=(6, 3.6))
    ax.plot(range(1, len(hist) + 1), hist, lw=1.5, marker="." if len(hist) <= 50 else None)
    ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
    ax.set_xlabel("epoch (full batch)" if objective != "em" else "EM iteration")
    what = {"marginal": "-log p(features)", "conditional": "-log p(states | features)",
            "semi": "semi-supervised loss", "em": "-log p(features), plain HMM"}[objective]
    ax.set_ylabel(f"{what} per sample")
    ax.set_title(f"HMM tuning: {objective}, {data.n_trials} trials, {data.n_samples} samples")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def cmd_demo(args) -> int:
    from .demo import run_demo

    return run_demo(out=Path(args.out), n=args.n, seed=args.seed, noise=args.noise)


def cmd_batch(args) -> int:
    """Analyse many trials in length buckets; results, summary.csv, resume."""
    from functools import partial

    from .batch import BatchError, run_batch
    from .lockstep import local_devices
    from .procs import ENV_PROGRESS_FD, part_summary_name, progress_from_env
    from .readers import load_from_args
    from .segment import AnalysisConfig

    try:
        cfg = AnalysisConfig(preset=args.preset, window_s=args.window, grow_method=getattr(args, "grow_method", "lm"),
                             stride_s=args.stride)
    except ValueError as e:  # AnalysisError names the setting
        _error(f"error: {e}")
        return 2
    hmm = None
    if getattr(args, "hmm", None):
        from .hmm_model import load_hmm

        try:
            hmm = load_hmm(args.hmm)
        except (OSError, ValueError) as e:
            _error(f"error: {e}")
            return 2
    if args.processes != 1:
        return _batch_processes(args)
    try:
        if args.distributed:
            from .procs import initialize_distributed

            try:
                initialize_distributed()
            except (RuntimeError, ValueError) as e:
                _error(f"error: --distributed: jax.distributed.initialize failed: {e}")
                return 2
        devices = local_devices(args.devices)
        child_progress = progress_from_env()  # one of `batch --processes N`'s processes
        if len(devices) > 1 and devices[0].platform == "cpu" and (args.chunk or 1) > 1:
            _error(
                f"warning: --devices {len(devices)} on the CPU: XLA's CPU runtime has hung sharded "
                "analyses of full-size trials (60 s at 25 Hz; see benchmarks/README.md, 'A hang seen "
                "on the CPU'), and host devices share the same cores; one device is the tested default"
            )
        inputs = args.trials
        if args.distributed:
            import jax

            from .batch import discover

            inputs = discover(inputs)[jax.process_index() :: jax.process_count()]
            # each process its own summary (`--processes` merges them, whatever their count)
            several = jax.process_count() > 1 or child_progress is not None
            summary = part_summary_name(jax.process_index()) if several else "summary.csv"
        else:
            summary = "summary.csv"
        outcomes = run_batch(
            inputs, args.out, cfg, hmm=hmm, devices=devices, resume=args.resume, chunk=args.chunk,
            loader=partial(load_from_args, args=args), diagnostics=not args.no_diagnostics,
            summary_name=summary, progress=child_progress or True,
        )
    except (BatchError, ValueError) as e:
        _error(f"error: {e}")
        return 2
    except KeyboardInterrupt:
        if not os.environ.get(ENV_PROGRESS_FD):  # the parent of `--processes` says it once
            _error("interrupted: the result files written so far are kept (rerun with --resume to finish)")
        return 130
    failed = [o for o in outcomes if o.status == "failed"]
    for o in failed:
        _error(f"error: {o.error}")
    if child_progress is None:  # the parent of `--processes` prints the whole batch's line
        _print_counts([o.status for o in outcomes], args.out)
    return 2 if failed else 0


def _print_counts(statuses, out) -> None:
    n_ok, n_res, n_failed = (sum(s == k for s in statuses) for k in ("ok", "resumed", "failed"))
    print(f"{n_ok} analysed, {n_res} resumed, {n_failed} failed; results and summary.csv in {out}/")


def _child_argv(argv: list[str]) -> list[str]:
    """``argv`` of a `batch --processes N` command without ``--processes N``, plus ``--distributed``."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
            continue
        if a == "--processes":
            skip = True
            continue
        if a.startswith("--processes="):
            continue
        out.append(a)
    return out + ["--distributed"]


def _batch_processes(args) -> int:
    """`batch --processes N`: N JAX processes on this machine (:mod:`contactjax.procs`), one bar,
    one merged summary.csv."""
    from . import procs
    from .batch import BatchError, discover, write_summary

    if args.processes < 1:
        _error(f"error: --processes {args.processes}: must be >= 1")
        return 2
    if args.distributed:
        _error("error: --processes starts its own multi-process run on this machine; leave out --distributed")
        return 2
    try:
        paths = discover(args.trials)
        Path(args.out).mkdir(parents=True, exist_ok=True)
    except BatchError as e:
        _error(f"error: {e}")
        return 2
    except OSError as e:
        _error(f"error: --out {args.out}: cannot create output folder ({e.strerror or e})")
        return 2
    n = min(args.processes, len(paths))
    cmd = [sys.executable, "-m", "contactjax.cli", *_child_argv(args.argv)]
    from tqdm import tqdm

    bar = tqdm(total=len(paths), desc=f"batch ({n} processes)", unit="trial", file=sys.stderr, smoothing=0.1)
    try:
        codes = procs.run(cmd, n, on_progress=bar.update)
    except (KeyboardInterrupt, procs.Terminated) as e:
        rows = procs.merge_summaries(Path(args.out), paths, n, write_summary)
        _error(f"interrupted ({str(e) or 'Ctrl-C'}): the processes were stopped; {sum(r['status'] == 'ok' for r in rows)} "
               f"results written so far are kept (rerun with --resume to finish)")
        return 143 if isinstance(e, procs.Terminated) else 130
    finally:
        bar.close()
    rows = procs.merge_summaries(Path(args.out), paths, n, write_summary)
    broken = [(i, c) for i, c in enumerate(codes) if c not in (0, 2)]
    for i, c in broken:
        how = f"was killed by signal {-c}" if c < 0 else f"exited with status {c}"
        _error(f"error: process {i} of {n} {how}; its remaining trials have no result "
               f"(rerun with --resume to finish them)")
    _print_counts([r["status"] for r in rows], args.out)
    return 2 if broken or any(c != 0 for c in codes) else 0


_STRIDE_HELP = ("time (s) between the centres of neighbouring window fits (0: a window on every analysis "
                "sample; k samples: ~1/k of the window fits' cost; AnalysisConfig.stride_s)")


_NOISE_HELP = ("pose noise of the simulated trials, std of position / rotation: low 0.02 mm / 0.02 deg, "
               "medium 0.05 mm / 0.05 deg, high 0.2 mm / 0.2 deg (simulate.NOISE_PRESETS)")
_PRESET_HELP = "transition preset of the final passes: HMM-2f (flexible) or HMM-2r (rigid)"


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
    d.add_argument("--seed", type=int, default=0, help="random seed of the simulated trials")
    d.add_argument("--noise", default="medium", choices=["low", "medium", "high"],
                   help=_NOISE_HELP)
    d.set_defaults(func=cmd_demo)

    s = sub.add_parser("simulate", help="write synthetic trials with ground truth")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--n", type=int, default=20, help="number of trials")
    s.add_argument("--seed", type=int, default=0, help="random seed (the same seed writes the same trials)")
    s.add_argument("--noise", default="medium", choices=["low", "medium", "high"],
                   help=_NOISE_HELP)
    s.add_argument("--rate", type=float, default=None, help="sampling rate (Hz); random 25..1000 if omitted")
    s.set_defaults(func=cmd_simulate)

    a = sub.add_parser("analyze", help="segment trials and estimate geometry; writes DIR/<stem>.json")
    a.add_argument(
        "trials", nargs="+",
        help="trial files (.npz, .csv, .bag, .db3, .mcap), ROS 2 bag folders, folders of .npz, or globs",
    )
    a.add_argument("--out", required=True, help="output folder for result JSON files")
    a.add_argument("--preset", default="flexible", choices=["flexible", "rigid"],
                   help=_PRESET_HELP)
    a.add_argument("--window", type=float, default=0.5, help="window length (s)")
    a.add_argument("--stride", type=float, default=0.0,
                   help=_STRIDE_HELP)
    a.add_argument("--hmm", default=None, help="decode the final passes with this tuned HMM (JSON from `contactjax tune`)")
    a.add_argument(
        "--task", default=None,
        help="task file (TOML, see docs/tasks.md): states, contact models, HMM, windows; replaces --preset/--window",
    )
    add_input_options(a)
    a.set_defaults(func=cmd_analyze)

    c = sub.add_parser("convert", help="read a CSV, ROS bag or joint-angle trial and write it as an NPZ trial")
    c.add_argument("input", help="trial file (.npz, .csv, .bag, .db3, .mcap) or ROS 2 bag folder")
    c.add_argument("--out", required=True, help="output trial file (.npz); <stem>.truth.json is written beside it when the input has one")
    add_input_options(c)
    c.set_defaults(func=cmd_convert)

    b = sub.add_parser(
        "batch",
        help="analyse many trials in length buckets (vmap over trials, sharded over devices); "
        "writes DIR/<stem>.json and DIR/summary.csv",
    )
    b.add_argument("trials", nargs="+", help="trial files, folders of .npz files, or globs")
    b.add_argument("--out", required=True, help="output folder for result JSON files and summary.csv")
    b.add_argument("--preset", default="flexible", choices=["flexible", "rigid"],
                   help=_PRESET_HELP)
    b.add_argument("--window", type=float, default=0.5, help="window length (s)")
    b.add_argument("--stride", type=float, default=0.0,
                   help=_STRIDE_HELP)
    b.add_argument("--grow-method", default="lm", choices=["lm", "newton"],
                   help="refit of pass 1's plane hypotheses: 'newton' is ~5x faster there, converged, and "
                   "can pick a different plane on a near tie (AnalysisConfig.grow_method)")
    b.add_argument("--resume", action="store_true", help="skip trials whose result file exists and is valid")
    b.add_argument("--devices", type=int, default=None,
                   help="devices to shard the trial axis over (default: all local devices; on the CPU "
                   "this many host devices are created)")
    b.add_argument("--chunk", type=int, default=None,
                   help="trials analysed together in lock step (default: 1 on the CPU, where batching "
                   "does not pay, 16 on a GPU)")
    b.add_argument("--hmm", default=None, help="tuned HMM (JSON from `contactjax tune`) for the final passes")
    b.add_argument("--no-diagnostics", action="store_true", help="leave per-sample diagnostics out of the result files")
    b.add_argument("--processes", type=int, default=1,
                   help="analyse with this many JAX processes on this machine, each pinned to its share "
                   "of the cores and taking every N-th trial (a jax.distributed run on one host); on the "
                   "CPU, where one process runs one trial at a time, set it to the number of cores")
    b.add_argument("--distributed", action="store_true",
                   help="multi-host run: call jax.distributed.initialize() (configured by its environment "
                   "variables) and analyse this process's share of the trials")
    add_input_options(b)
    b.set_defaults(func=cmd_batch)
    t = sub.add_parser(
        "tune",
        help="tune the final-pass HMM on trials (gradient objectives or EM); writes HMM JSON + convergence PNG",
    )
    t.add_argument("trials", nargs="+", help="trial files, folders of .npz files, or globs ('state' labels used by the supervised objectives)")
    t.add_argument("--out", required=True, help="output HMM file (.json); <stem>.convergence.png is written beside it")
    t.add_argument("--objective", default="marginal", choices=["marginal", "conditional", "semi", "em"],
                   help="marginal: likelihood of the features (no labels); conditional: of the labels given them; semi: both; em: Baum-Welch (contactjax.tune)")
    t.add_argument("--epochs", type=int, default=100, help="adam steps over all trials (EM: iterations)")
    t.add_argument("--lr", type=float, default=0.05, help="adam learning rate")
    t.add_argument("--preset", default="flexible", choices=["flexible", "rigid"], help="transition preset of the analysis and of the start")
    t.add_argument("--start", default=None, help="start from this HMM file instead of the hand-set default")
    from .readers import add_input_options as _add_input_options

    _add_input_options(t)
    t.set_defaults(func=cmd_tune)
    from .plots_cli import add_plot_parser

    add_plot_parser(sub)
    return ap


def _host_devices(argv) -> None:
    """``batch --devices N`` on the CPU: ask XLA for N host devices before JAX starts."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if "batch" not in argv or "--devices" not in argv:
        return
    try:
        n = int(argv[argv.index("--devices") + 1])
    except (IndexError, ValueError):
        return
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags and n > 1:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()


def _compile_cache() -> None:
    """Keep compiled programs on disk between runs when ``$CONTACTJAX_CACHE_DIR`` names a
    folder, so a second run skips compilation. Off by default: JAX writes cache entries
    in place, so a run killed mid-write can leave a truncated entry behind."""
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return  # the user configured JAX's cache directly
    where = os.environ.get("CONTACTJAX_CACHE_DIR", "off")
    if where.strip().lower() in ("", "0", "off", "none", "false"):
        return
    import jax

    try:
        Path(where).mkdir(parents=True, exist_ok=True)
    except OSError:
        return  # a read-only home: run without the cache
    jax.config.update("jax_compilation_cache_dir", where)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def main(argv=None) -> int:
    from .procs import pin_from_env

    # BLAS on one thread (contactjax.blas): jaxlib's LAPACK library is loaded at the first
    # analysis and reads this then; numpy's, loaded already, is limited per analysis
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    pin_from_env()  # a process of `batch --processes N`: its cores, before JAX starts threads
    _host_devices(argv)
    _compile_cache()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    args.argv = argv
    return int(args.func(args) or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
