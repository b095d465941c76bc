import jax
import jax.numpy as jnp

_main = {}


def apply(name, pn):
    """Patch ``pn._object_moments`` / ``pn._normalize`` (read at trace time) with variant
    ``name``; ``base``: main's."""
    _main.setdefault("fn", pn._object_moments)
    _main.setdefault("normalize", pn._normalize)
    pn._object_moments, pn._normalize = _main["fn"], _main["normalize"]
    if name == "base":
        return
    if name == "autodiff":  # main before its custom VJPs: the same maths, autodiff's backward
        def _normalize(bn, h, mean, var):
            shape = mean.shape[:1] + (1,) * (h.ndim - 2) + mean.shape[-1:]
            dtype = jnp.result_type(h.dtype, bn.weight.get_value().dtype, jnp.float32)
            inv = jax.lax.rsqrt(var.reshape(shape).astype(dtype) + bn.eps)
            return ((h.astype(dtype) - mean.reshape(shape)) * inv * bn.weight.get_value()
                    + bn.bias.get_value())
        pn._normalize = _normalize
        pn._object_moments = _main["fn"].fun  # the undecorated function
    if name == "multiply":  # main before 843807b: products with a float copy of the mask
        def _object_moments(h, valid):
            w = valid[..., None].astype(h.dtype)
            n = w.sum((1, 2))
            mean = (w * h).sum((1, 2)) / jnp.maximum(n, 1.0)
            m2 = (w * jnp.square(h - mean[:, None, None])).sum((1, 2))
            return n[:, 0], mean, m2
        pn._object_moments = _object_moments
    if name == "einsum":
        def _object_moments(h, valid):
            w = valid.astype(h.dtype)
            n = w.sum((1, 2))
            mean = jnp.einsum("bsk,bskh->bh", w, h) / jnp.maximum(n, 1.0)[:, None]
            m2 = jnp.einsum("bsk,bskh->bh", w, jnp.square(h - mean[:, None, None]))
            return n, mean, m2
        pn._object_moments = _object_moments
    if name == "where":
        def _object_moments(h, valid):
            v = valid[..., None]
            n = valid.astype(h.dtype).sum((1, 2))
            mean = jnp.where(v, h, 0).sum((1, 2)) / jnp.maximum(n, 1.0)[:, None]
            m2 = jnp.where(v, jnp.square(h - mean[:, None, None]), 0).sum((1, 2))
            return n, mean, m2
        pn._object_moments = _object_moments
