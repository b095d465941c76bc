"""Import the released KITTI360Pose pickles into the project's dataset format.

Source layout (docs/reference.md, A.1), read as it is::

    SRC/cells/<scene>.pkl       list of Cell (objects: list of Object3d)
    SRC/poses/<scene>.pkl       list of Pose (descriptions: list of 6 DescriptionBestCell)
    SRC/direction/<scene>.json  optional: cell id -> {east, west, ..., southwest: cell id | null}

Pickles are read with ``unpickle.load`` (an allow-list; nothing from a file is executed), then
every record is mapped to the scene model (``data.scene``) with conversion-level checks (attribute
present, type, shape), then ``store.validate`` runs the array-level checks, and
``store.write_dataset`` writes the result atomically, one scene at a time. An error names the file, the record (cell id /
pose index in the pickle) and the field; with ``skip_invalid`` bad records are dropped and counted
instead (poses whose best cell was dropped go too, counted as poses).

Bounded work: the unpickler bounds what a file may expand to (``unpickle.MAX_EXPANSION``,
``unpickle.MAX_BUFFER_BYTES``), and the converter checks the counts below before it walks or copies
anything, so a file cannot ask for unbounded time or memory; running out of memory anyway is a
one-line ``DataError``. Every categorical field (class label, colour word, direction, best cell,
matched object) is checked against its full range, and integers against the store's dtype, so
nothing is silently wrapped or re-mapped.

Leniency, where the released data may differ from the newest preparation code: extra attributes are
ignored; a missing or ``None`` ``described_by`` becomes ``"unknown"``; matched hints without
``best_offset_center`` / ``best_offset_closest`` (older ``DescriptionBestCell.from_matched``) get
the pose-cell offsets, which is what that older code trained on, and are counted as
``filled_best_offsets``. Everything the models read is strict.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Callable, Iterator, Optional

import numpy as np

from mambaplace_jax.data import scene as sm
from mambaplace_jax.data import store
from mambaplace_jax.data import unpickle
from mambaplace_jax.errors import DataError
from mambaplace_jax.errors import UserError, one_line

_MISSING = object()

# Import limits, checked before a record is walked. KITTI360Pose (Text2Pos' prepared pickles; the
# released files are not in this repository, so these are the published sizes, not measurements)
# has 9 scenes with ~43k poses in all and cells per scene in the thousands; a cell holds at most a
# few hundred objects, an object (cropped to its 30 m cell) of the order of 10^5 points, and a pose
# exactly NUM_HINTS (6) hints. The limits are 10-100x those numbers, so real data passes, while a
# file cannot make the import walk or copy without bound (see also unpickle.MAX_EXPANSION).
MAX_CELLS_PER_SCENE = 100_000
MAX_POSES_PER_SCENE = 1_000_000
MAX_OBJECTS_PER_CELL = 10_000
MAX_POINTS_PER_OBJECT = 10_000_000
MAX_POINTS_PER_SCENE = 500_000_000
MAX_DIRECTION_JSON_BYTES = 64 << 20  # direction/<scene>.json: a few hundred bytes per cell
_SKIP_HINT = "; pass --skip-invalid to drop bad records"
# Integer fields -> the store dtype they must fit (values outside would wrap silently).
_INT32 = (-(1 << 31), (1 << 31) - 1)
_INT64 = (-(1 << 63), (1 << 63) - 1)


class SourceLayoutError(UserError, FileNotFoundError):
    """The source folder lacks what a released KITTI360Pose folder holds."""


class _FieldError(Exception):
    """A conversion problem in one field of the record being converted."""

    def __init__(self, field: str, message: str):
        super().__init__(message)
        self.field, self.message = field, message


@dataclasses.dataclass
class SceneReport:
    """Counts of one imported scene: kept records, dropped records, filled fields."""

    name: str
    split: str
    cells: int = 0
    poses: int = 0
    objects: int = 0
    points: int = 0
    neighbor_tables: bool = False
    dropped: dict = dataclasses.field(
        default_factory=lambda: {"cells": 0, "poses": 0, "neighbor_links": 0})
    filled_best_offsets: int = 0


@dataclasses.dataclass
class ImportReport:
    out: Optional[Path]
    scenes: list[SceneReport]

    def totals(self) -> dict[str, int]:
        keys = ("cells", "poses", "objects", "points", "filled_best_offsets")
        t = {k: sum(getattr(s, k) for s in self.scenes) for k in keys}
        for k in ("cells", "poses", "neighbor_links"):
            t[f"dropped_{k}"] = sum(s.dropped[k] for s in self.scenes)
        return t


# ----------------------------------------------------------------------------- field converters

def _get(obj, name: str, prefix: str = ""):
    v = getattr(obj, name, _MISSING)
    if v is _MISSING:
        raise _FieldError(prefix + name, "missing attribute")
    return v


def _int(v, field: str, bounds: tuple[int, int] = _INT64) -> int:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
        raise _FieldError(field, f"expected an integer, got {type(v).__name__}")
    v = int(v)
    if not bounds[0] <= v <= bounds[1]:
        raise _FieldError(field, f"{v if abs(v) < 10 ** 30 else 'a huge integer'} is outside "
                                 f"[{bounds[0]}, {bounds[1]}]")
    return v


def _str(v, field: str) -> str:
    if not isinstance(v, str):
        raise _FieldError(field, f"expected a string, got {type(v).__name__}")
    if "\x00" in v:
        raise _FieldError(field, "contains a NUL character")
    return str(v)


def _bool(v, field: str) -> bool:
    if not isinstance(v, (bool, np.bool_)):
        raise _FieldError(field, f"expected a bool, got {type(v).__name__}")
    return bool(v)


def _float(v, field: str) -> float:
    if isinstance(v, np.ndarray) and v.shape == ():
        v = v[()]
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise _FieldError(field, f"expected a number, got {type(v).__name__}")
    try:
        return float(v)
    except OverflowError:
        raise _FieldError(field, "number too large for a float") from None


def _array(v, shape: tuple[Optional[int], ...], field: str, dtype=np.float64) -> np.ndarray:
    """A numeric array of ``shape`` (None = any length), as ``dtype``."""
    if not isinstance(v, (np.ndarray, list, tuple)):
        raise _FieldError(field, f"expected an array of shape {_shape_str(shape)}, "
                                 f"got {type(v).__name__}")
    if not isinstance(v, np.ndarray) and len(v) > MAX_POINTS_PER_OBJECT:
        raise _FieldError(field, f"{len(v)} rows (the limit is {MAX_POINTS_PER_OBJECT})")
    try:
        arr = np.asarray(v)
    except (ValueError, TypeError, OverflowError, RecursionError) as e:
        raise _FieldError(field, f"not a regular array: {one_line(e, 120)}") from None
    if arr.dtype.kind not in "fiu":
        raise _FieldError(field, f"expected numbers, got dtype {arr.dtype}")
    if arr.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, arr.shape)):
        raise _FieldError(field, f"expected shape {_shape_str(shape)}, got {arr.shape}")
    if arr.ndim and len(arr) > MAX_POINTS_PER_OBJECT:
        raise _FieldError(field, f"{len(arr)} points (the limit is MAX_POINTS_PER_OBJECT = "
                                 f"{MAX_POINTS_PER_OBJECT})")
    return arr.astype(dtype)


def _shape_str(shape) -> str:
    dims = ", ".join("N" if s is None else str(s) for s in shape)
    return f"({dims},)" if len(shape) == 1 else f"({dims})"


def _fits(text: str, store_field: str, field: str) -> str:
    """Refuse strings the store's fixed-width text field would silently truncate."""
    width = int(store.SCENE_FIELDS[store_field][0].removeprefix("<U"))
    if len(text) > width:
        raise _FieldError(field, f"{text[:40]!r}... is longer than {width} characters")
    return text


