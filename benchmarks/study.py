"""The model comparison study: a declared grid of real training runs, resumable, and the tables
and figures of RESULTS.md rebuilt from the runs' committed JSON alone.

    python benchmarks/study.py run --data DIR --out DIR [--jobs 2] [--phase P ...] [--only S]
    python benchmarks/study.py --table    # RESULTS.md's study tables + summary.json, from runs/
    python benchmarks/study.py --plot     # the study's figures, from runs/
    (``table`` and ``plot`` without the dashes are the same)

A run is ``python train.py --stage coarse`` then ``--stage fine`` in one work dir, then
``mambaplace evaluate --json --rankings`` on the val and the test split: the commands a user
types. Each step is run under ``/usr/bin/time -v`` (wall time and peak RSS per stage). Every
step that finished leaves a ``<step>.done.json`` in the run's folder, so the runner can be
stopped at any point (SIGKILL, a reboot) and started again: finished steps are skipped, a
training step that had started continues with ``--resume`` (a killed attempt's time counts up
to its log's last write). A finished run writes ``<results>/runs/<run>.json`` (committed), with
the per-query hits the paired bootstrap needs (bit-packed), checked against the evaluate JSON.
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import os
import re
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results" / "kitti_study"
FAMILIES = ("mambaplace", "text2loc", "mambaplace_release")


@dataclass(frozen=True)
class Run:
    family: str
    seed: int
    coarse_epochs: int
    fine_epochs: int
    train_fraction: float = 1.0
    overrides: tuple[str, ...] = ()
    phases: tuple[str, ...] = field(default=(), compare=False)

    @property
    def name(self) -> str:
        frac = "" if self.train_fraction == 1 else f"-tf{self.train_fraction:g}"
        extra = "".join(f"-{o.replace('=', '_')}" for o in self.overrides)
        return (f"{self.family}-s{self.seed}-c{self.coarse_epochs}-f{self.fine_epochs}"
                f"{frac}{extra}")


# ----------------------------------------------------------------------------- the grid

# 3a: the learning curves (validation after every epoch of both stages).
CURVE_COARSE_EPOCHS, CURVE_FINE_EPOCHS = 12, 8
# The study's budget, picked from the learning curves (RESULTS.md says how).
COARSE_EPOCHS, FINE_EPOCHS = 12, 8
SEEDS = (0, 1, 2)
FRACTIONS = (0.125, 0.25, 0.5, 1.0)


def grid(epochs: Optional[tuple[int, int]] = None) -> list[Run]:
    """Every run of the study, in the order they are worth having (the most informative first);
    a run named by several phases is one run. ``epochs`` (coarse, fine) replaces every budget
    (a quick try of the whole pipeline)."""
    curve, budget = ((CURVE_COARSE_EPOCHS, CURVE_FINE_EPOCHS), (COARSE_EPOCHS, FINE_EPOCHS)
                     ) if epochs is None else (epochs, epochs)
    runs: dict[Run, set] = {}

    def add(run: Run, phase: str):
        runs.setdefault(run, set()).add(phase)

    for fam in ("mambaplace", "text2loc"):
        add(Run(fam, 0, *curve), "curves")
    for seed in SEEDS:
        for fam in FAMILIES:
            add(Run(fam, seed, *budget), "main")
    # Every seed at every fraction (the full-data ones are the main runs): seeds 1 and 2 are
    # for the fractions where seed 0's difference is within the seed spread of the main table.
    for seed in SEEDS:
        for frac in FRACTIONS:
            for fam in ("mambaplace", "text2loc"):
                add(Run(fam, seed, *budget, frac), "scaling")

    def priority(r: Run):  # the central comparison, one release seed, seed 0's scaling, the rest
        if "curves" in runs[r]:
            return (0,)
        if r.family == "mambaplace_release":
            return (2 if r.seed == 0 else 4, r.seed)
        if "main" in runs[r]:
            return (1, r.seed)
        return (3 if r.seed == 0 else 5, r.seed, r.train_fraction)

    ranked = sorted(runs, key=priority)
    return [Run(r.family, r.seed, r.coarse_epochs, r.fine_epochs, r.train_fraction,
                r.overrides, tuple(sorted(runs[r]))) for r in ranked]


# ----------------------------------------------------------------------------- running

def stage_commands(run: Run, workdir: Path, data: str, py: str = "python", size: str = "small"
                   ) -> dict[str, list]:
    common = ["--config", f"configs/{run.family}.py:{size}", "--data", data,
              "--workdir", str(workdir),
              f"--config.seed={run.seed}", f"--config.data.train_fraction={run.train_fraction:g}",
              *(f"--config.{o}" for o in run.overrides)]
    evaluate = [py, "-m", "mambaplace_jax.cli", "evaluate", "--workdir", str(workdir), "--json"]
    out = {"coarse": [py, "train.py", "--stage", "coarse", "--no-evaluate", *common,
                      f"--config.train.coarse.epochs={run.coarse_epochs}"]}
    if run.fine_epochs:  # 0: a coarse-only run (retrieval columns only)
        out["fine"] = [py, "train.py", "--stage", "fine", "--no-evaluate", *common,
                       f"--config.train.fine.epochs={run.fine_epochs}"]
    for split in ("val", "test"):
        out[f"evaluate_{split}"] = [*evaluate, "--split", split, "--rankings",
                                    str(workdir.parent / f"rankings-{split}.jsonl")]
    return out


def _time_v(path: Path) -> tuple[Optional[float], Optional[int]]:
    """(wall seconds, peak RSS bytes) from a ``/usr/bin/time -v`` report."""
    text = path.read_text() if path.exists() else ""
    wall = rss = None
    if m := re.search(r"Elapsed \(wall clock\) time.*: (?:(\d+):)?(\d+):([\d.]+)", text):
        h, mnt, s = m.groups()
        wall = int(h or 0) * 3600 + int(mnt) * 60 + float(s)
    if m := re.search(r"Maximum resident set size \(kbytes\): (\d+)", text):
        rss = int(m.group(1)) * 1024
    return wall, rss


def run_step(run_dir: Path, name: str, cmd: list[str], *, resumable: bool) -> dict:
    """One step of a run, skipped when done; a training step that was cut short resumes."""
    done = run_dir / f"{name}.done.json"
    if done.exists():
        return json.loads(done.read_text())
    attempt = len(list(run_dir.glob(f"{name}.attempt*.log")))
    full = cmd + (["--resume"] if resumable and attempt else [])
    log, tv = run_dir / f"{name}.attempt{attempt}.log", run_dir / f"{name}.attempt{attempt}.time"
    (run_dir / f"{name}.attempt{attempt}.start").write_text(f"{time.time():.1f}\n")
    env = {**os.environ, "TQDM_DISABLE": "1"}
    with open(log, "w") as f:
        out = subprocess.run(["/usr/bin/time", "-v", "-o", str(tv), *full], cwd=REPO, env=env,
                             stdout=subprocess.PIPE if name.startswith("evaluate") else f,
                             stderr=f, text=True)
    if out.returncode != 0:
        raise RuntimeError(f"{run_dir.name} {name} failed (exit {out.returncode}); see {log}")
    if out.stdout is not None:
        (run_dir / f"{name}.json").write_text(out.stdout.strip().splitlines()[-1] + "\n")
    record = step_record(run_dir, name, " ".join(_shown(cmd)))
    tmp = done.with_suffix(".tmp")
    tmp.write_text(json.dumps(record, indent=1))
    tmp.rename(done)
    return record


def step_record(run_dir: Path, name: str, command: str, pauses=()) -> dict:
    """Wall time (all attempts; a killed one up to its log's last write, minus the ``pauses``
    (start, end) that began while it ran) and peak RSS of a step, from its files."""
    walls, rss, paused = [], [], 0.0
    attempts = len(list(run_dir.glob(f"{name}.attempt*.log")))
    for i in range(attempts):
        start = float((run_dir / f"{name}.attempt{i}.start").read_text())
        w, r = _time_v(run_dir / f"{name}.attempt{i}.time")
        if w is None:  # killed
            w = (run_dir / f"{name}.attempt{i}.log").stat().st_mtime - start
        # A pause stops the processes running when it begins: not a step started after it.
        paused += sum(max(0.0, min(b, start + w) - a) for a, b in pauses if start <= a)
        walls.append(w)
        rss.append(r or 0)
    return {"command": command, "attempts": attempts, "wall_s": round(sum(walls) - paused, 1),
            "paused_s": round(paused, 1), "peak_rss_bytes": max(rss)}


def read_pauses(path: Optional[Path]) -> list[tuple[float, float]]:
    """(start, end) of each pause in a file of ``<unix time> stop|cont ...`` lines: SIGSTOPs of
    the study's processes for a quiet benchmark beside it (their time is not the run's)."""
    if path is None or not Path(path).exists():
        return []
    out, stopped = [], None
    for line in Path(path).read_text().splitlines():
        t, what = float(line.split()[0]), line.split()[1]
        if what == "stop" and stopped is None:
            stopped = t
        elif what == "cont" and stopped is not None:
            out.append((stopped, t))
            stopped = None
    return out


def rebuild(a) -> list[Path]:
    """Every finished run's JSON made again from its folder (e.g. with ``--pauses``)."""
    pauses = read_pauses(a.pauses)
    written = []
    for run in grid(a.epochs):
        run_dir = Path(a.out) / run.name
        names = list(stage_commands(run, run_dir / "work", a.data))
        if not all((run_dir / f"{n}.done.json").exists() for n in names):
            continue
        steps = {n: step_record(run_dir, n, json.loads(
            (run_dir / f"{n}.done.json").read_text())["command"], pauses) for n in names}
        out = Path(a.results) / "runs" / f"{run.name}.json"
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(make_record(run, run_dir, steps, a.data), indent=1,
                                  sort_keys=True) + "\n")
        written.append(out)
    return written


