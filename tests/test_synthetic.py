"""The synthetic city: every KITTI360Pose construction rule re-checked on generated (tiny) data.

The checks re-state the reference rules independently of construction.py where they can: from
the stored arrays, and for the selection rules from pose cells rebuilt around the stored poses.
"""

import json

import numpy as np
import pytest
from scipy.sparse.csgraph import connected_components

from mambaplace_jax import cli
from mambaplace_jax.data import construction as cons
from mambaplace_jax.data import scene as sm
from mambaplace_jax.data import store
from mambaplace_jax.data import synthetic as syn

PRESET, SEED = "tiny", 0
PARAMS = syn.construction_params(syn.PRESETS[PRESET])
ONE_SCENE = "2013_05_28_drive_0002_sync"


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    root = tmp_path_factory.mktemp("syn") / "tiny"
    rc = cli.main(["make-synthetic", "--preset", PRESET, "--seed", str(SEED), "--out", str(root)])
    assert rc == 0
    return store.load_dataset(root)


@pytest.fixture(scope="module")
def city():
    return syn.city_of_scene(ONE_SCENE, PRESET, SEED)


def _cells(a):
    for c in range(len(a["cell_id"])):
        o0, o1 = int(a["cell_obj_start"][c]), int(a["cell_obj_start"][c + 1])
        objs = []
        for o in range(o0, o1):
            p0, p1 = int(a["obj_point_start"][o]), int(a["obj_point_start"][o + 1])
            objs.append(dict(id=int(a["obj_id"][o]), iid=int(a["obj_instance_id"][o]),
                             label=sm.CLASSES[int(a["obj_label"][o])],
                             xyz=np.asarray(a["obj_xyz"][p0:p1], np.float64),
                             rgb=np.asarray(a["obj_rgb"][p0:p1])))
        yield c, objs


def _closest(xyz, anchor):
    return xyz[np.argmin(np.sqrt(((xyz - anchor) ** 2).sum(1)))]


# ----------------------------------------------------------------------------- dataset level

def test_splits_and_manifest(ds):
    assert {s: len(ds.split_scenes(s)) for s in sm.SPLITS} == {"train": 5, "val": 1, "test": 3}
    for split, names in sm.SPLITS.items():
        assert ds.split_scenes(split) == list(names)
    assert ds.manifest["generator"] == {"preset": PRESET, "seed": SEED, "version": 1}
    assert ds.manifest["source"] == "synthetic"
    for name, a in ds.scenes.items():
        assert len(a["pose"]) >= 10, name
        assert len(a["cell_id"]) >= 2, name


def test_same_seed_same_bytes_other_seed_differs(ds, tmp_path):
    again = tmp_path / "again"
    assert cli.main(["make-synthetic", "--preset", PRESET, "--seed", str(SEED),
                     "--out", str(again)]) == 0
    assert (again / "manifest.json").read_bytes() == (ds.root / "manifest.json").read_bytes()
    for f in sorted((ds.root / "scenes").rglob("*.npy")):
        assert (again / f.relative_to(ds.root)).read_bytes() == f.read_bytes(), f
    other = store.scene_to_arrays(syn.generate_scene(ONE_SCENE, PRESET, SEED + 1))
    mine = ds.scenes[ONE_SCENE]
    assert (other["obj_xyz"].shape != mine["obj_xyz"].shape
            or not np.array_equal(other["obj_xyz"], mine["obj_xyz"]))


def test_cli_refuses_existing_without_overwrite(ds, tmp_path, capsys):
    out = tmp_path / "d"
    args = ["make-synthetic", "--preset", PRESET, "--seed", "5", "--out", str(out)]
    assert cli.main(args) == 0
    assert "poses" in capsys.readouterr().out
    assert cli.main(args) == 2
    assert "already exists" in capsys.readouterr().err
    assert cli.main(args + ["--overwrite"]) == 0
    assert json.loads((out / "manifest.json").read_text())["generator"]["seed"] == 5
    store.load_dataset(out)


# ----------------------------------------------------------------------------- cells

