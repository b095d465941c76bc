"""Nothing lost, nothing silently wrong: hostile inputs to the dataset store and the importer.

Every input here is built by the test itself and is small: folders that merely look like
datasets, pickles that expand without bound, out-of-range categorical values, broken manifests.
Each must end in a one-line UserError (DataError / OutputError) that names what is wrong.
"""

import json
import os
import pickle
import struct
import time
import tracemalloc

import numpy as np
import pytest

from mambaplace_jax import cli
from mambaplace_jax.data import kitti360pose as k3
from mambaplace_jax.data import scene as sm
from mambaplace_jax.data import stats, store, unpickle
from mambaplace_jax.errors import UserError
from mambaplace_jax.files import sha256_file
from scene_factory import make_scene, write_scenes
from test_kitti360pose import MODULES, _bag, mods, to_pickled, write_src  # noqa: F401 (fixture)

TRAIN, VAL, TEST = ("2013_05_28_drive_0000_sync", "2013_05_28_drive_0010_sync",
                    "2013_05_28_drive_0003_sync")


def one_line_error(excinfo) -> str:
    msg = str(excinfo.value)
    assert "\n" not in msg and "Traceback" not in msg, msg
    assert isinstance(excinfo.value, UserError), type(excinfo.value)
    return msg


@pytest.fixture
def dataset(tmp_path):
    return write_scenes(tmp_path / "ds", [make_scene(TRAIN, n_cells=3, n_poses=5),
                                          make_scene(TEST, seed=1)])


def _tree(path):
    return sorted(str(p.relative_to(path)) for p in path.rglob("*"))


# ============================================================================ 1. data loss

def _foreign_folder(tmp_path, manifest_text='{"hello": 1}'):
    d = tmp_path / "ds"
    d.mkdir()
    (d / "manifest.json").write_text(manifest_text)
    (d / "precious.txt").write_text("years of work")
    return d


def test_overwrite_refuses_a_folder_that_merely_has_a_manifest(tmp_path):
    d = _foreign_folder(tmp_path)
    with pytest.raises(store.OutputError) as e:
        write_scenes(d, [make_scene()], overwrite=True)
    msg = one_line_error(e)
    assert "not a mambaplace dataset" in msg and "manifest.json" in msg
    assert (d / "precious.txt").read_text() == "years of work"
    assert [p.name for p in tmp_path.iterdir()] == ["ds"]  # no temp folder left either


def test_overwrite_refuses_our_dataset_with_foreign_files_in_it(tmp_path, dataset):
    for extra in ("precious.txt", "scenes/precious", f"scenes/{TRAIN}/notes.txt"):
        p = dataset / extra
        p.write_text("mine")
        with pytest.raises(store.OutputError) as e:
            write_scenes(dataset, [make_scene()], overwrite=True)
        assert extra.split("/")[-1] in one_line_error(e)
        assert p.read_text() == "mine"
        p.unlink()
    write_scenes(dataset, [make_scene(VAL)], overwrite=True)  # ours and clean: replaced
    assert store.load_dataset(dataset).split_scenes("val") == [VAL]
    assert store.load_dataset(dataset).split_scenes("train") == []


def test_cli_overwrite_refuses_foreign_folder_and_file(tmp_path, mods, capsys):
    src = write_src(tmp_path / "src", [make_scene(TRAIN)], mods[MODULES[1]])
    d = _foreign_folder(tmp_path)
    f = tmp_path / "a_file"
    f.write_text("x")
    for out in (d, f, f / "sub"):
        for argv in (["make-synthetic", "--preset", "tiny", "--out", str(out), "--overwrite"],
                     ["import-kitti360pose", str(src), "--out", str(out), "--overwrite"],
                     ["import-kitti360pose", str(src), "--out", str(out)]):
            t0 = time.time()
            assert cli.main(argv) == 2
            err = capsys.readouterr().err.strip()
            assert len(err.splitlines()) == 1 and "Traceback" not in err, err
            assert str(out if out != f / "sub" else f) in err
            assert time.time() - t0 < 5  # refused before any generation / conversion
    assert (d / "precious.txt").read_text() == "years of work" and f.read_text() == "x"
    assert "is a file" in str(pytest.raises(store.OutputError, write_scenes, f, [make_scene()],
                                            overwrite=True).value)


