"""The marginal limit in the networks' units: TPR at a fixed FPR of two reference observers.

    python benchmarks/limit_at_fpr.py EVAL/metrics.json [--fpr 0.1 0.2] [--network OTHER/metrics.json]

EVAL is a `lens-evaluate --limit N` evaluation: per substructure image, delta_chi2_marginal is
the chi^2 that no smooth lens and source explain (`lens_tfds.observer`). With Gaussian noise of
the variance the fit uses, that is the noncentrality lambda of each reference test:

- **known signal** (an upper bound): the likelihood ratio of the image's own subhalo signal
  against the best smooth model, as if its form were known. Its statistic is N(0, 1) without and
  N(sqrt(lambda), 1) with it, so TPR = Phi(sqrt(lambda) - z_(1 - FPR)).
- **goodness of fit** (what a perfect smooth-model fitter alone gives, knowing nothing of
  subhalos): the chi^2 of the best smooth fit to the noisy image, chi^2 with `DOF` degrees of
  freedom without substructure and noncentral chi^2 (DOF, lambda) with it, so TPR =
  ncx2.sf(chi2.isf(FPR, DOF), DOF, lambda).

Both are linear-model approximations around the fit and ignore the search over positions that a
real subhalo detector makes (the look-elsewhere effect), so the first is above any detector. Per
m_high bin it prints the mean TPR of each over the limit's images and the network's TPR at the
same FPR on the whole split (from the same metrics.json, or from `--network`'s: another network's
evaluation of the same split), side by side, with the bin's median delta_chi2_marginal.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from scipy import stats

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from training.metrics import bin_masks  # noqa: E402

DOF = 79 * 79  # pixels of an image; the 6 + 7 C fitted parameters shift both tests' thresholds alike


def known_signal_tpr(lam, fpr: float) -> np.ndarray:
    """TPR of the known-signal likelihood-ratio test at `fpr` for noncentralities `lam`."""
    return stats.norm.sf(stats.norm.isf(fpr) - np.sqrt(np.asarray(lam, np.float64)))


def goodness_of_fit_tpr(lam, fpr: float, dof: int = DOF) -> np.ndarray:
    """TPR of the chi^2 goodness-of-fit test with `dof` degrees of freedom at `fpr`."""
    lam = np.asarray(lam, np.float64)
    return np.where(lam > 0, stats.ncx2.sf(stats.chi2.isf(fpr, dof), dof, np.maximum(lam, 1e-12)), fpr)


def same_split(metrics: dict, network: dict) -> None:
    """Raises ValueError unless `network` evaluates the split whose limit `metrics` holds."""
    keys = ("config", "split", "n", "data_version")
    if any(metrics.get(k) != network.get(k) for k in keys):
        shown = ", ".join(f"{k} {metrics.get(k)} / {network.get(k)}" for k in keys)
        raise ValueError(f"--network evaluates another split than the limit's ({shown})")


def table(metrics: dict, fprs: list[float], network: dict | None = None) -> str:
    """The markdown table of the limit in `metrics` beside the network of `network` (default: the
    network of `metrics` itself)."""
    limit = metrics.get("limit")
    if not limit or not limit.get("examples"):
        raise ValueError("the metrics.json holds no limit examples: evaluate with lens-evaluate --limit N")
    if network is not None:
        same_split(metrics, network)
    ex = limit["examples"]
    m = np.array([e["m_high"] for e in ex], np.float64)
    lam = np.array([e["delta_chi2_marginal"] for e in ex], np.float64)
    head = " | ".join(f"known signal {100 * f:g}% | goodness of fit {100 * f:g}% | network {100 * f:g}%" for f in fprs)
    lines = [f"TPR % at FPR, per m_high bin (M_sun): the reference observers on the limit's {len(ex)} "
             "substructure images, the network on the whole split", "",
             f"| m_high bin | limit n | median delta_chi2_marginal | {head} |",
             "|---|---|---|" + "---|---|---|" * len(fprs)]
    edges = [b["m_low"] for b in limit["bins"]] + [limit["bins"][-1]["m_high"]]
    for (low, high, inside), net in zip(bin_masks(m, edges), (network or metrics)["substructure_bins"]):
        cells = [f"{np.median(lam[inside]):.0f}" if inside.any() else "-"]
        for f in fprs:
            rate = (net.get("tpr_at_fpr") or {}).get(f"{f:g}")
            if inside.any():
                cells += [f"{100 * known_signal_tpr(lam[inside], f).mean():.1f}",
                          f"{100 * goodness_of_fit_tpr(lam[inside], f).mean():.1f}"]
            else:
                cells += ["-", "-"]
            cells.append("-" if rate is None else f"{100 * rate:.1f}")
        lines.append(f"| {low:.0e} - {high:.0e} | {int(inside.sum())} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("metrics", metavar="METRICS_JSON")
    parser.add_argument("--fpr", type=float, nargs="+", default=[0.1, 0.2])
    parser.add_argument("--network", metavar="METRICS_JSON", default=None,
                        help="the network's columns from this evaluation of the same split instead")
    args = parser.parse_args(argv)
    try:
        network = json.loads(Path(args.network).read_text()) if args.network else None
        print(table(json.loads(Path(args.metrics).read_text()), args.fpr, network))
    except (OSError, ValueError, KeyError) as err:
        print(f"limit_at_fpr: {args.metrics}: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
