"""KITTI360Pose import: restricted unpickling, record checks, round trip, CLI (no torch).

The pickles are made here with stand-in classes registered at the original module paths, so
they carry exactly the globals the released files carry.
"""

import io
import json
import os
import pickle
import sys
import types
import warnings

import numpy as np
import pytest

from mambaplace_jax import cli
from mambaplace_jax.data import kitti360pose as k3
from mambaplace_jax.data import scene as sm
from mambaplace_jax.data import store, unpickle
from scene_factory import make_scene

TRAIN, TEST = "2013_05_28_drive_0000_sync", "2013_05_28_drive_0003_sync"
MODULES = ("datapreparation.kitti360.imports", "datapreparation.kitti360pose.imports")
CLASS_NAMES = ("Object3d", "Cell", "Pose", "DescriptionBestCell")


@pytest.fixture
def mods(monkeypatch):
    """Fake ``datapreparation.{kitti360,kitti360pose}.imports`` modules with plain classes."""
    out = {}
    pkg = types.ModuleType("datapreparation")
    pkg.__path__ = []
    monkeypatch.setitem(sys.modules, "datapreparation", pkg)
    for path in MODULES:
        sub = types.ModuleType(path.rsplit(".", 1)[0])
        sub.__path__ = []
        mod = types.ModuleType(path)
        for name in CLASS_NAMES:
            setattr(mod, name, type(name, (), {"__module__": path}))
        monkeypatch.setitem(sys.modules, sub.__name__, sub)
        monkeypatch.setitem(sys.modules, path, mod)
        out[path] = mod
    return out


def _bag(cls, **attrs):
    obj = cls.__new__(cls)
    obj.__dict__.update(attrs)
    return obj


def to_pickled(scene: sm.Scene, mod):
    """A scene-model Scene as the released pickles hold it: (cells list, poses list).

    Mixes numpy scalars and Python values the way the preparation code produces them.
    """
    short = scene.short_name
    cells = [_bag(mod.Cell, scene_name=short, id=c.id, cell_size=np.float64(c.cell_size),
                  bbox_w=c.bbox_w, objects=[
                      _bag(mod.Object3d, id=o.id, instance_id=np.int64(o.instance_id), xyz=o.xyz,
                           rgb=o.rgb, label=o.label, closest_point=None)  # extra attr: ignored
                      for o in c.objects]) for c in scene.cells]
    poses = []
    for p in scene.poses:
        descr = []
        for h in p.hints:
            d = dict(object_instance_id=h.object_instance_id, object_label=h.object_label,
                     object_color_rgb=h.object_color_rgb, object_color_text=h.object_color_text,
                     direction=h.direction, offset_center=h.offset_center,
                     offset_closest=h.offset_closest, closest_point=h.closest_point,
                     is_matched=np.bool_(h.is_matched))
            if h.is_matched:
                d.update(object_id=h.object_id, best_offset_center=h.best_offset_center,
                         best_offset_closest=h.best_offset_closest)
            descr.append(_bag(mod.DescriptionBestCell, **d))
        poses.append(_bag(mod.Pose, pose=p.pose, pose_w=p.pose_w, cell_id=p.cell_id,
                          scene_name=short, descriptions=descr, described_by=p.described_by))
    return cells, poses


def _numpy1_module(monkeypatch, name, funcs):
    mod = types.ModuleType(name)
    for f in funcs:
        fn = (lambda *a: None)
        fn.__module__, fn.__name__, fn.__qualname__ = name, f, f
        setattr(mod, f, fn)
    monkeypatch.setitem(sys.modules, name, mod)
    return mod


