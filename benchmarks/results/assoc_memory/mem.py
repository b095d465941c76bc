"""XLA temporaries / outputs of the scan fwd+bwd at B=8, D=256, N=16: python benchmarks/results/assoc_memory/mem.py L [mode ...]"""
import sys, os
import jax, jax.numpy as jnp
sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", ".."))
from mambaplace_jax.nn import ssm
L = int(sys.argv[1]); modes = sys.argv[2:] or ["sequential", "associative"]
b, d, n = 8, 256, 16
k = jax.random.split(jax.random.key(0), 5)
x = jax.random.normal(k[0], (b, L, d))
delta = jax.nn.softplus(jax.random.normal(k[1], (b, L, d)) - 2.0)
A = -jnp.exp(jax.random.normal(k[2], (d, n)))
B = jax.random.normal(k[3], (b, L, n)); C = jax.random.normal(k[4], (b, L, n)); D = jnp.ones((d,))
for mode in modes:
    f = jax.grad(lambda *v: jnp.sum(ssm.selective_scan(*v, mode=mode)), argnums=tuple(range(6)))
    c = jax.jit(f).lower(x, delta, A, B, C, D).compile()
    m = c.memory_analysis()
    print(mode, L, "temp MiB %.1f out %.1f arg %.1f" % (m.temp_size_in_bytes/2**20, m.output_size_in_bytes/2**20, m.argument_size_in_bytes/2**20))
