"""The KITTI360Pose scene model: objects, cells, poses and hints, with the dataset's constants.

Semantics follow the released KITTI360Pose pickles (docs/reference.md, A.2-A.5):
- object ``xyz`` is cell-normalized: ``(xyz_world - bbox_w[:3]) / cell_size``, so roughly [0, 1]^3
  (things kept whole may stick out); ``rgb`` is in [0, 1].
- a ``Pose`` belongs to its best cell (``cell_id``); ``pose`` is normalized in that cell, ``pose_w``
  is in metres.
- each pose has exactly 6 hints; a hint is matched when its object was re-found in the best cell.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np

# Class names in index order (docs/reference.md, A.5, CLASS_TO_INDEX); "pad" is the padding object.
CLASSES: tuple[str, ...] = (
    "building", "pole", "traffic light", "traffic sign", "garage", "stop", "smallpole", "lamp",
    "trash bin", "vending machine", "box", "road", "sidewalk", "parking", "wall", "fence",
    "guard rail", "bridge", "tunnel", "vegetation", "terrain", "pad",
)
CLASS_INDEX: dict[str, int] = {name: i for i, name in enumerate(CLASSES)}
PAD_CLASS = CLASS_INDEX["pad"]
# The model's known-class list is alphabetical (docs/reference.md, A.5): the PointNet class head uses it.
KNOWN_CLASSES: tuple[str, ...] = tuple(sorted(CLASSES))
STUFF_CLASSES: frozenset[str] = frozenset({
    "sidewalk", "road", "parking", "wall", "fence", "guard rail", "bridge", "tunnel", "vegetation",
    "terrain",
})
# KITTI-360 semantic label ids of the classes (docs/reference.md, A.5, CLASS_TO_LABEL).
KITTI360_LABEL: dict[str, int] = {
    "building": 11, "pole": 17, "traffic light": 19, "traffic sign": 20, "garage": 34, "stop": 36,
    "smallpole": 37, "lamp": 38, "trash bin": 39, "vending machine": 40, "box": 41, "road": 7,
    "sidewalk": 8, "parking": 9, "wall": 12, "fence": 13, "guard rail": 14, "bridge": 15,
    "tunnel": 16, "vegetation": 21, "terrain": 22,
}

# The 8 colour anchors (docs/reference.md, A.4), in 0..255; "gray" appears twice (index 1 and 4).
COLOR_NAMES: tuple[str, ...] = (
    "dark-green", "gray", "gray-green", "bright-gray", "gray", "black", "green", "beige",
)
COLORS_RGB: np.ndarray = np.array([
    [47.2736, 49.8131, 42.4007],
    [136.3461, 137.0010, 126.0246],
    [87.5131, 91.7279, 80.1256],
    [213.9263, 216.3287, 207.1659],
    [110.4184, 112.9322, 103.7133],
    [27.4857, 28.4130, 25.1881],
    [66.6955, 70.1719, 60.2306],
    [171.0083, 170.1068, 155.0019],
], dtype=np.float64) / 255.0
# Distinct colour words, the vocabulary of hint colour text.
COLOR_WORDS: tuple[str, ...] = tuple(dict.fromkeys(COLOR_NAMES))

DIRECTIONS: tuple[str, ...] = ("on-top", "north", "east", "south", "west")
# Neighbour directions of the ``direction/<scene>.json`` tables (docs/reference.md, A.1).
NEIGHBOR_DIRECTIONS: tuple[str, ...] = (
    "east", "west", "north", "south", "northeast", "northwest", "southeast", "southwest",
)
NUM_HINTS = 6
CELL_SIZE = 30.0
ON_TOP_THRESHOLD = 0.05  # normalized; 1.5 m in a 30 m cell

SPLITS: dict[str, tuple[str, ...]] = {
    "train": ("2013_05_28_drive_0000_sync", "2013_05_28_drive_0002_sync",
              "2013_05_28_drive_0004_sync", "2013_05_28_drive_0006_sync",
              "2013_05_28_drive_0007_sync"),
    "val": ("2013_05_28_drive_0010_sync",),
    "test": ("2013_05_28_drive_0003_sync", "2013_05_28_drive_0005_sync",
             "2013_05_28_drive_0009_sync"),
}


def short_scene_name(scene: str) -> str:
    """``2013_05_28_drive_0003_sync`` -> ``0003``; short names pass through."""
    return scene.split("_")[-2] if scene.endswith("_sync") else scene


def split_of_scene(scene: str) -> str:
    """The official split of a scene name (long ``2013_05_28_drive_00XX_sync`` or short ``00XX``)."""
    for split, scenes in SPLITS.items():
        if short_scene_name(scene) in map(short_scene_name, scenes):
            return split
    raise ValueError(f"scene {scene!r} is not in the KITTI360Pose split table {sorted(SPLITS)}")


def color_index(rgb_mean: np.ndarray) -> int:
    """Nearest colour anchor (L2) to a mean rgb in [0, 1]; index into COLOR_NAMES."""
    d = np.linalg.norm(COLORS_RGB - np.asarray(rgb_mean, np.float64)[None, :], axis=1)
    return int(np.argmin(d))


def color_text(rgb_mean: np.ndarray) -> str:
    return COLOR_NAMES[color_index(rgb_mean)]


def closest_point(xyz: np.ndarray, anchor: np.ndarray) -> np.ndarray:
    """The point of ``xyz`` (N, 3) nearest (3-D) to ``anchor`` (3,); the first one on ties."""
    return xyz[int(np.argmin(np.linalg.norm(xyz - np.asarray(anchor), axis=1)))]


def direction_of(offset_xy: np.ndarray) -> str:
    """Direction word for a vector from an object's closest point to the pose (x/y, normalized).

    Shorter than ON_TOP_THRESHOLD is "on-top"; otherwise the dominant axis decides, and on exact ties
    the later checks (north/south) win, as in the reference.
    """
    dx, dy = float(offset_xy[0]), float(offset_xy[1])
    if np.hypot(dx, dy) < ON_TOP_THRESHOLD:
        return "on-top"
    word = "east" if dx >= 0 else "west"
    if abs(dy) >= abs(dx):
        word = "north" if dy >= 0 else "south"
    return word


@dataclasses.dataclass
class Object3D:
    """One object instance of a cell. ``xyz`` (N, 3) cell-normalized, ``rgb`` (N, 3) in [0, 1]."""

    id: int
    instance_id: int
    label: str
    xyz: np.ndarray
    rgb: np.ndarray

    def center(self) -> np.ndarray:
        return self.xyz.mean(axis=0)

    def color_rgb(self) -> np.ndarray:
        return self.rgb.mean(axis=0)

    def color_text(self) -> str:
        return color_text(self.color_rgb())

    def closest_point(self, pose: np.ndarray) -> np.ndarray:
        """x/y (2,) of the object's point nearest (3-D, as the reference) to the (3,) pose."""
        return closest_point(self.xyz, pose)[:2]