def dumps(obj, protocol: int, numpy_major: int, monkeypatch) -> bytes:
    """Pickle ``obj``; with numpy_major=1 numpy globals are written as ``numpy.core.*`` (1.x)."""
    if numpy_major == 2:
        data = pickle.dumps(obj, protocol=protocol)
        assert b"numpy._core" in data or protocol == 5 and b"numpy" in data
        return data
    with monkeypatch.context() as m:
        np1 = {"_reconstruct": _numpy1_module(m, "numpy.core.multiarray",
                                              ["_reconstruct", "scalar"]),
               "_frombuffer": _numpy1_module(m, "numpy.core.numeric", ["_frombuffer"])}
        np1["scalar"] = np1["_reconstruct"]

        class Numpy1Pickler(pickle.Pickler):
            def reducer_override(self, o):
                if isinstance(o, (np.ndarray, np.generic)):
                    rv = o.__reduce_ex__(protocol)
                    name = rv[0].__name__
                    return (getattr(np1[name], name),) + tuple(rv[1:])
                return NotImplemented

        buf = io.BytesIO()
        Numpy1Pickler(buf, protocol=protocol).dump(obj)
    data = buf.getvalue()
    assert b"numpy.core" in data and b"numpy._core" not in data
    return data


def write_src(root, scenes, mod, protocol=4, numpy_major=2, monkeypatch=None, directions=None):
    for d in ("cells", "poses", "direction"):
        (root / d).mkdir(parents=True, exist_ok=True)
    for s in scenes:
        cells, poses = to_pickled(s, mod)
        if monkeypatch is None:
            (root / "cells" / f"{s.name}.pkl").write_bytes(pickle.dumps(cells, protocol=protocol))
            (root / "poses" / f"{s.name}.pkl").write_bytes(pickle.dumps(poses, protocol=protocol))
        else:
            (root / "cells" / f"{s.name}.pkl").write_bytes(dumps(cells, protocol, numpy_major,
                                                                 monkeypatch))
            (root / "poses" / f"{s.name}.pkl").write_bytes(dumps(poses, protocol, numpy_major,
                                                                 monkeypatch))
        if directions is not False and s.neighbors:
            (root / "direction" / f"{s.name}.json").write_text(json.dumps(s.neighbors))
    return root


def globals_of(data: bytes) -> set:
    """Every global a (trusted, test-made) pickle names, as ``module.name`` as written."""
    found = set()

    class Recorder(pickle.Unpickler):
        def find_class(self, module, name):
            found.add(f"{module}.{name}")
            return super().find_class(module, name)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # numpy.core under numpy 2
        Recorder(io.BytesIO(data)).load()
    return found


def assert_same_scene(ds: store.Dataset, scene: sm.Scene):
    a = ds.scenes[scene.name]
    assert len(a["cell_id"]) == len(scene.cells) and len(a["pose"]) == len(scene.poses)
    for c, cell in enumerate(scene.cells):
        back = store.cell_from_arrays(a, scene.name, c)
        assert (back.id, back.scene_name, back.cell_size) == (cell.id, cell.scene_name,
                                                              cell.cell_size)
        np.testing.assert_array_equal(back.bbox_w, cell.bbox_w)
        assert len(back.objects) == len(cell.objects)
        for o1, o2 in zip(cell.objects, back.objects):
            assert (o1.id, o1.instance_id, o1.label) == (o2.id, o2.instance_id, o2.label)
            np.testing.assert_array_equal(o2.xyz, o1.xyz.astype(np.float32))  # stored as fp32
            np.testing.assert_array_equal(o2.rgb, o1.rgb)
    for q, pose in enumerate(scene.poses):
        back = store.pose_from_arrays(a, scene.name, q)
        assert (back.cell_id, back.described_by) == (pose.cell_id, pose.described_by)
        np.testing.assert_array_equal(back.pose, pose.pose)
        np.testing.assert_array_equal(back.pose_w, pose.pose_w)
        for h1, h2 in zip(pose.hints, back.hints):
            assert (h1.object_instance_id, h1.object_label, h1.object_color_text, h1.direction,
                    h1.is_matched, h1.object_id) == (h2.object_instance_id, h2.object_label,
                                                     h2.object_color_text, h2.direction,
                                                     h2.is_matched, h2.object_id)
            np.testing.assert_array_equal(h2.object_color_rgb,
                                          h1.object_color_rgb.astype(np.float32))
            for f in ("offset_center", "offset_closest", "closest_point", "best_offset_center",
                      "best_offset_closest"):
                v1, v2 = getattr(h1, f), getattr(h2, f)
                assert (v1 is None) == (v2 is None), f
                if v1 is not None:
                    np.testing.assert_array_equal(v2, v1)


# ----------------------------------------------------------------------------- round trip

