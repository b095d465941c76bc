#!/usr/bin/env bash
# A 3-step `python train.py --stage coarse` (defaults: mambaplace, size small, the synthetic small
# city, generated beforehand) without and with JAX's persistent compilation cache
# (JAX_COMPILATION_CACHE_DIR), alternating, three times each; the cache is empty before the
# first cached run. Output: run.log (wall seconds per run).
set -uo pipefail
cd "$(dirname "$0")/../../.."
out=benchmarks/results/compile_cache
py=${PYTHON:-.venv/bin/python}
tmp=$(mktemp -d)
JAX_PLATFORMS=cpu $py train.py --stage coarse --workdir "$tmp/warm" --config.train.max_steps=3 > /dev/null 2>&1
{
  uptime
  for i in 1 2 3; do
    /usr/bin/time -f "no cache, run $i: %e s" env JAX_PLATFORMS=cpu $py train.py --stage coarse \
      --workdir "$tmp/n$i" --config.train.max_steps=3 > /dev/null 2> "$tmp/err"; tail -1 "$tmp/err"
    /usr/bin/time -f "cache, run $i: %e s" env JAX_PLATFORMS=cpu JAX_COMPILATION_CACHE_DIR="$tmp/xla" \
      $py train.py --stage coarse --workdir "$tmp/c$i" --config.train.max_steps=3 > /dev/null 2> "$tmp/err"; tail -1 "$tmp/err"
  done
  echo "cache size: $(du -sh "$tmp/xla" | cut -f1)"
  uptime
} | tee "$out/run.log"
rm -rf "$tmp"
