"""What exp costs in a Mamba-1 scan step on this backend: ``jnp.exp`` against ``ssm._exp_f32``.

    python -m benchmarks.exp_step [--batch 8 --length 256 --d-inner 256 --d-state 16] [--json OUT]

Times a jitted ``lax.scan`` of the step ``h = exp(dt_t A) h + b_t`` (state (B, N, D), the scan's
layout) with each exp, and with ``1 + v`` in its place (the step without exp: the floor), median
of 20 calls after a warm-up; and each exp's largest relative error against float64 ``numpy.exp``
over float32's range [-87.3, 88.37]. What ``ssm._decay`` chooses on CPU rests on these figures.
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.max_pool import timed
from benchmarks.train_step import loadavg, versions
from mambaplace_jax.nn import ssm

NO_EXP = "none (1 + v)"  # the step's floor: no exp, and no error to measure
EXPS = {"jnp.exp": jnp.exp, "ssm._exp_f32": ssm._exp_f32, NO_EXP: lambda v: 1 + v}


def step_ms(exp, dt, A, b, reps: int = 20) -> float:
    def step(h, xs):
        dt, b = xs
        h = exp(dt[:, None, :] * A) * h + b[:, None, :]
        return h, h[:, 0]

    f = jax.jit(lambda dt, b: jax.lax.scan(step, jnp.zeros((dt.shape[1],) + A.shape), (dt, b))[1])
    return timed(f, dt, b, reps=reps)


def max_rel_error(exp) -> float:
    v = np.linspace(ssm._EXP_LO, ssm._EXP_HI, 1_000_001, dtype=np.float32)
    got = np.asarray(jax.jit(exp)(jnp.asarray(v)), np.float64)
    return float(np.max(np.abs(got / np.exp(v.astype(np.float64)) - 1)))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--length", type=int, default=256)
    p.add_argument("--d-inner", type=int, default=256)
    p.add_argument("--d-state", type=int, default=16)
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)
    k = jax.random.split(jax.random.PRNGKey(0), 3)
    dt = jax.nn.softplus(jax.random.normal(k[0], (a.length, a.batch, a.d_inner)))
    A = -jnp.exp(jax.random.normal(k[1], (a.d_state, a.d_inner)))
    b = jax.random.normal(k[2], (a.length, a.batch, a.d_inner))
    rows, load = [], loadavg()
    for name, exp in EXPS.items():
        row = {"exp": name, "step_loop_ms": step_ms(exp, dt, A, b)}
        if name != NO_EXP:
            row["max_rel_error"] = max_rel_error(exp)
        rows.append(row)
        print(json.dumps(row), flush=True)
    out = {"config": vars(a), "backend": jax.default_backend(), "versions": versions(),
           "loadavg_before": load, "loadavg_after": loadavg(), "rows": rows}
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
