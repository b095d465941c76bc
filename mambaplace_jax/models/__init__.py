"""MambaPlace / Text2Loc models: object encoder, language encoder (HTM / TAM), cell encoder
(transformer / PCM), coarse model, fine model (CCAT / CCAM), PointNet++ classifier.

``build_model(cfg, stage, rngs=...)`` is the one entry point; ``stage`` is "pointnet" (the
PointNet2 object classifier, whose parameter paths equal ``object_encoder.pointnet`` so its weights
transfer by path), "coarse" (``CoarseModel``) or "fine" (``FineModel``).
"""

from __future__ import annotations

from flax import nnx

from mambaplace_jax.nn.pointnet import PointNet2

from .cell_encoder import CellEncoder
from .coarse import CoarseModel
from .common import MambaBlock, l2_normalize
from .config import (CellConfig, FineConfig, Mamba2Config, MambaConfig, ModelConfig, PointNetConfig,
                     TextConfig)
from .fine import FineModel, OffsetMLP
from .language_encoder import LanguageEncoder
from .object_encoder import ObjectEncoder
from .torch_names import TORCH_IGNORE, TORCH_RENAMES, conversion_kwargs

STAGES = ("pointnet", "coarse", "fine")


def build_model(model_config, stage: str, *, rngs: nnx.Rngs, vocab_size: int | None = None):
    """The model of one training stage.

    Args:
      model_config: a ``ModelConfig``, or the config section ``model`` (then converted with
        ``ModelConfig.from_config(model_config, vocab_size=vocab_size)``).
      stage: "pointnet" | "coarse" | "fine".
      rngs: parameter initialisation.
      vocab_size: only used when `model_config` is not a ``ModelConfig`` yet.
    """
    cfg = model_config if isinstance(model_config, ModelConfig) else ModelConfig.from_config(
        model_config, vocab_size=vocab_size)
    if stage == "pointnet":
        return PointNet2(cfg.num_classes, cfg.num_colors, rngs=rngs)
    if stage == "coarse":
        return CoarseModel(cfg, rngs=rngs)
    if stage == "fine":
        return FineModel(cfg, rngs=rngs)
    raise ValueError(f"unknown stage {stage!r}; choose one of {STAGES}")


def split_model(model: nnx.Module):
    """``graphdef, params, rest``: the static graph, the ``nnx.Param``s and every other variable
    (BatchNorm statistics). Done once per run; steps and evaluation merge them back."""
    return nnx.split(model, nnx.Param, ...)


def merge(graphdef, params, rest) -> nnx.Module:
    # copy=True: the merged module's variables belong to the current trace, so BatchNorm can
    # update its statistics inside jax.grad under jax.jit.
    return nnx.merge(graphdef, params, rest, copy=True)


__all__ = [
    "STAGES", "TORCH_IGNORE", "TORCH_RENAMES", "CellConfig", "CellEncoder", "CoarseModel",
    "FineConfig", "FineModel", "LanguageEncoder", "Mamba2Config", "MambaBlock", "MambaConfig",
    "ModelConfig", "ObjectEncoder", "OffsetMLP", "PointNetConfig", "TextConfig", "build_model",
    "conversion_kwargs", "l2_normalize", "merge", "split_model",
]