def _shown(cmd: list[str]) -> list[str]:
    return ["python", *cmd[1:]] if cmd[0] == sys.executable else cmd


def execute(run: Run, a) -> Path:
    out = Path(a.results) / "runs" / f"{run.name}.json"
    if out.exists():
        return out
    run_dir = Path(a.out) / run.name
    workdir = run_dir / "work"
    run_dir.mkdir(parents=True, exist_ok=True)
    if not (run_dir / "commit").exists():  # the code the run started with
        (run_dir / "commit").write_text(subprocess.run(
            ["git", "describe", "--always", "--dirty"], cwd=REPO, text=True,
            capture_output=True).stdout)
    steps = {}
    t0 = time.time()
    for name, cmd in stage_commands(run, workdir, a.data, sys.executable, a.size).items():
        steps[name] = run_step(run_dir, name, cmd, resumable=not name.startswith("evaluate"))
    record = make_record(run, run_dir, steps, a.data)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")
    tmp.rename(out)
    ev = record["evaluate_test"]
    loc = (f", loc k=1 @5 m {ev['localization_recall']['1']['5']:.3f}"
           if "localization_recall" in ev else "")
    print(f"{run.name}: test R@5 {ev['retrieval_recall']['5']:.3f}{loc} "
          f"({time.time() - t0:.0f} s this start)", flush=True)
    return out


