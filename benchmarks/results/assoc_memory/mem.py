"""XLA memory of the scan's fwd+bwd at B=8, D=256, N=16: ``jax.grad`` of ``sum(selective_scan)``
over all six inputs, built by ``benchmarks/scan_vs_attention.py``'s ``_build``.

    python benchmarks/results/assoc_memory/mem.py L [MODE ...]          # temporaries, outputs
    python benchmarks/results/assoc_memory/mem.py --rows R L MODE       # R batch rows per block,
                                                                        # temps + outputs and time
"""

import argparse
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from benchmarks.scan_vs_attention import _build  # noqa: E402
from mambaplace_jax.nn import ssm  # noqa: E402


def compiled(length: int, mode: str):
    fwd, args = _build(mode, length, batch=8, d_inner=256, d_state=16, heads=1)
    f = jax.grad(lambda *v: jnp.sum(fwd(*v)), argnums=tuple(range(len(args))))
    return jax.jit(f).lower(*args).compile(), args


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("length", type=int)
    p.add_argument("modes", nargs="*", default=["sequential", "associative"])
    p.add_argument("--rows", type=int, help="batch rows per block (ssm._BLOCK_BYTES); also time")
    a = p.parse_args()
    if a.rows:
        ssm._BLOCK_BYTES = a.rows * 16 * 256 * 4  # one row's (N, D) fp32 state
    for mode in a.modes:
        c, args = compiled(a.length, mode)
        m = c.memory_analysis()
        mib = lambda n: n / 2**20  # noqa: E731
        if not a.rows:
            print(f"{mode} {a.length} temp MiB {mib(m.temp_size_in_bytes):.1f} "
                  f"out {mib(m.output_size_in_bytes):.1f} arg {mib(m.argument_size_in_bytes):.1f}")
            continue
        jax.block_until_ready(c(*args))
        ts = []
        while len(ts) < 5 or (sum(ts) < 2 and len(ts) < 30):
            t = time.perf_counter()
            jax.block_until_ready(c(*args))
            ts.append(time.perf_counter() - t)
        print(f"{mode} L={a.length} rows={a.rows} "
              f"xla_MiB={mib(m.temp_size_in_bytes + m.output_size_in_bytes):.1f} "
              f"fwdbwd_ms={statistics.median(ts) * 1e3:.2f}")


if __name__ == "__main__":
    main()
