"""Small hand-made scenes for data-layer tests (no generator needed)."""

import numpy as np

from mambaplace_jax.data import scene as sm


def make_scene(name="2013_05_28_drive_0000_sync", n_cells=2, n_poses=3, seed=0) -> sm.Scene:
    rng = np.random.default_rng(seed)
    short = sm.short_scene_name(name)
    cells = []
    for c in range(n_cells):
        objs = []
        for o in range(6 + c):
            n = int(rng.integers(8, 40))
            label = sm.CLASSES[int(rng.integers(0, 21))]
            objs.append(sm.Object3D(id=o, instance_id=100 + o, label=label,
                                    xyz=rng.random((n, 3)), rgb=rng.random((n, 3)).astype(np.float32)))
        x0 = 10.0 * c
        cells.append(sm.Cell(id=f"{short}_{c:05d}", scene_name=short, objects=objs,
                             bbox_w=np.array([x0, 0, 0, x0 + 30, 30, 30], np.float64)))
    poses = []
    for q in range(n_poses):
        cell = cells[q % n_cells]
        pose = rng.random(3)
        hints = []
        for k in range(sm.NUM_HINTS):
            obj = cell.objects[k]
            cp = obj.closest_point(pose[:2])
            matched = k % 2 == 0
            hints.append(sm.Hint(
                object_instance_id=obj.instance_id, object_label=obj.label,
                object_color_rgb=obj.color_rgb(), object_color_text=obj.color_text(),
                direction=sm.direction_of(pose[:2] - cp), offset_center=pose[:2] - obj.center()[:2],
                offset_closest=pose[:2] - cp, closest_point=cp, is_matched=matched,
                object_id=obj.id if matched else -1,
                best_offset_center=(pose[:2] - obj.center()[:2]) if matched else None,
                best_offset_closest=(pose[:2] - cp) if matched else None))
        poses.append(sm.Pose(pose=pose, pose_w=cell.bbox_w[:3] + pose * 30, cell_id=cell.id,
                             scene_name=short, hints=hints, described_by="closest"))
    neighbors = {cells[0].id: {d: None for d in sm.NEIGHBOR_DIRECTIONS}}
    if n_cells > 1:
        neighbors[cells[0].id]["east"] = cells[1].id
    return sm.Scene(name=name, cells=cells, poses=poses, neighbors=neighbors)
