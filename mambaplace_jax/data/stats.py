"""``mambaplace data-stats``: counts of a dataset per split, class, colour word and direction.

The JSON (``--json``) is::

    {"splits": {"train" | "val" | "test": {
         "scenes": [scene names, in manifest order],
         "cells": number of cells,
         "poses": number of poses (queries),
         "objects": number of objects over all cells (padding objects included),
         "points": number of object points over all cells,
         "hints": number of hints over all poses (6 per pose),
         "unmatched_hints": hints whose object was not re-found in the best cell}},
     "classes": {class name: objects of that class over all cells of all splits},
     "colors": {colour word: hints with that colour text, over all poses of all splits},
     "directions": {direction word: hints with that direction, over all poses of all splits}}

Every split of ``scene.SPLITS`` is present (empty when the dataset has none of its scenes);
``classes`` lists every name of ``scene.CLASSES`` (``"pad"`` included), ``colors`` every word of
``scene.COLOR_WORDS`` and ``directions`` every word of ``scene.DIRECTIONS``, in those orders,
zeros included, so the keys are the same for every dataset.

Nothing is under-counted silently: ``store.load_dataset`` has checked every categorical column
against its full range, and ``_counts`` refuses (``DataError``) any value outside it anyway.
"""

from __future__ import annotations

import json

import numpy as np

from mambaplace_jax.data import scene as sm
from mambaplace_jax.data import store


def _counts(values: np.ndarray, names: tuple[str, ...], file: str, field: str) -> np.ndarray:
    v = np.asarray(values, np.int64).ravel()
    bad = (v < 0) | (v >= len(names))
    if bad.any():
        raise store.DataError(file, "scene", field, f"{int(bad.sum())} values outside "
                              f"0..{len(names) - 1} (would not be counted)")
    return np.bincount(v, minlength=len(names))


def dataset_stats(ds: store.Dataset) -> dict:
    """The counts described in the module docstring, for a loaded dataset."""
    splits = {}
    classes = np.zeros(len(sm.CLASSES), np.int64)
    colors = np.zeros(len(sm.COLOR_WORDS), np.int64)
    directions = np.zeros(len(sm.DIRECTIONS), np.int64)
    for split in sm.SPLITS:
        names = ds.split_scenes(split)
        s = {"scenes": names, "cells": 0, "poses": 0, "objects": 0, "points": 0, "hints": 0,
             "unmatched_hints": 0}
        for name in names:
            a = ds.scenes[name]
            s["cells"] += len(a["cell_id"])
            s["poses"] += len(a["pose"])
            s["objects"] += len(a["obj_label"])
            s["points"] += len(a["obj_xyz"])
            s["hints"] += int(a["hint_matched"].size)
            s["unmatched_hints"] += int((~np.asarray(a["hint_matched"], bool)).sum())
            where = str(ds.root / "scenes" / name)
            classes += _counts(a["obj_label"], sm.CLASSES, where, "obj_label")
            colors += _counts(a["hint_color"], sm.COLOR_WORDS, where, "hint_color")
            directions += _counts(a["hint_direction"], sm.DIRECTIONS, where, "hint_direction")
        splits[split] = s
    return {"splits": splits,
            "classes": dict(zip(sm.CLASSES, map(int, classes))),
            "colors": dict(zip(sm.COLOR_WORDS, map(int, colors))),
            "directions": dict(zip(sm.DIRECTIONS, map(int, directions)))}


def format_table(stats: dict) -> str:
    """A readable plain-text rendering of ``dataset_stats``."""
    cols = ("cells", "poses", "objects", "points", "hints", "unmatched_hints")
    rows = [("split", "scenes") + cols]
    for split, s in stats["splits"].items():
        rows.append((split, str(len(s["scenes"]))) + tuple(str(s[c]) for c in cols))
    rows.append(("total", str(sum(len(s["scenes"]) for s in stats["splits"].values())))
                + tuple(str(sum(s[c] for s in stats["splits"].values())) for c in cols))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(v.ljust(w) if i == 0 else v.rjust(w) for i, (v, w) in
                       enumerate(zip(r, widths))) for r in rows]
    for split, s in stats["splits"].items():
        if s["scenes"]:
            lines.append(f"{split} scenes: {' '.join(s['scenes'])}")
    for title, key in (("objects per class", "classes"), ("hint colours", "colors"),
                       ("hint directions", "directions")):
        counts = stats[key]
        total = sum(counts.values()) or 1
        w = max(map(len, counts))
        lines.append(f"\n{title}:")
        lines += [f"  {k.ljust(w)}  {v:>10d}  {100 * v / total:5.1f}%" for k, v in counts.items()]
    return "\n".join(lines)


def cli_data_stats(args) -> int:
    """``mambaplace data-stats DIR [--json]``."""
    stats = dataset_stats(store.load_dataset(args.data))
    print(json.dumps(stats, indent=1) if args.json else format_table(stats))
    return 0
