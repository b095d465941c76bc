# The mambaplace coarse train step (small, and paper at batch 2) with XLA:CPU's default scheduler
# and without its concurrency optimisation, alternated processes. Usage: bash train_step.sh ROUNDS
cd "$(dirname "$0")/../../.."
for i in $(seq "${1:-2}"); do
  for f in "" "--xla_cpu_enable_concurrency_optimized_scheduler=false"; do
    echo "=== XLA_FLAGS='$f' load $(cat /proc/loadavg)"
    XLA_FLAGS="$f" GLIBC_TUNABLES=glibc.malloc.hugetlb=1 PYTHONPATH=. timeout 900 .venv/bin/python -m benchmarks.train_step \
      --family mambaplace --stage coarse --size small paper --paper-batch 2 --impls jax --min-steps 5 --max-steps 10 \
      --budget-s 5 --peak-n 1024 2>&1 | grep "^| mambaplace"
  done
done
echo "=== load $(cat /proc/loadavg)"