def _instance(v, classes: tuple[type, ...], field: str):
    if not isinstance(v, classes):
        names = " or ".join(c.__name__ for c in classes)
        raise _FieldError(field, f"expected {names}, got {type(v).__name__}")
    return v


def _list(v, field: str, limit: Optional[int] = None, exact: Optional[int] = None) -> list:
    if not isinstance(v, (list, tuple)):
        raise _FieldError(field, f"expected a list, got {type(v).__name__}")
    if exact is not None and len(v) != exact:
        raise _FieldError(field, f"expected {exact} hints, got {len(v)}")
    if limit is not None and len(v) > limit:
        raise _FieldError(field, f"{len(v)} entries (the limit is {limit})")
    return list(v)


# ----------------------------------------------------------------------------- records

def convert_object(o, prefix: str) -> sm.Object3D:
    """An unpickled Object3d -> scene-model Object3D (xyz (N, 3), rgb (N, 3) of the same N)."""
    _instance(o, (unpickle.Object3d,), prefix.rstrip("."))
    xyz = _array(_get(o, "xyz", prefix), (None, 3), prefix + "xyz")
    rgb = _array(_get(o, "rgb", prefix), (None, 3), prefix + "rgb", np.float32)
    if len(rgb) != len(xyz):
        raise _FieldError(prefix + "rgb", f"{len(rgb)} colours for {len(xyz)} points")
    return sm.Object3D(id=_int(_get(o, "id", prefix), prefix + "id", _INT32),
                       instance_id=_int(_get(o, "instance_id", prefix), prefix + "instance_id"),
                       label=_str(_get(o, "label", prefix), prefix + "label"), xyz=xyz, rgb=rgb)


