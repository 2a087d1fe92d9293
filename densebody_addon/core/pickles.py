"""Reading and writing SMPL-style pickles without chumpy, scipy or arbitrary code.

The official SMPL model files were written by Python 2. They hold NumPy arrays, chumpy ``Ch``
objects and ``scipy.sparse`` matrices. A ``Ch``'s pickled state is chumpy's ``__getstate__``:
the object's ``__dict__`` without ``_parents`` and ``_cache``, so ``x`` (the array) beside
``_dirty_vars`` (a Python ``set``), ``_itr``, ``_make_dense``, ``_make_sparse`` and
``_depends_on_deps`` (a dict). A sparse matrix's state is its ``__dict__``: ``data, indices,
indptr, _shape, maxprint`` and, from old scipy, ``format``. :func:`load` reads them through an
unpickler that resolves only an allow-list of globals, under their Python 3 and Python 2 names
(``copy_reg._reconstructor``, ``__builtin__.object`` / ``set`` / ``frozenset``): every other
global (``os.system``, ``builtins.eval``, ``numpy.save``...) is refused *before* anything is
called. Chumpy and sparse objects come back as plain NumPy arrays.

NumPy's own ``dtype.__setstate__`` / ``ndarray.__setstate__`` never see file data: an object
dtype (or a structured one with object fields, or one whose state lies about its flags) built
from raw bytes turns file bytes into pointers and crashes the process. ``numpy.dtype`` resolves
to :class:`_DType`, which checks the pickled spelling and state and makes the dtype from the
checked spelling only (bool, integers, floats, complex, plain ``S`` / ``U`` strings; ``O`` only
where an array's data is a list of already unpickled objects, as ``np.save`` of a dict writes);
``_reconstruct`` / ``_frombuffer`` / ``scalar`` build the array or scalar themselves with
``np.frombuffer`` on data of exactly ``prod(shape) * itemsize`` bytes. Such refusals raise
:class:`UnsafeArrayError` before NumPy builds anything from the file.

:func:`dump_py2` writes the same layout (protocol 2, Python-2 ``str`` opcodes, chumpy and scipy
class paths, the full object states) so that the synthetic body is stored as the licensed files
are.
"""
from __future__ import annotations

import copyreg
import io
import math
import operator
import pickle
import re
import reprlib
import struct

import numpy as np

__all__ = ["UnsafePickleError", "UnsafeArrayError", "load", "loads", "dump_py2", "ChumpyArray",
           "SparseMatrix"]


class UnsafePickleError(pickle.UnpicklingError):
    """A pickle asked for a global that is not on the allow-list."""


class UnsafeArrayError(UnsafePickleError):
    """A pickled NumPy dtype, array, scalar or sparse matrix that is not plain, consistent data."""


class ChumpyArray:
    """Stand-in for ``chumpy.ch.Ch``: reads the pickled state, exposes the array.

    ``dirty`` (writing only): whether ``_dirty_vars`` holds ``'x'``, as it does in some of the
    official files (a ``Ch`` whose value was set and never read back).
    """

    pickle_path = ("chumpy.ch", "Ch")

    def __init__(self, x=None, dirty=False):
        self.x = None if x is None else np.asarray(x)
        self.dirty = bool(dirty)

    def __setstate__(self, state):
        if not isinstance(state, dict) or "x" not in state:
            raise pickle.UnpicklingError("chumpy Ch state has no 'x' array")
        self.x = state["x"]   # the rest of chumpy's state says nothing about the value

    def __reduce__(self):
        # chumpy's Ch.__getstate__: __dict__ minus _parents and _cache
        state = {"x": self.x, "_dirty_vars": {"x"} if self.dirty else set(), "_itr": None,
                 "_make_dense": False, "_make_sparse": False,
                 "_depends_on_deps": {"x": {"value": None, "date": -1, "out_of_date": True}}}
        return (copyreg.__newobj__, (type(self),), state)

    def to_array(self) -> np.ndarray:
        return np.asarray(_plain(self.x))   # stand-ins and placeholders inside become arrays


