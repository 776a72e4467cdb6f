"""lens-evaluate's figures: the paper's Fig. 4 panels and a reliability diagram, from metrics.json dicts."""
from __future__ import annotations

import math

import numpy as np

from training.metrics import LIMIT_LEVELS, wilson_interval

PLOT_FPR = 0.1  # the false-positive rate of the true-positive-rate panel


def mass_label(low: float, high: float) -> str:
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
    mass_ticks = [mass_label(b["m_low"], b["m_high"]) for b in first["substructure_bins"]]
    mass_axis = r"$m_{\rm high}$ [M$_\odot$]"
    panels = [
        ("substructure_bins", _percent, mass_ticks, mass_axis, "accuracy [%] at threshold "
         f"{first['threshold']:g}"),
        ("delta_chi2_bins", _percent, [_chi2_label(b["low"], b["high"]) for b in first["delta_chi2_bins"]],
         r"ideal-observer $\Delta\chi^2$", "accuracy [%]"),
        ("substructure_bins", _tpr_percent, mass_ticks, mass_axis,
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
            # The first evaluation's limit only; named after it when several are drawn.
            whose = f" ({labels[0]})" if len(metrics_list) > 1 else ""
            for level, style in zip(LIMIT_LEVELS, ("--", ":")):
                frac = [math.nan if b[f"frac_ge_{level}"] is None else 100 * b[f"frac_ge_{level}"]
                        for b in (first.get("limit") or {}).get("bins", [])]
                if frac:
                    ax.plot(np.arange(1, len(frac) + 1), frac, color="k", linestyle=style,
                            label=rf"marginal ideal observer, $\Delta\chi^2 \geq {level}$" + whose)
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