@pytest.mark.parametrize("numpy_major", [1, 2])
@pytest.mark.parametrize("module", MODULES)
@pytest.mark.parametrize("protocol", [0, 1, 2, 3, 4, 5])
def test_round_trip_every_protocol_module_path_and_numpy(tmp_path, mods, monkeypatch, protocol,
                                                         module, numpy_major):
    scenes = [make_scene(TRAIN, n_cells=3, n_poses=4, seed=1), make_scene(TEST, seed=2)]
    src = write_src(tmp_path / "src", scenes, mods[module], protocol, numpy_major, monkeypatch)
    data = (src / "poses" / f"{TRAIN}.pkl").read_bytes()
    assert data[0] != 0x80 if protocol < 2 else data[1] == protocol
    seen = globals_of(data)
    assert f"{module}.Pose" in seen and f"{module}.DescriptionBestCell" in seen
    core = "numpy.core" if numpy_major == 1 else "numpy._core"
    assert any(g.startswith(core) for g in seen), seen

    report = k3.import_kitti360pose(src, tmp_path / "out")
    ds = store.load_dataset(report.out)
    assert ds.split_scenes("train") == [TRAIN] and ds.split_scenes("test") == [TEST]
    assert ds.manifest["source"] == "kitti360pose"
    for s in scenes:
        assert_same_scene(ds, s)
    east = sm.NEIGHBOR_DIRECTIONS.index("east")
    nb = ds.scenes[TRAIN]["cell_neighbors"]
    assert nb[0, east] == 1 and (np.delete(nb[0], east) == -1).all() and (nb[1:] == -1).all()
    assert report.totals()["dropped_cells"] == report.totals()["filled_best_offsets"] == 0


def test_allow_list_covers_exactly_what_the_pickler_writes(mods):
    """Every global that pickling a dataset emits (any protocol) is allowed; os-level ones never."""
    cells, poses = to_pickled(make_scene(n_poses=2), mods[MODULES[1]])
    emitted = set()
    for protocol in range(6):
        emitted |= globals_of(pickle.dumps([cells, poses, {1}, bytearray(b"x")], protocol=protocol))
    for g in emitted:
        assert unpickle.python3_name(*g.rsplit(".", 1)) in unpickle.ALLOWED, g
    assert ("builtins", "eval") not in unpickle.ALLOWED and ("os", "system") not in unpickle.ALLOWED


def test_missing_described_by_and_best_offsets_are_lenient(tmp_path, mods):
    scene = make_scene(TRAIN, n_poses=3)
    cells, poses = to_pickled(scene, mods[MODULES[0]])
    del poses[0].__dict__["described_by"]
    poses[1].described_by = None
    matched = [d for d in poses[2].descriptions if d.is_matched]
    for d in matched:
        del d.__dict__["best_offset_center"], d.__dict__["best_offset_closest"]
    src = tmp_path / "src"
    for d in ("cells", "poses"):
        (src / d).mkdir(parents=True)
    (src / "cells" / f"{TRAIN}.pkl").write_bytes(pickle.dumps(cells))
    (src / "poses" / f"{TRAIN}.pkl").write_bytes(pickle.dumps(poses))
    report = k3.import_kitti360pose(src, tmp_path / "out")
    assert report.totals()["filled_best_offsets"] == len(matched) > 0
    ds = store.load_dataset(tmp_path / "out")
    a = ds.scenes[TRAIN]
    assert list(a["pose_described_by"]) == ["unknown", "unknown", "closest"]
    k = [i for i, h in enumerate(scene.poses[2].hints) if h.is_matched]
    np.testing.assert_array_equal(a["hint_best_offset_center"][2, k],
                                  a["hint_offset_center"][2, k])
    assert not (a["cell_neighbors"] >= 0).any()  # no direction/ folder: no neighbours


# ----------------------------------------------------------------------------- refusals

def _marker_cmd(marker):
    return f"open({str(marker)!r}, 'w').close()"


