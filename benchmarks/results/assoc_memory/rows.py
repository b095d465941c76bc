"""Batch rows per block (ssm._BLOCK_BYTES) against XLA fwd+bwd MiB and time, at B=8, D=256, N=16.

    for L in 256 2048; do for r in 8 4 2 1; do python benchmarks/results/assoc_memory/rows.py $L associative $r; done; python benchmarks/results/assoc_memory/rows.py $L sequential 8; done
"""
import sys, time, statistics
import jax, jax.numpy as jnp
sys.path.insert(0, __import__("os").path.join(__import__("os").path.dirname(__file__), "..", "..", ".."))
from mambaplace_jax.nn import ssm
L = int(sys.argv[1]); mode = sys.argv[2]; rows = int(sys.argv[3])
ssm._BLOCK_BYTES = rows * 16 * 256 * 4
b, d, n = 8, 256, 16
k = jax.random.split(jax.random.key(0), 5)
x = jax.random.normal(k[0], (b, L, d))
delta = jax.nn.softplus(jax.random.normal(k[1], (b, L, d)) - 2.0)
A = -jnp.exp(jax.random.normal(k[2], (d, n)))
B = jax.random.normal(k[3], (b, L, n)); C = jax.random.normal(k[4], (b, L, n)); D = jnp.ones((d,))
args = (x, delta, A, B, C, D)
f = jax.grad(lambda *v: jnp.sum(ssm.selective_scan(*v, mode=mode)), argnums=tuple(range(6)))
c = jax.jit(f).lower(*args).compile()
m = c.memory_analysis()
jax.block_until_ready(c(*args))
ts = []
while len(ts) < 5 or (sum(ts) < 2 and len(ts) < 30):
    t = time.perf_counter(); jax.block_until_ready(c(*args)); ts.append(time.perf_counter() - t)
print(f"{mode} L={L} rows={rows} xla_MiB={(m.temp_size_in_bytes + m.output_size_in_bytes)/2**20:.1f} fwdbwd_ms={statistics.median(ts)*1e3:.2f}")
