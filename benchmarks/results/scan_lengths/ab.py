"""The masked Mamba mixers' scans run to each row's last real token (``lengths``) or over every
slot, in the `small` train step: both compiled in one process and timed alternately.

  GLIBC_TUNABLES=glibc.malloc.hugetlb=1 PYTHONPATH=. python benchmarks/results/scan_lengths/ab.py FAMILY STAGE ROUNDS

The batch is `benchmarks.train_step`'s random one (cells hold 14-28 of 28 objects coarse, 8-16
of 16 fine). "every slot" compiles the step with the mixers passing no ``lengths``.
"""
import statistics, sys, time

import jax, jax.numpy as jnp
import numpy as np

from benchmarks.train_step import _setup, jax_train_inputs, loadavg
from mambaplace_jax.nn import mamba
from mambaplace_jax.train import loop, steps

family, stage, rounds = sys.argv[1], sys.argv[2], int(sys.argv[3])
config, tc, _, batch, _, model = _setup(family, stage, "small", None)
graphdef, tx, state, jb = jax_train_inputs(tc, batch, model, stage)
rng = jax.random.PRNGKey(0)
print("objects per cell:", np.bincount(batch["object_mask"].sum(1)).nonzero()[0].tolist(), "load", loadavg())

real = mamba._lengths
compiled, out = {}, {}
for name, lengths in (("lengths", real), ("every slot", lambda mask: None)):
    mamba._lengths = lengths
    step = jax.jit(steps.make_train_step(graphdef, tx, loop.make_stage(stage, config)))
    compiled[name] = step.lower(state, jb, rng).compile()
    out[name] = jax.block_until_ready(compiled[name](state, jb, rng))
mamba._lengths = real
(s1, m1), (s2, m2) = out.values()
diff = max(float(jnp.max(jnp.abs(a - b))) for a, b in zip(jax.tree.leaves(s1.params), jax.tree.leaves(s2.params)))
print(f"loss {float(m1['loss'])!r} vs {float(m2['loss'])!r}; largest parameter difference after the step {diff:.3g}")
times = {name: [] for name in compiled}
for _ in range(rounds):
    for name, step in compiled.items():
        t0 = time.perf_counter()
        jax.block_until_ready(step(state, jb, rng))
        times[name].append((time.perf_counter() - t0) * 1e3)
for name, t in times.items():
    print(f"{family} {stage} {name}: median {statistics.median(t):.1f} ms, min {min(t):.1f} ms")
a, b = (statistics.median(times[n]) for n in ("every slot", "lengths"))
print(f"every slot / lengths: {a / b:.3f}; load {loadavg()}")
