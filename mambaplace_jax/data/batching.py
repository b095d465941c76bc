"""Fixed-shape numpy batches, augmentations, resumable iterators and a prefetch thread.

Every batch is a dict of numpy arrays with shapes fixed by the iterator's settings, so a jitted
step compiles once. Sizes: B batch size, M objects per cell (``max_objects``: coarse / cells 28,
fine 16), P points per object (``num_points``, 256), H = 6 hints, T tokens per hint (``max_tokens``,
12; the longest hint sentence has 10 word tokens).

Object block (kinds "coarse", "fine", "cells")::

  xyz                (B, M, P, 3) float32  P points per object sampled WITH replacement from the
                                           object's full point set (docs/reference.md, A.6, also
                                           at evaluation), cell-normalized; 0 for padding slots
  rgb                (B, M, P, 3) float32  colours of the same points, [0, 1]
  object_mask        (B, M) bool           True for real objects (the cell's first M objects)
  object_center      (B, M, 3) float32     mean xyz of the FULL point set (docs/reference.md, B.1)
  object_color       (B, M, 3) float32     mean rgb of the full point set (docs/reference.md, B.1)
  object_num_points  (B, M) float32        raw point count (docs/reference.md, B.1; model standardizes)
  object_label       (B, M) int32          CLASSES index; PAD_CLASS (21) for padding
  object_color_label (B, M) int32          reference colour class COLOR_NAMES.index(color_text)
                                           (0..7, the second "gray" anchor 4 maps to 1); padding 5
                                           (black, the colour of rgb 0 like the reference pads)
  object_index       (B, M) int32          global object index in the SplitData, -1 for padding
  cell_index         (B,) int32            global cell index in the split of the cell shown
  valid              (B,) bool             False for rows padding a short final batch; such rows
                                           repeat the batch's first item and must be masked

Query block (kinds "coarse", "fine"; hints in the order shown to the model)::

  hint_ids           (B, H, T) int32       word ids (text.WordTokenizer, PAD_ID 0, truncated to T)
  hint_mask          (B, H, T) bool        True on real tokens
  hint_sentence_ids  (B, H) int32          index into text.all_hint_sentences() (T5 feature cache)
  hint_matched       (B, H) bool           the hint's object is in the cell shown (stored matching,
                                           or re-found under PMC)
  hint_object_slot   (B, H) int32          object slot (0..M-1) of that object, -1 when unmatched
                                           or truncated away
  pose_index         (B,) int32            global pose index in the split
  pose_xy            (B, 2) float32        pose x, y normalized in the cell shown:
                                           (pose_w[:2] - bbox_w[:2]) / (bbox_w[3:5] - bbox_w[:2])
                                           (reference fine target, ``--regressor_cell all``)

Kinds:
  "coarse": each pose with its best cell, objects in stored order (first 28, docs/reference.md, B.4).
  "fine": each pose with its best cell (or a PMC neighbour), objects in ``stored`` order (as the
    reference's top-k evaluation; our training default too) or ``matched_first`` (matched hint
    objects in hint order, then the rest in stored order: the reference's training and
    validation loaders, which show the ground-truth matching through the order), first 16. For
    top-k evaluation use ``fine_batch`` with explicit cells.
  "cells": the database; every cell of the split in order, object block only.
  "objects" (PointNet pretraining, docs/reference.md, C.3): every object of the split, keys
    ``xyz``/``rgb`` (B, P, 3) float32, ``object_label``/``object_color_label``/``object_index``
    (B,) int32, ``valid`` (B,) bool.

Padding objects: by default padding slots are zeros with ``object_mask`` False and the models
mask them. The reference fine stage instead feeds real "pad" objects through the object encoder
(8 random points in [0, 0.001)^3, rgb 0, resampled to P; ``Object3d.create_padding``);
``reference_pad_objects=True`` fills padding slots like that (xyz, rgb, centre, colour, count 8,
label pad), still with ``object_mask`` False, for parity with the reference fine model.

Augmentations (training; docs/reference.md, C.1/C.4), drawn per sample from the batch's rng:
  ``shuffle_hints``: a random permutation of the 6 hints (hint-object association is kept);
  ``flip``: independent 50 % x- and y-flips, x <- 1 - x for object points, centres and the pose,
    with east <-> west swapped in the hint directions (north <-> south for y), hence in
    ``hint_ids`` and ``hint_sentence_ids``; consistent with the flipped geometry because the
    direction rule is odd in each axis;
  ``pmc_prob``: prototype-based map cloning (``augment.PMC``); objects re-found-first.
Defaults with ``augment=True``: coarse = shuffle_hints + flip; fine = pmc_prob 0.5 only (the
reference fine stage has no flips and no shuffle). ``augment=False`` turns all off; explicit
arguments override either default.

Iteration: ``BatchIterator`` yields batches forever (or ``num_epochs`` epochs). The item order of
epoch ``e`` is ``default_rng([seed, e, 0]).permutation(n)`` (identity without ``shuffle``), and all
randomness of batch ``i`` (augmentations and point sampling) comes from
``default_rng([seed, e, 1, i])``, so a batch is a pure function of (settings, seed, epoch, i) and
``state()`` / ``restore()`` resume exactly. An epoch shows every item once; the last partial batch
is padded with ``valid`` False rows (default) or dropped with ``drop_last=True``.
"""

