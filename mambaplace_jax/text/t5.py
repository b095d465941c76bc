"""Flax NNX T5 encoder (the frozen text backbone) and loading of a local Hugging Face checkpoint.

The module tree mirrors ``transformers.T5EncoderModel`` so that the checkpoint converts by a name
table: ``shared``, ``encoder.block.{i}.layer.0.SelfAttention.{q,k,v,o}``,
``encoder.block.0.layer.0.SelfAttention.relative_attention_bias`` (block 0 only, reused by all
blocks), ``layer.0.layer_norm``, ``layer.1.DenseReluDense.{wi,wo}`` (or ``{wi_0,wi_1,wo}`` for
``gated-*``), ``layer.1.layer_norm``, ``encoder.final_layer_norm``.

T5 specifics kept here (read from ``modeling_t5.py`` of transformers 5.27.1): the attention is
unscaled (no 1/sqrt(d_kv)); the position bias is bucketed bidirectionally and added to the scores
together with the padding mask; the layer norm is an RMSNorm computed in float32 with no mean
subtraction and no bias; padded query positions still produce outputs.

There is no dropout: the encoder is used as a frozen feature extractor, in eval mode. (The
PyTorch originals keep T5 in train mode, so its dropout 0.1 perturbs their features; deterministic
features are what make a per-sentence cache possible.)

Nothing is ever downloaded: ``load_t5_encoder`` reads a directory on local disk and says what to
download when it is missing.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import struct
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from mambaplace_jax import config_keys
from mambaplace_jax.nn.torch_state import (ConversionError, load_torch_state,
                                                state_dict_from_file)

SAFETENSORS_NAME = "model.safetensors"
SAFETENSORS_INDEX_NAME = "model.safetensors.index.json"
TORCH_WEIGHTS_NAME = "pytorch_model.bin"


class T5CheckpointNotFoundError(FileNotFoundError):
    """A T5 checkpoint directory, or a file it must hold, is missing."""


def missing_checkpoint_message(directory: str | os.PathLike | None, problem: str) -> str:
    """The one explanation of what to download and where to point the config.

    Args:
      directory: the directory that was given (may be None).
      problem: what is wrong with it, e.g. "does not exist".
    """
    return (
        f"T5 checkpoint directory {str(directory)!r} {problem}. Nothing is downloaded at run time. "
        "On a machine with internet access, download the Hugging Face 't5-large' checkpoint "
        "(repo google-t5/t5-large): config.json + model.safetensors + the tokenizer files "
        "(tokenizer.json and/or spiece.model, tokenizer_config.json), e.g.\n"
        "  hf download google-t5/t5-large config.json model.safetensors tokenizer.json "
        "spiece.model tokenizer_config.json --local-dir /path/to/t5-large\n"
        f"then point {config_keys.flag(config_keys.T5_DIR, '/path/to/t5-large')} at that local "
        "directory "
        "(or use the 'embedding' text backbone, which needs no weights)."
    )


# ---------------------------------------------------------------------------------------------
# Config


_ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "relu": jax.nn.relu,
    "gelu": lambda x: jax.nn.gelu(x, approximate=False),  # HF "gelu" is the exact erf form
    "gelu_new": lambda x: jax.nn.gelu(x, approximate=True),  # HF "gelu_new": tanh approximation
    "silu": jax.nn.silu,
}


@dataclasses.dataclass(frozen=True)
class T5Config:
    """The encoder-relevant fields of a Hugging Face T5 ``config.json``.

    ``feed_forward_proj`` is ``"{act}"`` or ``"gated-{act}"``; as in HF, ``"gated-gelu"`` means
    the tanh-approximated GELU (``gelu_new``).
    """

    vocab_size: int = 32128
    d_model: int = 512
    d_kv: int = 64
    d_ff: int = 2048
    num_layers: int = 6
    num_heads: int = 8
    relative_attention_num_buckets: int = 32
    relative_attention_max_distance: int = 128
    layer_norm_epsilon: float = 1e-6
    feed_forward_proj: str = "relu"

    def __post_init__(self):
        self.activation  # validates feed_forward_proj

    @property
    def is_gated(self) -> bool:
        return self.feed_forward_proj.startswith("gated-")

    @property
    def activation_name(self) -> str:
        if self.feed_forward_proj == "gated-gelu":
            return "gelu_new"
        return self.feed_forward_proj.split("-")[-1]

    @property
    def activation(self) -> Callable[[jax.Array], jax.Array]:
        parts = self.feed_forward_proj.split("-")
        bad_form = len(parts) > 2 or (len(parts) == 2 and parts[0] != "gated")
        if bad_form or self.activation_name not in _ACTIVATIONS:
            raise ValueError(
                f"unsupported feed_forward_proj {self.feed_forward_proj!r}; expected "
                f"'ACT' or 'gated-ACT' with ACT in {sorted(_ACTIVATIONS)}")
        return _ACTIVATIONS[self.activation_name]

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "T5Config":
        """Reads the fields this encoder needs; other HF keys are ignored."""
        names = [f.name for f in dataclasses.fields(cls)]
        return cls(**{k: d[k] for k in names if k in d})

    @classmethod
    def from_json(cls, path: str | os.PathLike) -> "T5Config":
        with open(path, encoding="utf-8") as f:
            return cls.from_dict(json.load(f))


# ---------------------------------------------------------------------------------------------
# Modules


def relative_position_bucket(relative_position: np.ndarray, *, bidirectional: bool = True,
                             num_buckets: int = 32, max_distance: int = 128) -> np.ndarray:
    """T5's relative-position buckets (mesh-tensorflow / HF ``_relative_position_bucket``).

    Computed in numpy at trace time (the lengths are static), with float32 logs as torch does, so
    the bucket edges fall where HF's do.

    Args:
      relative_position: int array, ``memory_position - query_position``, any shape.
    Returns:
      int32 array, same shape, values in ``[0, num_buckets)``.
    """
    rel = np.asarray(relative_position, dtype=np.int64)
    buckets = np.zeros_like(rel)
    if bidirectional:
        num_buckets //= 2
        buckets += (rel > 0).astype(np.int64) * num_buckets
        rel = np.abs(rel)
    else:
        rel = -np.minimum(rel, 0)
    max_exact = num_buckets // 2
    is_small = rel < max_exact
    # max(rel, 1) only avoids log(0); those entries are "small" and take the exact branch.
    ratio = np.maximum(rel, 1).astype(np.float32) / np.float32(max_exact)
    scale = np.float32(math.log(max_distance / max_exact))
    steps = np.log(ratio) / scale * np.float32(num_buckets - max_exact)
    large = max_exact + steps.astype(np.int64)  # truncation toward zero, as torch .to(long)
    large = np.minimum(large, num_buckets - 1)
    return (buckets + np.where(is_small, rel, large)).astype(np.int32)


class T5LayerNorm(nnx.Module):
    """RMSNorm with a scale only: ``x * rsqrt(mean(x^2) + eps) * weight``, statistics in float32."""

    def __init__(self, d_model: int, eps: float):
        self.weight = nnx.Param(jnp.ones((d_model,), jnp.float32))
        self.eps = eps

    def __call__(self, x: jax.Array) -> jax.Array:
        """x: (..., d_model) -> (..., d_model)."""
        x32 = x.astype(jnp.float32)
        variance = jnp.mean(jnp.square(x32), axis=-1, keepdims=True)
        return self.weight[...] * (x32 * jax.lax.rsqrt(variance + self.eps))


def _linear(d_in: int, d_out: int, rngs: nnx.Rngs) -> nnx.Linear:
    # T5 linears have no bias; kernel is (in, out), i.e. the torch weight transposed.
    return nnx.Linear(d_in, d_out, use_bias=False, rngs=rngs)


class T5Attention(nnx.Module):
    """Unscaled multi-head self-attention with T5's bucketed relative position bias."""

    def __init__(self, cfg: T5Config, *, has_relative_attention_bias: bool, rngs: nnx.Rngs):
        inner = cfg.num_heads * cfg.d_kv
        self.num_heads, self.d_kv = cfg.num_heads, cfg.d_kv
        self.num_buckets = cfg.relative_attention_num_buckets
        self.max_distance = cfg.relative_attention_max_distance
        self.q = _linear(cfg.d_model, inner, rngs)
        self.k = _linear(cfg.d_model, inner, rngs)
        self.v = _linear(cfg.d_model, inner, rngs)
        self.o = _linear(inner, cfg.d_model, rngs)
        if has_relative_attention_bias:
            self.relative_attention_bias = nnx.Embed(self.num_buckets, cfg.num_heads, rngs=rngs)

    def compute_bias(self, length: int) -> jax.Array:
        """(1, H, L, L) position bias for a sequence of static ``length``."""
        pos = np.arange(length)
        buckets = relative_position_bucket(pos[None, :] - pos[:, None], bidirectional=True,
                                           num_buckets=self.num_buckets,
                                           max_distance=self.max_distance)
        values = self.relative_attention_bias(jnp.asarray(buckets))  # (L, L, H)
        return jnp.transpose(values, (2, 0, 1))[None]

    def __call__(self, x: jax.Array, mask_bias: jax.Array, position_bias: jax.Array) -> jax.Array:
        """x: (B, L, d_model); mask_bias: (B, 1, 1, L) additive; position_bias: (1, H, L, L)."""
        b, length, _ = x.shape
        split = lambda t: t.reshape(b, length, self.num_heads, self.d_kv)
        q, k, v = split(self.q(x)), split(self.k(x)), split(self.v(x))
        scores = jnp.einsum("bqhd,bkhd->bhqk", q, k) + position_bias + mask_bias  # no 1/sqrt(d)
        weights = jax.nn.softmax(scores.astype(jnp.float32), axis=-1).astype(v.dtype)
        out = jnp.einsum("bhqk,bkhd->bqhd", weights, v).reshape(b, length, -1)
        return self.o(out)


