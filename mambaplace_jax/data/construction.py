"""The KITTI360Pose construction rules: cells, poses, descriptions and hint grounding.

A re-statement of the reference preparation code (docs/reference.md, A.3/A.4, ``prepare.py``,
``descriptions.py``, ``select.py``, ``add_relation.py``) over world-space scene objects, so the
synthetic city (and anything else that has objects and a trajectory) builds KITTI360Pose-shaped
scenes by the same rules:

- locations: trajectory positions with a minimum spacing (greedy against all kept ones, 3-D),
  kept when some thing (non-stuff) object has a point closer than cell_size / 2;
- cells: 30 m cubes centred on a 10 m grid spanning the locations' x/y range (``arange(int(min),
  int(max), 10)``), kept when within cell_size (2-D) of a location, z from the nearest location;
  stuff is cropped to the cube and split into connected pieces, things are kept whole when at
  least 1/3 of their points are inside, at least 6 objects, ids 0..n-1 in scene-object order,
  ``xyz := (xyz - bbox_w[:3]) / cell_size``;
- poses: each location repeated 4 times, shifted by ``floor(U[0,1) * cell_size / 2.1)`` metres in
  +x and +y, best cell = nearest cell centre (3-D) within cell_size / 2, described in a pose cell
  (a cube centred on the pose) with the closest / class / direction strategies;
- hints grounded into the best cell by instance id and closest-point offset (sqrt(2)/2);
- the cell-neighbour table of the ``direction/`` files.

Closest points are 3-D (argmin of the 3-D distance to the pose), as in the reference; directions
and stored offsets use their x/y part.

The one deliberate difference: DBSCAN (eps 0.75 m, min_samples 5) is replaced by connected
components of occupied voxels (edge ``eps``, 26-neighbourhood), pieces ordered by their first point.
Cell coordinates are rounded to float32 before any closest-point or offset is computed, so the
stored arrays reproduce every derived value exactly.
"""

from __future__ import annotations

import dataclasses
from typing import Optional, Sequence

import numpy as np
from scipy import ndimage  # a dependency of jax

from mambaplace_jax.data import scene as sm

STRATEGIES: tuple[str, ...] = ("closest", "class", "direction")
MATCH_TOLERANCE = float(np.sqrt(2.0) / 2.0)


@dataclasses.dataclass(frozen=True)
class ConstructionParams:
    """Knobs of the construction; defaults are the released dataset's (k360_30-10_scG_pd10_pc4_spY).

    ``stuff_min`` and ``eps`` must match the point density of the scans: the reference's 250 points
    and 0.75 m are for KITTI-360 (about 16 points per m^2 after its 0.25 m voxel grid).
    """

    cell_size: float = sm.CELL_SIZE
    cell_dist: float = 10.0
    pose_dist: float = 10.0
    pose_count: int = 4
    num_mentioned: int = sm.NUM_HINTS
    inside_fraction: float = 1.0 / 3.0
    stuff_min: int = 250
    eps: float = 0.75
    max_dist: float = 0.5  # candidate objects: closest point within this (normalized, 3-D)


@dataclasses.dataclass
class SceneObject:
    """A whole object of a scene in world metres. ``xyz`` (N, 3) float64, ``rgb`` (N, 3) float32."""

    instance_id: int
    label: str
    xyz: np.ndarray
    rgb: np.ndarray