def test_symlink_out_is_refused(tmp_path, dataset):
    link = tmp_path / "link"
    link.symlink_to(dataset)
    with pytest.raises(store.OutputError, match="symbolic link") as e:
        write_scenes(link, [make_scene()], overwrite=True)
    one_line_error(e)
    assert store.load_dataset(dataset).split_scenes("test") == [TEST]


def test_leftovers_of_killed_writes_are_cleaned_up(tmp_path):
    def partial(name, user_file=False):
        d = tmp_path / name / "scenes" / TRAIN
        d.mkdir(parents=True)
        (d / "obj_xyz.npy").write_bytes(b"half")
        if user_file:
            (tmp_path / name / "thesis.tex").write_text("mine")
        return tmp_path / name

    dead = partial(".ds.tmp-999999999-k1ll3d")  # pid that cannot be alive
    legacy = partial(".ds.tmp-abcd1234")  # older naming, without a pid
    old = partial(".ds.old-999999998")
    alive = partial(f".ds.tmp-{os.getpid()}-inflight")  # a write still running: kept
    foreign = partial(".ds.tmp-999999997-x", user_file=True)  # not only our files: kept
    other = partial(".other.tmp-999999999-x")  # another target's leftovers: kept
    write_scenes(tmp_path / "ds", [make_scene()])
    assert not dead.exists() and not legacy.exists() and not old.exists()
    assert alive.exists() and foreign.exists() and other.exists()
    assert (foreign / "thesis.tex").read_text() == "mine"


def test_interrupted_write_leaves_nothing(tmp_path, dataset):
    before = _tree(dataset)

    def scenes():
        scene = make_scene(TRAIN)
        yield scene.name, store.validate(store.scene_to_arrays(scene), scene.name)[0]
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        store.write_dataset(dataset, scenes(), source="test", overwrite=True)
    assert _tree(dataset) == before and store.load_dataset(dataset).split_scenes("train")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_folder_changed_during_the_write_is_not_replaced(tmp_path, dataset):
    def scenes():
        (dataset / "late.txt").write_text("added while the scenes were written")
        scene = make_scene(TRAIN)
        yield scene.name, store.validate(store.scene_to_arrays(scene), scene.name)[0]

    with pytest.raises(store.OutputError, match="late.txt") as e:
        store.write_dataset(dataset, scenes(), source="test", overwrite=True)
    one_line_error(e)
    assert (dataset / "late.txt").exists() and store.load_dataset(dataset).split_scenes("test")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


# ============================================================================ 2. unbounded imports

def _bounded(fn, seconds=5.0, megabytes=64):
    """Run ``fn``; it must raise a one-line DataError quickly and with bounded memory."""
    tracemalloc.start()
    t0 = time.time()
    try:
        with pytest.raises(store.DataError) as e:
            fn()
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert time.time() - t0 < seconds
    assert peak < megabytes << 20, f"peak {peak >> 20} MiB"
    return one_line_error(e)


def _u64(n):
    return struct.pack("<Q", n)


@pytest.mark.parametrize("data, expect", [
    (b"c__builtin__\nbytearray\n(I800000000\ntR.", "bytearray(800000000)"),  # 31 bytes
    (b"cnumpy._core.multiarray\n_reconstruct\n(cnumpy\nndarray\n(I10000000\ntS'f'\ntR.",
     "expands beyond"),
    (b"cnumpy._core.multiarray\n_reconstruct\n(cnumpy\nndarray\n(I100000000\ntS'f'\ntR.",
     "MAX_BUFFER_BYTES"),
    (b"cnumpy._core.multiarray\nscalar\n(cnumpy\ndtype\n(VV800000000\nI0\nI1\ntRtR.",
     "MAX_BUFFER_BYTES"),
    (b"\x80\x05\x96" + _u64(1 << 33) + b"xx.", "BYTEARRAY8 claims"),
    (b"\x80\x04\x8e" + _u64(1 << 33) + b"xx.", "truncated"),  # BINBYTES8
    (b"\x80\x04\x95" + _u64(1 << 40) + b".", "truncated"),  # FRAME
    (b"\x80\x04\x8d" + _u64(1 << 33) + b"xx.", "truncated"),  # BINUNICODE8
])
def test_small_pickle_cannot_allocate_big_buffers(data, expect):
    assert len(data) < 100
    msg = _bounded(lambda: unpickle.restricted_loads(data, name="tiny.pkl"))
    assert msg.startswith("tiny.pkl: pickle: ") and expect in msg