# ----------------------------------------------------------------------------- the record

def _metric_rows(workdir: Path) -> list[dict]:
    """metrics.jsonl, tolerant of a last line cut by a kill; a resumed stage logs some rows
    again, and the later row of a (stage, split, step) wins."""
    rows = {}
    for line in (workdir / "metrics.jsonl").read_text().splitlines():
        try:
            r = json.loads(line)
        except json.JSONDecodeError:
            continue
        rows[(r.get("stage"), r.get("split", "train"), r.get("step"))] = r
    return sorted(rows.values(), key=lambda r: (r["stage"], r.get("split", "train"), r["step"]))


def param_counts(workdir: Path) -> dict[str, int]:
    """Parameters of the coarse and the fine model of the work dir's config."""
    import jax
    import ml_collections

    from mambaplace_jax import workdir as wd
    from mambaplace_jax.data import text

    config = ml_collections.ConfigDict(json.loads((workdir / wd.CONFIG_FILE).read_text()))
    vocab = text.WordTokenizer.from_json((workdir / wd.TOKENIZER_FILE).read_text()).vocab_size
    out = {}
    for stage in ("coarse", "fine"):
        _, model = wd.abstract_model(config, stage, vocab)
        out[stage] = int(sum(np.prod(x.shape) for x in jax.tree.leaves(model["params"])))
    return out


def query_hits(rankings: Path, data_dir: str, split: str, thresholds=(5.0, 10.0, 15.0)) -> dict:
    """Per query (pose order): retrieval hits at k = 1, 3, 5 and localization hits at k = 1
    within each threshold, from ``evaluate --rankings`` (a candidate of another scene is
    infinitely far, as in the evaluation)."""
    from mambaplace_jax.data import store
    from mambaplace_jax.data.split_view import SplitData

    data = SplitData(store.load_dataset(data_dir, splits=[split]), split)
    scene_of = {(str(c)): data.scene_names[s] for c, s in zip(data.cell_id, data.cell_scene)}
    rows = [json.loads(x) for x in rankings.read_text().splitlines()]
    hits = {}
    for k in (1, 3, 5):
        hits[f"r{k}"] = np.array([r["true_cell_id"] in r["cell_ids"][:k] for r in rows])
    if not rows or "xy" not in rows[0]:  # no fine checkpoint
        return hits
    same = np.array([scene_of[r["cell_ids"][0]] == r["scene"] for r in rows])
    err = np.array([np.hypot(*(np.asarray(r["xy"][0]) - r["true_xy"])) for r in rows])
    for t in thresholds:
        hits[f"loc1_{t:g}m"] = same & (err < t)
    return hits


