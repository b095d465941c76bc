"""Training augmentations: hint direction flips and prototype-based map cloning.

What the reference does: docs/reference.md, C.1 and C.4.

Flips and hint shuffles are applied by ``batching`` on whole batches; this module holds the
direction tables and the PMC neighbour search, which depends only on the data and is therefore
computed once per pose and cached (the random part is only whether and which neighbour).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mambaplace_jax.data import scene as sm
from mambaplace_jax.data.split_view import SplitData


def _swap(a: str, b: str) -> np.ndarray:
    names = [b if d == a else a if d == b else d for d in sm.DIRECTIONS]
    return np.array([sm.DIRECTIONS.index(n) for n in names], np.int32)


# direction index -> direction index after x <- 1 - x (east <-> west) / y <- 1 - y (north <-> south).
FLIP_X_DIRECTION = _swap("east", "west")
FLIP_Y_DIRECTION = _swap("north", "south")


@dataclasses.dataclass(frozen=True)
class PMCCandidates:
    """Kept neighbours of one pose: cells (K,) global, prob (K,) ∝ 1/d², matching (K, 6) global
    object index re-found for each hint in that cell (-1 when not re-found)."""

    cells: np.ndarray
    prob: np.ndarray
    matching: np.ndarray


class PMC:
    """Prototype-based map cloning (docs/reference.md, C.4, T2L ``poses.py`` ``Kitti360FineDataset``).

    A neighbour ``n`` of the pose's best cell is kept when (i) the Chebyshev distance between the
    pose and ``n``'s centre, over ``n``'s bbox width, is < ``threshold`` and (ii) at most
    ``count_threshold`` of the 6 hints are not re-found in ``n``. Re-found (greedy, hint order,
    first object in stored order, each object at most once): same label and
    ``|offset_closest - (p_n - closest_point(p_n))[:2]| < tol`` where ``p_n`` is the pose
    normalized in ``n`` (3-D) and the closest point is 3-D, as in the reference.

    Note: the reference compares float64 pickled points; this store holds float32 points, whose
    rounding (~6e-8 per unit) can push a truly identical offset past 1e-7; ``tol`` is exposed.
    """

    def __init__(self, data: SplitData, *, threshold: float = 0.4, count_threshold: int = 1,
                 tol: float = 1e-7):
        self.data, self.threshold, self.count_threshold, self.tol = (
            data, threshold, count_threshold, tol)
        self._cache: dict[int, PMCCandidates] = {}

    def candidates(self, q: int) -> PMCCandidates:
        q = int(q)
        if q not in self._cache:
            self._cache[q] = self._find(q)
        return self._cache[q]

    def _find(self, q: int) -> PMCCandidates:
        d = self.data
        pose_w = d.pose_w[q]
        cells, dist, matchings = [], [], []
        for n in d.cell_neighbors[d.pose_cell[q]]:
            if n < 0:
                continue
            bbox = d.cell_bbox_w[n]
            width = bbox[3] - bbox[0]
            center = (bbox[:3] + bbox[3:]) / 2
            if np.max(np.abs(pose_w[:2] - center[:2]) / width) >= self.threshold:
                continue
            matching = self.refind(q, int(n))
            if (matching < 0).sum() <= self.count_threshold:
                cells.append(int(n))
                dist.append(np.linalg.norm((pose_w[:2] - center[:2]) / width))
                matchings.append(matching)
        if not cells:
            return PMCCandidates(np.zeros(0, np.int64), np.zeros(0), np.zeros((0, sm.NUM_HINTS),
                                                                              np.int64))
        w = 1.0 / np.maximum(np.array(dist), 1e-12) ** 2
        return PMCCandidates(np.array(cells), w / w.sum(), np.stack(matchings))

    def refind(self, q: int, c: int) -> np.ndarray:
        """Global object index in cell ``c`` re-found for each hint of pose ``q`` (6,), -1 if none."""
        d = self.data
        bbox = d.cell_bbox_w[c]
        p = (d.pose_w[q] - bbox[:3]) / (bbox[3] - bbox[0])
        objs = np.arange(d.cell_obj_start[c], d.cell_obj_start[c + 1])
        offsets: dict[int, np.ndarray] = {}  # object -> (p - closest point)[:2], computed lazily
        used: set[int] = set()
        out = np.full(sm.NUM_HINTS, -1, np.int64)
        for k in range(sm.NUM_HINTS):
            for o in objs[d.obj_label[objs] == d.hint_label[q, k]]:
                if int(o) in used:
                    continue
                if int(o) not in offsets:
                    xyz, _ = d.object_points(int(o))
                    cp = xyz[np.argmin(np.linalg.norm(xyz.astype(np.float64) - p, axis=1))]
                    offsets[int(o)] = (p - cp)[:2]
                if np.linalg.norm(d.hint_offset_closest[q, k] - offsets[int(o)]) < self.tol:
                    out[k] = o
                    used.add(int(o))
                    break
        return out

    def choose(self, q: int, apply: bool, u: float) -> tuple[int, np.ndarray]:
        """(cell, hint matching (6,) global object or -1) for pose ``q``.

        ``apply`` is the Bernoulli(pmc_prob) draw and ``u`` a uniform [0, 1) draw that picks a kept
        neighbour by inverse CDF; without either (or without kept neighbours) the best cell and the
        stored matching are returned.
        """
        d = self.data
        if apply:
            cand = self.candidates(q)
            if len(cand.cells):
                i = min(int(np.searchsorted(np.cumsum(cand.prob), u, side="right")),
                        len(cand.cells) - 1)
                return int(cand.cells[i]), cand.matching[i]
        return int(d.pose_cell[q]), d.hint_object[q]
