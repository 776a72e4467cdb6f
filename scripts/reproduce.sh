#!/usr/bin/env bash
# The paper's study at full scale: build nsub_p01, nsub_p33, single_p10_l010 and anywhere_p01
# (100,000 images each), train paper_cnn on each with the paper's recipe (100 epochs at 1e-3,
# then up to 30 at 1e-4 stopped early on validation accuracy), evaluate on the test split, and
# draw the comparison figures.
#   bash scripts/reproduce.sh [WORK_DIR] [BEAM_WORKERS]
# Expected time (measured rates, see README "Benchmarks"): on 2 CPU cores about 40 min to build
# each config and about 4 h to train each (130 epochs x 80,000 images at ~760 images/s), so
# about 18 h in all; with one GPU the training takes minutes per config and the builds dominate
# (about 2.5 h on 2 cores, less with more Beam workers). Killed? Run it again: finished builds
# are kept by TFDS and lens-fit resumes after the last finished epoch.
set -euo pipefail
work=${1:-reproduction}
workers=${2:-2}
cd "$(dirname "$0")/.."
beam="--beam_pipeline_options=runner=FnApiRunner,direct_running_mode=multi_processing,direct_num_workers=$workers"
configs="nsub_p01 nsub_p33 single_p10_l010 anywhere_p01"
for c in $configs; do
  echo "== $c: build"
  tfds build lens_tfds/substructure --config "$c" --data_dir "$work/data" "$beam"
  echo "== $c: fit"
  lens-fit --config "$c" --data_dir "$work/data" --model paper_cnn --out "$work/runs/$c"
  echo "== $c: evaluate"
  lens-evaluate --config "$c" --data_dir "$work/data" --model_dir "$work/runs/$c" --split test --out "$work/eval/$c"
done
lens-evaluate --compare "$work/eval/nsub_p01/metrics.json" "$work/eval/nsub_p33/metrics.json" \
  --labels "nsub 1%" "nsub 33%" --out "$work/eval/noise_levels.png"
lens-evaluate --compare "$work/eval/nsub_p01/metrics.json" "$work/eval/single_p10_l010/metrics.json" \
  "$work/eval/anywhere_p01/metrics.json" --labels "nsub 1%" "single 10%, L = 0.1\"" "anywhere (null)" \
  --out "$work/eval/populations.png"
echo "== done: metrics in $work/eval/*/metrics.json"