def pack(bits: np.ndarray) -> str:
    return np.packbits(np.asarray(bits, bool)).tobytes().hex()


def unpack(hexbits: str, n: int) -> np.ndarray:
    return np.unpackbits(np.frombuffer(bytes.fromhex(hexbits), np.uint8))[:n].astype(bool)


def make_record(run: Run, run_dir: Path, steps: dict, data_dir: str) -> dict:
    workdir = run_dir / "work"
    rows = _metric_rows(workdir)
    record = {"run": run.name, "family": run.family, "seed": run.seed,
              "train_fraction": run.train_fraction, "coarse_epochs": run.coarse_epochs,
              "fine_epochs": run.fine_epochs, "overrides": list(run.overrides),
              "phases": list(run.phases), "data": data_dir,
              "commit": (run_dir / "commit").read_text().strip(),
              "params": param_counts(workdir),
              "commands": [s["command"] for s in steps.values()], "steps": steps}
    config = json.loads((workdir / "config.json").read_text())
    record["config_train_fraction"] = config["data"].get("train_fraction")
    for stage in ("coarse", "fine"):  # fine: empty for a coarse-only run
        train = [r for r in rows if r["stage"] == stage and r.get("split", "train") == "train"]
        sps = [r["samples_per_s"] for r in train[1:]]  # the first row includes the compile
        record[f"{stage}_samples_per_s"] = round(float(np.median(sps)), 1) if sps else None
        record[f"{stage}_val"] = [r for r in rows if r["stage"] == stage
                                  and r.get("split") == "val"]
    record["train_poses"] = _train_poses(workdir)
    for split in ("val", "test"):
        ev = json.loads((run_dir / f"evaluate_{split}.json").read_text())
        hits = query_hits(run_dir / f"rankings-{split}.jsonl", data_dir, split)
        for name, h in hits.items():  # the per-query hits must give the printed recalls
            printed = (ev["retrieval_recall"][name[1:]] if name[0] == "r" else
                       ev["localization_recall"]["1"][name[5:-1]])
            if abs(h.mean() - printed) > 1e-9:
                raise RuntimeError(f"{run.name} {split}: {name} from the rankings is "
                                   f"{h.mean()} but evaluate printed {printed}")
        ev_step = steps[f"evaluate_{split}"]
        record[f"evaluate_{split}"] = ev
        record[f"queries_{split}"] = {"n": len(hits["r1"]),
                                      **{k: pack(v) for k, v in hits.items()}}
        record[f"evaluate_{split}_queries_per_s"] = round(ev["num_queries"] / ev_step["wall_s"], 1)
    return record


def _train_poses(workdir: Path) -> Optional[int]:
    """Training poses the run saw (its log line), for the data-scaling figure."""
    for log in sorted(workdir.parent.glob("coarse.attempt*.log")):
        if m := re.search(r"train_fraction=[^:]*: (\d+) of \d+ poses", log.read_text()):
            return int(m.group(1))
    return None


# ----------------------------------------------------------------------------- tables

# The paper's KITTI360Pose numbers (Tables I and II), printed beside ours for reference only:
# R@1/3/5 and localization recall at top-1 within 5/10/15 m.
PAPER = {"val": {"Text2Loc": ((0.31, 0.54, 0.64), (0.37, 0.57, 0.63)),
                 "MambaPlace": ((0.35, 0.61, 0.72), (0.45, 0.62, 0.68))},
         "test": {"Text2Loc": ((0.28, 0.49, 0.58), (0.33, 0.48, 0.52)),
                  "MambaPlace": ((0.31, 0.53, 0.62), (0.38, 0.52, 0.55))}}
BOOTSTRAP_RESAMPLES = 10_000
TABLE_BEGIN, TABLE_END = "<!-- study.py table: begin -->", "<!-- study.py table: end -->"


def load_runs(results: Path) -> list[dict]:
    return [json.loads(f.read_text()) for f in sorted((Path(results) / "runs").glob("*.json"))]


SCALING_METRICS = ("R@5", "loc k=1 @5 m")


def _mean_std(xs) -> tuple[float, Optional[float]]:
    xs = np.asarray(xs, np.float64)
    return float(xs.mean()), (float(xs.std(ddof=1)) if len(xs) > 1 else None)