class SparseMatrix:
    """Stand-in for ``scipy.sparse`` csc/csr/coo matrices: keeps the raw buffers."""

    pickle_path = ("scipy.sparse.csc", "csc_matrix")
    default_format = "csc"

    def __init__(self, shape=None, data=None, indices=None, indptr=None, row=None, col=None,
                 old_scipy=True):
        self.format, self.shape = self.default_format, shape
        self.data, self.indices, self.indptr, self.row, self.col = data, indices, indptr, row, col
        self.old_scipy = old_scipy   # writing only: old scipy kept ``format`` in the state

    def __setstate__(self, state):
        if not isinstance(state, dict):
            raise pickle.UnpicklingError("sparse matrix state is not a dict")
        shape = _plain(state.get("_shape", state.get("shape", ())))
        try:
            self.shape = tuple(operator.index(s) for s in shape)
        except TypeError:
            raise UnsafeArrayError(f"sparse matrix shape {_brief(shape)} is not a tuple of "
                                   "ints") from None
        self.format = state.get("format", self.default_format)
        for key in ("data", "indices", "indptr", "row", "col"):
            setattr(self, key, state.get(key))

    def __reduce__(self):
        # the matrix's __dict__, as scipy of the SMPL files' time pickled it
        state = {"_shape": tuple(int(s) for s in self.shape), "maxprint": 50}
        if self.old_scipy:
            state.update(format=self.default_format, _has_sorted_indices=True)
        if self.default_format == "coo":
            state.update(row=self.row, col=self.col, data=self.data)
        else:
            state.update(data=self.data, indices=self.indices, indptr=self.indptr)
        return (copyreg.__newobj__, (type(self),), state)

    @classmethod
    def from_dense(cls, dense) -> "SparseMatrix":
        """CSC buffers of a 2-D array (the layout of SMPL's ``J_regressor``)."""
        dense = np.asarray(dense)
        cols = [np.flatnonzero(dense[:, j]) for j in range(dense.shape[1])]
        indptr = np.cumsum([0] + [len(c) for c in cols]).astype(np.int32)
        indices = np.concatenate(cols).astype(np.int32)
        data = np.concatenate([dense[c, j] for j, c in enumerate(cols)]).astype(dense.dtype)
        return cls(dense.shape, data, indices, indptr)

    def to_array(self) -> np.ndarray:
        """The dense matrix; buffers that do not describe one raise :class:`UnsafeArrayError`
        before anything of the matrix's size is allocated."""
        shape = self.shape
        if (not isinstance(shape, tuple) or len(shape) != 2
                or not all(type(n) is int and n >= 0 for n in shape)):
            raise UnsafeArrayError(f"sparse matrix has shape {_brief(shape)}, expected two "
                                   "non-negative ints")
        rows, cols = shape
        if rows * cols > _MAX_DENSE:
            raise UnsafeArrayError(f"sparse matrix of shape {shape} has {rows * cols} elements "
                                   f"dense, more than the {_MAX_DENSE} allowed")
        if self.format not in ("csc", "csr", "coo"):
            raise UnsafeArrayError(f"sparse matrix format {_brief(self.format)}: expected csc, "
                                   "csr or coo")
        data = _sparse_vector(self.data, "data", "biufc")
        nnz = len(data)
        out = np.zeros((rows, cols), dtype=data.dtype if data.size else np.float64)
        if self.format == "coo" or self.indptr is None:
            row = _sparse_vector(self.row, "row", "iu", nnz, rows)
            col = _sparse_vector(self.col, "col", "iu", nnz, cols)
            np.add.at(out, (row, col), data)
            return out
        n_major, n_minor = (rows, cols) if self.format == "csr" else (cols, rows)
        indices = _sparse_vector(self.indices, "indices", "iu", nnz, n_minor)
        indptr = _sparse_vector(self.indptr, "indptr", "iu", n_major + 1, nnz + 1)
        if indptr[0] != 0 or indptr[-1] != nnz or np.any(np.diff(indptr) < 0):
            raise UnsafeArrayError(f"sparse matrix indptr does not run monotonically from 0 to "
                                   f"the {nnz} stored values")
        major = np.repeat(np.arange(n_major), np.diff(indptr))
        if self.format == "csr":
            np.add.at(out, (major, indices), data)
        else:
            np.add.at(out, (indices, major), data)
        return out


