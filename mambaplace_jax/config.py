"""The one config schema. ``configs/*.py`` are thin: ``get_config(size)`` -> ``base_config(...)``.

Sections: ``data`` (where the dataset comes from and batch shapes), ``model`` (family, sizes,
mixers; read by ``mambaplace_jax.models``), ``train`` (one sub-section per stage) and ``eval``.
Sizes: ``tiny`` (tests: trains on the tiny city in seconds), ``small`` (the CPU default),
``paper`` (the published dimensions and hyperparameters, reference C).
"""

from __future__ import annotations

import ast
import importlib.util
from pathlib import Path
from typing import Any, Sequence

import ml_collections

FAMILIES = ("mambaplace", "mambaplace_release", "text2loc")
SIZES = ("tiny", "small", "paper")


def base_config(family: str, size: str) -> ml_collections.ConfigDict:
    if family not in FAMILIES:
        raise ValueError(f"unknown model family {family!r}; choose one of {FAMILIES}")
    if size not in SIZES:
        raise ValueError(f"unknown size {size!r}; choose one of {SIZES}")
    tiny, paper = size == "tiny", size == "paper"
    c = ml_collections.ConfigDict()
    c.size = size
    c.seed = 0

    c.data = ml_collections.ConfigDict(dict(
        dir="",  # empty: the synthetic city of `preset`, generated once into the cache dir
        preset="tiny" if tiny else "small",
        synthetic_seed=0,
        cache_dir="",  # empty: $MAMBAPLACE_CACHE or ~/.cache/mambaplace-jax
        num_points=32 if tiny else (256 if paper else 64),
        max_objects_coarse=28,
        max_objects_fine=16,
        token_len=12,
        prefetch=2,
    ))

    d_coarse = 32 if tiny else (256 if paper else 128)
    d_fine = 32 if tiny else (128 if paper else 64)
    c.model = ml_collections.ConfigDict(dict(
        family=family,
        # True reproduces the originals' unmasked zero slots and pad tokens (checkpoint parity);
        # False (default) masks padded objects and tokens out of every mixer and pool.
        reference_quirks=False,
        coarse_embed_dim=d_coarse,
        fine_embed_dim=d_fine,
        dropout=0.1,
        scan_mode="",  # empty: the backend default of nn.ssm
        object_features=("class", "color", "position", "num"),
        num_points_mean=1826.6844940968194,  # reference standardization of the raw point count
        num_points_std=2516.8905096993817,
        fps_random_start=True,
        # The class feature from the object's label (the reference's --class_embed) instead of
        # PointNet++: PointNet++ costs seconds per CPU step, so the CPU sizes use the label.
        class_embed=not paper,
        text=ml_collections.ConfigDict(dict(
            # "embedding" (learned, the offline default) or "t5" (frozen; the paper, so `paper`
            # uses it and needs t5_dir)
            backbone="t5" if paper else "embedding",
            t5_dir="",  # a local Hugging Face T5 directory (config.json + model.safetensors)
            t5_max_len=24,
            word_dim=32 if tiny else (1024 if paper else 128),  # embedding width (T5: d_model)
            intra_layers=1,
            intra_heads=4,
            inter_layers=1,
            inter_heads=4,
            # mambaplace (TAM) switches; defaults from the ablation in RESULTS.md
            tam_mamba=True,  # the residual Mamba block over the 6 sentence vectors
            tam_residual_attention=False,  # x + layer(x) around the sentence layer (HTM, release)
            tam_head="none",  # output MLP: none | per_hint (before the max) | after_pool
        )),
        # Mamba-1 mixers (TAM, PCM, CCAM, the release's object block)
        mamba=ml_collections.ConfigDict(dict(d_state=8 if tiny else 16, d_conv=4, expand=2)),
        # Mamba-2 of the release's text branch (released defaults: d_state 128, expand 4, headdim 64)
        mamba2=ml_collections.ConfigDict(dict(
            d_state=16 if tiny else (128 if paper else 32), d_conv=4, expand=4 if paper else 2,
            headdim=16 if tiny else (64 if paper else 32))),
        cell=ml_collections.ConfigDict(dict(
            pcm_blocks=2,  # mambaplace: residual Mamba blocks over the objects of a cell
            pcm_residual=True,  # x + Mamba(LN(x)) (the paper); false: Mamba(LN(x)) (the release)
            transformer_layers=2, heads=4, ff_dim=2 * d_coarse,  # text2loc
        )),
        fine=ml_collections.ConfigDict(dict(
            decoder_layers=2, heads=4, ff_dim=4 * d_fine,
            mamba_blocks=2,  # CCAM: Mamba blocks between the cascaded cross-attention layers
            fusion="",  # empty: the family's own (ccat | ccam | ccam_release)
        )),
    ))

    c.train = ml_collections.ConfigDict(dict(
        pointnet=ml_collections.ConfigDict(dict(
            batch_size=32 if tiny else 256, epochs=1 if tiny else (20 if paper else 2),
            learning_rate=3.2e-3, weight_decay=0.0, checkpoint_every=5 if tiny else 200,
        )),
        coarse=ml_collections.ConfigDict(dict(
            batch_size=8 if tiny else 64, epochs=2 if tiny else (20 if paper else 24),
            learning_rate=5e-4, lr_step=7 if paper else 8, lr_gamma=0.4, temperature=0.1,
            weight_decay=0.0, checkpoint_every=5 if tiny else 100,
            shuffle_hints=True, flip_poses=True,
        )),
        fine=ml_collections.ConfigDict(dict(
            batch_size=8 if tiny else 32, epochs=2 if tiny else (35 if paper else 8),
            learning_rate=3e-4, warmup_epochs=2 if paper else 0, warmup_learning_rate=1e-5,
            lr_gamma=1.0, offset_weight=5.0, weight_decay=0.0,
            checkpoint_every=5 if tiny else 100,
            pmc_prob=0.5 if paper else 0.0, pmc_threshold=0.4, pmc_count_threshold=1,
            # "stored": the cell's stored object order, as evaluation sees it. "matched_first"
            # (the reference's training loader) puts the hint-matched objects first in hint order,
            # which leaks the ground-truth matching to order-sensitive (Mamba) fusion.
            object_order="stored",
        )),
        pointnet_checkpoint="",  # a work dir of `--stage pointnet`; empty: PointNet from scratch
        keep_checkpoints=2,
        log_every=1 if tiny else 10,
        max_steps=-1,  # >0: stop after this many steps (tests, quick runs)
    ))

    c.eval = ml_collections.ConfigDict(dict(
        top_k=(1, 3, 5, 10),
        retrieval_k=(1, 3, 5),
        localization_k=(1, 5, 10),
        thresholds_m=(5.0, 10.0, 15.0),
        batch_size=8 if tiny else 64,
    ))
    return c