def _fmt(xs, digits=3) -> str:
    m, sd = _mean_std(xs)
    return f"{m:.{digits}f}" if sd is None else f"{m:.{digits}f} ± {sd:.{digits}f}"


def _metrics(run: dict, split: str) -> dict:
    """The flat numbers of one run on one split (what the tables and summary.json show)."""
    ev = run[f"evaluate_{split}"]
    out = {f"R@{k}": ev["retrieval_recall"][k] for k in ("1", "3", "5")}
    for k, per in ev.get("localization_recall", {}).items():
        for eps, v in per.items():
            out[f"loc k={k} @{eps} m"] = v
    if "fine_mean_error_m" in ev:
        out["fine mean error m"] = ev["fine_mean_error_m"]
    last = run["coarse_val"][-1] if run["coarse_val"] else {}
    out["val pos cos"] = last.get("val_pos_cos")
    out["train R@5 (scene)"] = last.get("train_scene_r5")
    return out


def _costs(run: dict) -> dict:
    steps = run["steps"]
    return {"coarse samples/s": run["coarse_samples_per_s"],
            "fine samples/s": run["fine_samples_per_s"],
            "coarse wall s/epoch": steps["coarse"]["wall_s"] / run["coarse_epochs"],
            "peak RSS GB": max(s["peak_rss_bytes"] for s in steps.values()) / 1e9,
            "eval test queries/s": run["evaluate_test_queries_per_s"]}


def _mean_costs(rs: list[dict]) -> dict:
    costs = [_costs(r) for r in rs]
    return {k: float(np.mean([c[k] for c in costs])) for k in costs[0]}


COST_HEADER = ["coarse / fine params", "coarse samples/s", "fine samples/s",
               "coarse wall per epoch", "peak RSS", "evaluate test queries/s"]


def _cost_cells(params: dict, costs: dict) -> list[str]:
    """The cost columns of a table row (COST_HEADER), from summary.json's params and costs."""
    return [f"{params['coarse']:,} / {params['fine']:,}", f"{costs['coarse samples/s']:.0f}",
            f"{costs['fine samples/s']:.0f}", f"{costs['coarse wall s/epoch'] / 60:.1f} min",
            f"{costs['peak RSS GB']:.2f} GB", f"{costs['eval test queries/s']:.0f}"]


def groups(runs: list[dict]) -> dict[tuple, list[dict]]:
    """Runs that differ only by seed: (family, train_fraction, coarse, fine epochs, overrides)."""
    out: dict[tuple, list[dict]] = {}
    for r in runs:
        key = (r["family"], r["train_fraction"], r["coarse_epochs"], r["fine_epochs"],
               tuple(r["overrides"]))
        out.setdefault(key, []).append(r)
    return {k: sorted(v, key=lambda r: r["seed"]) for k, v in out.items()}


def paired_bootstrap(a: list[dict], b: list[dict], metric: str, split: str = "test",
                     resamples: int = BOOTSTRAP_RESAMPLES, seed: int = 0) -> dict:
    """Mean of a - b over queries and seed pairs (same seed), with a 95 % percentile interval
    from resampling the queries (the same resample for every seed pair)."""
    pairs = [(x, y) for x in a for y in b if x["seed"] == y["seed"]]
    if not pairs:
        return {}
    n = pairs[0][0][f"queries_{split}"]["n"]
    diff = np.mean([unpack(x[f"queries_{split}"][metric], n).astype(np.float64)
                    - unpack(y[f"queries_{split}"][metric], n) for x, y in pairs], axis=0)
    rng = np.random.default_rng(seed)
    stats = np.concatenate([diff[rng.integers(0, n, (min(500, resamples - i), n))].mean(1)
                            for i in range(0, resamples, 500)])
    lo, hi = np.percentile(stats, [2.5, 97.5])
    return {"metric": metric, "split": split, "seed_pairs": [x["seed"] for x, _ in pairs],
            "queries": n, "difference": float(diff.mean()), "ci95": [float(lo), float(hi)],
            "resamples": resamples}


def main_rows(runs: list[dict]) -> dict[str, list[dict]]:
    """The main table: every family at the study's budget on the whole training split."""
    g = groups(runs)
    return {fam: g[(fam, 1.0, COARSE_EPOCHS, FINE_EPOCHS, ())] for fam in FAMILIES
            if (fam, 1.0, COARSE_EPOCHS, FINE_EPOCHS, ()) in g}