@dataclasses.dataclass
class Cell:
    """A 30 m cubic map cell. ``id`` is ``f"{scene_short}_{idx:05d}"``; ``bbox_w`` (6,) in metres."""

    id: str
    scene_name: str
    objects: list[Object3D]
    bbox_w: np.ndarray
    cell_size: float = CELL_SIZE

    def center_w(self) -> np.ndarray:
        return (self.bbox_w[:3] + self.bbox_w[3:]) / 2.0


@dataclasses.dataclass
class Hint:
    """One described object of a pose (the pickles' DescriptionBestCell).

    Offsets are 2-D, normalized, from the pose cell: ``offset_center`` = pose - object centre,
    ``offset_closest`` = pose - closest point. When matched, ``object_id`` is the object's id in the
    best cell and ``best_offset_*`` are the same offsets measured there; unmatched hints keep
    ``object_id = -1`` and ``best_offset_*`` = None.
    """

    object_instance_id: int
    object_label: str
    object_color_rgb: np.ndarray
    object_color_text: str
    direction: str
    offset_center: np.ndarray
    offset_closest: np.ndarray
    closest_point: np.ndarray
    is_matched: bool
    object_id: int = -1
    best_offset_center: Optional[np.ndarray] = None
    best_offset_closest: Optional[np.ndarray] = None

    def sentence(self) -> str:
        return hint_sentence(self.direction, self.object_color_text, self.object_label)


def hint_sentence(direction: str, color: str, label: str) -> str:
    """The loaders' exact sentence rule (docs/reference.md, A.4)."""
    return f"The pose is {direction} of a {color} {label}."


@dataclasses.dataclass
class Pose:
    """A query position. ``pose`` (3,) normalized in its best cell, ``pose_w`` (3,) in metres."""

    pose: np.ndarray
    pose_w: np.ndarray
    cell_id: str
    scene_name: str
    hints: list[Hint]
    described_by: str = "closest"

    def description(self) -> str:
        return " ".join(h.sentence() for h in self.hints)


@dataclasses.dataclass
class Scene:
    """All cells and poses of one scene, plus the cell-neighbour table (cell id -> dir -> id|None)."""

    name: str
    cells: list[Cell]
    poses: list[Pose]
    neighbors: dict[str, dict[str, Optional[str]]] = dataclasses.field(default_factory=dict)

    @property
    def short_name(self) -> str:
        return short_scene_name(self.name)
