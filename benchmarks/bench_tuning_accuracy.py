"""Does tuning the final-pass HMM beat the hand-set default? (frame accuracy on held-out trials)

Train set: ``simulate_many(n_train, seed, noise="high")`` (likely and unexpected
sequences, labels used only by the supervised objectives). Test set: a separate
seed, high noise (0.2 mm, 0.2 deg), unexpected sequences only. Every trial is
analysed once with the default HMM; its final-pass features (face gap, wall gap,
tilt, noise scale) form the TuningSet. Models are tuned with the marginal,
conditional and semi-supervised objectives (and EM), then the test set is
re-analysed with each (``analyze(trial, hmm=model)``: passes >= 3, pooled geometry
included, run again with the tuned decode) and scored with
``metrics.frame_accuracy`` (``evaluate.score_trial``; samples within 3 of a true
transition excluded). A cheaper "re-decode" score (the tuned HMM applied to the
default run's final-pass features, no re-analysis) is printed beside it.

Usage: ``python benchmarks/bench_tuning_accuracy.py [--n-train 20] [--n-test 12]
[--epochs 100] [--lr 0.05] [--out tuning_accuracy.json]``
"""

from __future__ import annotations

import argparse
import pickle
import time
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from contactjax import evaluate, hmm_model, metrics, segment, simulate, tune
from contactjax.io import write_json_atomic


def test_trials(n: int, seed: int, rate: float | None):
    """High-noise trials with unexpected sequences (both contact-point flavours)."""
    out = []
    for i, ss in enumerate(np.random.SeedSequence(seed).spawn(n)):
        rng = np.random.default_rng(ss)
        r = float(rate) if rate is not None else float(round(np.exp(rng.uniform(np.log(25), np.log(1000)))))
        cfg = simulate.SimConfig.preset("high", rate=r, sequence="unexpected",
                                        contact_point="fixed" if i % 2 == 0 else "moving")
        out.append(simulate.simulate_trial(rng, cfg, name=f"test_{i:03d}"))
    return out


def analyse_all(trials, label, hmm=None, cache=None):
    """Analyse every trial. With ``cache`` (a folder) each default-HMM result is stored
    there as it completes and reused by a later run (a pickle of this script's own
    results: a benchmark scratch file, never user input)."""
    results = []
    t0 = time.perf_counter()
    for i, tr in enumerate(trials):
        path = None if cache is None else Path(cache) / f"{label.replace(' ', '_')}_{tr.name}.pkl"
        if path is not None and path.exists():
            with open(path, "rb") as fh:
                results.append(pickle.load(fh))
            continue
        results.append(segment.analyze(tr, hmm=hmm))
        if path is not None:
            with open(path, "wb") as fh:
                pickle.dump(results[-1], fh)
        print(f"  {label}: {i + 1}/{len(trials)} ({time.perf_counter() - t0:.0f} s)", flush=True)
    return results


def accuracies(trials, results):
    return np.array([evaluate.score_trial(tr, r).accuracy for tr, r in zip(trials, results)])


