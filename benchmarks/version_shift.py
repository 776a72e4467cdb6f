"""Does a network's TPR at 10% FPR move when its test data change builder version?

    python benchmarks/version_shift.py OLD/metrics.json NEW/metrics.json [--from_mass 1e9] [--fpr 0.1]

OLD and NEW are `lens-evaluate` results of the same network on two test splits (e.g. the shipped
metrics.json, measured on builder 2.0.0, and an evaluation on 3.0.0). For each m_high bin from
`--from_mass`: the TPR at `--fpr` on each, and the 95% Wilson interval of OLD's (k = TPR x n of
its bin; the threshold's own error, set on the macro-only images, is not in it). A bin whose NEW
TPR falls outside OLD's interval is marked "moved"; it exits 1 if any bin moved, 0 if none did
(the issue's rule: retrain only a network that moved).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from training.metrics import wilson_interval  # noqa: E402


def bins(metrics: dict, fpr: str, from_mass: float) -> dict[tuple[float, float], tuple[float | None, int]]:
    """{(m_low, m_high): (TPR at fpr, images in the bin)} for the bins from `from_mass`."""
    return {(b["m_low"], b["m_high"]): (b["tpr_at_fpr"].get(fpr), b["n"])
            for b in metrics["substructure_bins"] if b["m_low"] >= from_mass}


def shifts(old: dict, new: dict, fpr: str = "0.1", from_mass: float = 1e9) -> list[dict]:
    """Per bin: {bin, old, n_old, ci: OLD's 95% interval, new, n_new, moved}."""
    a, b = bins(old, fpr, from_mass), bins(new, fpr, from_mass)
    rows = []
    for edge in sorted(a):
        (t_old, n_old), (t_new, n_new) = a[edge], b.get(edge, (None, 0))
        if t_old is None or t_new is None:
            continue
        low, high = wilson_interval(round(t_old * n_old), n_old)
        rows.append({"bin": edge, "old": t_old, "n_old": n_old, "ci": (low, high), "new": t_new,
                     "n_new": n_new, "moved": not low <= t_new <= high})
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("old", type=Path)
    p.add_argument("new", type=Path)
    p.add_argument("--from_mass", type=float, default=1e9)
    p.add_argument("--fpr", default="0.1")
    args = p.parse_args(argv)
    old, new = (json.loads(path.read_text()) for path in (args.old, args.new))
    versions = [m.get("data_version", "-") for m in (old, new)]
    # Each file names the folder its network was evaluated from; a path can be reused by a retrained
    # network, so both are printed rather than judged the same or different.
    nets = [m.get("model_dir", "?") for m in (old, new)]
    print(f"TPR at {float(args.fpr):.0%} FPR; old: network {nets[0]} on test data {versions[0]}; "
          f"new: network {nets[1]} on test data {versions[1]}")
    print("| m_high bin (M_sun) | old (n) | old 95% interval | new (n) | moved |")
    print("|---|---|---|---|---|")
    rows = shifts(old, new, args.fpr, args.from_mass)
    for r in rows:
        lo, hi = r["bin"]
        print(f"| {lo:.0e} - {hi:.0e} | {100 * r['old']:.1f} ({r['n_old']}) | {100 * r['ci'][0]:.1f} - "
              f"{100 * r['ci'][1]:.1f} | {100 * r['new']:.1f} ({r['n_new']}) | {'moved' if r['moved'] else '-'} |")
    moved = any(r["moved"] for r in rows)
    print("moved outside the interval in some bin: retrain" if moved else "inside every interval: keep")
    return 1 if moved else 0


if __name__ == "__main__":
    sys.exit(main())
