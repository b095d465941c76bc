"""Evaluation metrics exactly as the reference pipeline (reference D)."""

from __future__ import annotations

from typing import Sequence

import numpy as np


def top_k_cells(text_emb: np.ndarray, cell_emb: np.ndarray, k: int) -> np.ndarray:
    """Indices (Q, k) of the cells with the highest dot-product score for each query, best first.

    Ties are broken by the lower cell index (stable), so results do not depend on the BLAS.
    """
    scores = np.asarray(text_emb, np.float32) @ np.asarray(cell_emb, np.float32).T
    k = min(k, scores.shape[1])
    return np.argsort(-scores, axis=1, kind="stable")[:, :k]


def retrieval_recall(top: np.ndarray, gt_cell: np.ndarray, ks: Sequence[int] = (1, 3, 5)
                     ) -> dict[str, float]:
    """Fraction of queries whose best-cell index is among the first k retrieved (exact hit)."""
    hit = top == np.asarray(gt_cell)[:, None]
    return {str(k): float(hit[:, :k].any(axis=1).mean()) if len(hit) else 0.0 for k in ks}


def localization_recall(pred_w: np.ndarray, pose_w: np.ndarray, same_scene: np.ndarray,
                        ks: Sequence[int] = (1, 5, 10), threshs: Sequence[float] = (5, 10, 15)
                        ) -> dict[str, dict[str, float]]:
    """Recall@(k, eps): some of the first k candidates lies within eps metres (x/y) of the pose.

    Args:
      pred_w: (Q, K, 2) predicted world x/y per retrieved cell, in retrieval order.
      pose_w: (Q, 2) true world x/y.
      same_scene: (Q, K) bool; candidates from another scene count as infinitely far.
    """
    d = np.linalg.norm(np.asarray(pred_w) - np.asarray(pose_w)[:, None, :], axis=-1)
    d = np.where(same_scene, d, np.inf)
    out = {}
    for k in ks:
        best = d[:, :k].min(axis=1) if d.shape[1] else np.full(len(d), np.inf)
        out[str(k)] = {f"{t:g}": float((best <= t).mean()) if len(d) else 0.0 for t in threshs}
    return out
