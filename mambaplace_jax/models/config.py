"""`ModelConfig`: the frozen, typed view of the config section `model` that every model reads.

Models never import ml_collections: the training code calls
``ModelConfig.from_config(config.model, vocab_size=...)`` once, and modules keep the dataclass.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Mapping
from typing import Any

from mambaplace_jax import config_keys

FAMILIES = ("mambaplace", "mambaplace_release", "text2loc")
BACKBONES = ("embedding", "t5")
OBJECT_FEATURES = ("class", "color", "position", "num")  # the reference's concatenation order
FINE_FUSION = {"text2loc": "ccat", "mambaplace": "ccam", "mambaplace_release": "ccam_release"}
TAM_HEADS = ("none", "per_hint", "after_pool")
FPS_STARTS = ("random", "first")


@dataclasses.dataclass(frozen=True)
class TextConfig:
    backbone: str = "embedding"  # "embedding" (learned, on hint_ids) or "t5" (cached hint_t5)
    word_dim: int = 32  # token width; with "t5" it must equal the T5 d_model
    intra_layers: int = 1
    intra_heads: int = 4
    inter_layers: int = 1
    inter_heads: int = 4
    vocab_size: int | None = None  # required by the "embedding" backbone
    t5_dir: str = ""
    # The paper variant's TAM (family mambaplace), each part a switch; see language_encoder.py.
    tam_mamba: bool = True  # the residual Mamba block over the sentences (False: "w/o TAM's Mamba")
    tam_residual_attention: bool = False  # x + layer(x) around the sentence layer, as HTM / release
    tam_head: str = "none"  # out MLP: "none" | "per_hint" (before the max) | "after_pool"


@dataclasses.dataclass(frozen=True)
class MambaConfig:
    """Mamba-1 mixers (TAM, PCM, CCAM, the release's object / hint block)."""

    d_state: int = 16
    d_conv: int = 4
    expand: int = 2


@dataclasses.dataclass(frozen=True)
class Mamba2Config:
    """The release's Mamba-2 over the hint vectors."""

    d_state: int = 128
    d_conv: int = 4
    expand: int = 4
    headdim: int = 64


@dataclasses.dataclass(frozen=True)
class CellConfig:
    pcm_blocks: int = 2
    pcm_residual: bool = True  # x + Mamba(LN(x)) (the paper); False: Mamba(LN(x)) as the release
    transformer_layers: int = 2
    heads: int = 4
    ff_dim: int = 512
    slots: int = 28  # the reference's `object_size`: only the first 28 objects enter the mixer


@dataclasses.dataclass(frozen=True)
class PointNetConfig:
    # "random": FPS starts drawn per object, stage and step in training (the originals'
    # torch_cluster.fps default); "first": point 0. Evaluation always starts at point 0.
    fps_start: str = "random"


@dataclasses.dataclass(frozen=True)
class FineConfig:
    decoder_layers: int = 2
    heads: int = 4
    ff_dim: int = 512
    mamba_blocks: int = 2
    fusion: str = ""  # "" (the family's own) | "ccat" | "ccam" | "ccam_release"


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    family: str = "mambaplace"
    reference_quirks: bool = False
    coarse_embed_dim: int = 256
    fine_embed_dim: int = 128
    dropout: float = 0.1
    scan_mode: str | None = None  # None: nn.ssm's backend default
    object_features: tuple[str, ...] = OBJECT_FEATURES
    num_points_mean: float = 1826.6844940968194
    num_points_std: float = 2516.8905096993817
    class_embed: bool = False  # the reference's --class_embed: class feature from the label
    # PointNet++ frozen: eval mode, no gradient (object_encoder.frozen_pointnet_features). Set
    # from the config's train.pointnet_freeze by workdir.build_stage_model, not from `model`.
    pointnet_frozen: bool = False
    num_classes: int = 22
    num_colors: int = 8
    text: TextConfig = TextConfig()
    mamba: MambaConfig = MambaConfig()
    mamba2: Mamba2Config = Mamba2Config()
    cell: CellConfig = CellConfig()
    pointnet: PointNetConfig = PointNetConfig()
    fine: FineConfig = FineConfig()

    def __post_init__(self):
        if self.family not in FAMILIES:
            raise ValueError(f"unknown model family {self.family!r}; choose one of {FAMILIES}")
        if self.text.backbone not in BACKBONES:
            raise ValueError(f"unknown text backbone {self.text.backbone!r}; choose one of {BACKBONES}")
        if self.pointnet.fps_start not in FPS_STARTS:
            raise ValueError(f"unknown pointnet.fps_start {self.pointnet.fps_start!r}; "
                             f"choose one of {FPS_STARTS}")
        if self.text.tam_head not in TAM_HEADS:
            raise ValueError(f"unknown text.tam_head {self.text.tam_head!r}; choose one of {TAM_HEADS}")
        if self.fine.fusion and self.fine.fusion not in FINE_FUSION.values():
            raise ValueError(f"unknown fine.fusion {self.fine.fusion!r}; choose one of "
                             f"{sorted(FINE_FUSION.values())} or '' (the family's own)")
        bad = [f for f in self.object_features if f not in OBJECT_FEATURES]
        if bad or not self.object_features:
            raise ValueError(f"object_features {self.object_features!r}: use a non-empty subset of {OBJECT_FEATURES}")
        if self.text.backbone == "embedding" and not self.text.vocab_size:
            raise ValueError("the 'embedding' text backbone needs vocab_size "
                             "(ModelConfig.from_config(config.model, vocab_size=len(vocab)))")

    @property
    def fine_fusion(self) -> str:
        """``fine.fusion``, or the family's own: "ccat" (text2loc), "ccam" (mambaplace, the paper)
        or "ccam_release" (first-commit CCAM)."""
        return self.fine.fusion or FINE_FUSION[self.family]

    @classmethod
    def from_config(cls, section: Any, *, vocab_size: int | None = None) -> "ModelConfig":
        """Build from the config section `model` (an ml_collections.ConfigDict or any mapping).

        Keys the models do not read (e.g. ``text.t5_max_len``) are ignored; missing keys take the
        dataclass defaults. With the T5 backbone and a ``t5_dir`` holding ``config.json``, its
        ``d_model`` must equal ``text.word_dim``.
        """
        d = _to_dict(section)
        text = _to_dict(d.get("text", {}))
        if d.get("family", "mambaplace") == "mambaplace" and "tam_head" not in text:
            # configs saved before the switch existed had the head after the pool
            d["text"] = {**text, "tam_head": "after_pool"}
        if "fps_random_start" in d and "pointnet" not in d:
            # configs saved before model.pointnet.fps_start had the bool model.fps_random_start
            d["pointnet"] = {"fps_start": "random" if d["fps_random_start"] else "first"}

        def sub(klass, key, **extra):
            names = {f.name for f in dataclasses.fields(klass)} - set(extra)
            values = _to_dict(d.get(key, {}))
            return klass(**{k: v for k, v in values.items() if k in names}, **extra)

        nested = {"text", "mamba", "mamba2", "cell", "fine", "pointnet"}
        top = {f.name for f in dataclasses.fields(cls)} - nested
        kwargs = {k: v for k, v in d.items() if k in top}
        if "object_features" in kwargs:
            kwargs["object_features"] = tuple(kwargs["object_features"])
        if kwargs.get("scan_mode") == "":
            kwargs["scan_mode"] = None
        cfg = cls(**kwargs, text=sub(TextConfig, "text", vocab_size=vocab_size),
                  mamba=sub(MambaConfig, "mamba"), mamba2=sub(Mamba2Config, "mamba2"),
                  cell=sub(CellConfig, "cell"), fine=sub(FineConfig, "fine"),
                  pointnet=sub(PointNetConfig, "pointnet"))
        cfg.check_t5_width()
        return cfg

    def check_t5_width(self, d_model: int | None = None) -> None:
        """Raise if the T5 width (given, or read from ``t5_dir/config.json``) is not ``word_dim``."""
        if self.text.backbone != "t5":
            return
        if d_model is None and self.text.t5_dir:
            path = os.path.join(self.text.t5_dir, "config.json")
            if os.path.isfile(path):
                with open(path) as f:
                    d_model = int(json.load(f)["d_model"])
        if d_model is not None and d_model != self.text.word_dim:
            raise ValueError(
                f"text.word_dim={self.text.word_dim} but the T5 encoder has d_model={d_model}; "
                f"set {config_keys.flag(config_keys.WORD_DIM, d_model)}")


def _to_dict(x: Any) -> dict:
    if hasattr(x, "to_dict"):
        return x.to_dict()
    if isinstance(x, Mapping):
        return dict(x)
    raise TypeError(f"expected a mapping or ConfigDict, got {type(x).__name__}")
