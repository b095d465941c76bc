"""PointNet++ (the PyG variant used by Text2Pos / Text2Loc / MambaPlace), vectorized with dense masks.

Reference: ``models/pointcloud/pointnet2.py`` (PyG 1.7.2, torch-cluster 1.6.0 CUDA kernels). Every object
has a fixed number of points ``P`` (256 in the reference, drawn by ``FixedPoints``), so all shapes are
static and sampling / neighbourhoods are computed for all objects at once.

Terminology: a *group* is what the reference feeds to one PointNet call — one PyG ``Batch``, i.e. the
objects of one cell (or, when pretraining the classifier, one batch of objects). Point indices in the
reference are global inside a group (object ``o``, point ``j`` -> ``o * N + j``), and one quirk of
``PointNetConv`` (the self-loop, see ``point_conv_neighbors``) crosses objects through that global
numbering. Here the objects of all groups are rows of one flat list, each group's objects
consecutive (``object_layout``), and the self-loop is resolved through the row of the group's first
object. Cost: see ``_pooled_mlp`` (rows built a block of objects at a time, the last BatchNorm
after the max, padding compacted away with ``object_slots``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jax import lax

from .mlp import MLP, torch_linear
from .pool import max_pool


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
    # Running count, non-decreasing; int16 where it cannot overflow: the cumsum and the search
    # below 1.3-1.5x faster on CPU than in int32 (docs/performance-notes.md).
    dtype = jnp.int16 if n < 2**15 else jnp.int32
    count = jnp.cumsum(inside.astype(dtype), axis=-1)
    ks = jnp.arange(1, max_neighbors + 1, dtype=dtype)
    # The k-th inside point is the first position where the running count reaches k (a binary
    # search per row; several times faster than top_k / sorting on CPU).
    find = jax.vmap(lambda row: jnp.searchsorted(row, ks, side="left", method="scan"))
    idx = find(count.reshape(-1, n)).reshape(count.shape[:-1] + (max_neighbors,))
    valid = count[..., -1:] >= ks
    return jnp.where(valid, idx, 0).astype(jnp.int32), valid


def point_conv_neighbors(
    nbr_idx: jax.Array, nbr_valid: jax.Array, first: jax.Array, rank: jax.Array, n_src: int
) -> tuple[jax.Array, jax.Array]:
    """Neighbour lists of PyG ``PointNetConv``, with its self-loop quirk, on compacted objects.

    The reference builds ``edge_index`` from ``radius`` with indices global inside a cell, then
    ``remove_self_loops`` (drops edges whose source index equals the target index *numerically*)
    and ``add_self_loops(num_nodes=#targets)`` (adds edge t -> t for every target t). Target t is
    the t-th *sampled* point of the cell, source t the t-th point of the full (unsampled) set, so
    the net neighbour set of target t is its radius neighbours plus source point t — usually a
    different point, and for the cell's objects q >= 1 one of an earlier object (``t // n_src``).
    A radius neighbour that already is source t is kept once.

    Objects are rows of one flat list (``object_layout``): a cell's objects are consecutive rows
    from ``first``, the q-th of them at row ``first + q`` (``rank`` q).

    Args:
      nbr_idx: (C, S, K) per-object source indices from ``radius_neighbors``.
      nbr_valid: (C, S, K) bool.
      first: (C,) int, row of the first object of each row's cell.
      rank: (C,) int, position of each row inside its cell.
      n_src: N, source points per object.

    Returns:
      idx: (C, S, K + 1) int32 indices into the flat (C * N) source points; the last slot is
        the self-loop.
      valid: (C, S, K + 1) bool.
    """
    c, s, _ = nbr_idx.shape
    row = jnp.arange(c, dtype=jnp.int32)[:, None]
    target = rank[:, None] * s + jnp.arange(s, dtype=jnp.int32)  # (C, S) cell-global target id
    loop_row = first[:, None] + target // n_src
    loop_pt = target % n_src
    dup = jnp.any(nbr_valid & (nbr_idx == loop_pt[..., None]) & (loop_row == row)[..., None], -1)
    idx = jnp.concatenate([row[..., None] * n_src + nbr_idx, (loop_row * n_src + loop_pt)[..., None]], -1)
    valid = jnp.concatenate([nbr_valid, ~dup[..., None]], axis=-1)
    return idx.astype(jnp.int32), valid


def point_projection(x_src: jax.Array, pos_src: jax.Array, kernel: jax.Array) -> jax.Array:
    """The first Linear of ``local_nn`` without bias and target term, once per source point.

    The message input is ``concat(x_j, pos_j - pos_i)``, so its first Linear is
    ``(x_j W_x + pos_j W_p) - pos_i W_p + b``: the projection runs once per point instead of once
    per edge (~16x fewer rows at K = 32) and is gathered per edge (``point_messages``). Equal to
    the concat form up to float rounding.

    Args:
      x_src: (C, N, F) source features; pos_src: (C, N, 3); kernel: (F + 3, H).

    Returns:
      (C * N, H), rows in the flat point order of ``point_conv_neighbors``.
    """
    f = x_src.shape[-1]
    proj = x_src @ kernel[:f] + pos_src @ kernel[f:]
    return proj.reshape(-1, proj.shape[-1])


def point_messages(table: jax.Array, idx: jax.Array, target: jax.Array, bias: jax.Array) -> jax.Array:
    """First-Linear outputs per edge: ``table[b, idx[b]] - target + bias``, per object b.

    Args:
      table: (B, R, H) projected source rows of each object (``point_projection``).
      idx: (B, S, K') indices into each object's R rows.
      target: (B, S, H) the targets' ``pos_i W_p``; bias: (H,).

    Returns:
      (B, S, K', H).
    """
    b, s, k = idx.shape
    rows = jax.vmap(lambda t, i: jnp.take(t, i, axis=0))(table, idx.reshape(b, s * k))
    return rows.reshape(b, s, k, -1) - target[:, :, None, :] + bias


def point_conv_first_linear(x_src, pos_src, pos_tgt, idx, kernel, bias) -> jax.Array:
    """``concat(x_j, pos_j - pos_i) @ kernel + bias`` for every edge: (C, N, F), (C, N, 3),
    (C, S, 3), (C, S, K') flat indices into the C * N points -> (C, S, K', H)."""
    f = x_src.shape[-1]
    proj = point_projection(x_src, pos_src, kernel)
    return point_messages(proj[None], idx.reshape(1, -1, idx.shape[-1]),
                          (pos_tgt @ kernel[f:]).reshape(1, -1, kernel.shape[1]),
                          bias).reshape(idx.shape + (-1,))


# ----------------------------------------------------------------------------- object layout


class ObjectLayout(NamedTuple):
    """Where each compacted object row comes from (``object_layout``); all arrays (C,)."""

    slots: jax.Array  # int32 flat index into the (G * O) object slots
    ok: jax.Array  # bool, a real object (False: bucket padding)
    cell: jax.Array  # int32 cell of the row; G for padding
    first: jax.Array  # int32 row of the first object of the row's cell
    rank: jax.Array  # int32 position of the row inside its cell
    num_cells: int


def object_slots(object_mask: np.ndarray, bucket: int = 64) -> np.ndarray:
    """Host-side compaction of a batch's real objects into a fixed bucket (``PointNet2(slots=)``).

    Args:
      object_mask: (G, O) bool, True for real objects.
      bucket: the number of rows is a multiple of this (few distinct shapes, so few compiles;
        also a multiple of the device count when the batch is sharded).

    Returns:
      (C,) int32: flat indices ``g * O + o`` of the real objects in cell-major order, then -1
      up to C = ``bucket * ceil(count / bucket)`` (at least one bucket).
    """
    flat = np.flatnonzero(np.asarray(object_mask, bool).reshape(-1)).astype(np.int32)
    size = bucket * max(1, -(-flat.size // bucket))
    return np.concatenate([flat, np.full(size - flat.size, -1, np.int32)])


def object_layout(mask: jax.Array, slots: jax.Array | None = None) -> ObjectLayout:
    """Rows for the real objects of (G, O) cells, each cell's objects consecutive and in order.

    ``slots`` (from ``object_slots``) lists the rows; ``None`` = every slot, real objects first
    (as many rows as slots: padding then costs arithmetic).
    """
    g, o = mask.shape
    flat = mask.reshape(-1)
    if slots is None:
        slots = jnp.argsort(~flat, stable=True).astype(jnp.int32)
        ok = flat[slots]
    else:
        slots = jnp.asarray(slots, jnp.int32)
        ok = slots >= 0
        slots = jnp.where(ok, slots, 0)
        ok = ok & flat[slots]
    rows = jnp.arange(slots.shape[0], dtype=jnp.int32)
    cell = jnp.where(ok, slots // o, g).astype(jnp.int32)
    first = jax.ops.segment_min(rows, cell, num_segments=g + 1)[cell]
    return ObjectLayout(slots, ok, cell, first, rows - first, g)


# ----------------------------------------------------------------------------- MLP over edges, pooled


def _normalize(bn, h: jax.Array, mean: jax.Array, var: jax.Array) -> jax.Array:
    """``BatchNorm1d``'s affine map with per-row statistics: h (B, ..., H), mean / var (B, H)."""
    dtype = jnp.result_type(h.dtype, bn.weight.get_value().dtype, jnp.float32)
    inv = lax.rsqrt(var.astype(dtype) + bn.eps)
    cast = lambda a: a.astype(dtype)
    return _affine_rows(cast(h), cast(mean), inv, cast(bn.weight.get_value()), cast(bn.bias.get_value()))


def _per_row(a: jax.Array, like: jax.Array) -> jax.Array:
    """(B, H) -> (B, 1, ..., 1, H), broadcastable against ``like`` (B, ..., H)."""
    return a.reshape(a.shape[:1] + (1,) * (like.ndim - 2) + a.shape[-1:])


@jax.custom_vjp
def _affine_rows(h, mean, inv, weight, bias):
    """``(h - mean) * inv * weight + bias``, mean / inv (B, H) per row of h (B, ..., H).

    Its own backward: two per-row sums of the wide cotangent (S1 = sum dy, S2 = sum dy (h - mean))
    give all four small gradients (d bias = sum_b S1, d weight = sum_b S2 inv, d mean, d inv),
    where autodiff reduced the wide tensor four times, twice over all rows."""
    return (h - _per_row(mean, h)) * _per_row(inv, h) * weight + bias


def _affine_rows_fwd(h, mean, inv, weight, bias):
    return _affine_rows(h, mean, inv, weight, bias), (h, mean, inv, weight)


def _affine_rows_bwd(res, dy):
    h, mean, inv, weight = res
    axes = tuple(range(1, h.ndim - 1))
    s1 = dy.sum(axes)
    s2 = (dy * (h - _per_row(mean, h))).sum(axes)
    dh = dy * _per_row(inv * weight, h)
    return dh, -s1 * inv * weight, s2 * weight, (s2 * inv).sum(0), s1.sum(0)


_affine_rows.defvjp(_affine_rows_fwd, _affine_rows_bwd)


@jax.custom_vjp
def _object_moments(h: jax.Array, valid: jax.Array):
    """Count, mean and sum of squared deviations of each object's valid rows: (B, S, K, H) ->
    (B,), (B, H), (B, H). Selects on the bool mask, not products with a float copy of it: XLA:CPU
    built that copy at full (B, S, K, H) size and read it in every reduction (train forward
    over 16 cells ~15 % faster without it, docs/performance-notes.md).

    Its own backward, with no reduction: d h = valid (d mean / n + 2 d m2 (h - mean)). Autodiff
    also reduced the wide tensor for m2's gradient through the mean, sum_valid -2 (h - mean)
    d m2, which is zero (the deviations from the mean sum to zero)."""
    w = valid[..., None]
    n = valid.sum((1, 2)).astype(h.dtype)
    mean = jnp.where(w, h, 0).sum((1, 2)) / jnp.maximum(n, 1.0)[:, None]
    m2 = jnp.where(w, jnp.square(h - mean[:, None, None]), 0).sum((1, 2))
    return n, mean, m2


def _object_moments_fwd(h, valid):
    n, mean, m2 = _object_moments(h, valid)
    return (n, mean, m2), (h, valid, n, mean)


def _object_moments_bwd(res, cotangents):
    h, valid, n, mean = res
    _, dmean, dm2 = cotangents
    per_row = lambda a: a[:, None, None]
    dh = per_row(dmean / jnp.maximum(n, 1.0)[:, None]) + 2 * per_row(dm2) * (h - per_row(mean))
    return jnp.where(valid[..., None], dh, 0), None


_object_moments.defvjp(_object_moments_fwd, _object_moments_bwd)


def _cell_statistics(bn, moments, layout: ObjectLayout):
    """Per-cell batch statistics from per-object moments (Chan's parallel combination).

    Steps ``bn``'s running statistics once per non-empty cell, in cell order (the reference calls
    PointNet once per cell: ``r <- (1 - m) r + m b_c``, unbiased variance), and returns every
    row's cell (mean, biased variance), (C, H) each.
    """
    n, mean, m2 = moments
    g = layout.num_cells
    seg = lambda a: jax.ops.segment_sum(a, layout.cell, num_segments=g + 1)
    nc = seg(n)
    mc = seg(n[:, None] * mean) / jnp.maximum(nc, 1.0)[:, None]
    m2c = seg(m2 + n[:, None] * jnp.square(mean - mc[layout.cell]))
    var = m2c / jnp.maximum(nc, 1.0)[:, None]
    unbiased = var * (nc / jnp.maximum(nc - 1.0, 1.0))[:, None]
    m = bn.momentum

    def replay(stat, batch):
        def step(r, inp):
            b, has_rows = inp
            return jnp.where(has_rows, (1 - m) * r + m * b, r), None

        old = stat.get_value()
        new, _ = lax.scan(step, old, (batch[:g].astype(old.dtype), nc[:g] > 0))
        stat.set_value(new)

    replay(bn.running_mean, lax.stop_gradient(mc))
    replay(bn.running_var, lax.stop_gradient(unbiased))
    return mc[layout.cell], var[layout.cell]


# Values of the widest per-edge tensor in one block (~4 MB fp32: 2 objects in sa1-sa3, 32 in ga):
# 2**20 measured 7 % faster than 2**21 for train fwd+bwd over 64 cells, no slower elsewhere
# (benchmarks/results/pointnet_block/).
BLOCK_VALUES = 2**20


def _block_size(c: int, values_per_object: int) -> int:
    """Objects per block: a power of two near ``BLOCK_VALUES / values_per_object`` dividing C
    (``BLOCK_VALUES = None``: all in one block, e.g. for XLA's cost analysis, which counts a
    loop body once)."""
    if BLOCK_VALUES is None:
        return c
    target = max(1, BLOCK_VALUES // values_per_object)
    return math.gcd(c, 1 << (target.bit_length() - 1))


def _pooled_mlp(mlp: MLP, first_rows, inputs, valid: jax.Array, layout: ObjectLayout, train: bool):
    """``max`` over each object's valid rows of ``mlp`` (Linear -> BatchNorm -> ReLU blocks).

    The rows (B, S, K, H0) are built block by block from ``inputs`` (a tree of (C, ...) arrays)
    by ``first_rows`` (the first Linear), pooled over K: (C, S, H_last). Exact rewrites, so the
    result is the plain stack's:
      * the last BatchNorm (+ ReLU) is monotone per channel (increasing for weight >= 0,
        decreasing otherwise), so it is applied after the max (of the rows, or their negation
        for negative weights): the widest tensor is only ever reduced, never normalized;
      * the rows exist one block of objects at a time (``lax.map``), recomputed in the backward
        pass (``jax.checkpoint``) instead of stored;
      * train mode takes batch statistics per cell (the reference calls PointNet per cell) from
        per-object moments, one pass per BatchNorm; the last one shares the pooling pass.
    """
    layers = list(mlp.layers)
    c = valid.shape[0]
    bk = _block_size(c, valid.shape[1] * valid.shape[2] * max(l.linear.out_features for l in layers))
    blocks = lambda tree: jax.tree.map(lambda a: a.reshape((c // bk, bk) + a.shape[1:]), tree)
    unblock = lambda tree: jax.tree.map(lambda a: a.reshape((c,) + a.shape[2:]), tree)

    def rows(inp, norms, depth):
        h = first_rows(*inp)
        for layer, nxt, (mean, var) in zip(layers[:depth], layers[1:depth + 1], norms):
            h = _normalize(layer.bn, h, mean, var)
            h = jax.nn.relu(h) if layer.relu else h
            h = nxt.linear(h)
        return h

    last, depth = layers[-1], len(layers) - 1
    if train:
        norms = []
        for d in range(depth):
            body = jax.checkpoint(lambda blk, d=d: _object_moments(rows(blk[0], blk[2], d), blk[1]))
            moments = unblock(lax.map(body, blocks((inputs, valid, norms))))
            norms.append(_cell_statistics(layers[d].bn, moments, layout))
    else:
        norms = [(jnp.broadcast_to(l.bn.running_mean.get_value(), (c, l.linear.out_features)),
                  jnp.broadcast_to(l.bn.running_var.get_value(), (c, l.linear.out_features)))
                 for l in layers]
    sign = jnp.where(last.bn.weight.get_value() >= 0, 1, -1)

    def pooled(blk):
        inp, v, nrm = blk
        h = rows(inp, nrm, depth)
        s = sign.astype(h.dtype)
        return max_pool(h * s, v, axis=2) * s, (_object_moments(h, v) if train else None)

    out, moments = unblock(lax.map(jax.checkpoint(pooled), blocks((inputs, valid, norms[:depth]))))
    if train:
        norms.append(_cell_statistics(last.bn, moments, layout))
    out = _normalize(last.bn, out, *norms[depth])
    return jax.nn.relu(out) if last.relu else out


class PointConv(nnx.Module):
    """PyG ``PointNetConv`` (aggr = max, no ``global_nn``): ``max_j local_nn(concat(x_j, pos_j - pos_i))``."""

    def __init__(self, channels: Sequence[int], *, rngs: nnx.Rngs):
        self.local_nn = MLP(channels, final_relu=True, rngs=rngs)


class SetAbstraction(nnx.Module):
    """Reference ``SetAbstractionLayer``: FPS (ratio) -> radius neighbourhoods -> PointConv."""

    def __init__(self, ratio: float, radius: float, channels: Sequence[int], *, rngs: nnx.Rngs):
        self.ratio = ratio
        self.radius = radius
        self.point_conv = PointConv(channels, rngs=rngs)

    def __call__(
        self, x: jax.Array, pos: jax.Array, layout: ObjectLayout, start: jax.Array, *, train: bool
    ) -> tuple[jax.Array, jax.Array]:
        """One stage for C compacted objects.

        Args:
          x: (C, N, F) point features; pos: (C, N, 3) positions.
          layout: the rows' cells (``object_layout``).
          start: (C,) int FPS start indices in [0, N).
          train: BatchNorm mode.

        Returns:
          x: (C, S, F_out) and pos: (C, S, 3), S = ceil(ratio * N).
        """
        c, n, _ = pos.shape
        s = num_fps_samples(n, self.ratio)
        sel = farthest_point_sample(pos, s, start=start)
        pos_t = jnp.take_along_axis(pos, sel[..., None], axis=1)  # (C, S, 3)
        nbr, nbr_valid = radius_neighbors(pos, pos_t, self.radius)
        idx, valid = point_conv_neighbors(nbr, nbr_valid, layout.first, layout.rank, n)
        local_nn = self.point_conv.local_nn
        lin = local_nn.layers[0].linear
        kernel = lin.kernel.get_value()
        proj = point_projection(x, pos, kernel)
        # Each object's rows: its own N points, then the S self-loop sources (often another
        # object's point), so the blocks of ``_pooled_mlp`` gather only from their own inputs.
        table = jnp.concatenate([proj.reshape(c, n, -1), proj[idx[..., -1]]], axis=1)
        local = jnp.concatenate([nbr, jnp.broadcast_to(n + jnp.arange(s, dtype=jnp.int32)[:, None], (c, s, 1))], -1)
        target = pos_t @ kernel[x.shape[-1]:]
        messages = lambda t, i, p: point_messages(t, i, p, lin.bias.get_value())
        valid = valid & layout.ok[:, None, None]
        return _pooled_mlp(local_nn, messages, (table, local, target), valid, layout, train), pos_t


class GlobalAbstraction(nnx.Module):
    """Reference ``GlobalAbstractionLayer``: ``mlp(concat(x, pos))`` then max over each object's points."""

    def __init__(self, channels: Sequence[int], *, rngs: nnx.Rngs):
        self.mlp = MLP(channels, final_relu=True, rngs=rngs)

    def __call__(self, x: jax.Array, pos: jax.Array, layout: ObjectLayout, *, train: bool) -> jax.Array:
        """(C, S, F), (C, S, 3) -> (C, F_out)."""
        h = self.mlp.layers[0].linear(jnp.concatenate([x, pos], axis=-1))[:, None]  # (C, 1, S, H)
        valid = jnp.broadcast_to(layout.ok[:, None, None], h.shape[:-1])
        return _pooled_mlp(self.mlp, lambda h: h, (h,), valid, layout, train)[:, 0]


def random_fps_start(key: jax.Array, object_shape: tuple[int, ...], num_points: int, ratio: float = 0.5):
    """FPS start indices for the three SA stages, as the reference's ``random_start=True`` draws them.

    Args:
      key: PRNG key.
      object_shape: leading shape of the objects, e.g. (G, O) or (M,).
      num_points: P, points per object at the input.

    Returns:
      (3, *object_shape) int32; row l is uniform in [0, N_l) with N_0 = P, N_{l+1} = ceil(ratio N_l).
    """
    sizes = [num_points]
    for _ in range(2):
        sizes.append(num_fps_samples(sizes[-1], ratio))
    keys = jax.random.split(key, 3)
    return jnp.stack(
        [jax.random.randint(k, object_shape, 0, n, dtype=jnp.int32) for k, n in zip(keys, sizes)]
    )


def training_fps_start(fps_start: str, key: jax.Array | None, object_shape: tuple[int, ...],
                       num_points: int):
    """The ``fps_start`` argument of a forward pass under ``model.pointnet.fps_start``: random
    starts (``random_fps_start``) when it is "random" and a key is given (a training step),
    else None (point 0: "first", and every evaluation)."""
    if key is None or fps_start != "random":
        return None
    return random_fps_start(key, object_shape, num_points)


class PointNet2(nnx.Module):
    """The reference PointNet++ object classifier (``models/pointcloud/pointnet2.py``).

    sa1 (FPS 0.5, r 0.2, [6, 32, 64]) -> sa2 (0.5, 0.3, [67, 128, 128]) -> sa3 (0.5, 0.4,
    [131, 256, 256]) -> ga ([259, 512, 1024], global max) -> lin1 + ReLU -> lin2 + ReLU ->
    class / colour classifiers. Every MLP block is Linear -> BatchNorm1d -> ReLU.

    Torch names map one to one: ``sa{1,2,3}.point_conv.local_nn.<i>.{0,1}.*`` ->
    ``sa*.point_conv.local_nn.layers[i].{linear,bn}``, ``ga.mlp.<i>.{0,1}.*`` likewise,
    ``lin1``, ``lin2``, ``class_classifier``, ``color_classifier`` (nnx.Linear).

    Batching: inputs are ``(M, P, 3)`` — one group, the reference's single PyG batch of objects — or
    ``(G, O, P, 3)`` — G cells of O objects, each cell one reference call. Groups matter for two
    things: the PointConv self-loop quirk (see ``point_conv_neighbors``) numbers points across the
    objects of a group, and in train mode BatchNorm statistics are taken per group with running
    statistics stepped once per group in order (see ``_cell_statistics``). Padded objects
    (``object_mask`` False; they must hold finite values) affect neither valid outputs nor
    statistics; holes in the mask are fine. Outputs of padded objects are zero.

    Compaction: the network runs on a flat list of object rows (``object_layout``). With
    ``slots`` (``object_slots`` on the host: the real objects, rounded up to a bucket) padded
    objects cost no arithmetic; without, every slot is a row.

    Train-mode BatchNorm is the reference's, not an approximation: per-cell batch statistics (over
    the real edges of a cell's objects in the SA stages, over its real sampled points in ``ga``)
    and running statistics that take one momentum step per non-empty cell, in cell order — so a
    batch of 64 cells moves them by 1 - 0.9**64 ~ 1, exactly as the reference's 64 calls do.

    Sampling: the reference draws a random FPS start per object and stage on every call, also at
    evaluation (``random_start=True``); pass ``fps_start=random_fps_start(key, ...)`` for that.
    ``None`` (start 0) is the deterministic choice used by the parity tests.
    """

    def __init__(self, num_classes: int = 22, num_colors: int = 8, *, rngs: nnx.Rngs):
        self.sa1 = SetAbstraction(0.5, 0.2, [3 + 3, 32, 64], rngs=rngs)
        self.sa2 = SetAbstraction(0.5, 0.3, [64 + 3, 128, 128], rngs=rngs)
        self.sa3 = SetAbstraction(0.5, 0.4, [128 + 3, 256, 256], rngs=rngs)
        self.ga = GlobalAbstraction([256 + 3, 512, 1024], rngs=rngs)
        self.lin1 = torch_linear(1024, 512, rngs=rngs)
        self.lin2 = torch_linear(512, 256, rngs=rngs)
        self.class_classifier = torch_linear(256, num_classes, rngs=rngs)
        self.color_classifier = torch_linear(256, num_colors, rngs=rngs)

    def __call__(
        self,
        xyz: jax.Array,
        rgb: jax.Array,
        *,
        object_mask: jax.Array | None = None,
        fps_start: jax.Array | None = None,
        slots: jax.Array | None = None,
        train: bool = False,
        rng: jax.Array | None = None,
    ) -> dict[str, jax.Array]:
        """Encode objects.

        Args:
          xyz: (M, P, 3) or (G, O, P, 3) positions (cell-normalized in the reference).
          rgb: same shape, colours (the point features ``x``).
          object_mask: (M,) or (G, O) bool, True for real objects; None = all real.
          fps_start: (3, M) or (3, G, O) int FPS start per stage, row l in [0, N_l) with
            N = P, ceil(P/2), ceil(P/4) (``random_fps_start`` draws them as the reference does);
            None = start at point 0 in every stage.
          slots: (C,) int rows to compute, from ``object_slots(object_mask)``; None = all slots.
            Every output is NaN when a real object is missing from them.
          train: BatchNorm uses per-group batch statistics and updates its running statistics.
          rng: unused (no dropout); accepted for the common call signature.

        Returns:
          dict of (..., F) arrays over the object axes: ``features0`` (1024, global max pool),
          ``features1`` (512), ``features2`` (256), ``class_logits`` (num_classes),
          ``color_logits`` (num_colors).
        """
        del rng
        grouped = xyz.ndim == 4
        if not grouped:
            xyz, rgb = xyz[None], rgb[None]
        g, o, p, _ = xyz.shape
        mask = jnp.ones((g, o), bool) if object_mask is None else object_mask.reshape(g, o)
        if fps_start is None:
            starts = jnp.zeros((3, g * o), jnp.int32)
        else:
            starts = jnp.asarray(fps_start, jnp.int32).reshape(3, g * o)
        layout = object_layout(mask, slots)
        x, pos = rgb.reshape(g * o, p, 3)[layout.slots], xyz.reshape(g * o, p, 3)[layout.slots]
        for sa, start in zip((self.sa1, self.sa2, self.sa3), starts[:, layout.slots]):
            x, pos = sa(x, pos, layout, start, train=train)
        f0 = self.ga(x, pos, layout, train=train)
        f1 = jax.nn.relu(self.lin1(f0))
        f2 = jax.nn.relu(self.lin2(f1))
        out = {
            "features0": f0,
            "features1": f1,
            "features2": f2,
            "class_logits": self.class_classifier(f2),
            "color_logits": self.color_classifier(f2),
        }
        rows = jnp.where(layout.ok, layout.slots, g * o)  # padding rows are dropped
        out = {k: jnp.zeros((g * o,) + v.shape[1:], v.dtype).at[rows].set(v, mode="drop").reshape(g, o, -1)
               for k, v in out.items()}
        if slots is not None:  # a real object left out of the slots poisons the batch, loudly
            covered = jnp.zeros((g * o,), bool).at[rows].set(True, mode="drop").reshape(g, o)
            lost = jnp.any(mask & ~covered)
            out = {k: jnp.where(lost, jnp.nan, v) for k, v in out.items()}
        if not grouped:
            out = {k: v[0] for k, v in out.items()}
        return out


__all__ = [
    "GlobalAbstraction",
    "ObjectLayout",
    "PointConv",
    "PointNet2",
    "SetAbstraction",
    "farthest_point_sample",
    "num_fps_samples",
    "object_layout",
    "object_slots",
    "point_conv_first_linear",
    "point_conv_neighbors",
    "point_messages",
    "point_projection",
    "radius_neighbors",
    "random_fps_start",
    "training_fps_start",
]
