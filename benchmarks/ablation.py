"""The coarse-stage ablation of RESULTS.md, reproducible from this one script.

    python benchmarks/ablation.py            # every run missing, then the table -> RESULTS.md
    python benchmarks/ablation.py --table    # only rebuild the table from the raw JSON

Defaults are the table's: the synthetic `small` city (seed 0), the RESULTS budget (coarse 6
epochs, fine 3 epochs) and the default run's budget (coarse 24 epochs) for the long rows. Every
run is the real commands (``python train.py ...`` then ``mambaplace evaluate ... --json``); their
work dirs go under ``--out`` (not committed) and the raw results, one JSON per run with its
commands, parameter count, wall time and the diagnostics of its last validation, under
``--results`` (committed). A run whose JSON exists is skipped, so an interrupted study resumes.
``--jobs 2`` runs two at a time (each XLA:CPU process keeps both cores only partly busy).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Variant:
    name: str
    family: str
    overrides: tuple[str, ...]
    seeds: tuple[int, ...]
    what: str
    fine: bool = False  # also train the fine stage (localization columns)
    long: bool = False  # the default run's coarse budget instead of the RESULTS one


S3, S1 = (0, 1, 2), (0,)
VARIANTS = (
    Variant("mambaplace", "mambaplace", (), S3, "the paper variant, defaults (TAM head none)",
            fine=True),
    Variant("text2loc", "text2loc", (), S3, "the attention baseline", fine=True),
    Variant("head_per_hint", "mambaplace", ("model.text.tam_head=per_hint",), S3,
            "TAM output MLP on each sentence before the max"),
    Variant("head_after_pool", "mambaplace", ("model.text.tam_head=after_pool",), S3,
            "TAM output MLP after the max (the previous default)"),
    Variant("pcm_no_residual", "mambaplace", ("model.cell.pcm_residual=false",), S1,
            "PCM blocks Mamba(LN(x)) without the residual (as the release)"),
    # 3 seeds: at one seed their difference to the defaults was within the spread
    Variant("pcm_1_block", "mambaplace", ("model.cell.pcm_blocks=1",), S3, "one PCM block"),
    Variant("no_tam_mamba", "mambaplace", ("model.text.tam_mamba=false",), S3,
            "TAM without its Mamba block (the paper's 'w/o TAM Mamba')"),
    Variant("tam_residual_attention", "mambaplace", ("model.text.tam_residual_attention=true",),
            S1, "TAM sentence layer with the HTM / release residual x + layer(x)"),
    Variant("no_hint_shuffle", "mambaplace", ("train.coarse.shuffle_hints=false",), S1,
            "hints in stored order in training (the causal scan could use the order)"),
    Variant("mambaplace_release", "mambaplace_release", (), S1, "the released code's model"),
    Variant("mambaplace_long", "mambaplace", (), S1, "defaults, the default run's budget",
            long=True),
    Variant("text2loc_long", "text2loc", (), S1, "baseline, the default run's budget", long=True),
)


def commands(v: Variant, seed: int, workdir: Path, a) -> list[list[str]]:
    py = sys.executable
    common = ["--config", f"configs/{v.family}.py", "--workdir", str(workdir),
              f"--config.seed={seed}", f"--config.data.preset={a.preset}"]
    common += [f"--config.{o}" for o in v.overrides]
    epochs = a.long_epochs if v.long else a.coarse_epochs
    cmds = [[py, "train.py", "--stage", "coarse", *common,
             f"--config.train.coarse.epochs={epochs}"]]
    if v.fine:
        cmds.append([py, "train.py", "--stage", "fine", *common,
                     f"--config.train.fine.epochs={a.fine_epochs}"])
    return cmds


def param_count(workdir: Path) -> int:
    """Parameters of the coarse model in the work dir's config."""
    import jax
    import ml_collections

    from mambaplace_jax import workdir as wd
    from mambaplace_jax.data import text

    config = ml_collections.ConfigDict(json.loads((workdir / wd.CONFIG_FILE).read_text()))
    vocab = text.WordTokenizer.from_json((workdir / wd.TOKENIZER_FILE).read_text()).vocab_size
    _, model = wd.abstract_model(config, "coarse", vocab)
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(model["params"])))


