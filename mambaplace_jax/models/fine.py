"""The fine (position regression) model: hints x objects of one cell -> (x, y) in the cell.

Common inputs: object tokens o (B, M=16, Df) = the object encoder's outputs, L2-normalized;
hint tokens h (B, 6, Df) = ``language_encoder.hint_tokens`` (not normalized). Output: (B, 2), the
position in cell-normalized coordinates (unconstrained). Each cross-attention layer is a post-norm
``TransformerDecoderLayer(Df, heads, ff_dim)`` (self-attention, cross-attention, FFN).

Fusion per family (``ModelConfig.fine_fusion``):

* ``ccat`` (text2loc, docs/reference.md, B.5): for i < decoder_layers:
  o <- cross_objects[i](tgt=o, memory=h); h <- cross_hints[i](tgt=h, memory=o); max over the
  hints; ``mlp_offsets`` = Linear(Df, Df/2) -> ReLU -> Linear(Df/2, 2).
* ``ccam_release`` (mambaplace_release, MP first commit ``f3c6799``): the ccat cascade, plus after
  cross_hints[0]: h <- layers(h) + h, ``layers`` = LayerNorm -> Mamba-1. With
  ``reference_quirks`` that Mamba receives the sequence-first tensor as the release does, i.e. it
  scans across the BATCH axis (sample b depends on samples < b); otherwise it scans the 6 hints.
* ``ccam`` (mambaplace, the paper's eqs. 11-16; point-cloud features are the query, text the key
  and value in every cross-attention): o <- cross_objects[0](tgt=o, memory=h) (eqs. 11-12); then
  for each of the ``fine.mamba_blocks`` Mamba blocks: o <- o + Mamba(LayerNorm(o)) (masked by
  the object mask; eq. 13, "Q', K', V' = Mamba(Z1')") followed by o <- cross_objects[i+1](tgt=o,
  memory=h) (eqs. 14-16), so there are mamba_blocks + 1 cross-attention layers
  (``fine.decoder_layers`` is not used by ccam). The regressor pools the final query stream: a
  max over the valid objects (the hints are only keys/values here), then ``mlp_offsets``.

Masks (default): the object mask is the key padding mask wherever objects are keys (self-attention
of cross_objects, memory of cross_hints) and the Mamba mask; padded objects therefore cannot change
the output. ``reference_quirks``: no masks and every object slot is encoded as an object, as the
reference's "pad" objects are (the data should then fill pad slots like the reference).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from mambaplace_jax.nn.attention import TransformerDecoderLayer
from mambaplace_jax.nn.mlp import torch_linear
from mambaplace_jax.nn.pool import max_pool

from .coarse import object_rows
from .common import MambaBlock, l2_normalize, split_rng
from .config import ModelConfig
from .language_encoder import LanguageEncoder
from .object_encoder import ObjectEncoder


class OffsetMLP(nnx.Module):
    """Reference ``get_mlp_offset([D, D // 2, 2])``: Linear -> ReLU -> Linear (torch ``0`` / ``2``)."""

    def __init__(self, d: int, *, rngs: nnx.Rngs):
        self.fc1 = torch_linear(d, d // 2, rngs=rngs)
        self.fc2 = torch_linear(d // 2, 2, rngs=rngs)

    def torch_params(self):
        return {"0": (("fc1",), None), "2": (("fc2",), None)}

    def __call__(self, x: jax.Array) -> jax.Array:
        """(..., D) -> (..., 2)."""
        return self.fc2(jax.nn.relu(self.fc1(x)))


class FineModel(nnx.Module):
    """Reference ``CrossMatch`` (docs/reference.md, B.5) and the paper's CCAM; see the module docstring.

    Attribute names are the torch names: ``object_encoder``, ``language_encoder``,
    ``cross_objects``, ``cross_hints``, ``layers`` (release Mamba block), ``mlp_offsets``; ours:
    ``mamba_blocks`` (ccam).
    """

    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        d, f = cfg.fine_embed_dim, cfg.fine
        self.fusion = cfg.fine_fusion
        self.object_encoder = ObjectEncoder(cfg, d, rngs=rngs)
        self.language_encoder = LanguageEncoder(cfg, d, is_fine=True, rngs=rngs)

        def decoder():
            return TransformerDecoderLayer(d, f.heads, f.ff_dim, cfg.dropout, rngs=rngs)

        cross_hints = layers = mamba_blocks = None
        if self.fusion == "ccam":
            cross_objects = nnx.List([decoder() for _ in range(f.mamba_blocks + 1)])
            mamba_blocks = nnx.List([MambaBlock(d, cfg, rngs=rngs) for _ in range(f.mamba_blocks)])
        else:
            cross_objects = nnx.List([decoder() for _ in range(f.decoder_layers)])
            cross_hints = nnx.List([decoder() for _ in range(f.decoder_layers)])
            if self.fusion == "ccam_release":
                layers = MambaBlock(d, cfg, rngs=rngs)
        self.cross_objects, self.cross_hints = cross_objects, cross_hints
        self.layers, self.mamba_blocks = layers, mamba_blocks
        self.mlp_offsets = OffsetMLP(d, rngs=rngs)

    def __call__(self, batch: dict, *, train: bool = False, rng: jax.Array | None = None) -> jax.Array:
        """Predict the position in the cell.

        Args:
          batch: the fine batch (``xyz``, ``rgb`` (B, M, P, 3), ``object_*`` (B, M, ...),
            ``object_mask`` (B, M), hint fields, optional ``valid`` (B,)).
          train: dropout and BatchNorm batch statistics; rng: the dropout key (required when
            train and dropout > 0; also draws the PointNet FPS starts when given).

        Returns:
          (B, 2) predicted (x, y), cell-normalized.
        """
        quirks = self.cfg.reference_quirks
        r_obj, r_txt, r_fuse = split_rng(rng, 3)
        rows = object_rows(batch, mask_objects=not quirks)
        o = l2_normalize(self.object_encoder(batch, object_mask=rows, train=train, rng=r_obj))
        h = self.language_encoder.hint_tokens(batch, train=train, rng=r_txt)
        omask = None if quirks else batch["object_mask"].astype(bool)
        keys = split_rng(r_fuse, 2 * len(self.cross_objects))

        if self.fusion == "ccam":
            o = self.cross_objects[0](o, h, tgt_key_padding_mask=omask, train=train, rng=keys[0])
            for i, block in enumerate(self.mamba_blocks):
                o = block(o, mask=omask, residual=True)
                o = self.cross_objects[i + 1](o, h, tgt_key_padding_mask=omask, train=train,
                                              rng=keys[i + 1])
            return self.mlp_offsets(max_pool(o, omask, axis=1))

        for i in range(len(self.cross_objects)):
            o = self.cross_objects[i](o, h, tgt_key_padding_mask=omask, train=train, rng=keys[2 * i])
            h = self.cross_hints[i](h, o, memory_key_padding_mask=omask, train=train,
                                    rng=keys[2 * i + 1])
            if i == 0 and self.layers is not None:
                if quirks:  # the release feeds (6, B, D) to a batch-first Mamba: time = batch
                    h = jnp.swapaxes(self.layers(jnp.swapaxes(h, 0, 1), residual=False), 0, 1) + h
                else:
                    h = self.layers(h, residual=True)
        return self.mlp_offsets(max_pool(h, axis=1))