def summary(runs: list[dict]) -> dict:
    rows = main_rows(runs)
    out = {"budget": {"coarse_epochs": COARSE_EPOCHS, "fine_epochs": FINE_EPOCHS},
           "main": {}, "bootstrap": [], "scaling": {}, "scaling_difference": [], "curves": {}}
    for fam, rs in rows.items():
        out["main"][fam] = {"seeds": [r["seed"] for r in rs], "params": rs[0]["params"],
                            "costs": _mean_costs(rs)}
        for split in ("val", "test"):
            ms = [_metrics(r, split) for r in rs]
            out["main"][fam][split] = {k: dict(zip(("mean", "std"), _mean_std([m[k] for m in ms])))
                                       for k in ms[0] if ms[0][k] is not None}
    for fam in ("mambaplace", "mambaplace_release"):  # each scan family against the baseline
        if fam in rows and "text2loc" in rows:
            for metric in ("r5", "loc1_5m"):
                boot = paired_bootstrap(rows[fam], rows["text2loc"], metric)
                if boot:  # no seed in common: no pairs
                    out["bootstrap"].append({"a": fam, "b": "text2loc", **boot})
    scaling: dict[str, dict[float, list[dict]]] = {}
    for (fam, frac, c, f, ov), rs in groups(runs).items():
        if (c, f, ov) == (COARSE_EPOCHS, FINE_EPOCHS, ()):
            scaling.setdefault(fam, {})[frac] = rs
    for fam, by_frac in scaling.items():  # every seed a fraction has: n differs by fraction
        for frac, rs in sorted(by_frac.items()):
            ms = [_metrics(r, "test") for r in rs]
            point = {"train_fraction": frac, "train_poses": rs[0]["train_poses"],
                     "seeds": [r["seed"] for r in rs], "params": rs[0]["params"],
                     "costs": _mean_costs(rs)}
            for k in SCALING_METRICS:
                point[k], point[f"{k} std"] = _mean_std([m[k] for m in ms])
                point[f"{k} per seed"] = [m[k] for m in ms]
            out["scaling"].setdefault(fam, []).append(point)
    points = {fam: {p["train_fraction"]: p for p in pts} for fam, pts in out["scaling"].items()}
    if {"mambaplace", "text2loc"} <= set(points):  # mambaplace minus text2loc, seed by seed
        for frac in sorted(set(points["mambaplace"]) & set(points["text2loc"])):
            a, b = (points[f][frac] for f in ("mambaplace", "text2loc"))
            seeds = sorted(set(a["seeds"]) & set(b["seeds"]))
            per_seed = {k: [dict(zip(p["seeds"], p[f"{k} per seed"])) for p in (a, b)]
                        for k in SCALING_METRICS}
            out["scaling_difference"].append(
                {"train_fraction": frac, "seeds": seeds,
                 **{k: [x[s] - y[s] for s in seeds] for k, (x, y) in per_seed.items()}})
    for r in runs:
        if "curves" in r["phases"] or r["train_fraction"] == 1 and not r["overrides"]:
            out["curves"][r["run"]] = {
                "coarse_val_r5": [v["val_r5"] for v in r["coarse_val"]],
                "fine_val_mean_error": [v.get("val_mean_error") for v in r["fine_val"]]}
    return out


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header),
            *("| " + " | ".join(r) + " |" for r in rows), ""]