def _import_error(tmp_path, cells=None, poses=None, mod=None, scene=None):
    scene = scene or make_scene(TRAIN)
    c, p = to_pickled(scene, mod)
    src = tmp_path / "src"
    for d in ("cells", "poses"):
        (src / d).mkdir(parents=True, exist_ok=True)
    (src / "cells" / f"{TRAIN}.pkl").write_bytes(pickle.dumps(cells if cells is not None else c,
                                                              protocol=4))
    (src / "poses" / f"{TRAIN}.pkl").write_bytes(pickle.dumps(poses if poses is not None else p,
                                                              protocol=4))
    return src


def test_memo_shared_object_in_many_cells_is_bounded(tmp_path, mods):
    """20,000 cells whose objects are one memoized object (xyz 6000 x 3): 2.9 GB once copied."""
    mod = mods[MODULES[1]]
    rng = np.random.default_rng(0)
    shared = _bag(mod.Object3d, id=0, instance_id=1, label="pole", xyz=rng.random((6000, 3)),
                  rgb=rng.random((6000, 3)).astype(np.float32))
    bbox, objects = np.zeros(6), [shared] * 6
    cells = [_bag(mod.Cell, id=f"0000_{i:05d}", scene_name="0000", cell_size=30.0,
                  bbox_w=bbox, objects=objects) for i in range(20000)]
    src = _import_error(tmp_path, cells=cells, mod=mod)
    assert (src / "cells" / f"{TRAIN}.pkl").stat().st_size < 1_500_000
    msg = _bounded(lambda: k3.import_kitti360pose(src, tmp_path / "out"), seconds=20)
    assert "cells" in msg and "memo reference" in msg and "expands beyond" in msg
    assert not (tmp_path / "out").exists()


def test_memo_shared_hint_list_is_bounded(tmp_path, mods):
    """Poses sharing one list of 240,000 references to one hint."""
    mod = mods[MODULES[1]]
    scene = make_scene(TRAIN)
    cells, poses = to_pickled(scene, mod)
    huge = [poses[0].descriptions[0]] * 240_000
    for p in poses:
        p.descriptions = huge
    src = _import_error(tmp_path, poses=poses * 100, mod=mod, scene=scene)
    msg = _bounded(lambda: k3.import_kitti360pose(src, tmp_path / "out"), seconds=20)
    assert "poses" in msg and "memo reference" in msg


def test_unshared_long_hint_list_is_refused_before_converting(tmp_path, mods):
    mod = mods[MODULES[1]]
    scene = make_scene(TRAIN)
    cells, poses = to_pickled(scene, mod)
    poses[1].descriptions = [poses[0].descriptions[0]] * 5000  # within budget, still wrong
    src = _import_error(tmp_path, poses=poses, mod=mod, scene=scene)
    t0 = time.time()
    with pytest.raises(store.DataError) as e:
        k3.import_kitti360pose(src, tmp_path / "out")
    assert time.time() - t0 < 10
    assert (e.value.record, e.value.field) == ("pose 1", "descriptions")
    assert "expected 6 hints, got 5000" in one_line_error(e)


@pytest.mark.parametrize("data, expect", [
    (b"\x80\x04]\x94h\x00a.", "after a memo reference"),  # a list appended to itself
    (b"\x80\x04}\x94(K\x01K\x02\x86\x94K\x03u.", "key of type tuple"),  # tuple keys: collisions
    (b"\x80\x04\x8f\x94(G?\xf0\x00\x00\x00\x00\x00\x00\x90.", "key of type float"),
    (b"\x80\x04]\x94h\x00\x85\x94.", None),  # fine: a tuple holding a list
])
def test_structure_rules(data, expect):
    if expect is None:
        assert unpickle.restricted_loads(data) == ([],)
        return
    with pytest.raises(store.DataError, match=expect) as e:
        unpickle.restricted_loads(data)
    one_line_error(e)


def test_inert_containers_still_round_trip():
    for protocol in range(6):
        obj = [{1, "a"}, frozenset({2}), bytearray(b"xy"), {"k": [1.5]}, np.arange(3.0)]
        back = unpickle.restricted_loads(pickle.dumps(obj, protocol=protocol))
        assert back[:4] == obj[:4] and np.array_equal(back[4], obj[4])


