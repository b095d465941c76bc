"""Data-pipeline benchmark: time to assemble fixed-shape batches, with and without prefetch.

Default data: two scenes from ``tests/scene_factory.make_city_scene`` (about 30 objects per cell,
300-700 points per object), written with ``store.write_dataset`` and loaded memory-mapped. Or pass
``--data DIR`` (e.g. a ``mambaplace make-synthetic`` dataset) to time a real dataset's train split.

Timed (median over ``--batches`` batches after ``--warmup``):
  coarse: 64 queries x 28 objects x 256 points, training augmentations (hint shuffle + flips);
  fine:   32 queries x 16 objects x 256 points, PMC with p = 0.5;
  cells:  64 database cells x 28 objects x 256 points.
"Prefetch" numbers are the time ``next()`` blocks when the consumer spends ``--step-ms`` per batch
(a stand-in for a train step that releases the GIL, as XLA does) with a depth-2 prefetch thread.

    python benchmarks/data_pipeline.py --json bench_data.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

import numpy as np  # noqa: E402

from mambaplace_jax.data import store, text  # noqa: E402
from mambaplace_jax.data.batching import BatchIterator, Prefetch  # noqa: E402
from mambaplace_jax.data.split_view import SplitData  # noqa: E402

CASES = {
    "coarse": dict(kind="coarse", batch_size=64, augment=True),
    "fine": dict(kind="fine", batch_size=32, augment=True),
    "cells": dict(kind="cells", batch_size=64, augment=False),
}


def build_factory_dataset(out: Path, seed: int) -> Path:
    from scene_factory import make_city_scene, write_scenes

    scenes = [make_city_scene(name, nx=12, ny=12, objects_per_cell=30,
                              points_per_object=(300, 700), n_poses=400, seed=seed + i)
              for i, name in enumerate(["2013_05_28_drive_0000_sync",
                                        "2013_05_28_drive_0002_sync"])]
    return write_scenes(out, scenes, overwrite=True)


def time_plain(it, n: int, warmup: int) -> list[float]:
    for _ in range(warmup):
        next(it)
    out = []
    for _ in range(n):
        t = time.perf_counter()
        next(it)
        out.append(time.perf_counter() - t)
    return out


def time_prefetch(it, n: int, warmup: int, step_s: float) -> list[float]:
    out = []
    with Prefetch(it, depth=2) as pf:
        for i in range(n + warmup):
            t = time.perf_counter()
            next(pf)
            if i >= warmup:
                out.append(time.perf_counter() - t)
            time.sleep(step_s)
    return out


def summary(ts: list[float]) -> dict:
    ms = sorted(1e3 * t for t in ts)
    return {"median_ms": round(statistics.median(ms), 2), "min_ms": round(ms[0], 2),
            "p90_ms": round(ms[int(0.9 * (len(ms) - 1))], 2), "batches": len(ms)}


def machine() -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "numpy": np.__version__, "platform": platform.platform(),
            "load_average_1m": round(os.getloadavg()[0], 2)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", help="dataset dir (default: build a scene_factory city)")
    p.add_argument("--batches", type=int, default=30)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--step-ms", type=float, default=100.0)
    p.add_argument("--num-points", type=int, default=256)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", help="write the results here")
    args = p.parse_args(argv)
    load0 = round(os.getloadavg()[0], 2)  # other processes inflate the timings; recorded

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        root = (Path(args.data) if args.data
                else build_factory_dataset(Path(tmp) / "ds", args.seed))
        t1 = time.perf_counter()
        sd = SplitData(store.load_dataset(root, splits=["train"]), "train")
        t2 = time.perf_counter()
        tok = text.WordTokenizer.build(sd.sentences())
        data_info = {
            "source": str(args.data) if args.data else "scene_factory.make_city_scene x2",
            "poses": sd.num_poses, "cells": sd.num_cells, "objects": sd.num_objects,
            "points": int(sd.obj_num_points.sum()),
            "objects_per_cell_mean": round(float(sd.cell_num_objects.mean()), 1),
            "points_per_object_mean": round(float(sd.obj_num_points.mean()), 1),
            "build_s": None if args.data else round(t1 - t0, 2),
            "load_and_split_view_s": round(t2 - t1, 3)}
        print(json.dumps(data_info))
        results = {}
        for name, case in CASES.items():
            make = lambda: BatchIterator(  # noqa: E731
                sd, case["kind"], case["batch_size"], seed=args.seed, shuffle=True,
                augment=case["augment"], tokenizer=tok, num_points=args.num_points)
            plain = summary(time_plain(make(), args.batches, args.warmup))
            pf = summary(time_prefetch(make(), args.batches, args.warmup, args.step_ms / 1e3))
            results[name] = {"batch_size": case["batch_size"], "plain": plain,
                             f"prefetch_wait_step{args.step_ms:g}ms": pf}
            print(name, json.dumps(results[name]))
    out = {"machine": {**machine(), "load_average_1m_at_start": load0}, "dataset": data_info,
           "num_points": args.num_points,
           "step_ms": args.step_ms, "results": results}
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
