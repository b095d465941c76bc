"""How PyTorch checkpoints of the originals map onto our models (for ``mambaplace.convert``).

Our NNX paths already carry the torch names (docs/reference.md, E.1 / E.2), so per family and stage only a
few source keys move (``TORCH_RENAMES``: ordered regex substitutions on the torch keys) and a few
are known but unused (``TORCH_IGNORE``: full-match regexes on the original keys). Use
``conversion_kwargs(cfg, stage)`` with ``mambaplace_jax.convert.load_torch_state``::

    load_torch_state(model, state_dict, **conversion_kwargs(cfg, "coarse"))

Checkpoints never hold T5 (``language_encoder.llm_model.*`` is stripped by the originals), so a
T2L / MP checkpoint needs the ``t5`` backbone with ``text.word_dim`` = the T5 width (1024 for
t5-large); with the ``embedding`` backbone our ``language_encoder.embedding`` is allowed to stay
missing. The pointnet stage is the Text2Pos PointNet file (no prefix).
"""

from __future__ import annotations

from .config import ModelConfig

# Always present in reference checkpoints, never used with the default flags.
_COMMON_IGNORE = (
    r"object_encoder\.color_embedding\.weight",
    r"language_encoder\.llm_model\..*",
)

_FEATURE_BRANCHES = {"class": ("pointnet", "mlp_pointnet"), "color": ("color_encoder",),
                     "position": ("pos_encoder",), "num": ("num_encoder",)}

TORCH_RENAMES: dict[str, dict[str, tuple[tuple[str, str], ...]]] = {
    "text2loc": {
        "pointnet": (),
        "coarse": ((r"^obj_inter_module\.", "cell_encoder.obj_inter_module."),),
        "fine": (),
    },
    "mambaplace_release": {
        "pointnet": (),
        "coarse": ((r"^layers\.", "cell_encoder.layers."),),
        "fine": (),
    },
    # No released checkpoints (docs/reference.md, E.3); our own export uses our paths unchanged.
    "mambaplace": {"pointnet": (), "coarse": (), "fine": ()},
}

TORCH_IGNORE: dict[str, dict[str, tuple[str, ...]]] = {
    "text2loc": {"pointnet": (), "coarse": _COMMON_IGNORE, "fine": _COMMON_IGNORE},
    "mambaplace_release": {
        "pointnet": (),
        # Constructed but never called in the release (docs/reference.md, B.4 / E.2).
        "coarse": _COMMON_IGNORE + (
            r"mamba_layer\..*", r"row_col_rpa\..*", r"layer_norm[12]\..*", r"obj_inter_module\..*",
            r"language_encoder\.mamba_layer_intra\..*",
        ),
        # First-commit forward: the shared Mamba2 and both text Mamba2 are unused.
        "fine": _COMMON_IGNORE + (r"mamba_layer\..*", r"language_encoder\.mamba_layer_(intra|inter)\..*"),
    },
    "mambaplace": {"pointnet": (), "coarse": _COMMON_IGNORE, "fine": _COMMON_IGNORE},
}


def conversion_kwargs(cfg: ModelConfig, stage: str) -> dict:
    """``rename`` / ``ignore`` / ``allow_missing`` for ``load_torch_state`` of `stage`'s model."""
    if stage not in ("pointnet", "coarse", "fine"):
        raise ValueError(f"unknown stage {stage!r}")
    allow_missing, ignore = (), TORCH_IGNORE[cfg.family][stage]
    if stage != "pointnet":
        if cfg.text.backbone == "embedding":
            allow_missing = (r"language_encoder\.embedding\.weight",)
        # Branches of unconfigured object features are not built.
        unused = [name for feature, names in _FEATURE_BRANCHES.items()
                  if feature not in cfg.object_features for name in names]
        unused += list(_FEATURE_BRANCHES["class"]) if cfg.class_embed else ["class_embedding"]
        ignore = ignore + tuple(rf"object_encoder\.{name}\..*" for name in unused)
    return dict(rename=TORCH_RENAMES[cfg.family][stage], ignore=ignore, allow_missing=allow_missing)
