import sys, time, statistics, jax, jax.numpy as jnp
from flax import nnx
from benchmarks.pointnet import batch
from mambaplace_jax.nn import pointnet
import variants
variants.apply(sys.argv[1], pointnet)
cells = int(sys.argv[2]) if len(sys.argv) > 2 else 16
xyz, rgb, mask = batch(cells)
model = pointnet.PointNet2(rngs=nnx.Rngs(0))
graphdef, params, rest = nnx.split(model, nnx.Param, ...)
args = [jnp.asarray(a) for a in (xyz, rgb, mask)]
slots = jnp.asarray(pointnet.object_slots(mask))
def features(params, rest, xyz, rgb, mask, slots):
    m = nnx.merge(graphdef, params, rest, copy=True)
    return m(xyz, rgb, object_mask=mask, train=True, slots=slots)["features2"].sum()
f = jax.jit(lambda p, r, *a: jax.value_and_grad(lambda p: features(p, r, *a))(p))
c = f.lower(params, rest, *args, slots).compile()
out = c(params, rest, *args, slots); jax.block_until_ready(out)
ts = []
for _ in range(3):
    t = time.perf_counter(); jax.block_until_ready(c(params, rest, *args, slots)); ts.append(time.perf_counter() - t)
g = jax.tree.leaves(out[1])
print(sys.argv[1], "median s %.3f" % statistics.median(ts), ["%.2f" % x for x in ts], "loss %.6f" % float(out[0]), "gsum %.6e" % sum(float(jnp.abs(x).sum()) for x in g))