def _sparse_vector(value, name, kinds, length=None, bound=None) -> np.ndarray:
    """A sparse matrix's 1-D buffer: of ``kinds``, ``length`` long, values in [0, bound)."""
    arr = _plain(value)
    if not isinstance(arr, np.ndarray) or arr.ndim != 1 or arr.dtype.kind not in kinds:
        what = (f"a {arr.ndim}-D {arr.dtype} array" if isinstance(arr, np.ndarray)
                else f"a {type(arr).__name__}")
        raise UnsafeArrayError(f"sparse matrix {name} is {what}, expected a 1-D "
                               f"{'integer' if kinds == 'iu' else 'numeric'} array")
    if length is not None and len(arr) != length:
        raise UnsafeArrayError(f"sparse matrix {name} holds {len(arr)} values, expected {length}")
    if bound is not None:
        if arr.size and (arr.min() < 0 or arr.max() >= bound):
            raise UnsafeArrayError(f"sparse matrix {name} has values outside [0, {bound})")
        arr = arr.astype(np.int64)
    return arr


class CsrMatrix(SparseMatrix):
    pickle_path = ("scipy.sparse.csr", "csr_matrix")
    default_format = "csr"


class CooMatrix(SparseMatrix):
    pickle_path = ("scipy.sparse.coo", "coo_matrix")
    default_format = "coo"


def _safe_reconstructor(cls, base, state):
    """``copy_reg._reconstructor`` limited to the stand-in classes (protocol 0/1 pickles)."""
    if base is not object or cls not in (ChumpyArray, SparseMatrix, CsrMatrix, CooMatrix):
        raise UnsafePickleError(f"copy_reg._reconstructor of {cls!r} with base {base!r}")
    return object.__new__(cls)


_CONTAINERS = {"set": set, "frozenset": frozenset}


def _safe_container(kind):
    """``set`` / ``frozenset`` as a pickle calls them: on a list or tuple of items only."""
    def build(items=()):
        if not isinstance(items, (list, tuple)):
            raise UnsafePickleError(f"{kind}() of a {type(items).__name__}: only a list or tuple "
                                    "of items is allowed")
        return _CONTAINERS[kind](items)
    build.__name__ = kind
    return build


_SAFE_CONTAINERS = {kind: _safe_container(kind) for kind in _CONTAINERS}


def _latin1_encode(text, encoding="latin1"):
    """``_codecs.encode`` as Python 3 uses it to store bytes at protocol 2."""
    if not isinstance(text, str) or encoding not in ("latin1", "latin-1"):
        raise UnsafePickleError("_codecs.encode is only allowed for latin1 strings")
    return text.encode("latin1")


def _empty_bytes(*args):
    """``bytes()``: how Python 3 pickles ``b""`` at protocols 0 to 2 (an empty array's data)."""
    if args:
        raise UnsafePickleError("bytes() is only allowed without arguments")
    return b""


# NumPy's own reconstructors: named by the writer (dump_py2), never called by the reader
_NUMPY_GLOBALS = {
    "_reconstruct": np.zeros(1).__reduce__()[0],
    "scalar": np.float64(0).__reduce__()[0],
    "_frombuffer": np.zeros(1).__reduce_ex__(5)[0],
}

