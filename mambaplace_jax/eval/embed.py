"""Eval-mode model functions over a trained state, and the retrieval evaluation of a split."""

from __future__ import annotations

import math
from typing import Callable, Optional

import jax
import numpy as np

from mambaplace_jax.data import batching, text
from mambaplace_jax.data.split_view import SplitData
from mambaplace_jax.eval import metrics
from mambaplace_jax.models import merge
from mambaplace_jax.models.object_encoder import slots_transform
from mambaplace_jax.parallel import data_mesh, shard_batch


class Encoder:
    """Jitted eval-mode ``encode_text`` / ``encode_cells`` / ``fine`` of one state.

    Each compiles once per batch shape; running BatchNorm statistics, no dropout.
    """

    def __init__(self, graphdef, params, rest):
        self.params, self.rest = params, rest

        def method(name):
            def run(params, rest, batch):
                model = merge(graphdef, params, rest)
                fn = getattr(model, name) if name else model
                return fn(batch, train=False, rng=None)
            return jax.jit(run)

        self._text, self._cells, self._fine = method("encode_text"), method("encode_cells"), method(None)

    def _run(self, fn, batch, mesh):
        return np.asarray(fn(self.params, self.rest, shard_batch(batch, mesh)))

    def encode_text(self, batch, mesh):
        return self._run(self._text, batch, mesh)

    def encode_cells(self, batch, mesh):
        return self._run(self._cells, batch, mesh)

    def fine(self, batch, mesh):
        return self._run(self._fine, batch, mesh)


def _iterate(it: batching.BatchIterator, features: Optional[Callable]):
    for _ in range(it.batches_per_epoch):
        batch = next(it)
        yield features(batch) if features is not None else batch


def embed_cells(enc: Encoder, data: SplitData, config, *, seed: int = 0) -> np.ndarray:
    """Cell embeddings (C, D) of every cell of the split, in order (the retrieval database)."""
    bs = config.eval.batch_size
    mesh = data_mesh(bs)
    it = batching.BatchIterator(data, "cells", bs, seed=seed, num_points=config.data.num_points,
                                max_objects=config.data.max_objects_coarse)
    return np.concatenate([enc.encode_cells(b, mesh)[b["valid"]]
                           for b in _iterate(it, slots_transform(config.model, "coarse",
                                                                 bucket=math.lcm(64, mesh.size)))])


def embed_texts(enc: Encoder, data: SplitData, config, tokenizer, poses: np.ndarray, *,
                features: Optional[Callable] = None) -> np.ndarray:
    """Text embeddings (N, D) of the given poses (N,) of the split, unaugmented, in order."""
    bs = config.eval.batch_size
    mesh = data_mesh(bs)
    tokens = text.HintTokens.from_tokenizer(tokenizer, config.data.token_len)
    poses = np.asarray(poses, np.int64)
    out = []
    for s in range(0, len(poses), bs):
        idx = np.arange(s, s + bs)
        valid = idx < len(poses)
        b = batching.coarse_batch(data, poses[np.where(valid, idx, s)], valid,
                                  np.random.default_rng([s]), tokens=tokens,
                                  num_points=config.data.num_points,
                                  max_objects=config.data.max_objects_coarse)
        b = features(b) if features is not None else b
        out.append(enc.encode_text(b, mesh)[valid])
    return np.concatenate(out) if out else np.zeros((0, 0), np.float32)


def embed_split(enc: Encoder, data: SplitData, config, tokenizer, *,
                features: Optional[Callable] = None, seed: int = 0):
    """Cell embeddings (C, D) of every cell and text embeddings (Q, D) of every pose, in order."""
    cells = embed_cells(enc, data, config, seed=seed)
    return cells, embed_texts(enc, data, config, tokenizer, np.arange(data.num_poses),
                              features=features)


def scene_recall(enc: Encoder, data: SplitData, config, tokenizer, poses: np.ndarray, *,
                 k: int = 5, features: Optional[Callable] = None) -> float:
    """R@k of the given poses ranked against the cells of their own scene (e.g. a fixed sample
    of the training split: does the model rank the map it is trained on?)."""
    cells = embed_cells(enc, data, config)
    texts = embed_texts(enc, data, config, tokenizer, poses, features=features)
    return metrics.scene_retrieval_recall(texts, cells, data.pose_cell[poses],
                                          data.pose_scene[poses], data.cell_scene, k)


def evaluate_retrieval(enc: Encoder, data: SplitData, config, tokenizer, *,
                       features: Optional[Callable] = None) -> dict:
    """Retrieval recall@k by exact best-cell hit (docs/reference.md, D), plus what later stages reuse."""
    cell_emb, text_emb = embed_split(enc, data, config, tokenizer, features=features,
                                     seed=config.seed)
    top = metrics.top_k_cells(text_emb, cell_emb, max(config.eval.top_k))
    return {"retrieval_recall": metrics.retrieval_recall(top, data.pose_cell, config.eval.retrieval_k),
            "top": top, "cell_emb": cell_emb, "text_emb": text_emb}
