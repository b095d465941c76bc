# PointNet2 train fwd+bwd over 16 cells (benchmarks/pointnet.py's batch and timing, compact
# layout): what the backward recomputes inside each checkpointed block of _pooled_mlp, three ways
# (variants.py):
#   base        everything recomputed (main)
#   save_dots   the edge Linear's output kept (checkpoint policy save_only_these_names)
#   save_small  only the max-pool output and the last BatchNorm's per-object means kept
# One process per run, alternated three times (ROUNDS, VARIANTS override: run_ab.sh); run from
# the repository root.
cd "$(dirname "$0")/../../.."
echo "load $(cat /proc/loadavg)"
for r in ${ROUNDS:-1 2 3}; do
  for v in ${VARIANTS:-base save_dots save_small}; do
    PYTHONPATH=.:benchmarks/results/pointnet_save_residuals python -c "
import sys, variants
from mambaplace_jax.nn import pointnet
from benchmarks.pointnet import measure
variants.apply('$v', pointnet)
print('$v', end=' ')
measure(16, 3, ['train_fwd_bwd'], ['compact'])" 2>&1 | grep -v Warn
  done
done
echo "load $(cat /proc/loadavg)"