from __future__ import annotations

import queue
import threading
from typing import Any, Optional

import numpy as np

from mambaplace_jax.data import scene as sm
from mambaplace_jax.data import text
from mambaplace_jax.data.augment import FLIP_X_DIRECTION, FLIP_Y_DIRECTION, PMC
from mambaplace_jax.data.split_view import ANCHOR_TO_COLOR_LABEL, SplitData, color_anchor

KINDS = ("coarse", "fine", "cells", "objects")
DEFAULT_MAX_OBJECTS = {"coarse": 28, "fine": 16, "cells": 28}
PAD_COLOR_LABEL = int(ANCHOR_TO_COLOR_LABEL[int(color_anchor(np.zeros(3)))])
REFERENCE_PAD_POINTS = 8


# ----------------------------------------------------------------------------- building blocks

def sample_points(data: SplitData, objects: np.ndarray, num_points: int, rng: np.random.Generator
                  ) -> tuple[np.ndarray, np.ndarray]:
    """P points per object with replacement: xyz, rgb (n, P, 3) float32 for global objects (n,).

    One fancy index per scene; no per-object loop.
    """
    objects = np.asarray(objects, np.int64)
    n = len(objects)
    counts = data.obj_num_points[objects][:, None]
    # floor(u * count) is uniform on 0..count-1; the minimum guards against u * count rounding up
    offset = np.minimum((rng.random((n, num_points)) * counts).astype(np.int64), counts - 1)
    local = data.obj_point_start[objects][:, None] + offset
    scenes = data.obj_scene[objects]
    present = np.unique(scenes)
    if len(present) == 1:  # np.take, not memmap.__getitem__, which is ~3x slower here
        s = present[0]
        return (np.take(data.scene_xyz[s], local, axis=0),
                np.take(data.scene_rgb[s], local, axis=0))
    xyz = np.empty((n, num_points, 3), np.float32)
    rgb = np.empty((n, num_points, 3), np.float32)
    for s in present:
        rows = np.flatnonzero(scenes == s)
        xyz[rows] = np.take(data.scene_xyz[s], local[rows], axis=0)
        rgb[rows] = np.take(data.scene_rgb[s], local[rows], axis=0)
    return xyz, rgb


def cell_slots(data: SplitData, cells: np.ndarray, max_objects: int,
               first: Optional[np.ndarray] = None) -> np.ndarray:
    """Global object index per slot (B, M) int64, -1 for padding.

    Objects of each cell in stored order, except that the objects named in ``first`` (B, H)
    (global indices, -1 = none; duplicates count once) come first in that order; then truncated.
    """
    cells = np.asarray(cells, np.int64)
    start, count = data.cell_obj_start[cells], data.cell_num_objects[cells]
    width = max(int(count.max(initial=0)), 1)
    pos = np.arange(width)[None, :]
    big = np.iinfo(np.int64).max
    key = np.where(pos < count[:, None], sm.NUM_HINTS + pos, big)
    if first is not None:
        rows = np.arange(len(cells))
        for k in range(first.shape[1] - 1, -1, -1):  # earlier hints win
            p = first[:, k] - start
            ok = (first[:, k] >= 0) & (p >= 0) & (p < count)
            key[rows[ok], p[ok]] = k
    order = np.argsort(key, axis=1, kind="stable")[:, :max_objects]
    kept = np.take_along_axis(key, order, axis=1) != big
    slots = np.where(kept, start[:, None] + order, -1)
    if slots.shape[1] < max_objects:
        slots = np.pad(slots, ((0, 0), (0, max_objects - slots.shape[1])), constant_values=-1)
    return slots


