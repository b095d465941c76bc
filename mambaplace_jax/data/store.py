"""The project's on-disk dataset format: columnar, memory-mappable ``.npy`` arrays plus a manifest.

Layout of a dataset directory::

    manifest.json              format name + version, source, splits, per-file sha256 and size
    scenes/<scene>/<field>.npy one array per field (see SCENE_FIELDS), never pickled

All objects of a scene are stored back to back: ``obj_point_start`` (O+1,) slices ``obj_xyz`` /
``obj_rgb``, ``cell_obj_start`` (C+1,) slices the object arrays, in the stored (pickled) order,
which the Mamba blocks scan in. Hints are (Q, 6) arrays. Cell neighbours are local cell indices,
-1 for none. The directory is written under a temporary name and renamed into place with the
manifest last, so a killed write never leaves something that loads as a dataset; on load every
file's size and checksum is verified before anything is used, and every record is validated.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Iterable, Optional

import numpy as np

from mambaplace_jax.data import scene as sm

FORMAT_NAME = "mambaplace-dataset"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"

# field -> (dtype, trailing shape); the leading axis is points, objects, cells (+1 for starts),
# or poses. The dtype is enforced on write and checked on load.
SCENE_FIELDS: dict[str, tuple[str, tuple[int, ...]]] = {
    "obj_xyz": ("float32", (3,)),
    "obj_rgb": ("float32", (3,)),
    "obj_point_start": ("int64", ()),
    "obj_label": ("int16", ()),
    "obj_id": ("int32", ()),
    "obj_instance_id": ("int64", ()),
    "cell_id": ("<U32", ()),
    "cell_bbox_w": ("float64", (6,)),
    "cell_size": ("float64", ()),
    "cell_obj_start": ("int64", ()),
    "cell_neighbors": ("int32", (len(sm.NEIGHBOR_DIRECTIONS),)),
    "pose": ("float64", (3,)),
    "pose_w": ("float64", (3,)),
    "pose_cell": ("int32", ()),
    "pose_described_by": ("<U16", ()),
    "hint_instance_id": ("int64", (sm.NUM_HINTS,)),
    "hint_label": ("int16", (sm.NUM_HINTS,)),
    "hint_color_rgb": ("float32", (sm.NUM_HINTS, 3)),
    "hint_color": ("int8", (sm.NUM_HINTS,)),  # index into COLOR_WORDS
    "hint_direction": ("int8", (sm.NUM_HINTS,)),  # index into DIRECTIONS
    "hint_offset_center": ("float64", (sm.NUM_HINTS, 2)),
    "hint_offset_closest": ("float64", (sm.NUM_HINTS, 2)),
    "hint_closest_point": ("float64", (sm.NUM_HINTS, 2)),
    "hint_matched": ("bool", (sm.NUM_HINTS,)),
    "hint_object_id": ("int32", (sm.NUM_HINTS,)),  # id in the best cell, -1 when unmatched
    "hint_best_offset_center": ("float64", (sm.NUM_HINTS, 2)),  # NaN when unmatched
    "hint_best_offset_closest": ("float64", (sm.NUM_HINTS, 2)),
}


class DataError(ValueError):
    """Bad input data; the message names the file, the record and the field."""

    def __init__(self, file: str, record: str, field: str, message: str):
        self.file, self.record, self.field = str(file), record, field
        super().__init__(f"{file}: {record}: field {field!r}: {message}")


@dataclasses.dataclass(frozen=True)
class Problem:
    """One invalid record found by ``find_problems``; ``kind`` is "cell" or "pose"."""

    kind: str
    index: int
    record: str
    field: str
    message: str


# ----------------------------------------------------------------------------- scene <-> arrays

def scene_to_arrays(scene: sm.Scene) -> dict[str, np.ndarray]:
    """Columnar arrays of a scene-model Scene (cells and poses in their given order)."""
    cell_index = {c.id: i for i, c in enumerate(scene.cells)}
    objects = [o for c in scene.cells for o in c.objects]
    counts = np.array([len(o.xyz) for o in objects], np.int64)
    a: dict[str, np.ndarray] = {
        "obj_xyz": _cat([o.xyz for o in objects], (0, 3)),
        "obj_rgb": _cat([o.rgb for o in objects], (0, 3)),
        "obj_point_start": np.concatenate([[0], np.cumsum(counts)]),
        "obj_label": np.array([sm.CLASS_INDEX.get(o.label, -1) for o in objects]),
        "obj_id": np.array([o.id for o in objects]),
        "obj_instance_id": np.array([o.instance_id for o in objects]),
        "cell_id": np.array([c.id for c in scene.cells]),
        "cell_bbox_w": np.array([c.bbox_w for c in scene.cells]).reshape(-1, 6),
        "cell_size": np.array([c.cell_size for c in scene.cells]),
        "cell_obj_start": np.concatenate([[0], np.cumsum([len(c.objects) for c in scene.cells])]),
    }
    nb = np.full((len(scene.cells), len(sm.NEIGHBOR_DIRECTIONS)), -1)
    for cid, table in scene.neighbors.items():
        if cid in cell_index:
            for j, d in enumerate(sm.NEIGHBOR_DIRECTIONS):
                other = table.get(d)
                nb[cell_index[cid], j] = cell_index.get(other, -1) if other is not None else -1
    a["cell_neighbors"] = nb
    hints = [p.hints for p in scene.poses]

    def hfield(fn, trailing=()):
        out = np.full((len(hints), sm.NUM_HINTS) + trailing, np.nan if trailing else -1,
                      np.float64)
        for q, hs in enumerate(hints):
            for k, h in enumerate(hs[: sm.NUM_HINTS]):
                v = fn(h)
                out[q, k] = np.nan if v is None else v
        return out

    a.update({
        "pose": np.array([p.pose for p in scene.poses]).reshape(-1, 3),
        "pose_w": np.array([p.pose_w for p in scene.poses]).reshape(-1, 3),
        "pose_cell": np.array([cell_index.get(p.cell_id, -1) for p in scene.poses]),
        "pose_described_by": np.array([p.described_by for p in scene.poses], dtype="<U16"),
        "hint_instance_id": hfield(lambda h: h.object_instance_id),
        "hint_label": hfield(lambda h: sm.CLASS_INDEX.get(h.object_label, -1)),
        "hint_color_rgb": hfield(lambda h: h.object_color_rgb, (3,)),
        "hint_color": hfield(lambda h: _index(sm.COLOR_WORDS, h.object_color_text)),
        "hint_direction": hfield(lambda h: _index(sm.DIRECTIONS, h.direction)),
        "hint_offset_center": hfield(lambda h: h.offset_center, (2,)),
        "hint_offset_closest": hfield(lambda h: h.offset_closest, (2,)),
        "hint_closest_point": hfield(lambda h: h.closest_point, (2,)),
        "hint_matched": hfield(lambda h: h.is_matched),
        "hint_object_id": hfield(lambda h: h.object_id if h.is_matched else -1),
        "hint_best_offset_center": hfield(lambda h: h.best_offset_center, (2,)),
        "hint_best_offset_closest": hfield(lambda h: h.best_offset_closest, (2,)),
    })
    # Hint counts other than 6 are caught by validation through this side array (not stored).
    return {**_typed(a), "_hint_counts": np.array([len(hs) for hs in hints], np.int64)}


def _cat(arrs, empty_shape):
    return np.concatenate(arrs) if arrs else np.zeros(empty_shape)


def _index(options, value) -> int:
    return options.index(value) if value in options else -1


def _typed(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    out = {}
    for name, (dtype, _) in SCENE_FIELDS.items():
        arr = np.asarray(arrays[name])
        if dtype.startswith("<U"):
            out[name] = arr.astype(dtype)
        else:
            with np.errstate(invalid="ignore"):
                out[name] = np.ascontiguousarray(arr.astype(dtype))
    return out


# ----------------------------------------------------------------------------- validation

def find_problems(a: dict[str, np.ndarray]) -> list[Problem]:
    """Every invalid cell / pose of a scene's arrays (structure must already be consistent)."""
    problems: list[Problem] = []
    cell_ids = a["cell_id"]
    n_cells, n_poses = len(cell_ids), len(a["pose"])
    n_obj = len(a["obj_label"])
    pstart, cstart = a["obj_point_start"], a["cell_obj_start"]
    n_points = np.diff(pstart)
    obj_cell = np.repeat(np.arange(n_cells), np.diff(cstart))
    xyz_bad = ~np.isfinite(a["obj_xyz"]).all(axis=1)
    rgb = a["obj_rgb"]
    rgb_bad = ~(np.isfinite(rgb).all(axis=1) & (rgb >= 0).all(axis=1) & (rgb <= 1).all(axis=1))

    def per_object(bad_points: np.ndarray) -> np.ndarray:
        # Prefix sums, not np.add.reduceat: reduceat misreads empty objects (and raises for an
        # empty last one), which must reach the "empty object" check below instead.
        csum = np.concatenate([[0], np.cumsum(bad_points, dtype=np.int64)])
        return (csum[pstart[1:]] - csum[pstart[:-1]]) > 0

    checks_obj = [
        ("obj_xyz", per_object(xyz_bad), "non-finite coordinates"),
        ("obj_rgb", per_object(rgb_bad), "colour outside [0, 1] or non-finite"),
        ("obj_xyz", n_points == 0, "empty object (no points)"),
        ("obj_label", (a["obj_label"] < 0) | (a["obj_label"] >= len(sm.CLASSES)),
         f"label not in the class list {list(sm.CLASSES)}"),
    ]
    for field, bad, msg in checks_obj:
        for o in np.flatnonzero(bad):
            c = int(obj_cell[o])
            problems.append(Problem("cell", c, f"cell {cell_ids[c]} object {int(a['obj_id'][o])}",
                                    field, msg))
    for c in np.flatnonzero(~np.isfinite(a["cell_bbox_w"]).all(axis=1)):
        problems.append(Problem("cell", int(c), f"cell {cell_ids[c]}", "cell_bbox_w", "non-finite"))
    for c in np.flatnonzero(~(a["cell_size"] > 0)):
        problems.append(Problem("cell", int(c), f"cell {cell_ids[c]}", "cell_size",
                                "must be positive"))
    few = np.flatnonzero(np.diff(cstart) < 1)
    for c in few:
        problems.append(Problem("cell", int(c), f"cell {cell_ids[c]}", "objects", "cell has no objects"))
    _, first = np.unique(cell_ids, return_index=True)
    for c in sorted(set(range(n_cells)) - set(first.tolist())):
        problems.append(Problem("cell", c, f"cell {cell_ids[c]}", "cell_id", "duplicate cell id"))

    def pose_check(field, bad, msg):
        for q in np.flatnonzero(bad):
            problems.append(Problem("pose", int(q), f"pose {int(q)}", field, msg))

    counts = a.get("_hint_counts")
    if counts is not None:
        pose_check("descriptions", counts != sm.NUM_HINTS, f"expected {sm.NUM_HINTS} hints")
    pose_check("pose", ~np.isfinite(a["pose"]).all(axis=1), "non-finite")
    pose_check("pose_w", ~np.isfinite(a["pose_w"]).all(axis=1), "non-finite")
    pose_check("cell_id", (a["pose_cell"] < 0) | (a["pose_cell"] >= n_cells),
               "best cell id does not exist in the scene")
    pose_check("object_label", ((a["hint_label"] < 0) | (a["hint_label"] >= len(sm.CLASSES))).any(1),
               "hint label not in the class list")
    pose_check("object_color_text", ((a["hint_color"] < 0)).any(1),
               f"hint colour not one of {list(sm.COLOR_WORDS)}")
    pose_check("direction", (a["hint_direction"] < 0).any(1),
               f"hint direction not one of {list(sm.DIRECTIONS)}")
    for f in ("hint_offset_center", "hint_offset_closest", "hint_closest_point", "hint_color_rgb"):
        pose_check(f.removeprefix("hint_"), ~np.isfinite(a[f]).all(axis=(1, 2)), "non-finite")
    matched = a["hint_matched"].astype(bool)
    best_ok = np.isfinite(a["hint_best_offset_center"]).all(-1) & np.isfinite(
        a["hint_best_offset_closest"]).all(-1)
    pose_check("best_offset_center", (matched & ~best_ok).any(1), "matched hint without best offsets")
    if n_cells:
        cell_n = np.diff(cstart)
        pc = np.clip(a["pose_cell"], 0, n_cells - 1)
        oid = a["hint_object_id"]
        pose_check("object_id", (matched & ((oid < 0) | (oid >= cell_n[pc][:, None]))).any(1),
                   "matched hint object id is not an object of the best cell")
    return problems