class T5LayerSelfAttention(nnx.Module):
    def __init__(self, cfg: T5Config, *, has_relative_attention_bias: bool, rngs: nnx.Rngs):
        self.SelfAttention = T5Attention(
            cfg, has_relative_attention_bias=has_relative_attention_bias, rngs=rngs)
        self.layer_norm = T5LayerNorm(cfg.d_model, cfg.layer_norm_epsilon)

    def __call__(self, x, mask_bias, position_bias):
        return x + self.SelfAttention(self.layer_norm(x), mask_bias, position_bias)


class T5DenseActDense(nnx.Module):
    """``wo(act(wi(x)))``."""

    def __init__(self, cfg: T5Config, *, rngs: nnx.Rngs):
        self.wi = _linear(cfg.d_model, cfg.d_ff, rngs)
        self.wo = _linear(cfg.d_ff, cfg.d_model, rngs)
        self.act = cfg.activation

    def __call__(self, x):
        return self.wo(self.act(self.wi(x)))


class T5DenseGatedActDense(nnx.Module):
    """``wo(act(wi_0(x)) * wi_1(x))`` (T5 v1.1 / flan-t5)."""

    def __init__(self, cfg: T5Config, *, rngs: nnx.Rngs):
        self.wi_0 = _linear(cfg.d_model, cfg.d_ff, rngs)
        self.wi_1 = _linear(cfg.d_model, cfg.d_ff, rngs)
        self.wo = _linear(cfg.d_ff, cfg.d_model, rngs)
        self.act = cfg.activation

    def __call__(self, x):
        return self.wo(self.act(self.wi_0(x)) * self.wi_1(x))


