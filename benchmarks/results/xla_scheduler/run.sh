# XLA:CPU's default (concurrency-optimised) scheduler against the flag that turns it off, one
# process per setting, alternated, ROUNDS rounds, huge pages as train.py runs (from the repo root):
#   bash benchmarks/results/xla_scheduler/run.sh pointnet ROUNDS     # PointNet++ train fwd+bwd, 64 cells
#   bash benchmarks/results/xla_scheduler/run.sh train_step ROUNDS   # mambaplace coarse step, small + paper b2
set -u
py=${PYTHON:-.venv/bin/python}
case "$1" in
  pointnet) cmd=(-m benchmarks.pointnet --cells 64 --reps 2 --cases train_fwd_bwd --layouts compact)
            keep='"xla_temp_mib": [0-9.]*\|"times": \[[^]]*\]' ;;
  train_step) cmd=(-m benchmarks.train_step --family mambaplace --stage coarse --size small paper --paper-batch 2
                   --impls jax --min-steps 5 --max-steps 10 --budget-s 5 --peak-n 1024)
              keep='^| mambaplace.*' ;;
  *) echo "usage: $0 pointnet|train_step ROUNDS" >&2; exit 2 ;;
esac
for i in $(seq "${2:-2}"); do
  for f in "" "--xla_cpu_enable_concurrency_optimized_scheduler=false"; do
    echo "=== XLA_FLAGS='$f' load $(cat /proc/loadavg)"
    XLA_FLAGS="$f" GLIBC_TUNABLES=glibc.malloc.hugetlb=1 PYTHONPATH=. timeout 900 $py "${cmd[@]}" 2>&1 | grep -o "$keep"
  done
done
echo "=== load $(cat /proc/loadavg)"
