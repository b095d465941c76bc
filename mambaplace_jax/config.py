"""The one config schema. ``configs/*.py`` are thin: ``get_config(size)`` -> ``base_config(...)``.

Sections: ``data`` (where the dataset comes from and batch shapes), ``model`` (family, sizes,
mixers; read by ``mambaplace_jax.models``), ``train`` (one sub-section per stage) and ``eval``.
Sizes: ``tiny`` (tests: trains on the tiny city in seconds), ``small`` (the CPU default),
``paper`` (the published dimensions and hyperparameters: the training commands of the
MambaPlace / Text2Loc READMEs and their ``args.py`` defaults).
"""

from __future__ import annotations

import ast
import importlib.util
import math
from pathlib import Path
from typing import Any, Sequence

import ml_collections

from mambaplace_jax import config_keys
from mambaplace_jax.errors import ConfigError, one_line
from mambaplace_jax.models import config as model_config
from mambaplace_jax.models.config import FAMILIES
SIZES = ("tiny", "small", "paper")


def base_config(family: str, size: str) -> ml_collections.ConfigDict:
    if family not in FAMILIES:
        raise ConfigError(f"unknown model family {family!r}; choose one of {FAMILIES}")
    if size not in SIZES:
        raise ConfigError(f"unknown size {size!r}; choose one of {SIZES}")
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
        # 0 < F <= 1: train on a fixed subset of the training split's cells (with their poses),
        # the same for every family and seed (SplitData.fraction); val and test stay whole.
        train_fraction=1.0,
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
        # PointNet++ farthest-point sampling start: "random" per object, stage and step in
        # training (the originals' torch_cluster.fps default), "first" (point 0) throughout.
        # Evaluation always starts at point 0, so that it is reproducible.
        pointnet=ml_collections.ConfigDict(dict(fps_start="random")),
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
        # PointNet++ not trained in the coarse / fine stages: no gradient, eval-mode BatchNorm
        # (statistics fixed), FPS from point 0; its coarse training features are computed once
        # and cached (models/pointnet_cache.py). Meant with pointnet_checkpoint.
        pointnet_freeze=False,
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

def load_config_file(spec: str) -> ml_collections.ConfigDict:
    """``path/to/file.py`` or ``path/to/file.py:arg``; the file defines ``get_config([arg])``."""
    path, _, arg = spec.partition(":")
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file {path!r} not found (try configs/mambaplace.py)")
    spec_ = importlib.util.spec_from_file_location(f"_mambaplace_config_{p.stem}", p)
    if spec_ is None or spec_.loader is None:
        raise ConfigError(f"config file {path!r} is not a Python file (try configs/mambaplace.py)")
    module = importlib.util.module_from_spec(spec_)
    try:
        spec_.loader.exec_module(module)
    except SyntaxError as e:
        raise ConfigError(f"config file {path!r} line {e.lineno}: {e.msg}") from None
    if not hasattr(module, "get_config"):
        raise ConfigError(f"config file {path!r} has no get_config()")
    try:
        config = module.get_config(arg) if arg else module.get_config()
    except ConfigError as e:
        raise ConfigError(f"--config {spec}: {e}") from None
    except (ValueError, TypeError, KeyError) as e:  # e.g. a size get_config does not know
        raise ConfigError(f"--config {spec}: get_config({arg!r}) failed: "
                          f"{one_line(e) or type(e).__name__}") from None
    if not isinstance(config, ml_collections.ConfigDict):
        raise ConfigError(f"--config {spec}: get_config() returned a {type(config).__name__}, "
                          "not an ml_collections.ConfigDict")
    return config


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


# ----------------------------------------------------------------------------- validation

