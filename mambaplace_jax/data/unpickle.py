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
  ``multiarray.scalar``, ``numpy.dtype`` (a plain type code such as ``'f8'``), and
  ``numpy.ndarray`` as a non-callable marker that only ``_reconstruct`` accepts;
- what the standard pickler itself emits for protocols 0-2: ``codecs.encode`` (bytes as latin-1
  text; checked to be exactly that), ``copyreg._reconstructor`` (objects under protocols 0/1;
  accepted only for a stand-in class on base ``object``), ``builtins.object`` and the inert
  containers ``set``, ``frozenset`` (of hash-safe members) and ``bytearray`` (from bytes or
  latin-1 text, never from a size).

Any other global is refused with ``UnsafePickleError`` naming it, before it is imported or called,
so nothing from a file is executed. Python 2 names (``__builtin__``, ``copy_reg``) are accepted as
aliases (pickle's fix_imports table), and a refusal names the global both as written and by its
Python 3 name. Persistent ids are refused too. A truncated or otherwise unreadable stream becomes a
``store.DataError`` naming the file.

Bounded expansion. A pickle can describe far more than its own size (a 31-byte file calling
``bytearray(800000000)``; 20,000 cells that all reference one memoized object; poses sharing one
huge hint list), so the stream is run by the pure-Python ``pickle._Unpickler`` with these opcodes
replaced (about 5x slower than the C unpickler, which cannot be instrumented):

- a memo reference (GET / BINGET / LONG_BINGET, and DUP) is charged the full size of what it
  fetches, counted as a tree (shared parts once per path), against a budget of ``MAX_EXPANSION``
  times the file size plus ``EXPANSION_SLACK_BYTES``; a fetched object is frozen (APPEND, SETITEM,
  ADDITEMS or BUILD on it is refused), so it cannot grow after it was charged, and no cycle can be
  built. Everything else an opcode builds comes from bytes it reads, so the tree the importer walks
  is at most the file size plus the budget;
- every allowed reconstruction function charges what it allocates, and no single bytes /
  bytearray / str / array may exceed ``MAX_BUFFER_BYTES``; ``bytearray(n)`` (a size instead of
  data), object arrays and structured dtypes are refused; a length that claims more bytes than the
  file has left is refused before anything is allocated;
- BUILD fills only a stand-in's ``__dict__`` (str keys), a numpy array or a plain dtype; NEWOBJ
  creates only stand-ins; APPEND(S) / SETITEM(S) / ADDITEMS only fill a list / dict / set; dict
  keys and set members must be of types whose hashes a file cannot make collide (str, bytes,
  small ints, None, bool, stand-ins), so no dict or set becomes quadratic;
- ``MemoryError`` becomes a ``DataError`` naming the file.
"""

from __future__ import annotations

import _compat_pickle
import codecs
import contextvars
import copyreg
import io
import os
import pickle
import struct
from typing import Optional

import numpy as np
from numpy._core import multiarray as _np_multiarray
from numpy._core import numeric as _np_numeric

from mambaplace_jax.errors import DataError, one_line

CLASS_MODULES: tuple[str, ...] = ("datapreparation.kitti360.imports",
                                  "datapreparation.kitti360pose.imports")

# ----------------------------------------------------------------------------- limits
# Where the numbers come from (the released files are not in this repository, so these are
# estimates with wide margins, not measurements): the largest single buffer of a released pickle
# is one object's point array (xyz, at most 24 bytes a point). An object is cropped to one 30 m
# cell, so even a building stays of the order of 10^5 points (a few MB); 256 MiB (~11 million
# float64 points) leaves a wide margin. A faithful pickle reads every array from its own bytes and
# shares nothing between records, so what memo references and reconstruction calls add is small:
# measured on pickles of realistic scenes (tests/test_data_safety.py), at most ~1.8x the file size
# for protocols 0-2 (the latin-1 copies of the array bytes) and ~1.4x for protocols 3-5. 8x the
# file size plus 16 MiB leaves room for that several times over, while no file can make the
# importer walk or copy more than ~9x its size.
MAX_BUFFER_BYTES = 256 << 20  # one bytes / bytearray / str / numpy array
MAX_EXPANSION = 8  # memo references + reconstruction copies, per byte of the file
EXPANSION_SLACK_BYTES = 16 << 20  # ... plus this, so that tiny files work too
_MAX_MEMO_INDEX = 1 << 32  # the pickler numbers memo entries 0, 1, 2, ...
_MAX_HASH_INT = (1 << 61) - 1  # ints below this hash to themselves (no crafted collisions)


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
_STAND_IN_TYPES = frozenset(STAND_INS.values())


class UnsafePickleError(DataError):
    """A pickle names a global that is not on the allow-list; nothing of it was run."""

    def __init__(self, file: str, name: str, written: str | None = None):
        self.file, self.record, self.field, self.global_name = str(file), "pickle", "global", name
        shown = repr(name) if written in (None, name) else f"{written!r} (= {name!r})"
        ValueError.__init__(
            self, f"{file}: refused global {shown}: not a KITTI360Pose class or an allowed "
                  "numpy/pickle reconstruction function (nothing from the file was executed)")


class PickleLimitError(DataError):
    """A pickle would build more than the import limits allow (see the module docstring)."""

    def __init__(self, file: str, what: str, message: str):
        super().__init__(file, "pickle", what, message + "; a KITTI360Pose file never needs "
                         "this: the file is corrupt or crafted to exhaust memory")


class _Budget:
    """What one load may still add beyond the bytes it reads (see ``MAX_EXPANSION``)."""

    def __init__(self, file: str, size: Optional[int]):
        self.file, self.size, self.used = file, size, 0
        self.limit = MAX_EXPANSION * (size or 0) + EXPANSION_SLACK_BYTES

    def charge(self, n: int, what: str) -> None:
        self.used += n
        if self.used > self.limit:
            size = "unknown size" if self.size is None else f"{self.size} bytes"
            raise PickleLimitError(
                self.file, what, f"the pickle ({size}) expands beyond {self.limit} bytes "
                f"(MAX_EXPANSION={MAX_EXPANSION} x its size + {EXPANSION_SLACK_BYTES >> 20} MiB; "
                "memo references count the whole object they re-use)")


_ACTIVE: contextvars.ContextVar[Optional[_Budget]] = contextvars.ContextVar(
    "mambaplace_unpickle_budget", default=None)


def _allocate(n: int, what: str, *, charge: bool = True) -> None:
    """Account for ``n`` bytes a reconstruction function is about to allocate (``charge=False``:
    bytes read from the file itself, only held to ``MAX_BUFFER_BYTES``)."""
    budget = _ACTIVE.get()
    if n > MAX_BUFFER_BYTES:
        raise PickleLimitError(budget.file if budget else "<pickle>", what,
                               f"{n} bytes in one object; the limit is {MAX_BUFFER_BYTES} "
                               "(MAX_BUFFER_BYTES)")
    if budget is not None and charge:
        budget.charge(n, what)


def _what(v) -> str:
    """A short description of a value for messages (never its whole repr)."""
    if isinstance(v, int) and not isinstance(v, bool) and v.bit_length() > 64:
        return "a huge int"
    if isinstance(v, (int, float, bool, type(None))) and not isinstance(v, np.generic):
        return repr(v)[:40]
    if isinstance(v, type):
        return f"class {v.__module__}.{v.__qualname__}"
    return type(v).__name__


# ----------------------------------------------------------------------------- reconstruction

class _NdarrayMarker:
    """What ``numpy.ndarray`` resolves to: only an argument of ``_reconstruct``, not callable."""

    def __repr__(self) -> str:
        return "numpy.ndarray"


_NDARRAY = _NdarrayMarker()


_PLAIN_DTYPES: set[np.dtype] = set()  # dtypes already checked (a handful per file)


def _plain_dtype(dtype, where: str) -> np.dtype:
    """A numpy dtype without objects, fields or sub-arrays (what the dataset's arrays use)."""
    if type(dtype) is not np.dtype and not isinstance(dtype, (np.dtype, str, bytes)):
        raise pickle.UnpicklingError(f"{where}: expected a numpy dtype, got {_what(dtype)}")
    dt = dtype if isinstance(dtype, np.dtype) else np.dtype(dtype)
    if dt in _PLAIN_DTYPES:
        return dt
    if dt.hasobject or dt.fields is not None or dt.subdtype is not None:
        raise pickle.UnpicklingError(f"{where}: dtype {dt.str!r} (object, structured or "
                                     "sub-array dtypes are not part of the dataset)")
    if dt.itemsize > MAX_BUFFER_BYTES:
        _allocate(dt.itemsize, where)
    if len(_PLAIN_DTYPES) < 1024:
        _PLAIN_DTYPES.add(dt)
    return dt


def _shape(shape, where: str) -> tuple[int, ...]:
    if type(shape) is tuple and len(shape) <= 32:
        for n in shape:
            if type(n) is not int or n < 0:
                break
        else:
            return shape
    if isinstance(shape, (int, np.integer)) and not isinstance(shape, (bool, np.bool_)):
        shape = (shape,)
    if not isinstance(shape, (tuple, list)) or len(shape) > 32 or not all(
            isinstance(n, (int, np.integer)) and not isinstance(n, (bool, np.bool_)) and n >= 0
            for n in shape):
        raise pickle.UnpicklingError(f"{where}: shape must be a tuple of non-negative ints")
    return tuple(int(n) for n in shape)


def _nbytes(shape: tuple[int, ...], dt: np.dtype) -> int:
    n = dt.itemsize
    for d in shape:
        n *= d
    return n


def _reconstruct(subtype, shape, dtype):
    if subtype is not _NDARRAY:
        raise pickle.UnpicklingError(f"_reconstruct of {_what(subtype)}: only numpy.ndarray is "
                                     "allowed")
    dt = _plain_dtype(dtype, "_reconstruct")
    shape = _shape(shape, "_reconstruct")
    _allocate(_nbytes(shape, dt), "_reconstruct")
    return _np_multiarray._reconstruct(np.ndarray, shape, dt)


def _frombuffer(buf, dtype, shape, order):
    if not isinstance(buf, (bytes, bytearray)):
        raise pickle.UnpicklingError(f"_frombuffer of {_what(buf)}: expected bytes")
    dt = _plain_dtype(dtype, "_frombuffer")
    if order not in ("C", "F"):
        raise pickle.UnpicklingError("_frombuffer: order must be 'C' or 'F'")
    return _np_numeric._frombuffer(buf, dt, _shape(shape, "_frombuffer"), order)  # a view


def _scalar(dtype, data=None):
    if not isinstance(dtype, np.dtype):
        raise pickle.UnpicklingError(f"numpy scalar of {_what(dtype)}: expected a numpy dtype")
    dt = _plain_dtype(dtype, "numpy scalar")
    if data is not None and not isinstance(data, (bytes, str)):
        raise pickle.UnpicklingError(f"numpy scalar from {_what(data)}: expected bytes")
    _allocate(dt.itemsize, "numpy scalar")
    return _np_multiarray.scalar(dt) if data is None else _np_multiarray.scalar(dt, data)


def _dtype(obj, align=False, copy=False):
    """``numpy.dtype`` as the pickler uses it: a type code such as ``'f8'`` or ``'U16'``."""
    if not isinstance(obj, str) or not all(isinstance(b, (bool, int)) for b in (align, copy)):
        raise pickle.UnpicklingError(f"numpy.dtype({_what(obj)}, ...): expected a type code")
    return _plain_dtype(np.dtype(obj, align=bool(align), copy=bool(copy)), "numpy.dtype")


def _encode(text, encoding="utf-8", errors="strict"):
    """``codecs.encode`` as the pickler uses it: str -> bytes via latin-1, nothing else."""
    if not isinstance(text, str) or not isinstance(encoding, str) or not isinstance(errors, str) \
            or codecs.lookup(encoding).name != "iso8859-1":
        raise pickle.UnpicklingError("codecs.encode is allowed only for latin-1 text")
    _allocate(len(text), "codecs.encode")
    return codecs.encode(text, "latin1", errors)


def _reconstructor(cls, base, state):
    """``copyreg._reconstructor`` restricted to the stand-ins on base ``object``."""
    if base is not object or cls not in _STAND_IN_TYPES or state is not None:
        raise pickle.UnpicklingError(
            f"copyreg._reconstructor({_what(cls)}, {_what(base)}, ...): only dataset classes on "
            "object")
    return copyreg._reconstructor(cls, object, None)


def _check_keys(items, what: str) -> None:
    """Refuse dict keys / set members whose hashes a file could make collide (quadratic)."""
    for k in items:
        t = type(k)
        if t is str or t is bytes or t is bool or k is None or t in _STAND_IN_TYPES:
            continue
        if t is int and -_MAX_HASH_INT < k < _MAX_HASH_INT:
            continue
        raise pickle.UnpicklingError(f"{what}: key of type {t.__name__} (only str, bytes, small "
                                     "int, bool and None keys are allowed)")


def _collection(kind: type, name: str):
    def make(iterable=()):
        if type(iterable) not in (list, tuple, set, frozenset):
            raise pickle.UnpicklingError(f"{name}({_what(iterable)}): expected a list")
        _check_keys(iterable, name)
        _allocate(8 * len(iterable), name)
        return kind(iterable)
    make.__name__ = make.__qualname__ = name
    return make


_set = _collection(set, "set")
_frozenset = _collection(frozenset, "frozenset")


def _bytearray(*args):
    """``bytearray`` as the pickler uses it: from bytes, or from latin-1 text; never a size."""
    if not args:
        return bytearray()
    if len(args) == 1 and isinstance(args[0], (bytes, bytearray)):
        _allocate(len(args[0]), "bytearray")
        return bytearray(args[0])
    if len(args) == 2 and isinstance(args[0], str) and isinstance(args[1], str) \
            and codecs.lookup(args[1]).name == "iso8859-1":
        _allocate(len(args[0]), "bytearray")
        return bytearray(args[0], "latin-1")
    raise pickle.UnpicklingError(f"bytearray({', '.join(map(_what, args))}): only bytes or "
                                 "latin-1 text (a size would allocate memory from nothing)")


_NUMPY = {"_reconstruct": _reconstruct, "scalar": _scalar, "_frombuffer": _frombuffer}
ALLOWED: dict[tuple[str, str], object] = {
    ("numpy", "ndarray"): _NDARRAY,
    ("numpy", "dtype"): _dtype,
    **{(f"numpy.{core}.multiarray", n): _NUMPY[n] for core in ("core", "_core")
       for n in ("_reconstruct", "scalar")},
    **{(f"numpy.{core}.numeric", "_frombuffer"): _frombuffer for core in ("core", "_core")},
    ("codecs", "encode"): _encode,
    ("_codecs", "encode"): _encode,
    ("copyreg", "_reconstructor"): _reconstructor,
    ("builtins", "object"): object,
    ("builtins", "set"): _set,
    ("builtins", "frozenset"): _frozenset,
    ("builtins", "bytearray"): _bytearray,
    **{(m, n): c for m in CLASS_MODULES for n, c in STAND_INS.items()},
}


def python3_name(module: str, name: str) -> tuple[str, str]:
    """The Python 3 name of a global as written by protocols 0-2 (``__builtin__.eval`` ->
    ``builtins.eval``), by pickle's own fix_imports table."""
    if (module, name) in _compat_pickle.NAME_MAPPING:
        return _compat_pickle.NAME_MAPPING[(module, name)]
    return _compat_pickle.IMPORT_MAPPING.get(module, module), name


# ----------------------------------------------------------------------------- the unpickler

class _BoundedReader:
    """The file as the unpickler reads it: no read may claim more than the file has left."""

    def __init__(self, f, name: str, size: Optional[int]):
        self._f, self._name, self.left = f, name, size

    def _check(self, n: int) -> None:
        if self.left is not None and n > self.left:
            raise DataError(self._name, "pickle", "stream",
                            f"cannot read the pickle (truncated or corrupt): it claims {n} more "
                            f"bytes but only {self.left} are left")
        if n > MAX_BUFFER_BYTES:
            _allocate(n, "stream", charge=False)

    def read(self, n: int = -1) -> bytes:
        if n is None or n < 0:
            n = self.left if self.left is not None else MAX_BUFFER_BYTES
        self._check(n)
        data = self._f.read(n)
        if self.left is not None:
            self.left -= len(data)
        return data

    def readline(self) -> bytes:
        data = self._f.readline(MAX_BUFFER_BYTES)
        if self.left is not None:
            self.left -= len(data)
        return data


_LEAVES = frozenset({str, bytes, int, float, bool, complex, type(None), _NdarrayMarker,
                     type(_reconstruct), type, object})
_CONTAINERS = frozenset({list, tuple, set, frozenset})


def _leaf_weight(obj) -> Optional[int]:
    """The weight of an immutable value without parts, or None when it has parts / can change."""
    t = type(obj)
    if t in _LEAVES:
        if t is str or t is bytes:
            return 1 + len(obj)
        if t is int:
            return 1 + obj.bit_length() // 8
        return 1
    if isinstance(obj, np.dtype):
        return 1
    if isinstance(obj, np.generic):
        return 1 + obj.nbytes
    return None


class RestrictedUnpickler(pickle._Unpickler):
    """``pickle._Unpickler`` whose globals come only from ``ALLOWED`` and whose expansion is
    bounded (see the module docstring)."""

    dispatch = dict(pickle._Unpickler.dispatch)

    def __init__(self, file, *, name: str = "<stream>", size: Optional[int] = None):
        self._mp_name = name
        self._mp_reader = _BoundedReader(file, name, size)
        self._mp_budget = _ACTIVE.get() or _Budget(name, size)
        # id -> (object, weight) of every object a memo reference reached: frozen from then on.
        self._mp_weights: dict[int, tuple[object, int]] = {}
        super().__init__(self._mp_reader, fix_imports=False, encoding="latin1")

    def find_class(self, module: str, name: str):
        key = python3_name(module, name)
        if key not in ALLOWED:
            raise UnsafePickleError(self._mp_name, ".".join(key), f"{module}.{name}")
        return ALLOWED[key]

    def persistent_load(self, pid):
        raise UnsafePickleError(self._mp_name, f"persistent id {_what(pid)}")

    # -- memo references: charged the whole (tree) size of what they fetch, which is frozen

    def _weight(self, root) -> int:
        w = _leaf_weight(root)
        if w is not None:
            return w
        weights = self._mp_weights
        hit = weights.get(id(root))
        if hit is not None and hit[0] is root:
            return hit[1]
        in_progress: set[int] = set()
        todo = [(root, False)]
        while todo:
            node, done = todo.pop()
            parts = _parts(node)
            if done:
                in_progress.discard(id(node))
                total = _own_weight(node)
                for p in parts:
                    lw = _leaf_weight(p)
                    total += lw if lw is not None else weights[id(p)][1]
                weights[id(node)] = (node, total)
                continue
            hit = weights.get(id(node))
            if hit is not None and hit[0] is node:
                continue
            if id(node) in in_progress:
                raise pickle.UnpicklingError("a recursive structure (an object contains itself)")
            in_progress.add(id(node))
            todo.append((node, True))
            for p in parts:
                if _leaf_weight(p) is None:
                    hit = weights.get(id(p))
                    if hit is None or hit[0] is not p:
                        todo.append((p, False))
        return weights[id(root)][1]

    def _push_ref(self, obj) -> None:
        t = type(obj)
        if t is str or t is bytes:
            w = 1 + len(obj)
        elif t in _LEAVES:
            w = 1 + (obj.bit_length() >> 3 if t is int else 0)
        else:
            w = self._weight(obj)
        budget = self._mp_budget
        budget.used += w
        if budget.used > budget.limit:
            budget.charge(0, "memo reference")
        self.append(obj)

    def _memo_get(self, i: int) -> None:
        try:
            obj = self.memo[i]
        except KeyError:
            raise pickle.UnpicklingError(f"memo value not found at index {i}") from None
        self._push_ref(obj)

    def load_get(self):
        self._memo_get(int(self.readline()[:-1]))

    def load_binget(self):
        try:
            obj = self.memo[self.read(1)[0]]
        except (KeyError, IndexError):
            raise pickle.UnpicklingError("memo value not found (BINGET)") from None
        self._push_ref(obj)

    def load_long_binget(self):
        self._memo_get(struct.unpack("<I", self.read(4))[0])

    def load_dup(self):
        self._push_ref(self.stack[-1])

    def load_put(self):
        i = int(self.readline()[:-1])
        if not 0 <= i < _MAX_MEMO_INDEX:
            raise pickle.UnpicklingError(f"PUT index {_what(i)} out of range")
        self.memo[i] = self.stack[-1]

    # -- mutations: only of the right type, and never of a frozen (already referenced) object

    def _target(self, kind: type, op: str):
        obj = self.stack[-1]
        if type(obj) is not kind:
            raise pickle.UnpicklingError(f"{op} on {_what(obj)} (expected a {kind.__name__})")
        self._not_frozen(obj, op)
        return obj

    def _not_frozen(self, obj, op: str) -> None:
        hit = self._mp_weights.get(id(obj))
        if hit is not None and hit[0] is obj:
            raise pickle.UnpicklingError(
                f"{op} changes a {type(obj).__name__} after a memo reference to it (a recursive "
                "structure, or one grown after it was re-used)")

    def load_append(self):
        value = self.stack.pop()
        self._target(list, "APPEND").append(value)

    def load_appends(self):
        items = self.pop_mark()
        self._target(list, "APPENDS").extend(items)

    def load_setitem(self):
        value = self.stack.pop()
        key = self.stack.pop()
        _check_keys((key,), "SETITEM")
        self._target(dict, "SETITEM")[key] = value

    def load_setitems(self):
        items = self.pop_mark()
        d = self._target(dict, "SETITEMS")
        _check_keys(items[::2], "SETITEMS")
        for i in range(0, len(items) - 1, 2):
            d[items[i]] = items[i + 1]

    def load_dict(self):
        items = self.pop_mark()
        _check_keys(items[::2], "DICT")
        self.append({items[i]: items[i + 1] for i in range(0, len(items) - 1, 2)})

    def load_additems(self):
        items = self.pop_mark()
        _check_keys(items, "ADDITEMS")
        self._target(set, "ADDITEMS").update(items)

    def load_frozenset(self):
        items = self.pop_mark()
        _check_keys(items, "FROZENSET")
        self.append(frozenset(items))

    def load_build(self):
        state = self.stack.pop()
        inst = self.stack[-1]
        self._not_frozen(inst, "BUILD")
        if type(inst) in _STAND_IN_TYPES:
            slotstate = None
            if isinstance(state, tuple) and len(state) == 2:
                state, slotstate = state
            d = inst.__dict__
            for part in (state, slotstate):
                if part is None:
                    continue
                if type(part) is not dict or not all(type(k) is str for k in part):
                    raise pickle.UnpicklingError(f"BUILD of {type(inst).__name__} from "
                                                 f"{_what(part)} (expected a dict of attributes)")
                self._mp_budget.charge(8 * len(part), "BUILD")
                d.update(part)
        elif type(inst) is np.ndarray:
            if type(state) is not tuple or len(state) not in (4, 5):
                raise pickle.UnpicklingError(f"BUILD of an array from {_what(state)}")
            shape, dtype, raw = state[-4], state[-3], state[-1]
            dt = _plain_dtype(dtype, "array BUILD")
            if not isinstance(raw, (bytes, bytearray, str)):
                raise pickle.UnpicklingError(f"array BUILD from {_what(raw)} (expected bytes)")
            _allocate(max(_nbytes(_shape(shape, "array BUILD"), dt), len(raw)), "array BUILD")
            inst.__setstate__(state)
        elif isinstance(inst, np.dtype):
            if type(state) is not tuple or len(state) not in (8, 9) or any(
                    v is not None for v in state[2:5]):
                raise pickle.UnpicklingError("BUILD of a dtype: only plain dtypes (no fields or "
                                             "sub-arrays) are part of the dataset")
            inst.__setstate__(state)
        else:
            raise pickle.UnpicklingError(f"BUILD of {_what(inst)} is not allowed")

    def load_newobj(self):
        args = self.stack.pop()
        cls = self.stack.pop()
        self.append(self._new(cls, args, {}))

    def load_newobj_ex(self):
        kwargs = self.stack.pop()
        args = self.stack.pop()
        cls = self.stack.pop()
        self.append(self._new(cls, args, kwargs))

    @staticmethod
    def _new(cls, args, kwargs):
        if cls not in _STAND_IN_TYPES and cls is not object:
            raise pickle.UnpicklingError(f"NEWOBJ of {_what(cls)}: only the dataset classes")
        if args or kwargs:
            raise pickle.UnpicklingError(f"NEWOBJ of {cls.__name__} with arguments")
        return cls.__new__(cls)

    def load_bytearray8(self):
        n, = struct.unpack("<Q", self.read(8))
        frame = self._unframer.current_frame
        left = (len(frame.getbuffer()) - frame.tell()) if frame else 0
        if self._mp_reader.left is not None and n > self._mp_reader.left + left:
            raise DataError(self._mp_name, "pickle", "stream",
                            f"cannot read the pickle (truncated or corrupt): BYTEARRAY8 claims "
                            f"{n} bytes, more than the file has left")
        _allocate(n, "BYTEARRAY8", charge=False)
        b = bytearray(n)
        if self.readinto(b) != n or len(b) != n:
            raise pickle.UnpicklingError("pickle data was truncated")
        self.append(b)


def _own_weight(obj) -> int:
    t = type(obj)
    if t is np.ndarray:
        return 1 + obj.nbytes
    if t is bytearray:
        return 1 + len(obj)
    if t in _CONTAINERS or t is dict:
        return 1 + len(obj)
    if t in _STAND_IN_TYPES:
        return 1 + len(obj.__dict__)
    return 1


def _parts(obj):
    t = type(obj)
    if t in _CONTAINERS:
        return obj
    if t is dict:
        return [*obj.keys(), *obj.values()]
    if t in _STAND_IN_TYPES:
        return [*obj.__dict__.keys(), *obj.__dict__.values()]
    return ()


for _code, _fn in {
    pickle.GET: RestrictedUnpickler.load_get, pickle.BINGET: RestrictedUnpickler.load_binget,
    pickle.LONG_BINGET: RestrictedUnpickler.load_long_binget,
    pickle.DUP: RestrictedUnpickler.load_dup, pickle.PUT: RestrictedUnpickler.load_put,
    pickle.APPEND: RestrictedUnpickler.load_append,
    pickle.APPENDS: RestrictedUnpickler.load_appends,
    pickle.SETITEM: RestrictedUnpickler.load_setitem,
    pickle.SETITEMS: RestrictedUnpickler.load_setitems,
    pickle.DICT: RestrictedUnpickler.load_dict,
    pickle.ADDITEMS: RestrictedUnpickler.load_additems,
    pickle.FROZENSET: RestrictedUnpickler.load_frozenset,
    pickle.BUILD: RestrictedUnpickler.load_build,
    pickle.NEWOBJ: RestrictedUnpickler.load_newobj,
    pickle.NEWOBJ_EX: RestrictedUnpickler.load_newobj_ex,
    pickle.BYTEARRAY8: RestrictedUnpickler.load_bytearray8,
}.items():
    RestrictedUnpickler.dispatch[_code[0]] = _fn
del _code, _fn


def _load(f, name: str, size: Optional[int]):
    budget = _Budget(name, size)
    token = _ACTIVE.set(budget)
    try:
        return RestrictedUnpickler(f, name=name, size=size).load()
    except (DataError, OSError):
        raise
    except MemoryError:
        raise DataError(name, "pickle", "memory",
                        f"out of memory while reading the pickle (it expands beyond the memory "
                        f"available; {budget.used} bytes were charged so far)") from None
    except Exception as e:  # any failure of a restricted load means a bad file, never a bug here
        kind = "truncated" if isinstance(e, EOFError) or "truncated" in str(e) else "corrupt"
        detail = one_line(e, 200)
        raise DataError(name, "pickle", "stream",
                        f"cannot read the pickle ({kind} or not a pickle): "
                        f"{type(e).__name__}: {detail}") from None
    finally:
        _ACTIVE.reset(token)


def restricted_loads(data: bytes, *, name: str = "<bytes>"):
    """Unpickle ``data`` with the allow-list and the expansion limits; errors name ``name``."""
    return _load(io.BytesIO(data), name, len(data))


def restricted_load(path: str | os.PathLike):
    """Unpickle a file with the allow-list and the expansion limits (streamed, not read whole);
    errors name the file."""
    try:
        f = open(path, "rb", buffering=1 << 20)
    except OSError as e:
        raise DataError(str(path), "file", "read", f"cannot open: {e.strerror or e}") from None
    with f:
        try:
            size = os.fstat(f.fileno()).st_size
        except OSError:
            size = None
        try:
            return _load(f, str(path), size)
        except OSError as e:
            raise DataError(str(path), "file", "read",
                            f"cannot read: {e.strerror or e}") from None
