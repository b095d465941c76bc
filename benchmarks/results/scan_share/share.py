"""How much of a `small` train step the Mamba-1 selective scans cost: the jitted step as it is,
against the same step with `selective_scan` replaced by a trivial function of the same inputs
(same shapes, no recurrence), both compiled in one process and timed alternately, 15 rounds.

  GLIBC_TUNABLES=glibc.malloc.hugetlb=1 PYTHONPATH=. python benchmarks/results/scan_share/share.py FAMILY STAGE
"""
import sys, time, jax, jax.numpy as jnp, numpy as np
sys.path.insert(0, '.')
from benchmarks.train_step import _setup
from mambaplace_jax.models import split_model
from mambaplace_jax.train import loop, steps
from mambaplace_jax.nn import mamba
family, stage = sys.argv[1], sys.argv[2]
config, tc, cfg, batch, tmod, model = _setup(family, stage, 'small', None)
graphdef, params, rest = split_model(model)
tx = loop.make_tx(stage, tc, params, 1000)
state = steps.TrainState.create(params, rest, tx)
jb = {k: jnp.asarray(v) for k, v in batch.items()}
rng = jax.random.PRNGKey(0)
calls = []
real = mamba.selective_scan
def counting(x, delta, A, B, C, D, **kw):
    calls.append((x.shape, kw.get('mode'), kw.get('mask') is not None))
    return real(x, delta, A, B, C, D, **kw)
def fake(x, delta, A, B, C, D, **kw):  # same inputs used, trivial math
    return x * delta * (B.sum(-1, keepdims=True) + C.sum(-1, keepdims=True)) * A.sum() + D * x
mk = lambda: jax.jit(steps.make_train_step(graphdef, tx, loop.make_stage(stage, config))).lower(state, jb, rng).compile()
mamba.selective_scan = counting; c_real = mk()
print('scan calls per step (fwd trace):', calls)
mamba.selective_scan = fake; c_fake = mk()
mamba.selective_scan = real
out = {'real': [], 'fake': []}
for f in (c_real, c_fake): jax.block_until_ready(f(state, jb, rng))
for _ in range(15):
    for k, f in (('real', c_real), ('fake', c_fake)):
        t0 = time.perf_counter(); jax.block_until_ready(f(state, jb, rng)); out[k].append(time.perf_counter() - t0)
from benchmarks.train_step import loadavg
med = {k: float(np.median(v)) * 1e3 for k, v in out.items()}
print(family, stage, 'step ms median: with the scans %.1f, with the stand-in %.1f; the scans %.1f ms = %.0f %% of the step; load %s'
      % (med['real'], med['fake'], med['real'] - med['fake'], 100 * (1 - med['fake'] / med['real']), loadavg()))