@pytest.mark.parametrize("protocol", range(6))
def test_real_shaped_pickles_stay_far_below_the_budget(tmp_path, mods, monkeypatch, protocol):
    """Faithful pickles pass even with a quarter of the expansion budget and no slack."""
    from scene_factory import make_city_scene
    monkeypatch.setattr(unpickle, "MAX_EXPANSION", 2)
    monkeypatch.setattr(unpickle, "EXPANSION_SLACK_BYTES", 0)
    scene = make_city_scene(TRAIN, n_poses=20)
    src = write_src(tmp_path / "src", [scene], mods[MODULES[0]], protocol=protocol)
    k3.import_kitti360pose(src, tmp_path / "out")
    assert len(store.load_dataset(tmp_path / "out").scenes[TRAIN]["pose"]) == 20


def test_memory_error_is_a_one_line_data_error(tmp_path, mods, monkeypatch):
    src = write_src(tmp_path / "src", [make_scene(TRAIN)], mods[MODULES[1]])

    def oom(*a, **k):
        raise MemoryError

    with monkeypatch.context() as m:
        m.setattr(unpickle.RestrictedUnpickler, "dispatch",
                  {**unpickle.RestrictedUnpickler.dispatch, pickle.BUILD[0]: oom})
        with pytest.raises(store.DataError, match="out of memory while reading") as e:
            k3.import_kitti360pose(src, tmp_path / "out")
        assert one_line_error(e).startswith(str(src / "cells"))
    with monkeypatch.context() as m:
        m.setattr(k3, "convert_cell", oom)
        with pytest.raises(store.DataError, match="out of memory while converting") as e:
            k3.import_kitti360pose(src, tmp_path / "out")
        one_line_error(e)
    assert not (tmp_path / "out").exists()


# ============================================================================ 3. categoricals

def _rewrite(root, scene, field, change):
    """Change one stored array and fix its manifest entry, as a careless edit would."""
    path = root / "scenes" / scene / f"{field}.npy"
    arr = np.array(np.load(path))
    arr = change(arr)
    np.save(path, arr, allow_pickle=False)
    mf = root / "manifest.json"
    m = json.loads(mf.read_text())
    m["scenes"][scene]["files"][field] = {"sha256": sha256_file(path),
                                          "bytes": path.stat().st_size}
    mf.write_text(json.dumps(m))


def _set(index, value):
    def change(a):
        a[index] = value
        return a
    return change


@pytest.mark.parametrize("field, change, reported, text", [
    ("hint_color", _set((0, 1), len(sm.COLOR_WORDS)), "object_color_text", "hint colour"),
    ("hint_color", _set((1, 0), 99), "object_color_text", "hint colour"),
    ("hint_color", _set((1, 0), -1), "object_color_text", "hint colour"),
    ("hint_direction", _set((2, 3), len(sm.DIRECTIONS)), "direction", "hint direction"),
    ("hint_label", _set((0, 0), len(sm.CLASSES)), "object_label", "class list"),
    ("obj_label", _set(3, len(sm.CLASSES)), "obj_label", "class list"),
    ("obj_label", _set(3, -2), "obj_label", "class list"),
    ("pose_cell", _set(1, 3), "cell_id", "does not exist"),
    ("hint_object_id", _set((0, 0), 99), "object_id", "not an object of the best cell"),
    ("hint_object_id", _set((0, 1), 2), "object_id", "unmatched hint"),
    ("obj_id", _set(1, 0), "obj_id", "duplicate object id"),
    ("obj_id", _set(1, -5), "obj_id", "negative object id"),
    ("hint_matched", lambda a: (a.view(np.uint8).__setitem__((0, 0), 2), a)[1], "is_matched",
     "not a boolean"),
    ("cell_neighbors", _set((0, 0), 3), "cell_neighbors", "out of range"),
])
def test_every_categorical_column_is_range_checked_at_load(dataset, field, change, reported,
                                                           text, capsys):
    _rewrite(dataset, TRAIN, field, change)
    with pytest.raises(store.DataError) as e:
        store.load_dataset(dataset)
    msg = one_line_error(e)
    assert e.value.field == reported and text in msg
    assert str(dataset / "scenes" / TRAIN) in msg
    assert "--skip-invalid" not in msg  # loading has no such flag
    assert cli.main(["data-stats", str(dataset)]) == 2  # never an under-count
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and reported in err


def test_stats_refuses_values_outside_the_vocabulary(dataset):
    ds = store.load_dataset(dataset)
    a = dict(ds.scenes[TRAIN])
    a["hint_color"] = np.full_like(a["hint_color"], len(sm.COLOR_WORDS))
    ds.scenes[TRAIN] = a  # bypassing load validation, as a bug elsewhere might
    with pytest.raises(store.DataError, match="hint_color.*would not be counted") as e:
        stats.dataset_stats(ds)
    one_line_error(e)