class ObjectIndex:
    """Scene objects (in scene order) with their world bounding boxes, for fast cell queries."""

    def __init__(self, objects: Sequence[SceneObject]):
        self.objects = list(objects)
        self.lo = np.array([o.xyz.min(axis=0) for o in self.objects]).reshape(-1, 3)
        self.hi = np.array([o.xyz.max(axis=0) for o in self.objects]).reshape(-1, 3)
        self.stuff = np.array([o.label in sm.STUFF_CLASSES for o in self.objects], bool)

    def overlapping(self, bbox: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Indices (ascending = scene order) of objects whose bbox meets ``bbox`` (6,) + margin."""
        lo, hi = bbox[:3] - margin, bbox[3:] + margin
        return np.flatnonzero((self.lo <= hi).all(axis=1) & (self.hi >= lo).all(axis=1))


# ----------------------------------------------------------------------------- geometry helpers

def inside_mask(xyz: np.ndarray, bbox: np.ndarray) -> np.ndarray:
    """Points inside a bbox ``[x0, y0, z0, x1, y1, z1]``, borders included (N,) bool."""
    return (xyz >= bbox[:3]).all(axis=1) & (xyz <= bbox[3:]).all(axis=1)


def connected_pieces(xyz: np.ndarray, eps: float, min_points: int) -> list[np.ndarray]:
    """Split points into pieces connected through occupied voxels of edge ``eps``.

    Two points are in one piece when a chain of face/edge/corner-adjacent occupied voxels of the
    world grid ``floor(xyz / eps)`` joins theirs (a grid stand-in for DBSCAN): points of different
    pieces are at least ``eps`` apart, neighbours in a piece at most ``2 * sqrt(3) * eps``. Pieces with fewer than ``min_points`` points are
    dropped; the rest are ordered by their first point, each as ascending point indices.
    """
    vox = np.floor(xyz / eps).astype(np.int64)  # a fixed world grid: pieces do not depend on the crop
    vox -= vox.min(axis=0)
    grid = np.zeros(tuple(vox.max(axis=0) + 1), bool)
    grid[tuple(vox.T)] = True
    labels, n = ndimage.label(grid, structure=np.ones((3, 3, 3), bool))
    point_label = labels[tuple(vox.T)] - 1
    counts = np.bincount(point_label, minlength=n)
    first = np.full(n, len(xyz))
    np.minimum.at(first, point_label, np.arange(len(xyz)))
    order = np.argsort(first, kind="stable")
    sorted_idx = np.argsort(point_label, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)])
    return [sorted_idx[starts[k]:starts[k + 1]] for k in order if counts[k] >= min_points]


# ----------------------------------------------------------------------------- locations, cells

def sample_locations(trajectory: np.ndarray, min_dist: float) -> np.ndarray:
    """Trajectory positions (T, 3) thinned greedily: keep one if >= min_dist from all kept ones."""
    kept = np.empty_like(trajectory)
    kept[0], n = trajectory[0], 1
    for p in trajectory[1:]:
        if np.min(np.linalg.norm(kept[:n] - p, axis=1)) >= min_dist:
            kept[n], n = p, n + 1
    return kept[:n].copy()


def close_locations(locations: np.ndarray, index: ObjectIndex, max_dist: float) -> np.ndarray:
    """Locations with a thing (non-stuff) object point closer than ``max_dist`` (3-D)."""
    keep = np.zeros(len(locations), bool)
    things = ~index.stuff
    for i, loc in enumerate(locations):
        near = index.overlapping(np.concatenate([loc, loc]), margin=max_dist)
        for j in near[things[near]]:
            if np.min(np.linalg.norm(index.objects[j].xyz - loc, axis=1)) < max_dist:
                keep[i] = True
                break
    return locations[keep]


def grid_cell_centers(locations: np.ndarray, cell_size: float, cell_dist: float) -> np.ndarray:
    """Grid cell centres (C, 3) kept near the locations, in grid order (x outer, y inner).

    The grid is ``arange(int(min), int(max), cell_dist)`` on x and y of the locations; a centre
    is kept if within ``cell_size`` (2-D) of a location and gets that nearest location's z. The
    cell index of the reference is the position in this list.
    """
    (x0, y0), (x1, y1) = locations[:, :2].min(0).astype(int), locations[:, :2].max(0).astype(int)
    xs, ys = np.arange(x0, x1, int(cell_dist)), np.arange(y0, y1, int(cell_dist))
    centers = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2).astype(np.float64)
    if not len(centers):
        return np.zeros((0, 3))
    nearest = np.empty(len(centers), np.int64)
    dmin = np.empty(len(centers))
    for k in range(0, len(centers), 2048):  # chunks bound the (centres x locations) matrix
        d = np.linalg.norm(centers[k:k + 2048, None, :] - locations[None, :, :2], axis=-1)
        nearest[k:k + 2048], dmin[k:k + 2048] = d.argmin(axis=1), d.min(axis=1)
    keep = dmin <= cell_size
    return np.concatenate([centers[keep], locations[nearest[keep], 2:3]], axis=1)


def create_cell(cell_idx: int, scene_short: str, bbox_w: np.ndarray, index: ObjectIndex,
                params: ConstructionParams) -> Optional[sm.Cell]:
    """The cell of ``bbox_w`` (6,) world metres, or None with fewer than num_mentioned objects."""
    cell_size = float(np.max(bbox_w[3:] - bbox_w[:3]))
    kept: list[tuple[SceneObject, np.ndarray, np.ndarray]] = []
    for j in index.overlapping(bbox_w):
        obj = index.objects[j]
        mask = inside_mask(obj.xyz, bbox_w)
        n_in = int(mask.sum())
        if index.stuff[j]:
            if n_in < params.stuff_min:
                continue
            xyz, rgb = obj.xyz[mask], obj.rgb[mask]
            for piece in connected_pieces(xyz, params.eps, params.stuff_min):
                kept.append((obj, xyz[piece], rgb[piece]))
        elif n_in / len(mask) >= params.inside_fraction:
            kept.append((obj, obj.xyz, obj.rgb))
    if len(kept) < max(params.num_mentioned, 1):
        return None
    objects = [
        sm.Object3D(id=k, instance_id=obj.instance_id, label=obj.label,
                    xyz=((xyz - bbox_w[:3]) / cell_size).astype(np.float32),
                    rgb=np.asarray(rgb, np.float32))
        for k, (obj, xyz, rgb) in enumerate(kept)
    ]
    cell_id = f"{scene_short}_{cell_idx:05d}" if cell_idx >= 0 else "pose"
    return sm.Cell(id=cell_id, scene_name=scene_short, objects=objects,
                   bbox_w=np.asarray(bbox_w, np.float64), cell_size=cell_size)


def create_cells(index: ObjectIndex, locations: np.ndarray, scene_short: str,
                 params: ConstructionParams) -> list[sm.Cell]:
    """All grid cells of a scene with enough objects; ids keep the grid index (gaps allowed)."""
    cells = []
    for i, c in enumerate(grid_cell_centers(locations, params.cell_size, params.cell_dist)):
        bbox = np.concatenate([c - params.cell_size / 2, c + params.cell_size / 2])
        cell = create_cell(i, scene_short, bbox, index, params)
        if cell is not None:
            cells.append(cell)
    return cells


# ----------------------------------------------------------------------------- descriptions

@dataclasses.dataclass
class _PoseCellHint:
    """A description in the pose cell (the reference's DescriptionPoseCell)."""

    instance_id: int
    label: str
    color_rgb: np.ndarray
    direction: str
    offset_center: np.ndarray
    offset_closest: np.ndarray
    closest_point: np.ndarray


def _round_robin(keys: list, want: int) -> list[int]:
    """Indices taken one per key (keys in first-appearance order) until ``want`` are chosen."""
    groups: dict = {}
    for i, k in enumerate(keys):
        groups.setdefault(k, []).append(i)
    out, offset = [], 0
    while len(out) < want:
        for members in groups.values():
            if len(members) > offset:
                out.append(members[offset])
        offset += 1
    return out[:want]


def describe_pose_in_pose_cell(pose_w: np.ndarray, cell: sm.Cell, select_by: str,
                               params: ConstructionParams) -> Optional[list[_PoseCellHint]]:
    """The num_mentioned hints of a pose chosen by ``select_by``, or None with too few candidates."""
    pose = (pose_w - cell.bbox_w[:3]) / cell.cell_size
    cps = [sm.closest_point(o.xyz, pose) for o in cell.objects]
    dists = np.linalg.norm(np.array(cps) - pose, axis=1)
    cand = np.flatnonzero(dists <= params.max_dist)
    n = params.num_mentioned
    if len(cand) < n:
        return None
    directions = [sm.direction_of((pose - cps[i])[:2]) for i in cand]
    if select_by == "closest":
        chosen = cand[np.argsort(dists[cand], kind="stable")[:n]]
    elif select_by == "class":
        chosen = cand[_round_robin([cell.objects[i].label for i in cand], n)]
    elif select_by == "direction":
        chosen = cand[_round_robin(directions, n)]
    else:
        raise ValueError(f"unknown selection strategy {select_by!r}; choose one of {STRATEGIES}")
    hints = []
    for i in chosen:
        obj = cell.objects[i]
        hints.append(_PoseCellHint(
            instance_id=obj.instance_id, label=obj.label, color_rgb=obj.rgb.mean(axis=0),
            direction=sm.direction_of((pose - cps[i])[:2]),
            offset_center=(pose - obj.xyz.mean(axis=0))[:2], offset_closest=(pose - cps[i])[:2],
            closest_point=cps[i][:2]))
    return hints


def ground_to_best_cell(pose_w: np.ndarray, hints: list[_PoseCellHint], cell: sm.Cell
                        ) -> tuple[list[sm.Hint], np.ndarray]:
    """Match pose-cell hints to best-cell objects; returns the hints and the normalized pose (3,)."""
    pose = (pose_w - cell.bbox_w[:3]) / cell.cell_size
    matched_ids: set[int] = set()
    out = []
    for h in hints:
        common = dict(object_instance_id=h.instance_id, object_label=h.label,
                      object_color_rgb=h.color_rgb, object_color_text=sm.color_text(h.color_rgb),
                      direction=h.direction, offset_center=h.offset_center,
                      offset_closest=h.offset_closest)
        cands = [o for o in cell.objects if o.instance_id == h.instance_id and o.id not in matched_ids]
        best = None
        if cands:
            cps = np.array([sm.closest_point(o.xyz, pose) for o in cands])
            offs = (pose - cps)[:, :2]
            k = int(np.argmin(np.linalg.norm(offs - h.offset_closest, axis=1)))
            if np.linalg.norm(h.offset_closest - offs[k]) <= MATCH_TOLERANCE:
                best = (cands[k], cps[k])
        if best is None:
            out.append(sm.Hint(**common, closest_point=h.closest_point, is_matched=False))
            continue
        obj, cp = best
        matched_ids.add(obj.id)
        out.append(sm.Hint(**common, closest_point=cp[:2], is_matched=True, object_id=obj.id,
                           best_offset_center=(pose - obj.xyz.mean(axis=0))[:2],
                           best_offset_closest=(pose - cp)[:2]))
    return out, pose


@dataclasses.dataclass
class PoseStats:
    """Counts of create_poses, for the generator's summary."""

    locations: int = 0
    no_best_cell: int = 0
    not_describable: int = 0
    duplicates: int = 0


def create_poses(index: ObjectIndex, locations: np.ndarray, cells: list[sm.Cell],
                 rng: np.random.Generator, params: ConstructionParams,
                 stats: Optional[PoseStats] = None) -> list[sm.Pose]:
    """Poses of a scene: shifted repeated locations, best cell, up to 3 distinct descriptions."""
    stats = stats if stats is not None else PoseStats()
    if not cells:
        return []
    centers = np.array([c.center_w() for c in cells])
    poses = []
    for loc in np.repeat(locations, params.pose_count, axis=0):
        stats.locations += 1
        loc = loc.copy()
        loc[:2] += np.floor(rng.random(2) * params.cell_size / 2.1)
        d = np.linalg.norm(centers - loc, axis=1)
        best = cells[int(np.argmin(d))]
        if d.min() > params.cell_size / 2:
            stats.no_best_cell += 1
            continue
        bbox = np.concatenate([loc - params.cell_size / 2, loc + params.cell_size / 2])
        pose_cell = create_cell(-1, "pose", bbox, index, params)
        if pose_cell is None:
            stats.not_describable += 1
            continue
        seen: list[list[int]] = []
        for method in STRATEGIES:
            described = describe_pose_in_pose_cell(loc, pose_cell, method, params)
            if described is None:  # same candidates for every strategy: stop
                stats.not_describable += 1
                break
            hints, pose_in_cell = ground_to_best_cell(loc, described, best)
            ids = sorted(h.object_id for h in hints if h.is_matched)
            if ids in seen:
                stats.duplicates += 1
                continue
            seen.append(ids)
            poses.append(sm.Pose(pose=pose_in_cell, pose_w=loc, cell_id=best.id,
                                 scene_name=best.scene_name, hints=hints, described_by=method))
    return poses


# ----------------------------------------------------------------------------- neighbours

_NEIGHBOR_OFFSETS: dict[tuple[int, int], str] = {
    (1, 0): "east", (-1, 0): "west", (0, 1): "north", (0, -1): "south",
    (1, 1): "northeast", (-1, 1): "northwest", (1, -1): "southeast", (-1, -1): "southwest",
}


def neighbor_table(cells: Sequence[sm.Cell], cell_dist: float = 10.0
                   ) -> dict[str, dict[str, Optional[str]]]:
    """The ``direction/<scene>.json`` table: cell id -> direction -> neighbour id or None.

    Neighbours: bbox min-corners differ by at most cell_dist in x and y; the direction is read off
    offsets of exactly 0 / +-cell_dist (other offsets give none); later cells win ties.
    """
    table = {c.id: {d: None for d in sm.NEIGHBOR_DIRECTIONS} for c in cells}
    if not cells:
        return table
    corners = np.array([c.bbox_w[:2] for c in cells])
    order = np.argsort(corners[:, 0], kind="stable")
    xs = corners[order, 0]
    for i, cell in enumerate(cells):
        lo = np.searchsorted(xs, corners[i, 0] - cell_dist, side="left")
        hi = np.searchsorted(xs, corners[i, 0] + cell_dist, side="right")
        for j in np.sort(order[lo:hi]):
            if j == i:
                continue
            dx, dy = corners[j] - corners[i]
            if abs(dx) > cell_dist or abs(dy) > cell_dist:
                continue
            key = (int(dx / cell_dist) if dx in (cell_dist, -cell_dist, 0.0) else 9,
                   int(dy / cell_dist) if dy in (cell_dist, -cell_dist, 0.0) else 9)
            if key in _NEIGHBOR_OFFSETS:
                table[cell.id][_NEIGHBOR_OFFSETS[key]] = cells[j].id
    return table


# ----------------------------------------------------------------------------- whole scene

def build_scene(scene_name: str, trajectory: np.ndarray, objects: Sequence[SceneObject],
                rng: np.random.Generator, params: ConstructionParams,
                stats: Optional[PoseStats] = None) -> sm.Scene:
    """A KITTI360Pose scene from a trajectory (T, 3) and the scene's objects (in scene order)."""
    short = sm.short_scene_name(scene_name)
    index = ObjectIndex(objects)
    cell_locs = close_locations(sample_locations(trajectory, params.cell_dist), index,
                                params.cell_size / 2)
    pose_locs = close_locations(sample_locations(trajectory, params.pose_dist), index,
                                params.cell_size / 2)
    cells = create_cells(index, cell_locs, short, params) if len(cell_locs) else []
    poses = create_poses(index, pose_locs, cells, rng, params, stats)
    return sm.Scene(name=scene_name, cells=cells, poses=poses,
                    neighbors=neighbor_table(cells, params.cell_dist))
