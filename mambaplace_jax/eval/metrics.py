"""Evaluation metrics exactly as the reference pipeline (docs/reference.md, D)."""

from __future__ import annotations

from typing import Sequence

import numpy as np


def top_k_cells(text_emb: np.ndarray, cell_emb: np.ndarray, k: int, *,
                block: int = 1024) -> np.ndarray:
    """Indices (Q, k) of the cells with the highest dot-product score for each query, best first.

    Ties are broken by the lower cell index (stable), so results do not depend on the BLAS.
    Queries go ``block`` at a time, so memory is ``block`` x C scores, not Q x C (each row's
    scores and sort are those of the whole matrix).
    """
    text_emb = np.asarray(text_emb, np.float32)
    cell_emb = np.asarray(cell_emb, np.float32)
    k = min(k, cell_emb.shape[0])
    out = np.empty((text_emb.shape[0], k), np.int64)
    for s in range(0, text_emb.shape[0], block):
        scores = text_emb[s:s + block] @ cell_emb.T
        out[s:s + block] = np.argsort(-scores, axis=1, kind="stable")[:, :k]
    return out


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


def scene_retrieval_recall(text_emb: np.ndarray, cell_emb: np.ndarray, gt_cell: np.ndarray,
                           query_scene: np.ndarray, cell_scene: np.ndarray, k: int = 5) -> float:
    """Fraction of queries whose best cell is among the top k of the cells of the query's scene."""
    scores = np.asarray(text_emb, np.float32) @ np.asarray(cell_emb, np.float32).T
    scores = np.where(np.asarray(query_scene)[:, None] == np.asarray(cell_scene)[None, :],
                      scores, -np.inf)
    own = scores[np.arange(len(scores)), np.asarray(gt_cell)]
    # rank of the true cell = number of cells scoring strictly higher (ties count for the query)
    rank = (scores > own[:, None]).sum(axis=1)
    return float((rank < k).mean()) if len(rank) else 0.0


def participation_ratio(emb: np.ndarray) -> float:
    """(sum of covariance eigenvalues)^2 / sum of their squares: the effective number of
    dimensions the embeddings use (1 = all on a line, D = isotropic)."""
    x = np.asarray(emb, np.float64)
    if len(x) < 2:
        return 0.0
    lam = np.square(np.linalg.svd(x - x.mean(0), compute_uv=False))
    return float(lam.sum() ** 2 / max(np.square(lam).sum(), 1e-300))


def embedding_diagnostics(text_emb: np.ndarray, cell_emb: np.ndarray, gt_cell: np.ndarray
                          ) -> dict[str, float]:
    """Geometry of an L2-normalized text / cell embedding space.

    ``pos_cos``: mean cosine of a text with its own cell; ``text_cos``: mean cosine between two
    different texts (near 1 = collapsed); ``text_pr`` / ``cell_pr``: participation ratios.
    A model that fits the in-batch loss but does not rank the map shows a low ``pos_cos``.
    """
    t, c = np.asarray(text_emb, np.float64), np.asarray(cell_emb, np.float64)
    n = len(t)
    pos = float(np.mean(np.sum(t * c[np.asarray(gt_cell)], axis=1))) if n else 0.0
    total = np.square(t.sum(0)).sum() - np.square(t).sum()
    off = float(total / (n * (n - 1))) if n > 1 else 0.0
    return {"pos_cos": pos, "text_cos": off, "text_pr": participation_ratio(t),
            "cell_pr": participation_ratio(c)}
