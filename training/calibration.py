"""Calibration of a two-class softmax network: temperature scaling and the reliability diagram.

The paper (arXiv:1910.00015) reports accuracies only; a probability of 0.8 from its network has no
stated meaning. Temperature scaling (Guo et al. 2017) divides the logits by one number T > 0 fitted
by minimising the negative log-likelihood on the validation split. For two classes and a threshold
of 0.5 it never changes a decision (the sign of the logit difference survives division by T), so
accuracies are untouched and only the probabilities become honest.

Networks here end in a softmax, so the logits are recovered as log(p): they differ from the
pre-softmax logits by a per-example constant, which softmax ignores.

Everything here is pure numpy/scipy except `read_calibration` / `write_calibration`, which read and
write `RUN/calibration.json`.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from scipy import optimize, special

CALIBRATION_FILE = "calibration.json"
# Smallest probability kept before the log: float32 softmax saturates to exactly 0 or 1, and
# log(0) would make any over-confident mistake infinitely costly and T impossible to fit.
_P_FLOOR = 1e-12
# T is searched over exp([-LOG_T_BOUND, LOG_T_BOUND]); beyond 1e3 every probability is ~0.5.
_LOG_T_BOUND = math.log(1e3)


def logits_from_probs(probs) -> np.ndarray:
    """Float64 logits log(p) of softmax outputs `probs` (N, C), with p floored at 1e-12."""
    probs = np.asarray(probs, dtype=np.float64)
    return np.log(np.clip(probs, _P_FLOOR, 1.0))


def apply_temperature(logits, temperature: float) -> np.ndarray:
    """Softmax probabilities (N, C) of `logits / temperature`."""
    return special.softmax(np.asarray(logits, dtype=np.float64) / float(temperature), axis=-1)


def negative_log_likelihood(logits, labels, temperature: float = 1.0) -> float:
    """Mean NLL (nats per example) of integer `labels` under softmax(logits / temperature)."""
    logits = np.asarray(logits, dtype=np.float64) / float(temperature)
    labels = np.asarray(labels, dtype=np.int64)
    log_p = logits - special.logsumexp(logits, axis=-1, keepdims=True)
    return float(-np.mean(log_p[np.arange(len(labels)), labels]))


def fit_temperature(logits, labels) -> float:
    """Temperature T > 0 minimising `negative_log_likelihood(logits, labels, T)`.

    Fitted over log T (bounded in [1e-3, 1e3]) so the search is symmetric between sharpening and
    softening. Raises ValueError on an empty set.
    """
    logits = np.asarray(logits, dtype=np.float64)
    labels = np.asarray(labels, dtype=np.int64)
    if len(labels) == 0:
        raise ValueError("cannot fit a temperature on zero examples")
    result = optimize.minimize_scalar(
        lambda log_t: negative_log_likelihood(logits, labels, math.exp(log_t)),
        bounds=(-_LOG_T_BOUND, _LOG_T_BOUND), method="bounded", options={"xatol": 1e-6})
    return float(math.exp(result.x))


def reliability_bins(p_positive, labels, n_bins: int = 10) -> list[dict]:
    """Reliability diagram of the positive-class probability, in `n_bins` equal bins of [0, 1].

    Returns one dict per bin: `p_low`, `p_high` (bin edges), `n` (examples in the bin),
    `mean_p` (mean predicted probability of class 1) and `fraction_positive` (observed fraction
    of label 1); the last two are None for an empty bin. A calibrated network has
    mean_p == fraction_positive in every bin. Bins are [low, high), the last one [low, 1].
    """
    p = np.asarray(p_positive, dtype=np.float64)
    y = np.asarray(labels, dtype=np.int64)
    edges = np.linspace(0.0, 1.0, n_bins + 1)
    # digitize on the inner edges gives 0..n_bins-1, with p == 1 landing in the last bin.
    which = np.digitize(p, edges[1:-1], right=False)
    bins = []
    for b in range(n_bins):
        inside = which == b
        n = int(inside.sum())
        bins.append({
            "p_low": float(edges[b]), "p_high": float(edges[b + 1]), "n": n,
            "mean_p": float(p[inside].mean()) if n else None,
            "fraction_positive": float(y[inside].mean()) if n else None,
        })
    return bins


def expected_calibration_error(p_positive, labels, n_bins: int = 10) -> float:
    """ECE: sum over `reliability_bins` of (n_bin / N) * |mean_p - fraction_positive|.

    Returns NaN for an empty set.
    """
    bins = reliability_bins(p_positive, labels, n_bins)
    total = sum(b["n"] for b in bins)
    if total == 0:
        return float("nan")
    return float(sum(b["n"] * abs(b["mean_p"] - b["fraction_positive"]) for b in bins if b["n"]) / total)


def calibration_report(probs, labels, temperature: float, n_bins: int = 10) -> dict:
    """Raw and temperature-scaled NLL, ECE and reliability bins of softmax outputs `probs` (N, 2).

    Returns {"temperature", "n_bins", "nll_raw", "nll_calibrated", "ece_raw", "ece_calibrated",
    "reliability_raw", "reliability_calibrated"} with the reliability lists of `reliability_bins`.
    """
    logits = logits_from_probs(probs)
    p_raw = np.asarray(probs, dtype=np.float64)[:, 1]
    p_cal = apply_temperature(logits, temperature)[:, 1]
    return {
        "temperature": float(temperature),
        "n_bins": n_bins,
        "nll_raw": negative_log_likelihood(logits, labels, 1.0),
        "nll_calibrated": negative_log_likelihood(logits, labels, temperature),
        "ece_raw": expected_calibration_error(p_raw, labels, n_bins),
        "ece_calibrated": expected_calibration_error(p_cal, labels, n_bins),
        "reliability_raw": reliability_bins(p_raw, labels, n_bins),
        "reliability_calibrated": reliability_bins(p_cal, labels, n_bins),
    }


def calibration_file(tta: str = "none") -> str:
    """The file name of a run's temperature for outputs averaged as `tta` (training.symmetry):
    the averaged probabilities are less confident, so they get a temperature of their own."""
    return CALIBRATION_FILE if tta == "none" else f"calibration_{tta}.json"


def read_calibration(run_dir, tta: str = "none") -> dict | None:
    """The parsed `RUN/calibration.json` (`calibration_file(tta)`), or None when it is absent.

    Raises ValueError when the file exists but holds no positive finite "temperature".
    """
    path = Path(run_dir) / calibration_file(tta)
    if not path.is_file():
        return None
    try:
        info = json.loads(path.read_text())
        temperature = float(info["temperature"])
    except (ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{path}: not a calibration file with a 'temperature' ({err})") from None
    if not (math.isfinite(temperature) and temperature > 0):
        raise ValueError(f"{path}: temperature {temperature} is not a positive finite number")
    return info


def write_calibration(run_dir, temperature: float, fitted_on: dict, nll_before: float,
                      nll_after: float, model_sha256: str | None = None, tta: str = "none") -> Path:
    """Write `RUN/calibration.json` (`calibration_file(tta)`) and return its path.

    `fitted_on` says where T came from (e.g. {"config", "split", "n"}); the two NLLs are those of
    that split before and after scaling, so the file documents that the fit helped.
    `model_sha256` ties T to the model.keras it was fitted for (see `matches_model`).
    """
    path = Path(run_dir) / calibration_file(tta)
    record = {
        "temperature": float(temperature),
        "method": "temperature scaling of log softmax probabilities, minimising NLL",
        "fitted_on": fitted_on,
        "nll_before": float(nll_before),
        "nll_after": float(nll_after),
    }
    if model_sha256:
        record["model_sha256"] = model_sha256
    path.write_text(json.dumps(record, indent=2) + "\n")
    return path


def matches_model(info: dict, model_sha256: str) -> bool:
    """False when calibration `info` names a different model.keras digest (a retrained run).

    A file without a digest (written by hand) is trusted.
    """
    recorded = info.get("model_sha256")
    return recorded is None or recorded == model_sha256
