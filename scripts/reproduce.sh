#!/usr/bin/env bash
# The paper's study at full scale: build nsub_p01, nsub_p33, single_p10_l010 and anywhere_p01
# (100,000 images each), train paper_cnn on each with the paper's recipe (100 epochs at 1e-3,
# then up to 30 at 1e-4 stopped early on validation accuracy), evaluate on the test split, and
# draw the comparison figures.
#   bash scripts/reproduce.sh [WORK_DIR]
# Extra lens-fit arguments go in FIT_ARGS, e.g. FIT_ARGS="--cpu_replicas 2" on a CPU machine
# (2 replicas x 64 = 128 images a step, closer to the paper's 64 per GPU on several GPUs).
#
# Builds run through Beam's local runner, one config at a time, with BUILD_WORKERS worker
# processes (default 2).
#
# Expected time, from measured rates (README "Benchmarks", docs/RESULTS.md): on 2 CPU cores
# about 7 min to build each config, so about 30 min for the four; training at about
# 2,500 images/s on 2 CPU replicas, 130 epochs x 80,000 images is about 70 min per config, about
# 5 h in all. With one GPU the training takes minutes per config and the builds dominate.
# Killed? Run it again: finished builds are kept by TFDS (an unfinished one restarts) and
# lens-fit resumes after the last finished epoch.
set -euo pipefail
work=${1:-reproduction}
cd "$(dirname "$0")/.."
mkdir -p "$work/logs"

build() {
  echo "== $1: build ($(date))"
  tfds build lens_tfds/substructure --config "$1" --data_dir "$work/data" \
    --beam_pipeline_options="runner=FnApiRunner,direct_running_mode=multi_processing,direct_num_workers=${BUILD_WORKERS:-2}" \
    > "$work/logs/build_$1.log" 2>&1
}

for c in nsub_p01 nsub_p33 single_p10_l010 anywhere_p01; do build "$c"; done

for c in nsub_p01 nsub_p33 single_p10_l010 anywhere_p01; do
  echo "== $c: fit ($(date))"
  # shellcheck disable=SC2086
  lens-fit --config "$c" --data_dir "$work/data" --model paper_cnn --out "$work/runs/$c" ${FIT_ARGS:-}
  echo "== $c: evaluate"
  lens-evaluate --config "$c" --data_dir "$work/data" --model_dir "$work/runs/$c" --split test --out "$work/eval/$c"
done
lens-evaluate compare "$work/eval/nsub_p01/metrics.json" "$work/eval/nsub_p33/metrics.json" \
  --labels "nsub 1%" "nsub 33%" --out "$work/eval/noise_levels.png"
lens-evaluate compare "$work/eval/nsub_p01/metrics.json" "$work/eval/single_p10_l010/metrics.json" \
  "$work/eval/anywhere_p01/metrics.json" --labels "nsub 1%" "single 10%, L = 0.1\"" "anywhere (null)" \
  --out "$work/eval/populations.png"
echo "== done: metrics in $work/eval/*/metrics.json"