def convert_cell(c, scene_short: str) -> sm.Cell:
    """An unpickled Cell -> scene-model Cell; raises _FieldError."""
    _instance(c, (unpickle.Cell,), "record")
    cid = _fits(_str(_get(c, "id"), "id"), "cell_id", "id")
    scene_name = _str(_get(c, "scene_name"), "scene_name")
    if sm.short_scene_name(scene_name) != scene_short:
        raise _FieldError("scene_name", f"{scene_name!r} does not match the file's scene "
                                        f"{scene_short!r}")
    objects = [convert_object(o, f"objects[{i}].")
               for i, o in enumerate(_list(_get(c, "objects"), "objects", MAX_OBJECTS_PER_CELL))]
    return sm.Cell(id=cid, scene_name=scene_short, objects=objects,
                   bbox_w=_array(_get(c, "bbox_w"), (6,), "bbox_w"),
                   cell_size=_float(_get(c, "cell_size"), "cell_size"))


def convert_hint(d, prefix: str) -> tuple[sm.Hint, bool]:
    """An unpickled DescriptionBestCell -> (Hint, whether best offsets were filled in)."""
    _instance(d, (unpickle.DescriptionBestCell, unpickle.DescriptionPoseCell), prefix.rstrip("."))

    def vec(name, n):
        return _array(_get(d, name, prefix), (n,), prefix + name)

    matched = _bool(_get(d, "is_matched", prefix), prefix + "is_matched")
    h = sm.Hint(
        object_instance_id=_int(_get(d, "object_instance_id", prefix),
                                prefix + "object_instance_id"),
        object_label=_str(_get(d, "object_label", prefix), prefix + "object_label"),
        object_color_rgb=vec("object_color_rgb", 3),
        object_color_text=_str(_get(d, "object_color_text", prefix), prefix + "object_color_text"),
        direction=_str(_get(d, "direction", prefix), prefix + "direction"),
        offset_center=vec("offset_center", 2), offset_closest=vec("offset_closest", 2),
        closest_point=vec("closest_point", 2), is_matched=matched)
    filled = False
    if matched:
        h.object_id = _int(_get(d, "object_id", prefix), prefix + "object_id", _INT32)
        has_best = [getattr(d, k, None) is not None for k in ("best_offset_center",
                                                              "best_offset_closest")]
        if all(has_best):
            h.best_offset_center = vec("best_offset_center", 2)
            h.best_offset_closest = vec("best_offset_closest", 2)
        elif not any(has_best):  # older pickles: the pose-cell offsets were all there was
            h.best_offset_center, h.best_offset_closest = h.offset_center, h.offset_closest
            filled = True
        else:
            missing = "best_offset_closest" if has_best[0] else "best_offset_center"
            raise _FieldError(prefix + missing, "missing attribute (the other best offset is set)")
    return h, filled


