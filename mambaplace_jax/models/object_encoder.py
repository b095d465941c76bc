"""Object (instance) encoder, docs/reference.md, B.1 (``models/object_encoder.py``, same in T2L and MP).

Per object up to four D-dim vectors, each L2-normalized, concatenated in the reference order
class | color | position | num (only the configured ``object_features``), then merged::

    class     PointNet++ features2 (256)        -> mlp_pointnet  get_mlp([256, D])
              or, with ``class_embed`` (the reference's ``--class_embed``), the class label
              -> class_embedding Embedding(23, D) (known classes i+1, 0 = <unk>)
    color     mean rgb of the object (3)        -> color_encoder get_mlp([3, 64, D])
    position  object centre (3)                 -> pos_encoder   get_mlp([3, 64, D])
    num       (raw point count - mean) / std    -> num_encoder   get_mlp([1, 64, D])
    merge     concat (kD)                       -> mlp_merge     get_mlp([kD, D])  (k > 1 only)

As in the reference, PointNet sees zero colours when "color" is not a feature. Unlike the
reference, only the configured branches are built (the others are None; ``torch_names`` ignores
their checkpoint keys); ``class_embedding`` is built only with ``class_embed`` and the reference's
unused ``color_embedding`` never. ``mlp_merge`` is always built, as in the reference.
``class_embed`` reads the object's label instead of its points: it is what makes CPU training
fast (PointNet++ dominates the cost), at the price of using ground-truth classes for the map.

A frozen PointNet++ (``pointnet_frozen``, the config's ``train.pointnet_freeze``) gets no
gradient and runs in eval mode (``frozen_pointnet_features``), so its features are a fixed
function of each object; the coarse training batches then carry them precomputed as
``object_pointnet`` (``models.pointnet_cache``) and PointNet++ does not run at all.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from mambaplace_jax.data.scene import CLASSES, KNOWN_CLASSES
from mambaplace_jax.nn.mlp import MLP
from mambaplace_jax.nn.pointnet import PointNet2, object_slots, training_fps_start

from .common import l2_normalize
from .config import OBJECT_FEATURES, ModelConfig

POINTNET_DIM = 256  # PointNet2 features2
# CLASSES index -> the reference's class_embedding row (alphabetical known classes from 1).
CLASS_EMBED_INDEX = jnp.array([KNOWN_CLASSES.index(c) + 1 for c in CLASSES], jnp.int32)


def runs_pointnet(cfg: ModelConfig) -> bool:
    """Whether the object encoder of ``cfg`` encodes points with PointNet++."""
    return "class" in cfg.object_features and not cfg.class_embed


def slots_transform(cfg: ModelConfig, stage: str, bucket: int = 64, *,
                    pointnet_cached: bool = False):
    """Host-side batch transform adding ``object_slots`` (``nn.pointnet.object_slots``): the
    batch's real objects of valid samples (the model's ``object_rows``) compacted into a multiple
    of ``bucket`` rows, so padded slots cost PointNet++ no arithmetic (one compile per bucket).

    None when the model runs no PointNet++, when every slot is a PointNet row (the fine stage
    with ``reference_quirks``), or with ``pointnet_cached`` (the batches carry the frozen
    features as ``object_pointnet``, so PointNet++ does not run). Only for batches that are whole
    (not one process's rows of a multi-process batch: the slots index the batch they were
    computed on)."""
    if (stage == "pointnet" or not runs_pointnet(cfg) or pointnet_cached
            or (stage == "fine" and cfg.reference_quirks)):
        return None

    def add(batch: dict) -> dict:
        rows = np.asarray(batch["object_mask"], bool)
        if "valid" in batch:
            rows = rows & np.asarray(batch["valid"], bool)[:, None]
        return {**batch, "object_slots": object_slots(rows, bucket)}

    return add


def frozen_pointnet_features(pointnet: PointNet2, xyz: jax.Array, rgb: jax.Array, *,
                             object_mask: jax.Array | None = None,
                             slots: jax.Array | None = None) -> jax.Array:
    """``features2`` of a frozen PointNet++: a fixed function of each object's points.

    Eval mode (running BatchNorm statistics, which therefore never move), FPS from point 0, no
    gradient (``stop_gradient``), and each object its own PointNet group. The last differs from
    the unfrozen path, which runs a cell's objects as one group: there the PointConv self-loop
    (``nn.pointnet.point_conv_neighbors``) of an object's sampled point borrows a point of an
    earlier object of the cell, so even eval-mode features depend on the cell an object is shown
    in and its place there. As its own group, an object is treated as the reference treats the
    first object of a cell, and its features can be computed once (``models.pointnet_cache``).

    Args:
      xyz, rgb: (..., P, 3). object_mask: (...) bool, the objects to compute (others get zeros);
        None = all. slots: ``object_slots`` of ``object_mask`` (flat indices over ``...``).
    Returns:
      (..., 256).
    """
    lead, p = xyz.shape[:-2], xyz.shape[-2]
    n = math.prod(lead)
    mask = None if object_mask is None else object_mask.reshape(n, 1)
    f2 = pointnet(xyz.reshape(n, 1, p, 3), rgb.reshape(n, 1, p, 3), object_mask=mask,
                  slots=slots, train=False)["features2"]
    return jax.lax.stop_gradient(f2.reshape(lead + f2.shape[-1:]))


class ObjectEncoder(nnx.Module):
    """Attribute names are the torch names: ``pointnet``, ``mlp_pointnet``, ``color_encoder``,
    ``pos_encoder``, ``num_encoder``, ``mlp_merge``."""

    def __init__(self, cfg: ModelConfig, embed_dim: int, *, rngs: nnx.Rngs):
        self.cfg = cfg
        self.features = tuple(f for f in OBJECT_FEATURES if f in cfg.object_features)
        d = embed_dim
        use = self.features.__contains__
        points = use("class") and not cfg.class_embed
        self.pointnet = PointNet2(cfg.num_classes, cfg.num_colors, rngs=rngs) if points else None
        self.mlp_pointnet = MLP([POINTNET_DIM, d], final_relu=True, rngs=rngs) if points else None
        self.class_embedding = (nnx.Embed(len(CLASSES) + 1, d, rngs=rngs)
                                if use("class") and cfg.class_embed else None)
        self.color_encoder = MLP([3, 64, d], final_relu=True, rngs=rngs) if use("color") else None
        self.pos_encoder = MLP([3, 64, d], final_relu=True, rngs=rngs) if use("position") else None
        self.num_encoder = MLP([1, 64, d], final_relu=True, rngs=rngs) if use("num") else None
        self.mlp_merge = MLP([len(self.features) * d, d], final_relu=True, rngs=rngs)

    def __call__(
        self,
        batch: dict,
        *,
        object_mask: jax.Array,
        train: bool = False,
        rng: jax.Array | None = None,
    ) -> jax.Array:
        """Encode every object slot.

        Args:
          batch: ``xyz``, ``rgb`` (B, M, P, 3); ``object_color``, ``object_center`` (B, M, 3);
            ``object_num_points`` (B, M) raw counts; ``object_label`` (B, M) with ``class_embed``;
            optional ``object_slots`` (C,), the PointNet++ rows (``slots_transform``);
            optional ``object_pointnet`` (B, M, 256), the frozen PointNet++ features
            (``pointnet_cache.ObjectPointNetFeatures``; only with ``pointnet_frozen``), used
            instead of running PointNet++.
          object_mask: (B, M) bool, the slots that count as objects: PointNet runs on them (the
            others get zero PointNet features) and, in train mode, only they enter the BatchNorm
            statistics. Outputs of the other slots are finite but meaningless.
          train: BatchNorm batch statistics (PointNet: per cell, as the reference; a frozen
            PointNet++ stays in eval mode).
          rng: when given and ``pointnet.fps_start`` is "random", the PointNet FPS start points
            are drawn from it (the reference's ``random_start=True``); otherwise, and always
            with ``pointnet_frozen``, FPS starts at point 0.

        Returns:
          (B, M, D), not normalized (the reference's ``embeddings``).
        """
        cfg = self.cfg
        feats = []
        if self.class_embedding is not None:
            feats.append(self.class_embedding(CLASS_EMBED_INDEX[batch["object_label"]]))
        elif "class" in self.features:
            if "object_pointnet" in batch:
                if not cfg.pointnet_frozen:
                    raise ValueError("batch['object_pointnet'] (cached PointNet++ features) is "
                                     "only for a frozen PointNet++ (train.pointnet_freeze)")
                f2 = batch["object_pointnet"]
            else:
                xyz = batch["xyz"]
                rgb = batch["rgb"] if "color" in self.features else jnp.zeros_like(batch["rgb"])
                slots = batch.get("object_slots")
                if cfg.pointnet_frozen:
                    f2 = frozen_pointnet_features(self.pointnet, xyz, rgb,
                                                  object_mask=object_mask, slots=slots)
                else:
                    start = training_fps_start(cfg.pointnet.fps_start, rng, xyz.shape[:2],
                                               xyz.shape[2])
                    f2 = self.pointnet(xyz, rgb, object_mask=object_mask, fps_start=start,
                                       slots=slots, train=train)["features2"]
            feats.append(self.mlp_pointnet(f2, mask=object_mask, train=train))
        if "color" in self.features:
            feats.append(self.color_encoder(batch["object_color"], mask=object_mask, train=train))
        if "position" in self.features:
            feats.append(self.pos_encoder(batch["object_center"], mask=object_mask, train=train))
        if "num" in self.features:
            num = (batch["object_num_points"][..., None].astype(jnp.float32)
                   - cfg.num_points_mean) / cfg.num_points_std
            feats.append(self.num_encoder(num, mask=object_mask, train=train))
        feats = [l2_normalize(f) for f in feats]
        if len(feats) == 1:
            return feats[0]
        return self.mlp_merge(jnp.concatenate(feats, axis=-1), mask=object_mask, train=train)
