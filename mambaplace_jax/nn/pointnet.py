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

from collections.abc import Sequence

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
    count = jnp.cumsum(inside.astype(jnp.int32), axis=-1)  # running count, non-decreasing
    ks = jnp.arange(1, max_neighbors + 1, dtype=jnp.int32)
    # The k-th inside point is the first position where the running count reaches k (a binary
    # search per row; several times faster than top_k / sorting on CPU).
    find = jax.vmap(lambda row: jnp.searchsorted(row, ks, side="left", method="scan"))
    idx = find(count.reshape(-1, n)).reshape(count.shape[:-1] + (max_neighbors,))
    valid = count[..., -1:] >= ks
    return jnp.where(valid, idx, 0).astype(jnp.int32), valid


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


def point_conv_first_linear(
    x_src: jax.Array,
    pos_src: jax.Array,
    pos_tgt: jax.Array,
    idx: jax.Array,
    kernel: jax.Array,
    bias: jax.Array,
) -> jax.Array:
    """First Linear of ``local_nn`` on every message input ``concat(x_j, pos_j - pos_i)``.

    Computed as ``(x_j W_x + pos_j W_p) - pos_i W_p + b``: the projection runs once per point
    instead of once per edge (~16x fewer rows at K = 32), then is gathered per edge. Equal to the
    concat form up to float rounding.

    Args:
      x_src: (G, O, N, C) source features.
      pos_src: (G, O, N, 3) source positions.
      pos_tgt: (G, O, S, 3) target (sampled) positions.
      idx: (G, O, S, K') group-global source indices from ``point_conv_neighbors``.
      kernel: (C + 3, H) Linear kernel (rows: features, then the 3 relative-position inputs).
      bias: (H,).

    Returns:
      (G, O, S, K', H).
    """
    g, o, n, c = x_src.shape
    w_x, w_p = kernel[:c], kernel[c:]
    src = (x_src @ w_x + pos_src @ w_p).reshape(g, o * n, -1)
    per_edge = jax.vmap(lambda a, i: jnp.take(a, i, axis=0))(src, idx.reshape(g, -1))
    per_edge = per_edge.reshape(idx.shape + (-1,))
    return per_edge - (pos_tgt @ w_p)[..., None, :] + bias


# ----------------------------------------------------------------------------- network


def _mlp_rest(mlp: MLP, h: jax.Array, mask: jax.Array | None, train: bool) -> jax.Array:
    """``mlp`` after its first Linear: BatchNorm -> ReLU of block 0, then the remaining blocks."""
    first = mlp.layers[0]
    h = first.bn(h, mask=mask, train=train)
    h = jax.nn.relu(h) if first.relu else h
    for layer in mlp.layers[1:]:
        h = layer(h, mask=mask, train=train)
    return h


def _per_cell_train(mlp: MLP, apply, x: jax.Array, mask: jax.Array, cell_valid: jax.Array) -> jax.Array:
    """Run ``apply(mlp, x, mask)`` in train mode with BatchNorm statistics per group (cell).

    The reference calls PointNet once per cell, so each BatchNorm normalizes with the statistics of
    that cell's rows and its running statistics take one EMA step per cell, in cell order. Here
    ``apply`` is vmapped over cells (per-cell batch statistics); each cell's vmapped update
    ``u_c = (1 - m) r + m b_c`` yields ``m b_c``, and the EMA steps are then replayed in order over
    the cells that hold any valid object: ``r <- (1 - m) r + m b_c``. This equals the sequential
    reference up to float rounding.

    Args:
      mlp: the MLP (its BatchNorm running statistics are updated in place).
      apply: ``(mlp, x (R, C_in), mask (R,)) -> (R, C_out)``, calling its BatchNorms with train=True.
      x: (G, R, C_in) rows per cell.
      mask: (G, R) bool, rows that enter the statistics.
      cell_valid: (G,) bool, cells that the reference would have run.

    Returns:
      (G, R, C_out).
    """
    graphdef, stats, rest = nnx.split(mlp, nnx.BatchStat, ...)

    def one(stats, rest, xc, mc):
        module = nnx.merge(graphdef, stats, rest)
        y = apply(module, xc, mc)
        return y, nnx.state(module, nnx.BatchStat)

    # State passes through the vmap as an argument so the per-cell modules live in its trace.
    y, updated = jax.vmap(one, in_axes=(None, None, 0, 0))(stats, rest, x, mask)
    m = mlp.layers[0].bn.momentum  # every BatchNorm1d here has torch's default momentum 0.1

    def replay(old, upd):
        def step(r, inp):
            u, ok = inp
            return jnp.where(ok, (1 - m) * r + (u - (1 - m) * old), r), None

        new, _ = lax.scan(step, old, (upd, cell_valid))
        return new

    nnx.update(mlp, jax.tree.map(replay, stats, updated))
    return y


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
        self,
        x: jax.Array,
        pos: jax.Array,
        obj_mask: jax.Array,
        start: jax.Array,
        *,
        train: bool,
    ) -> tuple[jax.Array, jax.Array]:
        """One stage for G groups of O objects.

        Args:
          x: (G, O, N, C) point features.
          pos: (G, O, N, 3) positions.
          obj_mask: (G, O) bool valid objects (valid objects come first in each group).
          start: (G, O) int FPS start indices in [0, N).
          train: BatchNorm mode.

        Returns:
          x: (G, O, S, C_out) and pos: (G, O, S, 3), S = ceil(ratio * N).
        """
        g, o, n, _ = pos.shape
        s = num_fps_samples(n, self.ratio)
        flat_pos = pos.reshape(g * o, n, 3)
        sel = farthest_point_sample(flat_pos, s, start=start.reshape(g * o))
        pos_t = jnp.take_along_axis(flat_pos, sel[..., None], axis=1)  # (G*O, S, 3)
        nbr, nbr_valid = radius_neighbors(flat_pos, pos_t, self.radius)
        k = nbr.shape[-1]
        pos_t = pos_t.reshape(g, o, s, 3)
        idx, valid = point_conv_neighbors(
            nbr.reshape(g, o, s, k), nbr_valid.reshape(g, o, s, k), n
        )
        local_nn = self.point_conv.local_nn
        lin = local_nn.layers[0].linear
        h = point_conv_first_linear(x, pos, pos_t, idx, lin.kernel.get_value(), lin.bias.get_value())
        if train:
            rows = valid & obj_mask[:, :, None, None]  # real edges of real objects
            apply = lambda mlp, hc, mc: _mlp_rest(mlp, hc, mc, True)
            h = _per_cell_train(
                local_nn, apply, h.reshape(g, -1, h.shape[-1]), rows.reshape(g, -1), obj_mask.any(1)
            ).reshape(h.shape[:-1] + (-1,))
        else:
            h = _mlp_rest(local_nn, h, None, False)
        return max_pool(h, valid, axis=-2), pos_t


