#!/bin/bash
cd /work/main
for flags in "" "--xla_cpu_use_onednn=true" "--xla_cpu_opt_preset=CPU_OPT_PRESET_FAST_RUNTIME" "--xla_cpu_use_onednn=true --xla_cpu_opt_preset=CPU_OPT_PRESET_FAST_RUNTIME" "" "--xla_cpu_use_onednn=true"; do
  echo "=== XLA_FLAGS='$flags' $(cat /proc/loadavg)"
  XLA_FLAGS="$flags" PYTHONPATH=. timeout 900 .venv/bin/python -m benchmarks.pointnet --cells 32 --reps 3 --cases eval_fwd,train_fwd_bwd --layouts compact 2>&1 | grep -E "^\{\"matmul|^\| (eval|train)"
done
