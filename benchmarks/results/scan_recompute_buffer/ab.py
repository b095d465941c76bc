"""The selective scan's fwd+bwd under several ssm.py files, compiled in ONE process and timed
alternately round by round (cross-process runs on these VMs are bimodal), median of the rounds;
each round times max(3, 2000 / L) calls. The first file is the reference for the ratios and the
gradients' largest difference. ``--with-forward`` times each file's forward too and prints its
fwd+bwd / fwd ratio (the speed issue's target).

  PYTHONPATH=. python benchmarks/results/scan_recompute_buffer/ab.py [--with-forward] LENGTHS ROUNDS BATCH MODE D_INNER D_STATE SSM_PY...
  e.g. ... ab.py 16,256,1024 9 8 sequential 256 16 /tmp/ssm_head.py mambaplace_jax/nn/ssm.py
"""
import statistics, sys, time

import jax, jax.numpy as jnp

from benchmarks.scan_vs_attention import _build
from benchmarks.train_step import loadavg

with_forward = "--with-forward" in sys.argv
argv = [a for a in sys.argv[1:] if a != "--with-forward"]
lengths = [int(v) for v in argv[0].split(",")]
rounds, batch, mode, d_inner, d_state = int(argv[1]), int(argv[2]), argv[3], int(argv[4]), int(argv[5])
files = argv[6:]
passes = ("fwd", "fwd+bwd") if with_forward else ("fwd+bwd",)
print("load", loadavg(), flush=True)
for L in lengths:
    fns = {}
    for path in files:
        f, args = _build(mode + "_before", L, batch, d_inner, d_state, 8, path)  # *_before: loads `path`
        g = jax.grad(lambda *v, f=f: jnp.sum(f(*v)), argnums=tuple(range(len(args))))
        fns[path] = {p: jax.jit(f if p == "fwd" else g).lower(*args).compile() for p in passes}
    ref = jax.tree.leaves(fns[files[0]]["fwd+bwd"](*args))
    diffs = [max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(ref, jax.tree.leaves(fn["fwd+bwd"](*args))))
             for fn in fns.values()]
    times = {(k, p): [] for k in fns for p in passes}
    reps = max(3, 2000 // L)
    for _ in range(rounds):
        for k, fn in fns.items():
            for p in passes:
                jax.block_until_ready(fn[p](*args))
                t0 = time.perf_counter()
                for _ in range(reps):
                    jax.block_until_ready(fn[p](*args))
                times[k, p].append((time.perf_counter() - t0) / reps * 1e3)
    med = {kp: statistics.median(v) for kp, v in times.items()}
    first = med[files[0], "fwd+bwd"]
    cells = []
    for k, e in zip(fns, diffs):
        fb = med[k, "fwd+bwd"]
        fwd = f"fwd {med[k, 'fwd']:.3f}, fwd+bwd / fwd {fb / med[k, 'fwd']:.2f}x; " if with_forward else ""
        cells.append(f"{k} {fb:.3f} ({fb / first:.3f}; {fwd}{e:.0e})")
    print(f"{mode} L={L} B={batch} D={d_inner} N={d_state}, fwd+bwd ms median (ratio to the first; "
          f"{'fwd ms, ratio; ' if with_forward else ''}max |grad diff|):  " + "  ".join(cells), flush=True)
print("load", loadavg())
