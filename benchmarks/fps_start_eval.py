"""Evaluation with the originals' random FPS start against ours (always point 0).

The originals call ``torch_cluster.fps`` with ``random_start=True`` in evaluation too; we start
at point 0 there so that an evaluation is reproducible (``model.pointnet.fps_start`` applies to
training only). This measures what that costs: the evaluation of one work dir with PointNet++
object features, once with FPS from point 0 and ``--repeats`` times with random starts (a new
draw per batch), on the same split.

    PYTHONPATH=. python benchmarks/fps_start_eval.py --workdir W [--split test] [--repeats 5]
        [--json out.json]

Without ``--workdir`` it trains one on the tiny synthetic city first (PointNet++ class
features: ``--config.model.class_embed=false``; coarse 12 + fine 6 epochs, a few minutes).
"""

from __future__ import annotations

import argparse
import itertools
import json
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def train_tiny(out: Path, data: Path) -> Path:
    common = ["--config", "configs/tiny.py", "--data", str(data), "--workdir", str(out),
              "--no-evaluate", "--config.model.class_embed=false"]
    for stage, epochs in (("coarse", 12), ("fine", 6)):
        subprocess.run([sys.executable, "train.py", "--stage", stage, *common,
                        f"--config.train.{stage}.epochs={epochs}"], cwd=REPO, check=True)
    return out


def random_start_encoder(key):
    """An ``embed.Encoder`` whose calls pass a new key to the model (eval mode: the key only
    draws the FPS starts)."""
    import jax

    from mambaplace_jax.eval import embed
    from mambaplace_jax.models import merge

    calls = itertools.count()

    class RandomStart(embed.Encoder):
        def __init__(self, graphdef, params, rest):
            self.params, self.rest = params, rest

            def method(name):
                @jax.jit
                def run(params, rest, batch, rng):
                    model = merge(graphdef, params, rest)
                    return (getattr(model, name) if name else model)(batch, train=False, rng=rng)

                return lambda p, r, b: run(p, r, b, jax.random.fold_in(key, next(calls)))

            self._text, self._cells = method("encode_text"), method("encode_cells")
            self._fine = method(None)

    return RandomStart


def evaluate(workdir: Path, split: str, key=None) -> dict:
    from mambaplace_jax.data import store
    from mambaplace_jax.data.split_view import SplitData
    from mambaplace_jax.eval import embed, pipeline
    from mambaplace_jax.eval.workdir import data_dir, load_workdir

    wd = load_workdir(workdir)
    if wd.coarse.config.model.class_embed:
        raise SystemExit(f"{workdir} uses class labels, not PointNet++: FPS plays no part")
    data = SplitData(store.load_dataset(data_dir(wd.config, None), splits=[split]), split)
    original = embed.Encoder
    if key is not None:
        embed.Encoder = random_start_encoder(key)
    try:
        return pipeline.run(wd, data, log=lambda *_: None).to_json()
    finally:
        embed.Encoder = original


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workdir", default=None)
    p.add_argument("--split", default="test")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    import jax
    import numpy as np

    workdir = Path(a.workdir) if a.workdir else None
    if workdir is None:
        from mambaplace_jax.data import synthetic

        tmp = Path(tempfile.mkdtemp())
        city, _ = synthetic.generate_dataset(tmp / "tiny", "tiny", 0, progress=False)
        workdir = train_tiny(tmp / "w", city)
    first = evaluate(workdir, a.split)
    random = [evaluate(workdir, a.split, jax.random.key(i)) for i in range(a.repeats)]
    keys = [("retrieval_recall", k) for k in first["retrieval_recall"]]
    if "localization_recall" in first:
        keys += [("localization_recall", k, e) for k in first["localization_recall"]
                 for e in first["localization_recall"][k]]

    def get(res, key):
        for part in key:
            res = res[part]
        return res

    rows = []
    for key in keys:
        xs = np.array([get(r, key) for r in random])
        rows.append({"metric": "/".join(key), "first": get(first, key),
                     "random_mean": float(xs.mean()), "random_std": float(xs.std(ddof=1)),
                     "random_min": float(xs.min()), "random_max": float(xs.max())})
        print(f"{rows[-1]['metric']:>28}: first {rows[-1]['first']:.4f}  random "
              f"{xs.mean():.4f} ± {xs.std(ddof=1):.4f} ({xs.min():.4f}-{xs.max():.4f})")
    if a.json:
        Path(a.json).write_text(json.dumps({"workdir": str(workdir), "split": a.split,
                                            "num_queries": first["num_queries"],
                                            "first": first, "random": random, "rows": rows},
                                           indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