def check_structure(a: dict[str, np.ndarray], file: str) -> None:
    """Shapes, dtypes and offset arrays must be consistent before records can be checked."""
    for name, (dtype, trailing) in SCENE_FIELDS.items():
        if name not in a:
            raise DataError(file, "scene", name, "missing array")
        arr = a[name]
        if arr.dtype != np.dtype(dtype) or arr.shape[1:] != trailing:
            raise DataError(file, "scene", name,
                            f"expected dtype {dtype} shape (n, {trailing}), got {arr.dtype} {arr.shape}")
    n_obj, n_cells, n_poses = len(a["obj_label"]), len(a["cell_id"]), len(a["pose"])
    sizes = {"obj_point_start": n_obj + 1, "obj_id": n_obj, "obj_instance_id": n_obj,
             "cell_bbox_w": n_cells, "cell_size": n_cells, "cell_obj_start": n_cells + 1,
             "cell_neighbors": n_cells, "obj_rgb": len(a["obj_xyz"])}
    sizes.update({k: n_poses for k in SCENE_FIELDS if k.startswith(("pose", "hint_"))})
    for name, n in sizes.items():
        if len(a[name]) != n:
            raise DataError(file, "scene", name, f"expected {n} rows, got {len(a[name])}")
    for name, total in (("obj_point_start", len(a["obj_xyz"])), ("cell_obj_start", n_obj)):
        s = a[name]
        if s[0] != 0 or s[-1] != total or (np.diff(s) < 0).any():
            raise DataError(file, "scene", name, "offsets are not a monotone cover of the rows")
    nb = a["cell_neighbors"]
    if ((nb < -1) | (nb >= n_cells)).any():
        raise DataError(file, "scene", "cell_neighbors", "neighbour index out of range")