class T5LayerFF(nnx.Module):
    def __init__(self, cfg: T5Config, *, rngs: nnx.Rngs):
        ff = T5DenseGatedActDense if cfg.is_gated else T5DenseActDense
        self.DenseReluDense = ff(cfg, rngs=rngs)  # HF keeps this name for the gated variant too
        self.layer_norm = T5LayerNorm(cfg.d_model, cfg.layer_norm_epsilon)

    def __call__(self, x):
        return x + self.DenseReluDense(self.layer_norm(x))


class T5Block(nnx.Module):
    def __init__(self, cfg: T5Config, *, has_relative_attention_bias: bool, rngs: nnx.Rngs):
        self.layer = nnx.List([
            T5LayerSelfAttention(cfg, has_relative_attention_bias=has_relative_attention_bias,
                                 rngs=rngs),
            T5LayerFF(cfg, rngs=rngs),
        ])

    def __call__(self, x, mask_bias, position_bias):
        return self.layer[1](self.layer[0](x, mask_bias, position_bias))


class T5Stack(nnx.Module):
    """The encoder stack; the token embedding lives in ``T5Encoder.shared``, as in HF."""

    def __init__(self, cfg: T5Config, *, rngs: nnx.Rngs):
        self.block = nnx.List([
            T5Block(cfg, has_relative_attention_bias=(i == 0), rngs=rngs)
            for i in range(cfg.num_layers)
        ])
        self.final_layer_norm = T5LayerNorm(cfg.d_model, cfg.layer_norm_epsilon)

    def __call__(self, x: jax.Array, attention_mask: jax.Array) -> jax.Array:
        """x: (B, L, d_model) embeddings; attention_mask: (B, L), 1 valid / 0 pad."""
        length = x.shape[1]
        # Additive key mask with the dtype's most negative value, as HF's eager path builds it.
        neg = jnp.finfo(jnp.float32).min
        mask_bias = jnp.where(attention_mask[:, None, None, :] > 0, 0.0, neg).astype(jnp.float32)
        position_bias = self.block[0].layer[0].SelfAttention.compute_bias(length)
        for blk in self.block:
            x = blk(x, mask_bias, position_bias)
        return self.final_layer_norm(x)


