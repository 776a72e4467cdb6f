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

metrics.json: "config", "split", "model_dir", "trained_on", "threshold", "n", "accuracy",
"roc_auc", "macro_only" {n, k, accuracy, ci}, "substructure_bins" [{m_low, m_high, n, k,
accuracy, ci}], "substructure_outside_bins", "delta_chi2_bins" [{low, high, ...}] (the last
"high" is the string "inf"), "calibration" (see calibration.calibration_report, plus
"fitted_on"), "plots"; with --limit N also "limit" {n, bins [{m_low, m_high, n, frac_ge_25,
frac_ge_100}], examples} (`limit_curve`). `ci` is the 95% Wilson interval [low, high]; empty bins hold n = 0 and
null accuracy and ci. Bins are [low, high), the last one closed.

The numbers come from pure numpy functions (`wilson_interval`, `binned_accuracy`, `roc_auc`,
`summarize`) that know nothing of files or networks.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
from scipy import stats

from training import calibration, runs
from training.cli import fail, positive_int

MASS_EDGES = (1e8, 5e8, 1e9, 5e9, 1e10, 5e10, 1e11)  # M_sun, the paper's Fig. 4 bins
DELTA_CHI2_EDGES = (0.0, 1.0, 4.0, 9.0, 25.0, 100.0, 400.0, math.inf)
THRESHOLD = 0.5  # on p_substructure, as the paper (argmax of the softmax)
FPRS = (0.01, 0.05, 0.1)  # false-positive rates on macro-only images for tpr_at_fpr
PLOT_FPR = 0.1
Z_95 = 1.959963984540054  # two-sided 95% normal quantile
METRICS_FILE = "metrics.json"
ACCURACY_PLOT = "accuracy.png"
RELIABILITY_PLOT = "reliability.png"
_FEATURES = ("image", "label", "m_high", "delta_chi2")


class EvaluateError(Exception):
    """Bad input to lens-evaluate; the message says what and where."""


# ---------------------------------------------------------------- pure numbers

