"""One training step, JAX vs PyTorch, per model family, stage and size, measured in one run.

For each (family, stage, size) the same random batch (``torch_models.random_batch``: right-padded
cells of 14-28 / 8-16 objects, 2..T valid tokens per hint; ``paper`` takes T5-large-width (1024)
Gaussian "cached T5" features and PointNet++ class features, no T5 weights) and the same initial
weights (the torch model's state dict loaded into ours through ``convert.load_torch_state``, strict)
are trained with:

  jax            ``train.steps.make_train_step`` with the loop's optimizer (``train.loop.make_tx``:
                 Adam + the stage's schedule), ``jax.jit(..., donate_argnums=0)`` as the loop does
  torch_eager    ``benchmarks.torch_models.torch_model`` (the same math, parity-tested in
                 tests/test_models_parity.py), ``torch.optim.Adam`` at the stage's learning rate:
                 zero_grad, forward + loss, backward, step
  torch_compile  the same with ``torch.compile`` on forward + loss (inductor; backward through
                 AOTAutograd), its own row; skipped with a note when it fails or runs past its time box

Both sides run the model in train mode (dropout 0.1, train-mode BatchNorm, random FPS starts).
Columns: median step time over the timed steps (after one warm-up step), samples/s, compile_s (jax:
``lower().compile()``; torch: the first step), gflops_per_step from XLA's cost analysis of the
compiled JAX step (the same math; used for the torch rows too), gflop_per_s and pct_of_matmul_peak
against the faster of XLA's and torch's 4096x4096 fp32 matmul measured at the start of the run.
XLA's cost analysis counts a while-loop body once, so the FPS and scan loops are under-counted
(they are a small part of the FLOPs).

Every (family, stage, size) runs in its own subprocess with a time box (``--row-timeout``;
torch_compile in a second one), so one slow row cannot take the run with it. The 1-minute load
average is recorded before and after the run and in each row.

Usage:
  python -m benchmarks.train_step --quick --json benchmarks/results/train_step.json
  python -m benchmarks.train_step --size paper --family text2loc --stage coarse --paper-batch 8
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time

FAMILIES = ("mambaplace", "mambaplace_release", "text2loc")
STAGES = ("coarse", "fine")
SIZES = ("small", "paper")
IMPLS = ("jax", "torch_eager", "torch_compile")
VOCAB = 1000  # word-embedding rows (the synthetic city's vocabulary is a few hundred words)
QUICK_PAPER = ("mambaplace", "coarse")  # the paper-size row of --quick: the published model
ROW_KEYS = ("family", "stage", "size", "impl", "step_ms", "samples_per_s", "compile_s",
            "gflops_per_step", "gflop_per_s", "pct_of_matmul_peak")


def loadavg() -> str:
    try:
        with open("/proc/loadavg") as f:
            return f.read().strip()
    except OSError:
        return ""


def versions() -> dict:
    import jax
    import torch

    return {"python": platform.python_version(), "jax": jax.__version__, "torch": torch.__version__,
            "backend": jax.default_backend(), "devices": [str(d) for d in jax.devices()],
            "torch_threads": torch.get_num_threads(), "cpu_count": os.cpu_count(),
            "machine": platform.machine()}


# ----------------------------------------------------------------------------- peak


def matmul_peak(n: int, reps: int = 3) -> dict:
    """GFLOP/s of an n x n fp32 matmul, XLA (jitted) and torch, median of `reps`."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    import torch

    flop = 2.0 * n**3
    a = np.random.default_rng(0).normal(size=(n, n)).astype(np.float32)
    ja = jnp.asarray(a)
    f = jax.jit(lambda x, y: x @ y)
    f(ja, ja).block_until_ready()
    tj = []
    for _ in range(reps):
        t0 = time.perf_counter()
        f(ja, ja).block_until_ready()
        tj.append(time.perf_counter() - t0)
    dev = "cuda" if torch.cuda.is_available() else "cpu"
    ta_ = torch.from_numpy(a).to(dev)
    torch.mm(ta_, ta_)
    tt = []
    for _ in range(reps):
        t0 = time.perf_counter()
        torch.mm(ta_, ta_)
        if dev == "cuda":
            torch.cuda.synchronize()
        tt.append(time.perf_counter() - t0)
    xla, tor = flop / statistics.median(tj) / 1e9, flop / statistics.median(tt) / 1e9
    return {"n": n, "xla_gflop_per_s": xla, "torch_gflop_per_s": tor, "peak_gflop_per_s": max(xla, tor)}


