"""Fuzzing the dataset store and the KITTI360Pose importer with hypothesis.

A tiny dataset (and a tiny KITTI360Pose source folder) is built here; each example truncates
files, flips bytes and edits the manifest, then loads (imports). Every outcome must be either a
success or a one-line ``UserError``: never another exception. The store checksums its files, so a
successful load must also be identical to the original; the pickles carry no checksums, so a
successful import need only be a valid dataset that loads (a flipped byte inside a float is a
different, valid value).

Examples are derandomized so the default suite is stable; set MAMBAPLACE_FUZZ_EXAMPLES (and
MAMBAPLACE_FUZZ_RANDOM=1) to explore more.
"""

import json
import os
import pickle
import shutil
import sys
import tempfile
import types
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mambaplace_jax.data import kitti360pose as k3
from mambaplace_jax.data import store
from mambaplace_jax.errors import UserError
from scene_factory import make_scene, write_scenes
from test_kitti360pose import CLASS_NAMES, MODULES, to_pickled

TRAIN, TEST = "2013_05_28_drive_0000_sync", "2013_05_28_drive_0003_sync"
EXAMPLES = int(os.environ.get("MAMBAPLACE_FUZZ_EXAMPLES", "150"))
RANDOM = bool(os.environ.get("MAMBAPLACE_FUZZ_RANDOM"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize=not RANDOM,
                **({} if RANDOM else {"database": None}),
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


def _materialize(files: dict[str, bytes], root: Path) -> None:
    for rel, data in files.items():
        p = root / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(data)


def _snapshot(ds: store.Dataset) -> tuple:
    splits = tuple(tuple(ds.split_scenes(s)) for s in ("train", "val", "test"))
    arrays = {name: {k: np.array(v) for k, v in a.items()} for name, a in ds.scenes.items()}
    return splits, arrays


def _same(a: tuple, b: tuple) -> bool:
    if a[0] != b[0] or a[1].keys() != b[1].keys():
        return False
    for name in a[1]:
        x, y = a[1][name], b[1][name]
        if x.keys() != y.keys():
            return False
        for k in x:
            if x[k].dtype != y[k].dtype or x[k].shape != y[k].shape:
                return False
            nan = x[k].dtype.kind == "f"
            if not np.array_equal(x[k], y[k], equal_nan=nan):
                return False
    return True


class _Quiet(tuple):
    """A fixture value that hypothesis reports by name, not by its (huge) contents."""

    def __repr__(self) -> str:
        return "<fixture>"


def _check_error(e: BaseException) -> None:
    assert isinstance(e, UserError), f"{type(e).__name__}: {e}"
    msg = str(e)
    assert msg and "\n" not in msg, msg


# ----------------------------------------------------------------------------- mutations

def _json_paths(v, path=()):
    yield path
    if isinstance(v, dict):
        for k, x in v.items():
            yield from _json_paths(x, path + (k,))
    elif isinstance(v, list):
        for i, x in enumerate(v):
            yield from _json_paths(x, path + (i,))


JSON_VALUES = st.one_of(
    st.none(), st.booleans(), st.integers(-3, 2 ** 40), st.floats(allow_nan=False),
    st.sampled_from(["", "1", "train", "val", "test", "dev", "../x", "..", "/etc", TRAIN, TEST,
                     "2013_05_28_drive_0010_sync", "mambaplace-dataset", "0" * 64]),
    st.just([]), st.just({}), st.lists(st.sampled_from([TRAIN, TEST, "x"]), max_size=3))
KEYS = st.sampled_from([TRAIN, TEST, "../x", "split", "files", "extra"])


def _edit_manifest(manifest, path, op, value):
    """``manifest`` with one edit at ``path`` (an index into its paths, modulo their number)."""
    paths = list(_json_paths(manifest))
    path = paths[path % len(paths)]
    m = json.loads(json.dumps(manifest))
    if not path:
        return value if op == "replace" else m
    parent = m
    for k in path[:-1]:
        parent = parent[k]
    key = path[-1]
    if op == "delete":
        del parent[key]
    elif op == "replace":
        parent[key] = value
    elif op == "rename" and isinstance(parent, dict):
        parent[value if isinstance(value, str) else "extra"] = parent.pop(key)
    elif op == "duplicate" and isinstance(parent, list):
        parent.append(parent[key])
    return m


# One damage: (kind, file index, position, value); small, so hypothesis reports stay readable.
DAMAGE = st.lists(st.tuples(st.sampled_from(["truncate", "flip", "manifest"]),
                            st.integers(0, 10 ** 6), st.integers(0, 10 ** 6),
                            st.one_of(st.integers(1, 255), KEYS, JSON_VALUES),
                            st.sampled_from(["delete", "replace", "rename", "duplicate"])),
                  min_size=1, max_size=3)


def _damage(files: dict[str, bytes], ops, manifest_name=None) -> dict[str, bytes]:
    out = dict(files)
    names = sorted(out)
    for kind, which, pos, value, op in ops:
        if kind == "manifest" and manifest_name:
            try:
                m = json.loads(out[manifest_name])
            except ValueError:
                continue
            out[manifest_name] = json.dumps(_edit_manifest(m, which, op, value)).encode()
            continue
        name = names[which % len(names)]
        data = out[name]
        if kind == "truncate" or not data:
            out[name] = data[: pos % max(len(data), 1)]
        else:
            i = pos % len(data)
            x = value if isinstance(value, int) and not isinstance(value, bool) and \
                1 <= value <= 255 else 0xFF
            out[name] = data[:i] + bytes([data[i] ^ x]) + data[i + 1:]
    return out


# ----------------------------------------------------------------------------- the store

@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    root = write_scenes(tmp_path_factory.mktemp("fuzz") / "ds",
                        [make_scene(TRAIN, n_cells=2, n_poses=3), make_scene(TEST, seed=1)])
    return _Quiet((_files(root), _snapshot(store.load_dataset(root))))


@FUZZ
@given(ops=DAMAGE)
def test_store_fuzz(tiny_dataset, ops):
    files, original = tiny_dataset
    damaged = _damage(files, ops, manifest_name=store.MANIFEST)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "ds"
        _materialize(damaged, root)
        try:
            ds = store.load_dataset(root)
        except Exception as e:  # noqa: BLE001 - the property: only one-line UserErrors
            _check_error(e)
        else:
            assert _same(_snapshot(ds), original), "a damaged dataset loaded with other data"
        try:  # without checksums the data may differ, but it still must not crash
            store.load_dataset(root, verify=False)
        except Exception as e:  # noqa: BLE001
            _check_error(e)


# ----------------------------------------------------------------------------- the importer

@pytest.fixture(scope="module")
def tiny_sources():
    """The source folder's files for each pickle protocol (built with fake preparation classes)."""
    out = {}
    with pytest.MonkeyPatch.context() as mp:
        pkg = types.ModuleType("datapreparation")
        pkg.__path__ = []
        mp.setitem(sys.modules, "datapreparation", pkg)
        path = MODULES[1]
        sub = types.ModuleType(path.rsplit(".", 1)[0])
        sub.__path__ = []
        mod = types.ModuleType(path)
        for name in CLASS_NAMES:
            setattr(mod, name, type(name, (), {"__module__": path}))
        mp.setitem(sys.modules, sub.__name__, sub)
        mp.setitem(sys.modules, path, mod)
        scene = make_scene(TRAIN, n_cells=2, n_poses=2, seed=5)
        cells, poses = to_pickled(scene, mod)
        for protocol in range(6):
            out[protocol] = {f"cells/{TRAIN}.pkl": pickle.dumps(cells, protocol=protocol),
                             f"poses/{TRAIN}.pkl": pickle.dumps(poses, protocol=protocol),
                             f"direction/{TRAIN}.json": json.dumps(scene.neighbors).encode()}
    return _Quiet([out])


@FUZZ
@given(ops=DAMAGE, protocol=st.integers(0, 5), skip_invalid=st.booleans())
def test_importer_fuzz(tiny_sources, ops, protocol, skip_invalid):
    damaged = _damage(tiny_sources[0][protocol], ops)
    with tempfile.TemporaryDirectory() as tmp:
        src, out = Path(tmp) / "src", Path(tmp) / "out"
        _materialize(damaged, src)
        try:
            k3.import_kitti360pose(src, out, skip_invalid=skip_invalid)
        except Exception as e:  # noqa: BLE001
            _check_error(e)
            assert not out.exists() and sorted(os.listdir(tmp)) == ["src"]
        else:
            store.load_dataset(out)  # whatever was imported is a valid dataset
        shutil.rmtree(src)
