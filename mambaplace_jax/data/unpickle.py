"""A restricted unpickler for the released KITTI360Pose pickles.

``pickle.load`` runs whatever callables a file names, so the released ``cells/*.pkl`` and
``poses/*.pkl`` are read with an allow-list instead: ``find_class`` resolves only

- the dataset's classes ``Object3d``, ``Cell``, ``Pose``, ``DescriptionBestCell`` and
  ``DescriptionPoseCell`` under either module path the pickles were written with
  (``datapreparation.kitti360.imports``, ``datapreparation.kitti360pose.imports``), mapped to the
  plain attribute-bag stand-ins below (no methods, no ``__setstate__``: BUILD only fills
  ``__dict__``);
- the numpy reconstruction globals of numpy 1.x (``numpy.core...``) and 2.x (``numpy._core...``):
  ``multiarray._reconstruct`` (protocols 0-4), ``numeric._frombuffer`` (protocol 5),
  ``multiarray.scalar``, ``numpy.dtype``, and ``numpy.ndarray`` as a non-callable marker that
  only ``_reconstruct`` accepts;
- what the standard pickler itself emits for protocols 0-2: ``codecs.encode`` (bytes as latin-1
  text; checked to be exactly that), ``copyreg._reconstructor`` (objects under protocols 0/1;
  accepted only for a stand-in class on base ``object``), ``builtins.object`` and the inert
  containers ``set``, ``frozenset``, ``bytearray``.

Any other global is refused with ``UnsafePickleError`` naming it, before it is imported or called,
so nothing from a file is executed. Python 2 names (``__builtin__``, ``copy_reg``) are accepted as
aliases (pickle's fix_imports table), and a refusal names the global both as written and by its
Python 3 name. Persistent ids are refused too. A truncated or otherwise unreadable stream becomes a
``store.DataError`` naming the file.
"""

from __future__ import annotations

import _compat_pickle
import codecs
import copyreg
import io
import os
import pickle

import numpy as np
from numpy._core import multiarray as _np_multiarray
from numpy._core import numeric as _np_numeric

from mambaplace_jax.data.store import DataError

CLASS_MODULES: tuple[str, ...] = ("datapreparation.kitti360.imports",
                                  "datapreparation.kitti360pose.imports")


