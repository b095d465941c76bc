"""Small pieces shared by the models: L2 normalization, rng splitting, and the
pre-norm Mamba block (``LayerNorm -> Mamba-1``, torch names ``norm`` / ``mixer`` as mamba_ssm's
``Block``)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from mambaplace_jax.nn.mamba import Mamba

from .config import ModelConfig


def l2_normalize(x: jax.Array, axis: int = -1, eps: float = 1e-12) -> jax.Array:
    """``torch.nn.functional.normalize``: x / max(||x||, eps); zero vectors stay zero (finite grads)."""
    sq = jnp.sum(jnp.square(x), axis=axis, keepdims=True)
    return x * jax.lax.rsqrt(jnp.maximum(sq, eps * eps))


def split_rng(rng: jax.Array | None, n: int) -> list:
    """n keys from `rng`, or n Nones when there is no key (eval / no dropout)."""
    return [None] * n if rng is None else list(jax.random.split(rng, n))


class MambaBlock(nnx.Module):
    """``mixer(norm(x))`` with an optional residual (``x + mixer(norm(x))``).

    The released MambaPlace ``Block`` (docs/reference.md, B.3 ii) returns ``mixer(LayerNorm(x))`` and the
    caller decides about the residual; this module does the same with `residual`.
    """

    def __init__(self, d_model: int, cfg: ModelConfig, *, rngs: nnx.Rngs):
        self.norm = nnx.LayerNorm(d_model, epsilon=1e-5, use_fast_variance=False, rngs=rngs)
        self.mixer = Mamba(d_model, d_state=cfg.mamba.d_state, d_conv=cfg.mamba.d_conv,
                           expand=cfg.mamba.expand, scan_mode=cfg.scan_mode, rngs=rngs)

    def __call__(self, x: jax.Array, *, mask: jax.Array | None = None, residual: bool) -> jax.Array:
        """x (B, L, D), mask (B, L) bool True = real (masked steps do not touch the scan state)."""
        y = self.mixer(self.norm(x), mask=mask)
        return x + y if residual else y