def wilson_interval(k, n, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval (low, high) for k successes in n trials; (nan, nan) when n == 0.

    Unlike the normal approximation it stays inside [0, 1] and is sensible at k = 0 or k = n,
    which is where the paper's low- and high-mass bins sit.
    """
    if n == 0:
        return (math.nan, math.nan)
    phat = k / n
    denom = 1.0 + z * z / n
    centre = (phat + z * z / (2 * n)) / denom
    half = z * math.sqrt(phat * (1 - phat) / n + z * z / (4 * n * n)) / denom
    # At k = 0 (k = n) the bound is exactly 0 (1); say so instead of trusting round-off.
    low = 0.0 if k == 0 else max(0.0, centre - half)
    high = 1.0 if k == n else min(1.0, centre + half)
    return (low, high)


def predicted_labels(p_substructure, threshold: float = THRESHOLD) -> np.ndarray:
    """1 where p_substructure > threshold, else 0 (at 0.5 this is the softmax argmax)."""
    return (np.asarray(p_substructure) > threshold).astype(np.int64)


def _bin_masks(values, edges):
    """(low, high, mask) for each bin of `edges` over `values`: [low, high), the last closed."""
    values = np.asarray(values, dtype=np.float64)
    edges = [float(e) for e in edges]
    for i, (low, high) in enumerate(zip(edges[:-1], edges[1:])):
        last = i == len(edges) - 2
        yield low, high, (values >= low) & ((values <= high) if last else (values < high))


def binned_accuracy(p, labels, values, edges, threshold: float = THRESHOLD,
                    edge_keys: tuple[str, str] = ("low", "high")) -> list[dict]:
    """Accuracy of thresholded `p` against `labels`, in bins of `values` with bin `edges`.

    Bins are [low, high) except the last, [low, high]; examples outside all bins are ignored.
    Returns one dict per bin: the two edges (named by `edge_keys`), `n` (examples in the bin),
    `k` (correct ones), `accuracy` (k / n, None if n == 0) and `ci` ([low, high] 95% Wilson
    interval, None if n == 0).
    """
    correct = predicted_labels(p, threshold) == np.asarray(labels, dtype=np.int64)
    bins = []
    for low, high, inside in _bin_masks(values, edges):
        n, k = int(inside.sum()), int(correct[inside].sum())
        bins.append({edge_keys[0]: low, edge_keys[1]: high, "n": n, "k": k,
                     "accuracy": k / n if n else None,
                     "ci": list(wilson_interval(k, n)) if n else None})
    return bins


def roc_auc(p, labels) -> float:
    """Area under the ROC curve of score `p` for binary `labels` (Mann-Whitney rank statistic).

    Ties count one half. Returns NaN unless both classes are present.
    """
    p = np.asarray(p, dtype=np.float64)
    y = np.asarray(labels, dtype=np.int64)
    n_pos, n_neg = int((y == 1).sum()), int((y == 0).sum())
    if n_pos == 0 or n_neg == 0:
        return math.nan
    ranks = stats.rankdata(p)  # mid-ranks for ties
    return float((ranks[y == 1].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def threshold_at_fpr(p_negative, fpr: float) -> float:
    """The least threshold t at which at most a fraction `fpr` of `p_negative` lies above t
    (decisions are p > t, as `predicted_labels`); NaN if there are no negatives."""
    p = np.sort(np.asarray(p_negative, dtype=np.float64))[::-1]
    if not len(p):
        return math.nan
    allowed = int(math.floor(fpr * len(p) + 1e-9))
    return float(p[allowed]) if allowed < len(p) else -math.inf


def tpr_at_fpr(p, labels, values, edges, fprs=FPRS) -> tuple[dict, list[dict]]:
    """True-positive rates per bin of `values` at the thresholds where the negatives (label 0)
    reach each false-positive rate in `fprs`, and the ROC AUC of the negatives against each bin.

    Returns ({str(fpr): threshold}, [{low, high, n, tpr_at_fpr {str(fpr): rate or None},
    roc_auc}]), bins as in `binned_accuracy`.
    """
    p = np.asarray(p, dtype=np.float64)
    labels = np.asarray(labels, dtype=np.int64)
    neg = p[labels == 0]
    thresholds = {f"{f:g}": threshold_at_fpr(neg, f) for f in fprs}
    bins = []
    for low, high, inside in _bin_masks(values, edges):
        pos = p[inside & (labels == 1)]
        rates = {k: float(np.mean(pos > t)) if len(pos) and not math.isnan(t) else None
                 for k, t in thresholds.items()}
        scores = np.concatenate([neg, pos])
        truth = np.concatenate([np.zeros(len(neg), np.int64), np.ones(len(pos), np.int64)])
        bins.append({"low": low, "high": high, "n": int(len(pos)), "tpr_at_fpr": rates,
                     "roc_auc": roc_auc(scores, truth)})
    return thresholds, bins


def comparison_table(results: dict, label: str, edges=MASS_EDGES) -> str:
    """Returns a text table of networks side by side: validation AUC per epoch, then TPR % at FPR
    10% per bin of `edges`; results: {name: {"val_auc": [per epoch], "tpr_at_fpr_0.1": [per bin]}}."""
    width = max(9, *(len(n) for n in results))
    epochs = min(len(r["val_auc"]) for r in results.values())
    lines = ["epoch  " + "  ".join(f"{n:>{width}s}" for n in results)]
    lines += [f"{e:5d}  " + "  ".join(f"{r['val_auc'][e]:{width}.4f}" for r in results.values())
              for e in range(epochs)]
    lines += ["", "TPR % at FPR 10% per m_high bin (validation)",
              f"{label:{width}s} " + " ".join(f"{lo:.0e}-{hi:.0e}".rjust(13) for lo, hi in zip(edges[:-1], edges[1:]))]
    for name, r in results.items():
        lines.append(f"{name:{width}s} " + " ".join(f"{100 * v:13.1f}" if v is not None else f"{'-':>13s}"
                                                   for v in r["tpr_at_fpr_0.1"]))
    return "\n".join(lines)


def report_comparison(results: dict, label: str, title: str, out: str | None, record: dict) -> None:
    """Prints `title` and `comparison_table(results, label)`; with `out`, also writes
    {"args": record, "results": results} there as JSON."""
    print(f"\n{title}\n{comparison_table(results, label)}")
    if out:
        with open(out, "w") as f:
            json.dump({"args": record, "results": results}, f, indent=2)


def summarize(p, labels, m_high, delta_chi2, threshold: float = THRESHOLD) -> dict:
    """The sensitivity numbers of one evaluation, from p_substructure and truth per example.

    Returns {"threshold", "n", "accuracy", "roc_auc", "macro_only": {accuracy, n, k, ci},
    "substructure_bins": [{m_low, m_high, accuracy, n, k, ci, tpr_at_fpr}],
    "substructure_outside_bins", "fpr_thresholds" {fpr: threshold}, "roc_auc_by_bin" [{m_low,
    m_high, n, roc_auc}], "delta_chi2_bins": [{low, high, accuracy, n, k, ci, tpr_at_fpr}]}.
    Bins hold substructure images only; macro-only images have m_high = delta_chi2 = 0 and are
    reported apart. tpr_at_fpr {"0.01", "0.05", "0.1"}: the fraction of the bin above the
    threshold at which that fraction of macro-only images is called substructure.
    """
    p = np.asarray(p, dtype=np.float64)
    labels = np.asarray(labels, dtype=np.int64)
    m_high = np.asarray(m_high, dtype=np.float64)
    delta_chi2 = np.asarray(delta_chi2, dtype=np.float64)
    correct = predicted_labels(p, threshold) == labels
    sub, macro = labels == 1, labels == 0
    mass_bins = binned_accuracy(p[sub], labels[sub], m_high[sub], MASS_EDGES, threshold,
                                ("m_low", "m_high"))
    k_macro, n_macro = int(correct[macro].sum()), int(macro.sum())
    thresholds, mass_rates = tpr_at_fpr(p, labels, m_high, MASS_EDGES)
    _, chi2_rates = tpr_at_fpr(p, labels, delta_chi2, DELTA_CHI2_EDGES)
    chi2_bins = binned_accuracy(p[sub], labels[sub], delta_chi2[sub], DELTA_CHI2_EDGES, threshold)
    for b, r in zip(mass_bins + chi2_bins, mass_rates + chi2_rates):
        b["tpr_at_fpr"] = r["tpr_at_fpr"]
    return {
        "threshold": float(threshold),
        "n": int(len(labels)),
        "accuracy": float(correct.mean()) if len(labels) else None,
        "roc_auc": roc_auc(p, labels),
        "macro_only": {"n": n_macro, "k": k_macro,
                       "accuracy": k_macro / n_macro if n_macro else None,
                       "ci": list(wilson_interval(k_macro, n_macro)) if n_macro else None},
        "substructure_bins": mass_bins,
        "substructure_outside_bins": int(sub.sum()) - sum(b["n"] for b in mass_bins),
        "fpr_thresholds": thresholds,
        "roc_auc_by_bin": [{"m_low": r["low"], "m_high": r["high"], "n": r["n"], "roc_auc": r["roc_auc"]}
                           for r in mass_rates],
        "delta_chi2_bins": chi2_bins,
    }


def _jsonable(value):
    """`value` with NaN / inf floats replaced by None (strict JSON), recursively."""
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        # The last delta_chi2 edge is +inf: keep it readable as a string.
        return "inf" if value == math.inf else None
    return value


# ---------------------------------------------------------------- data and network

def predict_split(model, config: str, data_dir, split: str, batch_size: int = 256) -> dict:
    """Softmax outputs and truth for every example of a split, in the dataset's stored order.

    Returns {"probs": (N, 2), "label": (N,), "m_high": (N,), "delta_chi2": (N,)} as numpy.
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
    out = {k: [] for k in ("probs", "label", "m_high", "delta_chi2")}
    for batch in tfds.as_numpy(ds):
        out["probs"].append(np.asarray(model.predict_on_batch(batch["image"]), np.float64))
        for k in ("label", "m_high", "delta_chi2"):
            out[k].append(batch[k])
    if not out["label"]:
        raise EvaluateError(f"substructure/{config} split {split!r} is empty")
    return {k: np.concatenate(v) for k, v in out.items()}


def ensure_temperature(run: Path, model, config: str, data_dir, batch_size: int,
                       refit: bool = False) -> dict:
    """The run's calibration info, fitting T on `config`'s validation split when needed.

    Reads `RUN/calibration.json`; if it is absent, fitted for another model.keras, or `refit`
    is set, fits a temperature on the
    validation split and writes the file (a read-only shipped folder only gets a warning).
    Returns the calibration dict (at least "temperature" and "fitted_on").
    """
    digest = runs.model_digest(run)
    info = None if refit else calibration.read_calibration(run)
    if info is not None and calibration.matches_model(info, digest):
        return info
    if info is not None:
        print(f"lens-evaluate: {run / calibration.CALIBRATION_FILE} was fitted for another "
              f"model.keras (retrained?); fitting it again", file=sys.stderr)
    val = predict_split(model, config, data_dir, "validation", batch_size)
    logits = calibration.logits_from_probs(val["probs"])
    temperature = calibration.fit_temperature(logits, val["label"])
    fitted_on = {"config": config, "split": "validation", "n": int(len(val["label"]))}
    nll_before = calibration.negative_log_likelihood(logits, val["label"], 1.0)
    nll_after = calibration.negative_log_likelihood(logits, val["label"], temperature)
    try:
        path = calibration.write_calibration(run, temperature, fitted_on, nll_before, nll_after,
                                             digest)
        print(f"lens-evaluate: fitted T = {temperature:.4g} on {config} validation "
              f"(NLL {nll_before:.4f} -> {nll_after:.4f}); wrote {path}", file=sys.stderr)
    except OSError as err:
        print(f"lens-evaluate: fitted T = {temperature:.4g} but cannot write it to {run}: {err}",
              file=sys.stderr)
    return {"temperature": temperature, "fitted_on": fitted_on, "nll_before": nll_before,
            "nll_after": nll_after, "model_sha256": digest}


LIMIT_LEVELS = (25, 100)  # delta_chi2_marginal thresholds of the limit curve


def limit_curve(m_high, chi2_marginal, edges=MASS_EDGES) -> dict:
    """Returns the limit curve {n, bins: [{m_low, m_high, n, frac_ge_25, frac_ge_100}]}: per
    m_high bin [M_sun), the fraction of substructure images whose marginal ideal-observer
    delta_chi2 reaches each of LIMIT_LEVELS (None for an empty bin)."""
    m_high, chi2 = np.asarray(m_high, float), np.asarray(chi2_marginal, float)
    bins = []
    for low, high, mask in _bin_masks(m_high, edges):
        n = int(mask.sum())
        entry = {"m_low": low, "m_high": high, "n": n}
        for level in LIMIT_LEVELS:
            entry[f"frac_ge_{level}"] = float(np.mean(chi2[mask] >= level)) if n else None
        bins.append(entry)
    return {"n": int(len(chi2)), "bins": bins}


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


def evaluate_run(model_dir, config: str | None, data_dir, split: str, out=None,
                 threshold: float = THRESHOLD, batch_size: int = 256,
                 refit_calibration: bool = False, network: str | None = None,
                 limit: int | None = None) -> dict:
    """Evaluate a run on a split; write metrics.json and the plots into `out`; return metrics.

    `model_dir` None means the shipped network `network` (default runs.DEFAULT_SHIPPED). `config`
    None means the run's own config.
    `out` None means eval/<config>; the folder actually used is metrics["out"]. `limit` N adds
    the marginal ideal observer's limit curve on the first N substructure images (`marginal_limit`).
    Raises runs.RunError or EvaluateError with a message for the user.
    """
    run, description = runs.resolve_run(model_dir, network)
    print(f"lens-evaluate: using {description}", file=sys.stderr)
    trained_on = runs.run_config(run)
    config = config or trained_on
    if config is None:
        raise EvaluateError(f"{run / runs.RUN_FILE} names no config; pass --config")
    model = runs.load_model(run)
    cal = ensure_temperature(run, model, trained_on or config, data_dir, batch_size,
                             refit_calibration)
    data = predict_split(model, config, data_dir, split, batch_size)
    metrics = {"config": config, "split": split, "model_dir": str(run),
               "trained_on": trained_on, "decision": "substructure if p_substructure > threshold "
               "(raw softmax; temperature scaling does not move a 0.5 threshold)"}
    metrics.update(summarize(data["probs"][:, 1], data["label"], data["m_high"],
                             data["delta_chi2"], threshold))
    if limit:
        metrics["limit"] = marginal_limit(config, split, min(limit, int(data["label"].sum())))
    report = calibration.calibration_report(data["probs"], data["label"], cal["temperature"])
    report["fitted_on"] = cal.get("fitted_on")
    metrics["calibration"] = report
    metrics["plots"] = [ACCURACY_PLOT, RELIABILITY_PLOT]
    out = Path(out) if out else Path("eval") / config
    metrics["out"] = str(out)
    out.mkdir(parents=True, exist_ok=True)
    metrics = _jsonable(metrics)
    (out / METRICS_FILE).write_text(json.dumps(metrics, indent=2) + "\n")
    plot_sensitivity([metrics], [config], out / ACCURACY_PLOT)
    plot_reliability(metrics, out / RELIABILITY_PLOT)
    return metrics


# ---------------------------------------------------------------- plots

def _mass_label(low: float, high: float) -> str:
    """Paper-style bin label, e.g. '(1-5)e8' for [1e8, 5e8)."""
    e = int(math.floor(math.log10(low)))
    return f"({low / 10**e:g}-{high / 10**e:g})e{e}"


def _chi2_label(low, high) -> str:
    """Bin label such as '4-9' or '>=400' for the delta_chi2 bins ('inf' is the open end)."""
    return f">={float(low):g}" if high in ("inf", None) or float(high) == math.inf \
        else f"{float(low):g}-{float(high):g}"


def _percent(entry: dict):
    """(accuracy %, [lower error, upper error] %) of one bin entry; NaNs when the bin is empty."""
    if not entry.get("n"):
        return math.nan, (math.nan, math.nan)
    acc, (lo, hi) = 100 * entry["accuracy"], entry["ci"]
    return acc, (max(0.0, acc - 100 * lo), max(0.0, 100 * hi - acc))


def _tpr_percent(entry: dict, fpr: float = PLOT_FPR):
    """(true-positive rate %, [lower, upper error] %) of a bin at `fpr`, with the 95% Wilson
    interval of its count; NaNs when the bin is empty or the metrics predate tpr_at_fpr."""
    rate = (entry.get("tpr_at_fpr") or {}).get(f"{fpr:g}")
    if not entry.get("n") or rate is None:
        return math.nan, (math.nan, math.nan)
    lo, hi = wilson_interval(round(rate * entry["n"]), entry["n"])
    return 100 * rate, (max(0.0, 100 * (rate - lo)), max(0.0, 100 * (hi - rate)))


def plot_sensitivity(metrics_list: list[dict], labels: list[str], path) -> None:
    """Draw the paper's Fig. 4 for one or several evaluations into PNG `path`.

    Panels: macro-only accuracy, then accuracy per m_high bin; the same per delta_chi2 bin; the
    true-positive rate per m_high bin at a false-positive rate of PLOT_FPR on macro-only images.
    95% Wilson intervals as error bars; several runs side by side.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    first = metrics_list[0]
    mass_ticks = [_mass_label(b["m_low"], b["m_high"]) for b in first["substructure_bins"]]
    mass_label = r"$m_{\rm high}$ [M$_\odot$]"
    panels = [
        ("substructure_bins", _percent, mass_ticks, mass_label, "accuracy [%] at threshold "
         f"{first['threshold']:g}"),
        ("delta_chi2_bins", _percent, [_chi2_label(b["low"], b["high"]) for b in first["delta_chi2_bins"]],
         r"ideal-observer $\Delta\chi^2$", "accuracy [%]"),
        ("substructure_bins", _tpr_percent, mass_ticks, mass_label,
         f"true-positive rate [%] at {100 * PLOT_FPR:g}% false positives"),
    ]
    fig, axes = plt.subplots(1, 3, figsize=(19, 4.8))
    width = 0.6 / max(1, len(metrics_list))
    for ax, (key, value, ticks, xlabel, ylabel) in zip(axes, panels):
        macro = value is _percent  # macro-only accuracy beside the bins; its FPR is fixed on the right
        for j, (metrics, label) in enumerate(zip(metrics_list, labels)):
            shift = (j - (len(metrics_list) - 1) / 2) * width
            entries = ([metrics["macro_only"]] if macro else []) + metrics[key]
            acc, err = zip(*(value(e) for e in entries))
            x = np.arange(len(entries)) + shift + (0 if macro else 1)
            first_bin = 1 if macro else 0
            line = ax.errorbar(x[first_bin:], acc[first_bin:], yerr=np.array(err[first_bin:]).T,
                               marker="o", capsize=3, label=label)
            if macro:
                ax.errorbar(x[:1], acc[:1], yerr=np.array(err[:1]).T, marker="s", capsize=3,
                            color=line[0].get_color(), linestyle="none")
        if value is _tpr_percent:  # the limit curve beside the network's true-positive rate
            for metrics in metrics_list[:1]:
                for level, style in zip(LIMIT_LEVELS, ("--", ":")):
                    frac = [math.nan if b[f"frac_ge_{level}"] is None else 100 * b[f"frac_ge_{level}"]
                            for b in (metrics.get("limit") or {}).get("bins", [])]
                    if frac:
                        ax.plot(np.arange(1, len(frac) + 1), frac, color="k", linestyle=style,
                                label=rf"marginal ideal observer, $\Delta\chi^2 \geq {level}$")
            ax.legend(loc="upper left", fontsize="small")
        for level in (50, 75):
            ax.axhline(level, color="0.8", linestyle="--", linewidth=0.8, zorder=0)
        if macro:
            ax.axvline(0.5, color="0.6", linewidth=0.8)
            ax.set_xticks(np.arange(len(ticks) + 1), ["macro-only"] + ticks, rotation=30)
        else:
            ax.set_xticks(np.arange(1, len(ticks) + 1), ticks, rotation=30)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.set_ylim(0, 102)
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel(axes[0].get_ylabel() + " (95% Wilson intervals)")
    axes[0].legend(loc="lower right", fontsize="small")
    split = first.get("split", "")
    fig.suptitle(f"Classification, {split} split")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_reliability(metrics: dict, path) -> None:
    """Reliability diagram (raw and temperature-scaled) of one evaluation into PNG `path`."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cal = metrics["calibration"]
    fig, ax = plt.subplots(figsize=(5.2, 5))
    ax.plot([0, 1], [0, 1], color="0.6", linestyle="--", label="perfect calibration")
    for key, name, ece in (("reliability_raw", "raw", cal["ece_raw"]),
                           ("reliability_calibrated", f"T = {cal['temperature']:.3g}",
                            cal["ece_calibrated"])):
        filled = [b for b in cal[key] if b["n"]]
        ax.plot([b["mean_p"] for b in filled], [b["fraction_positive"] for b in filled],
                marker="o", label=f"{name} (ECE {ece:.3f})")
    ax.set_xlabel("mean predicted p_substructure")
    ax.set_ylabel("fraction with substructure")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.legend(loc="upper left", fontsize="small")
    ax.set_title(f"Reliability, {metrics.get('config', '')} {metrics.get('split', '')}")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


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
    parser.add_argument("--refit_calibration", action="store_true",
                        help="fit the temperature again even if RUN/calibration.json exists")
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
                               args.network, args.limit)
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
    return 0


def _fmt(value) -> str:
    """A metric for the console: 4 decimals, or 'n/a' for a missing (None) value."""
    return "n/a" if value is None else f"{value:.4f}"


if __name__ == "__main__":
    sys.exit(main())
