"""Batching, augmentation, PMC, resumable iterators and prefetch, checked against the raw arrays."""

import json

import numpy as np
import pytest

from mambaplace_jax.data import scene as sm
from mambaplace_jax.data import store, text
from mambaplace_jax.data.batching import BatchIterator, Prefetch, sample_points
from mambaplace_jax.data.split_view import SplitData
from scene_factory import make_city_scene, write_scenes

P = 16  # points per object in tests


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    scenes = [make_city_scene("2013_05_28_drive_0000_sync", nx=3, ny=3, objects_per_cell=14,
                              n_poses=14, seed=0),
              make_city_scene("2013_05_28_drive_0002_sync", nx=3, ny=2, objects_per_cell=10,
                              n_poses=9, seed=1),
              make_city_scene("2013_05_28_drive_0010_sync", nx=2, ny=2, n_poses=5, seed=2)]
    return store.load_dataset(write_scenes(tmp_path_factory.mktemp("b") / "ds", scenes))


@pytest.fixture(scope="module")
def sd(ds):
    return SplitData(ds, "train")


@pytest.fixture(scope="module")
def tok(sd):
    return text.WordTokenizer.build(sd.sentences())


def raw_cell(ds, sd, c) -> sm.Cell:
    """Cell ``c`` of the split materialized straight from the stored arrays (independent path)."""
    name = sd.scene_names[sd.cell_scene[c]]
    a = ds.scenes[name]
    return store.cell_from_arrays(a, name, int(np.flatnonzero(a["cell_id"] == sd.cell_id[c])[0]))


def raw_pose(ds, sd, q) -> sm.Pose:
    name = sd.scene_names[sd.pose_scene[q]]
    local = q - int(np.flatnonzero(sd.pose_scene == sd.pose_scene[q])[0])
    return store.pose_from_arrays(ds.scenes[name], name, local)


def raw_cell_index(sd, cell_id) -> int:
    return int(np.flatnonzero(sd.cell_id == cell_id)[0])


def closest_point(xyz, p):
    return xyz[np.argmin(np.linalg.norm(xyz - p, axis=1))]


def all_batches(it):
    return [next(it) for _ in range(it.batches_per_epoch)]


OBJECT_KEYS = {"xyz": (np.float32, ("M", P, 3)), "rgb": (np.float32, ("M", P, 3)),
               "object_mask": (bool, ("M",)), "object_center": (np.float32, ("M", 3)),
               "object_color": (np.float32, ("M", 3)), "object_num_points": (np.float32, ("M",)),
               "object_label": (np.int32, ("M",)), "object_color_label": (np.int32, ("M",)),
               "object_index": (np.int32, ("M",)), "cell_index": (np.int32, ()),
               "valid": (bool, ())}
QUERY_KEYS = {"hint_ids": (np.int32, (6, 12)), "hint_mask": (bool, (6, 12)),
              "hint_sentence_ids": (np.int32, (6,)), "hint_matched": (bool, (6,)),
              "hint_object_slot": (np.int32, (6,)), "pose_index": (np.int32, ()),
              "pose_xy": (np.float32, (2,))}


@pytest.mark.parametrize("kind,m", [("coarse", 28), ("fine", 16), ("cells", 28), ("objects", 0)])
def test_shapes_and_dtypes(sd, tok, kind, m):
    it = BatchIterator(sd, kind, 5, augment=True, shuffle=True, tokenizer=tok, num_points=P)
    spec = {"coarse": {**OBJECT_KEYS, **QUERY_KEYS}, "fine": {**OBJECT_KEYS, **QUERY_KEYS},
            "cells": OBJECT_KEYS}.get(kind)
    if kind == "objects":
        spec = {"xyz": (np.float32, (P, 3)), "rgb": (np.float32, (P, 3)),
                "object_label": (np.int32, ()), "object_color_label": (np.int32, ()),
                "object_index": (np.int32, ()), "valid": (bool, ())}
    for b in all_batches(it):
        assert set(b) == set(spec)
        for k, (dtype, shape) in spec.items():
            shape = tuple(m if s == "M" else s for s in shape)
            assert b[k].dtype == dtype and b[k].shape == (5,) + shape, k