# ----------------------------------------------------------------------------- loading + overrides

class ConfigError(ValueError):
    """A config file or override that does not fit the schema."""


def load_config_file(spec: str) -> ml_collections.ConfigDict:
    """``path/to/file.py`` or ``path/to/file.py:arg``; the file defines ``get_config([arg])``."""
    path, _, arg = spec.partition(":")
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file {path!r} not found (try configs/mambaplace.py)")
    spec_ = importlib.util.spec_from_file_location(f"_mambaplace_config_{p.stem}", p)
    module = importlib.util.module_from_spec(spec_)
    spec_.loader.exec_module(module)
    if not hasattr(module, "get_config"):
        raise ConfigError(f"config file {path!r} has no get_config()")
    return module.get_config(arg) if arg else module.get_config()


def _parse_value(raw: str, like: Any, key: str) -> Any:
    if isinstance(like, bool):
        if raw.lower() in ("1", "true", "yes"):
            return True
        if raw.lower() in ("0", "false", "no"):
            return False
        raise ConfigError(f"--config.{key} expects true/false, got {raw!r}")
    if isinstance(like, (int, float, tuple, list)):
        try:
            value = ast.literal_eval(raw)
        except (ValueError, SyntaxError):
            raise ConfigError(f"--config.{key} expects a {type(like).__name__}, got {raw!r}") from None
        if isinstance(like, (tuple, list)):
            return tuple(value) if isinstance(value, (tuple, list)) else (value,)
        if isinstance(like, int) and isinstance(value, int):
            return value
        if isinstance(like, float) and isinstance(value, (int, float)):
            return float(value)
        raise ConfigError(f"--config.{key} expects a {type(like).__name__}, got {raw!r}")
    return raw


def apply_overrides(config: ml_collections.ConfigDict, overrides: Sequence[str]
                    ) -> ml_collections.ConfigDict:
    """Apply ``key.sub=value`` strings; an unknown key is an error that lists the valid ones."""
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep:
            raise ConfigError(f"override --config.{item} needs a value (--config.{key}=VALUE)")
        node, parts = config, key.split(".")
        for i, part in enumerate(parts):
            if not isinstance(node, ml_collections.ConfigDict) or part not in node:
                where = ".".join(parts[:i]) or "the config"
                options = sorted(node.keys()) if isinstance(node, ml_collections.ConfigDict) else []
                raise ConfigError(f"config key {key!r} does not exist ({where} has {options})")
            if i < len(parts) - 1:
                node = node[part]
        if isinstance(node[parts[-1]], ml_collections.ConfigDict):
            raise ConfigError(f"config key {key!r} is a section; set one of its keys")
        node[parts[-1]] = _parse_value(raw, node[parts[-1]], key)
    return config
