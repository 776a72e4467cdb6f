"""What stopping the paper's schedule early would have cost the shipped networks' runs.

    python benchmarks/early_stop.py [--runs training/shipped] [--patience 5 10 15 20 30] [--epochs 100]

For each run folder under `--runs` with a metrics.csv (one row per epoch), and each patience P:
the first-phase epochs (the first `--epochs`, at 1e-3) are replayed, and the fit stops at the first
epoch that ends P epochs without a better validation accuracy than the best before it. Printed per
run and P: the epoch the fit stops after, the first-phase epochs saved, and how far the best
validation accuracy up to the stop falls below the best of the whole first phase (in points).
Fine-tuning after the stop is not replayed (it would start from another network).

The chosen P is the smallest whose worst loss over the runs is within the statistical error of a
validation accuracy, sqrt(a (1 - a) / n) at a = 0.5 on n = `--val_examples` images (0.5 points
for 10,000): a longer patience buys nothing the validation split can tell apart.
"""
from __future__ import annotations

import argparse
import csv
import math
import sys
from pathlib import Path


def val_accuracies(metrics_csv: Path, epochs: int) -> list[float]:
    """Validation accuracy of each of the first `epochs` epochs, in order."""
    with open(metrics_csv, newline="") as f:
        rows = sorted(csv.DictReader(f), key=lambda r: int(r["epoch"]))
    return [float(r["val_accuracy"]) for r in rows[:epochs]]


def stop_epoch(acc: list[float], patience: int) -> int:
    """The number of epochs run before stopping: the first epoch count e such that the last
    `patience` epochs brought no better accuracy than the best before them (len(acc) if none)."""
    best, best_at = -math.inf, -1
    for e, a in enumerate(acc):
        if a > best:
            best, best_at = a, e
        elif e - best_at >= patience:
            return e + 1
    return len(acc)


def cost(acc: list[float], patience: int) -> tuple[int, int, float]:
    """(epochs run, epochs saved, best accuracy lost in points) of stopping with `patience`."""
    run = stop_epoch(acc, patience)
    return run, len(acc) - run, 100 * (max(acc) - max(acc[:run]))


def choose(losses: dict[int, list[float]], tolerance: float) -> int | None:
    """The smallest patience whose worst loss (points) is within `tolerance`; None if none is."""
    ok = [p for p, lost in sorted(losses.items()) if max(lost) <= tolerance]
    return ok[0] if ok else None


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=Path, default=Path("training/shipped"))
    parser.add_argument("--patience", type=int, nargs="+", default=[5, 10, 15, 20, 30])
    parser.add_argument("--epochs", type=int, default=100, help="first-phase epochs (the paper's 100)")
    parser.add_argument("--val_examples", type=int, default=10_000)
    args = parser.parse_args(argv)
    runs = sorted(p.parent for p in args.runs.glob("*/metrics.csv"))
    if not runs:
        sys.exit(f"early_stop: no */metrics.csv under {args.runs}")
    tolerance = 100 * math.sqrt(0.25 / args.val_examples)
    head = "| run | first-phase epochs | best val. acc. (%) | " + " | ".join(
        f"P={p}: stop / saved / lost" for p in args.patience) + " |"
    print(head)
    print("|" + "---|" * (3 + len(args.patience)))
    losses, saved = {p: [] for p in args.patience}, {p: [] for p in args.patience}
    for run in runs:
        acc = val_accuracies(run / "metrics.csv", args.epochs)
        cells = []
        for p in args.patience:
            ran, spared, lost = cost(acc, p)
            losses[p].append(lost)
            saved[p].append(spared)
            cells.append(f"{ran} / {spared} / {lost:.2f}")
        print(f"| {run.name} | {len(acc)} | {100 * max(acc):.2f} | " + " | ".join(cells) + " |")
    print("| **all** | | | " + " | ".join(
        f"mean saved {sum(saved[p]) / len(runs):.0f}, worst lost {max(losses[p]):.2f}" for p in args.patience) + " |")
    chosen = choose(losses, tolerance)
    print(f"\nlost: points of best first-phase validation accuracy; tolerance {tolerance:.2f} points "
          f"(the error of an accuracy near 0.5 on {args.val_examples:,} images)")
    print(f"chosen patience: {chosen}" if chosen else "no patience tried is within the tolerance")
    return 0


if __name__ == "__main__":
    sys.exit(main())
