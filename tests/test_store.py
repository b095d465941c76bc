import json

import numpy as np
import pytest

from mambaplace_jax.data import scene as sm
from mambaplace_jax.data import store
from scene_factory import make_scene


def _write(tmp_path, scenes):
    arrays = []
    for s in scenes:
        a, _ = store.validate(store.scene_to_arrays(s), s.name)
        arrays.append((s.name, a))
    return store.write_dataset(tmp_path / "ds", arrays, source="test")


def test_round_trip_preserves_records(tmp_path):
    scene = make_scene()
    root = _write(tmp_path, [scene, make_scene("2013_05_28_drive_0010_sync", seed=1)])
    ds = store.load_dataset(root)
    assert ds.split_scenes("train") == [scene.name]
    assert ds.split_scenes("val") == ["2013_05_28_drive_0010_sync"]
    a = ds.scenes[scene.name]
    for c, cell in enumerate(scene.cells):
        back = store.cell_from_arrays(a, scene.name, c)
        assert back.id == cell.id and len(back.objects) == len(cell.objects)
        for o1, o2 in zip(cell.objects, back.objects):
            assert (o1.id, o1.instance_id, o1.label) == (o2.id, o2.instance_id, o2.label)
            np.testing.assert_allclose(o1.xyz, o2.xyz, rtol=1e-6)
            np.testing.assert_array_equal(o1.rgb, o2.rgb)
    for q, pose in enumerate(scene.poses):
        back = store.pose_from_arrays(a, scene.name, q)
        assert back.cell_id == pose.cell_id and back.description() == pose.description()
        np.testing.assert_array_equal(back.pose_w, pose.pose_w)
        assert [h.is_matched for h in back.hints] == [h.is_matched for h in pose.hints]
    assert a["cell_neighbors"][0, sm.NEIGHBOR_DIRECTIONS.index("east")] == 1


def test_corrupt_and_truncated_files_are_refused(tmp_path):
    root = _write(tmp_path, [make_scene()])
    f = root / "scenes" / "2013_05_28_drive_0000_sync" / "obj_xyz.npy"
    data = bytearray(f.read_bytes())
    data[-3] ^= 0xFF
    f.write_bytes(bytes(data))
    with pytest.raises(store.DataError, match="obj_xyz.*checksum"):
        store.load_dataset(root)
    f.write_bytes(bytes(data[:-10]))
    with pytest.raises(store.DataError, match="obj_xyz.*truncated"):
        store.load_dataset(root)


def test_missing_manifest_and_wrong_version(tmp_path):
    with pytest.raises(store.DataError, match="no manifest"):
        store.load_dataset(tmp_path)
    root = _write(tmp_path, [make_scene()])
    m = json.loads((root / "manifest.json").read_text())
    m["format_version"] = 99
    (root / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(store.DataError, match="version 99"):
        store.load_dataset(root)


def test_validation_names_record_and_field_and_skip_invalid_drops():
    scene = make_scene(n_cells=3, n_poses=6)
    scene.cells[1].objects[2].xyz[0, 0] = np.nan
    scene.poses[0].hints = scene.poses[0].hints[:5]
    scene.poses[2].hints[0].direction = "up"
    a = store.scene_to_arrays(scene)
    with pytest.raises(store.DataError, match=r"cell 0000_00001 object 2: field 'obj_xyz'"):
        store.validate(a, "cells/x.pkl")
    clean, dropped = store.validate(a, "x", skip_invalid=True)
    assert dropped == {"cells": 1, "poses": 4}  # pose 0, pose 2, and the 2 poses of cell 1
    assert list(clean["cell_id"]) == ["0000_00000", "0000_00002"]
    assert store.find_problems(clean) == []


def test_existing_output_is_not_clobbered(tmp_path):
    (tmp_path / "ds").mkdir()
    (tmp_path / "ds" / "precious.txt").write_text("x")
    with pytest.raises(FileExistsError):
        _write(tmp_path, [make_scene()])
    assert (tmp_path / "ds" / "precious.txt").exists()
