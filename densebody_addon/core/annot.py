"""Human3.6M-style ``annot.h5`` files (HMR's layout): checks, chunked reading, conventions.

Keys: ``center (N, 2)``, ``gt2d (N, 42)`` or ``(N, 14, 3)`` (14 LSP joints x (x, y,
confidence), image pixels, y down), ``gt3d (N, 42)`` or ``(N, 14, 3)`` (camera frame, y down,
z forward), ``height``, ``width`` (also spelt ``weidth``, as in DenseBody's original
recipe), ``imagename`` (bytes), ``pose (N, 72)``, ``shape (N, 10)``, ``smpl_joint``. ``height`` / ``width`` may be per
row ``(N,)`` or one value for all.

:meth:`AnnotFile.rows` applies DenseBody's conventions: gt2d's confidence is dropped and its y
flipped with the image height (``height - y``: y up), gt3d's y and z are negated (y up, z
backward). Everything is read in chunks (h5py, imported here only), so memory stays flat.
"""
from __future__ import annotations

import os

import numpy as np

__all__ = ["AnnotError", "AnnotFile", "open_annot", "write_annot"]

REQUIRED = ("gt2d", "gt3d", "imagename", "pose", "shape")
CHUNK = 8192


class AnnotError(ValueError):
    """An annot.h5 that cannot be used as it is; the message names the file and the key."""


def _h5py(path):
    try:
        import h5py
    except ImportError as exc:   # pragma: no cover - installed everywhere the job runs
        raise AnnotError(f"{path}: reading annot.h5 needs h5py (pip install h5py, or apt "
                         "install python3-h5py for Debian's blender)") from exc
    return h5py


