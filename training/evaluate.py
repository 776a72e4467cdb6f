"""lens-evaluate: the paper's sensitivity curves (Fig. 4) and a calibration report for one network.

    lens-evaluate [--model_dir RUN] [--config C] --data_dir D [--split test] [--out eval/C]
    lens-evaluate compare eval/a/metrics.json eval/b/metrics.json [--labels a b] --out FIGURES

The first form classifies a split of the `substructure/<config>` dataset and writes into --out
`metrics.json`, `accuracy.png` (accuracy per m_high bin and per delta_chi2 bin, macro-only beside)
and `reliability.png`. If `RUN/calibration.json` is missing it first fits a temperature on the
validation split of the run's own config and writes that file. The second form draws several
metrics.json files on one figure, FIGURES/compare.png (a path ending in .png is that file), as
the paper's panels compare noise levels. The old spelling `--compare` still works, with a
deprecation message, for one release.

metrics.json: "config", "split", "data_version" (the builder version of the evaluated data, e.g.
"2.0.0"), "model_dir", "tta" ("none", or "d4": outputs averaged over 8 views), "trained_on",
"threshold", "n", "accuracy", "roc_auc", "macro_only" {n, k, accuracy, ci}, "substructure_bins" [{m_low, m_high, n, k,
accuracy, ci}], "substructure_outside_bins", "delta_chi2_bins" [{low, high, ...}] (the last
"high" is the string "inf"), "calibration" (see calibration.calibration_report, plus
"fitted_on"), "blind" {n, macro_only, substructure} (images to which the network is blind:
a whole dense layer off, so p is a constant; `models.paper_cnn.blind_images`), "plots"; with
--limit N (or --limit_from) also "limit" {n, bins [{m_low, m_high, n, frac_ge_25, frac_ge_100}],
examples [{index, m_high, delta_chi2, delta_chi2_marginal, p_substructure}],
network_by_delta_chi2_marginal [{low, high, n, tpr_at_fpr}]} (`limit_curve`, `network_on_limit`).
`ci` is the 95% Wilson interval [low, high]; empty bins hold n = 0 and null accuracy and ci.
Bins are [low, high), the last one closed.

The numbers come from `training.metrics` (pure numpy, no files or networks), the figures from
`training.figures`.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from lens_common.cli import fail
from training import calibration, runs
from training.cli import positive_int
from training.figures import plot_reliability, plot_sensitivity
from training.metrics import DELTA_CHI2_EDGES, THRESHOLD, jsonable, limit_curve, rates_above, summarize
from training.symmetry import TTA_CHOICES, averaged

METRICS_FILE = "metrics.json"
ACCURACY_PLOT = "accuracy.png"
RELIABILITY_PLOT = "reliability.png"
_FEATURES = ("image", "label", "m_high", "delta_chi2", "seed")


class EvaluateError(Exception):
    """Bad input to lens-evaluate; the message says what and where."""


# ---------------------------------------------------------------- data and network

def predict_split(model, config: str, data_dir, split: str, batch_size: int = 256,
                  tta: str = "none") -> dict:
    """Softmax outputs and truth for every example of a split, in the dataset's stored order;
    with `tta` "d4" the outputs are means over each image's 8 views (`training.symmetry`).

    Returns {"probs": (N, 2), "label": (N,), "m_high": (N,), "delta_chi2": (N,), "seed": (N,),
    "blind": (N,) bool (`models.paper_cnn.blind_images`)} as numpy.
    Raises EvaluateError when the split cannot be loaded.
    """
    import tensorflow as tf
    import tensorflow_datasets as tfds
    from training.data import DataError, check_built
    try:
        builder = check_built(config, data_dir)  # never build here: 100k images are no side effect
    except DataError as err:
        raise EvaluateError(str(err)) from None
    where = data_dir or "the default TFDS folder"
    try:
        ds = builder.as_dataset(split=split, shuffle_files=False)
    except Exception as err:  # tfds raises several types for a bad split name
        raise EvaluateError(f"cannot load substructure/{config} split {split!r} from {where}: "
                            f"{err}") from None
    # Keep only fixed-shape features: the ragged subhalo catalogues cannot be batched.
    ds = ds.map(lambda ex: {k: ex[k] for k in _FEATURES}).batch(batch_size)
    ds = ds.prefetch(tf.data.AUTOTUNE)
    from models.paper_cnn import blind_images, split_outputs, with_dense_units
    joint, names = with_dense_units(model)

    def predict(images):
        probs, units = split_outputs(joint.predict_on_batch(images), names)
        return probs.astype(np.float64), blind_images(units, len(probs))

    out = {k: [] for k in ("probs", "blind", *_FEATURES[1:])}
    for batch in tfds.as_numpy(ds):
        probs, blind = averaged(predict, batch["image"], tta)
        out["probs"].append(probs)
        out["blind"].append(blind)
        for k in _FEATURES[1:]:
            out[k].append(batch[k])
    if not out["label"]:
        raise EvaluateError(f"substructure/{config} split {split!r} is empty")
    return {k: np.concatenate(v) for k, v in out.items()}


def ensure_temperature(run: Path, model, config: str, data_dir, batch_size: int,
                       refit: bool = False, tta: str = "none") -> dict:
    """The run's calibration info for outputs averaged as `tta`, fitting T on `config`'s
    validation split when needed.

    Reads `RUN/calibration.json` (`calibration.calibration_file(tta)`); if it is absent, fitted
    for another model.keras, or `refit` is set, fits a temperature on the
    validation split and writes the file (a read-only shipped folder only gets a warning).
    Returns the calibration dict (at least "temperature" and "fitted_on").
    """
    digest = runs.model_digest(run)
    info = None if refit else calibration.read_calibration(run, tta)
    if info is not None and calibration.matches_model(info, digest):
        return info
    if info is not None:
        print(f"lens-evaluate: {run / calibration.calibration_file(tta)} was fitted for another "
              f"model.keras (retrained?); fitting it again", file=sys.stderr)
    val = predict_split(model, config, data_dir, "validation", batch_size, tta)
    logits = calibration.logits_from_probs(val["probs"])
    temperature = calibration.fit_temperature(logits, val["label"])
    fitted_on = {"config": config, "split": "validation", "n": int(len(val["label"]))}
    nll_before = calibration.negative_log_likelihood(logits, val["label"], 1.0)
    nll_after = calibration.negative_log_likelihood(logits, val["label"], temperature)
    try:
        path = calibration.write_calibration(run, temperature, fitted_on, nll_before, nll_after,
                                             digest, tta)
        print(f"lens-evaluate: fitted T = {temperature:.4g} on {config} validation "
              f"(NLL {nll_before:.4f} -> {nll_after:.4f}); wrote {path}", file=sys.stderr)
    except OSError as err:
        print(f"lens-evaluate: fitted T = {temperature:.4g} but cannot write it to {run}: {err}",
              file=sys.stderr)
    return {"temperature": temperature, "fitted_on": fitted_on, "nll_before": nll_before,
            "nll_after": nll_after, "model_sha256": digest}


def _marginal_one(job):
    """(index, m_high, delta_chi2, delta_chi2_marginal) of example `index` of (config, split)."""
    config, split, index = job
    import lens_tfds
    from lens_tfds import observer

    example = lens_tfds.generate_example(config, split, index)
    fit = observer.delta_chi2_marginal(example, config)
    return (index, float(example["m_high"]), float(example["delta_chi2"]),
            float(fit["delta_chi2_marginal"]))


def marginal_limit(config: str, split: str, n: int, workers: int | None = None) -> dict:
    """Returns `limit_curve` of the first n substructure examples of a split by index (odd
    indices: the class is the seed's parity; TFDS stores them in hashed order), with the
    per-example values under "examples".

    The examples are made again from their seeds by `lens_tfds.generate_example`, which gives
    exactly the stored ones, and fitted by `lens_tfds.observer` in `workers` processes (default
    one per core), with progress on stderr.
    """
    import multiprocessing
    import os
    import time

    jobs = [(config, split, 2 * i + 1) for i in range(n)]
    workers = workers or os.cpu_count() or 1
    rows, start = [], time.time()
    print(f"lens-evaluate: marginal ideal observer on {n} substructure images of {config} {split} "
          f"({workers} processes)", file=sys.stderr, flush=True)
    with multiprocessing.get_context("spawn").Pool(min(workers, n)) as pool:
        for row in pool.imap_unordered(_marginal_one, jobs):
            rows.append(row)
            done = len(rows)
            if done == n or done % max(1, n // 20) == 0:
                left = (time.time() - start) / done * (n - done)
                print(f"lens-evaluate: limit {done}/{n}, about {left / 60:.1f} min left",
                      file=sys.stderr, flush=True)
    rows.sort()
    curve = limit_curve([r[1] for r in rows], [r[3] for r in rows])
    curve["examples"] = [{"index": i, "m_high": m, "delta_chi2": d, "delta_chi2_marginal": c}
                         for i, m, d, c in rows]
    return curve


def read_limit(path, config: str, split: str) -> dict:
    """The limit curve of an earlier `--limit` evaluation (its metrics.json at `path`), recomputed
    from its per-example delta_chi2_marginal, which depends on the images only, not the network.
    Raises EvaluateError unless it holds a limit for the same config and split."""
    try:
        earlier = json.loads(Path(path).read_text())
        examples = earlier["limit"]["examples"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise EvaluateError(f"--limit_from {path}: no limit examples there ({type(err).__name__}: "
                            f"{err}); make one with --limit N") from None
    if (earlier.get("config"), earlier.get("split")) != (config, split):
        raise EvaluateError(f"--limit_from {path}: its limit is for {earlier.get('config')} "
                            f"{earlier.get('split')}, not {config} {split}")
    examples = [{k: e[k] for k in ("index", "m_high", "delta_chi2", "delta_chi2_marginal")}
                for e in examples]
    curve = limit_curve([e["m_high"] for e in examples], [e["delta_chi2_marginal"] for e in examples])
    return {**curve, "examples": examples}


def network_on_limit(curve: dict, data: dict, split: str, thresholds: dict) -> dict:
    """Returns the limit curve with the network beside it: each example's "p_substructure",
    taken from `predict_split`'s `data` of the same split by seed, and
    "network_by_delta_chi2_marginal", the network's true-positive rate at the split's FPR
    `thresholds` per DELTA_CHI2_EDGES bin of delta_chi2_marginal: how much of the evidence no
    smooth model explains the network uses. Raises EvaluateError for an example not in `data`."""
    from lens_tfds.example import example_seed

    p_of_seed = dict(zip(data["seed"].tolist(), data["probs"][:, 1].tolist()))
    try:
        p = [p_of_seed[example_seed(split, e["index"])] for e in curve["examples"]]
    except KeyError:
        raise EvaluateError(f"the limit's examples are not all in this {split} split (a smaller build?)") from None
    examples = [{**e, "p_substructure": q} for e, q in zip(curve["examples"], p)]
    by_chi2 = rates_above(p, [e["delta_chi2_marginal"] for e in examples], DELTA_CHI2_EDGES, thresholds)
    return {**curve, "examples": examples, "network_by_delta_chi2_marginal": by_chi2}


def evaluate_run(model_dir, config: str | None, data_dir, split: str, out=None,
                 threshold: float = THRESHOLD, batch_size: int = 256,
                 refit_calibration: bool = False, network: str | None = None,
                 limit: int | None = None, limit_from=None, tta: str = "none") -> dict:
    """Evaluate a run on a split; write metrics.json and the plots into `out`; return metrics.

    `model_dir` None means the shipped network `network` (default runs.DEFAULT_SHIPPED). `config`
    None means the run's own config.
    `out` None means eval/<config>; the folder actually used is metrics["out"]. `limit` N adds
    the marginal ideal observer's limit curve on the first N substructure images (`marginal_limit`),
    `limit_from` the one of an earlier evaluation's metrics.json (`read_limit`); either way with
    the network beside it (`network_on_limit`). `tta` "d4" evaluates the mean output over each
    image's 8 views (`training.symmetry`), with its own temperature.
    Raises runs.RunError or EvaluateError with a message for the user.
    """
    run, description = runs.resolve_run(model_dir, network)
    print(f"lens-evaluate: using {description}", file=sys.stderr)
    trained_on = runs.run_config(run)
    config = config or trained_on
    if config is None:
        raise EvaluateError(f"{run / runs.RUN_FILE} names no config; pass --config")
    if limit and limit_from:
        raise EvaluateError("give --limit or --limit_from, not both")
    earlier = read_limit(limit_from, config, split) if limit_from else None
    model = runs.load_model(run)
    cal = ensure_temperature(run, model, trained_on or config, data_dir, batch_size,
                             refit_calibration, tta)
    data = predict_split(model, config, data_dir, split, batch_size, tta)
    from training.data import data_version
    metrics = {"config": config, "split": split, "data_version": data_version(config, data_dir),
               "model_dir": str(run), "tta": tta,
               "trained_on": trained_on, "decision": "substructure if p_substructure > threshold "
               "(raw softmax; temperature scaling does not move a 0.5 threshold)"}
    metrics.update(summarize(data["probs"][:, 1], data["label"], data["m_high"],
                             data["delta_chi2"], threshold))
    # Images whose whole dense layer is off get a constant p: ties that a fixed FPR cannot split.
    metrics["blind"] = {"n": int(data["blind"].sum()),
                        "macro_only": int((data["blind"] & (data["label"] == 0)).sum()),
                        "substructure": int((data["blind"] & (data["label"] == 1)).sum())}
    if limit or earlier:
        curve = earlier or marginal_limit(config, split, min(limit, int(data["label"].sum())))
        metrics["limit"] = network_on_limit(curve, data, split, metrics["fpr_thresholds"])
    report = calibration.calibration_report(data["probs"], data["label"], cal["temperature"])
    report["fitted_on"] = cal.get("fitted_on")
    metrics["calibration"] = report
    metrics["plots"] = [ACCURACY_PLOT, RELIABILITY_PLOT]
    out = Path(out) if out else Path("eval") / config
    metrics["out"] = str(out)
    out.mkdir(parents=True, exist_ok=True)
    metrics = jsonable(metrics)
    (out / METRICS_FILE).write_text(json.dumps(metrics, indent=2) + "\n")
    plot_sensitivity([metrics], [config], out / ACCURACY_PLOT)
    plot_reliability(metrics, out / RELIABILITY_PLOT)
    return metrics


def compare(metrics_paths: list, labels: list[str] | None, out) -> None:
    """Overlay several metrics.json files (e.g. three noise levels) on one Fig. 4 PNG `out`.

    Labels default to each file's config name. Raises EvaluateError for unreadable files,
    mismatched bins or a wrong number of labels.
    """
    metrics_list = []
    for path in metrics_paths:
        try:
            metrics = json.loads(Path(path).read_text())
            missing = [k for k in ("threshold", "macro_only", "substructure_bins",
                                   "delta_chi2_bins") if k not in metrics]
        except (OSError, ValueError, TypeError) as err:
            raise EvaluateError(f"{path}: not a lens-evaluate metrics.json ({err})") from None
        if missing:
            raise EvaluateError(f"{path}: not a lens-evaluate metrics.json (lacks {missing})")
        metrics_list.append(metrics)
    edges = [[(b["m_low"], b["m_high"]) for b in m["substructure_bins"]] for m in metrics_list]
    if any(e != edges[0] for e in edges):
        raise EvaluateError("the metrics files use different m_high bins; cannot overlay them")
    if labels is None:
        labels = [m.get("config", str(p)) for m, p in zip(metrics_list, metrics_paths)]
    elif len(labels) != len(metrics_list):
        raise EvaluateError(f"{len(labels)} --labels for {len(metrics_list)} metrics files")
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    plot_sensitivity(metrics_list, labels, out)


# ---------------------------------------------------------------- command line

def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lens-evaluate",
        description="Accuracy per m_high bin (the paper's Fig. 4), per ideal-observer delta_chi2 "
                    "bin, ROC AUC and calibration of a trained network on a dataset split. "
                    "`lens-evaluate compare --help`: several such evaluations on one figure.")
    parser.add_argument("--model_dir", default=None, help="lens-fit run folder")
    parser.add_argument("--network", default=None, metavar="NAME",
                        help="a network shipped with the package (lens-predict --list); default: "
                             f"{runs.DEFAULT_SHIPPED}, the paper's network")
    parser.add_argument("--config", default=None,
                        help="dataset config to evaluate on (default: the run's own config)")
    parser.add_argument("--data_dir", default=None, help="TFDS data folder (default: TFDS's own)")
    parser.add_argument("--split", default="test", help="split to evaluate (default: test)")
    parser.add_argument("--out", default=None,
                        help="output folder (default eval/<config>)")
    parser.add_argument("--threshold", type=float, default=THRESHOLD,
                        help="decision threshold on p_substructure (default 0.5, as the paper)")
    parser.add_argument("--batch_size", type=positive_int, default=256)
    parser.add_argument("--limit", type=positive_int, default=None, metavar="N",
                        help="also fit the marginal ideal observer to the first N substructure "
                             "images (seconds each) and write its limit curve")
    parser.add_argument("--limit_from", default=None, metavar="METRICS_JSON",
                        help="the limit curve of an earlier --limit evaluation of the same config "
                             "and split, instead of fitting again (the fit does not depend on the network)")
    parser.add_argument("--refit_calibration", action="store_true",
                        help="fit the temperature again even if RUN/calibration.json exists")
    parser.add_argument("--tta", choices=TTA_CHOICES, default="none",
                        help="d4: each image's probability is the mean over its 8 quarter turns and "
                             "flips, with a temperature of its own (RUN/calibration_d4.json); "
                             "default none, as the paper")
    parser.add_argument("--compare", nargs="+", metavar="METRICS_JSON", default=None,
                        help="deprecated: use `lens-evaluate compare`")
    parser.add_argument("--labels", nargs="+", default=None, help="deprecated, with --compare")
    return parser


COMPARE_FILE = "compare.png"


def _compare_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lens-evaluate compare",
        description="Several lens-evaluate results (metrics.json files) on one figure.")
    parser.add_argument("metrics", nargs="+", metavar="METRICS_JSON")
    parser.add_argument("--labels", nargs="+", default=None,
                        help="legend labels (default: each file's config)")
    parser.add_argument("--out", required=True, metavar="DIR",
                        help=f"folder for {COMPARE_FILE} (a path ending in .png is that file)")
    return parser


def compare_path(out: str) -> Path:
    """Returns the PNG that `compare --out OUT` names: OUT if it ends in .png, else OUT/compare.png."""
    out = Path(out)
    return out if out.suffix.lower() == ".png" else out / COMPARE_FILE


def _run_compare(metrics, labels, out) -> int:
    path = compare_path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    compare(metrics, labels, path)
    print(f"lens-evaluate: wrote {path}", file=sys.stderr)
    return 0


def main(argv=None) -> int:
    """Run lens-evaluate on `argv` (default sys.argv[1:]); returns the exit status."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["compare"]:
        args = _compare_parser().parse_args(argv[1:])
        try:
            return _run_compare(args.metrics, args.labels, args.out)
        except EvaluateError as err:
            return fail("lens-evaluate", err)
        except OSError as err:
            return fail("lens-evaluate", f"cannot write {err.filename}: {err.strerror}")
    parser = _parser()
    args = parser.parse_args(argv)
    try:
        if args.compare:
            print("lens-evaluate: --compare is deprecated; use: lens-evaluate compare "
                  "METRICS_JSON ... --out DIR", file=sys.stderr)
            if not args.out:
                raise EvaluateError("compare needs --out DIR")
            return _run_compare(args.compare, args.labels, args.out)
        if not 0.0 < args.threshold < 1.0:
            raise EvaluateError(f"--threshold {args.threshold} must lie strictly between 0 and 1")
        metrics = evaluate_run(args.model_dir, args.config, args.data_dir, args.split, args.out,
                               args.threshold, args.batch_size, args.refit_calibration,
                               args.network, args.limit, args.limit_from, args.tta)
    except (runs.RunError, EvaluateError) as err:
        return fail("lens-evaluate", err)
    except OSError as err:  # an unwritable --out, a full disk
        return fail("lens-evaluate", f"cannot write {err.filename}: {err.strerror}")
    cal = metrics["calibration"]
    print(f"lens-evaluate: {metrics['config']} {metrics['split']}: accuracy "
          f"{_fmt(metrics['accuracy'])}, macro-only {_fmt(metrics['macro_only']['accuracy'])}, "
          f"AUC {_fmt(metrics['roc_auc'])}, ECE {_fmt(cal['ece_raw'])} raw / "
          f"{_fmt(cal['ece_calibrated'])} at T = {cal['temperature']:.4g}; wrote {metrics['out']}",
          file=sys.stderr)
    if metrics["blind"]["n"]:
        print(f"lens-evaluate: the network is blind to {metrics['blind']['n']} of {metrics['n']} images "
              "(a whole dense layer off: p is fixed by the layers after it)", file=sys.stderr)
    return 0


def _fmt(value) -> str:
    """A metric for the console: 4 decimals, or 'n/a' for a missing (None) value."""
    return "n/a" if value is None else f"{value:.4f}"


if __name__ == "__main__":
    sys.exit(main())