def _evil_pickles(marker):
    """Pickles that would create ``marker`` if anything in them ran, with the global they name."""
    class Reduce:
        def __init__(self, fn, *args):
            self.fn, self.args = fn, args

        def __reduce__(self):
            return self.fn, self.args

    import subprocess
    touch = ["touch", str(marker)]
    return [
        (b"cos\nsystem\n(S'touch " + str(marker).encode() + b"'\ntR.", "os.system"),
        (pickle.dumps(Reduce(os.system, f"touch {marker}"), protocol=4),
         f"{os.system.__module__}.system"),
        (pickle.dumps(Reduce(eval, _marker_cmd(marker)), protocol=0), "builtins.eval"),
        (pickle.dumps(Reduce(eval, _marker_cmd(marker)), protocol=5), "builtins.eval"),
        (pickle.dumps(Reduce(subprocess.Popen, touch), protocol=2), "subprocess.Popen"),
        (pickle.dumps(Reduce(exec, _marker_cmd(marker)), protocol=3), "builtins.exec"),
        (pickle.dumps(Reduce(getattr, "s", "upper"), protocol=4), "builtins.getattr"),
        (pickle.dumps(Reduce(__import__, "os"), protocol=1), "builtins.__import__"),
    ]


def test_malicious_globals_are_refused_and_never_run(tmp_path):
    marker = tmp_path / "pwned"
    for data, name in _evil_pickles(marker):
        with pytest.raises(unpickle.UnsafePickleError) as e:
            unpickle.restricted_loads(data, name="evil.pkl")
        assert name in str(e.value) and "evil.pkl" in str(e.value)
        assert e.value.global_name == name
        assert not marker.exists()


