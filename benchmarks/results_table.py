"""Aggregate ``mambaplace evaluate --json`` files of benchmarks/run_results.sh into RESULTS.md."""

from __future__ import annotations

import argparse
import json
import re
from collections import defaultdict
from pathlib import Path

import numpy as np

# The paper's KITTI360Pose numbers (reference/mambaplace-paper.md, Tables I and II).
PAPER = {
    "Text2Loc": {"val": {"retrieval": (0.31, 0.54, 0.64),
                         "loc": ((0.37, 0.57, 0.63), (0.68, 0.85, 0.87), (0.77, 0.91, 0.93))},
                 "test": {"retrieval": (0.28, 0.49, 0.58),
                          "loc": ((0.33, 0.48, 0.52), (0.60, 0.75, 0.78), (0.70, 0.84, 0.86))}},
    "MambaPlace": {"val": {"retrieval": (0.35, 0.61, 0.72),
                           "loc": ((0.45, 0.62, 0.68), (0.75, 0.89, 0.90), (0.83, 0.94, 0.95))},
                   "test": {"retrieval": (0.31, 0.53, 0.62),
                            "loc": ((0.38, 0.52, 0.55), (0.66, 0.79, 0.81), (0.76, 0.87, 0.89))}},
}
NAMES = {"mambaplace": "mambaplace (paper)", "text2loc": "text2loc",
         "mambaplace_release": "mambaplace_release"}


def _fmt(values):
    values = np.asarray(values)
    if len(values) == 1:
        return f"{values[0]:.3f}"
    return f"{values.mean():.3f} ± {values.std(ddof=1):.3f}"


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("out")
    p.add_argument("--coarse-epochs", type=int, required=True)
    p.add_argument("--fine-epochs", type=int, required=True)
    a = p.parse_args()
    runs: dict[str, dict[str, list[dict]]] = defaultdict(lambda: defaultdict(list))
    for d in sorted(Path(a.out).iterdir()):
        m = re.fullmatch(r"(.+)-s(\d+)", d.name)
        if not m:
            continue
        for split in ("val", "test"):
            f = d / f"eval_{split}.json"
            if f.exists():
                runs[m.group(1)][split].append(json.loads(f.read_text()))
    print("# Results\n")
    print(f"Synthetic `small` city (seed 0), coarse {a.coarse_epochs} epochs then fine "
          f"{a.fine_epochs} epochs per run, 2 CPU cores; mean ± sample std over seeds (n = number "
          "of seeds). Reproduce everything with `bash benchmarks/run_results.sh` (the commands "
          "per row are in that script: `python train.py --stage coarse --config "
          "configs/FAMILY.py --workdir runs/results/FAMILY-sSEED --config.seed=SEED "
          f"--config.train.coarse.epochs={a.coarse_epochs}`, the same with `--stage fine` and "
          f"`--config.train.fine.epochs={a.fine_epochs}`, then `mambaplace evaluate --workdir ... "
          "--split val|test --json`). Localization columns are means over the seeds. All runs: "
          "the `small` size (word embeddings, class-label object features, no T5, no "
          "PointNet++), so these compare the mixers on equal terms, not the paper's setup; the "
          "paper's KITTI360Pose numbers are printed beside them for reference only.\n")
    for split in ("val", "test"):
        print(f"## {split}\n")
        print("| model | n | R@1 | R@3 | R@5 | loc k=1 (5/10/15 m) | loc k=5 | loc k=10 | fine error m |")
        print("|---|---|---|---|---|---|---|---|---|")
        for fam in ("mambaplace", "text2loc", "mambaplace_release"):
            rs = runs.get(fam, {}).get(split, [])
            if not rs:
                continue
            rr = [_fmt([r["retrieval_recall"][k] for r in rs]) for k in ("1", "3", "5")]
            loc = ["/".join(_fmt([r["localization_recall"][k][e] for r in rs]).split(" ± ")[0]
                            for e in ("5", "10", "15")) for k in ("1", "5", "10")]
            err = _fmt([r["fine_mean_error_m"] for r in rs])
            print(f"| {NAMES[fam]} | {len(rs)} | " + " | ".join(rr + loc + [err]) + " |")
        for name, tab in PAPER.items():
            t = tab[split]
            print(f"| *paper: {name} on KITTI360Pose* | | " + " | ".join(
                f"{v:.2f}" for v in t["retrieval"]) + " | " + " | ".join(
                "/".join(f"{v:.2f}" for v in row) for row in t["loc"]) + " | |")
        print()


if __name__ == "__main__":
    main()
