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
            cp = obj.closest_point(pose)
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


def make_city_scene(name="2013_05_28_drive_0000_sync", nx=3, ny=3, objects_per_cell=10,
                    points_per_object=(8, 40), n_poses=12, unmatched_prob=0.2, cell_size=32.0,
                    step=8.0, seed=0) -> sm.Scene:
    """A grid of overlapping cells over one world of objects, with neighbour tables.

    Cells are ``cell_size`` cubes whose min corners lie on a ``step`` grid (nx * ny cells); an
    object belongs (whole) to every cell containing its centre. World coordinates are multiples of
    2^-8 m and the defaults make cell-normalized values exact in float32, so an object re-found in
    a neighbour cell has exactly the same closest-point offset (what PMC tests need). Hints: the 6
    objects of the best cell nearest to the pose by 3-D closest point, offsets from that point;
    a hint is unmatched with probability ``unmatched_prob``.
    """
    rng = np.random.default_rng(seed)
    short = sm.short_scene_name(name)
    q = 2.0 ** -8
    extent = np.array([(nx - 1) * step + cell_size, (ny - 1) * step + cell_size])
    n_world = max(6, int(round(objects_per_cell * extent.prod() / cell_size ** 2)))
    world = []
    for i in range(n_world):
        center = np.append(rng.random(2) * extent, rng.random() * cell_size / 4)
        n = int(rng.integers(points_per_object[0], points_per_object[1] + 1))
        xyz = np.round((center + rng.normal(0, 1.0, (n, 3))) / q) * q
        base = rng.random(3)
        rgb = np.clip(base + rng.normal(0, 0.05, (n, 3)), 0, 1).astype(np.float32)
        world.append((i, sm.CLASSES[int(rng.integers(0, 21))], xyz, rgb))
    cells, grid = [], {}
    for i in range(nx):
        for j in range(ny):
            lo = np.array([i * step, j * step, 0.0])
            objs = []
            for wid, label, xyz, rgb in world:
                c = xyz.mean(axis=0)
                if lo[0] <= c[0] < lo[0] + cell_size and lo[1] <= c[1] < lo[1] + cell_size:
                    objs.append(sm.Object3D(id=len(objs), instance_id=wid, label=label,
                                            xyz=(xyz - lo) / cell_size, rgb=rgb))
            if not objs:
                continue
            grid[i, j] = len(cells)
            cells.append(sm.Cell(id=f"{short}_{len(cells):05d}", scene_name=short, objects=objs,
                                 bbox_w=np.concatenate([lo, lo + cell_size]), cell_size=cell_size))
    offsets = {"east": (1, 0), "west": (-1, 0), "north": (0, 1), "south": (0, -1),
               "northeast": (1, 1), "northwest": (-1, 1), "southeast": (1, -1),
               "southwest": (-1, -1)}
    neighbors = {}
    for (i, j), c in grid.items():
        neighbors[cells[c].id] = {
            d: (cells[grid[i + di, j + dj]].id if (i + di, j + dj) in grid else None)
            for d, (di, dj) in offsets.items()}
    centers = np.array([c.center_w() for c in cells])
    poses = []
    while len(poses) < n_poses:
        pose_w = np.append(np.round(rng.random(2) * extent / q) * q, cell_size / 2)
        c = int(np.argmin(np.linalg.norm(centers - pose_w, axis=1)))
        cell = cells[c]
        if len(cell.objects) < sm.NUM_HINTS:
            continue
        pose = (pose_w - cell.bbox_w[:3]) / cell_size
        cps = [o.xyz[np.argmin(np.linalg.norm(o.xyz - pose, axis=1))] for o in cell.objects]
        dist = [np.linalg.norm(cp - pose) for cp in cps]
        hints = []
        for k in np.argsort(dist, kind="stable")[: sm.NUM_HINTS]:
            obj, cp = cell.objects[k], cps[k]
            off_c, off_cl = (pose - obj.center())[:2], (pose - cp)[:2]
            matched = bool(rng.random() >= unmatched_prob)
            hints.append(sm.Hint(
                object_instance_id=obj.instance_id, object_label=obj.label,
                object_color_rgb=obj.color_rgb(), object_color_text=obj.color_text(),
                direction=sm.direction_of(off_cl), offset_center=off_c, offset_closest=off_cl,
                closest_point=cp[:2], is_matched=matched, object_id=obj.id if matched else -1,
                best_offset_center=off_c if matched else None,
                best_offset_closest=off_cl if matched else None))
        poses.append(sm.Pose(pose=pose, pose_w=pose_w, cell_id=cell.id, scene_name=short,
                             hints=hints, described_by="closest"))
    return sm.Scene(name=name, cells=cells, poses=poses, neighbors=neighbors)


def write_scenes(out_dir, scenes, **kw):
    """Validate and write scene-model Scenes as a dataset directory; returns its path."""
    from mambaplace_jax.data import store

    arrays = []
    for s in scenes:
        a, _ = store.validate(store.scene_to_arrays(s), s.name)
        arrays.append((s.name, a))
    return store.write_dataset(out_dir, arrays, source="test", **kw)