def test_cells_ids_grid_and_normalization(ds):
    for name, a in ds.scenes.items():
        short = sm.short_scene_name(name)
        ids = list(a["cell_id"])
        assert len(set(ids)) == len(ids)
        bbox = a["cell_bbox_w"]
        np.testing.assert_array_equal(bbox[:, 3:] - bbox[:, :3], 30.0)
        np.testing.assert_array_equal(a["cell_size"], 30.0)
        centers = (bbox[:, :3] + bbox[:, 3:]) / 2
        # centres on a 10 m integer grid
        np.testing.assert_array_equal(centers[:, :2], np.round(centers[:, :2]))
        np.testing.assert_array_equal((centers[:, :2] - centers[0, :2]) % 10, 0)
        for c, objs in _cells(a):
            assert ids[c].startswith(f"{short}_") and len(ids[c]) == 10
            assert len(objs) >= sm.NUM_HINTS
            assert [o["id"] for o in objs] == list(range(len(objs)))
            for o in objs:
                inside = ((o["xyz"] >= -1e-6) & (o["xyz"] <= 1 + 1e-6)).all(1)
                if o["label"] in sm.STUFF_CLASSES:
                    assert inside.all(), (ids[c], o["label"])  # cropped
                    assert len(o["xyz"]) >= PARAMS.stuff_min
                else:
                    assert inside.mean() >= 1 / 3 - 1e-6, (ids[c], o["label"])


def test_stuff_pieces_are_connected_and_separated(ds):
    eps = PARAMS.eps
    a = ds.scenes[ONE_SCENE]
    n_checked = 0
    for c, objs in _cells(a):
        by_iid = {}
        for o in objs:
            if o["label"] in sm.STUFF_CLASSES:
                by_iid.setdefault(o["iid"], []).append(o["xyz"] * 30.0)
        for pieces in by_iid.values():
            for p in pieces:  # connected through neighbours of adjacent voxels
                d = np.sqrt(((p[:, None] - p[None]) ** 2).sum(-1))
                n, _ = connected_components(d <= 2 * np.sqrt(3) * eps + 1e-3, directed=False)
                assert n == 1
                n_checked += 1
            for i in range(len(pieces)):  # different pieces of one instance: >= eps apart
                for j in range(i + 1, len(pieces)):
                    d = np.sqrt(((pieces[i][:, None] - pieces[j][None]) ** 2).sum(-1))
                    assert d.min() >= eps - 1e-3
    assert n_checked > 10


def test_cell_membership_against_whole_objects(ds, city):
    """Things with >= 1/3 of their points in the cube are exactly the cell's things; stuff pieces
    are subsets of the cropped instance; object order is scene order."""
    _, objects = city
    a = ds.scenes[ONE_SCENE]
    order = {o.instance_id: k for k, o in enumerate(objects)}
    for c, objs in _cells(a):
        bbox = a["cell_bbox_w"][c]
        want_things = set()
        inside_counts = {}
        for o in objects:
            m = ((o.xyz >= bbox[:3]) & (o.xyz <= bbox[3:])).all(1)
            if o.label in sm.STUFF_CLASSES:
                inside_counts[o.instance_id] = int(m.sum())
            elif m.mean() >= 1 / 3:
                want_things.add(o.instance_id)
        got_things = {o["iid"] for o in objs if o["label"] not in sm.STUFF_CLASSES}
        assert got_things == want_things
        stuff_pts = {}
        for o in objs:
            if o["label"] in sm.STUFF_CLASSES:
                stuff_pts[o["iid"]] = stuff_pts.get(o["iid"], 0) + len(o["xyz"])
        for iid, n in stuff_pts.items():
            assert n <= inside_counts[iid]
        ranks = [order[o["iid"]] for o in objs]
        assert ranks == sorted(ranks)
        whole = {o.instance_id: o for o in objects}
        for o in objs:  # things are kept whole and normalized by (xyz - bbox_w[:3]) / 30
            if o["label"] not in sm.STUFF_CLASSES:
                w = whole[o["iid"]]
                np.testing.assert_allclose(o["xyz"], (w.xyz - bbox[:3]) / 30.0, atol=1e-6)
                np.testing.assert_array_equal(o["rgb"], w.rgb)


