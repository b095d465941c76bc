#!/usr/bin/env bash
# The real benchmark's size on this machine: train the coarse (and, without --coarse-only, the
# fine) stage for one epoch on the synthetic kitti-scale city, then evaluate on its test split,
# for each family given; records wall time and peak RSS (/usr/bin/time -v) of every command in
# OUT_DIR/commands.log (each command's stdout / stderr beside it).
#
# Usage: benchmarks/kitti_scale.sh [--coarse-only] DATA_DIR OUT_DIR [FAMILY ...]
#   FAMILY default: mambaplace text2loc
#   DATA_DIR from `mambaplace make-synthetic --preset kitti-scale --seed 0 --out DATA_DIR`
set -eu
COARSE_ONLY=0
if [ "${1:-}" = "--coarse-only" ]; then COARSE_ONLY=1; shift; fi
DATA="$1"; OUT="$2"; shift 2
FAMILIES="${*:-mambaplace text2loc}"
PY="${PYTHON:-.venv/bin/python}"
cd "$(dirname "$0")/.."
mkdir -p "$OUT"
timed() {  # name, command...
  local name="$1"; shift
  echo "== $name: $* (load $(cut -d' ' -f1-3 /proc/loadavg))" | tee -a "$OUT/commands.log"
  /usr/bin/time -v "$@" > "$OUT/$name.out" 2> "$OUT/$name.err"
  grep -E "Elapsed|Maximum resident" "$OUT/$name.err" | tee -a "$OUT/commands.log"
}
for f in $FAMILIES; do
  W="$OUT/work-$f"
  timed "$f-coarse" "$PY" train.py --stage coarse --config "configs/$f.py" --data "$DATA" \
    --workdir "$W" --config.train.coarse.epochs=1 --config.data.prefetch=2
  if [ "$COARSE_ONLY" = 0 ]; then
    timed "$f-fine" "$PY" train.py --stage fine --config "configs/$f.py" --data "$DATA" \
      --workdir "$W" --config.train.fine.epochs=1 --config.data.prefetch=2
  fi
  timed "$f-evaluate" "$PY" -m mambaplace_jax.cli evaluate --workdir "$W" --split test --json
done
