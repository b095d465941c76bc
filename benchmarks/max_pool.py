"""``nn.pool.max_pool`` (custom arg-max gradient) against the plain ``jnp.max`` it replaced.

    python benchmarks/max_pool.py [--json OUT]

Shapes: a PointNet++ neighbour pool (8 cells x 28 objects x 64 targets x 32 neighbours x 128
features, masked, the largest pooling of the network per 8 cells), a point pool
(64 x 28 x 64 points x 256 features) and the cell pool of the coarse models (64 x 28 x 128,
masked). Median of 5 jitted calls after a warm-up; forward, and forward + backward of sum(out * w).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from mambaplace_jax.nn.pool import max_pool


def plain(x, mask, axis):
    """The previous pooling: jnp.max with -inf at masked positions (its gradient splits ties)."""
    if mask is None:
        return jnp.max(x, axis=axis)
    m = jnp.expand_dims(mask, -1)
    out = jnp.max(jnp.where(m, x, -jnp.inf), axis=axis)
    return jnp.where(jnp.any(m, axis=axis), out, 0.0)


def timed(fn, *args, reps=5):
    jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t)
    return float(np.median(ts)) * 1e3


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--json", default=None)
    a = p.parse_args()
    key = jax.random.PRNGKey(0)
    cases = [("neighbour pool", (8, 28, 64, 32, 128), -2, True),
             ("point pool", (64, 28, 64, 256), -2, False),
             ("cell pool", (64, 28, 128), 1, True)]
    rows = []
    for name, shape, axis, masked in cases:
        x = jax.random.normal(key, shape)
        mask = (jax.random.uniform(key, shape[:-1]) < 0.8) if masked else None
        w = jax.random.normal(key, jnp.delete(jnp.array(shape), axis % len(shape)).tolist())
        for impl, pool in (("jnp.max", plain), ("max_pool", max_pool)):
            fwd = jax.jit(lambda x, m, pool=pool: pool(x, m, axis=axis))
            grad = jax.jit(jax.grad(lambda x, m, pool=pool: jnp.sum(pool(x, m, axis=axis) * w)))
            rows.append({"case": name, "shape": list(shape), "impl": impl,
                         "fwd_ms": timed(fwd, x, mask), "fwd_bwd_ms": timed(grad, x, mask)})
            print(f"{name:15s} {impl:9s} fwd {rows[-1]['fwd_ms']:9.2f} ms  "
                  f"fwd+bwd {rows[-1]['fwd_bwd_ms']:9.2f} ms", flush=True)
    meta = {"jax": jax.__version__, "cpu": platform.processor() or platform.machine(),
            "cores": os.cpu_count(), "loadavg": os.getloadavg()[0]}
    print(json.dumps(meta))
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"meta": meta, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
