"""The Mamba-1 scan's fwd+bwd at the coarse cell encoder's shape (B = 64, L = 28, D = 256,
N = 16, sequential), with a mask and ``lengths`` against the mask alone, in one process,
alternated: rows of 6-28 real steps (the synthetic city's cells), and every row full (what the
sorting and the counted loops cost when there is nothing to skip). One more case: ``lengths``
with the rows permuted by plain ``v[order]`` (autodiff's scatter-add in the backward) instead of
``ssm._permute_rows`` (the inverse gather).

  GLIBC_TUNABLES=glibc.malloc.hugetlb=1 PYTHONPATH=. python benchmarks/results/scan_lengths/scan.py ROUNDS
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
real, gather = ssm._permute_rows, lambda v, order: v[order]
cases, grads = {}, {}
for rows, lengths in (("6-28", np.random.default_rng(0).integers(6, L + 1, B)), ("full", np.full(B, L))):
    mask = jnp.asarray(np.arange(L)[None] < lengths[:, None])
    variants = [("mask", None, real), ("mask+lengths", jnp.asarray(lengths), real)]
    if rows == "6-28":
        variants.append(("mask+lengths, plain gather", jnp.asarray(lengths), gather))
    for name, ln, permute in variants:
        ssm._permute_rows = permute  # read while tracing
        f = jax.jit(jax.grad(lambda *a, m=mask, ln=ln: jnp.sum(ssm.selective_scan(
            *a, mode="sequential", mask=m, lengths=ln)), argnums=tuple(range(6))))
        cases[f"{rows} {name}"] = f.lower(*args).compile()
        grads[f"{rows} {name}"] = cases[f"{rows} {name}"](*args)
ssm._permute_rows = real
same = zip(grads["6-28 mask+lengths"], grads["6-28 mask+lengths, plain gather"])
print("6-28, the two permutations: max |grad difference|", max(float(jnp.max(jnp.abs(a - b))) for a, b in same))
times = {c: [] for c in cases}
for _ in range(int(sys.argv[1])):
    for c, f in cases.items():
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        times[c].append((time.perf_counter() - t0) * 1e3)
for c, t in times.items():
    print(f"{c}: fwd+bwd median {statistics.median(t):.2f} ms, min {min(t):.2f} ms")
print("load", loadavg())
