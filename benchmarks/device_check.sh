#!/usr/bin/env bash
# One short device check (< 8 minutes on a GPU): the scan-vs-attention sweep (--quick), the
# train-step benchmark at paper size (--quick) and 50 steps of the default run, on whatever
# accelerator JAX sees. Writes JSON under DIR (default: $OUT/device_check, else
# benchmarks/results/device_check):
#   env.json                 python / jax / torch versions, jax devices, nvidia-smi, load average
#   scan_vs_attention.json   rows of benchmarks/scan_vs_attention.py
#   train_step.json          rows of benchmarks/train_step.py (+ train_step.info.json)
#   train_run/               the default run's work dir (metrics.jsonl: samples_per_s per logged step)
#   summary.json             per part: exit code, wall seconds, log file; the run's last samples_per_s
#   *.log                    each part's stdout + stderr
#
# Usage: benchmarks/device_check.sh [--dry-run] [DIR]
#   --dry-run  the same parts on CPU at minimal sizes (tests/test_benchmarks.py runs this)
set -u
DRY=0
DIR=""
for arg in "$@"; do
  case "$arg" in
    --dry-run) DRY=1 ;;
    -h|--help) sed -n '2,16p' "$0"; exit 0 ;;
    *) DIR="$arg" ;;
  esac
done
cd "$(dirname "$0")/.."
PY="${PYTHON:-}"
if [ -z "$PY" ]; then
  if [ -x .venv/bin/python ]; then PY=.venv/bin/python; else PY=python; fi
fi
if [ -z "$DIR" ]; then DIR="${OUT:+$OUT/device_check}"; DIR="${DIR:-benchmarks/results/device_check}"; fi
mkdir -p "$DIR"
if [ "$DRY" = 1 ]; then export JAX_PLATFORMS=cpu CUDA_VISIBLE_DEVICES=""; fi

"$PY" - "$DIR/env.json" <<'PYEOF'
import json, platform, subprocess, sys
import jax
env = {"python": platform.python_version(), "jax": jax.__version__, "backend": jax.default_backend(),
       "devices": [str(d) for d in jax.devices()], "loadavg": open("/proc/loadavg").read().strip()}
try:
    import torch
    env["torch"], env["torch_cuda"] = torch.__version__, torch.cuda.is_available()
except ImportError:
    env["torch"] = None
try:
    env["nvidia_smi"] = subprocess.run(["nvidia-smi", "-L"], capture_output=True, text=True, timeout=20).stdout.strip()
except (OSError, subprocess.SubprocessError):
    env["nvidia_smi"] = None
json.dump(env, open(sys.argv[1], "w"), indent=1)
print(json.dumps(env))
PYEOF

SUMMARY="$DIR/summary.tsv"
: > "$SUMMARY"
part() {  # name, command...
  local name="$1"; shift
  local t0=$(date +%s%N)
  "$@" > "$DIR/$name.log" 2>&1
  local rc=$?
  local t1=$(date +%s%N)
  printf '%s\t%s\t%s\n' "$name" "$rc" "$(( (t1 - t0) / 1000000 ))" >> "$SUMMARY"
  echo "$name: rc=$rc ($(tail -n 1 "$DIR/$name.log" | cut -c1-200))"
}

if [ "$DRY" = 1 ]; then
  part scan_vs_attention "$PY" -m benchmarks.scan_vs_attention --quick --lengths 8 --impls sequential \
    --batch 2 --d-inner 16 --d-state 4 --heads 2 --json "$DIR/scan_vs_attention.json"
  part train_step "$PY" -m benchmarks.train_step --dry-run --json "$DIR/train_step.json"
  part train_run "$PY" train.py --stage coarse --config configs/tiny.py --config.train.max_steps=2 \
    --workdir "$DIR/train_run"
else
  part scan_vs_attention timeout 150 "$PY" -m benchmarks.scan_vs_attention --quick --json "$DIR/scan_vs_attention.json"
  part train_step timeout 240 "$PY" -m benchmarks.train_step --quick --size paper --impls jax torch_eager \
    --family mambaplace mambaplace_release text2loc \
    --row-timeout 60 --json "$DIR/train_step.json"
  part train_run timeout 150 "$PY" train.py --stage coarse --config.train.max_steps=50 --workdir "$DIR/train_run"
fi

"$PY" - "$DIR" <<'PYEOF'
import json, os, sys
d = sys.argv[1]
parts = {}
for line in open(os.path.join(d, "summary.tsv")):
    name, rc, wall = line.rstrip("\n").split("\t")
    parts[name] = {"rc": int(rc), "wall_s": int(wall) / 1000, "log": f"{name}.log"}
m = os.path.join(d, "train_run", "metrics.jsonl")
if os.path.exists(m):
    rows = [json.loads(l) for l in open(m) if l.strip()]
    sps = [r["samples_per_s"] for r in rows if "samples_per_s" in r]
    parts["train_run"]["samples_per_s_last"] = sps[-1] if sps else None
    parts["train_run"]["steps"] = max((r.get("step", 0) for r in rows), default=0)
json.dump({"parts": parts, "loadavg_after": open("/proc/loadavg").read().strip()},
          open(os.path.join(d, "summary.json"), "w"), indent=1)
print(json.dumps(parts))
sys.exit(max(p["rc"] for p in parts.values()))
PYEOF
