"""A ``--format h5`` job's maps, read: ``OUT/maps.h5`` (written by
:mod:`densebody_addon.job.store`) by index, in any order.

    store = MapStore(OUT)                  # or OUT/maps.h5
    item = store[k]                        # {"map", "imagename", "offset", "scale", "index"}
    store.decoded(k)                       # (S, S, 3) float32 in the maps' units, 0 off the mask
    len(store), store.mask, store.levels, store.encoding

``store[k]["map"]`` is the map as stored, (S, S, 3) uint8 / uint16 / float16 / float32 (x, y,
z; row 0 at the top), ``offset`` / ``scale`` (3,) decode it: ``x = offset + map / levels *
scale`` on ``mask`` (levels 255, 65535, or 1 for float maps). ``image`` (with ``--images``
only: a DataLoader's collation takes no None): the frame's crop, relative to OUT.

A :class:`MapStore` is a PyTorch ``Dataset`` as it stands (``__len__`` and ``__getitem__``
returning NumPy arrays and strings; nothing here imports torch): each process opens the file
for itself on first use, so a DataLoader's forked or spawned workers read their own handle
(HDF5 handles do not survive a fork), and it pickles without its handle. ``transform``: a
function applied to each item (e.g. to tensors). The small arrays (names, decode parameters)
are read once; a map is one HDF5 chunk read.
"""
from __future__ import annotations

import os

import numpy as np

from .posmap import MAX_SIZE

__all__ = ["MapStore", "MapStoreError", "STORE_NAME"]

STORE_NAME = "maps.h5"
STORE_VERSION = "densebody-maps-1"


class MapStoreError(ValueError):
    """A maps.h5 that cannot be read; the message names the file and the key."""