# ----------------------------------------------------------------------------- worker


def _setup(family, stage, size, batch_size, freeze=False):
    """Config, the random batch, and the same initial weights on both sides. The JAX batch gets
    what the training loop adds on the host: ``object_slots`` (PointNet++ skips padding) or, with
    ``freeze`` and a PointNet++ (coarse), ``object_pointnet`` — random stand-ins for the cached
    frozen features (``train.pointnet_freeze``)."""
    import dataclasses

    from flax import nnx

    from benchmarks import torch_models as tm
    from mambaplace_jax.config import base_config
    from mambaplace_jax.convert import load_torch_state
    from mambaplace_jax.models import ModelConfig, build_model, conversion_kwargs
    from mambaplace_jax.models.object_encoder import slots_transform
    import numpy as np
    import torch

    config = base_config(family, size)
    tc = getattr(config.train, stage)
    cfg = ModelConfig.from_config(config.model, vocab_size=VOCAB)
    bs = batch_size or tc.batch_size
    batch = tm.random_batch(cfg, stage, bs, num_points=config.data.num_points,
                            token_len=config.data.token_len, t5_len=config.model.text.t5_max_len, seed=0)
    torch.manual_seed(0)
    tmod = tm.torch_model(cfg, stage)
    if freeze and not cfg.class_embed and stage == "coarse":
        cfg = dataclasses.replace(cfg, pointnet_frozen=True)
        feats = np.random.default_rng(1).normal(size=batch["object_mask"].shape + (256,))
        batch["object_pointnet"] = (np.maximum(feats, 0) * batch["object_mask"][..., None]).astype(np.float32)
    elif add_slots := slots_transform(cfg, stage):
        batch = add_slots(batch)
    model = build_model(cfg, stage, rngs=nnx.Rngs(0))
    load_torch_state(model, tm.state_dict_numpy(tmod), **conversion_kwargs(cfg, stage))
    return config, tc, cfg, batch, tmod, model


def _timed(step, n_min, n_max, budget_s, sync):
    times = []
    while len(times) < n_min or (len(times) < n_max and sum(times) < budget_s):
        t0 = time.perf_counter()
        sync(step())
        times.append(time.perf_counter() - t0)
    return times


def jax_train_inputs(tc, batch, model, stage):
    """``(graphdef, tx, state, batch on the device)`` for ``steps.make_train_step``: the model
    split once, the training loop's optimizer (``loop.make_tx``)."""
    import jax.numpy as jnp

    from mambaplace_jax.models import split_model
    from mambaplace_jax.train import loop, steps

    graphdef, params, rest = split_model(model)
    frozen = model.object_encoder.cfg.pointnet_frozen
    tx = loop.make_tx(stage, tc, params, 1000, freeze_pointnet=frozen)
    state = steps.TrainState.create(params, rest, tx)
    return graphdef, tx, state, {k: jnp.asarray(v) for k, v in batch.items()}


