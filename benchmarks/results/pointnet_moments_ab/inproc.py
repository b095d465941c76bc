"""Moments variants compiled side by side in ONE process and timed alternately, round by round
(cross-process runs on these VMs are bimodal: run.log's ranking did not repeat). Each variant
is traced by a fresh function: jax.jit of the same function would reuse the first trace.
  PYTHONPATH=.:benchmarks/results/pointnet_moments_ab python \
      benchmarks/results/pointnet_moments_ab/inproc.py CELLS ROUNDS VARIANT...
"""
import statistics, sys, time

import jax, jax.numpy as jnp, numpy as np

import variants
from benchmarks.pointnet import setup
from benchmarks.train_step import loadavg
from mambaplace_jax.nn import pointnet

cells, rounds, names = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3:]
params, rest, args, train_features = setup(cells)
args += (jnp.asarray(pointnet.object_slots(np.asarray(args[2]))),)
features = lambda *a: train_features(*a, True)


cases = {"train_fwd": features, "train_fwd_bwd": jax.value_and_grad(features)}
print("load", loadavg(), "BLOCK_VALUES", pointnet.BLOCK_VALUES, flush=True)
for case, fn in cases.items():
    steps = {}
    for name in names:
        variants.apply(name, pointnet)
        steps[name] = jax.jit(lambda *a: fn(*a)).lower(params, rest, *args).compile()
        out = jax.block_until_ready(steps[name](params, rest, *args))
        print(case, name, "check", "%.6e" % sum(float(jnp.abs(x).sum()) for x in jax.tree.leaves(out)))
    variants.apply("base", pointnet)
    times = {n: [] for n in names}
    for _ in range(rounds):
        for name, step in steps.items():
            t = time.perf_counter(); jax.block_until_ready(step(params, rest, *args))
            times[name].append(time.perf_counter() - t)
    for name, ts in times.items():
        print(case, name, "min %.3f median %.3f" % (min(ts), statistics.median(ts)),
              ["%.2f" % t for t in ts], flush=True)
print("load", loadavg())