# ---- NumPy data, rebuilt without NumPy's __setstate__ ----------------------------------------
_MAX_ITEMSIZE = 1 << 20        # bytes per element (a U string of 262144 characters)
_MAX_DIMS = 32
_MAX_DENSE = 1 << 28           # elements of a dense matrix made from sparse buffers (2 GiB f8)
_DTYPE_SPELLING = re.compile(r"([biufcSUO])([0-9]{1,9})\Z")   # what dtype.__reduce__ writes
_REPR = reprlib.Repr()
_REPR.maxstring = _REPR.maxother = 40
_brief = _REPR.repr                   # a file's value in a message: short, one line


def _is_int(value) -> bool:
    return type(value) is int          # not bool, not float, not a placeholder


class _Placeholder:
    """Base of what NumPy's globals resolve to: no instance dict, no second state."""

    __slots__ = ()

    def __setstate__(self, state):
        raise UnsafeArrayError(f"a pickled {self._what} does not take a state")

    _what = "NumPy object"


class _DType(_Placeholder):
    """What ``numpy.dtype`` resolves to: ``numpy.dtype(spelling, align, copy)`` and its state
    ``(3, endian, subarray, names, fields, elsize, alignment, flags)`` (version 4: ``+
    metadata``), checked against the plain dtype of that spelling; :attr:`dtype` is made from
    the checked spelling and byte order only."""

    __slots__ = ("dtype", "_has_state")
    _what = "numpy.dtype"

    def __init__(self, spelling=None, align=False, copy=False):
        if isinstance(spelling, bytes):
            spelling = spelling.decode("latin1")
        match = _DTYPE_SPELLING.match(spelling) if isinstance(spelling, str) else None
        if match is None:
            raise UnsafeArrayError(
                f"numpy.dtype({_brief(spelling)}): only bool, integer, float, complex and plain "
                "byte or unicode string dtypes are allowed (no structured, void, subarray or "
                "datetime dtypes)")
        if not all(type(v) in (bool, int) and v in (0, 1) for v in (align, copy)):
            raise UnsafeArrayError(f"numpy.dtype({spelling!r}, {_brief(align)}, "
                                   f"{_brief(copy)}): align and copy must be booleans")
        kind, size = match.group(1), int(match.group(2))
        try:
            base = np.dtype(f"{kind}{size}")
        except (TypeError, ValueError, OverflowError):
            base = None
        if base is None or base.kind != kind or base.itemsize != size * (4 if kind == "U" else 1):
            raise UnsafeArrayError(f"numpy.dtype({spelling!r}): not a dtype of this platform")
        if not 0 < base.itemsize <= _MAX_ITEMSIZE:
            raise UnsafeArrayError(f"numpy.dtype({spelling!r}): an itemsize of {base.itemsize} "
                                   f"bytes is outside 1..{_MAX_ITEMSIZE}")
        self.dtype, self._has_state = base, False

    def __setstate__(self, state):
        base = self.real()
        if self._has_state:
            raise UnsafeArrayError(f"numpy.dtype {base}: state set twice")
        self._has_state = True
        if (not isinstance(state, tuple) or len(state) not in (8, 9)
                or not _is_int(state[0]) or state[0] != len(state) - 5):
            raise UnsafeArrayError(f"numpy.dtype {base}: state {_brief(state)} is not NumPy's "
                                   "version 3 or 4 dtype state")
        endian, subarray, names, fields, elsize, alignment, flags = state[1:8]
        if subarray is not None or names is not None or fields is not None:
            raise UnsafeArrayError(f"numpy.dtype {base}: the state sets a subarray, names or "
                                   "fields: structured dtypes are not allowed")
        if len(state) == 9 and state[8] is not None and state[8] != {}:
            raise UnsafeArrayError(f"numpy.dtype {base}: the state sets metadata "
                                   f"{_brief(state[8])}")
        sized = (base.itemsize, base.alignment) if base.kind in "SU" else (-1, -1)
        if not (_is_int(elsize) and _is_int(alignment)) or (elsize, alignment) != sized:
            raise UnsafeArrayError(f"numpy.dtype {base}: the state's itemsize {_brief(elsize)} "
                                   f"and alignment {_brief(alignment)} are not {sized}")
        if not _is_int(flags) or flags != base.flags:
            raise UnsafeArrayError(f"numpy.dtype {base}: the state's flags {_brief(flags)} are "
                                   f"not the type's ({base.flags})")
        orders = ("|",) if base.byteorder == "|" else ("<", ">", "=")
        if endian not in orders:
            raise UnsafeArrayError(f"numpy.dtype {base}: byte order {_brief(endian)} is not one "
                                   f"of {orders}")
        if endian in "<>":
            self.dtype = base.newbyteorder(endian)

    def real(self) -> np.dtype:
        dtype = getattr(self, "dtype", None)
        if dtype is None:
            raise UnsafeArrayError("numpy.dtype made without its arguments")
        return dtype