def redecode_accuracy(model, trials, results):
    """Frame accuracy of ``model`` decoding the default run's final-pass features (no re-analysis)."""
    acc = []
    for tr, res in zip(trials, results):
        d = res.diagnostics
        if "face_gap" not in d:  # "no contact" result: nothing for the final passes to decode
            acc.append(metrics.frame_accuracy(tr.state, res.states))
            continue
        dt = float(np.median(np.diff(d["analysis_t"])))
        path = hmm_model.decode(model, d["face_gap"], d["wall_gap"], d["tilt"], float(d["noise_scale"]), dt)
        states = (path + 1)[np.arange(len(tr.t)) // int(d["block"])]
        acc.append(metrics.frame_accuracy(tr.state, states))
    return np.array(acc)


def print_table(rows):
    print("\nframe accuracy (median / mean / min over trials, %)")
    print(f"{'model':<20} {'test: full re-analysis':>26} {'test: re-decode':>26} {'train: re-decode':>26}")
    fmt = lambda s: f"{100 * s['median']:6.2f} / {100 * s['mean']:6.2f} / {100 * s['min']:6.2f}" if s else "-"
    for name, row in rows.items():
        print(f"{name:<20} {fmt(row.get('full_test')):>26} {fmt(row['redecode_test']):>26} "
              f"{fmt(row['redecode_train']):>26}", flush=True)


def summary(acc):
    return {"median": float(np.median(acc)), "mean": float(np.mean(acc)), "min": float(np.min(acc))}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-train", type=int, default=20)
    ap.add_argument("--n-test", type=int, default=12)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--test-seed", type=int, default=1011)
    ap.add_argument("--rate", type=float, default=50.0, help="sampling rate (Hz); 0 = random 25..1000 Hz")
    ap.add_argument("--epochs", type=int, default=100)
    ap.add_argument("--lr", type=float, default=0.05)
    ap.add_argument("--clean-min", type=float, default=0.7,
                    help="conditional_clean: label only trials the default analysis gets this right")
    ap.add_argument("--full", default="conditional,marginal,semi,em,conditional_clean,conditional_clean_reg",
                    help="models re-analysed end to end (comma list; others only re-decoded)")
    ap.add_argument("--runs", default="", help="comma list of tuning runs to do (default: all)")
    ap.add_argument("--out", default="tuning_accuracy.json")
    ap.add_argument("--cache", default=None, help="folder to keep the default analyses in (reused when present)")
    args = ap.parse_args(argv)
    # reuse compiled programs across runs (the CLI does the same)
    import jax

    jax.config.update("jax_compilation_cache_dir", str(Path.home() / ".cache" / "contactjax" / "jax"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    rate = None if args.rate == 0 else args.rate
    t_start = time.perf_counter()

    train = simulate.simulate_many(args.n_train, args.seed, noise="high", rate=rate)
    test = test_trials(args.n_test, args.test_seed, rate)
    print(f"train {len(train)} trials, test {len(test)} trials (high noise, unexpected sequences)")

    cache = None
    if args.cache:
        cache = Path(args.cache) / f"s{args.seed}_t{args.test_seed}_r{args.rate:g}"
        cache.mkdir(parents=True, exist_ok=True)
    res_train = analyse_all(train, "default train", cache=cache)
    res_test = analyse_all(test, "default test", cache=cache)
    data_train = tune.features_from_results(train, res_train)
    acc_default_train = accuracies(train, res_train)
    acc_default = accuracies(test, res_test)
    print(f"default: train median {np.median(acc_default_train):.4f}, test median {np.median(acc_default):.4f}")

    m0 = hmm_model.default_hmm()
    lab = np.asarray(data_train.labelled).copy()
    half = lab.copy()
    half[1::2] = False  # semi-supervised: labels on every other training trial only
    data_semi = eqx.tree_at(lambda s: s.labelled, data_train, jnp.asarray(half))
    # "clean" labels: only trials whose default analysis agrees with their labels on >= 70 % of
    # the samples; where it does not, the upstream geometry (plane, hole) is wrong and the
    # final-pass features carry no information about the labels, so fitting them to the labels
    # distorts the emissions for every other trial (a user with labels can apply this test too)
    clean = lab & (acc_default_train >= args.clean_min)
    data_clean = eqx.tree_at(lambda s: s.labelled, data_train, jnp.asarray(clean))
    print(f"clean labelled training trials: {int(clean.sum())} of {int(lab.sum())}")
    runs = {
        "marginal": (data_train.without_labels(), "marginal", {}),
        "conditional": (data_train, "conditional", {}),
        "semi": (data_semi, "semi", {}),
        "em": (data_train.without_labels(), "em", {}),
        "conditional_reg": (data_train, "conditional", {"reg": 1e-3}),
        "conditional_clean": (data_clean, "conditional", {}),
        "conditional_clean_reg": (data_clean, "conditional", {"reg": 1e-3}),
        "conditional_trans": (data_train, "conditional", {"trainable": ("init_logits", "trans_logits")}),
        "conditional_emis": (data_train, "conditional", {"trainable": ("means", "log_scales", "log_gap_scale")}),
    }
    if args.runs:
        runs = {k: v for k, v in runs.items() if k in args.runs.split(",")}
    models = {"default": m0}
    report = {"config": vars(args), "runs": {}}
    for name, (data, obj, kw) in runs.items():
        t0 = time.perf_counter()
        epochs = 30 if obj == "em" else args.epochs
        model, hist = tune.fit(m0, data, obj, epochs=epochs, lr=args.lr, **kw)
        models[name] = model
        report["runs"][name] = {"objective": obj, "options": {k: list(v) if isinstance(v, tuple) else v for k, v in kw.items()},
                                "loss_first": hist[0], "loss_last": hist[-1], "fit_s": time.perf_counter() - t0}
        print(f"tuned {name:<18} loss {hist[0]:.5g} -> {hist[-1]:.5g} in {time.perf_counter() - t0:.1f} s", flush=True)

    rows = {}
    for name, model in models.items():
        rows[name] = {"redecode_test": summary(redecode_accuracy(model, test, res_test)),
                      "redecode_train": summary(redecode_accuracy(model, train, res_train))}
        hmm_model.save_hmm(Path(args.out).with_suffix("").as_posix() + f".{name}.hmm.json", model)
    rows["default"]["full_test"] = summary(acc_default)
    rows["default"]["full_test_per_trial"] = acc_default.tolist()
    report["accuracy"] = rows
    report["default_train"] = summary(acc_default_train)
    print_table(rows)
    write_json_atomic(args.out, report)
    for name in [n for n in args.full.split(",") if n in models and n != "default"]:
        res = analyse_all(test, f"{name} test", hmm=models[name])
        acc = accuracies(test, res)
        rows[name]["full_test"] = summary(acc)
        rows[name]["full_test_per_trial"] = acc.tolist()
        report["total_s"] = time.perf_counter() - t_start
        write_json_atomic(args.out, report)  # keep what is done if the run is cut short
    report["total_s"] = time.perf_counter() - t_start
    print_table(rows)
    print(f"total {report['total_s']:.0f} s")
    write_json_atomic(args.out, report)
    print(f"wrote {args.out}")
    return report


if __name__ == "__main__":
    main()
