# PointNet++ train fwd (CELLS cells) and a 2048^2 matmul (best of 5) alternated in one process, N times:
# does the per-call time swing with the machine (the matmul) or on its own?
#   PYTHONPATH=. python benchmarks/results/machine_noise/bimodal.py CELLS N
import sys, time, jax, jax.numpy as jnp, numpy as np
from flax import nnx
from benchmarks.pointnet import batch
from mambaplace_jax.nn import pointnet
cells = int(sys.argv[1])
xyz, rgb, mask = batch(cells)
model = pointnet.PointNet2(rngs=nnx.Rngs(0))
graphdef, params, rest = nnx.split(model, nnx.Param, ...)
args = [jnp.asarray(a) for a in (xyz, rgb, mask)] + [jnp.asarray(pointnet.object_slots(mask))]
def features(params, rest, xyz, rgb, mask, slots):
    m = nnx.merge(graphdef, params, rest, copy=True)
    return m(xyz, rgb, object_mask=mask, train=True, slots=slots)["features2"].sum()
f = jax.jit(features).lower(params, rest, *args).compile()
a = jnp.ones((2048, 2048)); mm = jax.jit(lambda a: a @ a).lower(a).compile()
jax.block_until_ready(f(params, rest, *args)); jax.block_until_ready(mm(a))
for i in range(int(sys.argv[2])):
    t = time.perf_counter(); jax.block_until_ready(f(params, rest, *args)); t1 = time.perf_counter() - t
    ts = []
    for _ in range(5):
        t = time.perf_counter(); jax.block_until_ready(mm(a)); ts.append(time.perf_counter() - t)
    print("train_fwd %.3f s   matmul %.1f GFLOP/s" % (t1, 2 * 2048**3 / min(ts) / 1e9), flush=True)
