"""PointNet++ over a batch of cells: forward and forward+backward time against the matmul peak.

The batch is the coarse stage's: G cells x O = 28 object slots x P = 256 points, the real objects
per cell drawn uniformly from 6..28 (mean 17, the synthetic city's), points of mixed spread
(``tests/test_pointnet.py``'s objects). Measured, jitted, median of ``--reps`` after a warm-up:

  eval_fwd        inference (running BatchNorm statistics), the frozen-PointNet / evaluation case
  train_fwd       train-mode BatchNorm (per-cell batch statistics), forward only
  train_fwd_bwd   value and gradient of ``sum(features2)`` w.r.t. every parameter, train mode:
                  what a coarse training step with PointNet++ fine-tuned does

each ``compact`` (``slots=object_slots(mask)``: padded objects cost nothing) and ``padded``
(every slot computed, as before the compaction). GFLOP counts the real objects' matmuls
(``flops_per_object``; XLA's cost analysis counts a loop body once, so it cannot be used here);
fwd+bwd counts 3x the forward. The peak is the faster of XLA's and torch's 4096^2 fp32 matmul in
the same run (``train_step.matmul_peak``).

Usage:
  python -m benchmarks.pointnet --json benchmarks/results/pointnet.json
  python -m benchmarks.pointnet --cells 8 --reps 1      # quick look
  python -m benchmarks.pointnet --layouts compact --block-values 2097152,1048576,524288
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

from benchmarks.train_step import loadavg, matmul_peak, versions

CHANNELS = ((256, 6, 32, 64), (128, 67, 128, 128), (64, 131, 256, 256))  # (N, F_in, H1, H2)
K = 33  # 32 radius neighbours + the self-loop


def flops_per_object(points: int = 256) -> float:
    """Matmul FLOPs of one object's forward (sa1 ~17, sa2 ~71, sa3 ~143, ga ~42 MFLOP at P=256)."""
    total, n = 0.0, points
    for _, f_in, h1, h2 in CHANNELS:
        s = -(-n // 2)
        total += 2 * (n * f_in * h1 + s * 3 * h1 + s * K * h1 * h2)
        n = s
    total += 2 * n * (259 * 512 + 512 * 1024)  # ga on the last stage's points
    total += 2 * (1024 * 512 + 512 * 256 + 256 * 30)  # lin1, lin2, heads
    return total


def batch(cells: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    o, p = 28, 256
    counts = rng.integers(6, o + 1, cells)
    mask = np.arange(o)[None] < counts[:, None]
    centres = rng.uniform(-0.5, 0.5, (cells, o, 1, 3))
    spread = rng.choice([0.05, 0.3, 0.6], size=(cells, o, 1, 1))
    xyz = (centres + spread * rng.uniform(-1, 1, (cells, o, p, 3))).astype(np.float32)
    rgb = rng.uniform(0, 1, (cells, o, p, 3)).astype(np.float32)
    return xyz, rgb, mask


def setup(cells: int):
    """The benchmarked model and batch: ``params, rest, args, features`` with args = (xyz, rgb,
    mask) on device and ``features(params, rest, *args, slots, train)`` = sum(features2)."""
    import jax.numpy as jnp
    from flax import nnx

    from mambaplace_jax.nn import pointnet

    model = pointnet.PointNet2(rngs=nnx.Rngs(0))
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    args = tuple(jnp.asarray(a) for a in batch(cells))

    def features(params, rest, xyz, rgb, mask, slots, train):
        m = nnx.merge(graphdef, params, rest, copy=True)
        kw = {} if slots is None else {"slots": slots}  # (a tree from before slots runs padded)
        return m(xyz, rgb, object_mask=mask, train=train, **kw)["features2"].sum()

    return params, rest, args, features


def measure(cells: int, reps: int, cases, layouts=("compact", "padded"), block_values=(None,)) -> list[dict]:
    """One row per (layout, case, block size); the block sizes of a case are compiled side by
    side and timed alternately, round by round, so machine noise hits them alike."""
    import jax
    import jax.numpy as jnp

    from mambaplace_jax.nn import pointnet

    params, rest, args, features = setup(cells)
    mask = np.asarray(args[2])  # object_slots runs on the host
    fns = {
        "eval_fwd": lambda p, r, *a: features(p, r, *a, False),
        "train_fwd": lambda p, r, *a: features(p, r, *a, True),
        "train_fwd_bwd": lambda p, r, *a: jax.value_and_grad(
            lambda p: features(p, r, *a, True))(p),
    }
    rows = []
    for layout in layouts:
        slots = jnp.asarray(pointnet.object_slots(mask)) if layout == "compact" else None
        for case in cases:
            case_rows, variants = [], []
            for bv in block_values:
                row = {"case": case, "layout": layout, "cells": cells, "objects": int(mask.sum()),
                       "rows": int(slots.shape[0]) if slots is not None else mask.size,
                       "block_values": bv or pointnet.BLOCK_VALUES, "times": [],
                       "gflop": flops_per_object() * int(mask.sum()) / 1e9 * (3 if case.endswith("bwd") else 1)}
                case_rows.append(row)
                default, pointnet.BLOCK_VALUES = pointnet.BLOCK_VALUES, row["block_values"]
                try:
                    t0 = time.perf_counter()
                    # a fresh function per variant: jit would reuse the first one's trace
                    fresh = lambda *a, f=fns[case]: f(*a)
                    step = jax.jit(fresh).lower(params, rest, *args, slots).compile()
                    row["compile_s"] = time.perf_counter() - t0
                    mem = step.memory_analysis()  # XLA's own buffers: what the case needs
                    row["xla_temp_mib"] = mem.temp_size_in_bytes / 2**20 if mem is not None else None
                    jax.block_until_ready(step(params, rest, *args, slots))
                    variants.append((row, step))
                except Exception as e:  # e.g. out of memory: the row says so
                    row.update(seconds=None, gflop_per_s=None, error=str(e).splitlines()[0][:200])
                finally:
                    pointnet.BLOCK_VALUES = default
            for _ in range(reps):
                for row, step in variants:
                    t0 = time.perf_counter()
                    jax.block_until_ready(step(params, rest, *args, slots))
                    row["times"].append(time.perf_counter() - t0)
            for row, _ in variants:
                row["seconds"] = statistics.median(row["times"])
                row["gflop_per_s"] = row["gflop"] / row["seconds"]
            for row in case_rows:
                row["loadavg"] = loadavg()
                print(json.dumps(row), flush=True)
            rows += case_rows
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cells", type=int, default=64)
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--cases", default="eval_fwd,train_fwd,train_fwd_bwd")
    p.add_argument("--layouts", default="compact,padded")
    p.add_argument("--block-values", default=None,
                   help="comma-separated pointnet.BLOCK_VALUES to compare, timed alternately "
                        "(default: the module's)")
    p.add_argument("--json", default=None, help="write {info, rows} here")
    a = p.parse_args(argv)
    info = {"versions": versions(), "loadavg_before": loadavg(),
            "flops_per_object": flops_per_object()}
    peak = matmul_peak(4096)
    print(json.dumps({"matmul_peak": peak}), flush=True)
    bvs = tuple(int(v) for v in a.block_values.split(",")) if a.block_values else (None,)
    rows = measure(a.cells, a.reps, a.cases.split(","), a.layouts.split(","), bvs)
    for r in rows:
        r["pct_of_matmul_peak"] = (100.0 * r["gflop_per_s"] / peak["peak_gflop_per_s"]
                                   if r["gflop_per_s"] else None)
    info.update(matmul_peak=peak, loadavg_after=loadavg())
    print("| case | layout | block values | rows | s | GFLOP/s | % peak |\n|---|---|---|---|---|---|---|")
    fmt = lambda v, spec: "-" if v is None else format(v, spec)
    for r in rows:
        print(f"| {r['case']} | {r['layout']} | {r['block_values']} | {r['rows']} | {fmt(r['seconds'], '.2f')} | "
              f"{fmt(r['gflop_per_s'], '.1f')} | {fmt(r['pct_of_matmul_peak'], '.1f')} |"
              + (f" {r['error']}" if r.get("error") else ""))
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"info": info, "rows": rows}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
