#!/usr/bin/env bash
# XLA:CPU's fusion emitters (the default) against its older LLVM emitters
# (--xla_cpu_use_fusion_emitters=false): compile time and step time of the jitted train step,
# in the tests' setting (size tiny, JAX_DISABLE_MOST_OPTIMIZATIONS=1) and in the product's
# (size small, XLA's optimizations on). One process per row (benchmarks.train_step), JAX only.
set -euo pipefail
cd "$(dirname "$0")/../../.."
out=benchmarks/results/fusion_emitters
uptime | tee "$out/load_before.txt"
for name in fusion legacy; do
  flags=""; [ "$name" = legacy ] && flags="--xla_cpu_use_fusion_emitters=false"
  XLA_FLAGS="$flags" JAX_DISABLE_MOST_OPTIMIZATIONS=1 python -m benchmarks.train_step --impls jax \
    --size tiny --min-steps 3 --max-steps 5 --budget-s 5 --peak-n 1024 --json "$out/tiny_tests_$name.json"
done
for name in fusion legacy; do
  flags=""; [ "$name" = legacy ] && flags="--xla_cpu_use_fusion_emitters=false"
  XLA_FLAGS="$flags" python -m benchmarks.train_step --impls jax --size small --min-steps 5 \
    --max-steps 10 --budget-s 10 --peak-n 2048 --json "$out/small_$name.json"
done
uptime | tee "$out/load_after.txt"
