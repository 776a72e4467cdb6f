"""The sensitivity numbers of one evaluation: pure numpy functions of p_substructure and truth.

Nothing here reads files or runs networks: `summarize` turns per-example probabilities, labels,
m_high and delta_chi2 into metrics.json's numbers (accuracy with 95% Wilson intervals per bin,
ROC AUC, true-positive rates at fixed false-positive rates), `limit_curve` the marginal ideal
observer's; `comparison_table` prints benchmarks' networks side by side.
"""
from __future__ import annotations

import json
import math

import numpy as np
from scipy import stats

MASS_EDGES = (1e8, 5e8, 1e9, 5e9, 1e10, 5e10, 1e11)  # M_sun, the paper's Fig. 4 bins
DELTA_CHI2_EDGES = (0.0, 1.0, 4.0, 9.0, 25.0, 100.0, 400.0, math.inf)
THRESHOLD = 0.5  # on p_substructure, as the paper (argmax of the softmax)
FPRS = (0.01, 0.05, 0.1, 0.2)  # false-positive rates on macro-only images for tpr_at_fpr;
# 0.2 is the paper's headline operating point (about 80% macro-only accuracy).
Z_95 = 1.959963984540054  # two-sided 95% normal quantile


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


def bin_masks(values, edges):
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
    for low, high, inside in bin_masks(values, edges):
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
    for low, high, inside in bin_masks(values, edges):
        pos = p[inside & (labels == 1)]
        scores = np.concatenate([neg, pos])
        truth = np.concatenate([np.zeros(len(neg), np.int64), np.ones(len(pos), np.int64)])
        bins.append({"low": low, "high": high, "n": int(len(pos)),
                     "tpr_at_fpr": _rates_above(pos, thresholds), "roc_auc": roc_auc(scores, truth)})
    return thresholds, bins


def _rates_above(p_positive, thresholds: dict) -> dict:
    """{key: fraction of p_positive above threshold} (None when there are none or no threshold)."""
    return {k: float(np.mean(p_positive > t)) if len(p_positive) and not math.isnan(t) else None
            for k, t in thresholds.items()}


def rates_above(p_positive, values, edges, thresholds: dict) -> list[dict]:
    """True-positive rates of substructure images at thresholds set elsewhere (e.g. by a whole
    split's macro-only images, `tpr_at_fpr`), per bin of `values`: [{low, high, n, tpr_at_fpr}]."""
    p = np.asarray(p_positive, dtype=np.float64)
    return [{"low": low, "high": high, "n": int(inside.sum()),
             "tpr_at_fpr": _rates_above(p[inside], thresholds)}
            for low, high, inside in bin_masks(values, edges)]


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
    reported apart. tpr_at_fpr {"0.01", "0.05", "0.1", "0.2"}: the fraction of the bin above the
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


def jsonable(value):
    """`value` with NaN / inf floats replaced by None (strict JSON), recursively."""
    if isinstance(value, dict):
        return {k: jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        # The last delta_chi2 edge is +inf: keep it readable as a string.
        return "inf" if value == math.inf else None
    return value


LIMIT_LEVELS = (25, 100)  # delta_chi2_marginal thresholds of the limit curve


def limit_curve(m_high, chi2_marginal, edges=MASS_EDGES) -> dict:
    """Returns the limit curve {n, bins: [{m_low, m_high, n, frac_ge_25, frac_ge_100}]}: per
    m_high bin [M_sun), the fraction of substructure images whose marginal ideal-observer
    delta_chi2 reaches each of LIMIT_LEVELS (None for an empty bin)."""
    m_high, chi2 = np.asarray(m_high, float), np.asarray(chi2_marginal, float)
    bins = []
    for low, high, mask in bin_masks(m_high, edges):
        n = int(mask.sum())
        entry = {"m_low": low, "m_high": high, "n": n}
        for level in LIMIT_LEVELS:
            entry[f"frac_ge_{level}"] = float(np.mean(chi2[mask] >= level)) if n else None
        bins.append(entry)
    return {"n": int(len(chi2)), "bins": bins}