def test_objects_padding_and_features_match_raw_arrays(ds, sd, tok):
    m = 12  # below the largest cells, so truncation happens too
    it = BatchIterator(sd, "coarse", 4, tokenizer=tok, num_points=P, max_objects=m)
    counts = []
    for b in all_batches(it):
        for r in range(4):
            cell = raw_cell(ds, sd, b["cell_index"][r])
            assert sd.pose_cell[b["pose_index"][r]] == b["cell_index"][r]
            n = min(len(cell.objects), m)
            counts.append(len(cell.objects))
            assert b["object_mask"][r].tolist() == [True] * n + [False] * (m - n)
            for s in range(m):
                if s >= n:
                    assert b["object_label"][r, s] == sm.PAD_CLASS
                    assert (b["xyz"][r, s] == 0).all() and (b["rgb"][r, s] == 0).all()
                    assert b["object_index"][r, s] == -1 and b["object_num_points"][r, s] == 0
                    continue
                obj = cell.objects[s]  # stored order
                np.testing.assert_allclose(b["object_center"][r, s], obj.center(), rtol=1e-6)
                np.testing.assert_allclose(b["object_color"][r, s], obj.color_rgb(), rtol=1e-6)
                assert b["object_num_points"][r, s] == len(obj.xyz)
                assert b["object_label"][r, s] == sm.CLASS_INDEX[obj.label]
                assert b["object_color_label"][r, s] == sm.COLOR_NAMES.index(obj.color_text())
                # every sampled point is a (xyz, rgb) row of the object's full point set
                pts = np.concatenate([obj.xyz, obj.rgb], 1).astype(np.float32)
                got = np.concatenate([b["xyz"][r, s], b["rgb"][r, s]], 1)
                assert (got[:, None, :] == pts[None]).all(-1).any(-1).all()
            np.testing.assert_allclose(b["pose_xy"][r], sd.pose[b["pose_index"][r], :2], atol=1e-6)
    assert max(counts) > m and min(counts) < m


def test_reference_pad_objects(sd, tok):
    it = BatchIterator(sd, "fine", 6, tokenizer=tok, num_points=P, reference_pad_objects=True)
    seen = 0
    for b in all_batches(it):
        pad = ~b["object_mask"]
        seen += pad.sum()
        assert (b["object_label"][pad] == sm.PAD_CLASS).all()
        assert (b["xyz"][pad] >= 0).all() and (b["xyz"][pad] < 0.001).all()
        assert (b["rgb"][pad] == 0).all() and (b["object_num_points"][pad] == 8).all()
        for pts in b["xyz"][pad]:
            assert 1 < len(np.unique(pts, axis=0)) <= 8
        np.testing.assert_allclose(b["object_center"][pad], b["xyz"][pad].mean(1), atol=3e-4)
    assert seen > 0


def test_flips_keep_text_consistent_with_geometry(ds, sd, tok):
    it = BatchIterator(sd, "coarse", 8, seed=3, tokenizer=tok, num_points=P, flip=True,
                       shuffle_hints=True)
    table = text.all_hint_sentences()
    flips, swapped = set(), 0
    for b in all_batches(it) + all_batches(it):
        for r in range(8):
            q = int(b["pose_index"][r])
            cell = raw_cell(ds, sd, b["cell_index"][r])
            pose = raw_pose(ds, sd, q).pose.copy()
            fx = not np.isclose(b["pose_xy"][r, 0], pose[0], atol=1e-6)
            fy = not np.isclose(b["pose_xy"][r, 1], pose[1], atol=1e-6)
            flips.add((fx, fy))
            np.testing.assert_allclose(
                b["pose_xy"][r], [1 - pose[0] if fx else pose[0], 1 - pose[1] if fy else pose[1]],
                atol=1e-6)
            flip = np.array([fx, fy, False])
            fpose = np.where(flip, 1 - pose, pose)
            orig_dirs = {int(s): None for s in sd.hint_sentence_id[q]}
            for k in range(6):
                sid = int(b["hint_sentence_ids"][r, k])
                d, _, _ = text.sentence_parts(sid)
                np.testing.assert_array_equal(b["hint_ids"][r, k], tok.encode(table[sid], 12)[0])
                slot = b["hint_object_slot"][r, k]
                if slot < 0:
                    continue
                obj = cell.objects[slot]
                fxyz = np.where(flip, 1 - obj.xyz, obj.xyz)
                cp = closest_point(fxyz, fpose)
                assert sm.DIRECTIONS[int(d)] == sm.direction_of((fpose - cp)[:2])
                np.testing.assert_allclose(b["object_center"][r, slot], fxyz.mean(0), atol=1e-6)
                assert np.isin(b["xyz"][r, slot].round(5), fxyz.astype(np.float32).round(5)).all()
                swapped += sid not in orig_dirs
    assert flips == {(False, False), (True, False), (False, True), (True, True)}
    assert swapped > 0


