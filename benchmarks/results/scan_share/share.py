"""How much of a `small` train step the Mamba-1 selective scans cost: the jitted step as it is,
against the same step with `selective_scan` replaced by a trivial function of the same inputs
(same shapes, no recurrence), both compiled in one process and timed alternately, 15 rounds.

  GLIBC_TUNABLES=glibc.malloc.hugetlb=1 PYTHONPATH=. python benchmarks/results/scan_share/share.py FAMILY STAGE
"""
import statistics, sys, time

import jax

from benchmarks.train_step import _setup, jax_train_inputs, loadavg
from mambaplace_jax.nn import mamba
from mambaplace_jax.train import loop, steps

family, stage = sys.argv[1], sys.argv[2]
config, tc, _, batch, _, model = _setup(family, stage, "small", None)
graphdef, tx, state, jb = jax_train_inputs(tc, batch, model, stage)
rng = jax.random.PRNGKey(0)
real, calls = mamba.selective_scan, []


def counting(x, delta, A, B, C, D, **kw):
    calls.append((x.shape, kw.get("mask") is not None))
    return real(x, delta, A, B, C, D, **kw)


def stand_in(x, delta, A, B, C, D, **kw):  # every input used, no recurrence
    return x * delta * (B.sum(-1, keepdims=True) + C.sum(-1, keepdims=True)) * A.sum() + D * x


compiled = {}
for name, scan in (("scans", counting), ("stand-in", stand_in)):
    mamba.selective_scan = scan
    step = jax.jit(steps.make_train_step(graphdef, tx, loop.make_stage(stage, config)))
    compiled[name] = step.lower(state, jb, rng).compile()
    jax.block_until_ready(compiled[name](state, jb, rng))
mamba.selective_scan = real
print("scan calls per step, (shape, masked):", calls)
times = {name: [] for name in compiled}
for _ in range(15):
    for name, step in compiled.items():
        t0 = time.perf_counter()
        jax.block_until_ready(step(state, jb, rng))
        times[name].append((time.perf_counter() - t0) * 1e3)
with_scans, without = (statistics.median(times[n]) for n in ("scans", "stand-in"))
print(f"{family} {stage} step ms median: with the scans {with_scans:.1f}, with the stand-in {without:.1f}; "
      f"the scans {with_scans - without:.1f} ms = {100 * (1 - without / with_scans):.0f} % of the step; load {loadavg()}")
