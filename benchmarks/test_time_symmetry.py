"""What averaging over the 8 views of each image (`--tta d4`) and over several networks buys.

    python benchmarks/test_time_symmetry.py --data_dir D --split validation RUN [RUN ...]
        [--labels a b ...] [--config nsub_p01] [--cache PROBS.npz] [--bootstrap 1000]
        [--versus a]

Each RUN is a lens-fit folder (model.keras). For each network, then for the mean output of all of
them (an ensemble), it prints ROC AUC and TPR % at 10% and 20% FPR per m_high bin from 1e8 M_sun,
plain (one view, as lens-evaluate's default) and with `d4` (lens-evaluate --tta d4), side by side,
all on the same split in one run. Outputs come from `training.evaluate.predict_split`, the path
lens-evaluate uses; `--cache` keeps them, so a second run only prints. `--bootstrap B` adds, per
network, the gain of d4 over plain (AUC, and TPR at 10% FPR per bin from 1e9 M_sun) with its 95%
interval from B resamplings of the split's images (the same resampled images for both, so the
interval is that of the paired difference). `--versus LABEL` adds the same for each network, and
their mean, against that one.
"""
from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from training import runs  # noqa: E402
from training.evaluate import predict_split  # noqa: E402
from training.metrics import MASS_EDGES, roc_auc, tpr_at_fpr  # noqa: E402
from training.symmetry import TTA_CHOICES  # noqa: E402


def outputs(run_dirs, labels, config, data_dir, split, cache) -> tuple[dict, dict]:
    """({(label, tta): p_substructure (N,)}, truth {"label", "m_high"}). A network whose outputs
    `cache` holds is read from there; the others are predicted, and the cache then keeps them all
    (what it held besides included), with the model.keras digest of each RUN that exists. A label
    whose cached outputs are another network's (another digest) is refused; a RUN that is gone is
    read from the cache alone."""
    held = dict(np.load(cache)) if cache and Path(cache).is_file() else {}
    probs, truth = {}, ({"label": held["label"], "m_high": held["m_high"]} if held else None)
    changed = False
    for run, label in zip(run_dirs, labels):
        digest = runs.model_digest(run) if (Path(run) / runs.MODEL_FILE).is_file() else None
        kept = held.get(f"{label}|sha256")
        if digest and kept is not None and str(kept) != digest:
            raise SystemExit(f"error: {cache} holds the outputs of another network as {label!r} "
                             f"(model.keras sha256 {str(kept)[:12]}..., {run}'s is {digest[:12]}...); "
                             "give it another --labels name")
        if digest and kept is None:
            held[f"{label}|sha256"], changed = np.array(digest), True
        if all(f"{label}|{tta}" in held for tta in TTA_CHOICES):
            probs.update({(label, tta): held[f"{label}|{tta}"] for tta in TTA_CHOICES})
            continue
        model = runs.load_model(Path(run), compile=False)
        for tta in TTA_CHOICES:
            data = predict_split(model, config, data_dir, split, tta=tta)
            if truth is not None and not np.array_equal(truth["label"], data["label"]):
                raise SystemExit(f"error: {cache} holds another split's images than {split}")
            probs[(label, tta)] = data["probs"][:, 1]
            changed = True
            truth = truth or {"label": data["label"], "m_high": data["m_high"]}
            print(f"  {label} {tta}: done", file=sys.stderr, flush=True)
    if cache and changed:
        held.update({"|".join(k): v for k, v in probs.items()}, **truth)
        np.savez(cache, **held)
    return probs, truth


def _pct(rate) -> str:
    return "-" if rate is None else f"{100 * rate:.1f}"


def row(name: str, p, truth) -> str:
    _, bins = tpr_at_fpr(p, truth["label"], truth["m_high"], MASS_EDGES)
    cells = [f"{_pct(b['tpr_at_fpr']['0.1'])} / {_pct(b['tpr_at_fpr']['0.2'])}" for b in bins]
    return f"| {name} | {roc_auc(p, truth['label']):.3f} | " + " | ".join(cells) + " |"


def table(probs: dict, truth: dict, labels: list[str]) -> str:
    head = " | ".join(f"{lo:.0e} - {hi:.0e}" for lo, hi in zip(MASS_EDGES[:-1], MASS_EDGES[1:]))
    lines = [f"TPR % at FPR 10% / 20% per m_high bin (M_sun); {len(truth['label'])} images", "",
             f"| network | ROC AUC | {head} |", "|---|---|" + "---|" * (len(MASS_EDGES) - 1)]
    for label in labels:
        for tta in TTA_CHOICES:
            lines.append(row(f"{label}, {tta}", probs[(label, tta)], truth))
    if len(labels) > 1:
        for tta in TTA_CHOICES:
            mean = np.mean([probs[(label, tta)] for label in labels], axis=0)
            lines.append(row(f"mean of {len(labels)}, {tta}", mean, truth))
    return "\n".join(lines)


