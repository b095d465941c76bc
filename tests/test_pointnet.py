"""PointNet++ ops and network: brute-force numpy checks and a pure-torch re-statement of the reference."""

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from mambaplace_jax.nn import pointnet as pn


# ----------------------------------------------------------------------------- numpy oracles


def np_fps(pos, k, start=0):
    """Brute-force farthest point sampling: running min distance, first argmax."""
    n = pos.shape[0]
    dist = np.full(n, np.inf)
    out = [start]
    for _ in range(k - 1):
        d = ((pos - pos[out[-1]]) ** 2).sum(-1)
        dist = np.minimum(dist, d)
        best = 0
        for j in range(n):  # explicit loop: strict > keeps the lowest index on ties
            if dist[j] > dist[best]:
                best = j
        out.append(best)
    return np.array(out)


def np_radius(src, query, r, k):
    """CUDA radius rule: first k sources in index order with squared distance strictly < r^2."""
    lists = []
    for q in query:
        nb = []
        for j, p in enumerate(src):
            if ((p - q) ** 2).sum() < r * r:
                nb.append(j)
            if len(nb) >= k:
                break
        lists.append(nb)
    return lists


# ----------------------------------------------------------------------------- ops


def test_fps_matches_bruteforce():
    rng = np.random.default_rng(0)
    pos = rng.uniform(-1, 1, (5, 32, 3)).astype(np.float32)
    pos[1, 7:] = pos[1, :25]  # duplicated points (FixedPoints samples with replacement): ties
    pos[2] = 0.25  # all points identical: every later pick is the lowest index
    start = np.array([0, 3, 5, 31, 10])
    got = np.asarray(pn.farthest_point_sample(jnp.asarray(pos), 16, start=jnp.asarray(start)))
    for m in range(5):
        np.testing.assert_array_equal(got[m], np_fps(pos[m].astype(np.float64), 16, start[m]))
    assert got[2, 0] == 5 and (got[2, 1:] == 0).all()
    default = np.asarray(pn.farthest_point_sample(jnp.asarray(pos), 16))
    np.testing.assert_array_equal(default[0], np_fps(pos[0].astype(np.float64), 16, 0))
    assert pn.num_fps_samples(256) == 128 and pn.num_fps_samples(33) == 17


def test_radius_rule_strict_and_first_k():
    rng = np.random.default_rng(1)
    src = rng.uniform(-0.5, 0.5, (3, 40, 3)).astype(np.float32)
    # Source 1 exactly at distance r from query 0 (all values exact in binary): strict < excludes it.
    r = 0.5
    src[0, 0] = [0.125, 0.25, -0.25]
    src[0, 1] = [0.625, 0.25, -0.25]
    query = src[:, ::3].copy()
    for k in (32, 4):
        idx, valid = pn.radius_neighbors(jnp.asarray(src), jnp.asarray(query), r, max_neighbors=k)
        idx, valid = np.asarray(idx), np.asarray(valid)
        assert idx.shape == (3, query.shape[1], k)
        for m in range(3):
            want = np_radius(src[m], query[m], r, k)
            for q, nb in enumerate(want):
                assert list(idx[m, q][valid[m, q]]) == nb
                assert not valid[m, q, len(nb):].any()
        assert 1 not in idx[0, 0][valid[0, 0]]
    # Fewer source points than the cap: padded with invalid slots.
    idx, valid = pn.radius_neighbors(jnp.asarray(src[:, :5]), jnp.asarray(query[:, :2]), 10.0, 8)
    assert idx.shape == (3, 2, 8) and np.asarray(valid)[..., :5].all() and not np.asarray(valid)[..., 5:].any()


def test_point_conv_self_loop_quirk():
    # One group of 2 objects with 4 points each, 2 sampled per object. Targets are numbered
    # 0..3 over the group, sources 0..7; target t gets source t as extra neighbour.
    nbr_idx = np.array([[[[0, 2], [1, 0]], [[3, 0], [2, 1]]]])  # (G=1, O=2, S=2, K=2), per object
    nbr_valid = np.array([[[[True, True], [True, False]], [[True, False], [True, True]]]])
    idx, valid = pn.point_conv_neighbors(jnp.asarray(nbr_idx), jnp.asarray(nbr_valid), n_src=4)
    idx, valid = np.asarray(idx), np.asarray(valid)
    sets = [sorted(set(idx[0, o, s][valid[0, o, s]].tolist())) for o in range(2) for s in range(2)]
    # target 0: radius {0, 2} already holds source 0 -> no duplicate.
    # target 1: radius {1} holds source 1 -> {1}.
    # target 2 (object 1, sample 0): radius {object1:3} = {7}, plus source 2 (object 0!) -> {2, 7}.
    # target 3 (object 1, sample 1): radius {6, 5}, plus source 3 of object 0 -> {3, 5, 6}.
    assert sets == [[0, 2], [1], [2, 7], [3, 5, 6]]
    # No duplicated edges (matters for BatchNorm statistics over edges).
    counts = valid.sum(-1)
    assert counts.tolist() == [[[2, 1], [2, 3]]]

    # Messages: concat(x_j, pos_j - pos_i), gathered with the group-global indices.
    rng = np.random.default_rng(2)
    x = rng.normal(size=(1, 2, 4, 5)).astype(np.float32)
    pos = rng.normal(size=(1, 2, 4, 3)).astype(np.float32)
    tgt = pos[:, :, :2]
    msg = np.asarray(pn.gather_point_conv_inputs(jnp.asarray(x), jnp.asarray(pos), jnp.asarray(tgt), jnp.asarray(idx)))
    flat_x, flat_p = x.reshape(8, 5), pos.reshape(8, 3)
    np.testing.assert_allclose(msg[0, 1, 0, -1], np.concatenate([flat_x[2], flat_p[2] - tgt[0, 1, 0]]))
    np.testing.assert_allclose(msg[0, 1, 1, 0], np.concatenate([flat_x[6], flat_p[6] - tgt[0, 1, 1]]))
