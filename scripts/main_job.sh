#!/usr/bin/env bash
# The main job on a small scale: build a small nsub_p01, draw the paper's figures, fit the
# paper's CNN for a few epochs, evaluate it per mass bin, evaluate the shipped full-size network
# on the same test split, and draw both on one figure. About ten minutes on 2 cores.
#   bash scripts/main_job.sh [WORK_DIR] [EXAMPLES_PER_SPLIT] [EPOCHS]
set -euo pipefail
work=${1:-lens_demo}
n=${2:-1500}
epochs=${3:-10}
cd "$(dirname "$0")/.."
mkdir -p "$work"
echo "== building nsub_p01 ($n examples per split) into $work/data"
tfds build lens_tfds/substructure --config nsub_p01 --data_dir "$work/data" --max_examples_per_split="$n"
echo "== drawing the paper's figures into $work/figures"
mkdir -p "$work/figures"
lens-plots fig1 --config nsub_p01 --out "$work/figures/fig1.png"
lens-plots grid --config nsub_p01 --out "$work/figures/fig2.png"
lens-plots appendix --config nsub_p01 --data_dir "$work/data" --out "$work/figures/appendix.png"
echo "== fitting paper_cnn for $epochs epochs (+ at most 1 at 1e-4) into $work/run"
lens-fit --config nsub_p01 --data_dir "$work/data" --model paper_cnn --out "$work/run" \
  --epochs "$epochs" --fine_tune_epochs 1
echo "== evaluating on the test split into $work/eval"
lens-evaluate --config nsub_p01 --data_dir "$work/data" --model_dir "$work/run" --split test --out "$work/eval"
echo "== evaluating the shipped nsub_p01 network on the same test split into $work/eval_shipped"
lens-evaluate --config nsub_p01 --data_dir "$work/data" --split test --out "$work/eval_shipped"
lens-evaluate compare "$work/eval/metrics.json" "$work/eval_shipped/metrics.json" \
  --labels "this run ($epochs epochs, $n images)" "shipped (full size)" --out "$work/figures/compare.png"
echo "== done: figures in $work/figures (compare.png: this run beside the shipped network),"
echo "   TensorBoard logs in $work/run/logs, metrics in $work/eval and $work/eval_shipped"
