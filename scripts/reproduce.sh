#!/usr/bin/env bash
# The paper's whole study at full size, resumable: every config built (100,000 images), trained
# with lens-fit's paper schedule, evaluated on its test split, and the Fig. 4 panels drawn.
#   bash scripts/reproduce.sh WORK [--configs C ...] [--status] [--build_workers N] [--fit_args "..."]
# Run it again after an interruption: finished steps are skipped, an interrupted fit resumes,
# and it prints what is done, what is left and the expected time of the rest
# (scripts/reproduce.py).
set -euo pipefail
cd "$(dirname "$0")/.."
exec python scripts/reproduce.py "$@"
