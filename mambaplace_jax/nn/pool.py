"""``max_pool``: the one max-pooling of the project, with torch's ``max(dim)`` gradient.

Every pooling site (hint tokens, hints, objects of a cell, PointNet++ neighbours and points) uses
it. Its gradient goes to ONE element per output, the arg-max (the first on ties), as torch's
``max(dim)`` backward does. ``jnp.max``'s own gradient splits among ties (1/count), and under
``jax_disable_most_optimizations`` it became non-finite in the language encoder; this one is a
plain select, finite under any compilation.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp


@functools.partial(jax.custom_vjp, nondiff_argnums=(1,))
def _max(x: jax.Array, axis: int) -> jax.Array:
    return jnp.max(x, axis=axis)


def _max_fwd(x, axis):
    out = jnp.max(x, axis=axis)
    return out, (x, out)


def _max_bwd(axis, res, g):
    x, out = res
    # The first position equal to the maximum, as torch: one plain min-reduction given the
    # maximum (about 2x faster on CPU than argmax's value-and-index reduction).
    iota = jax.lax.broadcasted_iota(jnp.int32, x.shape, axis)
    hit = jnp.where(x == jnp.expand_dims(out, axis), iota, x.shape[axis])
    first = jnp.min(hit, axis=axis, keepdims=True)
    return (jnp.where(iota == first, jnp.expand_dims(g, axis), jnp.zeros((), g.dtype)),)


_max.defvjp(_max_fwd, _max_bwd)


def max_pool(x: jax.Array, mask: jax.Array | None = None, *, axis: int) -> jax.Array:
    """Max of x (..., F) over ``axis`` (not the feature axis) where ``mask`` is True.

    Args:
      x: (..., F).
      mask: x.shape[:-1] bool (True = take part), or None for the plain max over all positions
        (the references' unmasked pooling).
      axis: the pooled axis.

    Returns:
      x with ``axis`` removed; 0 where no position is valid. The gradient goes to the arg-max.
    """
    axis = axis % x.ndim
    if axis == x.ndim - 1:
        raise ValueError("max_pool pools a position axis, not the feature axis")
    if mask is None:
        return _max(x, axis)
    m = jnp.expand_dims(mask.astype(bool), -1)
    out = _max(jnp.where(m, x, jnp.asarray(-jnp.inf, x.dtype)), axis)
    return jnp.where(jnp.any(m, axis=axis), out, jnp.zeros((), x.dtype))
