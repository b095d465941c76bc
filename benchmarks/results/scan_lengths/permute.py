"""``ssm._permute_rows`` (a custom VJP whose gradient is the inverse permutation's gather) against
plain ``v[order]`` (autodiff's scatter-add), in the (64, 28, 256) masked scan's fwd+bwd with
``lengths`` over rows of 6-28 real steps; one process, alternated.

  GLIBC_TUNABLES=glibc.malloc.hugetlb=1 PYTHONPATH=. python benchmarks/results/scan_lengths/permute.py ROUNDS
"""
import statistics, sys, time

import jax, jax.numpy as jnp
import numpy as np

from benchmarks.train_step import loadavg
from mambaplace_jax.nn import ssm

B, L, D, N = 64, 28, 256, 16
k = jax.random.split(jax.random.PRNGKey(0), 5)
args = (jax.random.normal(k[0], (B, L, D)), jax.nn.softplus(jax.random.normal(k[1], (B, L, D))),
        -jnp.exp(jax.random.normal(k[2], (D, N))), jax.random.normal(k[3], (B, L, N)),
        jax.random.normal(k[4], (B, L, N)), jnp.ones((D,)))
lengths = np.random.default_rng(0).integers(6, L + 1, B)
mask, ln = jnp.asarray(np.arange(L)[None] < lengths[:, None]), jnp.asarray(lengths)
real = ssm._permute_rows
cases, grads = {}, {}
for name, permute in (("custom_vjp", real), ("plain gather", lambda v, order: v[order])):
    ssm._permute_rows = permute
    f = jax.jit(jax.grad(lambda *a: jnp.sum(ssm.selective_scan(
        *a, mode="sequential", mask=mask, lengths=ln) ** 2), argnums=tuple(range(6))))
    cases[name] = f.lower(*args).compile()
    grads[name] = cases[name](*args)
ssm._permute_rows = real
print("max |grad difference|", max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(*grads.values())))
times = {n: [] for n in cases}
for _ in range(int(sys.argv[1])):
    for n, f in cases.items():
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        times[n].append((time.perf_counter() - t0) * 1e3)
for n, t in times.items():
    print(f"{n}: fwd+bwd median {statistics.median(t):.2f} ms, min {min(t):.2f} ms")
print("load", loadavg())