def test_refused_module_is_never_imported(tmp_path, monkeypatch):
    marker = tmp_path / "imported"
    (tmp_path / "evilmod_k3.py").write_text(f"open({str(marker)!r}, 'w').close()\nx = 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(unpickle.UnsafePickleError, match="evilmod_k3.x"):
        unpickle.restricted_loads(b"\x80\x04\x8c\x0aevilmod_k3\x8c\x01x\x93.", name="f.pkl")
    assert not marker.exists() and "evilmod_k3" not in sys.modules


def test_reconstruction_helpers_refuse_other_uses(mods):
    cell_cls = mods[MODULES[1]].Cell
    # copyreg._reconstructor with base ``set`` (would call set.__init__ on our object)
    bad = (b"ccopy_reg\n_reconstructor\n(cdatapreparation.kitti360pose.imports\nCell\n"
           b"c__builtin__\nset\n(lp0\ntR.")
    with pytest.raises(store.DataError, match="only dataset classes on object"):
        unpickle.restricted_loads(bad, name="x.pkl")
    # _codecs.encode with a codec other than latin-1
    bad = b"c_codecs\nencode\n(Vabc\nVrot13\ntR."
    with pytest.raises(store.DataError, match="latin-1"):
        unpickle.restricted_loads(bad, name="x.pkl")
    # _reconstruct of a non-ndarray class
    bad = (b"cnumpy._core.multiarray\n_reconstruct\n(cdatapreparation.kitti360pose.imports\nCell\n"
           b"(I0\ntS'b'\ntR.")
    with pytest.raises(store.DataError, match="only numpy.ndarray"):
        unpickle.restricted_loads(bad, name="x.pkl")
    # numpy.ndarray is only a marker for _reconstruct, never called (e.g. to allocate)
    with pytest.raises(store.DataError, match="not callable"):
        unpickle.restricted_loads(b"cnumpy\nndarray\n((I1000\ntI1\ntR.", name="x.pkl")
    # the test's real class is pickled, yet what comes back is always the stand-in
    for protocol in (0, 2, 5):
        back = unpickle.restricted_loads(pickle.dumps(_bag(cell_cls, id="0000_00000"), protocol=protocol))
        assert type(back) is unpickle.Cell and vars(back) == {"id": "0000_00000"}


def test_malicious_scene_file_is_refused_and_nothing_written(tmp_path, mods):
    marker = tmp_path / "pwned"
    src = write_src(tmp_path / "src", [make_scene(TRAIN)], mods[MODULES[1]])
    f = src / "cells" / f"{TRAIN}.pkl"
    cells = pickle.loads(f.read_bytes())  # the test's own classes: trusted here
    cells[0].objects[0].label = _EvilHolder(str(marker))  # a payload deep in a valid file
    f.write_bytes(pickle.dumps(cells, protocol=4))
    with pytest.raises(unpickle.UnsafePickleError,
                       match=r"cells/.*\.pkl: refused global 'subprocess.Popen'"):
        k3.import_kitti360pose(src, tmp_path / "out")
    assert not marker.exists() and not (tmp_path / "out").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["src"]  # no temp dir left either


class _EvilHolder:
    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        import subprocess
        return subprocess.Popen, (["touch", self.path],)


@pytest.mark.parametrize("damage", ["truncated", "corrupt", "empty", "not-a-list"])
def test_truncated_and_corrupt_pickles_name_the_file(tmp_path, mods, damage):
    src = write_src(tmp_path / "src", [make_scene(TRAIN), make_scene(TEST)], mods[MODULES[1]])
    f = src / "poses" / f"{TEST}.pkl"
    data = f.read_bytes()
    f.write_bytes({"truncated": data[: len(data) // 2],
                   "corrupt": data[:40] + b"\xff\xfe\x00garbage" + data[60:],
                   "empty": b"",
                   "not-a-list": pickle.dumps({"a": 1})}[damage])
    with pytest.raises(store.DataError) as e:
        k3.import_kitti360pose(src, tmp_path / "out")
    msg = str(e.value)
    assert msg.startswith(f"{f}: ")
    assert {"truncated": "truncated", "corrupt": "cannot read the pickle", "empty": "truncated",
            "not-a-list": "expected a list of Pose records, got dict"}[damage] in msg[len(str(f)):]
    assert not (tmp_path / "out").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["src"]


# ----------------------------------------------------------------------------- record checks

def _bad_source(tmp_path, mods):
    """A train scene with one bad cell, two bad poses and a bad neighbour link; returns src."""
    scene = make_scene(TRAIN, n_cells=3, n_poses=7, seed=3)
    cells, poses = to_pickled(scene, mods[MODULES[1]])
    cells[1].objects[2].xyz = cells[1].objects[2].xyz[:, :2]  # conversion: wrong shape
    del poses[3].descriptions[1].__dict__["direction"]  # conversion: missing attribute
    poses[5].descriptions[0].object_label = "car"  # array level: unknown class
    src = tmp_path / "src"
    for d in ("cells", "poses", "direction"):
        (src / d).mkdir(parents=True)
    (src / "cells" / f"{TRAIN}.pkl").write_bytes(pickle.dumps(cells))
    (src / "poses" / f"{TRAIN}.pkl").write_bytes(pickle.dumps(poses))
    nb = {c.id: {d: None for d in sm.NEIGHBOR_DIRECTIONS} for c in scene.cells}
    nb[scene.cells[0].id]["east"] = scene.cells[2].id
    nb[scene.cells[2].id]["north"] = "0000_99999"
    (src / "direction" / f"{TRAIN}.json").write_text(json.dumps(nb))
    return src, scene


def test_errors_name_file_record_and_field(tmp_path, mods):
    src, scene = _bad_source(tmp_path, mods)
    cells_f, poses_f = src / "cells" / f"{TRAIN}.pkl", src / "poses" / f"{TRAIN}.pkl"
    with pytest.raises(store.DataError) as e:
        k3.import_kitti360pose(src, tmp_path / "out")
    assert str(e.value).startswith(f"{cells_f}: cell 0000_00001: field 'objects[2].xyz': "
                                   "expected shape (N, 3), got")
    assert (e.value.file, e.value.record, e.value.field) == (str(cells_f), "cell 0000_00001",
                                                             "objects[2].xyz")
    # fix the cell: next comes the pose with a missing attribute
    cells = pickle.loads(cells_f.read_bytes())
    cells[1].objects[2].xyz = np.zeros((4, 3))
    cells[1].objects[2].rgb = np.zeros((4, 3), np.float32)
    cells_f.write_bytes(pickle.dumps(cells))
    with pytest.raises(store.DataError, match=rf"^{poses_f}: pose 3: field "
                                              r"'descriptions\[1\].direction': missing attribute"):
        k3.import_kitti360pose(src, tmp_path / "out")
    poses = pickle.loads(poses_f.read_bytes())
    poses[3].descriptions[1].direction = "north"
    poses_f.write_bytes(pickle.dumps(poses))
    dfile = src / "direction" / f"{TRAIN}.json"
    with pytest.raises(store.DataError, match=rf"^{dfile}: cell 0000_00002: field 'north': "
                                              r"neighbour '0000_99999' is not a cell"):
        k3.import_kitti360pose(src, tmp_path / "out")
    nb = json.loads(dfile.read_text())
    nb["0000_00002"]["north"] = None
    dfile.write_text(json.dumps(nb))
    with pytest.raises(store.DataError, match=rf"^{poses_f}: pose 5: field 'object_label': hint "
                                              r"label not in the class list"):
        k3.import_kitti360pose(src, tmp_path / "out")
    poses[5].descriptions[0].object_label = "pole"
    poses_f.write_bytes(pickle.dumps(poses))
    k3.import_kitti360pose(src, tmp_path / "ok")  # all fixed: imports
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("mutate, field", [
    (lambda c, p: setattr(c[0], "bbox_w", np.zeros(5)), "bbox_w"),
    (lambda c, p: setattr(c[0].objects[0], "rgb", c[0].objects[0].rgb[:-1]), "objects[0].rgb"),
    (lambda c, p: setattr(c[0].objects[1], "label", 3), "objects[1].label"),
    (lambda c, p: setattr(c[0].objects[1], "id", 1.0), "objects[1].id"),
    (lambda c, p: setattr(c[0], "objects", None), "objects"),
    (lambda c, p: setattr(c[0], "scene_name", "0003"), "scene_name"),
    (lambda c, p: c[0].objects.__setitem__(0, p[0]), "objects[0]"),
    (lambda c, p: setattr(p[0], "pose", np.zeros((3, 1))), "pose"),
    (lambda c, p: setattr(p[0].descriptions[0], "is_matched", 1), "descriptions[0].is_matched"),
    (lambda c, p: setattr(p[0].descriptions[0], "offset_center", "x"),
     "descriptions[0].offset_center"),
    (lambda c, p: p[0].descriptions.pop(), "descriptions"),
    (lambda c, p: setattr(p[0], "cell_id", "0000_00042"), "cell_id"),
    (lambda c, p: setattr(p[0], "described_by", "x" * 17), "described_by"),
    (lambda c, p: setattr(c[0], "id", "0000_" + "9" * 28), "id"),
])
def test_conversion_checks(tmp_path, mods, mutate, field):
    cells, poses = to_pickled(make_scene(TRAIN), mods[MODULES[0]])
    mutate(cells, poses)
    src = tmp_path / "src"
    for d in ("cells", "poses"):
        (src / d).mkdir(parents=True)
    (src / "cells" / f"{TRAIN}.pkl").write_bytes(pickle.dumps(cells))
    (src / "poses" / f"{TRAIN}.pkl").write_bytes(pickle.dumps(poses))
    with pytest.raises(store.DataError) as e:
        k3.import_kitti360pose(src, tmp_path / "out")
    assert e.value.field == field, str(e.value)
    assert e.value.record in (f"cell {cells[0].id}", "pose 0"), str(e.value)


def test_empty_object_is_a_record_error(tmp_path, mods):
    """An object without points (here the very last one) is named, not a crash."""
    cells, poses = to_pickled(make_scene(TRAIN), mods[MODULES[0]])
    last = cells[-1].objects[-1]
    last.xyz, last.rgb = np.zeros((0, 3)), np.zeros((0, 3), np.float32)
    src = tmp_path / "src"
    for d in ("cells", "poses"):
        (src / d).mkdir(parents=True)
    (src / "cells" / f"{TRAIN}.pkl").write_bytes(pickle.dumps(cells))
    (src / "poses" / f"{TRAIN}.pkl").write_bytes(pickle.dumps(poses))
    with pytest.raises(store.DataError, match=r"cells/.*: cell 0000_00001 object 6: field "
                                              r"'obj_xyz': empty object"):
        k3.import_kitti360pose(src, tmp_path / "out")
    report = k3.import_kitti360pose(src, tmp_path / "out", skip_invalid=True)
    assert (report.totals()["dropped_cells"], report.totals()["dropped_poses"]) == (1, 1)


def test_skip_invalid_drops_and_counts(tmp_path, mods):
    src, scene = _bad_source(tmp_path, mods)
    report = k3.import_kitti360pose(src, tmp_path / "out", skip_invalid=True)
    # cell 1 (bad xyz) goes with its poses 1 and 4; poses 3 and 5 are bad themselves
    t = report.totals()
    assert (t["dropped_cells"], t["dropped_poses"], t["dropped_neighbor_links"]) == (1, 4, 1)
    ds = store.load_dataset(report.out)
    a = ds.scenes[TRAIN]
    assert list(a["cell_id"]) == ["0000_00000", "0000_00002"]
    kept = [scene.poses[q] for q in (0, 2, 6)]
    assert [str(a["cell_id"][c]) for c in a["pose_cell"]] == [p.cell_id for p in kept]
    np.testing.assert_array_equal(a["pose_w"], np.array([p.pose_w for p in kept]))
    east = sm.NEIGHBOR_DIRECTIONS.index("east")
    assert a["cell_neighbors"][0, east] == 1 and (a["cell_neighbors"][1] == -1).all()


# ----------------------------------------------------------------------------- source layout

def test_source_layout_errors(tmp_path, mods):
    with pytest.raises(FileNotFoundError, match="cells"):
        k3.import_kitti360pose(tmp_path / "nothing", tmp_path / "out")
    src = write_src(tmp_path / "src", [make_scene(TRAIN)], mods[MODULES[0]])
    (src / "poses" / f"{TRAIN}.pkl").rename(src / "poses" / f"{TEST}.pkl")
    with pytest.raises(FileNotFoundError, match=f"{TEST}.pkl not found"):
        k3.import_kitti360pose(src, tmp_path / "out")
    (src / "poses" / f"{TEST}.pkl").rename(src / "poses" / f"{TRAIN}.pkl")
    (src / "direction" / f"{TRAIN}.json").write_text("{not json")
    with pytest.raises(store.DataError, match=rf"{TRAIN}.json: file: field 'json': corrupt JSON"):
        k3.import_kitti360pose(src, tmp_path / "out")
    (src / "direction" / f"{TRAIN}.json").unlink()
    for d in ("cells", "poses"):
        (src / d / f"{TRAIN}.pkl").rename(src / d / "2013_05_28_drive_0001_sync.pkl")
    with pytest.raises(store.DataError, match="0001_sync.pkl: file: field 'scene': .*split table"):
        k3.import_kitti360pose(src, tmp_path / "out")
    assert not (tmp_path / "out").exists()


# ----------------------------------------------------------------------------- CLI

def test_cli_end_to_end(tmp_path, mods, capsys):
    src = write_src(tmp_path / "src", [make_scene(TRAIN), make_scene(TEST, seed=4)],
                    mods[MODULES[1]], protocol=5)
    out = tmp_path / "out"
    assert cli.main(["import-kitti360pose", str(src), "--out", str(out)]) == 0
    stdout = capsys.readouterr().out
    assert "imported 2 scenes" in stdout and "train: 1 scenes 0000" in stdout
    assert store.load_dataset(out).split_scenes("test") == [TEST]
    assert cli.main(["import-kitti360pose", str(src), "--out", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert cli.main(["import-kitti360pose", str(src), "--out", str(out), "--overwrite"]) == 0
    capsys.readouterr()

    bad, _ = _bad_source(tmp_path / "b", mods)
    assert cli.main(["import-kitti360pose", str(bad), "--out", str(tmp_path / "o2")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "cells" in err and "objects[2].xyz" in err
    assert "Traceback" not in err and not (tmp_path / "o2").exists()
    assert cli.main(["import-kitti360pose", str(bad), "--out", str(tmp_path / "o2"),
                     "--skip-invalid"]) == 0
    assert "skipped invalid records: 1 cells, 4 poses, 1 neighbour links" in capsys.readouterr().out

    f = src / "cells" / f"{TEST}.pkl"
    f.write_bytes(f.read_bytes()[:-7])
    assert cli.main(["import-kitti360pose", str(src), "--out", str(tmp_path / "o3")]) == 2
    err = capsys.readouterr().err
    assert str(f) in err and "truncated" in err and "Traceback" not in err
    assert not (tmp_path / "o3").exists()
