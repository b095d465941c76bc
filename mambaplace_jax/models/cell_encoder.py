"""Cell encoders: mix the object vectors of a cell, max-pool, L2-normalize (docs/reference.md, B.4).

Input: the first ``cell.slots`` (28) object vectors of each cell, each L2-normalized.

* ``text2loc``: ``obj_inter_module`` = ``transformer_layers`` x TransformerEncoderLayer(D, heads,
  ff_dim) (x <- layer(x), no extra residual), max over the objects.
* ``mambaplace`` (the paper's PCM, eqs. 6-9): ``cell.pcm_blocks`` residual blocks
  x <- x + Mamba(LayerNorm(x)) (``cell.pcm_residual=False``: x <- Mamba(LayerNorm(x)), the
  release's block without its residual). Eq. 6 M = Linear(LN(I)) is the norm + ``in_proj``; eq. 7
  H1 = SiLU(DwConv(M)), G1 = SelectiveSSM(H1) the conv + scan path; eq. 8 G2 = SiLU(Linear(M))
  the gate z; eq. 9 P' = Linear(G1 * G2) ``out_proj`` (mamba_ssm multiplies the paths, the paper
  writes "+"); the residual is the paper's "residual connections". Single forward scan in stored
  object order.
* ``mambaplace_release``: ``layers`` = LayerNorm -> Mamba-1, no residual (the release discards it).

Padding. Default: the object mask goes into every mixer (key padding mask / Mamba mask, where a
masked slot leaves the scan state untouched) and the max runs over valid objects only, so padded
slots cannot change the output. ``reference_quirks``: padded slots are zero vectors, the cell is
zero-padded to exactly 28 slots, nothing is masked and the max includes the zero slots (for the
release the zeros become LayerNorm(0) = the LN bias inside the Mamba input).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from mambaplace_jax.nn.attention import TransformerEncoderLayer

from mambaplace_jax.nn.pool import max_pool

from .common import MambaBlock, l2_normalize, split_rng
from .config import ModelConfig


class CellEncoder(nnx.Module):
    """Torch names: ``obj_inter_module.<i>`` (text2loc), ``layers.{norm,mixer}`` (release);
    ours: ``pcm_blocks.<i>.{norm,mixer}`` (mambaplace)."""

    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        d, c = cfg.coarse_embed_dim, cfg.cell
        obj_inter = layers = pcm = None
        if cfg.family == "text2loc":
            obj_inter = nnx.List([
                TransformerEncoderLayer(d, c.heads, c.ff_dim, cfg.dropout, rngs=rngs)
                for _ in range(c.transformer_layers)])
        elif cfg.family == "mambaplace_release":
            layers = MambaBlock(d, cfg, rngs=rngs)
        else:
            pcm = nnx.List([MambaBlock(d, cfg, rngs=rngs) for _ in range(c.pcm_blocks)])
        self.obj_inter_module, self.layers, self.pcm_blocks = obj_inter, layers, pcm

    def __call__(
        self,
        objects: jax.Array,
        object_mask: jax.Array,
        *,
        train: bool = False,
        rng: jax.Array | None = None,
    ) -> jax.Array:
        """Cell descriptors.

        Args:
          objects: (B, M, D) per-object vectors, L2-normalized.
          object_mask: (B, M) bool, True for real objects.
          train, rng: dropout of the transformer layers.

        Returns:
          (B, D), L2-normalized.
        """
        slots = self.cfg.cell.slots
        x, mask = objects[:, :slots], object_mask[:, :slots].astype(bool)
        if self.cfg.reference_quirks:
            x = jnp.where(mask[..., None], x, 0.0)
            x = jnp.pad(x, ((0, 0), (0, slots - x.shape[1]), (0, 0)))
            mask = None
        if self.obj_inter_module is not None:
            for layer, key in zip(self.obj_inter_module, split_rng(rng, len(self.obj_inter_module))):
                x = layer(x, key_padding_mask=mask, train=train, rng=key)
        elif self.layers is not None:
            x = self.layers(x, mask=mask, residual=False)
        else:
            for block in self.pcm_blocks:
                x = block(x, mask=mask, residual=self.cfg.cell.pcm_residual)
        return l2_normalize(max_pool(x, mask, axis=1))
