"""The search for a recipe beyond the paper's: candidates trained and judged by one protocol.

    python benchmarks/recipe_search.py --data_dir D --out WORK/search [--train_examples 40000]
        [--epochs 20] [--candidates paper cut_1e9 ...] [--table]

Every candidate is one `lens-fit` run on the same first `--train_examples` training images of
`--config`, with the same seed and the same number of epochs at 1e-3 (no fine-tuning; a staged
candidate, STAGES, is a chain of runs whose epochs add up to the same), then one
`lens-evaluate` of its best epoch (by validation accuracy, lens-fit's choice) on the whole
validation split, which keeps the config's mix. Candidates are ranked by validation TPR at 10%
FPR in (1 - 5) x 1e9 and (5 - 10) x 1e9 M_sun, and each reports its training speed (images/s
over the fit's wall time, validation included). A killed search resumes: lens-fit resumes a run, and
a candidate with its metrics.json is done. `--table` prints the table of what is done.
"""
from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import time
from pathlib import Path

# name -> (lens-fit arguments beyond the protocol's, what it tests)
CANDIDATES = {
    "paper": ([], "the paper's recipe: every positive, batch 64"),
    "cut_1e9": (["--min_train_m_high", "1e9"], "positives with m_high >= 1e9 only"),
    "cut_3e9": (["--min_train_m_high", "3e9"], "positives with m_high >= 3e9 only"),
    "cut_1e9_batch256": (["--min_train_m_high", "1e9", "--batch_size", "256", "--learning_rate", "2e-3"],
                         "the cut, batch 256, learning rate x 2 (square-root scaling)"),
    "cut_1e9_where": (["--min_train_m_high", "1e9", "--model", "paper_cnn_where"],
                      "the cut, trained to name the most massive subhalo's cell"),
    "cut_1e9_bn": (["--min_train_m_high", "1e9", "--model", "paper_cnn_bn"],
                   "the cut, batch norm before each dense ReLU"),
    "cut_1e9_deep": (["--min_train_m_high", "1e9", "--model", "paper_cnn_deep"],
                     "the cut, a third convolution (3x3, 16 channels)"),
    "cut_1e9_wide": (["--min_train_m_high", "1e9", "--model", "paper_cnn_wide"],
                     "the cut, 32 channels in each convolution, dense batch norm"),
}
# Candidates trained in stages: (cut, share of --epochs) each, a lens-fit run started from the best
# network of the stage before (--init_model; Adam starts afresh); the last stage is the candidate's run/.
STAGES = {"curriculum": ((1e10, 0.2), (3e9, 0.2), (1e9, 0.6))}
CANDIDATES["curriculum"] = ([], "the cut lowered over the epochs: 1e10 for 4, 3e9 for 4, then 1e9 for 12")
RANK_BINS = ((1e9, 5e9), (5e9, 1e10))


def stage_runs(name: str, args) -> list[tuple[Path, list[str]]]:
    """[(run folder, lens-fit arguments beyond the protocol's)] of candidate `name`, in order; one
    for a candidate of one stage. A staged candidate's stages share --epochs as STAGES says."""
    if name not in STAGES:
        return [(args.out / name / "run", ["--epochs", str(args.epochs), *CANDIDATES[name][0]])]
    runs = []
    for i, (cut, share) in enumerate(STAGES[name]):
        epochs = max(1, round(share * args.epochs))
        last = i == len(STAGES[name]) - 1
        init = ["--init_model", str(runs[-1][0] / "model.keras")] if runs else []
        runs.append((args.out / name / ("run" if last else f"stage{i}"),
                     ["--epochs", str(epochs), "--min_train_m_high", f"{cut:g}", *init]))
    return runs


def fit_args(name: str, args, stage: int = -1) -> list[str]:
    """The lens-fit command line of candidate `name` (its stage `stage`, the last by default) under
    the protocol of `args`."""
    run, extra = stage_runs(name, args)[stage]
    return ["lens-fit", "--config", args.config, "--data_dir", args.data_dir, "--out", str(run),
            "--train_examples", str(args.train_examples), "--fine_tune_epochs", "0",
            "--seed", str(args.seed), "--xla", *extra]


def evaluate_args(name: str, args) -> list[str]:
    return ["lens-evaluate", "--model_dir", str(args.out / name / "run"), "--data_dir", args.data_dir,
            "--split", "validation", "--out", str(args.out / name / "eval")]


def as_module(command: list[str]) -> list[str]:
    """lens-fit / lens-evaluate as `python -m` of this interpreter: the same tools, from whatever
    checkout is on sys.path (a search may run from a frozen copy of the code)."""
    module = {"lens-fit": "training.fit", "lens-evaluate": "training.evaluate"}[command[0]]
    return [sys.executable, "-m", module, *command[1:]]


