"""A position map file and what decodes it: the one reader of decode parameters.

A map file stores values (in [0, 1] for PNG); ``x = offset + value * scale`` (per axis) turns
them into the body's units. Those parameters come from

- the sidecar ``<map>.json`` (``blender.images.save_position_map``): ``offset``, ``scale``
  (3 numbers each), optionally ``encoding``, ``bits``, ``units`` (default: metres);
- or, for a map of a finished dataset job OUT (no sidecar), ``OUT/annot_convert.npy``: the row
  whose ``mapname`` (the map's path relative to OUT) is the map, columns ``map_offset`` and
  ``map_scale``; the units follow the job's ``--align`` (image: image pixels, none: metres)
  and ``--layout densebody`` maps hold x, y, z in B, G, R order (an RGB reader sees z, y, x).

Without either the map's units are unknown: :func:`read_map` refuses it unless asked for the
map's own units (the stored values, offset 0 and scale 1). Anything wrong with the
parameters raises :class:`MapFileError`, one line naming the file and the key.

NumPy only: ``.npy`` maps are read here; image files through a ``load_image`` function the
caller passes (Blender's image API, ``densebody_addon.blender.images.load_image``).
"""
from __future__ import annotations

import json
import math
import os
import pickle
from dataclasses import dataclass

import numpy as np

__all__ = ["MapFileError", "UnknownUnitsError", "DecodeParameters", "DatasetMaps", "MapFile",
           "sidecar_path", "read_sidecar", "decode_parameters", "find_dataset", "read_stored",
           "read_map", "MAP_UNITS"]

MAP_UNITS = "map"           # the units of a map without decode parameters: its stored values


class MapFileError(ValueError):
    """A map file or its decode parameters cannot be used; the message (one line) names the
    file and the key."""


class UnknownUnitsError(MapFileError):
    """A map without decode parameters (no sidecar, not a dataset job's map) where they were
    required; ``dataset``: the job folder the map lies in (its maps/), if any."""

    def __init__(self, message, dataset=None):
        super().__init__(message)
        self.dataset = dataset


@dataclass(frozen=True)
class DecodeParameters:
    """``x = offset + stored * scale`` per axis. ``units``: "metres", "pixels" (image pixels,
    the dataset job's ``--align image``), another sidecar's word, or ``"map"`` (unknown: the
    stored values as they are); ``channels``: the axes in the order an RGB reader sees them
    ("zyx" for DenseBody's BGR files); ``source``: the file they came from ("" for "map")."""

    offset: np.ndarray        # (3,) float64
    scale: np.ndarray         # (3,) float64
    units: str = "metres"
    encoding: str = "bbox"
    bits: int = None
    channels: str = "xyz"
    source: str = ""

    @classmethod
    def map_units(cls) -> "DecodeParameters":
        """The stored values as they are (offset 0, scale 1)."""
        return cls(np.zeros(3), np.ones(3), MAP_UNITS, MAP_UNITS, None, "xyz", "")

    @property
    def known(self) -> bool:
        return self.units != MAP_UNITS

    def ordered(self, stored) -> np.ndarray:
        """The stored values (H, W, 3) as read by an RGB reader, channels put in x, y, z order."""
        stored = np.asarray(stored)
        return stored[..., ::-1] if self.channels == "zyx" else stored

    def decode(self, stored, mask=None) -> np.ndarray:
        """(H, W, 3) float64 in ``units``; 0 off ``mask`` (H, W) when given."""
        out = self.offset[None, None] + self.ordered(stored).astype(np.float64) * self.scale
        if mask is not None:
            out[~np.asarray(mask, bool)] = 0.0
        return out

    def encoded(self, stored, mask):
        """A :class:`posmap.EncodedMaps` of this one map (decode() gives the same values)."""
        from .posmap import EncodedMaps
        return EncodedMaps(np.asarray(self.ordered(stored))[None], self.offset[None],
                           self.scale[None], self.encoding, mask, self.bits)


def sidecar_path(map_path) -> str:
    return os.fspath(map_path) + ".json"