def test_neighbor_tables_from_bboxes(ds):
    names = {(1, 0): "east", (-1, 0): "west", (0, 1): "north", (0, -1): "south",
             (1, 1): "northeast", (-1, 1): "northwest", (1, -1): "southeast",
             (-1, -1): "southwest"}
    n_links = 0
    for a in ds.scenes.values():
        bbox = a["cell_bbox_w"]
        want = np.full((len(bbox), len(sm.NEIGHBOR_DIRECTIONS)), -1)
        for i in range(len(bbox)):
            for j in range(len(bbox)):
                dx, dy = bbox[j, :2] - bbox[i, :2]
                if i != j and abs(dx) <= 10 and abs(dy) <= 10:
                    want[i, sm.NEIGHBOR_DIRECTIONS.index(names[(int(dx / 10), int(dy / 10))])] = j
        np.testing.assert_array_equal(a["cell_neighbors"], want)
        n_links += int((want >= 0).sum())
    assert n_links > 0


# ----------------------------------------------------------------------------- poses and hints

def test_best_cell_is_nearest_center_within_15m(ds):
    for a in ds.scenes.values():
        bbox = a["cell_bbox_w"]
        centers = (bbox[:, :3] + bbox[:, 3:]) / 2
        d = np.linalg.norm(a["pose_w"][:, None] - centers[None], axis=-1)
        np.testing.assert_array_equal(d.argmin(1), a["pose_cell"])
        assert (d.min(1) <= 15).all()
        b = bbox[a["pose_cell"]]
        np.testing.assert_allclose(a["pose"], (a["pose_w"] - b[:, :3]) / 30.0, atol=1e-12)
        assert ((a["pose"] >= 0) & (a["pose"] <= 1)).all()


def test_hint_text_rules(ds):
    for a in ds.scenes.values():
        assert a["hint_label"].shape[1] == sm.NUM_HINTS
        for q in range(len(a["pose"])):
            for k in range(sm.NUM_HINTS):
                off = a["hint_offset_closest"][q, k]
                assert sm.DIRECTIONS[a["hint_direction"][q, k]] == sm.direction_of(off)
                assert np.linalg.norm(off) <= 0.5 + 1e-9  # a candidate: closest point <= 0.5 (3-D)
                color = sm.color_text(a["hint_color_rgb"][q, k].astype(np.float64))
                assert sm.COLOR_WORDS[a["hint_color"][q, k]] == color
            assert a["pose_described_by"][q] in cons.STRATEGIES


def test_hint_matching_into_best_cell(ds):
    """Re-run the grounding rule: greedy, same instance id, closest offset within sqrt(2)/2."""
    n_matched = n_unmatched = 0
    for a in ds.scenes.values():
        cells = dict(_cells(a))
        for q in range(len(a["pose"])):
            objs, pose = cells[int(a["pose_cell"][q])], a["pose"][q]
            used = set()
            for k in range(sm.NUM_HINTS):
                cands = [o for o in objs if o["iid"] == a["hint_instance_id"][q, k]
                         and o["id"] not in used]
                want = None
                if cands:
                    offs = np.array([(pose - _closest(o["xyz"], pose))[:2] for o in cands])
                    j = int(np.argmin(np.linalg.norm(offs - a["hint_offset_closest"][q, k], axis=1)))
                    if np.linalg.norm(offs[j] - a["hint_offset_closest"][q, k]) <= np.sqrt(2) / 2:
                        want = cands[j]
                assert bool(a["hint_matched"][q, k]) == (want is not None)
                if want is None:
                    assert a["hint_object_id"][q, k] == -1
                    assert np.isnan(a["hint_best_offset_center"][q, k]).all()
                    n_unmatched += 1
                    continue
                n_matched += 1
                used.add(want["id"])
                assert a["hint_object_id"][q, k] == want["id"]
                cp = _closest(want["xyz"], pose)
                np.testing.assert_allclose(a["hint_closest_point"][q, k], cp[:2], atol=1e-12)
                np.testing.assert_allclose(a["hint_best_offset_closest"][q, k], (pose - cp)[:2],
                                           atol=1e-12)
                np.testing.assert_allclose(a["hint_best_offset_center"][q, k],
                                           (pose - want["xyz"].mean(0))[:2], atol=1e-6)
                assert sm.CLASSES[a["hint_label"][q, k]] == want["label"]
                if want["label"] not in sm.STUFF_CLASSES:  # whole things: same colour
                    np.testing.assert_allclose(a["hint_color_rgb"][q, k], want["rgb"].mean(0),
                                               atol=1e-6)
    assert n_matched > 100 and n_unmatched > 0