def _plain_dtype(dtype, what, allow_object=False) -> np.dtype:
    if not isinstance(dtype, _DType):
        raise UnsafeArrayError(f"{what}: the dtype is a {type(dtype).__name__}, not a "
                               "numpy.dtype")
    real = dtype.real()
    if real.hasobject and not allow_object:
        raise UnsafeArrayError(f"{what}: dtype object from raw bytes is refused (the bytes "
                               "would become pointers)")
    return real


def _shape_size(shape, what) -> int:
    if (not isinstance(shape, tuple) or len(shape) > _MAX_DIMS
            or not all(_is_int(n) and n >= 0 for n in shape)):
        raise UnsafeArrayError(f"{what}: the shape is not a tuple of at most {_MAX_DIMS} "
                               "non-negative ints")
    return math.prod(shape)


def _raw_bytes(raw, what, expected: int) -> bytes:
    if isinstance(raw, str):                 # a Python 2 str, read with encoding='latin1'
        try:
            raw = raw.encode("latin1")
        except UnicodeEncodeError:
            raise UnsafeArrayError(f"{what}: the data is text, not bytes") from None
    if not isinstance(raw, (bytes, bytearray)):
        raise UnsafeArrayError(f"{what}: the data is a {type(raw).__name__}, not bytes")
    if len(raw) != expected:
        raise UnsafeArrayError(f"{what}: {len(raw)} bytes of data where the shape and dtype "
                               f"need {expected}")
    return raw


def _from_bytes(raw, dtype: np.dtype, shape, order="C", axis_order=None) -> np.ndarray:
    """An array that owns a copy of ``raw`` (whose length is checked already)."""
    flat = np.frombuffer(raw, dtype=dtype) if len(raw) else np.empty(0, dtype)
    if axis_order is not None:
        return flat.reshape(shape).transpose(axis_order).copy(order="K")
    return flat.reshape(shape, order=order).copy(order="K")


class _NDArrayName(_Placeholder):
    """What ``numpy.ndarray`` resolves to: only a marker for :func:`_safe_reconstruct`."""

    __slots__ = ()
    _what = "numpy.ndarray"

    def __call__(self, *args, **kwargs):
        raise UnsafeArrayError("numpy.ndarray(...) called directly: a pickled array may only "
                               "be rebuilt through numpy's _reconstruct or _frombuffer")


_NDARRAY = _NDArrayName()