class T5Encoder(nnx.Module):
    """T5 encoder: token ids -> ``last_hidden_state``, matching ``transformers.T5EncoderModel``.

    Eval mode only (no dropout): it is a frozen feature extractor.
    """

    def __init__(self, cfg: T5Config, *, rngs: nnx.Rngs):
        self.config = cfg
        self.shared = nnx.Embed(cfg.vocab_size, cfg.d_model, rngs=rngs)
        self.encoder = T5Stack(cfg, rngs=rngs)

    def __call__(self, input_ids: jax.Array, attention_mask: jax.Array | None = None) -> jax.Array:
        """Encodes token ids.

        Args:
          input_ids: (B, L) int token ids.
          attention_mask: (B, L), 1 for tokens, 0 for padding; None means all valid. Padded
            positions are still computed (they attend to the valid tokens), like HF.
        Returns:
          (B, L, d_model) float32 last hidden state.
        """
        if attention_mask is None:
            attention_mask = jnp.ones(input_ids.shape, jnp.int32)
        return self.encoder(self.shared(input_ids), attention_mask)


# ---------------------------------------------------------------------------------------------
# Checkpoint loading


# Keys of a full (encoder-decoder) checkpoint that the encoder does not use.
_IGNORED_KEYS = (r"decoder\..*", r"lm_head\..*")
_TIED_EMBED_KEY = "encoder.embed_tokens.weight"


def _as_float32(x) -> np.ndarray:
    """A numpy or torch array (bfloat16 included) as a float32 numpy array."""
    if hasattr(x, "detach"):  # torch.Tensor, from pytorch_model.bin
        return x.detach().float().numpy()
    return np.asarray(x, np.float32)


def _fill_params(model: T5Encoder, state: Mapping[str, np.ndarray], source: str) -> None:
    """Strictly copies an HF state dict into ``model``: every encoder key used, every param set.

    The module's parameter paths mirror HF names, so the generic converter's default naming
    (path joined by dots; ``nnx.Linear`` kernels are the transposed torch weights) is the table.
    """
    state = dict(state)
    tied = state.pop(_TIED_EMBED_KEY, None)  # tied with shared.weight; safetensors dedupes it
    if tied is not None:
        if "shared.weight" not in state:
            state["shared.weight"] = tied
        elif not np.array_equal(_as_float32(tied), _as_float32(state["shared.weight"])):
            raise ValueError(f"{source}: {_TIED_EMBED_KEY} differs from shared.weight; "
                             "this encoder assumes they are tied")
    try:
        load_torch_state(model, state, ignore=_IGNORED_KEYS, strict=True)
    except ConversionError as e:
        raise ConversionError(f"{source} does not match the T5 encoder of its config.json: {e}",
                              unused=e.unused, missing=e.missing, mismatched=e.mismatched) from e


