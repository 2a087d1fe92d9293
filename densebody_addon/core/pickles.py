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

:func:`dump_py2` writes the same layout (protocol 2, Python-2 ``str`` opcodes, chumpy and scipy
class paths, the full object states) so that the synthetic body is stored as the licensed files
are.
"""
from __future__ import annotations

import copyreg
import io
import pickle
import struct

import numpy as np

__all__ = ["UnsafePickleError", "load", "loads", "dump_py2", "ChumpyArray", "SparseMatrix"]


class UnsafePickleError(pickle.UnpicklingError):
    """A pickle asked for a global that is not on the allow-list."""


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
        x = self.x
        return x.to_array() if isinstance(x, (ChumpyArray, SparseMatrix)) else np.asarray(x)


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
        self.shape = tuple(int(s) for s in state.get("_shape", state.get("shape", ())))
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
        if len(self.shape) != 2:
            raise ValueError(f"sparse matrix has shape {self.shape!r}, expected 2-D")
        rows, cols = self.shape
        data = np.asarray(self.data)
        out = np.zeros((rows, cols), dtype=data.dtype if data.size else np.float64)
        if self.format == "coo" or self.indptr is None:
            np.add.at(out, (np.asarray(self.row), np.asarray(self.col)), data)
            return out
        indices, indptr = np.asarray(self.indices), np.asarray(self.indptr)
        major = np.repeat(np.arange(len(indptr) - 1), np.diff(indptr))
        if self.format == "csr":
            np.add.at(out, (major, indices), data)
        else:
            np.add.at(out, (indices, major), data)
        return out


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


_NUMPY_GLOBALS = {
    "_reconstruct": np.zeros(1).__reduce__()[0],
    "scalar": np.float64(0).__reduce__()[0],
    "_frombuffer": np.zeros(1).__reduce_ex__(5)[0],
}


def _allowed_global(module: str, name: str):
    """The object a pickle may name, or ``None`` if it is not allowed."""
    if module in ("numpy.core.multiarray", "numpy._core.multiarray",
                  "numpy.core.numeric", "numpy._core.numeric") and name in _NUMPY_GLOBALS:
        return _NUMPY_GLOBALS[name]
    if module == "numpy" and name in ("dtype", "ndarray"):
        return getattr(np, name)
    if module == "numpy.dtypes" and name.endswith("DType") and hasattr(np, "dtypes"):
        return getattr(np.dtypes, name, None)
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


def _plain(obj):
    """Replace stand-ins by NumPy arrays, recursively through dicts, lists and tuples."""
    if isinstance(obj, (ChumpyArray, SparseMatrix)):
        return obj.to_array()
    if isinstance(obj, np.ndarray) and obj.dtype.hasobject and obj.size == 1:
        return _plain(obj.reshape(-1)[0])     # how np.savez stores a single object
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_plain(v) for v in obj)
    return obj


def loads(data: bytes, source: str = "<bytes>"):
    """Restricted load of a pickle held in memory; see :func:`load`."""
    try:
        return _plain(_RestrictedUnpickler(io.BytesIO(data), source).load())
    except UnsafePickleError:
        raise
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