def run_one(v: Variant, seed: int, a) -> dict:
    out = Path(a.results) / f"{v.name}-s{seed}.json"
    if out.exists():
        return json.loads(out.read_text())
    workdir = Path(a.out) / f"{v.name}-s{seed}"
    if workdir.exists():  # a run cut short: start it again from nothing
        subprocess.run(["rm", "-rf", str(workdir)], check=True)
    env = {**os.environ, "TQDM_DISABLE": "1"}
    t0 = time.time()
    log = open(Path(a.out) / f"{v.name}-s{seed}.log", "w")
    cmds = commands(v, seed, workdir, a)
    for cmd in cmds:
        subprocess.run(cmd, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT, check=True)
    evals = {}
    for split in ("val", "test"):
        cmd = [sys.executable, "-m", "mambaplace_jax.cli", "evaluate", "--workdir", str(workdir),
               "--split", split, "--json"]
        cmds.append(cmd)
        res = subprocess.run(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=log,
                             text=True, check=True)
        evals[split] = json.loads(res.stdout.strip().splitlines()[-1])
    rows = [json.loads(x) for x in (workdir / "metrics.jsonl").read_text().splitlines()]
    val_rows = [r for r in rows if r.get("stage") == "coarse" and r.get("split") == "val"]
    record = {"variant": v.name, "family": v.family, "seed": seed, "what": v.what,
              "overrides": list(v.overrides), "fine": v.fine, "long": v.long,
              "coarse_epochs": a.long_epochs if v.long else a.coarse_epochs,
              "fine_epochs": a.fine_epochs if v.fine else 0, "preset": a.preset,
              "commands": [" ".join(c[1:] if c[0] == sys.executable else c) for c in cmds],
              "params_coarse": param_count(workdir), "wall_s": round(time.time() - t0, 1),
              "last_val": val_rows[-1] if val_rows else {}, "eval": evals}
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps(record, indent=1, sort_keys=True))
    tmp.rename(out)
    print(f"{v.name} seed {seed}: val R@5 {evals['val']['retrieval_recall']['5']:.3f}, test R@5 "
          f"{evals['test']['retrieval_recall']['5']:.3f} ({record['wall_s']:.0f} s)", flush=True)
    return record


# ----------------------------------------------------------------------------- the table

# The paper's KITTI360Pose numbers (Tables I and II), printed beside ours for reference only:
# R@1/3/5 and localization recall at top-1 within 5/10/15 m.
PAPER = {"val": {"Text2Loc": ((0.31, 0.54, 0.64), (0.37, 0.57, 0.63)),
                 "MambaPlace": ((0.35, 0.61, 0.72), (0.45, 0.62, 0.68))},
         "test": {"Text2Loc": ((0.28, 0.49, 0.58), (0.33, 0.48, 0.52)),
                  "MambaPlace": ((0.31, 0.53, 0.62), (0.38, 0.52, 0.55))}}


def _fmt(xs) -> str:
    xs = np.asarray(xs, np.float64)
    return f"{xs[0]:.3f}" if len(xs) == 1 else f"{xs.mean():.3f} ± {xs.std(ddof=1):.3f}"


def table(results_dir: Path) -> str:
    recs: dict[str, list[dict]] = {}
    for f in sorted(Path(results_dir).glob("*.json")):
        r = json.loads(f.read_text())
        recs.setdefault(r["variant"], []).append(r)
    lines = []
    for split in ("val", "test"):
        lines += [f"### {split}", "",
                  "| variant | what | n | params | R@1 | R@3 | R@5 | loc k=1 @5 m | "
                  "loc k=1 (5/10/15 m) | fine error m | pos cos | train R@5 (scene) |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for v in VARIANTS:
            rs = recs.get(v.name)
            if not rs:
                continue
            ev = [r["eval"][split] for r in rs]
            rr = [_fmt([e["retrieval_recall"][k] for e in ev]) for k in ("1", "3", "5")]
            if "localization_recall" in ev[0]:
                loc5 = _fmt([e["localization_recall"]["1"]["5"] for e in ev])
                loc = "/".join(f"{np.mean([e['localization_recall']['1'][t] for e in ev]):.3f}"
                               for t in ("5", "10", "15"))
                err = _fmt([e["fine_mean_error_m"] for e in ev])
            else:
                loc5 = loc = err = ""
            diag = [_fmt([r["last_val"].get(k, np.nan) for r in rs])
                    for k in ("val_pos_cos", "train_scene_r5")]
            budget = f"coarse {rs[0]['coarse_epochs']}" + (
                f" + fine {rs[0]['fine_epochs']}" if rs[0]["fine_epochs"] else "")
            lines.append(f"| `{v.name}` | {v.what} ({budget} epochs) | {len(rs)} | "
                         f"{rs[0]['params_coarse']:,} | " + " | ".join(rr) +
                         f" | {loc5} | {loc} | {err} | " + " | ".join(diag) + " |")
        for name, (rr, loc) in PAPER[split].items():
            lines.append(f"| *paper: {name} on KITTI360Pose* | | | | " + " | ".join(
                f"{v:.2f}" for v in rr) + f" | {loc[0]:.2f} | " + "/".join(
                f"{v:.2f}" for v in loc) + " | | | |")
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="runs/ablation", help="work dirs (not committed)")
    p.add_argument("--results", default="benchmarks/results/ablation", help="raw JSON per run")
    p.add_argument("--preset", default="small")
    p.add_argument("--coarse-epochs", type=int, default=6)
    p.add_argument("--fine-epochs", type=int, default=3)
    p.add_argument("--long-epochs", type=int, default=24)
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--only", nargs="*", help="variant names to run (default: all)")
    p.add_argument("--table", action="store_true", help="only print the table of --results")
    a = p.parse_args(argv)
    if not a.table:
        Path(a.out).mkdir(parents=True, exist_ok=True)
        todo = [(v, s) for v in VARIANTS if not a.only or v.name in a.only for s in v.seeds]
        with ThreadPoolExecutor(max(a.jobs, 1)) as pool:
            for f in [pool.submit(run_one, v, s, a) for v, s in todo]:
                f.result()
    print(table(Path(a.results)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