# safetensors dtypes that numpy lacks (safetensors.numpy raises on them); read raw instead.
def _safetensors_raw_dtype(name: str):
    if name == "BF16":
        import ml_dtypes  # a jax dependency

        return np.dtype(ml_dtypes.bfloat16)
    raise TypeError(f"unsupported safetensors dtype {name}")


def _read_safetensors(path: str) -> dict[str, np.ndarray]:
    """All tensors of one .safetensors file as numpy arrays (bfloat16 included)."""
    from safetensors import safe_open

    out: dict[str, np.ndarray] = {}
    raw: list[str] = []
    with safe_open(path, framework="numpy") as f:
        for key in f.keys():
            try:
                out[key] = f.get_tensor(key)
            except TypeError:  # numpy has no such dtype (bfloat16)
                raw.append(key)
    if raw:
        with open(path, "rb") as fh:
            (n,) = struct.unpack("<Q", fh.read(8))
            header = json.loads(fh.read(n))
        data = np.memmap(path, dtype=np.uint8, mode="r", offset=8 + n)
        for key in raw:
            info = header[key]
            start, end = info["data_offsets"]
            dtype = _safetensors_raw_dtype(info["dtype"])
            out[key] = np.array(data[start:end].view(dtype).reshape(info["shape"]))
    return out


def weight_files(directory: str | os.PathLike) -> list[str]:
    """The weight files ``load_t5_encoder`` reads from ``directory``, in preference order.

    ``model.safetensors``, else the shards of ``model.safetensors.index.json``, else
    ``pytorch_model.bin``. Raises T5CheckpointNotFoundError when there are none.
    """
    directory = os.fspath(directory)
    if not os.path.isdir(directory):
        problem = "is not a directory" if os.path.exists(directory) else "does not exist"
        raise T5CheckpointNotFoundError(missing_checkpoint_message(directory, problem))
    single = os.path.join(directory, SAFETENSORS_NAME)
    if os.path.isfile(single):
        return [single]
    index = os.path.join(directory, SAFETENSORS_INDEX_NAME)
    if os.path.isfile(index):
        with open(index, encoding="utf-8") as f:
            shards = sorted(set(json.load(f)["weight_map"].values()))
        return [os.path.join(directory, s) for s in shards]
    torch_bin = os.path.join(directory, TORCH_WEIGHTS_NAME)
    if os.path.isfile(torch_bin):
        return [torch_bin]
    raise T5CheckpointNotFoundError(missing_checkpoint_message(
        directory, f"holds no weights ({SAFETENSORS_NAME} or {TORCH_WEIGHTS_NAME})"))


def load_t5_encoder(directory: str | os.PathLike) -> tuple[T5Encoder, T5Config]:
    """Builds a T5Encoder from a local HF checkpoint directory and fills it strictly.

    Reads ``config.json`` and the weights (see ``weight_files``). Decoder / LM-head keys of a full
    T5 checkpoint are ignored; the tied ``encoder.embed_tokens.weight`` may be absent. Every other
    key must map to a parameter and every parameter must be filled, with matching shapes.

    Raises:
      T5CheckpointNotFoundError (a FileNotFoundError): no directory, config or weights; the
        message says what to download.
      ConversionError (a ValueError): the weights do not match the config; it lists the
        unused and missing keys and the shape mismatches.
    """
    directory = os.fspath(directory)
    files = weight_files(directory)
    config_path = os.path.join(directory, "config.json")
    if not os.path.isfile(config_path):
        raise T5CheckpointNotFoundError(missing_checkpoint_message(directory, "has no config.json"))
    cfg = T5Config.from_json(config_path)
    state: dict[str, np.ndarray] = {}
    for path in files:
        # .bin: torch.load(weights_only=True); needs torch, and says so when it is missing.
        state.update(state_dict_from_file(path) if path.endswith(".bin")
                     else _read_safetensors(path))
    # Abstract (shape-only) module: no random init of weights that are all overwritten below.
    model = nnx.eval_shape(lambda: T5Encoder(cfg, rngs=nnx.Rngs(0)))
    _fill_params(model, state, source=", ".join(files))
    return model, cfg