def tables(runs: list[dict]) -> str:
    """The RESULTS.md tables of the study, from the run JSONs alone."""
    rows = main_rows(runs)
    lines = []
    curves = [r for r in runs if "curves" in r["phases"]]
    if curves:
        n = max(len(r["coarse_val"]) for r in curves)
        lines += ["**Learning curves** (seed 0; validation after every epoch: coarse val R@5, "
                  "then the fine stage's val mean error in cell units)", ""]
        lines += _table(["run", *(str(e + 1) for e in range(n))], [
            [f"`{r['family']}` coarse R@5", *(f"{v['val_r5']:.3f}" for v in r["coarse_val"])]
            for r in curves] + [
            [f"`{r['family']}` fine error", *(f"{v['val_mean_error']:.4f}" for v in r["fine_val"])]
            for r in curves])
    lines += [f"Budget: coarse {COARSE_EPOCHS} epochs + fine {FINE_EPOCHS} epochs; mean ± sample "
              "std over seeds (n).", ""]
    for split in ("val", "test"):
        lines += [f"**{split}**", ""]
        body = []
        for fam, rs in rows.items():
            ms = [_metrics(r, split) for r in rs]
            col = lambda k: _fmt([m[k] for m in ms])
            loc = lambda k: "/".join(f"{np.mean([m[f'loc k={k} @{e} m'] for m in ms]):.3f}"
                                     for e in ("5", "10", "15"))
            body.append([f"`{fam}`", str(len(rs)), col("R@1"), col("R@3"), col("R@5"),
                         col("loc k=1 @5 m"), loc(1), loc(5), loc(10),
                         _fmt([m["fine mean error m"] for m in ms], 2),
                         col("val pos cos"), col("train R@5 (scene)")])
        for name, (rr, lo) in PAPER[split].items():
            body.append([f"*paper: {name} (KITTI360Pose)*", "", *(f"{v:.2f}" for v in rr),
                         f"{lo[0]:.2f}", "/".join(f"{v:.2f}" for v in lo), "", "", "", "", ""])
        lines += _table(["family", "n", "R@1", "R@3", "R@5", "loc k=1 @5 m",
                         "loc k=1 (5/10/15 m)", "loc k=5 (5/10/15 m)", "loc k=10 (5/10/15 m)",
                         "fine error m", "pos cos",
                         "train R@5 (scene)"], body)
    s = summary(runs)
    if s["bootstrap"]:
        lines += ["**Paired difference against `text2loc` (test)**: per query, pooled over the "
                  "seed pairs; 95 % percentile interval of "
                  f"{BOOTSTRAP_RESAMPLES:,} resamples of the queries.", ""]
        lines += _table(["difference", "metric", "seed pairs", "queries", "mean", "95 % interval"], [
            [f"`{b['a']}` minus `{b['b']}`",
             b["metric"].replace("r5", "R@5").replace("loc1_5m", "loc k=1 @5 m"),
             ", ".join(map(str, b["seed_pairs"])), f"{b['queries']:,}", f"{b['difference']:+.4f}",
             f"[{b['ci95'][0]:+.4f}, {b['ci95'][1]:+.4f}]"] for b in s["bootstrap"]])
    lines += ["**Cost** (mean over the seeds; the 2-core VM, two runs at a time beside other "
              "work, so read them as ratios between rows; evaluate's queries/s moved several-fold "
              "with what ran beside it: BENCHMARKS.md has it measured one run at a time)", ""]
    lines += _table(["family", *COST_HEADER], [[f"`{fam}`", *_cost_cells(v["params"], v["costs"])]
                                                for fam, v in s["main"].items()])
    if any(len(v) > 1 for v in s["scaling"].values()):
        lines += ["**Data scaling** (test; the same budget, a fixed subset of the training "
                  "cells with their poses; mean ± std over the seeds each row has; the costs "
                  "as in the cost table, mean over the seeds)", ""]
        body = []
        for fam, pts in s["scaling"].items():
            for p in pts:
                body.append([f"`{fam}`", f"{p['train_fraction']:g}", f"{p['train_poses']:,}",
                             ", ".join(map(str, p["seeds"])),
                             *(_fmt(p[f"{k} per seed"]) for k in SCALING_METRICS),
                             *_cost_cells(p["params"], p["costs"])])
        lines += _table(["family", "train fraction", "training poses", "seeds", "R@5",
                         "loc k=1 @5 m", *COST_HEADER], body)
    if s["scaling_difference"]:
        lines += ["**Data scaling, `mambaplace` minus `text2loc`** (test, seed by seed)", ""]
        lines += _table(["train fraction", "seeds", "R@5 per seed", "loc k=1 @5 m per seed"], [
            [f"{d['train_fraction']:g}", ", ".join(map(str, d["seeds"])),
             *(" / ".join(f"{v:+.3f}" for v in d[k]) for k in SCALING_METRICS)]
            for d in s["scaling_difference"]])
    return "\n".join(lines)


def write_tables(results: Path, results_md: Path) -> str:
    runs = load_runs(results)
    text = tables(runs)
    (Path(results) / "summary.json").write_text(json.dumps(summary(runs), indent=1) + "\n")
    if results_md.exists():
        doc = results_md.read_text()
        if TABLE_BEGIN in doc and TABLE_END in doc:
            head, rest = doc.split(TABLE_BEGIN, 1)
            results_md.write_text(f"{head}{TABLE_BEGIN}\n{text}\n{TABLE_END}"
                                  f"{rest.split(TABLE_END, 1)[1]}")
    return text


