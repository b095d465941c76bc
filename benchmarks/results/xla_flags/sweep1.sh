#!/bin/bash
# XLA:CPU flag sweep: each flag set in its own process; PointNet eval fwd + train fwd+bwd, 32 cells.
cd /work/main
for flags in "" "--xla_cpu_prefer_vector_width=512" "--xla_cpu_use_onednn=true" "--xla_cpu_opt_preset=CPU_OPT_PRESET_FAST_RUNTIME" "--xla_cpu_use_xnnpack=false" "--xla_cpu_enable_fast_math=true"; do
  echo "=== XLA_FLAGS='$flags' $(cat /proc/loadavg)"
  XLA_FLAGS="$flags" PYTHONPATH=. timeout 900 .venv/bin/python -m benchmarks.pointnet --cells 32 --reps 2 --cases eval_fwd,train_fwd_bwd --layouts compact --json /tmp/flags_$(echo "$flags" | tr -c 'a-z0-9' '_').json 2>&1 | grep -E "^\{\"matmul|^\| (eval|train)"
done
