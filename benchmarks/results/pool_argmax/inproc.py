"""The max-pool keeping its arg-max for a checkpointed PointNet++ block's backward
(keep_argmax.patch, not kept) against main's pool, which keeps x and searches the arg-max again
in the backward, compiled side by side in ONE process and timed alternately, round by round.
Each variant is traced by a fresh function (jax.jit of the same function reuses its first trace).
Run it in a tree with the patch applied, beside main's pool as ``pool_before.py``:
  git worktree add /tmp/wt_argmax 8f1b192 && cd /tmp/wt_argmax
  cp mambaplace_jax/nn/pool.py benchmarks/results/pool_argmax/pool_before.py
  git apply /work/main/benchmarks/results/pool_argmax/keep_argmax.patch
  cp /work/main/benchmarks/results/pool_argmax/inproc.py benchmarks/results/pool_argmax/
  PYTHONPATH=. python benchmarks/results/pool_argmax/inproc.py CELLS ROUNDS
"""
import importlib.util, pathlib, statistics, sys, time

import jax, jax.numpy as jnp, numpy as np

from benchmarks.pointnet import setup
from benchmarks.train_step import loadavg
from mambaplace_jax.nn import pointnet

spec = importlib.util.spec_from_file_location("pool_before", pathlib.Path(__file__).with_name("pool_before.py"))
before = importlib.util.module_from_spec(spec)
spec.loader.exec_module(before)
VARIANTS = {"argmax": (pointnet.max_pool, pointnet._KEEP), "before": (before.max_pool, None)}

cells, rounds = int(sys.argv[1]), int(sys.argv[2])
params, rest, args, train_features = setup(cells)
args += (jnp.asarray(pointnet.object_slots(np.asarray(args[2]))),)
fn = jax.value_and_grad(lambda *a: train_features(*a, True))
print("load", loadavg(), "BLOCK_VALUES", pointnet.BLOCK_VALUES, flush=True)
steps, outs = {}, {}
for name, (pool, keep) in VARIANTS.items():
    pointnet.max_pool, pointnet._KEEP = pool, keep
    steps[name] = jax.jit(lambda *a: fn(*a)).lower(params, rest, *args).compile()
    mem = steps[name].memory_analysis()
    outs[name] = jax.block_until_ready(steps[name](params, rest, *args))
    print(name, "XLA temp MiB %.0f" % (mem.temp_size_in_bytes / 2**20), flush=True)
pointnet.max_pool, pointnet._KEEP = VARIANTS["argmax"]
diff = max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(*(jax.tree.leaves(o) for o in outs.values())))
print("largest |difference| of loss and gradients between the variants: %.3e" % diff)
times = {n: [] for n in steps}
for _ in range(rounds):
    for name, step in steps.items():
        t = time.perf_counter(); jax.block_until_ready(step(params, rest, *args))
        times[name].append(time.perf_counter() - t)
for name, ts in times.items():
    print("train_fwd_bwd", name, "min %.3f median %.3f" % (min(ts), statistics.median(ts)),
          ["%.2f" % t for t in ts], flush=True)
print("load", loadavg())