_INT_MIN = {  # key -> the smallest valid integer
    "seed": 0, "data.synthetic_seed": 0, "data.num_points": 1, "data.max_objects_coarse": 1,
    "data.max_objects_fine": 1, "data.token_len": 1, "data.prefetch": 0,
    "model.coarse_embed_dim": 1, "model.fine_embed_dim": 1,
    "model.text.t5_max_len": 1, "model.text.word_dim": 1, "model.text.intra_layers": 0,
    "model.text.intra_heads": 1, "model.text.inter_layers": 0, "model.text.inter_heads": 1,
    "model.mamba.d_state": 1, "model.mamba.d_conv": 1, "model.mamba.expand": 1,
    "model.mamba2.d_state": 1, "model.mamba2.d_conv": 1, "model.mamba2.expand": 1,
    "model.mamba2.headdim": 1,
    "model.cell.pcm_blocks": 0, "model.cell.transformer_layers": 0, "model.cell.heads": 1,
    "model.cell.ff_dim": 1,
    "model.fine.decoder_layers": 0, "model.fine.heads": 1, "model.fine.ff_dim": 1,
    "model.fine.mamba_blocks": 0,
    **{f"train.{s}.{k}": 1 for s in ("pointnet", "coarse", "fine")
       for k in ("batch_size", "epochs", "checkpoint_every")},
    "train.coarse.lr_step": 1, "train.fine.warmup_epochs": 0, "train.fine.pmc_count_threshold": 0,
    "train.keep_checkpoints": 1, "train.log_every": 1, "train.max_steps": None,  # any int
    "eval.batch_size": 1,
}
_NUMBER = {  # key -> (lower bound, bound included, upper bound or None, bound included)
    "data.train_fraction": (0.0, False, 1.0, True),
    "model.dropout": (0.0, True, 1.0, False),
    "model.num_points_mean": (None, True, None, True),
    "model.num_points_std": (0.0, False, None, True),
    **{f"train.{s}.{k}": (0.0, True, None, True) for s in ("pointnet", "coarse", "fine")
       for k in ("learning_rate", "weight_decay")},
    "train.coarse.lr_gamma": (0.0, False, None, True),
    "train.coarse.temperature": (0.0, False, None, True),
    "train.fine.warmup_learning_rate": (0.0, True, None, True),
    "train.fine.lr_gamma": (0.0, False, None, True),
    "train.fine.offset_weight": (0.0, True, None, True),
    "train.fine.pmc_prob": (0.0, True, 1.0, True),
    "train.fine.pmc_threshold": (0.0, True, 1.0, True),
}
_BOOL = ("model.reference_quirks", "model.class_embed",
         "model.text.tam_mamba", "model.text.tam_residual_attention", "model.cell.pcm_residual",
         "train.coarse.shuffle_hints", "train.coarse.flip_poses", "train.pointnet_freeze")
_STRING = ("data.dir", "data.cache_dir", "model.text.t5_dir", "train.pointnet_checkpoint")


def _enums() -> dict[str, tuple]:
    from mambaplace_jax.data.synthetic import PRESETS  # heavy (scipy); only when validating
    from mambaplace_jax.nn.ssm import SCAN_MODES

    mc = model_config

    return {"size": SIZES, "data.preset": tuple(PRESETS), "model.family": FAMILIES,
            "model.scan_mode": ("",) + tuple(SCAN_MODES), "model.text.backbone": mc.BACKBONES,
            "model.text.tam_head": mc.TAM_HEADS, "model.pointnet.fps_start": mc.FPS_STARTS,
            "model.fine.fusion": ("",) + tuple(sorted(set(mc.FINE_FUSION.values()))),
            "train.fine.object_order": ("stored", "matched_first")}


def _get(config, key: str) -> Any:
    node = config
    for part in key.split("."):
        if not isinstance(node, ml_collections.ConfigDict) or part not in node:
            raise ConfigError(f"the config has no {key!r}; build config files on "
                              "mambaplace_jax.config.base_config (see configs/mambaplace.py)")
        node = node[part]
    return node


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _bad(key: str, value, need: str) -> ConfigError:
    return ConfigError(f"--config.{key}={value!r}: {need}")