class _Record:
    """Base of the stand-ins: an attribute bag that shows its class and fields."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}({', '.join(sorted(vars(self)))})"


class Object3d(_Record):
    """Stand-in for ``imports.Object3d`` (id, instance_id, xyz, rgb, label)."""


class Cell(_Record):
    """Stand-in for ``imports.Cell`` (scene_name, id, objects, cell_size, bbox_w)."""


class Pose(_Record):
    """Stand-in for ``imports.Pose`` (pose, pose_w, cell_id, scene_name, descriptions,
    described_by)."""


class DescriptionBestCell(_Record):
    """Stand-in for ``imports.DescriptionBestCell`` (one hint of a pose)."""


class DescriptionPoseCell(_Record):
    """Stand-in for ``imports.DescriptionPoseCell`` (preparation-side hint)."""


STAND_INS: dict[str, type] = {c.__name__: c for c in (
    Object3d, Cell, Pose, DescriptionBestCell, DescriptionPoseCell)}


class UnsafePickleError(DataError):
    """A pickle names a global that is not on the allow-list; nothing of it was run."""

    def __init__(self, file: str, name: str, written: str | None = None):
        self.file, self.record, self.field, self.global_name = str(file), "pickle", "global", name
        shown = repr(name) if written in (None, name) else f"{written!r} (= {name!r})"
        ValueError.__init__(
            self, f"{file}: refused global {shown}: not a KITTI360Pose class or an allowed "
                  "numpy/pickle reconstruction function (nothing from the file was executed)")


class _NdarrayMarker:
    """What ``numpy.ndarray`` resolves to: only an argument of ``_reconstruct``, not callable."""

    def __repr__(self) -> str:
        return "numpy.ndarray"


_NDARRAY = _NdarrayMarker()


def _reconstruct(subtype, shape, dtype):
    if subtype is not _NDARRAY:
        raise pickle.UnpicklingError(f"_reconstruct of {subtype!r}: only numpy.ndarray is allowed")
    return _np_multiarray._reconstruct(np.ndarray, shape, dtype)


def _frombuffer(buf, dtype, shape, order):
    return _np_numeric._frombuffer(buf, dtype, shape, order)


def _scalar(dtype, data=None):
    if not isinstance(dtype, np.dtype):
        raise pickle.UnpicklingError(f"numpy scalar of {dtype!r}: expected a numpy dtype")
    return _np_multiarray.scalar(dtype) if data is None else _np_multiarray.scalar(dtype, data)


def _encode(text, encoding="utf-8", errors="strict"):
    """``codecs.encode`` as the pickler uses it: str -> bytes via latin-1, nothing else."""
    if not isinstance(text, str) or codecs.lookup(encoding).name != "iso8859-1":
        raise pickle.UnpicklingError("codecs.encode is allowed only for latin-1 text")
    return codecs.encode(text, "latin1", errors)


def _reconstructor(cls, base, state):
    """``copyreg._reconstructor`` restricted to the stand-ins on base ``object``."""
    if base is not object or cls not in STAND_INS.values() or state is not None:
        raise pickle.UnpicklingError(
            f"copyreg._reconstructor({cls!r}, {base!r}, ...): only dataset classes on object")
    return copyreg._reconstructor(cls, object, None)


_NUMPY = {"_reconstruct": _reconstruct, "scalar": _scalar, "_frombuffer": _frombuffer}
ALLOWED: dict[tuple[str, str], object] = {
    ("numpy", "ndarray"): _NDARRAY,
    ("numpy", "dtype"): np.dtype,
    **{(f"numpy.{core}.multiarray", n): _NUMPY[n] for core in ("core", "_core")
       for n in ("_reconstruct", "scalar")},
    **{(f"numpy.{core}.numeric", "_frombuffer"): _frombuffer for core in ("core", "_core")},
    ("codecs", "encode"): _encode,
    ("_codecs", "encode"): _encode,
    ("copyreg", "_reconstructor"): _reconstructor,
    ("builtins", "object"): object,
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("builtins", "bytearray"): bytearray,
    **{(m, n): c for m in CLASS_MODULES for n, c in STAND_INS.items()},
}


def python3_name(module: str, name: str) -> tuple[str, str]:
    """The Python 3 name of a global as written by protocols 0-2 (``__builtin__.eval`` ->
    ``builtins.eval``), by pickle's own fix_imports table."""
    if (module, name) in _compat_pickle.NAME_MAPPING:
        return _compat_pickle.NAME_MAPPING[(module, name)]
    return _compat_pickle.IMPORT_MAPPING.get(module, module), name


class RestrictedUnpickler(pickle.Unpickler):
    """``pickle.Unpickler`` whose globals come only from ``ALLOWED`` (see the module docstring)."""

    def __init__(self, file, *, name: str = "<stream>"):
        super().__init__(file, fix_imports=False, encoding="latin1")
        self._name = name

    def find_class(self, module: str, name: str):
        key = python3_name(module, name)
        if key not in ALLOWED:
            raise UnsafePickleError(self._name, ".".join(key), f"{module}.{name}")
        return ALLOWED[key]

    def persistent_load(self, pid):
        raise UnsafePickleError(self._name, f"persistent id {pid!r}")


def _load(f, name: str):
    try:
        return RestrictedUnpickler(f, name=name).load()
    except DataError:
        raise
    except Exception as e:  # any failure of a restricted load means a bad file, never a bug here
        kind = "truncated" if isinstance(e, EOFError) or "truncated" in str(e) else "corrupt"
        raise DataError(name, "pickle", "stream",
                        f"cannot read the pickle ({kind} or not a pickle): "
                        f"{type(e).__name__}: {e}") from None


def restricted_loads(data: bytes, *, name: str = "<bytes>"):
    """Unpickle ``data`` with the allow-list; errors name ``name``."""
    return _load(io.BytesIO(data), name)


def restricted_load(path: str | os.PathLike):
    """Unpickle a file with the allow-list (streamed, not read whole); errors name the file."""
    with open(path, "rb") as f:
        return _load(f, str(path))