class _Array(_Placeholder):
    """What ``_reconstruct(numpy.ndarray, (0,), b'b')`` returns: ``ndarray.__setstate__``'s
    ``(version, shape, dtype, is_fortran, rawdata)`` is checked and the array built here."""

    __slots__ = ("array",)
    _what = "numpy array"

    def __init__(self, array=None):
        self.array = array

    def __setstate__(self, state):
        if self.array is not None:
            raise UnsafeArrayError("numpy array: state set twice")
        if isinstance(state, tuple) and len(state) == 5 and _is_int(state[0]) \
                and state[0] in (0, 1):
            state = state[1:]
        if not isinstance(state, tuple) or len(state) != 4:
            raise UnsafeArrayError(f"numpy array: state {_brief(state)} is not "
                                   "(version, shape, dtype, is_fortran, data)")
        shape, dtype, fortran, raw = state
        real = _plain_dtype(dtype, "numpy array", allow_object=True)
        what = f"numpy array of shape {_brief(shape)} and dtype {real}"
        count = _shape_size(shape, what)
        if type(fortran) not in (bool, int) or fortran not in (0, 1):
            raise UnsafeArrayError(f"{what}: is_fortran is {_brief(fortran)}")
        order = "F" if fortran else "C"
        if real.hasobject:   # np.save of a dict: the data is a list of (restricted) objects
            if not isinstance(raw, list):
                raise UnsafeArrayError(f"{what}: dtype object from raw bytes is refused (the "
                                       "bytes would become pointers)")
            if len(raw) != count:
                raise UnsafeArrayError(f"{what}: {len(raw)} objects where the shape needs "
                                       f"{count}")
            flat = np.empty(count, dtype=object)
            for k, item in enumerate(raw):
                flat[k] = item
            self.array = flat.reshape(shape).copy(order=order)
            return
        raw = _raw_bytes(raw, what, count * real.itemsize)
        array = _from_bytes(raw, real, shape, order)
        # as ndarray.__setstate__ does: swapped data comes back in the machine's byte order
        self.array = array if real.isnative else array.astype(real.newbyteorder("="), order="K")

    def value(self) -> np.ndarray:
        if self.array is None:
            raise UnsafeArrayError("numpy array rebuilt without its state")
        return self.array


class _Scalar(_Placeholder):
    """What ``scalar(dtype, data)`` returns: the NumPy scalar, made by np.frombuffer."""

    __slots__ = ("value",)
    _what = "numpy scalar"

    def __init__(self, value):
        self.value = value


class _DTypeClass(_Placeholder):
    """What ``numpy.dtypes.XDType`` resolves to: the class as a value, never called."""

    __slots__ = ("cls",)
    _what = "numpy.dtypes class"

    def __init__(self, cls):
        self.cls = cls

    def __call__(self, *args, **kwargs):
        raise UnsafeArrayError(f"numpy.dtypes.{self.cls.__name__}() called: a pickle's dtypes "
                               "may only come from numpy.dtype")


def _safe_reconstruct(subtype, shape, typecode):
    """``numpy.core.multiarray._reconstruct`` as ndarray.__reduce__ calls it, and only so."""
    if subtype is not _NDARRAY or type(shape) is not tuple or shape != (0,) \
            or typecode not in (b"b", "b"):
        raise UnsafeArrayError(f"numpy _reconstruct({_brief(subtype)}, {_brief(shape)}, "
                               f"{_brief(typecode)}): only _reconstruct(numpy.ndarray, (0,), "
                               "b'b') is allowed")
    return _Array()


def _safe_frombuffer(buf, dtype, shape, order, axis_order=None):
    """``numpy.core.numeric._frombuffer`` (protocol 5), data length and layout checked."""
    real = _plain_dtype(dtype, "numpy _frombuffer")
    what = f"numpy _frombuffer of shape {_brief(shape)} and dtype {real}"
    count = _shape_size(shape, what)
    if order not in ("C", "F", "K"):
        raise UnsafeArrayError(f"{what}: order {_brief(order)}")
    if axis_order is not None and (order != "K" or not isinstance(axis_order, (tuple, list))
                                   or not all(_is_int(a) for a in axis_order)
                                   or sorted(axis_order) != list(range(len(shape)))):
        raise UnsafeArrayError(f"{what}: axis order {_brief(axis_order)} is not a permutation "
                               "of the axes")
    raw = _raw_bytes(buf, what, count * real.itemsize)
    return _Array(_from_bytes(raw, real, shape, "C" if order == "K" else order,
                              None if axis_order is None else tuple(axis_order)))


