import jax.numpy as jnp

_main = {}


def apply(name, pn):
    """Patch ``pn._object_moments`` (read at trace time) with variant ``name``; ``base``: main's."""
    _main.setdefault("fn", pn._object_moments)
    pn._object_moments = _main["fn"]
    if name == "base":
        return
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