def object_block(data: SplitData, slots: np.ndarray, num_points: int, rng: np.random.Generator,
                 *, reference_pad_objects: bool = False) -> dict[str, np.ndarray]:
    """The object keys of a batch for slots (B, M) of global object indices (-1 = padding)."""
    b, m = slots.shape
    mask = slots >= 0
    real = slots[mask]
    # Gather straight into the (B*M) layout (padding slots borrow a real object and are zeroed
    # after), which is cheaper than gathering compactly and scattering.
    fill = np.where(mask, slots, real[0] if len(real) else 0).reshape(-1)
    if len(real):
        xyz, rgb = sample_points(data, fill, num_points, rng)
    else:
        xyz, rgb = (np.zeros((b * m, num_points, 3), np.float32) for _ in range(2))
    xyz, rgb = xyz.reshape(b, m, num_points, 3), rgb.reshape(b, m, num_points, 3)
    xyz[~mask] = 0
    rgb[~mask] = 0
    out = {
        "xyz": xyz, "rgb": rgb, "object_mask": mask,
        "object_center": np.zeros((b, m, 3), np.float32),
        "object_color": np.zeros((b, m, 3), np.float32),
        "object_num_points": np.zeros((b, m), np.float32),
        "object_label": np.full((b, m), sm.PAD_CLASS, np.int32),
        "object_color_label": np.full((b, m), PAD_COLOR_LABEL, np.int32),
        "object_index": slots.astype(np.int32),
    }
    out["object_center"][mask] = data.obj_center[real]
    out["object_color"][mask] = data.obj_color[real]
    out["object_num_points"][mask] = data.obj_num_points[real]
    out["object_label"][mask] = data.obj_label[real]
    out["object_color_label"][mask] = data.obj_color_label[real]
    if reference_pad_objects and (~mask).any():
        n_pad = int((~mask).sum())
        base = rng.random((n_pad, REFERENCE_PAD_POINTS, 3)) * 0.001
        pick = rng.integers(0, REFERENCE_PAD_POINTS, size=(n_pad, num_points))
        xyz[~mask] = np.take_along_axis(base, pick[:, :, None], axis=1)
        out["object_center"][~mask] = base.mean(axis=1)
        out["object_num_points"][~mask] = REFERENCE_PAD_POINTS
    return out