def test_hint_shuffle_keeps_hint_object_association(sd, tok):
    it = BatchIterator(sd, "coarse", 8, seed=1, tokenizer=tok, num_points=P, shuffle_hints=True)
    reordered = 0
    for b in all_batches(it):
        for r in range(8):
            q = int(b["pose_index"][r])
            got = sorted((int(s), int(b["object_index"][r, o]) if o >= 0 else -1)
                         for s, o in zip(b["hint_sentence_ids"][r], b["hint_object_slot"][r]))
            want = sorted((int(s), int(o)) for s, o in zip(sd.hint_sentence_id[q], sd.hint_object[q]))
            assert got == want
            for s, o in zip(b["hint_sentence_ids"][r], b["hint_object_slot"][r]):
                if o >= 0:
                    assert b["object_label"][r, o] == text.sentence_parts(s)[2]
            assert (b["hint_matched"][r] == (b["hint_object_slot"][r] >= 0)).all()
            reordered += (b["hint_sentence_ids"][r] != sd.hint_sentence_id[q]).any()
    assert reordered > 0


def test_epoch_covers_every_item_once_and_pads_or_drops(sd, tok):
    q = sd.num_poses
    it = BatchIterator(sd, "coarse", 5, seed=0, shuffle=True, tokenizer=tok, num_points=P)
    assert it.batches_per_epoch == -(-q // 5)
    bs = all_batches(it)
    idx = np.concatenate([b["pose_index"][b["valid"]] for b in bs])
    assert sorted(idx.tolist()) == list(range(q))
    assert bs[-1]["valid"].sum() == q - 5 * (len(bs) - 1) < 5
    assert all(b["valid"].all() for b in bs[:-1])
    nxt = next(it)  # epoch 1: a different order
    assert it.state()["epoch"] == 1
    assert not np.array_equal(nxt["pose_index"], bs[0]["pose_index"])
    it = BatchIterator(sd, "coarse", 5, tokenizer=tok, num_points=P, drop_last=True, num_epochs=1)
    bs = list(it)
    assert len(bs) == q // 5 and all(b["valid"].all() for b in bs)
    cells = list(BatchIterator(sd, "cells", 4, num_points=P, num_epochs=1))
    assert np.concatenate([b["cell_index"][b["valid"]] for b in cells]).tolist() == list(
        range(sd.num_cells))


def _same(b1, b2):
    assert set(b1) == set(b2)
    for k in b1:
        assert b1[k].dtype == b2[k].dtype and b1[k].tobytes() == b2[k].tobytes(), k


@pytest.mark.parametrize("kind,kw", [("coarse", {}), ("fine", {"pmc_prob": 0.7}),
                                     ("objects", {})])
def test_resume_gives_identical_batches(sd, tok, kind, kw):
    make = lambda: BatchIterator(sd, kind, 6, seed=7, shuffle=True, augment=True,  # noqa: E731
                                 tokenizer=tok, num_points=P, **kw)
    it = make()
    for _ in range(it.batches_per_epoch - 1):
        next(it)
    state = json.loads(json.dumps(it.state()))
    expected = [next(it) for _ in range(3)]  # crosses into epoch 1
    resumed = make()
    resumed.restore(state)
    for b in expected:
        _same(b, next(resumed))
    _same(make().make_batch(1, 0), expected[1])
    with pytest.raises(ValueError, match="seed"):
        BatchIterator(sd, kind, 6, seed=8, tokenizer=tok).restore(state)


def test_prefetch_preserves_order_state_and_errors(sd, tok):
    make = lambda: BatchIterator(sd, "coarse", 4, seed=2, shuffle=True, augment=True,  # noqa: E731
                                 tokenizer=tok, num_points=P, num_epochs=2)
    plain = make()
    with Prefetch(make(), depth=3) as pf:
        for i in range(5):
            _same(next(pf), next(plain))
            assert pf.state() == plain.state()
        saved = pf.state()
        rest_plain = list(plain)
        rest = list(pf)
        assert len(rest) == len(rest_plain) > 0
        for a, b in zip(rest, rest_plain):
            _same(a, b)
        with pytest.raises(StopIteration):
            next(pf)
        pf.restore(saved)  # rewinds past what was prefetched
        _same(next(pf), rest_plain[0])

    class Failing:
        def __init__(self):
            self.i = 0

        def state(self):
            return {"i": self.i}

        def __next__(self):
            if self.i == 3:
                raise RuntimeError("boom")
            self.i += 1
            return self.i

    with Prefetch(Failing(), depth=2) as pf:
        assert [next(pf), next(pf), next(pf)] == [1, 2, 3]
        assert pf.state() == {"i": 3}
        with pytest.raises(RuntimeError, match="boom"):
            next(pf)


def _valid_neighbours(ds, sd, q, count_threshold=1, threshold=0.4):
    """Independent re-statement of the reference PMC neighbour test, on scene-model objects."""
    pose = raw_pose(ds, sd, q)
    best = raw_cell_index(sd, pose.cell_id)
    out = {}
    for nb in sd.cell_neighbors[best]:
        if nb < 0:
            continue
        cell = raw_cell(ds, sd, nb)
        width = cell.bbox_w[3] - cell.bbox_w[0]
        center = cell.center_w()
        if np.max(np.abs(pose.pose_w[:2] - center[:2]) / width) >= threshold:
            continue
        p = (pose.pose_w - cell.bbox_w[:3]) / width
        used, matching = [], []
        for h in pose.hints:
            for i, o in enumerate(cell.objects):
                off = (p - closest_point(o.xyz.astype(np.float64), p))[:2]
                if o.label == h.object_label and np.linalg.norm(h.offset_closest - off) < 1e-7 \
                        and i not in used:
                    used.append(i)
                    matching.append(i)
                    break
            else:
                matching.append(None)
        if matching.count(None) <= count_threshold:
            d = np.linalg.norm((pose.pose_w[:2] - center[:2]) / width)
            out[int(nb)] = (matching, 1 / d ** 2)
    return out


@pytest.mark.parametrize("count_threshold,threshold", [(1, 0.4), (0, 0.4), (1, 0.3)])
def test_pmc_picks_only_neighbours_satisfying_the_thresholds(ds, sd, tok, count_threshold,
                                                             threshold):
    it = BatchIterator(sd, "fine", 8, seed=5, shuffle=True, augment=True, tokenizer=tok,
                       num_points=P, pmc_prob=1.0, count_threshold=count_threshold,
                       pmc_threshold=threshold, fine_order="matched_first")
    valid = {q: _valid_neighbours(ds, sd, q, count_threshold, threshold)
             for q in range(sd.num_poses)}
    assert any(valid.values()) and not all(valid.values())
    moved = 0
    for _ in range(3):
        for b in all_batches(it):
            for r in range(8):
                q, c = int(b["pose_index"][r]), int(b["cell_index"][r])
                pose = raw_pose(ds, sd, q)
                cell = raw_cell(ds, sd, c)
                best = raw_cell_index(sd, pose.cell_id)
                np.testing.assert_allclose(
                    b["pose_xy"][r], (pose.pose_w[:2] - cell.bbox_w[:2]) / 32.0, atol=1e-6)
                if not valid[q]:
                    assert c == best
                    continue
                assert c in valid[q]  # pmc_prob 1 and candidates exist: always a neighbour
                moved += 1
                matching, _ = valid[q][c]
                first = [m for m in matching if m is not None]
                n = min(len(cell.objects), 16)
                order = (first + [i for i in range(len(cell.objects)) if i not in first])[:n]
                assert b["object_mask"][r].sum() == n
                ids = [raw_cell_index(sd, cell.id)] * n
                local = b["object_index"][r, :n] - sd.cell_obj_start[ids[0]]
                assert local.tolist() == order  # re-found objects first, in hint order
                assert b["hint_matched"][r].tolist() == [m is not None for m in matching]
                slots = b["hint_object_slot"][r]
                assert [order[s] if s >= 0 else None for s in slots] == matching
    assert moved > 0
    for q, cands in valid.items():
        got = it.pmc.candidates(q)
        assert sorted(got.cells.tolist()) == sorted(cands)
        if cands:
            w = np.array([cands[c][1] for c in got.cells])
            np.testing.assert_allclose(got.prob, w / w.sum(), rtol=1e-12)
            # choose() maps a uniform draw to a candidate with these probabilities
            u = (np.arange(1000) + 0.5) / 1000
            picked = [it.pmc.choose(q, True, x)[0] for x in u]
            freq = [picked.count(int(c)) / 1000 for c in got.cells]
            np.testing.assert_allclose(freq, got.prob, atol=2e-3)
            assert it.pmc.choose(q, False, 0.3)[0] == sd.pose_cell[q]


def test_fine_matched_first_and_stored_order(ds, sd, tok):
    for order in ("matched_first", "stored"):
        it = BatchIterator(sd, "fine", 7, tokenizer=tok, num_points=P, fine_order=order)
        for b in all_batches(it):
            for r in range(7):
                pose = raw_pose(ds, sd, int(b["pose_index"][r]))
                cell = raw_cell(ds, sd, b["cell_index"][r])
                assert cell.id == pose.cell_id
                ids = [o.id for o in cell.objects]
                first = [h.object_id for h in pose.hints if h.is_matched] if order != "stored" \
                    else []
                want = (list(dict.fromkeys(first)) + [i for i in ids if i not in first])[:16]
                n = len(want)
                got = b["object_index"][r, :n] - sd.cell_obj_start[b["cell_index"][r]]
                assert [ids[i] for i in got] == want and not b["object_mask"][r, n:].any()
                for k, h in enumerate(pose.hints):
                    s = b["hint_object_slot"][r, k]
                    if h.is_matched and h.object_id in want:
                        assert want[s] == h.object_id
                    else:
                        assert s == -1


def test_point_sampling_is_uniform_with_replacement(sd):
    objs = np.arange(sd.num_objects)
    xyz, rgb = sample_points(sd, objs, 4000, np.random.default_rng(0))
    for o in objs[:20]:
        full, _ = sd.object_points(o)
        hit = (xyz[o][:, None, :] == full[None]).all(-1)
        assert hit.any(1).all()  # only the object's points
        assert hit.any(0).all()  # every point is drawn (P >> N), including the last one
    counts = np.bincount(hit.argmax(1), minlength=len(full))
    assert counts.min() > 0.5 * 4000 / len(full)


def test_objects_kind(ds, sd):
    it = BatchIterator(sd, "objects", 16, num_points=P, shuffle=True, seed=4)
    seen = []
    for b in all_batches(it):
        for r in np.flatnonzero(b["valid"]):
            o = int(b["object_index"][r])
            seen.append(o)
            xyz, rgb = sd.object_points(o)
            assert b["object_label"][r] == sd.obj_label[o]
            pts = np.concatenate([xyz, rgb], 1)
            got = np.concatenate([b["xyz"][r], b["rgb"][r]], 1)
            assert (got[:, None, :] == pts[None]).all(-1).any(-1).all()
    assert sorted(seen) == list(range(sd.num_objects))


def test_errors(sd, tok, ds):
    with pytest.raises(ValueError, match="tokenizer"):
        BatchIterator(sd, "coarse", 4)
    with pytest.raises(ValueError, match="kind"):
        BatchIterator(sd, "poses", 4, tokenizer=tok)
    val = SplitData(ds, "val")
    assert val.num_poses == 5 and val.scene_names == ["2013_05_28_drive_0010_sync"]
    with pytest.raises(ValueError, match="no scenes"):
        SplitData(ds, "test")
