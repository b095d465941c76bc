"""The selective scan's fwd+bwd under several ssm.py files, compiled in ONE process and timed
alternately round by round (cross-process runs on these VMs are bimodal), median of the rounds;
each round times max(3, 2000 / L) calls. The first file is the reference for the ratios and the
gradients' largest difference.

  PYTHONPATH=. python benchmarks/results/scan_recompute_buffer/ab.py LENGTHS ROUNDS BATCH MODE D_INNER D_STATE SSM_PY...
  e.g. ... ab.py 16,256,1024 9 8 sequential 256 16 /tmp/ssm_head.py mambaplace_jax/nn/ssm.py
"""
import statistics, sys, time

import jax, jax.numpy as jnp

from benchmarks.scan_vs_attention import _build
from benchmarks.train_step import loadavg

lengths = [int(v) for v in sys.argv[1].split(",")]
rounds, batch, mode, d_inner, d_state = int(sys.argv[2]), int(sys.argv[3]), sys.argv[4], int(sys.argv[5]), int(sys.argv[6])
files = sys.argv[7:]
print("load", loadavg(), flush=True)
for L in lengths:
    grads = {}
    for path in files:
        f, args = _build(mode + "_before", L, batch, d_inner, d_state, 8, path)  # *_before: loads `path`
        g = jax.grad(lambda *v, f=f: jnp.sum(f(*v)), argnums=tuple(range(len(args))))
        grads[path] = jax.jit(g).lower(*args).compile()
    ref = jax.tree.leaves(grads[files[0]](*args))
    diffs = [max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(ref, jax.tree.leaves(g(*args)))) for g in grads.values()]
    times = {k: [] for k in grads}
    reps = max(3, 2000 // L)
    for _ in range(rounds):
        for k, g in grads.items():
            jax.block_until_ready(g(*args))
            t0 = time.perf_counter()
            for _ in range(reps):
                jax.block_until_ready(g(*args))
            times[k].append((time.perf_counter() - t0) / reps * 1e3)
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"{mode} L={L} B={batch} D={d_inner} N={d_state}, fwd+bwd ms median (ratio to the first; max |grad diff|):  "
          + "  ".join(f"{k} {m:.3f} ({m / med[files[0]]:.3f}; {e:.0e})" for (k, m), e in zip(med.items(), diffs)), flush=True)
print("load", loadavg())
