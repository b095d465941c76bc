# PointNet++ over 32 cells with and without glibc's transparent-huge-page tunable for malloc
# (GLIBC_TUNABLES=glibc.malloc.hugetlb=1, glibc >= 2.35): XLA:CPU takes each call's temporaries
# from fresh mmapped memory, page-faulting them in 4 KiB pages every call (~154k minor faults
# per train fwd over 64 cells). One process per setting, alternated, PAIRS pairs.
#   bash benchmarks/results/hugetlb/run.sh [PAIRS]   (from the repository root)
set -u
py=${PYTHON:-.venv/bin/python}
echo "load $(cat /proc/loadavg); $(ldd --version | head -1)"
for i in $(seq "${1:-3}"); do
  for t in "" "glibc.malloc.hugetlb=1"; do
    echo "== pair $i GLIBC_TUNABLES=$t"
    GLIBC_TUNABLES=$t $py -m benchmarks.pointnet --cells 32 --reps 3 --layouts compact \
      --cases eval_fwd,train_fwd,train_fwd_bwd 2>&1 | grep -E '^\| (eval|train)|matmul_peak'
  done
done
echo "load $(cat /proc/loadavg)"
