"""Samples/s of the default run (``python train.py --stage coarse``) in two checkouts, one run.

    python -m benchmarks.default_run_speed --base /tmp/main-before --steps 40 --rounds 2 \
        --json benchmarks/results/default_run_speed.json

Each round runs ``train.py`` once in ``--base`` (e.g. a ``git worktree`` of an older commit) and
once in this checkout, alternating so load from elsewhere hits both alike, with the same config,
data (the cached synthetic ``small`` city) and ``--config.train.max_steps``. The figure of a run
is the median ``samples_per_s`` of its logged training rows after the first ``--skip`` logged
rows (compilation and warm-up). Prints and writes both medians and their ratio, with the load
average before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]


def run_once(repo: Path, steps: int, log_every: int, skip: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "train.py", "--stage", "coarse", "--workdir", f"{tmp}/w",
               f"--config.train.max_steps={steps}", f"--config.train.log_every={log_every}"]
        t0 = time.perf_counter()
        r = subprocess.run(cmd, cwd=repo, capture_output=True, text=True,
                           env={**os.environ, "PYTHONPATH": str(repo)})
        wall = time.perf_counter() - t0
        if r.returncode != 0:
            raise SystemExit(f"{repo}: train.py failed:\n{r.stderr[-3000:]}")
        rows = [json.loads(x) for x in Path(f"{tmp}/w/metrics.jsonl").read_text().splitlines()]
    sps = [r["samples_per_s"] for r in rows if "samples_per_s" in r][skip:]
    return {"repo": str(repo), "wall_s": wall, "samples_per_s": sps,
            "median_samples_per_s": statistics.median(sps)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--base", required=True, help="the checkout to compare against")
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--log-every", type=int, default=5)
    p.add_argument("--skip", type=int, default=1, help="logged rows to skip (compile, warm-up)")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    load = [open("/proc/loadavg").read().split()[:3]]
    runs = {"base": [], "this": []}
    for _ in range(a.rounds):
        for name, repo in (("base", Path(a.base).resolve()), ("this", HERE)):
            runs[name].append(run_once(repo, a.steps, a.log_every, a.skip))
            print(name, f"{runs[name][-1]['median_samples_per_s']:.1f} samples/s", flush=True)
    load.append(open("/proc/loadavg").read().split()[:3])
    med = {k: statistics.median(x for r in v for x in r["samples_per_s"]) for k, v in runs.items()}
    out = {"steps": a.steps, "log_every": a.log_every, "skip": a.skip, "rounds": a.rounds,
           "loadavg_before_after": load, "median_samples_per_s": med,
           "ratio_this_over_base": med["this"] / med["base"], "runs": runs}
    print(json.dumps({k: out[k] for k in ("median_samples_per_s", "ratio_this_over_base",
                                          "loadavg_before_after")}))
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