def _safe_scalar(dtype, data=None):
    """``numpy.core.multiarray.scalar(dtype, data)`` for plain dtypes only."""
    real = _plain_dtype(dtype, "numpy scalar")
    raw = _raw_bytes(data, f"numpy scalar of dtype {real}", real.itemsize)
    return _Scalar(np.frombuffer(raw, dtype=real)[0])


_SAFE_NUMPY = {"_reconstruct": _safe_reconstruct, "scalar": _safe_scalar,
               "_frombuffer": _safe_frombuffer}
_PLAIN_DTYPE_CLASSES = (
    "BoolDType", "Int8DType", "Int16DType", "Int32DType", "Int64DType", "UInt8DType",
    "UInt16DType", "UInt32DType", "UInt64DType", "ByteDType", "UByteDType", "ShortDType",
    "UShortDType", "IntDType", "UIntDType", "LongDType", "ULongDType", "LongLongDType",
    "ULongLongDType", "Float16DType", "Float32DType", "Float64DType", "LongDoubleDType",
    "Complex64DType", "Complex128DType", "CLongDoubleDType", "BytesDType", "StrDType")


def _allowed_global(module: str, name: str):
    """The object a pickle may name, or ``None`` if it is not allowed."""
    if module in ("numpy.core.multiarray", "numpy._core.multiarray",
                  "numpy.core.numeric", "numpy._core.numeric") and name in _SAFE_NUMPY:
        return _SAFE_NUMPY[name]
    if module == "numpy" and name == "dtype":
        return _DType
    if module == "numpy" and name == "ndarray":
        return _NDARRAY
    if module == "numpy.dtypes" and name in _PLAIN_DTYPE_CLASSES and hasattr(np, "dtypes"):
        cls = getattr(np.dtypes, name, None)
        return None if cls is None else _DTypeClass(cls)
    if module.split(".")[0] == "chumpy" and name == "Ch":
        return ChumpyArray
    if module.startswith("scipy.sparse"):
        return {"csc_matrix": SparseMatrix, "csr_matrix": CsrMatrix,
                "coo_matrix": CooMatrix}.get(name)
    if module in ("copyreg", "copy_reg") and name == "_reconstructor":
        return _safe_reconstructor
    if module in ("builtins", "__builtin__"):
        if name == "object":
            return object
        if name == "bytes":
            return _empty_bytes
        return _SAFE_CONTAINERS.get(name)
    if (module, name) == ("_codecs", "encode"):
        return _latin1_encode
    return None


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file, source: str):
        super().__init__(file, encoding="latin1", fix_imports=True)
        self._source = source

    def find_class(self, module, name):
        obj = _allowed_global(module, name)
        if obj is None:
            raise UnsafePickleError(
                f"{self._source}: refusing to load global '{module}.{name}': model pickles may "
                "only hold NumPy arrays, chumpy Ch objects, scipy.sparse matrices and plain "
                "containers")
        return obj

    def persistent_load(self, pid):
        raise UnsafePickleError(f"{self._source}: persistent ids are not allowed ({pid!r})")


def _plain(obj, memo=None):
    """Replace stand-ins and NumPy placeholders by NumPy arrays, scalars and dtypes,
    recursively through dicts, lists, tuples, sets and object arrays. An object the pickle
    refers to many times is converted once (``memo``): a 200-byte pickle of lists that hold
    the same list twice, 30 levels deep, would otherwise be walked 2^30 times."""
    if memo is None:
        memo = {}
    key = id(obj)
    if key in memo:
        return memo[key][1]
    out = _plain_one(obj, memo)
    memo[key] = (obj, out)            # obj kept alive: its id is not reused meanwhile
    return out