def convert_pose(p, scene_short: str) -> tuple[sm.Pose, int]:
    """An unpickled Pose -> (scene-model Pose, number of hints with filled best offsets)."""
    _instance(p, (unpickle.Pose,), "record")
    scene_name = _str(_get(p, "scene_name"), "scene_name")
    if sm.short_scene_name(scene_name) != scene_short:
        raise _FieldError("scene_name", f"{scene_name!r} does not match the file's scene "
                                        f"{scene_short!r}")
    hints = [convert_hint(d, f"descriptions[{k}].")
             for k, d in enumerate(_list(_get(p, "descriptions"), "descriptions",
                                         exact=sm.NUM_HINTS))]
    described_by = getattr(p, "described_by", None)
    described_by = ("unknown" if described_by is None else
                    _fits(_str(described_by, "described_by"), "pose_described_by", "described_by"))
    pose = sm.Pose(pose=_array(_get(p, "pose"), (3,), "pose"),
                   pose_w=_array(_get(p, "pose_w"), (3,), "pose_w"),
                   cell_id=_str(_get(p, "cell_id"), "cell_id"), scene_name=scene_short,
                   hints=[h for h, _ in hints], described_by=described_by)
    return pose, sum(f for _, f in hints)


# ----------------------------------------------------------------------------- files

def _load_list(path: Path, what: str, limit: int) -> list:
    data = unpickle.restricted_load(path)
    if not isinstance(data, (list, tuple)):
        raise DataError(str(path), "file", what,
                        f"expected a list of {what} records, got {type(data).__name__}")
    if len(data) > limit:
        raise DataError(str(path), "file", what,
                        f"{len(data)} {what} records; the import limit per scene is {limit}")
    return list(data)


def _load_neighbors(path: Path, cell_ids: set[str], skip_invalid: bool
                    ) -> tuple[dict[str, dict[str, Optional[str]]], int]:
    """A ``direction/<scene>.json`` table -> (neighbours, dropped links); unknown ids are errors."""
    table = store.read_json_file(path, MAX_DIRECTION_JSON_BYTES, "file")
    if not isinstance(table, dict):
        raise DataError(str(path), "file", "json",
                        f"expected an object cell id -> neighbours, got {type(table).__name__}")
    out: dict[str, dict[str, Optional[str]]] = {}
    dropped = 0
    for cid, dirs in table.items():
        def bad(field, msg):
            if not skip_invalid:
                raise DataError(str(path), f"cell {cid}", field, msg + _SKIP_HINT)
        if not isinstance(dirs, dict):
            bad("neighbors", f"expected an object direction -> cell id, got {type(dirs).__name__}")
            dropped += 1
            continue
        if cid not in cell_ids:
            bad("cell_id", "not a cell of the scene's cells pickle")
            dropped += sum(v is not None for v in dirs.values())
            continue
        row: dict[str, Optional[str]] = {d: None for d in sm.NEIGHBOR_DIRECTIONS}
        for d, other in dirs.items():
            if d not in sm.NEIGHBOR_DIRECTIONS:
                bad(d, f"unknown direction; expected one of {list(sm.NEIGHBOR_DIRECTIONS)}")
                dropped += 1
            elif other is not None and (not isinstance(other, str) or other not in cell_ids):
                bad(d, f"neighbour {other!r} is not a cell of the scene")
                dropped += 1
            else:
                row[d] = other
        out[cid] = row
    return out, dropped


