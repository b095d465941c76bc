"""Where the selective scan's time goes: per-op times of its compiled forward + backward.

    python -m benchmarks.profile_scan [--impl sequential] [--before OLD_SSM_PY] [--length 256]
                                      [--batch 8] [--d-inner 256] [--d-state 16] [--top 25]
                                      [--hlo FILE] [--json OUT]

Builds the inputs and the impl as ``benchmarks/scan_vs_attention.py`` does (``--impl`` is one of
its impls, ``*_before`` with ``--before``), runs ``jax.grad(sum(f(...)))`` under
``jax.profiler.trace`` and sums the trace's events per op (fusion, dot, while loop), so that a
slow op can be found by name in the compiled HLO (``--hlo FILE`` writes it; each op's
``metadata op_name`` says which line of ``ssm.py`` it came from). Times are per call, summed over every step of the scan loops; a ``while`` row holds
the ops inside it. Timings under the profiler are ~10-20 % slower than unprofiled ones.
"""

from __future__ import annotations

import argparse
import collections
import glob
import gzip
import json
import tempfile

import jax
import jax.numpy as jnp

from benchmarks.scan_vs_attention import ALL_IMPLS, _build


def op_times(fn, args, calls: int = 5) -> dict[str, tuple[float, float]]:
    """{op name: (ms per call, launches per call)} from a profiler trace of ``calls`` calls."""
    jax.block_until_ready(fn(*args))
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d, create_perfetto_trace=True):
            for _ in range(calls):
                jax.block_until_ready(fn(*args))
        (path,) = glob.glob(f"{d}/**/*.trace.json.gz", recursive=True)
        with gzip.open(path) as f:
            events = json.load(f)["traceEvents"]
    total, count = collections.Counter(), collections.Counter()
    for e in events:
        # not ops: host Python frames ("$file:line"), jit dispatch, runtime spans ("A::B")
        name = e.get("name", "")
        runtime = name.startswith(("$", "Pjit")) or "::" in name
        if e.get("ph") == "X" and "dur" in e and not runtime:
            total[name] += e["dur"]
            count[name] += 1
    return {k: (total[k] / calls / 1e3, count[k] / calls) for k in total}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--impl", choices=ALL_IMPLS, default="sequential")
    p.add_argument("--before", default=None, help="an older ssm.py for the *_before impls")
    p.add_argument("--length", type=int, default=256)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--d-inner", type=int, default=256)
    p.add_argument("--d-state", type=int, default=16)
    p.add_argument("--heads", type=int, default=8, help="for --impl mha")
    p.add_argument("--top", type=int, default=25)
    p.add_argument("--hlo", default=None, help="write the compiled HLO text here")
    p.add_argument("--json", default=None, help="write {config, ops: [[name, ms, launches]]}")
    a = p.parse_args(argv)

    f, args = _build(a.impl, a.length, a.batch, a.d_inner, a.d_state, a.heads, a.before)
    grad = jax.jit(jax.grad(lambda *v: jnp.sum(f(*v)), argnums=tuple(range(len(args)))))
    if a.hlo:
        with open(a.hlo, "w") as out:
            out.write(grad.lower(*args).compile().as_text())
    ops = sorted(op_times(grad, args).items(), key=lambda kv: -kv[1][0])
    print(f"{a.impl} fwd+bwd, B={a.batch} L={a.length} D={a.d_inner} N={a.d_state}: "
          "ms per call, launches per call")
    for name, (ms, launches) in ops[: a.top]:
        print(f"{ms:9.3f} ms {launches:7g}  {name}")
    if a.json:
        with open(a.json, "w") as out:
            json.dump({"config": vars(a), "ops": [[k, ms, c] for k, (ms, c) in ops]}, out, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
