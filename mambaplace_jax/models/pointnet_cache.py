"""Frozen PointNet++ object features (``train.pointnet_freeze``), computed once and kept on disk.

With a frozen PointNet++ an object's ``features2`` is a fixed function of its points
(``object_encoder.frozen_pointnet_features``: eval-mode BatchNorm, FPS from point 0, the object
its own group), so the coarse stage's training batches read it from a table instead of running
PointNet++, the cost that dominates a ``paper``-size CPU step.

What is cached: for every object of one split, in global object order, ``features2`` of one fixed
draw of ``num_points`` points (``batching.sample_points`` with ``np.random.default_rng(seed)``,
drawn ``batch_size`` objects at a time from that one generator, which gives the same points as
one draw over all objects). Colours are zeros when colour is not an object feature, as the object
encoder feeds PointNet++.

Layout on disk::

    cache_dir/pointnet-<key>.npz   features (N, 256) float32, row o = global object o of the split
                                   identity () str, the JSON the key is the sha256 of
                                   checksum (32,) uint8 = sha256 of identity and features

The identity names everything the features depend on: the format version, the sha256 of every
PointNet++ variable actually used (path, dtype, shape and bytes: weights and BatchNorm
statistics), the dataset directory's ``manifest.json`` sha256 (it lists every data file's sha256,
so any data change changes it), the split and its object count, ``num_points``, the sampling seed
and whether colours are fed. The file is written to a temp file and ``os.replace``d into place
(``files.write_atomic``), read whole and verified (checksum, identity, shape) before any row is
used; a file that fails is renamed ``*.corrupt`` with a warning and recomputed. Plain numpy
(``allow_pickle=False``).

Unlike training without the cache, PointNet++ sees one fixed, unflipped draw per object: the
coarse training batches redraw points every batch and flip x / y (``train.coarse.flip_poses``),
which now reach only the other object features (position, colour, count). The fine stage and
evaluation run the frozen PointNet++ on the fly on their own points.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from tqdm.auto import tqdm

from mambaplace_jax.data import store
from mambaplace_jax.data.batching import sample_points
from mambaplace_jax.data.split_view import SplitData
from mambaplace_jax.files import arrays_sha256, sha256_file, write_atomic
from mambaplace_jax.nn.pointnet import PointNet2

from .object_encoder import POINTNET_DIM, frozen_pointnet_features

log = logging.getLogger(__name__)

FORMAT_VERSION = 1


def pointnet_sha256(pointnet: PointNet2) -> str:
    """sha256 over every variable of ``pointnet`` (parameters and BatchNorm statistics): each
    one's path, dtype, shape and bytes, in tree order."""
    h = hashlib.sha256()
    for path, leaf in jax.tree_util.tree_flatten_with_path(nnx.state(pointnet))[0]:
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(f"{jax.tree_util.keystr(path)}|{a.dtype.str}|{a.shape}\n".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def manifest_sha256(dataset_dir: str | os.PathLike) -> str:
    """sha256 of a dataset directory's ``manifest.json`` (which lists every file's sha256)."""
    path = Path(dataset_dir) / store.MANIFEST
    if not path.is_file():
        raise ValueError(f"{dataset_dir} is not a dataset directory (no {store.MANIFEST})")
    return sha256_file(path)


def _checksum(*arrays: np.ndarray) -> np.ndarray:
    return np.frombuffer(arrays_sha256(*arrays), np.uint8)


class CorruptCacheError(ValueError):
    """A cache file is unreadable, fails its checksum or does not hold what its name says."""


class PointNetFeatureCache:
    """The frozen ``features2`` of every object of one split, computed once per identity.

    Args:
      cache_dir: directory of the cache files (created if needed).
      pointnet: the PointNet++ whose features are cached (its variables enter the key).
      data: the split's objects; ``dataset_dir`` the directory ``data`` was loaded from.
      num_points: points drawn per object (``config.data.num_points``).
      seed: seed of the one fixed draw.
      color: feed the objects' colours (False: zeros, when colour is not an object feature).
      batch_size: objects per jitted PointNet++ call (the last call is padded: one compile).

    Attributes:
      identity: what the key hashes; path: the cache file.
      hit: after ``features()``, whether the file was read (False: computed now).
      seconds: wall time of the last ``features()``.
      num_computed: objects run through PointNet++ by this instance; num_calls: jitted calls.
    """

    def __init__(self, cache_dir: str | os.PathLike, pointnet: PointNet2, data: SplitData,
                 dataset_dir: str | os.PathLike, *, num_points: int, seed: int,
                 color: bool = True, batch_size: int = 256):
        if num_points < 1 or batch_size < 1:
            raise ValueError(f"need num_points >= 1 and batch_size >= 1, got {num_points}, "
                             f"{batch_size}")
        self.pointnet, self.data = pointnet, data
        self.num_points, self.seed, self.color, self.batch_size = num_points, seed, color, batch_size
        self.num_objects = len(data.obj_label)
        self.identity = {
            "format_version": FORMAT_VERSION,
            "pointnet_sha256": pointnet_sha256(pointnet),
            "manifest_sha256": manifest_sha256(dataset_dir),
            "split": data.split,
            "num_objects": self.num_objects,
            "num_points": num_points,
            "seed": seed,
            "color": color,
        }
        self._identity_json = json.dumps(self.identity, sort_keys=True)
        key = hashlib.sha256(self._identity_json.encode()).hexdigest()[:24]
        self.directory = Path(cache_dir)
        self.path = self.directory / f"pointnet-{key}.npz"
        self.hit: bool | None = None
        self.seconds = 0.0
        self.num_computed = 0
        self.num_calls = 0

    def features(self) -> np.ndarray:
        """(N, 256) float32, row ``o`` for global object ``o``: read from the file when it is
        there and verifies, else computed and written."""
        t0 = time.perf_counter()
        out = None
        if self.path.exists():
            try:
                out = self._load()
            except CorruptCacheError as e:
                corrupt = self.path.with_name(self.path.name + ".corrupt")
                log.warning("PointNet++ feature cache: %s is corrupt (%s); moved aside to %s, "
                            "the features are recomputed", self.path, e, corrupt)
                os.replace(self.path, corrupt)
        self.hit = out is not None
        if out is None:
            out = self._compute()
            self._write(out)
        self.seconds = time.perf_counter() - t0
        return out

    # -- disk ------------------------------------------------------------------------------

    def _load(self) -> np.ndarray:
        try:
            with np.load(self.path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in ("features", "identity", "checksum")}
        except Exception as e:  # noqa: BLE001 - any unreadable file is corrupt
            raise CorruptCacheError(f"unreadable: {e}") from e
        feats, identity = arrays["features"], arrays["identity"]
        if not np.array_equal(arrays["checksum"], _checksum(identity, feats)):
            raise CorruptCacheError("checksum mismatch")
        if identity.shape != () or str(identity) != self._identity_json:
            raise CorruptCacheError("it was computed for another identity")
        want = (self.num_objects, POINTNET_DIM)
        if feats.shape != want or feats.dtype != np.float32:
            raise CorruptCacheError(f"features {feats.dtype}{feats.shape}, expected float32{want}")
        return feats

    def _write(self, feats: np.ndarray) -> None:
        identity = np.array(self._identity_json)
        checksum = _checksum(identity, feats)
        self.directory.mkdir(parents=True, exist_ok=True)
        write_atomic(self.path, lambda f: np.savez(f, features=feats, identity=identity,
                                                   checksum=checksum))

    # -- compute ---------------------------------------------------------------------------

    def _compute(self) -> np.ndarray:
        graphdef, state = nnx.split(self.pointnet)
        n = self.num_objects
        size = max(1, min(self.batch_size, n))  # a split smaller than a batch: no padding
        rng = np.random.default_rng(self.seed)
        out = np.zeros((n, POINTNET_DIM), np.float32)
        bar = tqdm(total=n, desc="PointNet++ features", unit="obj", disable=n <= size, leave=False)
        for start in range(0, n, size):
            objects = np.arange(start, min(start + size, n))
            xyz, rgb = sample_points(self.data, objects, self.num_points, rng)
            if not self.color:
                rgb = np.zeros_like(rgb)
            pad = size - len(objects)  # repeat the last object: a fixed shape, rows dropped
            xyz, rgb = (np.concatenate([a, np.repeat(a[-1:], pad, 0)]) for a in (xyz, rgb))
            f2 = _encode(graphdef, state, jnp.asarray(xyz), jnp.asarray(rgb))
            out[start:start + len(objects)] = np.asarray(f2)[:len(objects)]
            self.num_calls += 1
            self.num_computed += len(objects)
            bar.update(len(objects))
        bar.close()
        return out


@functools.partial(jax.jit, static_argnums=0)
def _encode(graphdef, state, xyz: jax.Array, rgb: jax.Array) -> jax.Array:
    """The frozen ``features2`` of (N, P, 3) objects; one compile per graph and shape, shared by
    every cache of the process."""
    return frozen_pointnet_features(nnx.merge(graphdef, state), xyz, rgb)


class ObjectPointNetFeatures:
    """Batch transform adding ``object_pointnet`` (B, M, 256) float32: the cached ``features2``
    of each slot's global object (``object_index``), zeros for padding slots (-1).

    The object encoder then skips PointNet++ (``ObjectEncoder``), so the points (``xyz``,
    ``rgb``: 11 MB per batch of 64 x 28 x 256) are dropped rather than sent to the device;
    meant for the coarse stage's training batches, whose ``object_index`` are objects of the
    cached split.
    """

    def __init__(self, features: np.ndarray):
        if features.ndim != 2 or features.shape[1] != POINTNET_DIM:
            raise ValueError(f"features must be (N, {POINTNET_DIM}), got {features.shape}")
        self.features = features

    def __call__(self, batch: dict) -> dict:
        idx = np.asarray(batch["object_index"])
        if idx.size and idx.max() >= len(self.features):
            raise ValueError(f"object_index {int(idx.max())} is outside the {len(self.features)} "
                             "cached objects: the batch is not of the cached split")
        out = self.features[np.maximum(idx, 0)]
        out[idx < 0] = 0.0
        kept = {k: v for k, v in batch.items() if k not in ("xyz", "rgb")}
        return {**kept, "object_pointnet": out}
