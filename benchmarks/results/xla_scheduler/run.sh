# PointNet++ train fwd+bwd over 64 cells with XLA:CPU's default (concurrency-optimised) scheduler
# and without it, alternated process pairs; huge pages as train.py runs. Usage: bash run.sh ROUNDS
cd "$(dirname "$0")/../../.."
for i in $(seq "${1:-2}"); do
  for f in "" "--xla_cpu_enable_concurrency_optimized_scheduler=false"; do
    echo "=== XLA_FLAGS='$f' load $(cat /proc/loadavg)"
    XLA_FLAGS="$f" GLIBC_TUNABLES=glibc.malloc.hugetlb=1 PYTHONPATH=. timeout 900 .venv/bin/python -m benchmarks.pointnet \
      --cells 64 --reps 2 --cases train_fwd_bwd --layouts compact 2>&1 | grep -o '"xla_temp_mib": [0-9.]*\|"times": \[[^]]*\]'
  done
done
echo "=== load $(cat /proc/loadavg)"
