"""Variants of ``mambaplace_jax.nn.pointnet._pooled_mlp`` for ``run.sh``: what the backward of each
checkpointed block keeps instead of recomputing. Built by editing main's source text, so that
each variant differs from main only by the lines replaced here."""

import inspect

import jax.numpy as jnp
from jax.ad_checkpoint import checkpoint_name

import mambaplace_jax.nn.pool as pool

KEEP = {"save_dots": ("edge_dot",), "save_small": ("pool_max", "moment_mean")}


def _edit(fn, old: str, new: str) -> str:
    src = inspect.getsource(fn)
    assert old in src, (fn.__name__, old)
    return src.replace(old, new)


def apply(name: str, pointnet) -> None:
    if name == "base":
        return
    names = ", ".join(repr(n) for n in KEEP[name])
    policy = f"policy=jax.checkpoint_policies.save_only_these_names({names})"
    src = _edit(pointnet._pooled_mlp, "lax.map(jax.checkpoint(pooled)", f"lax.map(jax.checkpoint(pooled, {policy})")
    if name == "save_dots":  # the edge Linear's output, (block, S, K, H)
        src = src.replace("h = nxt.linear(h)", "h = checkpoint_name(nxt.linear(h), 'edge_dot')")
    else:  # the max and the per-object means: 1/K of it and less
        def max_fwd(x, axis):
            out = checkpoint_name(jnp.max(x, axis=axis), "pool_max")
            return out, (x, out)

        pool._max.defvjp(max_fwd, pool._max_bwd)
        msrc = _edit(pointnet._object_moments, "mean = (w * h).sum((1, 2)) / jnp.maximum(n, 1.0)",
                     "mean = checkpoint_name((w * h).sum((1, 2)) / jnp.maximum(n, 1.0), 'moment_mean')")
        exec(msrc, vars(pointnet) | {"checkpoint_name": checkpoint_name}, ns := {})
        pointnet._object_moments = ns["_object_moments"]
    scope = vars(pointnet) | {"checkpoint_name": checkpoint_name}
    exec(src, scope, ns := {})
    pointnet._pooled_mlp = ns["_pooled_mlp"]
