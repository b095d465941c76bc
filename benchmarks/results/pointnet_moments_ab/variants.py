import jax.numpy as jnp
def apply(name, pn):
    if name == "base":
        return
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
