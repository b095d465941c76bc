"""The Mamba-1 scan's fwd+bwd at the coarse cell encoder's shape (B = 64, L = 28, D = 256,
N = 16, sequential), with a mask and ``lengths`` against the mask alone, in one process,
alternated: rows of 6-28 real steps (the synthetic city's cells), and every row full (what the
sorting and the counted loops cost when there is nothing to skip).

  PYTHONPATH=. python benchmarks/results/scan_lengths/scan.py ROUNDS
"""
import statistics, sys, time

import jax, jax.numpy as jnp
import numpy as np

from benchmarks.train_step import loadavg
from mambaplace_jax.nn.ssm import selective_scan

B, L, D, N = 64, 28, 256, 16
k = jax.random.split(jax.random.PRNGKey(0), 5)
args = (jax.random.normal(k[0], (B, L, D)), jax.nn.softplus(jax.random.normal(k[1], (B, L, D))),
        -jnp.exp(jax.random.normal(k[2], (D, N))), jax.random.normal(k[3], (B, L, N)),
        jax.random.normal(k[4], (B, L, N)), jnp.ones((D,)))
cases = {}
for rows, lengths in (("6-28", np.random.default_rng(0).integers(6, L + 1, B)), ("full", np.full(B, L))):
    mask = jnp.asarray(np.arange(L)[None] < lengths[:, None])
    for name, ln in (("mask", None), ("mask+lengths", jnp.asarray(lengths))):
        f = jax.jit(jax.grad(lambda *a, m=mask, ln=ln: jnp.sum(selective_scan(
            *a, mode="sequential", mask=m, lengths=ln)), argnums=tuple(range(6))))
        cases[f"{rows} {name}"] = (f.lower(*args).compile(), args)
times = {c: [] for c in cases}
for _ in range(int(sys.argv[1])):
    for c, (f, a) in cases.items():
        t0 = time.perf_counter()
        jax.block_until_ready(f(*a))
        times[c].append((time.perf_counter() - t0) * 1e3)
for c, t in times.items():
    print(f"{c}: fwd+bwd median {statistics.median(t):.2f} ms, min {min(t):.2f} ms")
print("load", loadavg())