def epochs_in(run: Path) -> int:
    """Rows (finished epochs) in the run's metrics.csv; 0 before its first epoch."""
    try:
        return len(list(csv.DictReader((run / "metrics.csv").open())))
    except OSError:
        return 0


def train_images(name: str, args, run: Path | None = None) -> int:
    """How many images one epoch of candidate `name` (of its stage in `run`, the last by default)
    trains on: the first --train_examples, less the positives its cut (run.json's
    `min_train_m_high`) leaves out (`training.data.label_counts`)."""
    from training import data

    run = run or args.out / name / "run"
    cut = json.loads((run / "run.json").read_text())["args"].get("min_train_m_high")
    return int(data.label_counts(args.config, args.data_dir, f"train[:{args.train_examples}]", cut).sum())


def fit_timed(name: str, args) -> None:
    """Runs the candidate's lens-fit (each stage in turn) and writes speed.json: its images/s over
    the epochs this call ran, wall time with start-up and validation included (the same for every
    candidate)."""
    images, epochs, start = 0, 0, time.monotonic()
    for i, (run, _) in enumerate(stage_runs(name, args)):
        before = epochs_in(run)
        if subprocess.run(as_module(fit_args(name, args, i))).returncode:
            sys.exit(f"recipe_search: lens-fit failed for candidate {name} ({run.name})")
        epochs += epochs_in(run) - before
        images += (epochs_in(run) - before) * train_images(name, args, run)
    if epochs:
        rate = images / (time.monotonic() - start)
        (args.out / name / "speed.json").write_text(json.dumps({"images_per_s": rate, "epochs_timed": epochs}))


def images_per_second(out: Path, name: str) -> float | None:
    try:
        return json.loads((out / name / "speed.json").read_text())["images_per_s"]
    except (OSError, KeyError, ValueError):
        return None


def summary(name: str, out: Path) -> dict | None:
    """The candidate's row: validation AUC and TPR at 10% FPR per m_high bin, or None if not done."""
    path = out / name / "eval" / "metrics.json"
    if not path.is_file():
        return None
    metrics = json.loads(path.read_text())
    bins = {(b["m_low"], b["m_high"]): b["tpr_at_fpr"]["0.1"] for b in metrics["substructure_bins"]}
    return {"name": name, "auc": metrics["roc_auc"], "macro_only": metrics["macro_only"]["accuracy"],
            "tpr_10": bins, "images_per_s": images_per_second(out, name)}


def percent(value: float | None) -> str:
    """A fraction as a percentage, "-" for a bin without images."""
    return "-" if value is None else f"{100 * value:.1f}"


def table(out: Path, names) -> str:
    """A Markdown table of the finished candidates, best first by the two ranking bins."""
    rows = [r for r in (summary(n, out) for n in names) if r]
    rows.sort(key=lambda r: -sum(r["tpr_10"].get(b) or 0.0 for b in RANK_BINS))
    edges = sorted({b for r in rows for b in r["tpr_10"]})
    head = ("| candidate | what | validation AUC | macro-only acc. | "
            + " | ".join(f"TPR@10% {lo:.0e}-{hi:.0e}" for lo, hi in edges) + " | images/s |")
    lines = [head, "|" + "---|" * (5 + len(edges))]
    for r in rows:
        rate = f"{r['images_per_s']:.0f}" if r["images_per_s"] else "-"
        lines.append(f"| {r['name']} | {CANDIDATES[r['name']][1]} | {r['auc']:.3f} | {100 * r['macro_only']:.1f} | "
                     + " | ".join(percent(r["tpr_10"].get(b)) for b in edges) + f" | {rate} |")
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="nsub_p01")
    parser.add_argument("--data_dir", required=True)
    parser.add_argument("--out", type=Path, required=True, help="one folder per candidate: run/ and eval/")
    parser.add_argument("--train_examples", type=int, default=40_000, help="the first N training images")
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--candidates", nargs="+", default=list(CANDIDATES), choices=list(CANDIDATES))
    parser.add_argument("--table", action="store_true", help="print the table of finished candidates and stop")
    args = parser.parse_args(argv)
    if not args.table:
        for name in args.candidates:
            if summary(name, args.out):
                print(f"{name}: done", flush=True)
                continue
            print(f"{name}: {CANDIDATES[name][1]}", flush=True)
            for i in range(len(stage_runs(name, args))):
                print("  " + " ".join(fit_args(name, args, i)), flush=True)
            fit_timed(name, args)
            if subprocess.run(as_module(evaluate_args(name, args))).returncode:
                sys.exit(f"recipe_search: lens-evaluate failed for candidate {name}")
    print(table(args.out, args.candidates))


if __name__ == "__main__":
    main()
