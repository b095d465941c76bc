"""Training losses: symmetric contrastive (coarse), offset regression (fine), classification."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mambaplace_jax.models import l2_normalize


def contrastive_loss(text: jax.Array, cells: jax.Array, valid: jax.Array,
                     temperature: float = 0.1) -> jax.Array:
    """Symmetric InfoNCE, the two directions summed (docs/reference.md, C.1), in a stable
    log-softmax form.

    Args:
      text, cells: (B, D) embeddings of matching pairs (row i with row i); re-normalized here.
      valid: (B,) bool; padding rows take part neither as positives nor as negatives.
      temperature: fixed tau.

    Returns:
      Scalar mean over valid rows of -log p(cell_i | text_i) - log p(text_i | cell_i). Cells that
      appear twice in a batch count as negatives, as in the reference.
    """
    s = l2_normalize(text.astype(jnp.float32)) @ l2_normalize(cells.astype(jnp.float32)).T
    s = s / temperature
    pair = valid[:, None] & valid[None, :]
    s = jnp.where(pair, s, -jnp.inf)
    diag = jnp.diagonal(s)
    # Rows of padding are all -inf; give them a finite value and mask them out of the mean.
    lse_rows = jax.nn.logsumexp(jnp.where(valid[:, None], s, 0.0), axis=1)
    lse_cols = jax.nn.logsumexp(jnp.where(valid[None, :], s, 0.0), axis=0)
    per = (lse_rows - diag) + (lse_cols - diag)
    per = jnp.where(valid, per, 0.0)
    return per.sum() / jnp.maximum(valid.sum(), 1)


def offset_loss(pred: jax.Array, target: jax.Array, valid: jax.Array, weight: float = 5.0
                ) -> jax.Array:
    """``weight`` x MSE between (B, 2) predicted and target positions over valid rows."""
    err = jnp.sum((pred.astype(jnp.float32) - target) ** 2, axis=-1) / pred.shape[-1]
    return weight * jnp.sum(jnp.where(valid, err, 0.0)) / jnp.maximum(valid.sum(), 1)


def cross_entropy(logits: jax.Array, labels: jax.Array, valid: jax.Array) -> jax.Array:
    """Mean softmax cross-entropy over valid entries; logits (..., K), labels/valid (...)."""
    logp = jax.nn.log_softmax(logits.astype(jnp.float32), axis=-1)
    nll = -jnp.take_along_axis(logp, labels[..., None], axis=-1)[..., 0]
    return jnp.sum(jnp.where(valid, nll, 0.0)) / jnp.maximum(valid.sum(), 1)
