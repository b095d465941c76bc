"""The reference evaluation pipeline (docs/reference.md, D) over one split of a trained work dir.

1. Database = every cell of the split (test: its 3 scenes pooled), queries = every pose; cells
   and queries are embedded by the coarse model, scores are dot products of the L2-normalized
   embeddings, and each query keeps its top K = max(eval.top_k) cells (10; fewer when the split
   has fewer cells).
2. Retrieval recall@k (k in eval.retrieval_k): the query's best cell is among the first k.
3. With a fine checkpoint: the fine model regresses the position in each of a query's K
   retrieved cells (objects in stored order, the first ``max_objects_fine``; docs/reference.md, B.6 top-k
   evaluation); world position = ``bbox_w[:2] + pred * cell_size``; distance to ``pose_w[:2]``,
   infinite for a cell of another scene; localization recall@(k, eps) = some of the first k is
   within eps metres (k in eval.localization_k, eps in eval.thresholds_m).
4. ``fine_mean_error_m``: the mean distance in metres between the pose and the fine prediction
   in the pose's GROUND-TRUTH best cell (objects in stored order as in step 3, so no
   ground-truth object order). This isolates the fine stage from retrieval; divided by the cell
   size it is the quantity of the paper's Table III (which the reference computes with the
   matched-objects-first order of its validation loader, so it is not numerically the same).

Batching of the fine stage: the (query, cell) pairs are flattened query-major and cut into
fixed-shape batches of ``eval.batch_size`` pairs, except for a fine model that mixes the batch
axis (``mambaplace_release`` with ``reference_quirks``, whose Mamba scans across the batch as
the release does; docs/reference.md, B.5): then each batch is exactly one query's K candidates in
retrieval order, as the reference ``run_fine`` feeds them.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Optional

import numpy as np
from tqdm.auto import tqdm

from mambaplace_jax.data import batching, text
from mambaplace_jax.data.split_view import SplitData
from mambaplace_jax.eval import embed, metrics
from mambaplace_jax.eval.guards import check_finite
from mambaplace_jax.eval.workdir import StageModel, TrainedWorkdir
from mambaplace_jax.workdir import hint_features
from mambaplace_jax.parallel import data_mesh


@dataclasses.dataclass
class EvalResult:
    """Everything the tables, the JSON and the plots need.

    Attributes (Q queries, C cells, K = min(max(top_k), C) retrieved cells, D embedding width):
      split, num_queries, num_cells.
      retrieval_recall: {"k": recall} for eval.retrieval_k.
      retrieval_curve: (K,) retrieval recall at k = 1..K.
      top: (Q, K) int retrieved cell indices, best first.
      text_emb (Q, D), cell_emb (C, D): coarse embeddings.
      pose_cell: (Q,) ground-truth best cell per query.
      With a fine checkpoint (else None): pred_w (Q, K, 2) predicted world x/y per candidate;
      same_scene (Q, K) bool; localization_recall {"k": {"eps": recall}}; localization_curve
      {"eps": (K,) recall at k = 1..K}; fine_mean_error_m (float); gt_pred_w (Q, 2).
    """

    split: str
    num_queries: int
    num_cells: int
    retrieval_recall: dict
    retrieval_curve: np.ndarray
    top: np.ndarray
    text_emb: np.ndarray
    cell_emb: np.ndarray
    pose_cell: np.ndarray
    pred_w: Optional[np.ndarray] = None
    same_scene: Optional[np.ndarray] = None
    localization_recall: Optional[dict] = None
    localization_curve: Optional[dict] = None
    fine_mean_error_m: Optional[float] = None
    gt_pred_w: Optional[np.ndarray] = None

    def to_json(self) -> dict:
        """The ``mambaplace evaluate --json`` object (localization keys only with a fine model)."""
        out = {"split": self.split, "num_queries": self.num_queries, "num_cells": self.num_cells,
               "retrieval_recall": dict(self.retrieval_recall)}
        if self.localization_recall is not None:
            out["localization_recall"] = {k: dict(v) for k, v in self.localization_recall.items()}
            out["fine_mean_error_m"] = float(self.fine_mean_error_m)
        return out


def mixes_batch_axis(config) -> bool:
    """True for the fine model whose output depends on other rows of its batch (docs/reference.md, B.5)."""
    return bool(config.model.reference_quirks) and config.model.family == "mambaplace_release"


def cells_to_world(data: SplitData, cells: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """World x/y (..., 2) of cell-normalized predictions (..., 2) in cells (...): docs/reference.md, D."""
    bbox = data.cell_bbox_w[cells]
    return bbox[..., :2] + np.asarray(pred, np.float64) * data.cell_size[cells][..., None]


def predict_fine(fine: StageModel, data: SplitData, tokenizer: text.WordTokenizer,
                 poses: np.ndarray, cells: np.ndarray, *, batch_size: int,
                 features: Optional[Callable] = None, seed: int = 0,
                 progress: bool = False) -> np.ndarray:
    """Fine predictions (N, 2), cell-normalized, for explicit (pose, cell) pairs (N,), (N,).

    Pairs are cut in order into batches of ``batch_size`` (the last one padded with invalid rows);
    point sampling of batch i draws from ``default_rng([seed, 2, i])``.
    """
    config = fine.config
    poses, cells = np.asarray(poses, np.int64), np.asarray(cells, np.int64)
    n = len(poses)
    tokens = text.HintTokens.from_tokenizer(tokenizer, config.data.token_len)
    mesh = data_mesh(batch_size)
    enc = fine.encoder(mesh)
    out = np.empty((n, 2), np.float32)
    starts = range(0, n, batch_size)
    for i, s in enumerate(tqdm(starts, desc="fine", unit="batch", disable=not progress or None,
                               leave=False)):
        idx = np.arange(s, s + batch_size)
        valid = idx < n
        idx = np.where(valid, idx, s)
        batch = batching.fine_batch(
            data, poses[idx], valid, np.random.default_rng([seed, 2, i]), tokens=tokens,
            num_points=config.data.num_points, max_objects=config.data.max_objects_fine,
            cells=cells[idx], order="stored",
            reference_pad_objects=bool(config.model.reference_quirks))
        if features is not None:
            batch = features(batch)
        pred = enc.fine(batch, mesh)
        out[idx[valid]] = pred[valid]
    return out


def run(wd: TrainedWorkdir, data: SplitData, *, progress: bool = False,
        log: Callable[[str], None] = print) -> EvalResult:
    """The full pipeline of the module docstring on one split."""
    config = wd.config
    bs = config.eval.batch_size
    enc = wd.coarse.encoder(data_mesh(bs))
    coarse_features = hint_features(config)
    log(f"embedding {data.num_cells} cells and {data.num_poses} queries of split {data.split!r}")
    ret = embed.evaluate_retrieval(enc, data, config, wd.tokenizer, features=coarse_features)
    # NaN embeddings rank arbitrarily and break the t-SNE: a broken checkpoint, named.
    check_finite(ret["cell_emb"], "cell embeddings", wd.coarse, wd.path)
    check_finite(ret["text_emb"], "text embeddings", wd.coarse, wd.path)
    top = ret["top"]
    k_max = top.shape[1]
    curve = metrics.retrieval_recall(top, data.pose_cell, range(1, k_max + 1))
    res = EvalResult(split=data.split, num_queries=data.num_poses, num_cells=data.num_cells,
                     retrieval_recall=ret["retrieval_recall"],
                     retrieval_curve=np.array([curve[str(k)] for k in range(1, k_max + 1)]),
                     top=top, text_emb=ret["text_emb"], cell_emb=ret["cell_emb"],
                     pose_cell=np.asarray(data.pose_cell))
    if wd.fine is None:
        return res

    fc = wd.fine.config
    fine_features = hint_features(fc) if fc.model.text.to_dict() != config.model.text.to_dict() \
        else coarse_features
    q = data.num_poses
    fine_bs = k_max if mixes_batch_axis(fc) else fc.eval.batch_size
    log(f"fine stage on {q} x {k_max} retrieved cells (+ {q} ground-truth cells)")
    poses = np.repeat(np.arange(q), k_max)
    pred = predict_fine(wd.fine, data, wd.tokenizer, poses, top.reshape(-1), batch_size=fine_bs,
                        features=fine_features, seed=fc.seed, progress=progress)
    check_finite(pred, "positions", wd.fine, wd.path)
    pred_w = cells_to_world(data, top, pred.reshape(q, k_max, 2))
    same_scene = data.cell_scene[top] == data.pose_scene[:, None]
    pose_w = data.pose_w[:, :2]
    ks, eps = list(config.eval.localization_k), list(config.eval.thresholds_m)
    loc = metrics.localization_recall(pred_w, pose_w, same_scene, ks, eps)
    loc_curve = metrics.localization_recall(pred_w, pose_w, same_scene, range(1, k_max + 1), eps)

    # The ground-truth cell, for the fine stage's own error. With a batch-mixing model each
    # query is fed alone (a batch of one).
    gt_cells = np.asarray(data.pose_cell, np.int64)
    gt = predict_fine(wd.fine, data, wd.tokenizer, np.arange(q), gt_cells,
                      batch_size=1 if mixes_batch_axis(fc) else fc.eval.batch_size,
                      features=fine_features, seed=fc.seed + 1, progress=progress)
    check_finite(gt, "positions", wd.fine, wd.path)
    gt_w = cells_to_world(data, gt_cells, gt)
    res.pred_w, res.same_scene, res.localization_recall = pred_w, same_scene, loc
    res.localization_curve = {e: np.array([loc_curve[str(k)][e] for k in range(1, k_max + 1)])
                              for e in loc_curve["1"]}
    res.gt_pred_w = gt_w
    res.fine_mean_error_m = float(np.linalg.norm(gt_w - pose_w, axis=-1).mean())
    return res