def drop_records(a: dict[str, np.ndarray], cells: set[int], poses: set[int]) -> dict[str, np.ndarray]:
    """Arrays without the given cells (and their objects) and poses; poses of dropped cells go too."""
    n_cells = len(a["cell_id"])
    keep_c = np.array([c not in cells for c in range(n_cells)], bool)
    remap = np.full(n_cells, -1, np.int64)
    remap[keep_c] = np.arange(keep_c.sum())
    pc = a["pose_cell"]
    valid_pc = (pc >= 0) & (pc < n_cells)
    keep_q = np.array([q not in poses for q in range(len(pc))], bool) & valid_pc
    keep_q &= np.where(valid_pc, keep_c[np.clip(pc, 0, max(n_cells - 1, 0))], False) if n_cells else False
    cstart = a["cell_obj_start"]
    keep_o = np.repeat(keep_c, np.diff(cstart))
    pstart = a["obj_point_start"]
    keep_p = np.repeat(keep_o, np.diff(pstart))
    out = dict(a)
    for k in ("obj_xyz", "obj_rgb"):
        out[k] = a[k][keep_p]
    for k in ("obj_label", "obj_id", "obj_instance_id"):
        out[k] = a[k][keep_o]
    out["obj_point_start"] = np.concatenate([[0], np.cumsum(np.diff(pstart)[keep_o])])
    for k in ("cell_id", "cell_bbox_w", "cell_size"):
        out[k] = a[k][keep_c]
    out["cell_obj_start"] = np.concatenate([[0], np.cumsum(np.diff(cstart)[keep_c])])
    nb = a["cell_neighbors"][keep_c]
    out["cell_neighbors"] = np.where(nb >= 0, remap[np.maximum(nb, 0)], -1)
    for k in list(a):
        if k.startswith(("pose", "hint_")) or k == "_hint_counts":
            out[k] = a[k][keep_q]
    out["pose_cell"] = remap[a["pose_cell"][keep_q]]
    return out


