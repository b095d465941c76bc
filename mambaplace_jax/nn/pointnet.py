"""PointNet++ (the PyG variant used by Text2Pos / Text2Loc / MambaPlace), vectorized with dense masks.

Reference: ``models/pointcloud/pointnet2.py`` (PyG 1.7.2, torch-cluster 1.6.0 CUDA kernels). Every object
has a fixed number of points ``P`` (256 in the reference, drawn by ``FixedPoints``), so all shapes are
static and sampling / neighbourhoods are computed for all objects at once.

Terminology: a *group* is what the reference feeds to one PointNet call — one PyG ``Batch``, i.e. the
objects of one cell (or, when pretraining the classifier, one batch of objects). Point indices in the
reference are global inside a group (object ``o``, point ``j`` -> ``o * N + j``), and one quirk of
``PointNetConv`` (the self-loop, see ``point_conv_neighbors``) crosses objects through that global
numbering, so the PointConv here works on whole groups ``(G, O, N, ...)``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax


def _sq_dist(a: jax.Array, b: jax.Array) -> jax.Array:
    """Squared L2 distance over the last axis (size 3), summed x, y, z in order like the CUDA kernels."""
    d = a - b
    out = d[..., 0] * d[..., 0]
    for k in range(1, d.shape[-1]):
        out = out + d[..., k] * d[..., k]
    return out


def num_fps_samples(n: int, ratio: float = 0.5) -> int:
    """Points kept by ``fps(ratio)`` from ``n`` points: ``ceil(ratio * n)`` (computed in float32 like torch)."""
    return int(np.ceil(np.float32(n) * np.float32(ratio)))


def farthest_point_sample(
    pos: jax.Array, n_samples: int, *, start: jax.Array | None = None
) -> jax.Array:
    """Iterative farthest point sampling per object (torch-cluster ``fps`` semantics).

    Keeps a running minimum of squared L2 distances to the points chosen so far and picks the point
    with the largest one next; ties go to the lowest index (the CUDA block reduction does the same).

    Args:
      pos: (M, N, 3) point positions of M objects.
      n_samples: points to keep per object (``num_fps_samples(N)`` for the reference ratio 0.5).
      start: (M,) int first index per object; ``None`` -> 0 (``random_start=False``). For the
        reference's ``random_start=True`` draw it, e.g. ``jax.random.randint(key, (M,), 0, N)``.

    Returns:
      (M, n_samples) int32 indices into the N points, in sampling order (first = ``start``).
    """
    m, n, _ = pos.shape
    if not 1 <= n_samples <= n:
        raise ValueError(f"n_samples must be in [1, {n}], got {n_samples}")
    if start is None:
        start = jnp.zeros((m,), jnp.int32)
    start = jnp.asarray(start, jnp.int32)

    def one(p: jax.Array, s: jax.Array) -> jax.Array:
        def step(carry, _):
            last, dist = carry
            dist = jnp.minimum(dist, _sq_dist(p, p[last]))
            nxt = jnp.argmax(dist).astype(jnp.int32)  # first maximum = lowest index
            return (nxt, dist), nxt

        dist0 = jnp.full((n,), jnp.inf, p.dtype)
        _, rest = lax.scan(step, (s, dist0), None, length=n_samples - 1)
        return jnp.concatenate([s[None], rest])

    return jax.vmap(one)(pos, start)


def radius_neighbors(
    pos_src: jax.Array, pos_query: jax.Array, r: float, max_neighbors: int = 32
) -> tuple[jax.Array, jax.Array]:
    """Radius neighbourhoods with the torch-cluster CUDA rule, per object.

    For each query point: the first ``max_neighbors`` source points in index order whose squared
    distance is strictly below ``r**2`` (``r**2`` is computed in float64, then cast, as in the kernel).

    Args:
      pos_src: (M, N, 3) source points.
      pos_query: (M, Q, 3) query points (same objects).
      r: radius.
      max_neighbors: K, the neighbour cap (PyG's ``max_num_neighbors`` default 32).

    Returns:
      idx: (M, Q, K) int32 source indices in increasing order; slots past the count hold 0.
      valid: (M, Q, K) bool, True for real neighbours.
    """
    n = pos_src.shape[1]
    r2 = jnp.asarray(float(r) * float(r), pos_src.dtype)
    inside = _sq_dist(pos_query[:, :, None, :], pos_src[:, None, :, :]) < r2  # (M, Q, N)
    k = min(max_neighbors, n)
    # Largest scores = inside points with the smallest index; top_k returns them in that order.
    score = jnp.where(inside, n - jnp.arange(n, dtype=jnp.int32), 0)
    top, _ = lax.top_k(score, k)
    valid = top > 0
    idx = jnp.where(valid, n - top, 0).astype(jnp.int32)
    if k < max_neighbors:
        pad = [(0, 0), (0, 0), (0, max_neighbors - k)]
        idx, valid = jnp.pad(idx, pad), jnp.pad(valid, pad)
    return idx, valid


def point_conv_neighbors(
    nbr_idx: jax.Array, nbr_valid: jax.Array, n_src: int
) -> tuple[jax.Array, jax.Array]:
    """Neighbour lists of PyG ``PointNetConv`` for one group, with its self-loop quirk.

    The reference builds ``edge_index`` from ``radius`` with group-global indices, then
    ``remove_self_loops`` (drops edges whose source index equals the target index *numerically*)
    and ``add_self_loops(num_nodes=#targets)`` (adds edge t -> t for every target t). Target t is
    the t-th *sampled* point of the group, source t the t-th point of the full (unsampled) set, so
    the net neighbour set of target t is its radius neighbours plus source point t — usually a
    different point, and for objects o >= 1 one of an earlier object (``t // n_src``). A radius
    neighbour that already is source t is kept once.

    Args:
      nbr_idx: (G, O, S, K) per-object source indices from ``radius_neighbors``.
      nbr_valid: (G, O, S, K) bool.
      n_src: N, source points per object.

    Returns:
      idx: (G, O, S, K + 1) int32 group-global source indices (into the group's O * N points);
        the last slot is the self-loop.
      valid: (G, O, S, K + 1) bool.
    """
    _, o, s, _ = nbr_idx.shape
    obj = jnp.arange(o, dtype=jnp.int32)[:, None, None]
    glob = obj * n_src + nbr_idx  # (G, O, S, K)
    target = (obj * s + jnp.arange(s, dtype=jnp.int32)[None, :, None])  # (O, S, 1) global target id
    target = jnp.broadcast_to(target, nbr_idx.shape[:-1] + (1,))
    dup = jnp.any(nbr_valid & (glob == target), axis=-1, keepdims=True)
    idx = jnp.concatenate([glob, target], axis=-1)
    valid = jnp.concatenate([nbr_valid, ~dup], axis=-1)
    return idx, valid


def gather_point_conv_inputs(
    x_src: jax.Array, pos_src: jax.Array, pos_tgt: jax.Array, idx: jax.Array
) -> jax.Array:
    """Messages' inputs ``concat(x_j, pos_j - pos_i)`` for every (target, neighbour slot).

    Args:
      x_src: (G, O, N, C) source features.
      pos_src: (G, O, N, 3) source positions.
      pos_tgt: (G, O, S, 3) target (sampled) positions.
      idx: (G, O, S, K') group-global source indices from ``point_conv_neighbors``.

    Returns:
      (G, O, S, K', C + 3).
    """
    g, o, n, c = x_src.shape
    flat_idx = idx.reshape(g, -1)
    take = jax.vmap(lambda a, i: jnp.take(a, i, axis=0))
    x_j = take(x_src.reshape(g, o * n, c), flat_idx).reshape(idx.shape + (c,))
    p_j = take(pos_src.reshape(g, o * n, 3), flat_idx).reshape(idx.shape + (3,))
    return jnp.concatenate([x_j, p_j - pos_tgt[..., None, :]], axis=-1)


def masked_max(h: jax.Array, valid: jax.Array, axis: int) -> jax.Array:
    """Max over ``axis`` of ``h`` (..., F) where ``valid`` (h.shape[:-1]); 0 where nothing is valid.

    PyG's scatter-max fills empty targets with 0; every PointConv target has its self-loop, so that
    case only arises for padded rows.
    """
    neg = jnp.asarray(-jnp.inf, h.dtype)
    out = jnp.max(jnp.where(valid[..., None], h, neg), axis=axis)
    return jnp.where(jnp.isneginf(out), jnp.zeros_like(out), out)


__all__ = [
    "farthest_point_sample",
    "gather_point_conv_inputs",
    "masked_max",
    "num_fps_samples",
    "point_conv_neighbors",
    "radius_neighbors",
]
