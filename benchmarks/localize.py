"""Localization speed: blockwise top-k over cell indexes of 1k .. 1M cells, and the text encoder.

    python benchmarks/localize.py [--sizes 1000,10000,100000,1000000] [--dim 256] [--k 10]
        [--backends auto] [--json benchmarks/results/localize.json]

Each index size runs in its own subprocess (so ``ru_maxrss`` deltas are that size's alone):
random L2-normalized float32 embeddings (C, dim) are generated in chunks (the index itself),
then ``index.top_k`` answers 64 random queries one at a time (``single``) and as one batch
(``batched``). Reported per size: ms per query (median over repetitions), the index size, and
the memory beyond the index: the ``ru_maxrss`` growth while searching (peak RSS after the
searches, warm-up included, minus peak RSS once the index exists) and the tracemalloc peak of the searches.

The text encoder is timed apart (``Localizer.encode``: tokenizing the hints and the jitted
coarse ``encode_text`` on one fixed batch of ``eval.batch_size`` rows) on an untrained
``mambaplace`` model of size ``small`` (its speed does not depend on the weights), for 1 text and
for 64 texts.

The machine may be shared: the 1-minute load average is recorded before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def _median_ms(fn, reps: int) -> float:
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * float(np.median(times))


def run_size(cells: int, dim: int, k: int, backend: str, block: int) -> dict:
    """One index size (called in a subprocess)."""
    import tracemalloc

    from mambaplace_jax.eval import index as ix

    rng = np.random.default_rng(cells)
    emb = np.empty((cells, dim), np.float32)
    for s in range(0, cells, 4096):  # small chunks: the peak so far is the index
        x = rng.standard_normal((min(4096, cells - s), dim), dtype=np.float32)
        emb[s:s + len(x)] = x / np.linalg.norm(x, axis=1, keepdims=True)
    q = rng.standard_normal((64, dim), dtype=np.float32)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    cache: dict = {}

    def search(queries):
        return ix.top_k(queries, emb, k, block=block, backend=backend, _device_cache=cache)

    rss_index = _rss_mib()
    search(q[:1])  # warm up (the jax backend compiles per query count)
    search(q)
    tracemalloc.start()
    n_single = 64 if cells <= 100_000 else 8
    reps = 5 if cells <= 100_000 else 3
    single = _median_ms(lambda: [search(q[i:i + 1]) for i in range(n_single)], reps) / n_single
    batched = _median_ms(lambda: search(q), reps)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    rss_after = _rss_mib()
    # the answer checked against a full sort (on the first 4 queries, smaller sizes)
    if cells <= 100_000:
        want = np.argsort(-(q[:4] @ emb.T), axis=1, kind="stable")[:, :k]
        assert np.array_equal(search(q[:4])[0], want)
    return {"cells": cells, "dim": dim, "k": k, "backend": backend, "block": block,
            "index_mib": emb.nbytes / 2**20, "single_ms_per_query": single,
            "batched64_ms_per_query": batched / 64, "batched64_ms_per_batch": batched,
            "search_rss_growth_mib": rss_after - rss_index,
            "search_tracemalloc_peak_mib": peak / 2**20, "peak_rss_mib": rss_after}


def time_encoder() -> dict:
    """``Localizer.encode`` of 1 and 64 texts, untrained ``mambaplace`` small model."""
    import jax

    from mambaplace_jax import workdir as wdl
    from mambaplace_jax.config import base_config
    from mambaplace_jax.data import text
    from mambaplace_jax.eval.localize import Localizer
    from mambaplace_jax.models import split_model

    c = base_config("mambaplace", "small")
    tok = text.WordTokenizer.build(text.all_hint_sentences())
    with tempfile.TemporaryDirectory() as d:
        w = Path(d) / "w"
        w.mkdir()
        (w / wdl.CONFIG_FILE).write_text(c.to_json_best_effort(indent=1, sort_keys=True))
        (w / wdl.TOKENIZER_FILE).write_text(tok.to_json())
        _, params, rest = split_model(wdl.build_stage_model(c, "coarse", tok.vocab_size))
        ck = wdl.checkpointer(w, "coarse")
        ck.save(0, wdl.model_item(params, rest), wdl.meta("coarse", c))
        ck.close()
        loc = Localizer.from_workdir(w, warn=lambda m: None)
    rng = np.random.default_rng(0)
    sentences = text.all_hint_sentences()
    texts = [" ".join(sentences[i] for i in rng.choice(len(sentences), 6)) for _ in range(64)]
    hints = [loc.hints(t) for t in texts]
    loc.encode(hints[:1])  # compile
    one = _median_ms(lambda: loc.encode(hints[:1]), 10)
    many = _median_ms(lambda: loc.encode(hints), 5)
    return {"model": "mambaplace small (untrained)", "embed_dim": c.model.coarse_embed_dim,
            "eval_batch_size": c.eval.batch_size, "devices": str(jax.devices()),
            "one_text_ms": one, "texts64_ms_per_batch": many, "texts64_ms_per_query": many / 64}


def machine() -> dict:
    import jax

    cpu = ""
    try:
        cpu = next(ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo")
                   if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "numpy": np.__version__, "jax": jax.__version__, "backend": jax.default_backend(),
            "devices": [str(d) for d in jax.devices()]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", default="1000,10000,100000,1000000")
    p.add_argument("--dim", type=int, default=256)
    p.add_argument("--k", type=int, default=10)
    p.add_argument("--block", type=int, default=None)
    p.add_argument("--backends", default="auto", help="comma-separated: auto, numpy, jax")
    p.add_argument("--no-encoder", action="store_true")
    p.add_argument("--json", default=None)
    p.add_argument("--_one", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    from mambaplace_jax.eval import index as ix

    block = args.block or ix.DEFAULT_BLOCK
    if args._one:
        cells, backend = args._one.split(":")
        print(json.dumps(run_size(int(cells), args.dim, args.k, backend, block)))
        return 0
    load_before = os.getloadavg()[0]
    out = {"machine": machine(), "load_1min_before": load_before, "sizes": []}
    for backend in args.backends.split(","):
        for cells in (int(s) for s in args.sizes.split(",")):
            r = subprocess.run([sys.executable, __file__, "--_one", f"{cells}:{backend}",
                                "--dim", str(args.dim), "--k", str(args.k),
                                "--block", str(block)],
                               capture_output=True, text=True, check=True)
            row = json.loads(r.stdout.strip().splitlines()[-1])
            out["sizes"].append(row)
            print(f"{backend:>5} {cells:>8} cells x {args.dim}: single "
                  f"{row['single_ms_per_query']:8.2f} ms/query, batched(64) "
                  f"{row['batched64_ms_per_query']:7.3f} ms/query, index "
                  f"{row['index_mib']:7.1f} MiB, search RSS growth "
                  f"{row['search_rss_growth_mib']:6.1f} MiB (tracemalloc peak "
                  f"{row['search_tracemalloc_peak_mib']:.1f} MiB)", flush=True)
    if not args.no_encoder:
        out["encoder"] = enc = time_encoder()
        print(f"text encoder ({enc['model']}, batch {enc['eval_batch_size']}): 1 text "
              f"{enc['one_text_ms']:.1f} ms, 64 texts {enc['texts64_ms_per_batch']:.1f} ms "
              f"({enc['texts64_ms_per_query']:.2f} ms/text)", flush=True)
    out["load_1min_after"] = os.getloadavg()[0]
    print(f"1-min load average: {load_before:.2f} before, {out['load_1min_after']:.2f} after")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