@pytest.mark.parametrize("mutate, field, text", [
    (lambda c, p: setattr(c[0].objects[0], "id", 1 << 31), "objects[0].id", "outside"),
    (lambda c, p: setattr(c[0].objects[0], "instance_id", 1 << 70), "objects[0].instance_id",
     "outside"),
    (lambda c, p: setattr(p[0].descriptions[0], "object_id", 1 << 40),
     "descriptions[0].object_id", "outside"),
    (lambda c, p: setattr(p[0].descriptions[1], "object_color_text", "grey"),
     "object_color_text", "hint colour"),
    (lambda c, p: setattr(p[0].descriptions[1], "direction", "up"), "direction",
     "hint direction"),
    (lambda c, p: setattr(p[0].descriptions[0], "object_id", 57), "object_id",
     "not an object of the best cell"),
    (lambda c, p: setattr(c[0], "id", "0000_00000\x00"), "id", "NUL"),
    (lambda c, p: setattr(c[0], "cell_size", 10 ** 400), "cell_size", "too large"),
    (lambda c, p: setattr(c[0].objects[0], "xyz", [[1, 2, 10 ** 30]] * 3), "objects[0].xyz",
     "expected numbers"),
])
def test_import_checks_full_ranges(tmp_path, mods, mutate, field, text):
    cells, poses = to_pickled(make_scene(TRAIN), mods[MODULES[0]])
    mutate(cells, poses)
    src = _import_error(tmp_path, cells=cells, poses=poses, mod=mods[MODULES[0]])
    with pytest.raises(store.DataError) as e:
        k3.import_kitti360pose(src, tmp_path / "out")
    msg = one_line_error(e)
    assert e.value.field == field and text in msg
    assert "--skip-invalid" in msg  # the importer has that flag


def test_store_never_wraps_or_cuts_values():
    scene = make_scene()
    scene.cells[0].objects[0].id = 1 << 31
    with pytest.raises(store.DataError, match="'obj_id'.*range of int32") as e:
        store.scene_to_arrays(scene)
    one_line_error(e)
    scene = make_scene()
    scene.poses[0].described_by = "x" * 17
    with pytest.raises(store.DataError, match="'pose_described_by'.*longer than 16"):
        store.scene_to_arrays(scene)


def test_large_instance_ids_survive_exactly(tmp_path, mods):
    scene = make_scene(TRAIN)
    big = (1 << 60) + 1  # not representable in float64
    scene.poses[0].hints[0].object_instance_id = big
    root = write_scenes(tmp_path / "ds", [scene])
    assert int(store.load_dataset(root).scenes[TRAIN]["hint_instance_id"][0, 0]) == big


# ============================================================================ 4. manifest

def _edit(root, fn):
    mf = root / "manifest.json"
    m = json.loads(mf.read_text())
    m = fn(m) or m
    mf.write_text(json.dumps(m))


def _del(*path):
    def fn(m):
        d = m
        for k in path[:-1]:
            d = d[k]
        del d[path[-1]]
    return fn


def _put(value, *path):
    def fn(m):
        if not path:
            return value
        d = m
        for k in path[:-1]:
            d = d[k]
        d[path[-1]] = value
    return fn


def _move_scene(m):  # a coordinated edit: the train scene moved to val in both places
    m["splits"]["train"].remove(TRAIN)
    m["splits"]["val"].append(TRAIN)
    m["scenes"][TRAIN]["split"] = "val"


def _rename_scene(new):
    def fn(m):
        m["scenes"][new] = m["scenes"].pop(TRAIN)
        m["splits"]["train"] = [new if s == TRAIN else s for s in m["splits"]["train"]]
    return fn