def run_jax(config, tc, batch, model, stage, a):
    import jax

    from mambaplace_jax.nn import pointnet
    from mambaplace_jax.train import loop, steps

    graphdef, tx, state, jb = jax_train_inputs(tc, batch, model, stage)
    rng = jax.random.PRNGKey(0)
    fn = jax.jit(steps.make_train_step(graphdef, tx, loop.make_stage(stage, config)), donate_argnums=0)
    t0 = time.perf_counter()
    compiled = fn.lower(state, jb, rng).compile()
    compile_s = time.perf_counter() - t0
    # XLA counts a loop body once: count FLOPs on a trace whose PointNet++ takes every object in
    # one block (a single iteration; the FPS loop stays under-counted, a small part).
    blocks, pointnet.BLOCK_VALUES = pointnet.BLOCK_VALUES, None
    try:  # a fresh jit: the setting is read while tracing, and fn's trace is cached
        one_block = jax.jit(steps.make_train_step(graphdef, tx, loop.make_stage(stage, config)))
        cost = one_block.lower(state, jb, rng).cost_analysis()
    finally:
        pointnet.BLOCK_VALUES = blocks
    if isinstance(cost, (list, tuple)):
        cost = cost[0] if cost else {}
    flops = float((cost or {}).get("flops", float("nan")))
    box = {"state": state}

    def step():
        box["state"], metrics = compiled(box["state"], jb, rng)
        return metrics["loss"]

    loss0 = float(step())  # warm-up
    times = _timed(step, a.min_steps, a.max_steps, a.budget_s, lambda x: x.block_until_ready())
    return {"compile_s": compile_s, "times": times, "gflops_per_step": flops / 1e9, "first_loss": loss0,
            "device": str(jax.devices()[0])}


def run_torch(config, tc, batch, tmod, stage, a, compiled: bool):
    import torch

    from benchmarks import torch_models as tm

    dev = "cuda" if torch.cuda.is_available() else "cpu"
    tmod = tmod.to(dev).train()
    tb = {k: v.to(dev) for k, v in tm.to_torch_batch(batch).items()}
    opt = torch.optim.Adam(tmod.parameters(), lr=tc.learning_rate)

    def loss_fn(tb):
        if stage == "coarse":
            text, cells = tmod(tb)
            return tm.coarse_loss(text, cells, tb["valid"], config.train.coarse.temperature)
        return tm.fine_loss(tmod(tb), tb["pose_xy"], tb["valid"], config.train.fine.offset_weight)

    fwd = torch.compile(loss_fn) if compiled else loss_fn

    def step():
        opt.zero_grad(set_to_none=True)
        loss = fwd(tb)
        loss.backward()
        opt.step()
        return loss

    def sync(loss):
        if dev == "cuda":
            torch.cuda.synchronize()
        return loss

    t0 = time.perf_counter()
    loss0 = float(sync(step()))  # warm-up (compiles with torch.compile)
    first_s = time.perf_counter() - t0
    times = _timed(step, a.min_steps, a.max_steps, a.budget_s, sync)
    return {"compile_s": first_s, "times": times, "first_loss": loss0, "device": dev}


def worker(family, stage, size, group, a) -> None:
    """Prints one JSON line per finished impl (so a time-out keeps the finished ones)."""
    import torch

    torch.set_num_threads(a.torch_threads or torch.get_num_threads())
    config, tc, cfg, batch, tmod, model = _setup(family, stage, size, a.batch_size,
                                                 freeze=a.pointnet_freeze)
    bs = int(batch["valid"].shape[0])
    pointnet = ("none" if cfg.class_embed else
                "frozen, cached features" if "object_pointnet" in batch else "trained")
    base = {"family": family, "stage": stage, "size": size, "batch": bs,
            "num_points": int(batch["xyz"].shape[2]), "pointnet": pointnet,
            "text": cfg.text.backbone, "word_dim": cfg.text.word_dim}
    impls = ["jax", "torch_eager"] if group == "main" else ["torch_compile"]
    if "object_pointnet" in batch:
        impls = ["jax"] if group == "main" else []  # the torch side has no frozen-cache path
    for impl in impls:
        t0 = time.perf_counter()
        if impl == "jax":
            r = run_jax(config, tc, batch, model, stage, a)
        else:
            r = run_torch(config, tc, batch, tmod, stage, a, compiled=impl == "torch_compile")
        r.update(base, impl=impl, wall_s=time.perf_counter() - t0, loadavg=loadavg())
        print(json.dumps(r), flush=True)


# ----------------------------------------------------------------------------- driver


