#!/usr/bin/env bash
# Reproduces RESULTS.md: mambaplace and text2loc (3 seeds each) and mambaplace_release (1 seed)
# on the synthetic `small` city, coarse then fine, with the same (short) budget, then the table.
# Usage: bash benchmarks/run_results.sh [OUT_DIR]   (about 45 minutes on 2 CPU cores)
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-runs/results}
COARSE_EPOCHS=${COARSE_EPOCHS:-8}
FINE_EPOCHS=${FINE_EPOCHS:-4}
run() {  # family seed
  local w="$OUT/$1-s$2"
  [ -f "$w/eval_test.json" ] && return 0
  python train.py --stage coarse --config "configs/$1.py" --workdir "$w" --config.seed="$2" \
    --config.train.coarse.epochs="$COARSE_EPOCHS" $( [ -d "$w/checkpoints/coarse" ] && echo --resume )
  python train.py --stage fine --config "configs/$1.py" --workdir "$w" --config.seed="$2" \
    --config.train.fine.epochs="$FINE_EPOCHS" $( [ -d "$w/checkpoints/fine" ] && echo --resume )
  mambaplace evaluate --workdir "$w" --split val --json > "$w/eval_val.json"
  mambaplace evaluate --workdir "$w" --split test --json > "$w/eval_test.json"
}
for seed in 0 1 2; do run mambaplace "$seed"; run text2loc "$seed"; done
run mambaplace_release 0
python benchmarks/results_table.py "$OUT" --coarse-epochs "$COARSE_EPOCHS" --fine-epochs "$FINE_EPOCHS" > RESULTS.md