class GlobalAbstraction(nnx.Module):
    """Reference ``GlobalAbstractionLayer``: ``mlp(concat(x, pos))`` then max over each object's points."""

    def __init__(self, channels: Sequence[int], *, rngs: nnx.Rngs):
        self.mlp = MLP(channels, final_relu=True, rngs=rngs)

    def __call__(self, x: jax.Array, pos: jax.Array, obj_mask: jax.Array, *, train: bool) -> jax.Array:
        """(G, O, S, C), (G, O, S, 3), (G, O) -> (G, O, C_out)."""
        h = jnp.concatenate([x, pos], axis=-1)
        if train:
            g, o, s, c = h.shape
            rows = jnp.broadcast_to(obj_mask[:, :, None], (g, o, s))
            apply = lambda mlp, hc, mc: mlp(hc, mask=mc, train=True)
            h = _per_cell_train(self.mlp, apply, h.reshape(g, -1, c), rows.reshape(g, -1), obj_mask.any(1))
            h = h.reshape(g, o, s, -1)
        else:
            h = self.mlp(h)
        return max_pool(h, axis=-2)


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
    statistics stepped once per group in order (see ``_per_cell_train``). Padded objects
    (``object_mask`` False; they must hold finite values) affect neither valid outputs nor
    statistics; valid objects are moved to the front of their group first, so holes in the mask are
    fine. Outputs of padded objects are zero.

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
            starts = jnp.zeros((3, g, o), jnp.int32)
        else:
            starts = jnp.asarray(fps_start, jnp.int32).reshape(3, g, o)

        # Valid objects first (stable), so group-global point numbering is the reference's.
        order = jnp.argsort(~mask, axis=1, stable=True)
        take = lambda a: jnp.take_along_axis(a, order.reshape(order.shape + (1,) * (a.ndim - 2)), axis=1)
        xyz, rgb, mask = take(xyz), take(rgb), take(mask)
        starts = jax.vmap(take)(starts)

        x, pos = rgb, xyz
        for sa, start in zip((self.sa1, self.sa2, self.sa3), starts):
            x, pos = sa(x, pos, mask, start, train=train)
        f0 = self.ga(x, pos, mask, train=train)
        f1 = jax.nn.relu(self.lin1(f0))
        f2 = jax.nn.relu(self.lin2(f1))
        out = {
            "features0": f0,
            "features1": f1,
            "features2": f2,
            "class_logits": self.class_classifier(f2),
            "color_logits": self.color_classifier(f2),
        }
        inv = jnp.argsort(order, axis=1)
        valid = mask[..., None]
        out = {
            k: jnp.take_along_axis(jnp.where(valid, v, 0), inv[..., None], axis=1) for k, v in out.items()
        }
        if not grouped:
            out = {k: v[0] for k, v in out.items()}
        return out


__all__ = [
    "GlobalAbstraction",
    "PointConv",
    "PointNet2",
    "SetAbstraction",
    "farthest_point_sample",
    "num_fps_samples",
    "point_conv_first_linear",
    "point_conv_neighbors",
    "radius_neighbors",
    "random_fps_start",
]