def validate(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """Check a config (after overrides) against the schema before anything runs or is written.

    Positive batch sizes, epochs >= 1, positive widths / heads / state sizes, non-negative layer
    and block counts, numbers in range, known family / size / preset / enum values, head counts
    that divide the widths they split, the eval k's within ``max(eval.top_k)``, and everything
    ``models.ModelConfig`` checks.

    Returns:
      ``config`` (unchanged).

    Raises:
      ConfigError: one line naming the ``--config.KEY`` and what it must be.
    """
    for key, low in _INT_MIN.items():
        v = _get(config, key)
        if not _is_int(v) or (low is not None and v < low):
            raise _bad(key, v, "must be an integer" + (f" >= {low}" if low is not None else ""))
    for key, (lo, lo_in, hi, hi_in) in _NUMBER.items():
        v = _get(config, key)
        ok = _is_number(v) and (lo is None or (v >= lo if lo_in else v > lo)) and \
            (hi is None or (v <= hi if hi_in else v < hi))
        if not ok:
            rng = " and ".join(r for r in (
                None if lo is None else f"{'>=' if lo_in else '>'} {lo:g}",
                None if hi is None else f"{'<=' if hi_in else '<'} {hi:g}") if r)
            raise _bad(key, v, "must be a finite number" + (f" {rng}" if rng else ""))
    for key in _BOOL:
        if not isinstance(v := _get(config, key), bool):
            raise _bad(key, v, "must be true or false")
    for key in _STRING:
        if not isinstance(v := _get(config, key), str):
            raise _bad(key, v, "must be a string")
    for key, options in _enums().items():
        v = _get(config, key)
        if v not in options:
            shown = ", ".join(repr(o) for o in options)
            raise _bad(key, v, f"choose one of {shown}")
    for key in ("eval.top_k", "eval.retrieval_k", "eval.localization_k", "eval.thresholds_m"):
        v = _get(config, key)
        kind_ok = _is_number if key.endswith("thresholds_m") else _is_int
        if not isinstance(v, (tuple, list)) or not v or not all(kind_ok(x) and x > 0 for x in v):
            raise _bad(key, v, "must be a non-empty list of positive "
                       + ("numbers" if key.endswith("thresholds_m") else "integers"))
    k_max = max(config.eval.top_k)
    for key in ("eval.retrieval_k", "eval.localization_k"):
        if max(_get(config, key)) > k_max:
            raise _bad(key, tuple(_get(config, key)), f"each k must be at most max(eval.top_k) = "
                       f"{k_max} (the number of cells retrieved); raise "
                       f"{config_keys.flag(config_keys.TOP_K)}")
    _check_heads(config)
    _check_model_config(config)
    return config


def _check_heads(config) -> None:
    """Attention heads split the width they attend over; Mamba-2 heads split expand * width."""
    m = config.model
    t = m.text
    pairs = []  # (width key, heads key, used)
    pairs.append(("model.text.word_dim", "model.text.intra_heads", t.intra_layers > 0))
    pairs.append(("model.coarse_embed_dim", "model.text.inter_heads", t.inter_layers > 0))
    pairs.append(("model.coarse_embed_dim", "model.cell.heads",
                  m.family == "text2loc" and m.cell.transformer_layers > 0))
    fusion = m.fine.fusion or model_config.FINE_FUSION[m.family]
    pairs.append(("model.fine_embed_dim", "model.fine.heads",
                  fusion == "ccam" or m.fine.decoder_layers > 0))
    for width, heads, used in pairs:
        w, h = _get(config, width), _get(config, heads)
        if used and w % h:
            raise ConfigError(f"--config.{width}={w} is not divisible by --config.{heads}={h} "
                              "(each attention head gets width / heads channels)")
    if m.family == "mambaplace_release":
        inner = m.mamba2.expand * m.coarse_embed_dim
        if inner % m.mamba2.headdim:
            raise ConfigError(
                f"{config_keys.flag(config_keys.MAMBA2_HEADDIM, m.mamba2.headdim)} does not divide "
                f"{config_keys.flag(config_keys.MAMBA2_EXPAND)} x "
                f"{config_keys.flag(config_keys.COARSE_EMBED_DIM)} = {inner}")


def _check_model_config(config) -> None:
    """What ``ModelConfig`` refuses (a ValueError there) as a ConfigError here."""
    vocab = 1 if config.model.text.backbone == "embedding" else None
    try:
        model_config.ModelConfig.from_config(config.model, vocab_size=vocab)
    except (ValueError, TypeError, KeyError) as e:
        raise ConfigError(f"model config: {one_line(e) or type(e).__name__}") from None
