"""Multi-head attention and post-norm transformer layers matching `torch.nn`.

Layout: our API is batch-first, (B, L, D). The PyTorch originals run `torch.nn` layers with
`batch_first=False`, i.e. (L, B, D); parity tests transpose.

Masks are boolean with True = VALID / may attend (the opposite of torch's `key_padding_mask`,
where True means "ignore"). Passing no mask reproduces the unmasked torch reference exactly. A
query whose keys are all masked gets all-zero attention weights, so its attention output is
`out_proj.bias` (torch would return NaN); nothing becomes NaN.

Torch state-dict names are reproduced through the attribute names (`self_attn`, `multihead_attn`,
`linear1`, `linear2`, `norm1..3`, `out_proj`) plus a `torch_params()` hook on
`MultiheadAttention` for torch's stacked `in_proj_weight` / `in_proj_bias`; `mambaplace_jax.convert`
reads both.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import nnx

from .mlp import torch_linear


def _split_rng(rng: jax.Array | None, n: int, *, needed: bool, who: str):
    """n dropout keys (or n Nones when dropout is inactive)."""
    if not needed:
        return [None] * n
    if rng is None:
        raise ValueError(f"{who}: `rng` is required when train=True and dropout > 0")
    return list(jax.random.split(rng, n))


def _fmix32(h: jax.Array) -> jax.Array:
    # murmur3's 32-bit finalizer: a bijection of uint32 with full avalanche
    h = (h ^ (h >> 16)) * jnp.uint32(0x85EBCA6B)
    h = (h ^ (h >> 13)) * jnp.uint32(0xC2B2AE35)
    return h ^ (h >> 16)


class Dropout(nnx.Module):
    """`torch.nn.Dropout` / `nnx.Dropout`: in training, zero each element with probability
    `rate` and scale the others by 1 / (1 - rate); otherwise the identity.

    The mask is not drawn with threefry: two 32-bit words from the key seed a counter hash over
    the element index (murmur3's finalizer, twice), a few integer ops per element. On XLA:CPU
    threefry bits for the masks, recomputed again in the backward, were 27 % of the small
    text2loc fine train step and 11 % of the default coarse one. The keep probability is exact to
    2^-32; the bits are not cryptographic, only unbiased and uncorrelated across elements and keys
    (tested in tests/test_models.py).
    """

    def __init__(self, rate: float):
        self.rate = float(rate)

    def __call__(self, x: jax.Array, *, deterministic: bool, rngs: jax.Array | None = None):
        if deterministic or self.rate == 0.0:
            return x
        if rngs is None:
            raise ValueError("Dropout: a key (`rngs`) is required in training")
        if self.rate >= 1.0:
            return jnp.zeros_like(x)
        n = math.prod(x.shape)
        if n >= 2**32:
            raise ValueError(f"Dropout: {n} elements; the mask's counter is 32-bit")
        s0, s1 = jax.random.bits(rngs, (2,), jnp.uint32)
        h = _fmix32(_fmix32(jax.lax.iota(jnp.uint32, n).reshape(x.shape) ^ s0) + s1)
        keep = h >= jnp.uint32(min(round(self.rate * 2**32), 2**32 - 1))
        return jnp.where(keep, x / (1.0 - self.rate), jnp.zeros((), x.dtype))


class MultiheadAttention(nnx.Module):
    """`torch.nn.MultiheadAttention` (kdim = vdim = embed_dim, bias=True), batch-first.

    Parameters: `in_proj` = nnx.Linear(D, 3D) whose kernel is torch `in_proj_weight.T` (columns
    q | k | v) and bias `in_proj_bias`; `out_proj` = nnx.Linear(D, D). Initialised as torch does:
    xavier-uniform in_proj, zero biases, torch-Linear-uniform out_proj weight.
    """

    def __init__(
        self,
        embed_dim: int,
        num_heads: int,
        *,
        dropout: float = 0.0,
        rngs: nnx.Rngs,
        param_dtype=jnp.float32,
    ):
        if embed_dim % num_heads:
            raise ValueError(f"embed_dim {embed_dim} is not divisible by num_heads {num_heads}")
        self.embed_dim = embed_dim
        self.num_heads = num_heads
        self.in_proj = nnx.Linear(
            embed_dim,
            3 * embed_dim,
            kernel_init=nnx.initializers.xavier_uniform(),
            bias_init=nnx.initializers.zeros_init(),
            param_dtype=param_dtype,
            rngs=rngs,
        )
        self.out_proj = torch_linear(embed_dim, embed_dim, rngs=rngs, param_dtype=param_dtype)
        self.out_proj.bias.set_value(jnp.zeros((embed_dim,), param_dtype))
        self.dropout = Dropout(dropout)

    def torch_params(self):
        # torch stacks q;k;v on dim 0 of one (3D, D) tensor; out_proj is a plain Linear.
        return {
            "in_proj_weight": (("in_proj", "kernel"), "transpose"),
            "in_proj_bias": (("in_proj", "bias"), None),
        }

    def __call__(
        self,
        query: jax.Array,
        key: jax.Array,
        value: jax.Array,
        *,
        key_padding_mask: jax.Array | None = None,
        attn_mask: jax.Array | None = None,
        train: bool = False,
        rng: jax.Array | None = None,
    ) -> jax.Array:
        """Scaled dot-product attention over `num_heads` heads.

        Args:
          query: (B, L, D).
          key, value: (B, S, D).
          key_padding_mask: optional bool (B, S), True for VALID keys.
          attn_mask: optional bool (L, S), (B, L, S) or (B, H, L, S), True where query l may
            attend to key s (torch float/additive masks are not supported).
          train: apply dropout to the attention weights (as torch does).
          rng: dropout key, required when train and dropout > 0.

        Returns:
          (B, L, D). Queries with no attendable key get zero attention (output = out_proj.bias).
        """
        if train and self.dropout.rate > 0 and rng is None:
            raise ValueError("MultiheadAttention: `rng` is required when train=True and dropout > 0")
        b, l, d = query.shape
        s = key.shape[1]
        h, hd = self.num_heads, d // self.num_heads
        w = self.in_proj.kernel.get_value()
        bias = self.in_proj.bias.get_value()
        q = query @ w[:, :d] + bias[:d]
        k = key @ w[:, d : 2 * d] + bias[d : 2 * d]
        v = value @ w[:, 2 * d :] + bias[2 * d :]
        q = q.reshape(b, l, h, hd)
        k = k.reshape(b, s, h, hd)
        v = v.reshape(b, s, h, hd)
        logits = jnp.einsum("blhc,bshc->bhls", q, k) / math.sqrt(hd)

        mask = None
        if key_padding_mask is not None:
            mask = key_padding_mask.astype(bool)[:, None, None, :]
        if attn_mask is not None:
            am = attn_mask.astype(bool)
            am = am[None, None] if am.ndim == 2 else am[:, None] if am.ndim == 3 else am
            mask = am if mask is None else mask & am
        if mask is not None:
            mask = jnp.broadcast_to(mask, logits.shape)
            # A finite fill keeps fully masked rows finite; exp(min - max) is exactly 0 otherwise.
            logits = jnp.where(mask, logits, jnp.finfo(logits.dtype).min)
        weights = jax.nn.softmax(logits, axis=-1)
        if mask is not None:
            weights = jnp.where(mask, weights, 0.0)
        weights = self.dropout(weights, deterministic=not train, rngs=rng)
        out = jnp.einsum("bhls,bshc->blhc", weights, v).reshape(b, l, d)
        return self.out_proj(out)


def _layer_norm(d_model: int, eps: float, rngs: nnx.Rngs) -> nnx.LayerNorm:
    # use_fast_variance=False: torch computes E[(x - mean)^2], not E[x^2] - mean^2.
    return nnx.LayerNorm(d_model, epsilon=eps, use_fast_variance=False, rngs=rngs)


class TransformerEncoderLayer(nnx.Module):
    """`torch.nn.TransformerEncoderLayer` defaults: post-norm, ReLU, LayerNorm eps 1e-5.

    x = norm1(x + drop(self_attn(x, x, x))); x = norm2(x + drop(linear2(drop(relu(linear1(x)))))).
    """

    def __init__(
        self,
        d_model: int,
        nhead: int,
        dim_feedforward: int = 2048,
        dropout: float = 0.1,
        *,
        layer_norm_eps: float = 1e-5,
        rngs: nnx.Rngs,
    ):
        self.dropout_rate = dropout
        self.self_attn = MultiheadAttention(d_model, nhead, dropout=dropout, rngs=rngs)
        self.linear1 = torch_linear(d_model, dim_feedforward, rngs=rngs)
        self.linear2 = torch_linear(dim_feedforward, d_model, rngs=rngs)
        self.norm1 = _layer_norm(d_model, layer_norm_eps, rngs)
        self.norm2 = _layer_norm(d_model, layer_norm_eps, rngs)
        # torch's dropout, dropout1 and dropout2 share one rate; one stateless module serves all.
        self.dropout = Dropout(dropout)

    def __call__(
        self,
        src: jax.Array,
        *,
        key_padding_mask: jax.Array | None = None,
        attn_mask: jax.Array | None = None,
        train: bool = False,
        rng: jax.Array | None = None,
    ) -> jax.Array:
        """(B, L, D) -> (B, L, D); masks as in `MultiheadAttention` (True = valid)."""
        r_att, r1, r_ff, r2 = _split_rng(
            rng, 4, needed=train and self.dropout_rate > 0, who="TransformerEncoderLayer"
        )
        det = not train
        x = src
        sa = self.self_attn(
            x, x, x, key_padding_mask=key_padding_mask, attn_mask=attn_mask, train=train, rng=r_att
        )
        x = self.norm1(x + self.dropout(sa, deterministic=det, rngs=r1))
        ff = self.linear2(self.dropout(jax.nn.relu(self.linear1(x)), deterministic=det, rngs=r_ff))
        return self.norm2(x + self.dropout(ff, deterministic=det, rngs=r2))


class TransformerDecoderLayer(nnx.Module):
    """`torch.nn.TransformerDecoderLayer` defaults: post-norm, ReLU, LayerNorm eps 1e-5.

    x = norm1(x + drop(self_attn(x, x, x)));
    x = norm2(x + drop(multihead_attn(x, memory, memory)));
    x = norm3(x + drop(linear2(drop(relu(linear1(x)))))).
    """

    def __init__(
        self,
        d_model: int,
        nhead: int,
        dim_feedforward: int = 2048,
        dropout: float = 0.1,
        *,
        layer_norm_eps: float = 1e-5,
        rngs: nnx.Rngs,
    ):
        self.dropout_rate = dropout
        self.self_attn = MultiheadAttention(d_model, nhead, dropout=dropout, rngs=rngs)
        self.multihead_attn = MultiheadAttention(d_model, nhead, dropout=dropout, rngs=rngs)
        self.linear1 = torch_linear(d_model, dim_feedforward, rngs=rngs)
        self.linear2 = torch_linear(dim_feedforward, d_model, rngs=rngs)
        self.norm1 = _layer_norm(d_model, layer_norm_eps, rngs)
        self.norm2 = _layer_norm(d_model, layer_norm_eps, rngs)
        self.norm3 = _layer_norm(d_model, layer_norm_eps, rngs)
        self.dropout = Dropout(dropout)

    def __call__(
        self,
        tgt: jax.Array,
        memory: jax.Array,
        *,
        tgt_key_padding_mask: jax.Array | None = None,
        memory_key_padding_mask: jax.Array | None = None,
        tgt_mask: jax.Array | None = None,
        memory_mask: jax.Array | None = None,
        train: bool = False,
        rng: jax.Array | None = None,
    ) -> jax.Array:
        """Decode.

        Args:
          tgt: (B, L, D) queries.
          memory: (B, S, D).
          tgt_key_padding_mask: optional bool (B, L), True for valid target positions.
          memory_key_padding_mask: optional bool (B, S), True for valid memory positions.
          tgt_mask: optional bool (L, L) / (B, L, L), True = may attend (self-attention).
          memory_mask: optional bool (L, S) / (B, L, S), True = may attend (cross-attention).
          train: enable dropout; rng: its key (required when train and dropout > 0).

        Returns:
          (B, L, D).
        """
        keys = _split_rng(
            rng, 6, needed=train and self.dropout_rate > 0, who="TransformerDecoderLayer"
        )
        det = not train
        x = tgt
        sa = self.self_attn(
            x,
            x,
            x,
            key_padding_mask=tgt_key_padding_mask,
            attn_mask=tgt_mask,
            train=train,
            rng=keys[0],
        )
        x = self.norm1(x + self.dropout(sa, deterministic=det, rngs=keys[1]))
        ca = self.multihead_attn(
            x,
            memory,
            memory,
            key_padding_mask=memory_key_padding_mask,
            attn_mask=memory_mask,
            train=train,
            rng=keys[2],
        )
        x = self.norm2(x + self.dropout(ca, deterministic=det, rngs=keys[3]))
        ff = self.linear2(
            self.dropout(jax.nn.relu(self.linear1(x)), deterministic=det, rngs=keys[4])
        )
        return self.norm3(x + self.dropout(ff, deterministic=det, rngs=keys[5]))
