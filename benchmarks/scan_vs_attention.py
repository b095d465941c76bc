"""Selective scan (associative vs sequential) against multi-head attention of matching width.

For every (implementation, L) this measures, each in a fresh subprocess so that peak memory is per
configuration: jit compile time, median forward and forward+backward wall time, peak RSS growth
(``ru_maxrss`` after the runs minus the RSS before compiling) and XLA's own buffer estimate
(``compiled.memory_analysis()``: temporaries + outputs). A configuration whose XLA estimate exceeds
``--mem-limit-gb`` is compiled but not run.

Implementations (fp32):
  associative / sequential       ``mambaplace_jax.nn.ssm.selective_scan`` core only, inputs
                                 x, delta (B, L, D), A (D, N), B, C (B, L, N), D (D,)
  associative_ckpt / sequential_ckpt   the same with ``checkpoint=True``
  associative_before / sequential_before   the same from another copy of ``ssm.py`` given with
                                 ``--before PATH`` (``git show REV:mambaplace_jax/nn/ssm.py > PATH``),
                                 for before/after ratios measured in one run
  mha                            plain jnp causal MHA on (B, L, D): QKV projections, full
                                 (B, H, L, L) softmax, output projection; D = H * head_dim
Backward is ``jax.grad`` of ``sum(f(...))`` with respect to every input (weights included).

The scans also run at ``--long-lengths`` (default 4096 8192; attention's (B, H, L, L) scores would
need 16 GiB at 8192), the ``_before`` rows only up to 2048.

Usage:
  python -m benchmarks.scan_vs_attention --quick
  python -m benchmarks.scan_vs_attention --json benchmarks/results/scan_vs_attention.json \
      --plot benchmarks/results/scan_vs_attention.png
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time

IMPLS = ("associative", "sequential", "mha")
ALL_IMPLS = (
    "associative", "sequential", "associative_ckpt", "sequential_ckpt", "associative_before",
    "sequential_before", "mha",
)
LENGTHS = (8, 16, 32, 64, 128, 256, 512, 1024, 2048)
LONG_LENGTHS = (4096, 8192)  # scans only
BEFORE_MAX_L = 2048  # the autodiff-through-scan versions need ~4-13 GiB beyond this
QUICK_LENGTHS = (8, 64, 256)


# ----------------------------------------------------------------------------- worker


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _load_ssm(before: str | None):
    if before is None:
        from mambaplace_jax.nn import ssm

        return ssm
    import importlib.util

    spec = importlib.util.spec_from_file_location("ssm_before", before)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _build(impl: str, length: int, batch: int, d_inner: int, d_state: int, heads: int, before=None):
    """Returns (f, args) with f(*args) -> (B, L, D)."""
    import jax
    import jax.numpy as jnp

    keys = jax.random.split(jax.random.key(0), 8)
    x = jax.random.normal(keys[0], (batch, length, d_inner), jnp.float32)
    if impl == "mha":
        hd = d_inner // heads
        ws = [jax.random.normal(k, (d_inner, d_inner), jnp.float32) * d_inner**-0.5 for k in keys[1:5]]

        def mha(x, wq, wk, wv, wo):
            def heads_of(w):
                return (x @ w).reshape(batch, length, heads, hd).transpose(0, 2, 1, 3)

            q, k, v = heads_of(wq), heads_of(wk), heads_of(wv)
            s = jnp.einsum("bhqd,bhkd->bhqk", q, k) * hd**-0.5
            causal = jnp.tril(jnp.ones((length, length), bool))
            p = jax.nn.softmax(jnp.where(causal, s, -jnp.inf), axis=-1)
            o = jnp.einsum("bhqk,bhkd->bhqd", p, v).transpose(0, 2, 1, 3).reshape(batch, length, d_inner)
            return o @ wo

        return mha, (x, *ws)

    mode, _, variant = impl.partition("_")
    ckpt = variant == "ckpt"
    ssm = _load_ssm(before if variant == "before" else None)
    delta = jax.nn.softplus(jax.random.normal(keys[1], (batch, length, d_inner)) - 2.0)
    A = -jnp.exp(jax.random.normal(keys[2], (d_inner, d_state)))
    B = jax.random.normal(keys[3], (batch, length, d_state))
    C = jax.random.normal(keys[4], (batch, length, d_state))
    D = jnp.ones((d_inner,))

    def scan(*a):
        return ssm.selective_scan(*a, mode=mode, checkpoint=ckpt)

    return scan, (x, delta, A, B, C, D)


def _time(fn, args, min_runs: int = 3, max_runs: int = 30, budget_s: float = 2.0) -> float:
    import jax

    jax.block_until_ready(fn(*args))  # warm-up
    times = []
    while len(times) < min_runs or (len(times) < max_runs and sum(times) < budget_s):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def worker(impl: str, length: int, passname: str, a: argparse.Namespace) -> dict:
    """Measure one (impl, L, pass) in this process; pass is "fwd" or "fwdbwd"."""
    import jax
    import jax.numpy as jnp

    fwd, args = _build(impl, length, a.batch, a.d_inner, a.d_state, a.heads, a.before)
    f = fwd
    if passname == "fwdbwd":
        f = jax.grad(lambda *v: jnp.sum(fwd(*v)), argnums=tuple(range(len(args))))
    jax.block_until_ready(args)
    rss0 = _rss_mb()
    lowered = jax.jit(f).lower(*args)
    t0 = time.perf_counter()
    compiled = lowered.compile()
    out = {"compile_s": time.perf_counter() - t0}
    mem = compiled.memory_analysis()
    xla_mb = None
    if mem is not None:
        xla_mb = (mem.temp_size_in_bytes + mem.output_size_in_bytes) / 2**20
    out["xla_mb"] = xla_mb
    if xla_mb is not None and xla_mb > a.mem_limit_gb * 1024:
        out["skipped"] = f"XLA estimate {xla_mb / 1024:.1f} GiB > {a.mem_limit_gb} GiB"
        return out
    out["ms"] = _time(compiled, args)
    out["peak_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 - rss0
    return out


# ----------------------------------------------------------------------------- driver


def _run_config(impl: str, length: int, passname: str, a: argparse.Namespace) -> dict:
    cmd = [sys.executable, "-m", "benchmarks.scan_vs_attention", "--worker", impl, str(length), passname]
    cmd += ["--batch", str(a.batch), "--d-inner", str(a.d_inner), "--d-state", str(a.d_state)]
    cmd += ["--heads", str(a.heads), "--mem-limit-gb", str(a.mem_limit_gb)]
    if a.before:
        cmd += ["--before", a.before]
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}  # one host device
    env.setdefault("JAX_PLATFORMS", "cpu")
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=a.timeout_s, env=env, check=False)
    except subprocess.TimeoutExpired:
        return {"skipped": f"timeout {a.timeout_s}s"}
    if proc.returncode != 0:
        err = [ln for ln in proc.stderr.strip().splitlines() if ln.strip() and "JAX_TRACEBACK" not in ln]
        return {"skipped": f"failed rc={proc.returncode}: {err[-1][:200] if err else ''}"}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def sweep(a: argparse.Namespace) -> list[dict]:
    records = []
    for length in a.lengths:
        for impl in a.impls:
            long_mha = impl == "mha" and length in a.long_lengths
            if long_mha or (impl.endswith("_before") and length > BEFORE_MAX_L):
                continue
            rec = {"impl": impl, "L": length, "batch": a.batch, "d_inner": a.d_inner, "d_state": a.d_state}
            rec["load1"] = os.getloadavg()[0]  # other work on the machine skews timings
            fwd = _run_config(impl, length, "fwd", a)
            bwd = _run_config(impl, length, "fwdbwd", a)
            rec.update(
                fwd_ms=fwd.get("ms"),
                fwdbwd_ms=bwd.get("ms"),
                compile_s=fwd.get("compile_s"),
                compile_fwdbwd_s=bwd.get("compile_s"),
                peak_mb=max((v for v in (fwd.get("peak_mb"), bwd.get("peak_mb")) if v is not None), default=None),
                peak_fwd_mb=fwd.get("peak_mb"),
                xla_fwd_mb=fwd.get("xla_mb"),
                xla_fwdbwd_mb=bwd.get("xla_mb"),
            )
            skipped = {p: r["skipped"] for p, r in (("fwd", fwd), ("fwdbwd", bwd)) if "skipped" in r}
            if skipped:
                rec["skipped"] = skipped
            records.append(rec)
            print(_row(rec), flush=True)
    return records


def _fmt(v, spec):
    return "—" if v is None else format(v, spec)


COLUMNS = (
    ("L", "L", "d"),
    ("impl", "impl", "s"),
    ("fwd ms", "fwd_ms", ".2f"),
    ("fwd+bwd ms", "fwdbwd_ms", ".2f"),
    ("compile fwd s", "compile_s", ".2f"),
    ("compile fwd+bwd s", "compile_fwdbwd_s", ".2f"),
    ("peak RSS Δ MiB", "peak_mb", ".0f"),
    ("XLA fwd MiB", "xla_fwd_mb", ".0f"),
    ("XLA fwd+bwd MiB", "xla_fwdbwd_mb", ".0f"),
    ("load", "load1", ".1f"),
)


def _row(rec: dict) -> str:
    cells = [_fmt(rec.get(key), spec) for _, key, spec in COLUMNS]
    if "skipped" in rec:
        cells.append("; ".join(f"{k}: {v}" for k, v in rec["skipped"].items()))
    return "| " + " | ".join(cells) + " |"


def markdown_table(records: list[dict]) -> str:
    head = [name for name, _, _ in COLUMNS]
    if any("skipped" in r for r in records):
        head.append("note")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    return "\n".join(lines + [_row(r) for r in records])


def plot(records: list[dict], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = (
        ("fwd_ms", "forward (ms)"),
        ("fwdbwd_ms", "forward+backward (ms)"),
        ("compile_fwdbwd_s", "compile fwd+bwd (s)"),
        ("xla_fwdbwd_mb", "XLA buffers fwd+bwd (MiB)"),
    )
    fig, axes = plt.subplots(2, 2, figsize=(11, 8))
    for ax, (key, title) in zip(axes.flat, panels, strict=True):
        for impl in dict.fromkeys(r["impl"] for r in records):
            pts = [(r["L"], r[key]) for r in records if r["impl"] == impl and r.get(key) is not None]
            if pts:
                ax.plot(*zip(*pts, strict=True), marker="o", label=impl)
        ax.set(xscale="log", yscale="log", xlabel="L", title=title)
        ax.grid(True, which="both", alpha=0.3)
    axes.flat[0].legend()
    r0 = records[0]
    fig.suptitle(f"selective scan vs MHA, B={r0['batch']}, D={r0['d_inner']}, N={r0['d_state']}, fp32 CPU")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _versions() -> dict:
    import jax
    import jaxlib

    return {
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "cpus": os.cpu_count(),
        "machine": platform.machine(),
        "backend": jax.default_backend(),
    }


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help=f"L in {QUICK_LENGTHS} only")
    p.add_argument("--lengths", type=int, nargs="+", default=None)
    p.add_argument("--long-lengths", type=int, nargs="*", default=None,
                   help=f"scan-only lengths added to the sweep (default {LONG_LENGTHS}; none with --quick)")
    p.add_argument("--before", default=None, help="an older ssm.py for the *_before impls")
    p.add_argument("--impls", nargs="+", choices=ALL_IMPLS, default=None, help=f"default {IMPLS}")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--d-inner", type=int, default=256)
    p.add_argument("--d-state", type=int, default=16)
    p.add_argument("--heads", type=int, default=8)
    p.add_argument("--mem-limit-gb", type=float, default=8.0)
    p.add_argument("--timeout-s", type=float, default=300.0)
    p.add_argument("--json", default=None, help="write the records here")
    p.add_argument("--plot", default=None, help="write a PNG here")
    p.add_argument("--worker", nargs=3, metavar=("IMPL", "L", "PASS"), help=argparse.SUPPRESS)
    a = p.parse_args(argv)

    if a.worker:
        impl, length, passname = a.worker
        print(json.dumps(worker(impl, int(length), passname, a)))
        return

    if a.long_lengths is None:
        a.long_lengths = () if (a.quick or a.lengths) else LONG_LENGTHS
    a.lengths = list(a.lengths or (QUICK_LENGTHS if a.quick else LENGTHS)) + list(a.long_lengths)
    a.impls = a.impls or IMPLS + (("associative_before", "sequential_before") if a.before else ())
    if any(i.endswith("_before") for i in a.impls) and not a.before:
        p.error("the *_before impls need --before PATH")
    print(json.dumps(_versions()))
    print(f"loadavg before: {open('/proc/loadavg').read().strip()}")
    print(markdown_table([]))
    t0 = time.perf_counter()
    records = sweep(a)
    print(f"\nsweep took {time.perf_counter() - t0:.0f} s")
    print(f"loadavg after: {open('/proc/loadavg').read().strip()}\n")
    print(markdown_table(records))
    if a.json:
        os.makedirs(os.path.dirname(a.json) or ".", exist_ok=True)
        with open(a.json, "w") as f:
            json.dump(records, f, indent=1)
    if a.plot:
        os.makedirs(os.path.dirname(a.plot) or ".", exist_ok=True)
        plot(records, a.plot)


if __name__ == "__main__":
    main()