def _records(items: list, path: Path, kind: str, convert, skip_invalid: bool,
             report: SceneReport) -> list:
    """Convert each record, raising a DataError that names it or (skip_invalid) counting it."""
    out = []
    points = 0
    for i, item in enumerate(items):
        try:
            rec = convert(item)
        except _FieldError as e:
            if skip_invalid:
                report.dropped[f"{kind}s"] += 1
                continue
            if kind == "cell" and isinstance(getattr(item, "id", None), str):
                record = f"cell {item.id}"
            else:
                record = f"{kind} {i}"
            raise DataError(str(path), record, e.field, e.message + _SKIP_HINT) from None
        if kind == "cell":
            points += sum(len(o.xyz) for o in rec.objects)
            if points > MAX_POINTS_PER_SCENE:
                raise DataError(str(path), f"cell {rec.id}", "objects",
                                f"more than {MAX_POINTS_PER_SCENE} points in the scene's cells "
                                "(MAX_POINTS_PER_SCENE)")
        out.append(rec)
    return out


def scene_files(src: str | Path) -> list[tuple[str, Path, Path, Optional[Path]]]:
    """``(scene, cells.pkl, poses.pkl, direction.json | None)`` of a source folder, checked."""
    src = Path(src)
    cells_dir, poses_dir, dir_dir = src / "cells", src / "poses", src / "direction"
    for d in (cells_dir, poses_dir):
        if not d.is_dir():
            raise SourceLayoutError(f"{d} not found: {src} should hold cells/, poses/ and "
                                    "optionally direction/ (the released KITTI360Pose folder)")
    cell_scenes = {p.stem for p in cells_dir.glob("*.pkl")}
    pose_scenes = {p.stem for p in poses_dir.glob("*.pkl")}
    if not cell_scenes:
        raise SourceLayoutError(f"{cells_dir} holds no <scene>.pkl files")
    for missing, have, d in ((pose_scenes - cell_scenes, "poses", cells_dir),
                             (cell_scenes - pose_scenes, "cells", poses_dir)):
        if missing:
            name = sorted(missing)[0]
            raise SourceLayoutError(f"{d / (name + '.pkl')} not found (the scene has {have})")
    out = []
    for name in sorted(cell_scenes):
        try:
            sm.split_of_scene(name)
        except ValueError as e:
            raise DataError(str(cells_dir / f"{name}.pkl"), "file", "scene", str(e)) from None
        dfile = dir_dir / f"{name}.json"
        out.append((name, cells_dir / f"{name}.pkl", poses_dir / f"{name}.pkl",
                    dfile if dfile.is_file() else None))
    return out


def convert_scene(name: str, cells_path: Path, poses_path: Path, dir_path: Optional[Path], *,
                  skip_invalid: bool = False) -> tuple[dict[str, np.ndarray], SceneReport]:
    """Read and check one scene's files; return validated store arrays and its report."""
    try:
        return _convert_scene(name, cells_path, poses_path, dir_path, skip_invalid)
    except MemoryError:
        raise DataError(f"{cells_path}, {poses_path}", f"scene {name}", "memory",
                        "out of memory while converting the scene") from None