def _round_robin(keys, n):
    groups = {}
    for i, key in enumerate(keys):
        groups.setdefault(key, []).append(i)
    out, r = [], 0
    while len(out) < n:
        out += [g[r] for g in groups.values() if len(g) > r]
        r += 1
    return out[:n]


def test_selection_strategies_in_pose_cell(ds, city):
    """Rebuild each pose cell (a cube centred on the pose) and re-select the 6 objects."""
    _, objects = city
    index = cons.ObjectIndex(objects)
    a = ds.scenes[ONE_SCENE]
    group, groups, used = None, [], set()
    for q in range(len(a["pose"])):
        pose_w = a["pose_w"][q]
        bbox = np.concatenate([pose_w - 15, pose_w + 15])
        cell = cons.create_cell(-1, "pose", bbox, index, PARAMS)
        pose = (pose_w - bbox[:3]) / 30.0
        np.testing.assert_allclose(pose, 0.5, atol=1e-12)
        cps = [_closest(o.xyz.astype(np.float64), pose) for o in cell.objects]
        dist = np.array([np.linalg.norm(cp - pose) for cp in cps])
        cand = [i for i in range(len(cps)) if dist[i] <= 0.5]
        assert len(cand) >= 6
        how = a["pose_described_by"][q]
        if how == "closest":
            pick = [cand[i] for i in np.argsort(dist[cand], kind="stable")[:6]]
        elif how == "class":
            pick = [cand[i] for i in _round_robin([cell.objects[i].label for i in cand], 6)]
        else:
            dirs = [sm.direction_of((pose - cps[i])[:2]) for i in cand]
            pick = [cand[i] for i in _round_robin(dirs, 6)]
        np.testing.assert_array_equal(a["hint_instance_id"][q],
                                      [cell.objects[i].instance_id for i in pick])
        np.testing.assert_allclose(a["hint_offset_closest"][q],
                                   [(pose - cps[i])[:2] for i in pick], atol=1e-12)
        np.testing.assert_allclose(a["hint_offset_center"][q],
                                   [(pose - cell.objects[i].xyz.mean(0))[:2] for i in pick],
                                   atol=1e-6)
        # the kept strategies of one shifted pose are consecutive, in order, with distinct ids
        ids = sorted(int(i) for i, m in zip(a["hint_object_id"][q], a["hint_matched"][q]) if m)
        rank = cons.STRATEGIES.index(how)
        if group is None or group[0] != tuple(pose_w) or rank <= group[1]:
            group = (tuple(pose_w), rank, [])
            groups.append(group)
        assert ids not in group[2]
        group[2].append(ids)
        group = (group[0], rank, group[2])
        used.add(how)
    assert used == set(cons.STRATEGIES)
    assert max(len(g[2]) for g in groups) == 3


def test_pose_shifts_and_location_sampling():
    """Poses are locations repeated 4 times, shifted by whole metres in {0..14} in +x and +y."""
    rng = np.random.default_rng(0)
    objs = []
    for k in range(40):  # things scattered around the origin, some stuff ground
        c = rng.uniform(-20, 20, 3) * np.array([1, 1, 0.1])
        objs.append(cons.SceneObject(1000 + k, "pole", c + rng.normal(0, 0.3, (30, 3)),
                                     rng.random((30, 3)).astype(np.float32)))
    index = cons.ObjectIndex(objs)
    # diagonal: the reference grid spans the locations' x/y range, empty for an axis-parallel line
    t = np.linspace(0, 35, 351)
    traj = np.column_stack([t / np.sqrt(2) - 5, t / np.sqrt(2) - 5, np.zeros(351)])
    locs = cons.sample_locations(traj, 10.0)
    steps = np.linalg.norm(np.diff(locs, axis=0), axis=1)
    assert len(locs) == 4 and (steps >= 10).all() and (steps < 10.2).all()
    p = cons.ConstructionParams(stuff_min=5, eps=1.0)
    cells = cons.create_cells(index, locs[:2], "0000", p)
    assert cells
    poses = cons.create_poses(index, locs[:1], cells, np.random.default_rng(1), p)
    assert poses
    for pose in poses:
        shift = pose.pose_w - locs[0]
        assert shift[2] == 0 and np.all(shift[:2] == np.round(shift[:2]))
        assert np.all((shift[:2] >= 0) & (shift[:2] <= 14))
    assert len({tuple(p.pose_w) for p in poses}) <= 4
