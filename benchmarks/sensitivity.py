"""Sensitivity ablation: source brightness x augmentation x training-set size, `paper_cnn` on builder
2.0.0 data, each network judged on the validation split.

Every row trains `paper_cnn` with lens-fit (Adam at 1e-3 for --epochs, no fine-tuning) on the first
N training examples of a built config, then evaluates it with lens-evaluate on the validation
split. Rows that have finished are read back, so an interrupted ablation resumes where it stopped.

    tfds build lens_tfds/substructure --config nsub_p01 --data_dir D --max_examples_per_split 16000
    tfds build lens_tfds/substructure --config nsub_p01_dim --data_dir D --max_examples_per_split 16000
    python benchmarks/sensitivity.py --data_dir D --out ablation [--rows nsub_p01:d4:16000 ...]

A row is CONFIG:AUGMENT:N. The default rows are the issue's table: nsub_p01_dim and nsub_p01 with
d4 and rotate at 16,000 training images, and nsub_p01 with d4 at 4,000 and (if built) 64,000.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

DEFAULT_ROWS = ("nsub_p01_dim:d4:16000", "nsub_p01_dim:rotate:16000", "nsub_p01:d4:16000",
                "nsub_p01:rotate:16000", "nsub_p01:d4:4000", "nsub_p01:d4:64000")


def parse_row(text: str) -> tuple[str, str, int]:
    """(config, augmentation, training examples) of a row CONFIG:AUGMENT:N."""
    try:
        config, augment, n = text.split(":")
        return config, augment, int(n)
    except ValueError:
        raise argparse.ArgumentTypeError(f"row {text!r} is not CONFIG:AUGMENT:N") from None


def run_row(config: str, augment: str, n: int, args) -> dict:
    """Trains (or resumes) and evaluates one row; returns its validation metrics."""
    from training import data, evaluate, fit

    out = os.path.join(args.out, f"{config}_{augment}_{n}")
    metrics_path = os.path.join(out, "eval", evaluate.METRICS_FILE)
    if os.path.exists(metrics_path):
        with open(metrics_path) as f:
            return json.load(f)
    available = data.split_size(config, args.data_dir, "train")
    if available < n:
        raise data.DataError(f"{config} has {available} training examples in {args.data_dir}, the row asks "
                             f"for {n}: build it with --max_examples_per_split {n}")
    fit.train(fit.make_parser().parse_args([
        "--config", config, "--data_dir", args.data_dir, "--out", os.path.join(out, "run"),
        "--epochs", str(args.epochs), "--fine_tune_epochs", "0", "--augment", augment,
        "--train_examples", str(n), "--seed", str(args.seed), "--num_log_images", "0",
        *(["--cpu_replicas", str(args.cpu_replicas)] if args.cpu_replicas else [])]))
    return evaluate.evaluate_run(os.path.join(out, "run"), config, args.data_dir, "validation",
                                 os.path.join(out, "eval"))


def table(rows: list[tuple[str, str, int]], results: list[dict]) -> str:
    """The ablation as a text table: AUC, macro-only accuracy, accuracy per m_high bin and the
    true-positive rate at 10% false positives per bin, in %."""
    from training.figures import mass_label

    bins = results[0]["substructure_bins"]
    names = [mass_label(b["m_low"], b["m_high"]) for b in bins]
    head = (f"{'config':13s} {'augment':9s} {'N':>6s} {'AUC':>6s} {'macro':>6s} "
            + " ".join(f"{n:>11s}" for n in names))
    lines = [head, "accuracy at 0.5 [%], then true-positive rate at FPR 10% [%] per m_high bin"]
    for (config, augment, n), m in zip(rows, results):
        acc = " ".join(f"{100 * b['accuracy']:11.1f}" if b["n"] else f"{'-':>11s}" for b in m["substructure_bins"])
        tpr = " ".join(f"{100 * b['tpr_at_fpr']['0.1']:11.1f}" if b["n"] else f"{'-':>11s}"
                       for b in m["substructure_bins"])
        lines.append(f"{config:13s} {augment:9s} {n:6d} {m['roc_auc']:6.3f} "
                     f"{100 * m['macro_only']['accuracy']:6.1f} {acc}")
        lines.append(f"{'':13s} {'':9s} {'':6s} {'':6s} {'':6s} {tpr}")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data_dir", required=True, help="TFDS folder with the configs of the rows built")
    p.add_argument("--out", required=True, help="folder of the rows' runs and evaluations (reused to resume)")
    p.add_argument("--rows", nargs="+", type=parse_row, default=None, help="CONFIG:AUGMENT:N rows")
    p.add_argument("--epochs", type=int, default=20, help="epochs at 1e-3 per row")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cpu_replicas", type=int, default=None)
    args = p.parse_args(argv)
    from training import data

    rows = args.rows or [parse_row(r) for r in DEFAULT_ROWS]
    done_rows, results = [], []
    for config, augment, n in rows:
        try:
            results.append(run_row(config, augment, n, args))
            done_rows.append((config, augment, n))
        except data.DataError as err:
            print(f"sensitivity: skipped {config}:{augment}:{n}: {err}", file=sys.stderr)
        print(f"sensitivity: {len(done_rows)} of {len(rows)} rows done", file=sys.stderr, flush=True)
    if not results:
        print("sensitivity: no row could run", file=sys.stderr)
        return 1
    text = table(done_rows, results)
    print(f"paper_cnn, {args.epochs} epochs at 1e-3, validation split\n{text}")
    with open(os.path.join(args.out, "table.txt"), "w") as f:
        f.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