def _run_row(family, stage, size, group, a, timeout):
    cmd = [sys.executable, "-m", "benchmarks.train_step", "--worker", family, stage, size, group,
           "--min-steps", str(a.min_steps), "--max-steps", str(a.max_steps), "--budget-s", str(a.budget_s),
           "--torch-threads", str(a.torch_threads)] + (["--pointnet-freeze"] if a.pointnet_freeze else [])
    if a.batch_size:
        cmd += ["--batch-size", str(a.batch_size)]
    out, note = "", ""
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
        out = p.stdout
        if p.returncode:
            note = "failed: " + (p.stderr.strip().splitlines() or ["?"])[-1][:300]
    except subprocess.TimeoutExpired as e:
        out = e.stdout.decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
        note = f"timed out after {timeout:.0f} s"
    recs = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    return recs, note


def finish(rec: dict, peak: float, flops_by_key: dict) -> dict:
    times = rec.pop("times", None)
    if times:
        rec["step_ms"] = 1e3 * statistics.median(times)
        rec["steps_timed"] = len(times)
        rec["samples_per_s"] = rec["batch"] / (rec["step_ms"] / 1e3)
    key = (rec["family"], rec["stage"], rec["size"])
    g = rec.get("gflops_per_step") or flops_by_key.get(key)
    rec["gflops_per_step"] = g
    ok = g is not None and rec.get("step_ms")
    rec["gflop_per_s"] = g / (rec["step_ms"] / 1e3) if ok else None
    rec["pct_of_matmul_peak"] = 100.0 * rec["gflop_per_s"] / peak if ok and peak else None
    for k in ROW_KEYS:
        rec.setdefault(k, None)
    return rec


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true",
                   help="jax and torch_eager only, every family and stage at size small and "
                        f"{'/'.join(QUICK_PAPER)} at size paper (batch 2 on CPU), 2-3 timed steps "
                        "per row, 2048^2 peak matmul: under 5 minutes on 2 CPU cores. --family, "
                        "--stage, --size and --impls given explicitly widen it")
    p.add_argument("--dry-run", action="store_true",
                   help="the smallest run: size tiny, text2loc coarse, 1 timed step, no torch_compile")
    p.add_argument("--family", nargs="+", choices=FAMILIES, default=None, help="default: all")
    p.add_argument("--stage", nargs="+", choices=STAGES, default=None, help="default: both")
    p.add_argument("--size", nargs="+", choices=SIZES + ("tiny",), default=None, help="default: both")
    p.add_argument("--impls", nargs="+", choices=IMPLS, default=None,
                   help="default: all three (--quick: jax torch_eager)")
    p.add_argument("--paper-batch", type=int, default=None,
                   help="batch at size paper (default: the config's 64 / 32 on an accelerator, "
                        "8 on CPU, 2 with --quick on CPU)")
    p.add_argument("--min-steps", type=int, default=None)
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--budget-s", type=float, default=None, help="timed seconds per impl (soft)")
    p.add_argument("--row-timeout", type=float, default=None, help="seconds per subprocess")
    p.add_argument("--peak-n", type=int, default=None)
    p.add_argument("--torch-threads", type=int, default=0)
    p.add_argument("--pointnet-freeze", action="store_true",
                   help="coarse rows with a PointNet++ use a frozen one with cached features "
                        "(train.pointnet_freeze), JAX only")
    p.add_argument("--batch-size", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--json", default=None, help="write the rows (a JSON list) here")
    p.add_argument("--worker", nargs=4, metavar=("FAMILY", "STAGE", "SIZE", "GROUP"), help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    quick, dry = a.quick or a.dry_run, a.dry_run
    # --quick narrows only what was not given: paper rows of QUICK_PAPER only, no torch_compile
    paper_rows = None if (a.family or a.stage or not a.quick) else {QUICK_PAPER}
    a.family, a.stage = a.family or list(FAMILIES), a.stage or list(STAGES)
    a.size = a.size or list(SIZES)
    a.impls = a.impls or (["jax", "torch_eager"] if quick else list(IMPLS))
    a.min_steps = a.min_steps or (1 if dry else 2 if quick else 3)
    a.max_steps = a.max_steps or (1 if dry else 3 if quick else 10)
    a.budget_s = a.budget_s if a.budget_s is not None else (0.0 if quick else 20.0)
    if a.worker:
        worker(*a.worker, a)
        return 0
    if dry:
        a.family, a.stage, a.size = ["text2loc"], ["coarse"], ["tiny"]
        a.impls = [i for i in a.impls if i != "torch_compile"]
    import jax

    on_cpu = jax.default_backend() == "cpu"
    if a.paper_batch is None and on_cpu:
        a.paper_batch = 2 if quick else 8
    row_timeout = a.row_timeout or (120.0 if quick else 900.0)
    peak_n = a.peak_n or (256 if dry else 2048 if quick else 4096)

    info = {"versions": versions(), "loadavg_before": loadavg(), "argv": sys.argv[1:]}
    print(json.dumps(info), flush=True)
    peak = matmul_peak(peak_n)
    print(json.dumps({"matmul_peak": peak}), flush=True)
    rows = []
    for size in a.size:
        for family in a.family:
            for stage in a.stage:
                if size == "paper" and paper_rows and (family, stage) not in paper_rows:
                    continue
                a.batch_size = a.paper_batch if size == "paper" else None
                groups = []
                if {"jax", "torch_eager"} & set(a.impls):
                    groups.append("main")
                if "torch_compile" in a.impls:
                    groups.append("compile")
                recs, notes = [], {}
                for group in groups:
                    r, note = _run_row(family, stage, size, group, a, row_timeout)
                    recs += r
                    if note:
                        notes[group] = note
                flops = {(r["family"], r["stage"], r["size"]): r["gflops_per_step"]
                         for r in recs if r.get("gflops_per_step")}
                got = {r["impl"] for r in recs}
                for impl in a.impls:
                    group = "compile" if impl == "torch_compile" else "main"
                    if impl in got:
                        rec = next(r for r in recs if r["impl"] == impl)
                    else:
                        why = notes.get(group) or "not run"
                        rec = {"family": family, "stage": stage, "size": size, "impl": impl,
                               "batch": a.batch_size, "note": why}
                    rows.append(finish(rec, peak["peak_gflop_per_s"], flops))
                    print(json.dumps(rows[-1]), flush=True)
                jx = next((r for r in rows[-len(a.impls):] if r["impl"] == "jax"), None)
                for r in rows[-len(a.impls):]:
                    if jx and jx.get("step_ms") and r.get("step_ms"):
                        r["speedup_of_jax"] = r["step_ms"] / jx["step_ms"]
    out = {"info": {**info, "loadavg_after": loadavg(), "matmul_peak": peak}, "rows": rows}
    print(json.dumps({"loadavg_after": out["info"]["loadavg_after"]}), flush=True)
    _print_table(rows)
    if a.json:
        os.makedirs(os.path.dirname(a.json) or ".", exist_ok=True)
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)
        with open(os.path.splitext(a.json)[0] + ".info.json", "w") as f:
            json.dump(out["info"], f, indent=1)
    return 0


def _fmt(v, spec):
    return "-" if v is None else format(v, spec)


def _print_table(rows):
    print("| family | stage | size | batch | impl | step ms | samples/s | compile s | GFLOP/step | "
          "GFLOP/s | % peak | torch / jax |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['family']} | {r['stage']} | {r['size']} | {r.get('batch')} | {r['impl']} | "
              f"{_fmt(r.get('step_ms'), '.1f')} | {_fmt(r.get('samples_per_s'), '.1f')} | "
              f"{_fmt(r.get('compile_s'), '.1f')} | {_fmt(r.get('gflops_per_step'), '.2f')} | "
              f"{_fmt(r.get('gflop_per_s'), '.1f')} | {_fmt(r.get('pct_of_matmul_peak'), '.1f')} | "
              f"{_fmt(r.get('speedup_of_jax'), '.2f')}" + (f" ({r['note']})" if r.get("note") else "") + " |")


if __name__ == "__main__":
    sys.exit(main())