class AnnotFile:
    """An open, checked annot.h5. ``len()`` rows; :meth:`rows` reads a range."""

    def __init__(self, path):
        self.path = os.fspath(path)
        if not os.path.isfile(self.path):
            raise AnnotError(f"{self.path}: no such file")
        h5py = _h5py(self.path)
        try:
            self._h5 = h5py.File(self.path, "r")
        except OSError as exc:
            raise AnnotError(f"{self.path}: not an HDF5 file ({exc})") from exc
        try:
            self._check()
        except AnnotError:
            self._h5.close()
            raise
        except (KeyError, OSError, RuntimeError, ValueError, TypeError) as exc:
            self._h5.close()
            raise AnnotError(f"{self.path}: not a readable annot.h5 ({exc})") from None

    def fail(self, key, expected, found):
        raise AnnotError(f"{self.path}: key '{key}': expected {expected}, found {found}")

    def _dataset(self, key):
        import h5py
        try:
            node = self._h5[key]
        except (KeyError, OSError, RuntimeError, ValueError) as exc:
            # a dangling soft link, an external link to a missing file, a corrupt symbol table
            raise AnnotError(f"{self.path}: key '{key}': cannot be read ({exc})") from None
        if not isinstance(node, h5py.Dataset):
            self.fail(key, "a dataset", type(node).__name__)
        return node

    def _check(self):
        keys = set(self._h5.keys())
        missing = [k for k in REQUIRED if k not in keys]
        self.width_key = "width" if "width" in keys else ("weidth" if "weidth" in keys else None)
        if "height" not in keys:
            missing.append("height")
        if self.width_key is None:
            missing.append("width")
        if missing:
            raise AnnotError(f"{self.path}: missing keys {missing} (has {sorted(keys)})")
        n = self._dataset("pose").shape[0] if self._dataset("pose").ndim else 0
        self.num_rows = n
        if n == 0:
            self.fail("pose", "at least one row", "0 rows")
        for key, tail in (("pose", (72,)), ("shape", (10,))):
            ds = self._dataset(key)
            if ds.ndim != 2 or ds.shape[1] != tail[0]:
                self.fail(key, f"shape (N, {tail[0]})", ds.shape)
        for key in ("gt2d", "gt3d"):
            ds = self._dataset(key)
            if ds.shape[1:] not in ((42,), (14, 3)):
                self.fail(key, "shape (N, 42) or (N, 14, 3)", ds.shape)
        for key in ("pose", "shape", "gt2d", "gt3d", "height", self.width_key) + (
                ("center",) if "center" in keys else ()):
            ds = self._dataset(key)
            if ds.dtype.kind not in "biuf":
                self.fail(key, "numbers", f"dtype {ds.dtype}")
        names = self._dataset("imagename")
        if names.dtype.kind not in "SUO" or names.ndim != 1:
            self.fail("imagename", "(N,) strings", f"{names.shape} of dtype {names.dtype}")
        for key in REQUIRED + (("center",) if "center" in keys else ()):
            if self._dataset(key).shape[0] != n:
                self.fail(key, f"{n} rows (as 'pose' has)", self._dataset(key).shape[0])
        for key in ("height", self.width_key):
            ds = self._dataset(key)
            # one value, or one per row as (N,) or (N, 1): a (2, N / 2) array has N values
            # that are not the rows'
            if not (ds.size == 1 or ds.shape in ((n,), (n, 1))):
                self.fail(key, f"one value or {n} (one per row)", ds.shape)
        for key in REQUIRED + ("height", self.width_key) + (
                ("center",) if "center" in keys else ()):
            self._check_storage(key, self._dataset(key))

    def _beside(self, name, prefix_variable):
        """A file a dataset names, where HDF5 looks for it: absolute; else under the folder
        ``prefix_variable`` names (HDF5_VDS_PREFIX, HDF5_EXTFILE_PREFIX; ``${ORIGIN}``: this
        file's folder); else, for a virtual dataset's source, beside this file, and for
        external raw data, in the working folder. None where it is not there."""
        if os.path.isabs(name):
            return name if os.path.isfile(name) else None
        here = os.path.dirname(os.path.abspath(self.path))
        prefix = os.environ.get(prefix_variable, "").replace("${ORIGIN}", here)
        where = os.path.join(prefix or (here if prefix_variable == "HDF5_VDS_PREFIX" else
                                        os.getcwd()), name)
        return where if os.path.isfile(where) else None

    def _check_storage(self, key, ds):
        """A dataset whose values live in other files (a virtual dataset's sources, external
        raw storage): each of those must be there and whole. HDF5 reads a missing source as
        the fill value and a short raw file as zeros, without a word: rows of zeros."""
        import h5py
        if ds.is_virtual:
            for source in ds.virtual_sources():
                if source.file_name == ".":
                    continue
                where = self._beside(source.file_name, "HDF5_VDS_PREFIX")
                if where is None:
                    self.fail(key, "a virtual dataset whose sources exist",
                              f"its source {source.file_name} missing")
                try:
                    with h5py.File(where, "r") as fh:
                        found = isinstance(fh.get(source.dset_name), h5py.Dataset)
                except OSError as exc:
                    self.fail(key, "a virtual dataset whose sources are HDF5 files",
                              f"{where} ({' '.join(str(exc).split())})")
                if not found:
                    self.fail(key, "a virtual dataset whose sources exist",
                              f"no dataset {source.dset_name!r} in {where}")
        segments = ds.external
        if segments:
            need, start = ds.size * ds.dtype.itemsize, 0
            for name, offset, size in segments:
                if start >= need:
                    break
                where = self._beside(name, "HDF5_EXTFILE_PREFIX")
                if where is None:
                    self.fail(key, "external raw data files that exist", f"{name} missing")
                part = min(size, need - start)
                if os.path.getsize(where) < offset + part:
                    self.fail(key, f"external raw data of {offset + part} bytes in {where}",
                              f"{os.path.getsize(where)} bytes")
                start += part

    def _check_range(self, a, b) -> None:
        if not (isinstance(a, (int, np.integer)) and isinstance(b, (int, np.integer))
                and 0 <= a <= b <= self.num_rows):
            raise IndexError(f"{self.path}: rows {a}..{b}: expected a range within "
                             f"0..{self.num_rows}")

    def _read(self, key, a, b):
        self._check_range(a, b)
        try:
            return self._dataset(key)[a:b]
        except (KeyError, OSError, RuntimeError, ValueError) as exc:
            raise AnnotError(f"{self.path}: key '{key}': rows {a}..{b} cannot be read "
                             f"({exc})") from None

    def names(self, a, b):
        """Image names of rows a:b; undecodable or unsafe names are an AnnotError."""
        raw = self._read("imagename", a, b)
        out = []
        for k, name in enumerate(raw):
            if isinstance(name, bytes):
                try:
                    name = name.decode("utf-8")
                except UnicodeDecodeError:
                    self.fail("imagename", "UTF-8 names", f"undecodable bytes in row {a + k}")
            elif not isinstance(name, str):      # an object dataset of arrays, numbers, ...
                self.fail("imagename", "strings or bytes",
                          f"{type(name).__name__} {name!r:.60} in row {a + k}")
            # a leading "/" is DenseBody's form (its loader joins root + name): relative too
            if not name.strip("/") or ".." in name.split("/") or "\\" in name or "\x00" in name:
                self.fail("imagename", "relative names without '..', '\\' or NUL",
                          f"{name!r} in row {a + k}")
            out.append(name)
        return out

    def __len__(self):
        return self.num_rows

    def close(self):
        self._h5.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _per_row(self, key, a, b):
        ds = self._dataset(key)
        if ds.size == 1:
            self._check_range(a, b)
            return np.full(b - a, float(np.asarray(ds[()]).reshape(-1)[0]))
        return np.asarray(self._read(key, a, b), np.float64).reshape(-1)

    def raw(self, key, a, b) -> np.ndarray:
        """Rows a:b of one key as stored (float64 for numbers)."""
        return np.asarray(self._read(key, a, b), np.float64)

    def rows(self, a: int, b: int) -> dict:
        """Rows a:b with DenseBody's conventions: ``gt2d (n, 14, 2)`` y up, ``gt3d (n, 14, 3)``
        y up and z backward, ``pose (n, 72)``, ``shape (n, 10)``, ``height``, ``width`` (n,),
        ``imagename`` (list), ``valid (n,)`` (no NaN/inf in pose, shape, gt2d, gt3d, sizes)."""
        gt2d = self.raw("gt2d", a, b).reshape(-1, 14, 3)
        gt3d = self.raw("gt3d", a, b).reshape(-1, 14, 3)
        pose, shape = self.raw("pose", a, b), self.raw("shape", a, b)
        height, width = self._per_row("height", a, b), self._per_row(self.width_key, a, b)
        valid = np.ones(b - a, bool)
        for arr in (gt2d, gt3d, pose, shape, height[:, None], width[:, None]):
            valid &= np.all(np.isfinite(arr.reshape(b - a, -1)), axis=1)
        xy = gt2d[:, :, :2].copy()
        xy[:, :, 1] = height[:, None] - xy[:, :, 1]
        g3 = gt3d * np.array([1.0, -1.0, -1.0])
        return {"gt2d": xy, "gt3d": g3, "pose": pose, "shape": shape, "height": height,
                "width": width, "imagename": self.names(a, b), "valid": valid}


def open_annot(path) -> AnnotFile:
    return AnnotFile(path)


def write_annot(path, data: dict) -> None:
    """Write an annot.h5 in HMR's layout from arrays (for the synthetic dataset and tests):
    keys as given; ``imagename`` as bytes. Written to a temporary name, then renamed."""
    h5py = _h5py(path)
    path = os.fspath(path)
    tmp = path + ".part"
    with h5py.File(tmp, "w") as fh:
        for key, value in data.items():
            if key == "imagename":
                value = np.array([str(v).encode("utf-8") for v in value], dtype="S")
            fh.create_dataset(key, data=value)
    os.replace(tmp, path)