def _convert_scene(name: str, cells_path: Path, poses_path: Path, dir_path: Optional[Path],
                   skip_invalid: bool) -> tuple[dict[str, np.ndarray], SceneReport]:
    short = sm.short_scene_name(name)
    report = SceneReport(name=name, split=sm.split_of_scene(name))
    raw_cells = _load_list(cells_path, "Cell", MAX_CELLS_PER_SCENE)
    raw_poses = _load_list(poses_path, "Pose", MAX_POSES_PER_SCENE)
    cells = _records(raw_cells, cells_path, "cell", lambda c: convert_cell(c, short),
                     skip_invalid, report)
    converted = _records(raw_poses, poses_path, "pose", lambda p: convert_pose(p, short),
                         skip_invalid, report)
    report.filled_best_offsets = sum(f for _, f in converted)
    neighbors: dict = {}
    if dir_path is not None:
        all_ids = {c.id for c in raw_cells if isinstance(getattr(c, "id", None), str)}
        neighbors, report.dropped["neighbor_links"] = _load_neighbors(dir_path, all_ids,
                                                                      skip_invalid)
        report.neighbor_tables = True
    scene = sm.Scene(name=name, cells=cells, poses=[p for p, _ in converted], neighbors=neighbors)
    arrays = store.scene_to_arrays(scene)
    store.check_structure(arrays, str(cells_path))
    if not skip_invalid:
        problems = store.find_problems(arrays)
        if problems:  # name the pickle the bad record came from
            p = problems[0]
            more = f" (and {len(problems) - 1} more problems)" if len(problems) > 1 else ""
            raise DataError(str(cells_path if p.kind == "cell" else poses_path), p.record,
                            p.field, p.message + more + _SKIP_HINT)
    arrays, dropped = store.validate(arrays, f"{cells_path}, {poses_path}",
                                     skip_invalid=skip_invalid, hint=_SKIP_HINT)
    report.dropped["cells"] += dropped["cells"]
    report.dropped["poses"] += dropped["poses"]
    report.cells, report.poses = len(arrays["cell_id"]), len(arrays["pose"])
    report.objects, report.points = len(arrays["obj_label"]), len(arrays["obj_xyz"])
    return arrays, report


def import_kitti360pose(src: str | Path, out: str | Path, *, skip_invalid: bool = False,
                        overwrite: bool = False,
                        log: Optional[Callable[[str], None]] = None) -> ImportReport:
    """Import a released KITTI360Pose folder into a dataset directory at ``out``.

    Scenes are read, checked and written one at a time (the whole set need not fit in memory);
    the write is atomic, so on any error nothing appears at ``out`` (an existing dataset there is
    replaced only with ``overwrite``, and only once everything succeeded).

    Raises:
        DataError: a bad file or record (names the file, the record and the field).
        SourceLayoutError (a FileNotFoundError): missing source folders or files.
        store.OutputError (a FileExistsError): ``out`` exists (without ``overwrite``), or is not
            a dataset of ours, a file or a link (never replaced).
    """
    files = scene_files(src)
    reports: list[SceneReport] = []

    def scenes() -> Iterator[tuple[str, dict[str, np.ndarray]]]:
        for name, cpath, ppath, dpath in files:
            arrays, rep = convert_scene(name, cpath, ppath, dpath, skip_invalid=skip_invalid)
            reports.append(rep)
            if log:
                log(f"{name} ({rep.split}): {rep.cells} cells, {rep.poses} poses, "
                    f"{rep.objects} objects" + (", neighbours" if rep.neighbor_tables else ""))
            yield name, arrays

    root = store.write_dataset(
        out, scenes(), source="kitti360pose", overwrite=overwrite,
        extra={"import": {"src": str(Path(src).absolute()), "skip_invalid": skip_invalid}})
    return ImportReport(out=root, scenes=reports)


def cli_import(args) -> int:
    """``mambaplace import-kitti360pose SRC --out DIR [--skip-invalid] [--overwrite]``."""
    report = import_kitti360pose(args.src, args.out, skip_invalid=args.skip_invalid,
                                 overwrite=args.overwrite,
                                 log=lambda s: print(s, file=sys.stderr))
    t = report.totals()
    print(f"imported {len(report.scenes)} scenes into {report.out}: {t['cells']} cells, "
          f"{t['poses']} poses, {t['objects']} objects, {t['points']} points")
    for split in sm.SPLITS:
        names = [s.name for s in report.scenes if s.split == split]
        print(f"  {split}: {len(names)} scenes " + " ".join(map(sm.short_scene_name, names)))
    if args.skip_invalid:
        print(f"skipped invalid records: {t['dropped_cells']} cells, {t['dropped_poses']} poses, "
              f"{t['dropped_neighbor_links']} neighbour links")
    if t["filled_best_offsets"]:
        print(f"{t['filled_best_offsets']} matched hints had no best-cell offsets; "
              "used the pose-cell offsets (older pickle format)")
    return 0
