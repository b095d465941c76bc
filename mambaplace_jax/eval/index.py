"""The cell-embedding index of a map, saved on disk, and top-k search over it in blocks.

A ``CellIndex`` holds the coarse embedding of every cell of one split of a map (the retrieval
database ``embed.embed_cells`` computes) with the cells' scene and id, and the key it was built
under:

* the model: the coarse checkpoint's ``stage``, ``step`` and ``digest`` (the sha256 of the step's
  ``checksums.json``, which lists the size and sha256 of every file of the step, the stored
  config included; for a step saved before checksums existed, of its files' names, sizes and
  contents);
* the map: the sha256 of the dataset's ``manifest.json`` (which lists the sha256 of every data
  file) and the split.

A changed model or map gives another key, and the index is rebuilt.

File format (``save`` / ``load``): one uncompressed ``.npz`` read with ``allow_pickle=False``
(plain arrays only): ``embeddings`` (C, D) float32, ``cell_id`` (C,) str, ``cell_scene`` (C,)
int32, ``scene_names`` (S,) str and ``meta``, a JSON string with the format name and version,
the key, C, D and the sha256 of the embedding bytes. It is written to a temporary file in the
same folder, flushed and renamed over the old one (``os.replace``), so a reader sees the old
index or the new one, never half of one. ``load`` refuses (``CorruptIndexError``) anything it
cannot read completely or that does not check out (zip CRCs, the embedding digest, shapes,
non-finite values); the ``Localizer`` then rebuilds it with a warning.

Search (``top_k``): scores are dot products of the (L2-normalized) embeddings; the cells are
scanned in blocks of ``block`` rows, so the memory beyond the index is O(Q x block) whatever
the number of cells. Results are exactly those of a full stable sort of the scores, best
first: **ties are broken by the lower cell index** (as ``metrics.top_k_cells``), and ``-0.0``
ties ``+0.0``. Two backends:

* ``numpy`` (the default on CPU): a float ``argpartition`` picks each block's k candidates; they
  are packed with their cell index into one ``uint64`` sort key (the float's order-preserving
  bit pattern, then the complemented index) and merged with the running best k, so the result
  is exactly the stable-sort top k without a full sort (a row with another cell tied with its
  k-th candidate is keyed whole);
* ``jax`` (the default on GPU / TPU): the index is sharded over a 1-D mesh of all local devices
  (``parallel.data_mesh``), each device scans its contiguous shard in blocks with
  ``lax.top_k`` (which keeps the lower index of equal values first) at full float32 precision,
  and the per-device candidates are merged on the host by a stable sort.

The two backends compute the scores with different kernels, so two cells whose scores differ
by a rounding error may come out in either order; exactly equal scores never do.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import zipfile
from pathlib import Path
from typing import Optional

import numpy as np

from mambaplace_jax import workdir as wdlayout
from mambaplace_jax.checkpointing import CHECKSUMS
from mambaplace_jax.data import store
from mambaplace_jax.files import sha256_file, write_atomic

FORMAT = "mambaplace-cell-index"
VERSION = 1
INDEX_DIR = "index"  # under the work dir
DEFAULT_BLOCK = 16384  # cells per block: 64 queries x 16k cells of float32 scores = 4 MiB
_ARRAYS = ("embeddings", "cell_id", "cell_scene", "scene_names", "meta")


class CorruptIndexError(Exception):
    """An index file that cannot be read completely or does not check out (internal: the
    ``Localizer`` rebuilds it with a warning)."""


# ----------------------------------------------------------------------------- keys

def checkpoint_digest(step_dir: str | os.PathLike) -> str:
    """sha256 of a checkpoint step: of its ``checksums.json``, else of every file (names,
    sizes, contents) for a step saved before checksums existed."""
    d = Path(step_dir)
    if (d / CHECKSUMS).is_file():
        return sha256_file(d / CHECKSUMS)
    h = hashlib.sha256()
    for p in sorted(d.rglob("*")):
        if p.is_file():
            h.update(f"{p.relative_to(d).as_posix()}\0{p.stat().st_size}\0".encode())
            h.update(sha256_file(p).encode())
    return h.hexdigest()


def model_key(workdir: str | os.PathLike, stage_model) -> dict:
    """``{"stage", "step", "digest"}`` of a restored ``StageModel`` of ``workdir``."""
    step_dir = wdlayout.checkpoint_dir(workdir, stage_model.stage) / str(stage_model.step)
    return {"stage": stage_model.stage, "step": int(stage_model.step),
            "digest": checkpoint_digest(step_dir)}


def map_key(map_dir: str | os.PathLike, split: str) -> dict:
    """``{"manifest_sha256", "split"}`` of a dataset folder."""
    return {"manifest_sha256": sha256_file(Path(map_dir) / store.MANIFEST), "split": split}


def default_path(workdir: str | os.PathLike, map_dir: str | os.PathLike, split: str) -> Path:
    """``W/index/<map folder name>-<split>-<8 hex of the map's absolute path>.npz``: one file
    per map folder and split (its key says which model and map contents it holds)."""
    m = Path(map_dir).absolute()
    name = re.sub(r"[^A-Za-z0-9._-]+", "_", m.name)[:64] or "map"
    tag = hashlib.sha256(str(m).encode()).hexdigest()[:8]
    return Path(workdir) / INDEX_DIR / f"{name}-{split}-{tag}.npz"


# ----------------------------------------------------------------------------- the index

@dataclasses.dataclass
class CellIndex:
    """Cell embeddings of one map split and who they belong to.

    Attributes (C cells, D embedding width, S scenes):
      embeddings: (C, D) float32, C-contiguous, in the split's cell order.
      cell_id: (C,) str; cell_scene: (C,) int32 index into ``scene_names``.
      scene_names: list of S scene names.
      key: ``{"model": model_key(...), "map": map_key(...)}`` (empty for an ad-hoc index).
      path: the file it was loaded from or saved to, if any.
    """

    embeddings: np.ndarray
    cell_id: np.ndarray
    cell_scene: np.ndarray
    scene_names: list
    key: dict = dataclasses.field(default_factory=dict)
    path: Optional[Path] = None
    _device: dict = dataclasses.field(default_factory=dict, repr=False)

    def __post_init__(self):
        self.embeddings = np.ascontiguousarray(self.embeddings, np.float32)
        if self.embeddings.ndim != 2:
            raise ValueError(f"embeddings must be (cells, dim), got {self.embeddings.shape}")
        self.cell_id = np.asarray(self.cell_id).astype(str)
        self.cell_scene = np.asarray(self.cell_scene, np.int32)
        self.scene_names = [str(s) for s in self.scene_names]
        c = len(self.embeddings)
        if self.cell_id.shape != (c,) or self.cell_scene.shape != (c,):
            raise ValueError(f"{c} embeddings but {self.cell_id.shape} cell ids and "
                             f"{self.cell_scene.shape} cell scenes")

    @property
    def num_cells(self) -> int:
        return int(self.embeddings.shape[0])

    @property
    def dim(self) -> int:
        return int(self.embeddings.shape[1])

    def search(self, queries: np.ndarray, k: int, *, block: int = DEFAULT_BLOCK,
               backend: str = "auto") -> tuple[np.ndarray, np.ndarray]:
        """``top_k(queries, self.embeddings, k)``; the device copy of the index (jax backend)
        is made once and kept."""
        return top_k(queries, self.embeddings, k, block=block, backend=backend,
                     _device_cache=self._device)


def save(index: CellIndex, path: str | os.PathLike) -> Path:
    """Write ``index`` to ``path`` atomically (``files.write_atomic``); creates the folder.
    Returns the path."""
    path = Path(path)
    emb = index.embeddings
    if not np.isfinite(emb).all():
        raise ValueError("refusing to save an index with non-finite embeddings")
    meta = {"format": FORMAT, "version": VERSION, "key": index.key, "num_cells": index.num_cells,
            "dim": index.dim, "embeddings_sha256": hashlib.sha256(emb.tobytes()).hexdigest()}
    path.parent.mkdir(parents=True, exist_ok=True)

    def write(f):
        np.savez(f, embeddings=emb, cell_id=index.cell_id, cell_scene=index.cell_scene,
                 scene_names=np.asarray(index.scene_names, dtype=str),
                 meta=np.asarray(json.dumps(meta, sort_keys=True)))

    write_atomic(path, write)
    index.path = path
    return path


def read_meta(path: str | os.PathLike) -> dict:
    """The ``meta`` JSON of an index file (CorruptIndexError if it has none)."""
    try:
        z = np.load(path, allow_pickle=False)
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise CorruptIndexError(f"{path}: not an index file (a single array)")
        with z:
            return json.loads(str(z["meta"][()]))
    except CorruptIndexError:
        raise
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, UnicodeError) as e:
        raise CorruptIndexError(f"{path}: not a readable index ({type(e).__name__})") from None


def load(path: str | os.PathLike) -> CellIndex:
    """Read and check an index file completely.

    Raises:
      FileNotFoundError: no such file.
      CorruptIndexError: anything else that is wrong with it (see the module docstring).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(str(path))
    try:
        z = np.load(path, allow_pickle=False)
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise CorruptIndexError(f"{path}: not an index file (a single array)")
        with z:
            if sorted(z.files) != sorted(_ARRAYS):
                raise CorruptIndexError(f"{path}: not an index file (arrays {sorted(z.files)})")
            arrays = {name: z[name] for name in _ARRAYS}  # reads (and CRC-checks) every member
        meta = json.loads(str(arrays["meta"][()]))
    except CorruptIndexError:
        raise
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, UnicodeError) as e:
        # ValueError includes an object array refused by allow_pickle=False and bad JSON
        raise CorruptIndexError(f"{path}: unreadable ({type(e).__name__})") from None
    emb = arrays["embeddings"]
    problems = []
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        problems.append("not a mambaplace cell index")
    elif meta.get("version") != VERSION:
        problems.append(f"format version {meta.get('version')!r}, this code reads {VERSION}")
    elif emb.dtype != np.float32 or emb.ndim != 2 or emb.shape != (meta.get("num_cells"),
                                                                  meta.get("dim")):
        problems.append(f"embeddings {emb.dtype} {emb.shape}, the header says "
                        f"({meta.get('num_cells')}, {meta.get('dim')})")
    elif hashlib.sha256(np.ascontiguousarray(emb).tobytes()).hexdigest() != \
            meta.get("embeddings_sha256"):
        problems.append("the embeddings do not match their sha256")
    elif not np.isfinite(emb).all():
        problems.append("non-finite embeddings")
    elif (arrays["cell_id"].shape != (len(emb),) or arrays["cell_scene"].shape != (len(emb),)
          or arrays["cell_id"].dtype.kind != "U" or arrays["scene_names"].dtype.kind != "U"
          or arrays["cell_scene"].dtype.kind not in "iu"
          or (len(emb) and not 0 <= int(arrays["cell_scene"].min())
              <= int(arrays["cell_scene"].max()) < len(arrays["scene_names"]))):
        problems.append("cell ids / scenes do not fit the embeddings")
    if problems:
        raise CorruptIndexError(f"{path}: {problems[0]}")
    return CellIndex(embeddings=emb, cell_id=arrays["cell_id"], cell_scene=arrays["cell_scene"],
                     scene_names=list(arrays["scene_names"]), key=meta.get("key", {}), path=path)