def differences(pairs: dict, truth: dict, resamples: int, title: str, seed: int = 0) -> str:
    """The markdown table of each `pairs` row {name: (p_a, p_b)}: a minus b in AUC and in TPR %
    at 10% FPR per bin from 1e9 M_sun, each as the difference on the split [2.5, 97.5 percentiles
    over `resamples` bootstrap resamplings of its images, the same images for a and b]."""
    rng = np.random.default_rng(seed)
    n = len(truth["label"])
    draws = [rng.integers(0, n, n) for _ in range(resamples)]
    edges = [e for e in zip(MASS_EDGES[:-1], MASS_EDGES[1:]) if e[0] >= 1e9]

    def scores(p, idx):
        lab, m = truth["label"][idx], truth["m_high"][idx]
        _, bins = tpr_at_fpr(p[idx], lab, m, MASS_EDGES)
        tprs = [b["tpr_at_fpr"]["0.1"] for b in bins if b["low"] >= 1e9]
        return np.array([roc_auc(p[idx], lab), *[np.nan if t is None else 100 * t for t in tprs]])

    head = " | ".join(f"TPR {lo:.0e} - {hi:.0e}" for lo, hi in edges)
    lines = [f"{title} [95% interval over {resamples} resamplings of the images]", "",
             f"| network | AUC | {head} |", "|---|---|" + "---|" * len(edges)]
    everything = np.arange(n)
    for name, (a, b) in pairs.items():
        point = scores(a, everything) - scores(b, everything)
        spread = np.array([scores(a, idx) - scores(b, idx) for idx in draws])
        with warnings.catch_warnings():  # an empty bin has no TPR in any resampling
            warnings.simplefilter("ignore", RuntimeWarning)
            low, high = np.nanpercentile(spread, [2.5, 97.5], axis=0)
        digits = [3] + [1] * len(edges)
        cells = ["-" if np.isnan(x) else f"{x:+.{d}f} [{lo:+.{d}f}, {hi:+.{d}f}]"
                 for x, lo, hi, d in zip(point, low, high, digits)]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def gains(probs: dict, truth: dict, labels: list[str], resamples: int) -> str:
    """d4 minus plain for each network (`differences`)."""
    pairs = {label: (probs[(label, "d4")], probs[(label, "none")]) for label in labels}
    return differences(pairs, truth, resamples, "d4 minus plain")


def versus(probs: dict, truth: dict, labels: list[str], reference: str, resamples: int) -> str:
    """Each other network, and the mean of them all, minus `reference` at the same tta
    (`differences`)."""
    mean = {tta: np.mean([probs[(label, tta)] for label in labels], axis=0) for tta in TTA_CHOICES}
    pairs = {}
    for tta in TTA_CHOICES:
        for label in labels:
            if label != reference:
                pairs[f"{label}, {tta}"] = (probs[(label, tta)], probs[(reference, tta)])
        if len(labels) > 2:
            pairs[f"mean of {len(labels)}, {tta}"] = (mean[tta], probs[(reference, tta)])
    return differences(pairs, truth, resamples, f"minus {reference} at the same tta")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", metavar="RUN")
    parser.add_argument("--labels", nargs="+", default=None)
    parser.add_argument("--config", default="nsub_p01")
    parser.add_argument("--data_dir", required=True)
    parser.add_argument("--split", default="validation")
    parser.add_argument("--cache", default=None, metavar="PROBS.npz")
    parser.add_argument("--bootstrap", type=int, default=0, metavar="B")
    parser.add_argument("--versus", default=None, metavar="LABEL",
                        help="with --bootstrap: each network minus this one")
    args = parser.parse_args(argv)
    labels = args.labels or [Path(r).name for r in args.runs]
    if len(labels) != len(args.runs) or len(set(labels)) != len(labels):
        parser.error("give one distinct --labels entry per RUN")
    if args.versus is not None and (args.versus not in labels or not args.bootstrap):
        parser.error(f"--versus {args.versus}: needs --bootstrap and one of the labels {labels}")
    probs, truth = outputs(args.runs, labels, args.config, args.data_dir, args.split, args.cache)
    print(table(probs, truth, labels))
    if args.bootstrap:
        print()
        print(gains(probs, truth, labels, args.bootstrap))
    if args.versus is not None:
        print()
        print(versus(probs, truth, labels, args.versus, args.bootstrap))
    return 0


if __name__ == "__main__":
    sys.exit(main())
