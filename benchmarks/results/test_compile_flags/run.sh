#!/usr/bin/env bash
# XLA:CPU flags against the tests' compile-bound workload: wall time of tests/test_models.py in
# one process (-n 0) and of one tiny coarse run with PointNet++ (train_and_evaluate, 2 steps:
# what tests/test_train.py::test_coarse_run_with_pointnet_compacts_its_objects runs), per flag
# set on top of the tests' --xla_cpu_use_fusion_emitters=false.
set -uo pipefail
cd "$(dirname "$0")/../../.."
out=benchmarks/results/test_compile_flags
py=${PYTHON:-.venv/bin/python}
city=$(mktemp -d)
$py -c "from mambaplace_jax.data import synthetic; synthetic.generate_dataset('$city/tiny', 'tiny', 0, progress=False)"
uptime | tee "$out/load_before.txt"
declare -a sets=("" "--xla_cpu_parallel_codegen_split_count=1" "--xla_cpu_use_thunk_runtime=false"
                 "--xla_cpu_use_xnnpack=false")
for rep in 1 2; do
  for extra in "${sets[@]}"; do
    flags="--xla_cpu_use_fusion_emitters=false $extra"
    t0=$(date +%s.%N)
    XLA_FLAGS="$flags" $py -m pytest -p no:warnings -p no:cacheprovider -n 0 -q tests/test_models.py \
      > "$out/last_pytest.txt" 2>&1
    rc=$?
    t1=$(date +%s.%N)
    w=$(mktemp -d)
    XLA_FLAGS="$flags" JAX_DISABLE_MOST_OPTIMIZATIONS=1 JAX_PLATFORMS=cpu $py - "$city/tiny" "$w" <<'PY' > "$out/last_run.txt" 2>&1
import sys
from mambaplace_jax import config as cfg
from mambaplace_jax.train import loop
c = cfg.apply_overrides(cfg.load_config_file("configs/tiny.py"),
                        ["train.max_steps=2", "data.prefetch=0", "model.class_embed=False"])
c.data.dir = sys.argv[1]
loop.train_and_evaluate(c, sys.argv[2] + "/w", "coarse")
PY
    rc2=$?
    t2=$(date +%s.%N)
    rm -rf "$w"
    printf '{"rep": %d, "flags": "%s", "test_models_s": %.1f, "pytest_rc": %d, "pointnet_run_s": %.1f, "run_rc": %d, "pytest_tail": "%s"}\n' \
      "$rep" "$extra" "$(echo "$t1 - $t0" | bc)" "$rc" "$(echo "$t2 - $t1" | bc)" "$rc2" \
      "$(grep -E "passed|failed|error" "$out/last_pytest.txt" | tail -1)" | tee -a "$out/results.jsonl"
  done
done
uptime | tee "$out/load_after.txt"
rm -rf "$city" "$out/last_pytest.txt" "$out/last_run.txt"