def validate(a: dict[str, np.ndarray], file: str, *, skip_invalid: bool = False
             ) -> tuple[dict[str, np.ndarray], dict[str, int]]:
    """Check a scene's arrays; raise DataError on the first bad record, or drop and count them."""
    check_structure(a, file)
    dropped = {"cells": 0, "poses": 0}
    while True:
        problems = find_problems(a)
        if not problems:
            return a, dropped
        if not skip_invalid:
            p = problems[0]
            more = f" (and {len(problems) - 1} more problems)" if len(problems) > 1 else ""
            raise DataError(file, p.record, p.field, p.message + more +
                            "; pass --skip-invalid to drop bad records")
        cells = {p.index for p in problems if p.kind == "cell"}
        poses = {p.index for p in problems if p.kind == "pose"}
        n_c, n_q = len(a["cell_id"]), len(a["pose"])
        a = drop_records(a, cells, poses)
        dropped["cells"] += n_c - len(a["cell_id"])
        dropped["poses"] += n_q - len(a["pose"])


# ----------------------------------------------------------------------------- write / load

def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


def write_dataset(out_dir: str | os.PathLike, scenes: Iterable[tuple[str, dict[str, np.ndarray]]],
                  *, source: str, extra: Optional[dict] = None, overwrite: bool = False) -> Path:
    """Write validated scene arrays ``(scene_name, arrays)`` atomically as a dataset directory.

    Arrays must already have passed ``validate``. ``extra`` goes into the manifest (e.g. the
    generator preset and seed). An existing dataset at ``out_dir`` is replaced only with
    ``overwrite``; anything else there is refused.
    """
    out = Path(out_dir).absolute()
    if out.exists() and not overwrite:
        raise FileExistsError(f"{out} already exists; choose another --out or remove it")
    if out.exists() and not (out / MANIFEST).exists() and any(out.iterdir()):
        raise FileExistsError(f"{out} exists and is not a dataset; refusing to replace it")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        manifest = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "source": source,
                    "splits": {s: [] for s in sm.SPLITS}, "scenes": {}, **(extra or {})}
        for name, arrays in scenes:
            split = sm.split_of_scene(name)
            d = tmp / "scenes" / name
            d.mkdir(parents=True)
            files = {}
            for field, arr in _typed(arrays).items():
                path = d / f"{field}.npy"
                np.save(path, arr, allow_pickle=False)
                files[field] = {"sha256": _sha256(path), "bytes": path.stat().st_size}
            manifest["splits"][split].append(name)
            manifest["scenes"][name] = {
                "split": split, "files": files,
                "has_neighbors": bool((np.asarray(arrays["cell_neighbors"]) >= 0).any()),
                "counts": {"cells": len(arrays["cell_id"]), "poses": len(arrays["pose"]),
                           "objects": len(arrays["obj_label"]), "points": len(arrays["obj_xyz"])},
            }
        with open(tmp / MANIFEST, "w") as f:
            json.dump(manifest, f, indent=1, sort_keys=True)
            f.flush()
            os.fsync(f.fileno())
        if out.exists():
            old = out.with_name(f".{out.name}.old-{os.getpid()}")
            os.rename(out, old)
            os.rename(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def read_manifest(path: str | os.PathLike) -> dict:
    root = Path(path)
    mf = root / MANIFEST
    if not mf.is_file():
        raise DataError(str(root), "dataset", MANIFEST,
                        "not a mambaplace dataset (no manifest); create one with "
                        "`mambaplace make-synthetic` or `mambaplace import-kitti360pose`")
    try:
        manifest = json.loads(mf.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DataError(str(mf), "manifest", "json", f"corrupt manifest: {e}") from None
    if manifest.get("format") != FORMAT_NAME:
        raise DataError(str(mf), "manifest", "format", f"expected {FORMAT_NAME!r}")
    if manifest.get("format_version") != FORMAT_VERSION:
        raise DataError(str(mf), "manifest", "format_version",
                        f"version {manifest.get('format_version')} is not supported "
                        f"(this code reads version {FORMAT_VERSION}); re-create the dataset")
    return manifest


def load_scene_arrays(root: Path, name: str, entry: dict, *, verify: bool = True
                      ) -> dict[str, np.ndarray]:
    d = root / "scenes" / name
    arrays = {}
    for field in SCENE_FIELDS:
        info = entry["files"].get(field)
        path = d / f"{field}.npy"
        if info is None or not path.is_file():
            raise DataError(str(path), f"scene {name}", field, "file missing from the dataset")
        if path.stat().st_size != info["bytes"]:
            raise DataError(str(path), f"scene {name}", field,
                            f"size {path.stat().st_size} != {info['bytes']} in the manifest "
                            "(truncated or replaced file); re-create the dataset")
        if verify and _sha256(path) != info["sha256"]:
            raise DataError(str(path), f"scene {name}", field,
                            "checksum mismatch (corrupt file); re-create the dataset")
        try:
            arrays[field] = np.load(path, mmap_mode="r", allow_pickle=False)
        except ValueError as e:
            raise DataError(str(path), f"scene {name}", field, f"unreadable array: {e}") from None
    return arrays


@dataclasses.dataclass
class Dataset:
    """A loaded dataset: the manifest and each scene's (memory-mapped) arrays."""

    root: Path
    manifest: dict
    scenes: dict[str, dict[str, np.ndarray]]

    def split_scenes(self, split: str) -> list[str]:
        if split not in sm.SPLITS:
            raise ValueError(f"unknown split {split!r}; choose one of {list(sm.SPLITS)}")
        return [s for s in self.manifest["splits"][split] if s in self.scenes]


def load_dataset(path: str | os.PathLike, *, verify: bool = True,
                 splits: Optional[Iterable[str]] = None) -> Dataset:
    """Load (memory-map) a dataset directory, verifying checksums and validating every record."""
    root = Path(path).absolute()
    manifest = read_manifest(root)
    wanted = set(splits) if splits is not None else set(sm.SPLITS)
    scenes = {}
    for name, entry in manifest["scenes"].items():
        if entry["split"] not in wanted:
            continue
        arrays = load_scene_arrays(root, name, entry, verify=verify)
        validate(arrays, str(root / "scenes" / name))
        scenes[name] = arrays
    return Dataset(root, manifest, scenes)


# ----------------------------------------------------------------------------- arrays -> model

def cell_from_arrays(a: dict[str, np.ndarray], scene_name: str, c: int) -> sm.Cell:
    """Materialize cell ``c`` of a scene as scene-model objects (slow path: tools and tests)."""
    objs = []
    for o in range(int(a["cell_obj_start"][c]), int(a["cell_obj_start"][c + 1])):
        p0, p1 = int(a["obj_point_start"][o]), int(a["obj_point_start"][o + 1])
        objs.append(sm.Object3D(id=int(a["obj_id"][o]), instance_id=int(a["obj_instance_id"][o]),
                                label=sm.CLASSES[int(a["obj_label"][o])],
                                xyz=np.asarray(a["obj_xyz"][p0:p1]),
                                rgb=np.asarray(a["obj_rgb"][p0:p1])))
    return sm.Cell(id=str(a["cell_id"][c]), scene_name=sm.short_scene_name(scene_name),
                   objects=objs,
                   bbox_w=np.asarray(a["cell_bbox_w"][c]), cell_size=float(a["cell_size"][c]))


def pose_from_arrays(a: dict[str, np.ndarray], scene_name: str, q: int) -> sm.Pose:
    hints = []
    for k in range(sm.NUM_HINTS):
        matched = bool(a["hint_matched"][q, k])
        hints.append(sm.Hint(
            object_instance_id=int(a["hint_instance_id"][q, k]),
            object_label=sm.CLASSES[int(a["hint_label"][q, k])],
            object_color_rgb=np.asarray(a["hint_color_rgb"][q, k]),
            object_color_text=sm.COLOR_WORDS[int(a["hint_color"][q, k])],
            direction=sm.DIRECTIONS[int(a["hint_direction"][q, k])],
            offset_center=np.asarray(a["hint_offset_center"][q, k]),
            offset_closest=np.asarray(a["hint_offset_closest"][q, k]),
            closest_point=np.asarray(a["hint_closest_point"][q, k]),
            is_matched=matched, object_id=int(a["hint_object_id"][q, k]),
            best_offset_center=np.asarray(a["hint_best_offset_center"][q, k]) if matched else None,
            best_offset_closest=np.asarray(a["hint_best_offset_closest"][q, k]) if matched else None,
        ))
    return sm.Pose(pose=np.asarray(a["pose"][q]), pose_w=np.asarray(a["pose_w"][q]),
                   cell_id=str(a["cell_id"][int(a["pose_cell"][q])]),
                   scene_name=sm.short_scene_name(scene_name),
                   hints=hints, described_by=str(a["pose_described_by"][q]))
