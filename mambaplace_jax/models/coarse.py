"""The coarse (cell retrieval) model: a text tower and a cell tower into one D-dim space."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from .cell_encoder import CellEncoder
from .common import l2_normalize, split_rng
from .config import ModelConfig
from .language_encoder import LanguageEncoder
from .object_encoder import ObjectEncoder


def object_rows(batch: dict, *, mask_objects: bool = True) -> jax.Array:
    """(B, M) bool: the object slots that count (valid samples; real objects if `mask_objects`)."""
    mask = batch["object_mask"].astype(bool)
    rows = mask if mask_objects else jnp.ones_like(mask)
    if "valid" in batch:
        rows = rows & batch["valid"].astype(bool)[:, None]
    return rows


class CoarseModel(nnx.Module):
    """Reference ``CellRetrievalNetwork`` (docs/reference.md, B.4) for every family.

    Submodules: ``object_encoder`` (B.1), ``language_encoder`` (B.2 with the family's text mixer),
    ``cell_encoder`` (the family's object mixer). Torch checkpoints map onto these paths through
    ``torch_names.TORCH_RENAMES`` (only the cell mixer moves: ``obj_inter_module.*`` /
    ``layers.*`` -> ``cell_encoder.*``).

    The object encoder always masks padded object slots (the reference has none in the coarse
    stage: it encodes exactly the objects of each cell); ``reference_quirks`` only changes the
    mixers (see ``cell_encoder`` / ``language_encoder``).
    """

    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs):
        self.cfg = cfg
        self.object_encoder = ObjectEncoder(cfg, cfg.coarse_embed_dim, rngs=rngs)
        self.language_encoder = LanguageEncoder(cfg, cfg.coarse_embed_dim, is_fine=False, rngs=rngs)
        self.cell_encoder = CellEncoder(cfg, rngs=rngs)

    def encode_text(self, batch: dict, *, train: bool = False, rng: jax.Array | None = None) -> jax.Array:
        """(B, D) L2-normalized text descriptors from the hint fields of `batch`."""
        return self.language_encoder(batch, train=train, rng=rng)

    def encode_cells(self, batch: dict, *, train: bool = False, rng: jax.Array | None = None) -> jax.Array:
        """(B, D) L2-normalized cell descriptors from the object fields of `batch`."""
        r_obj, r_cell = split_rng(rng, 2)
        rows = object_rows(batch)
        objects = self.object_encoder(batch, object_mask=rows, train=train, rng=r_obj)
        return self.cell_encoder(l2_normalize(objects), batch["object_mask"], train=train, rng=r_cell)

    def __call__(self, batch: dict, *, train: bool = False, rng: jax.Array | None = None
                 ) -> tuple[jax.Array, jax.Array]:
        """``(text (B, D), cells (B, D))``, both L2-normalized."""
        r_text, r_cell = split_rng(rng, 2)
        return (self.encode_text(batch, train=train, rng=r_text),
                self.encode_cells(batch, train=train, rng=r_cell))
