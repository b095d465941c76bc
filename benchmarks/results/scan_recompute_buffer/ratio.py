"""The selective scan's forward and fwd+bwd for two ssm.py files (before, after), compiled in ONE
process and timed alternately, round by round: the fwd+bwd / fwd ratio of the speed issue, less
noisy than one subprocess per cell. Median of the rounds; each round times max(3, 2000 / L) calls.

  PYTHONPATH=. python benchmarks/results/scan_recompute_buffer/ratio.py LENGTHS ROUNDS BEFORE_SSM_PY AFTER_SSM_PY
  (B = 8, D = 256, N = 16, sequential: the issue's benchmark sizes)
"""
import statistics, sys, time

import jax, jax.numpy as jnp

from benchmarks.scan_vs_attention import _build
from benchmarks.train_step import loadavg

lengths, rounds, files = [int(v) for v in sys.argv[1].split(",")], int(sys.argv[2]), sys.argv[3:5]
print("load", loadavg(), flush=True)
for L in lengths:
    fns = {}
    for path in files:
        f, args = _build("sequential_before", L, 8, 256, 16, 8, path)  # *_before: loads `path`
        g = jax.grad(lambda *v, f=f: jnp.sum(f(*v)), argnums=tuple(range(len(args))))
        fns[path] = (jax.jit(f).lower(*args).compile(), jax.jit(g).lower(*args).compile())
    t = {(k, p): [] for k in fns for p in (0, 1)}
    reps = max(3, 2000 // L)
    for _ in range(rounds):
        for k, pair in fns.items():
            for p, fn in enumerate(pair):
                jax.block_until_ready(fn(*args))
                t0 = time.perf_counter()
                for _ in range(reps):
                    jax.block_until_ready(fn(*args))
                t[k, p].append((time.perf_counter() - t0) / reps * 1e3)
    m = {kp: statistics.median(v) for kp, v in t.items()}
    print(f"L={L}  " + "  |  ".join(f"{k}: fwd {m[k, 0]:.3f} ms, fwd+bwd {m[k, 1]:.3f} ms, ratio {m[k, 1] / m[k, 0]:.2f}x"
                                    for k in fns), flush=True)
print("load", loadavg())
