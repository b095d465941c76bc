# PointNet++ train fwd (CELLS cells) and a 2048^2 matmul (best of 5) alternated in one process, N times:
# does the per-call time swing with the machine (the matmul) or on its own?
#   PYTHONPATH=. python benchmarks/results/machine_noise/bimodal.py CELLS N
import sys, time, jax, jax.numpy as jnp, numpy as np
from benchmarks.pointnet import setup
from mambaplace_jax.nn import pointnet
params, rest, args, train_features = setup(int(sys.argv[1]))
args += (jnp.asarray(pointnet.object_slots(np.asarray(args[2]))),)
features = lambda *a: train_features(*a, True)
f = jax.jit(features).lower(params, rest, *args).compile()
a = jnp.ones((2048, 2048)); mm = jax.jit(lambda a: a @ a).lower(a).compile()
jax.block_until_ready(f(params, rest, *args)); jax.block_until_ready(mm(a))
for i in range(int(sys.argv[2])):
    t = time.perf_counter(); jax.block_until_ready(f(params, rest, *args)); t1 = time.perf_counter() - t
    ts = []
    for _ in range(5):
        t = time.perf_counter(); jax.block_until_ready(mm(a)); ts.append(time.perf_counter() - t)
    print("train_fwd %.3f s   matmul %.1f GFLOP/s" % (t1, 2 * 2048**3 / min(ts) / 1e9), flush=True)