# ----------------------------------------------------------------------------- top-k

def _sort_keys(scores: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """uint64 keys, larger = better, of float32 scores of the cells ``cells`` (global indices,
    broadcast against ``scores``): the score's order-preserving bit pattern above the
    complemented cell index, so equal scores order by the lower index."""
    s = np.asarray(scores, np.float32) + np.float32(0.0)  # -0.0 -> +0.0: zeros tie
    u = s.view(np.uint32)
    ordered = np.where(u & np.uint32(0x80000000), ~u, u | np.uint32(0x80000000))
    idx = np.uint64(0xFFFFFFFF) - np.asarray(cells, np.uint64)
    return (ordered.astype(np.uint64) << np.uint64(32)) | idx


def _decode(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    idx = (np.uint64(0xFFFFFFFF) - (keys & np.uint64(0xFFFFFFFF))).astype(np.int64)
    ordered = (keys >> np.uint64(32)).astype(np.uint32)
    u = np.where(ordered & np.uint32(0x80000000), ordered & np.uint32(0x7FFFFFFF), ~ordered)
    return idx, u.view(np.float32)


def _best(keys: np.ndarray, k: int) -> np.ndarray:
    """The k largest keys per row (unordered)."""
    if keys.shape[1] <= k:
        return keys
    part = np.argpartition(~keys, k - 1, axis=1)[:, :k]
    return np.take_along_axis(keys, part, axis=1)


def _block_best(scores: np.ndarray, first: int, k: int) -> np.ndarray:
    """Keys (Q, min(k, B)) of the k best cells of one block of scores (Q, B) (cells
    ``first ..``), exactly by the stable-sort rule.

    A float ``argpartition`` selects k candidates; when no other cell of a row scores as much
    as its k-th candidate, they are exactly the k best and only they get keys. Rows with such
    ties at the boundary take the exact path: keys for the whole row."""
    b = scores.shape[1]
    cells = first + np.arange(b, dtype=np.uint64)
    if b <= k:
        return _sort_keys(scores, cells)
    s = scores + np.float32(0.0)
    part = np.argpartition(s, b - k, axis=1)[:, b - k:]  # column 0: the k-th largest
    picked = np.take_along_axis(s, part, axis=1)
    tied = (s >= picked[:, :1]).sum(axis=1) > k
    keys = _sort_keys(picked, first + part.astype(np.uint64))
    if tied.any():
        keys[tied] = _best(_sort_keys(s[tied], cells), k)
    return keys


def _top_k_numpy(queries, emb, k, block):
    q = len(queries)
    best = np.zeros((q, 0), np.uint64)
    for first in range(0, len(emb), block):
        blk = emb[first:first + block]
        # one query: a matrix-vector product over the rows (faster than the (1, D) @ (D, B) form)
        scores = (blk @ queries[0])[None] if q == 1 else queries @ blk.T
        best = _best(np.concatenate([best, _block_best(scores, first, k)], axis=1), k)
    return _decode(~np.sort(~best, axis=1))  # descending


def _jax_search_fn(mesh, n_local: int, block: int, k: int, num_cells: int):
    import jax
    import jax.numpy as jnp
    from jax import lax
    from jax.sharding import PartitionSpec as P

    nblocks = n_local // block
    kk = min(k, block)

    def shard(emb, queries):
        base = lax.axis_index("data") * n_local
        blocks = emb.reshape(nblocks, block, emb.shape[-1])
        qn = queries.shape[0]

        def step(carry, xs):
            vals, ids = carry
            b, blk = xs
            s = lax.dot_general(queries, blk, (((1,), (1,)), ((), ())),
                                precision=lax.Precision.HIGHEST,
                                preferred_element_type=jnp.float32)
            gidx = base + b * block + jnp.arange(block, dtype=jnp.int32)
            s = jnp.where(gidx[None] < num_cells, s, -jnp.inf)
            s = jnp.where(s == 0, jnp.float32(0), s)  # -0.0 ties +0.0
            bv, bi = lax.top_k(s, kk)
            # running candidates first: on equal scores lax.top_k keeps the lower position,
            # which holds the lower cell index
            v = jnp.concatenate([vals, bv], axis=1)
            i = jnp.concatenate([ids, gidx[bi]], axis=1)
            tv, ti = lax.top_k(v, k)
            return (tv, jnp.take_along_axis(i, ti, axis=1)), None

        init = (jnp.full((qn, k), -jnp.inf, jnp.float32),
                jnp.full((qn, k), np.iinfo(np.int32).max, jnp.int32))
        (vals, ids), _ = lax.scan(step, init, (jnp.arange(nblocks, dtype=jnp.int32), blocks))
        return vals[None], ids[None]

    fn = jax.shard_map(shard, mesh=mesh, in_specs=(P("data", None), P()),
                       out_specs=(P("data"), P("data")), check_vma=False)
    return jax.jit(fn)


def _top_k_jax(queries, emb, k, block, cache):
    import jax
    from jax.sharding import NamedSharding, PartitionSpec as P

    from mambaplace_jax.parallel import data_mesh

    n_dev = len(jax.local_devices())
    mesh = data_mesh(n_dev)
    c = len(emb)
    per_dev = -(-c // n_dev)
    block = max(1, min(block, per_dev))
    n_local = -(-per_dev // block) * block
    dev_key = ("emb", tuple(d.id for d in mesh.devices.flat), block)
    if dev_key not in cache:
        cache.clear()  # one device copy at a time
        padded = np.zeros((n_local * n_dev, emb.shape[1]), np.float32)
        padded[:c] = emb
        cache[dev_key] = jax.device_put(padded, NamedSharding(mesh, P("data", None)))
    fn_key = ("fn", dev_key, k, c)
    if fn_key not in cache:
        cache[fn_key] = _jax_search_fn(mesh, n_local, block, k, c)
    vals, ids = cache[fn_key](cache[dev_key], jax.device_put(
        np.asarray(queries, np.float32), NamedSharding(mesh, P())))
    vals, ids = np.asarray(vals), np.asarray(ids).astype(np.int64)  # (n_dev, Q, k)
    vals = np.concatenate(list(vals), axis=1)  # device order = cell order
    ids = np.concatenate(list(ids), axis=1)
    order = np.argsort(-vals, axis=1, kind="stable")[:, :k]
    return np.take_along_axis(ids, order, axis=1), np.take_along_axis(vals, order, axis=1)


def default_backend() -> str:
    """``numpy`` on CPU, ``jax`` (all local devices) on GPU / TPU."""
    import jax

    return "numpy" if jax.default_backend() == "cpu" else "jax"


def top_k(queries: np.ndarray, embeddings: np.ndarray, k: int, *, block: int = DEFAULT_BLOCK,
          backend: str = "auto", _device_cache: Optional[dict] = None
          ) -> tuple[np.ndarray, np.ndarray]:
    """The k best cells per query, best first, scanning ``embeddings`` in blocks.

    Args:
      queries: (Q, D) float32 text embeddings.
      embeddings: (C, D) float32 cell embeddings.
      k: how many (at most C are returned).
      block: cells per block (memory beyond the inputs is O(Q x block)).
      backend: ``numpy``, ``jax`` or ``auto`` (``default_backend()``).

    Returns:
      (indices (Q, k) int64, scores (Q, k) float32): the same as
      ``np.argsort(-(queries @ embeddings.T), kind="stable")[:, :k]`` and those scores, ties
      broken by the lower cell index.
    """
    queries = np.atleast_2d(np.asarray(queries, np.float32))
    embeddings = np.asarray(embeddings, np.float32)
    if queries.ndim != 2 or embeddings.ndim != 2 or queries.shape[1] != embeddings.shape[1]:
        raise ValueError(f"queries {queries.shape} and embeddings {embeddings.shape} do not fit")
    if k < 1 or block < 1:
        raise ValueError(f"k and block must be >= 1, got {k}, {block}")
    if len(embeddings) >= 1 << 31:
        raise ValueError("an index holds fewer than 2**31 cells")
    k = min(int(k), len(embeddings))
    if k == 0 or len(queries) == 0:
        return np.zeros((len(queries), k), np.int64), np.zeros((len(queries), k), np.float32)
    backend = default_backend() if backend == "auto" else backend
    if backend == "numpy":
        return _top_k_numpy(queries, embeddings, k, int(block))
    if backend == "jax":
        return _top_k_jax(queries, embeddings, k, int(block),
                          _device_cache if _device_cache is not None else {})
    raise ValueError(f"unknown backend {backend!r}; choose numpy, jax or auto")