class MapStore:
    def __init__(self, path, transform=None):
        path = os.fspath(path)
        if os.path.isdir(path):
            path = os.path.join(path, STORE_NAME)
        self.path, self.transform = os.path.abspath(path), transform
        self._h5, self._maps, self._pid = None, None, None
        self._starts, self._files, self._parts = None, None, {}
        fh = self._file()
        try:
            version = fh.attrs.get("format_version")
            version = version.decode() if isinstance(version, bytes) else version
            if version != STORE_VERSION:
                raise MapStoreError(f"{self.path}: attribute 'format_version': expected "
                                    f"{STORE_VERSION!r}, found {version!r}")
            maps = self._dataset(fh, "maps")
            if maps.ndim != 4 or maps.shape[3] != 3 or maps.shape[1] != maps.shape[2]:
                raise MapStoreError(f"{self.path}: key 'maps': expected (N, S, S, 3), found "
                                    f"{maps.shape}")
            n, self.size = maps.shape[0], maps.shape[1]
            if not 1 <= self.size <= MAX_SIZE:
                self._fail("maps", f"maps of 1 to {MAX_SIZE} pixels a side", maps.shape)
            self.dtype = maps.dtype
            self.encoding = str(fh.attrs.get("encoding", ""))
            if self.dtype.name not in ("uint8", "uint16", "float16", "float32"):
                self._fail("maps", "uint8, uint16, float16 or float32 maps", self.dtype)
            self.levels = self._levels(fh)
            if (self.dtype.kind == "u" and self.levels != float(
                    np.iinfo(self.dtype).max)) or (self.dtype.kind == "f" and self.levels != 1):
                raise MapStoreError(f"{self.path}: attribute 'levels': expected the levels of "
                                    f"the maps' {self.dtype} (255 for uint8, 65535 for uint16, "
                                    f"0 for floats), found {fh.attrs.get('levels')!r}")
            self.mask = self._array(fh, "mask", (self.size, self.size)).astype(bool)
            if not self.mask.any():
                self._fail("mask", "the pixels the maps cover", "no pixel")
            sources = maps.virtual_sources() if maps.is_virtual else []
            self._sources_there(sources)
            self.offset = self._array(fh, "map_offset", (n, 3), finite=True)
            self.scale = self._array(fh, "map_scale", (n, 3), finite=True)
            self.row = self._array(fh, "row", (n,), kinds="iu").astype(np.int64)
            self.names = self._strings(fh, "imagename", n)
            self.images = self._strings(fh, "image", n) if "image" in fh else None
            if "part_start" in fh or "part_file" in fh:
                self._starts, self._files = self._parts_of(fh, maps, sources, n)
        except (KeyError, OSError, ValueError, TypeError, AttributeError, IndexError) as exc:
            self.close()
            if isinstance(exc, MapStoreError):
                raise
            raise MapStoreError(f"{self.path}: not a readable maps.h5 ({exc})") from None
        self._n = n

    @staticmethod
    def _dataset(fh, key):
        if key not in fh:
            raise MapStoreError(f"{fh.filename}: key '{key}': missing")
        return fh[key]

    def _fail(self, key, expected, found):
        raise MapStoreError(f"{self.path}: key '{key}': expected {expected}, found {found}")

    def _array(self, fh, key, shape, kinds="biuf", finite=False) -> np.ndarray:
        """A small dataset read whole, of ``shape`` and a numeric dtype (``kinds``)."""
        ds = self._dataset(fh, key)
        if not hasattr(ds, "dtype") or ds.dtype.kind not in kinds or ds.shape != shape:
            self._fail(key, f"{shape} numbers", f"{getattr(ds, 'shape', None)} of "
                       f"{getattr(ds, 'dtype', type(ds).__name__)}")
        arr = np.asarray(ds[()], np.float64 if kinds == "biuf" else None)
        if finite and not np.isfinite(arr).all():
            self._fail(key, "finite values", f"{int(np.count_nonzero(~np.isfinite(arr)))} "
                       "NaN/inf entries")
        return arr

    def _strings(self, fh, key, n) -> list:
        ds = self._dataset(fh, key)
        if not hasattr(ds, "dtype") or ds.dtype.kind not in "SOU" or ds.shape != (n,):
            self._fail(key, f"({n},) strings", f"{getattr(ds, 'shape', None)} of "
                       f"{getattr(ds, 'dtype', type(ds).__name__)}")
        out = []
        for k, x in enumerate(ds[()]):
            if isinstance(x, bytes):
                try:
                    x = x.decode("utf-8")
                except UnicodeDecodeError:
                    self._fail(key, "UTF-8 strings", f"undecodable bytes in row {k}")
            if not isinstance(x, str):
                self._fail(key, "strings", f"{type(x).__name__} in row {k}")
            out.append(x)
        return out

    def _levels(self, fh) -> float:
        raw = fh.attrs.get("levels", 0.0)
        try:
            levels = float(np.asarray(raw).reshape(()))
        except (TypeError, ValueError):
            levels = float("nan")
        if not (np.isfinite(levels) and levels >= 0):
            raise MapStoreError(f"{self.path}: attribute 'levels': expected 255, 65535 or 0 "
                                f"(float maps), found {raw!r}")
        return levels or 1.0

    def _sources_there(self, sources) -> None:
        """Every part file the virtual dataset 'maps' reads (``sources``) is there: HDF5 reads
        a missing one as zeros, without a word."""
        for source in sources:
            where = os.path.join(os.path.dirname(self.path), source.file_name)
            if source.file_name != "." and not os.path.isfile(where):
                self._fail("maps", "a virtual dataset whose part files exist",
                           f"{source.file_name} missing")

    def _parts_of(self, fh, maps, sources, n):
        """part_start (P + 1,) from 0 to N and part_file (P,): which part file holds which
        maps. They must say what the virtual dataset 'maps' says: the fast read takes a map
        from its part file directly, and parts listed out of order would give another map."""
        files = self._strings(fh, "part_file", len(fh["part_file"]) if "part_file" in fh
                              else 0)
        starts = self._array(fh, "part_start", (len(files) + 1,), kinds="iu").astype(np.int64)
        if starts[0] != 0 or starts[-1] != n or np.any(np.diff(starts) < 0):
            self._fail("part_start", f"offsets rising from 0 to {n}", starts.tolist()[:8])
        if not maps.is_virtual:
            self._fail("maps", "the virtual dataset over the parts part_file names",
                       "a plain dataset")
        listed = sorted((int(vs.vspace.get_select_bounds()[0][0]),
                         os.path.normpath(vs.file_name)) for vs in sources)
        said = sorted((int(starts[p]), os.path.normpath(f)) for p, f in enumerate(files)
                      if starts[p + 1] > starts[p])
        if listed != said:
            self._fail("part_file", "the parts and first rows of the virtual dataset 'maps'",
                       "other parts or rows")
        return starts, files

    def _file(self):
        """This process's handle (opened on first use in each process)."""
        if self._h5 is None or self._pid != os.getpid():
            import h5py
            if not os.path.isfile(self.path):
                raise MapStoreError(f"{self.path}: no such file")
            try:
                # the virtual dataset's sources are named relative to the store's folder
                self._h5 = h5py.File(self.path, "r")
            except OSError as exc:
                raise MapStoreError(f"{self.path}: not an HDF5 file ({exc})") from None
            self._maps, self._pid = self._h5.get("maps"), os.getpid()
        return self._h5

    def __len__(self):
        return self._n

    def _index(self, k) -> int:
        k = int(k)
        if k < 0:
            k += self._n
        if not 0 <= k < self._n:
            raise IndexError(f"{self.path}: map {k} of {self._n}")
        return k

    def _part(self, p):
        """(file descriptor, byte offset of its maps) of part ``p``, or None where its maps are
        not one plain contiguous array (then the virtual dataset reads them). Descriptors are
        kept (at most MAX_OPEN); reads at an offset share them safely with forked processes."""
        entry = self._parts.get(p)
        if entry is None:
            import h5py
            path = os.path.join(os.path.dirname(self.path), self._files[p])
            try:
                with h5py.File(path, "r") as fh:
                    ds = fh["maps"]
                    plain = (ds.chunks is None and ds.compression is None
                             and ds.dtype == self.dtype and ds.shape[1:] == (self.size,) * 2 + (3,)
                             and ds.shape[0] == self._starts[p + 1] - self._starts[p])
                    offset = ds.id.get_offset() if plain else None
                entry = (os.open(path, os.O_RDONLY), offset) if offset is not None else False
            except (OSError, KeyError) as exc:
                raise MapStoreError(f"{path}: a part of {self.path} cannot be read "
                                    f"({exc})") from None
            if len(self._parts) >= self.MAX_OPEN:           # the oldest goes
                old = next(iter(self._parts))
                if self._parts[old]:
                    os.close(self._parts[old][0])
                del self._parts[old]
            self._parts[p] = entry
        return entry or None

    MAX_OPEN = 256

    def stored(self, k) -> np.ndarray:
        """Map ``k`` as stored, (S, S, 3)."""
        k = self._index(k)
        if self._starts is not None:
            import bisect
            p = bisect.bisect_right(self._starts, k) - 1
            entry = self._part(p)
            if entry is not None:
                out = np.empty((self.size, self.size, 3), self.dtype)
                at = entry[1] + (k - int(self._starts[p])) * out.nbytes
                if os.preadv(entry[0], [out], at) == out.nbytes:
                    return out
                raise MapStoreError(f"{self.path}: map {k}: its part "
                                    f"{self._files[p]} is shorter than its maps")
        self._file()
        try:
            return self._maps[k]
        except (OSError, ValueError) as exc:       # e.g. a part file gone
            raise MapStoreError(f"{self.path}: map {k} cannot be read ({exc})") from None

    def decoded(self, k) -> np.ndarray:
        """Map ``k`` in the maps' units (image pixels, or metres with --align none), float32,
        0 off the mask."""
        k = self._index(k)
        raw = self.stored(k).astype(np.float32)
        out = self.offset[k].astype(np.float32) + raw * (self.scale[k] / self.levels).astype(
            np.float32)
        out[~self.mask] = 0
        return out

    def __getitem__(self, k) -> dict:
        k = self._index(k)
        item = {"map": self.stored(k), "imagename": self.names[k], "offset": self.offset[k],
                "scale": self.scale[k], "index": k}
        if self.images is not None:
            item["image"] = self.images[k]
        return self.transform(item) if self.transform is not None else item

    def __iter__(self):
        for k in range(self._n):
            yield self[k]

    def close(self):
        if self._h5 is not None and self._pid == os.getpid():
            self._h5.close()
        self._h5 = self._maps = None
        for entry in self._parts.values():
            if entry:
                os.close(entry[0])
        self._parts = {}

    def __getstate__(self):       # pickled for a spawned process: no handles, no descriptors
        state = dict(self.__dict__)
        state["_h5"] = state["_maps"] = state["_pid"] = None
        state["_parts"] = {}
        return state

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