def pose_in_cell(data: SplitData, poses: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """Pose x, y normalized in the given cells (B, 2) float64 (reference fine target)."""
    bbox = data.cell_bbox_w[cells]
    return (data.pose_w[poses, :2] - bbox[:, :2]) / (bbox[:, 3:5] - bbox[:, :2])


def flip_objects(batch: dict[str, np.ndarray], flip_x: np.ndarray, flip_y: np.ndarray) -> None:
    """x <- 1 - x (rows ``flip_x``), y <- 1 - y (rows ``flip_y``) on real objects and the pose."""
    mask = batch["object_mask"]
    for axis, rows in ((0, flip_x), (1, flip_y)):
        for r in np.flatnonzero(rows):
            x = batch["xyz"][r, :, :, axis]  # a view: (M, P)
            x[...] = np.where(mask[r][:, None], 1.0 - x, x)
            c = batch["object_center"][r, :, axis]
            c[...] = np.where(mask[r], 1.0 - c, c)
        if "pose_xy" in batch:
            batch["pose_xy"][rows, axis] = 1.0 - batch["pose_xy"][rows, axis]


def hint_block(data: SplitData, poses: np.ndarray, tokens: text.HintTokens, slots: np.ndarray,
               matching: np.ndarray, *, perm: Optional[np.ndarray] = None,
               flip_x: Optional[np.ndarray] = None, flip_y: Optional[np.ndarray] = None
               ) -> dict[str, np.ndarray]:
    """The hint keys for poses (B,), given object slots (B, M) and hint objects (B, H) (-1 none).

    ``perm`` (B, H) reorders the hints; ``flip_x`` / ``flip_y`` (B,) swap the direction words.
    """
    direction = data.hint_direction[poses]
    color, label = data.hint_color[poses], data.hint_label[poses]
    if perm is not None:
        direction, color, label, matching = (
            np.take_along_axis(a, perm, axis=1) for a in (direction, color, label, matching))
    if flip_x is not None:
        direction = np.where(flip_x[:, None], FLIP_X_DIRECTION[direction], direction)
    if flip_y is not None:
        direction = np.where(flip_y[:, None], FLIP_Y_DIRECTION[direction], direction)
    sid = text.sentence_id(direction, color, label).astype(np.int32)
    hit = (matching[:, :, None] >= 0) & (matching[:, :, None] == slots[:, None, :])
    return {
        "hint_ids": tokens.ids[sid], "hint_mask": tokens.mask[sid], "hint_sentence_ids": sid,
        "hint_matched": matching >= 0,
        "hint_object_slot": np.where(hit.any(-1), hit.argmax(-1), -1).astype(np.int32),
    }


# ----------------------------------------------------------------------------- batch assemblers

def coarse_batch(data: SplitData, poses: np.ndarray, valid: np.ndarray, rng: np.random.Generator,
                 *, tokens: text.HintTokens, num_points: int = 256, max_objects: int = 28,
                 shuffle_hints: bool = False, flip: bool = False,
                 reference_pad_objects: bool = False) -> dict[str, np.ndarray]:
    """Queries (B,) with their best cells, objects in stored order. See the module docstring."""
    poses = np.asarray(poses, np.int64)
    return query_batch(data, poses, data.pose_cell[poses], data.hint_object[poses], valid, rng,
                       tokens=tokens, num_points=num_points, max_objects=max_objects,
                       first=None, shuffle_hints=shuffle_hints, flip=flip,
                       reference_pad_objects=reference_pad_objects)


def fine_batch(data: SplitData, poses: np.ndarray, valid: np.ndarray, rng: np.random.Generator,
               *, tokens: text.HintTokens, num_points: int = 256, max_objects: int = 16,
               cells: Optional[np.ndarray] = None, order: str = "matched_first",
               pmc: Optional[PMC] = None, pmc_prob: float = 0.0, shuffle_hints: bool = False,
               flip: bool = False, reference_pad_objects: bool = False) -> dict[str, np.ndarray]:
    """Queries (B,) with a cell each: the best cell, a PMC neighbour, or explicit ``cells`` (B,).

    ``cells`` (e.g. retrieved top-k cells at evaluation) show the hint matching only where the cell
    is the best cell. ``order`` "matched_first" | "stored".
    """
    if order not in ("matched_first", "stored"):
        raise ValueError(f"order must be 'matched_first' or 'stored', got {order!r}")
    poses = np.asarray(poses, np.int64)
    b = len(poses)
    if cells is not None:
        cells = np.asarray(cells, np.int64)
        best = cells == data.pose_cell[poses]
        matching = np.where(best[:, None], data.hint_object[poses], -1)
    elif pmc is not None and pmc_prob > 0:
        apply, u = rng.random(b) < pmc_prob, rng.random(b)
        picks = [pmc.choose(q, a, x) for q, a, x in zip(poses, apply, u)]
        cells = np.array([c for c, _ in picks], np.int64)
        matching = np.stack([mt for _, mt in picks]) if b else data.hint_object[poses]
    else:
        cells, matching = data.pose_cell[poses].astype(np.int64), data.hint_object[poses]
    return query_batch(data, poses, cells, matching, valid, rng, tokens=tokens,
                       num_points=num_points, max_objects=max_objects,
                       first=matching if order == "matched_first" else None,
                       shuffle_hints=shuffle_hints, flip=flip,
                       reference_pad_objects=reference_pad_objects)


def query_batch(data: SplitData, poses: np.ndarray, cells: np.ndarray, matching: np.ndarray,
                valid: np.ndarray, rng: np.random.Generator, *, tokens: text.HintTokens,
                num_points: int, max_objects: int, first: Optional[np.ndarray],
                shuffle_hints: bool, flip: bool, reference_pad_objects: bool
                ) -> dict[str, np.ndarray]:
    """Shared assembly of coarse and fine batches (poses (B,) shown with cells (B,))."""
    b = len(poses)
    cells = np.asarray(cells, np.int64)
    perm = np.argsort(rng.random((b, sm.NUM_HINTS)), axis=1) if shuffle_hints else None
    flip_x = rng.random(b) < 0.5 if flip else None
    flip_y = rng.random(b) < 0.5 if flip else None
    slots = cell_slots(data, cells, max_objects, first)
    batch = object_block(data, slots, num_points, rng, reference_pad_objects=reference_pad_objects)
    batch.update(hint_block(data, poses, tokens, slots, np.asarray(matching, np.int64), perm=perm,
                            flip_x=flip_x, flip_y=flip_y))
    batch["pose_xy"] = pose_in_cell(data, poses, cells).astype(np.float32)
    if flip:
        flip_objects(batch, flip_x, flip_y)
    batch.update(cell_index=cells.astype(np.int32), pose_index=poses.astype(np.int32),
                 valid=np.asarray(valid, bool))
    return batch


def cells_batch(data: SplitData, cells: np.ndarray, valid: np.ndarray, rng: np.random.Generator,
                *, num_points: int = 256, max_objects: int = 28,
                reference_pad_objects: bool = False) -> dict[str, np.ndarray]:
    """Database cells (B,), objects in stored order: the object block, ``cell_index``, ``valid``."""
    cells = np.asarray(cells, np.int64)
    batch = object_block(data, cell_slots(data, cells, max_objects), num_points, rng,
                         reference_pad_objects=reference_pad_objects)
    batch.update(cell_index=cells.astype(np.int32), valid=np.asarray(valid, bool))
    return batch


def objects_batch(data: SplitData, objects: np.ndarray, valid: np.ndarray,
                  rng: np.random.Generator, *, num_points: int = 256) -> dict[str, np.ndarray]:
    """Single objects (B,) for PointNet pretraining: xyz, rgb (B, P, 3), labels (B,), valid."""
    objects = np.asarray(objects, np.int64)
    xyz, rgb = sample_points(data, objects, num_points, rng)
    return {"xyz": xyz, "rgb": rgb, "object_label": data.obj_label[objects].astype(np.int32),
            "object_color_label": data.obj_color_label[objects].astype(np.int32),
            "object_index": objects.astype(np.int32), "valid": np.asarray(valid, bool)}


# ----------------------------------------------------------------------------- iterators

class BatchIterator:
    """Deterministic, resumable batches of one kind over a SplitData (see the module docstring).

    Args:
      data: the split.
      kind: "coarse" | "fine" | "cells" | "objects".
      batch_size: B.
      seed: base seed of the order and of all per-batch randomness.
      shuffle: permute the items every epoch.
      augment: training augmentations with the kind's reference defaults (see module docstring);
        ``shuffle_hints`` / ``flip`` / ``pmc_prob`` override them when given.
      tokenizer: the word tokenizer (required for "coarse" / "fine").
      max_tokens: T.
      num_points: P.
      max_objects: M (default 28 coarse / cells, 16 fine).
      drop_last: drop the last partial batch instead of padding it with ``valid`` False rows.
      num_epochs: stop after this many epochs (None: forever).
      fine_order: "stored" (default: the order evaluation sees) | "matched_first" (the reference's
        training order: hint-matched objects first, which leaks the matching to order-sensitive
        models).
      pmc_threshold, count_threshold, pmc_tol: PMC settings (reference 0.4, 1, 1e-7).
      reference_pad_objects: fill padding slots with reference "pad" objects.
      rows: ``(start, stop)``: yield only these rows of each batch (a process's share of the
        global batch in a multi-process run). The batch is built whole and then cut, so every
        split of it gives the same rows and the same randomness as one process would; the
        host work is not divided yet.
    """

    def __init__(self, data: SplitData, kind: str, batch_size: int, *, seed: int = 0,
                 shuffle: bool = False, augment: bool = False,
                 tokenizer: Optional[text.WordTokenizer] = None, max_tokens: int = 12,
                 num_points: int = 256, max_objects: Optional[int] = None,
                 drop_last: bool = False, num_epochs: Optional[int] = None,
                 shuffle_hints: Optional[bool] = None, flip: Optional[bool] = None,
                 pmc_prob: Optional[float] = None, pmc_threshold: float = 0.4,
                 count_threshold: int = 1, pmc_tol: float = 1e-7,
                 fine_order: Optional[str] = None, reference_pad_objects: bool = False,
                 rows: Optional[tuple[int, int]] = None):
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
        if batch_size < 1:
            raise ValueError("batch_size must be positive")
        self.data, self.kind, self.batch_size = data, kind, int(batch_size)
        self.seed, self.shuffle, self.drop_last, self.num_epochs = (
            int(seed), bool(shuffle), bool(drop_last), num_epochs)
        self.num_points = int(num_points)
        self.max_objects = max_objects if max_objects is not None else DEFAULT_MAX_OBJECTS.get(kind)
        self.reference_pad_objects = reference_pad_objects
        coarse_aug, fine_aug = augment and kind == "coarse", augment and kind == "fine"
        self.shuffle_hints = coarse_aug if shuffle_hints is None else bool(shuffle_hints)
        self.flip = coarse_aug if flip is None else bool(flip)
        self.pmc_prob = (0.5 if fine_aug else 0.0) if pmc_prob is None else float(pmc_prob)
        self.fine_order = fine_order or "stored"
        self.pmc = (PMC(data, threshold=pmc_threshold, count_threshold=count_threshold, tol=pmc_tol)
                    if kind == "fine" and self.pmc_prob > 0 else None)
        self.tokens = None
        if kind in ("coarse", "fine"):
            if tokenizer is None:
                raise ValueError(f"kind {kind!r} needs a tokenizer (text.WordTokenizer.build of the "
                                 "training sentences, SplitData.sentences())")
            self.tokens = text.HintTokens.from_tokenizer(tokenizer, max_tokens)
        self.num_items = {"coarse": data.num_poses, "fine": data.num_poses,
                          "cells": data.num_cells, "objects": data.num_objects}[kind]
        if self.num_items == 0:
            raise ValueError(f"split {data.split!r} has no items for kind {kind!r}")
        full, rest = divmod(self.num_items, self.batch_size)
        self.batches_per_epoch = full + (1 if rest and not self.drop_last else 0)
        if self.batches_per_epoch == 0:
            raise ValueError(f"batch_size {batch_size} > {self.num_items} items with drop_last")
        self.epoch, self.batch = 0, 0
        self._order_epoch, self._order = -1, None
        if rows is not None and not 0 <= rows[0] < rows[1] <= self.batch_size:
            raise ValueError(f"rows {rows} are not a range of the batch of {self.batch_size}")
        self.rows = rows

    # --------------------------------------------------------------------- state

    def _fingerprint(self) -> dict[str, Any]:
        return {"kind": self.kind, "seed": self.seed, "batch_size": self.batch_size,
                "num_items": self.num_items}

    def state(self) -> dict[str, Any]:
        """JSON-serializable position: the next batch to be produced is (epoch, batch)."""
        return {"epoch": self.epoch, "batch": self.batch, **self._fingerprint()}

    def restore(self, state: dict[str, Any]) -> None:
        for k, v in self._fingerprint().items():
            if k in state and state[k] != v:
                raise ValueError(f"iterator state is for {k}={state[k]!r}, this iterator has {v!r}")
        epoch, batch = int(state["epoch"]), int(state["batch"])
        if not 0 <= batch <= self.batches_per_epoch:
            raise ValueError(f"batch {batch} out of range 0..{self.batches_per_epoch}")
        self.epoch, self.batch = epoch, batch

    # --------------------------------------------------------------------- iteration

    def order(self, epoch: int) -> np.ndarray:
        """Item order of an epoch (cached for the current one)."""
        if self._order_epoch != epoch:
            self._order = (np.random.default_rng([self.seed, epoch, 0]).permutation(self.num_items)
                           if self.shuffle else np.arange(self.num_items))
            self._order_epoch = epoch
        return self._order

    def make_batch(self, epoch: int, i: int) -> dict[str, np.ndarray]:
        """Batch ``i`` of ``epoch`` (pure function of the settings, seed, epoch and i)."""
        items = self.order(epoch)[i * self.batch_size:(i + 1) * self.batch_size]
        valid = np.ones(self.batch_size, bool)
        valid[len(items):] = False
        items = np.concatenate([items, np.full(self.batch_size - len(items), items[0])])
        rng = np.random.default_rng([self.seed, epoch, 1, i])
        common = dict(num_points=self.num_points)
        if self.kind == "coarse":
            return coarse_batch(self.data, items, valid, rng, tokens=self.tokens,
                                max_objects=self.max_objects, shuffle_hints=self.shuffle_hints,
                                flip=self.flip, reference_pad_objects=self.reference_pad_objects,
                                **common)
        if self.kind == "fine":
            return fine_batch(self.data, items, valid, rng, tokens=self.tokens,
                              max_objects=self.max_objects, order=self.fine_order, pmc=self.pmc,
                              pmc_prob=self.pmc_prob, shuffle_hints=self.shuffle_hints,
                              flip=self.flip, reference_pad_objects=self.reference_pad_objects,
                              **common)
        if self.kind == "cells":
            return cells_batch(self.data, items, valid, rng, max_objects=self.max_objects,
                               reference_pad_objects=self.reference_pad_objects, **common)
        return objects_batch(self.data, items, valid, rng, **common)

    def __iter__(self) -> "BatchIterator":
        return self

    def __next__(self) -> dict[str, np.ndarray]:
        if self.batch >= self.batches_per_epoch:
            self.epoch, self.batch = self.epoch + 1, 0
        if self.num_epochs is not None and self.epoch >= self.num_epochs:
            raise StopIteration
        out = self.make_batch(self.epoch, self.batch)
        self.batch += 1
        if self.rows is not None:
            out = {k: v[self.rows[0]:self.rows[1]] for k, v in out.items()}
        return out


_END = object()


class Prefetch:
    """Runs an iterator with ``state()`` / ``restore()`` in a background thread, ``depth`` ahead.

    Order and exceptions are preserved (an exception in the producer is raised by ``next`` at its
    position in the stream). ``state()`` is the wrapped iterator's state after the last batch
    handed out, not after the ones prefetched, so saving it with a checkpoint resumes exactly.
    """

    def __init__(self, iterator, depth: int = 2):
        if depth < 1:
            raise ValueError("depth must be at least 1")
        self.iterator, self.depth = iterator, depth
        self._state = iterator.state()
        self._start()

    def _start(self) -> None:
        self._queue: queue.Queue = queue.Queue(maxsize=self.depth)
        self._stop = threading.Event()
        self._done = False
        self._thread = threading.Thread(target=self._produce, args=(self._queue, self._stop),
                                        daemon=True, name="mambaplace-prefetch")
        self._thread.start()

    def _produce(self, q: queue.Queue, stop: threading.Event) -> None:
        def put(item) -> bool:
            while not stop.is_set():
                try:
                    q.put(item, timeout=0.1)
                    return True
                except queue.Full:
                    continue
            return False

        try:
            while not stop.is_set():
                try:
                    batch = next(self.iterator)
                except StopIteration:
                    put((_END, None))
                    return
                if not put((batch, self.iterator.state())):
                    return
        except BaseException as e:  # handed to the consumer in stream order
            put((e, None))

    def __iter__(self) -> "Prefetch":
        return self

    def __next__(self) -> dict[str, np.ndarray]:
        if self._done:
            raise StopIteration
        item, state = self._queue.get()
        if item is _END:
            self._done = True
            raise StopIteration
        if isinstance(item, BaseException):
            self._done = True
            raise item
        self._state = state
        return item

    def state(self) -> dict[str, Any]:
        return dict(self._state)

    def restore(self, state: dict[str, Any]) -> None:
        """Stop the producer, restore the wrapped iterator, and start prefetching again."""
        self.close()
        self.iterator.restore(state)
        self._state = self.iterator.state()
        self._start()

    def close(self) -> None:
        self._stop.set()
        self._thread.join()

    def __enter__(self) -> "Prefetch":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