def plot(results: Path) -> list[Path]:
    """val R@5 per coarse epoch (every full-data run) and test R@5 / loc against training poses."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = load_runs(results)
    colors = {"mambaplace": "tab:blue", "text2loc": "tab:orange", "mambaplace_release": "tab:green"}
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for r in runs:
        if r["train_fraction"] != 1 or r["overrides"] or not r["coarse_val"]:
            continue
        ep = [v["epoch"] + 1 for v in r["coarse_val"]]
        ax.plot(ep, [v["val_r5"] for v in r["coarse_val"]], marker="o", ms=3,
                color=colors.get(r["family"]), alpha=0.85,
                label=f"{r['family']} seed {r['seed']}")
    ax.set(xlabel="coarse epoch", ylabel="val R@5", title="Validation R@5 per epoch (kitti-scale)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    out = [Path(results) / "val_r5_per_epoch.png"]
    fig.tight_layout()
    fig.savefig(out[0], dpi=120)
    plt.close(fig)
    s = summary(runs)
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.8))
    for ax, metric in zip(axes, ("R@5", "loc k=1 @5 m")):
        for fam, pts in s["scaling"].items():
            ax.plot([p["train_poses"] for p in pts], [p[metric] for p in pts], marker="o",
                    color=colors.get(fam), label=f"{fam} (mean over its seeds)")
            for p in pts:  # each seed as a small dot, so n per point shows
                ax.scatter([p["train_poses"]] * len(p["seeds"]), p[f"{metric} per seed"],
                           s=9, color=colors.get(fam), alpha=0.5)
        ax.set(xscale="log", xlabel="training poses", ylabel=f"test {metric}")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    fig.suptitle("Data scaling (kitti-scale, the same budget; dots: single seeds)")
    fig.tight_layout()
    out.append(Path(results) / "data_scaling.png")
    fig.savefig(out[1], dpi=120)
    plt.close(fig)
    return out


# ----------------------------------------------------------------------------- main

def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("--table", "--plot"):  # the flag spelling of the two subcommands
        argv[0] = argv[0][2:]
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="run the missing runs of the grid")
    r.add_argument("--data", required=True,
                   help="the city: mambaplace make-synthetic --preset kitti-scale --seed 0")
    r.add_argument("--out", required=True, help="work dirs and logs (not committed)")
    r.add_argument("--results", default=str(RESULTS), help="run JSONs go under RESULTS/runs")
    r.add_argument("--jobs", type=int, default=1, help="runs at a time")
    r.add_argument("--phase", nargs="*", default=None, help="curves | main | scaling (default: all)")
    r.add_argument("--only", default=None, help="a glob over run names")
    r.add_argument("--size", default="small", help="the config size (tiny: a quick try)")
    r.add_argument("--epochs", type=int, nargs=2, metavar=("COARSE", "FINE"),
                   help="replace every budget of the grid (a quick try of the pipeline)")
    r.add_argument("--list", action="store_true", help="print the runs and their state, run none")
    r.add_argument("--rebuild", action="store_true",
                   help="run nothing: write every finished run's JSON again from its folder")
    r.add_argument("--pauses", default=None,
                   help="with --rebuild: a file of '<unix time> stop|cont' lines; the time the "
                        "study was paused is not counted in the steps' wall times")
    t = sub.add_parser("table", help="RESULTS.md's study tables and summary.json, from runs/")
    t.add_argument("--results", default=str(RESULTS))
    t.add_argument("--results-md", default=str(REPO / "RESULTS.md"))
    g = sub.add_parser("plot", help="the study's figures, from runs/")
    g.add_argument("--results", default=str(RESULTS))
    a = p.parse_args(argv)
    if a.cmd == "table":
        print(write_tables(Path(a.results), Path(a.results_md)))
        return 0
    if a.cmd == "plot":
        for path in plot(Path(a.results)):
            print(f"wrote {path}")
        return 0
    if a.cmd == "run":
        todo = [run for run in grid(a.epochs) if (a.phase is None or set(a.phase) & set(run.phases))
                and (a.only is None or fnmatch.fnmatch(run.name, a.only))]
        if a.rebuild:
            for path in rebuild(a):
                print(f"wrote {path}")
            return 0
        if a.list:
            for run in todo:
                done = (Path(a.results) / "runs" / f"{run.name}.json").exists()
                print(f"{'done' if done else '    '}  {run.name}  ({', '.join(run.phases)})")
            return 0
        lock = threading.Lock()
        failed = []

        def one(run):
            try:
                execute(run, a)
            except Exception as e:  # one failed run does not stop the others
                with lock:
                    failed.append(run.name)
                print(f"{run.name}: {e}", file=sys.stderr, flush=True)

        with ThreadPoolExecutor(max(a.jobs, 1)) as pool:
            list(pool.map(one, todo))
        return 1 if failed else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