def _numbers(path, info, key):
    """info[key] as (3,) float64, or MapFileError naming path and key."""
    if key not in info:
        raise MapFileError(f"{path}: no '{key}' (decode parameters: x = offset + value * scale, "
                           "3 numbers each)")
    value = info[key]
    if (not isinstance(value, list) or
            not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
        raise MapFileError(f"{path}: '{key}' must be a list of 3 numbers (x, y, z), found "
                           f"{json.dumps(value)[:60]}")
    if len(value) != 3:
        raise MapFileError(f"{path}: '{key}' holds {len(value)} numbers, expected 3 (x, y, z)")
    if not all(math.isfinite(v) for v in value):
        raise MapFileError(f"{path}: '{key}' holds NaN or inf ({json.dumps(value)})")
    return np.array(value, np.float64)


def read_sidecar(path) -> DecodeParameters:
    """The decode parameters of a ``<map>.json`` sidecar (its own path given)."""
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as fh:
            text = fh.read()
    except UnicodeDecodeError:
        raise MapFileError(f"{path}: not JSON (not UTF-8 text)") from None
    except OSError as exc:
        raise MapFileError(f"{path}: cannot read it ({exc.strerror or exc})") from None
    try:
        info = json.loads(text)
    except json.JSONDecodeError as exc:
        raise MapFileError(f"{path}: not JSON ({exc.msg} at line {exc.lineno}, column "
                           f"{exc.colno})") from None
    except RecursionError:
        raise MapFileError(f"{path}: not JSON of decode parameters (nested too deeply)") from None
    if not isinstance(info, dict):
        raise MapFileError(f"{path}: expected a JSON object with 'offset' and 'scale', found "
                           f"a {type(info).__name__}")
    offset, scale = _numbers(path, info, "offset"), _numbers(path, info, "scale")
    if np.any(scale == 0):
        raise MapFileError(f"{path}: 'scale' holds a 0 ({scale.tolist()}): that axis would "
                           "decode to one value")
    for key in ("encoding", "units"):
        if key in info and not isinstance(info[key], str):
            raise MapFileError(f"{path}: '{key}' must be a string, found "
                               f"{json.dumps(info[key])[:60]}")
    bits = info.get("bits")
    if bits is not None and (isinstance(bits, bool) or not isinstance(bits, int)
                             or not 1 <= bits <= 32):
        raise MapFileError(f"{path}: 'bits' must be null or the integer bit depth (8, 16), "
                           f"found {json.dumps(bits)[:60]}")
    units = info.get("units", "metres")
    if units == MAP_UNITS:
        raise MapFileError(f"{path}: 'units' cannot be '{MAP_UNITS}' (the word for no decode "
                           "parameters)")
    return DecodeParameters(offset, scale, units, info.get("encoding", "bbox"), bits, "xyz",
                            path)


class DatasetMaps:
    """The maps of a finished dataset job OUT and their decode parameters, from
    ``OUT/annot_convert.npy`` (read once, by ``dataset.load_dataset``: plain arrays only)."""

    def __init__(self, out):
        from .dataset import load_dataset
        self.out = os.fspath(out)
        self.path = os.path.join(self.out, "annot_convert.npy")
        if not os.path.isfile(self.path):
            raise MapFileError(f"{self.path}: no such file (not a finished dataset job: run it "
                               "to the end, or --merge its shards)")
        try:
            data = load_dataset(self.out)
        except (OSError, ValueError, KeyError, EOFError, pickle.UnpicklingError) as exc:
            if isinstance(exc, OSError) and exc.filename:
                msg = f"{exc.filename}: {exc.strerror or exc}"
            else:
                msg = str(exc.args[0] if isinstance(exc, KeyError) and exc.args else exc)
            msg = (msg.strip().splitlines() or [type(exc).__name__])[0]
            if isinstance(exc, KeyError) or not msg.startswith(self.out):
                msg = f"{self.path}: not a dataset job's annotation ({msg})"
            raise MapFileError(msg) from None
        for key in ("mapname", "map_offset", "map_scale"):
            if key not in data:
                raise MapFileError(f"{self.path}: no '{key}' (expected a dataset job's "
                                   "annot_convert.npy)")
        names = np.asarray(data["mapname"]).reshape(-1)
        n = len(names)
        self.offset = np.asarray(data["map_offset"], np.float64)
        self.scale = np.asarray(data["map_scale"], np.float64)
        for key, arr in (("map_offset", self.offset), ("map_scale", self.scale)):
            if arr.shape != (n, 3):
                raise MapFileError(f"{self.path}: '{key}' has shape {arr.shape}, expected "
                                   f"({n}, 3) (one row a map of 'mapname')")
        options = data.get("producer", {}).get("options", {}) \
            if isinstance(data.get("producer"), dict) else {}
        self.units = "pixels" if options.get("align", "image") == "image" else "metres"
        self.encoding = str(options.get("encoding", "bbox"))
        self.bits = {"png8": 8, "png16": 16}.get(options.get("format"))
        self.channels = "zyx" if options.get("layout") == "densebody" else "xyz"
        self.rows = {os.path.normpath(str(name)): k for k, name in enumerate(names)}
        self._real_out = os.path.realpath(self.out)

    def __len__(self):
        return len(self.rows)

    def row_of(self, map_path) -> int:
        """The row of annot_convert.npy that lists ``map_path``; MapFileError when none does."""
        rel = os.path.normpath(os.path.relpath(os.path.realpath(os.fspath(map_path)),
                                               self._real_out))
        row = self.rows.get(rel)
        if row is None:
            raise MapFileError(f"{os.fspath(map_path)}: not listed in {self.path} ('mapname': "
                               f"the map's path relative to {self.out})")
        return row

    def parameters(self, map_path) -> DecodeParameters:
        row = self.row_of(map_path)
        offset, scale = self.offset[row], self.scale[row]
        for key, arr in (("map_offset", offset), ("map_scale", scale)):
            if not np.all(np.isfinite(arr)):
                raise MapFileError(f"{self.path}: '{key}' of row {row} ({os.fspath(map_path)}) "
                                   "holds NaN or inf")
        if np.any(scale == 0):
            raise MapFileError(f"{self.path}: 'map_scale' of row {row} holds a 0")
        return DecodeParameters(offset.copy(), scale.copy(), self.units, self.encoding,
                                self.bits, self.channels, self.path)


def decode_parameters(map_path, dataset=None):
    """The decode parameters of the map file ``map_path``: its sidecar ``<map>.json`` when
    there is one, else (``dataset``: a job folder OUT or a :class:`DatasetMaps`) its row of
    ``OUT/annot_convert.npy`` (MapFileError when that does not list it), else None (units
    unknown)."""
    side = sidecar_path(map_path)
    if os.path.exists(side):
        return read_sidecar(side)
    if dataset is None:
        return None
    if not isinstance(dataset, DatasetMaps):
        dataset = DatasetMaps(dataset)
    return dataset.parameters(map_path)


def find_dataset(map_path):
    """The dataset job folder OUT a map file lies in (``OUT/maps/...``, or ``--layout
    densebody``'s ``OUT/<dataset>_UV_map_<uv map>/...``, with ``OUT/annot_convert.npy``), or
    None."""
    here = os.path.dirname(os.path.abspath(os.fspath(map_path)))
    while True:
        parent = os.path.dirname(here)
        folder = os.path.basename(here)
        if (folder == "maps" or "_UV_map_" in folder) and os.path.isfile(
                os.path.join(parent, "annot_convert.npy")):
            return parent
        if parent == here:
            return None
        here = parent


def read_stored(path, load_image=None) -> np.ndarray:
    """The values a map file stores, (H, W, 3) float32 (row 0 at the top): ``.npy`` by NumPy
    (plain arrays only), other files by ``load_image(path)`` (Blender's image API)."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise MapFileError(f"{path}: no such file")
    ext = os.path.splitext(path)[1].lower()
    if ext == ".npy":
        try:
            arr = np.load(path, allow_pickle=False)
        except (OSError, ValueError, EOFError) as exc:
            raise MapFileError(f"{path}: not a plain .npy array ({exc})") from None
        if arr.dtype.kind not in "biuf":
            raise MapFileError(f"{path}: holds {arr.dtype} values, expected numbers")
    else:
        if load_image is None:
            raise MapFileError(f"{path}: reading {ext or 'such'} files needs Blender's image "
                               "API (.npy maps need none)")
        try:
            arr = load_image(path)
        except (OSError, RuntimeError, ValueError) as exc:
            raise MapFileError(f"{path}: not a readable image ({str(exc).strip()})") from None
    arr = np.asarray(arr)
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise MapFileError(f"{path}: expected a map of 3 channels (H, W, 3), found shape "
                           f"{arr.shape}")
    return arr.astype(np.float32, copy=False)


@dataclass
class MapFile:
    """A map file read: its stored values (S, S, 3) and what decodes them."""

    path: str
    stored: np.ndarray
    params: DecodeParameters

    @property
    def size(self) -> int:
        return self.stored.shape[0]

    @property
    def units(self) -> str:
        return self.params.units

    def decoded(self, mask=None) -> np.ndarray:
        return self.params.decode(self.stored, mask)

    def encoded(self, mask):
        return self.params.encoded(self.stored, mask)


def read_map(path, dataset=None, map_units: bool = False, load_image=None) -> MapFile:
    """A square map file and its decode parameters (:func:`decode_parameters`). Without any:
    the stored values as they are when ``map_units``, else :class:`UnknownUnitsError`.
    ``load_image``: reads the pixels of non-``.npy`` files (see :func:`read_stored`)."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise MapFileError(f"{path}: no such file")
    params = decode_parameters(path, dataset)
    if params is None:
        if not map_units:
            job = find_dataset(path)
            where = f"; a map of the dataset job {job}, whose annot_convert.npy has them" \
                if job else ""
            raise UnknownUnitsError(f"{path}: units unknown (no decode parameters: no "
                                    f"{os.path.basename(sidecar_path(path))} beside it{where})",
                                    job)
        params = DecodeParameters.map_units()
    stored = read_stored(path, load_image)
    if stored.shape[0] != stored.shape[1]:
        raise MapFileError(f"{path}: the map is {stored.shape[1]}x{stored.shape[0]}; expected "
                           "a square")
    return MapFile(path, stored, params)