@pytest.mark.parametrize("edit, field, text", [
    (_del("scenes"), "scenes", "missing"),
    (_del("splits"), "splits", "missing"),
    (_del("scenes", TRAIN, "split"), f"scenes.{TRAIN}.split", "missing"),
    (_del("scenes", TRAIN, "files"), f"scenes.{TRAIN}.files", "missing"),
    (_put([], "scenes"), "scenes", "expected an object"),
    (_put([1, 2]), "(top level)", "expected an object, got a list"),
    (_put("1", "format_version"), "format_version", 'expected the integer 1, got "1"'),
    (_put(True, "format_version"), "format_version", "expected the integer 1"),
    (_put(2, "format_version"), "format_version", "version 2 is not supported"),
    (_put(None, "format"), "format", "expected 'mambaplace-dataset'"),
    (_del("scenes", TEST), "splits.test", "not in 'scenes'"),
    (_put("dev", "scenes", TRAIN, "split"), f"scenes.{TRAIN}.split", "unknown split"),
    (_put([TRAIN, "2013_05_28_drive_0005_sync"], "splits", "train"), "splits.train",
     "not in 'scenes'"),
    (_put([], "splits", "train"), "splits.train", "is not listed"),
    (_put([TEST], "splits", "val"), "splits.test", "listed twice"),
    (_put([], "splits", "dev"), "splits.dev", "unknown split"),
    (_move_scene, f"scenes.{TRAIN}.split", "belongs to 'train'"),
    (_rename_scene("../ds2"), "scenes.../ds2", "plain folder name"),
    (_rename_scene("2013_05_28_drive_0001_sync"), "scenes.2013_05_28_drive_0001_sync",
     "split table"),
    (_del("scenes", TRAIN, "files", "obj_xyz"), f"scenes.{TRAIN}.files.obj_xyz", "missing"),
    (_put({"sha256": "0" * 64, "bytes": 1}, "scenes", TRAIN, "files", "x"),
     f"scenes.{TRAIN}.files.x", "unknown field"),
    (_put("xyz", "scenes", TRAIN, "files", "obj_xyz", "sha256"),
     f"scenes.{TRAIN}.files.obj_xyz.sha256", "hex"),
    (_put("12", "scenes", TRAIN, "files", "obj_xyz", "bytes"),
     f"scenes.{TRAIN}.files.obj_xyz.bytes", "integer"),
    (_put(1, "scenes", TRAIN, "extra"), f"scenes.{TRAIN}.extra", "unknown key"),
    (_put(4, "scenes", TRAIN, "counts", "cells"), f"scenes.{TRAIN}.counts.cells",
     "the arrays hold 3"),
    (_put(False, "scenes", TRAIN, "has_neighbors"), f"scenes.{TRAIN}.has_neighbors",
     "arrays say true"),
    (_put("yes", "scenes", TRAIN, "has_neighbors"), f"scenes.{TRAIN}.has_neighbors",
     "true or false"),
])
def test_manifest_schema(dataset, edit, field, text, capsys):
    _edit(dataset, edit)
    with pytest.raises(store.DataError) as e:
        store.load_dataset(dataset)
    msg = one_line_error(e)
    assert e.value.field == field, msg
    assert text in msg, msg
    assert cli.main(["data-stats", str(dataset)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and field in err


def test_a_scene_dropped_from_the_manifest_is_an_error(dataset):
    _edit(dataset, _del("scenes", TRAIN))
    _edit(dataset, _put([], "splits", "train"))  # consistent, yet the folder is still there
    with pytest.raises(store.DataError, match=f"scenes/{TRAIN}: dataset: field 'scenes': a scene "
                                              "folder that the manifest does not list") as e:
        store.load_dataset(dataset)
    one_line_error(e)


def test_scene_names_cannot_reach_outside_the_dataset(tmp_path, dataset):
    (dataset / "scenes" / TRAIN).rename(tmp_path / "elsewhere")  # readable arrays, outside
    _edit(dataset, _rename_scene("../../elsewhere"))
    with pytest.raises(store.DataError, match="plain folder name") as e:
        store.load_dataset(dataset)
    one_line_error(e)


def test_unknown_split_argument(dataset):
    with pytest.raises(UserError, match="unknown split"):
        store.load_dataset(dataset, splits=["dev"])


def test_skip_invalid_is_only_suggested_by_the_importer(tmp_path, mods):
    scene = make_scene(TRAIN)
    scene.cells[0].objects[0].label = "car"
    with pytest.raises(store.DataError) as e:  # validation for a write or load: no flag
        store.validate(store.scene_to_arrays(scene), "x")
    assert "--skip-invalid" not in str(e.value)
    cells, poses = to_pickled(scene, mods[MODULES[0]])
    src = _import_error(tmp_path, cells=cells, poses=poses, mod=mods[MODULES[0]], scene=scene)
    with pytest.raises(store.DataError, match="pass --skip-invalid"):
        k3.import_kitti360pose(src, tmp_path / "out")