def _plain_one(obj, memo):
    if isinstance(obj, _Placeholder):
        if isinstance(obj, _Scalar):
            return obj.value
        if isinstance(obj, _DType):
            return obj.real()
        if isinstance(obj, _DTypeClass):
            return obj.cls
        if not isinstance(obj, _Array):
            raise UnsafeArrayError(f"a bare {obj._what} is not data")
        obj = obj.value()
    if isinstance(obj, (ChumpyArray, SparseMatrix)):
        return obj.to_array()
    if isinstance(obj, np.ndarray) and obj.dtype.hasobject:
        if obj.size == 1:
            return _plain(obj.reshape(-1)[0], memo)   # how np.save / np.savez store one object
        out = np.empty_like(obj)                  # same shape and memory order
        for index in np.ndindex(obj.shape):
            out[index] = _plain(obj[index], memo)
        return out
    if isinstance(obj, dict):
        return {_plain(k, memo): _plain(v, memo) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set, frozenset)):
        return type(obj)(_plain(v, memo) for v in obj)
    return obj


def loads(data: bytes, source: str = "<bytes>"):
    """Restricted load of a pickle held in memory; see :func:`load`."""
    try:
        return _plain(_RestrictedUnpickler(io.BytesIO(data), source).load())
    except UnsafePickleError as exc:
        if str(exc).startswith(f"{source}: "):
            raise
        raise type(exc)(f"{source}: {exc}") from None
    except (MemoryError, RecursionError) as exc:   # no traceback: the message says it all
        what = "nested too deeply" if isinstance(exc, RecursionError) else "out of memory"
        raise pickle.UnpicklingError(f"{source}: not a readable pickle ({what})") from None
    except Exception as exc:  # truncated or corrupt streams raise many types
        raise pickle.UnpicklingError(f"{source}: not a readable pickle ({exc})") from exc


def load(path):
    """Load a model pickle with the allow-list; chumpy and sparse objects become arrays."""
    with open(path, "rb") as fh:
        return loads(fh.read(), str(path))


class _Py2Pickler(pickle._Pickler):
    """Protocol-2 pickler that writes what Python 2 wrote for the SMPL files.

    Byte strings and ASCII text become Python-2 ``str`` (``BINSTRING``), NumPy's reconstructor
    is named by its 1.x path, and the stand-ins are named by chumpy's and scipy's class paths.
    """

    def __init__(self, file):
        super().__init__(file, protocol=2, fix_imports=True)

    def _write_py2_str(self, raw: bytes):
        if len(raw) < 256:
            self.write(pickle.SHORT_BINSTRING + struct.pack("<B", len(raw)) + raw)
        else:
            self.write(pickle.BINSTRING + struct.pack("<i", len(raw)) + raw)

    def save_bytes(self, obj):
        self._write_py2_str(bytes(obj))
        self.memoize(obj)

    def save_str(self, obj):
        if obj.isascii():
            self._write_py2_str(obj.encode("ascii"))
            self.memoize(obj)
        else:
            super().save_str(obj)

    def save_global(self, obj, name=None):
        path = getattr(obj, "pickle_path", None) if isinstance(obj, type) else None
        if path is None:
            for key, func in _NUMPY_GLOBALS.items():
                if obj is func:
                    path = ("numpy.core.multiarray", key)
        if path is None and obj is np.dtype:
            path = ("numpy", "dtype")
        if path is None:
            return super().save_global(obj, name)
        self.write(pickle.GLOBAL + f"{path[0]}\n{path[1]}\n".encode("ascii"))
        self.memoize(obj)

    dispatch = dict(pickle._Pickler.dispatch)
    dispatch[bytes] = save_bytes
    dispatch[str] = save_str
    dispatch[type] = save_global


def dump_py2(obj, path):
    """Write ``obj`` as a Python-2 compatible protocol-2 pickle (see :class:`_Py2Pickler`)."""
    with open(path, "wb") as fh:
        _Py2Pickler(fh).dump(obj)
