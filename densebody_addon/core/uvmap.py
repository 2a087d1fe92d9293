"""The UV template: which UV vertex (texcoord) belongs to which mesh vertex, per triangle.

Conventions (version 1, used everywhere in this project)
--------------------------------------------------------
- **UV vertices** are the distinct ``(vertex, u, v)`` triples of the mesh's face corners,
  ordered by vertex index, then ``u``, then ``v``. So ``vt_to_v`` is non-decreasing and the UV
  vertices of vertex ``i`` are ``range(v_to_vt_offsets[i], v_to_vt_offsets[i + 1])``
  (``v_to_vt`` returns that list). A vertex on a seam owns two or more UV vertices; each UV
  vertex belongs to exactly one vertex.
- **texcoords** are Blender/OBJ UVs: ``u`` to the right, ``v`` *up*, both in [0, 1].
- **Images** are stored row-major with row 0 at the *top* (as PNG/EXR files and NumPy arrays
  are). A texcoord maps to continuous pixel coordinates
  ``col = u * W - 0.5``, ``row = (1 - v) * H - 0.5``: pixel ``(r, c)`` has its centre at
  ``u = (c + 0.5) / W``, ``v = 1 - (r + 0.5) / H`` (Blender's bake uses the same centres).
- **rest_vertices** (template version 2) are in the SMPL model's frame and units (metres,
  y up) when the template was built with a model file (``meta["rest_frame"] == "model"``: the
  mesh's vertices through its similarity fit to ``v_template``), else in the mesh file's own
  frame (``"mesh file"``; an FBX's centimetres, z up). Version-1 files kept the mesh file's
  frame always; they load as ``"mesh file"``. Nothing in this project depends on the rest
  mesh's units or orientation (the resample measures the body's scale from the maps).
- **DenseBody** (Lotayou's densebody_pytorch) instead indexes ``(1 - v) * (H - 1)`` and
  ``u * (W - 1)``, i.e. the corners of the unit square fall on pixel *centres*. To compare:
  ``row_densebody = ((row + 0.5) / H) * (H - 1)`` and the same for columns;
  :func:`uv_to_pixel` computes both (defined in :mod:`.pixels`, exported here too).

Files: :meth:`UVTemplate.load` checks every member before use (one line ``<file>: key
'<member>': expected ..., found ...`` for anything a template cannot hold);
:func:`check_template_fits_model` checks that a template is the model's and not another
body's with the same vertex count.

Imports: this module stands below :mod:`.resample` and :mod:`.fit` (which take templates as
they come and never import it); only :meth:`UVTemplate.resample` reaches up, to
:mod:`.resample_dispatch`, inside the call.
"""
from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass, field

import numpy as np

from .align import fit_similarity
from .files import save_npz, zip_bomb
from .pixels import uv_to_pixel
from .posmap import (MARGIN_MODES, MAX_SIZE, Lookup, MissingLookupError, encode, gather,
                     image_rows, margin_passes)
from .raster import rasterize

__all__ = ["CONVENTION_VERSION", "TemplateError", "UVTemplate", "build_template",
           "check_vertex_order", "check_template_fits_model", "uv_to_pixel",
           "triangle_areas"]

CONVENTION_VERSION = 1   # texcoords, UV-vertex order, pixel centres
TEMPLATE_VERSION = 2     # 2: rest_vertices in the model's frame when built with a model


class TemplateError(ValueError):
    """The mesh cannot give a UV template as asked; the message says why."""


def triangle_areas(uv_tris: np.ndarray) -> np.ndarray:
    """Signed areas (F,) of triangles (F, 3, 2); positive is counter-clockwise."""
    e1 = uv_tris[:, 1] - uv_tris[:, 0]
    e2 = uv_tris[:, 2] - uv_tris[:, 0]
    return 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])


def _charts(vt_faces: np.ndarray, num_vt: int) -> np.ndarray:
    """Chart id per triangle: connected components of triangles sharing a UV vertex."""
    label = np.arange(num_vt)
    while True:
        low = label[vt_faces].min(axis=1)
        new = label.copy()
        for k in range(3):
            np.minimum.at(new, vt_faces[:, k], low)
        new = new[new]  # pointer jumping
        if np.array_equal(new, label):
            break
        label = new
    return np.unique(label[vt_faces[:, 0]], return_inverse=True)[1].reshape(-1)


def _overlapping_triangles(uv_tris: np.ndarray, resolution: int = 1024) -> int:
    """Triangles that strictly contain a sample point another one also contains."""
    pixel, face, _ = rasterize(uv_tris, resolution, eps=-1e-7)
    order = np.argsort(pixel, kind="stable")
    pixel, face = pixel[order], face[order]
    shared = np.zeros(len(pixel), bool)
    same = pixel[1:] == pixel[:-1]
    shared[1:] |= same
    shared[:-1] |= same
    return int(len(np.unique(face[shared])))


@dataclass
class UVTemplate:
    """v/vt maps of a UV layout; see the module docstring for the conventions.

    ``cache`` holds what is derived from a lookup table and reused from call to call (the
    sparse rows of ``position_map``, the lsq factorisations of ``resample.least_squares``, the
    buffers of ``fit.fit_maps``), filled only through :meth:`derived` (``cache[key] =
    (lookup, also, value)``): an entry is remade when the lookup of its size is no longer the
    same object, and :meth:`add_lookup` drops the entries of the size it replaces. It may be
    cleared at any time (to free memory).
    """

    texcoords: np.ndarray          # (T, 2) float, in [0, 1]
    vt_faces: np.ndarray           # (F, 3) int, into texcoords
    faces: np.ndarray              # (F, 3) int, into vertices
    vt_to_v: np.ndarray            # (T,) int
    num_vertices: int
    meta: dict = field(default_factory=dict)
    lookups: dict = field(default_factory=dict)   # size -> posmap.Lookup
    rest_vertices: np.ndarray = None   # (V, 3) rest mesh (optional; helps lsq); meta rest_frame
    cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def v_to_vt_offsets(self) -> np.ndarray:
        """(V + 1,) CSR offsets: UV vertices of vertex i are offsets[i]:offsets[i + 1]."""
        return np.searchsorted(self.vt_to_v, np.arange(self.num_vertices + 1))

    @property
    def v_to_vt(self) -> list:
        """Per vertex, the array of its UV vertex indices."""
        off = self.v_to_vt_offsets
        return [np.arange(off[i], off[i + 1]) for i in range(self.num_vertices)]

    def report(self) -> dict:
        """Counts a person checks before trusting a layout."""
        counts = np.bincount(self.vt_to_v, minlength=self.num_vertices)
        tris = self.texcoords[self.vt_faces].astype(np.float64)
        areas = triangle_areas(tris)
        charts = _charts(self.vt_faces, len(self.texcoords))
        flipped = 0
        for c in np.unique(charts):  # a chart's orientation is that of most of its area
            a = areas[charts == c]
            flipped += int(np.sum(a < 0) if a.sum() >= 0 else np.sum(a > 0))
        outside = int(np.sum(np.any((self.texcoords < 0) | (self.texcoords > 1), axis=1)))
        return {
            "vertices": int(self.num_vertices), "uv_vertices": int(len(self.texcoords)),
            "faces": int(len(self.faces)), "seam_vertices": int(np.sum(counts > 1)),
            "vertices_without_uv": int(np.sum(counts == 0)),
            "charts": int(len(np.unique(charts))),
            "uv_area_used": float(np.abs(areas).sum()),
            "flipped_uv_triangles": flipped, "degenerate_uv_triangles": int(np.sum(areas == 0)),
            "overlapping_uv_triangles": _overlapping_triangles(tris),
            "uvs_outside_unit_square": outside,
        }

    def save(self, path) -> None:
        """Write the template (and any lookup tables) to ``path`` atomically."""
        arrays = {"texcoords": self.texcoords, "vt_faces": self.vt_faces, "faces": self.faces,
                  "vt_to_v": self.vt_to_v, "v_to_vt_offsets": self.v_to_vt_offsets,
                  **({"rest_vertices": self.rest_vertices} if self.rest_vertices is not None
                     else {}),
                  "meta": np.array(json.dumps(dict(
                      {k: v for k, v in self.meta.items() if k != "path"},
                      num_vertices=self.num_vertices, num_uv_vertices=len(self.texcoords),
                      num_faces=len(self.faces), lookup_sizes=sorted(self.lookups),
                      convention_version=CONVENTION_VERSION,
                      template_version=TEMPLATE_VERSION)))}
        for size, table in self.lookups.items():
            for key, value in table.to_arrays().items():
                arrays[f"lookup{size}_{key}"] = value
        save_npz(path, arrays)   # the same bytes for the same template

    @classmethod
    def load(cls, path) -> "UVTemplate":
        """Read a template written by :meth:`save`. Every member is checked before use (plain
        arrays only, shapes, dtypes, finite values, indices in range, weights that sum to 1,
        the counts in ``meta``): a file that is not a template, or a damaged one, raises
        :class:`TemplateError` with one line ``<file>: key '<member>': expected ..., found
        ...``."""
        path = os.fspath(path)
        return _TemplateFile(path).template(cls)

    # ---- lookup tables and maps -------------------------------------------------------
    def lookup(self, size: int) -> Lookup:
        """The lookup table of ``size``; a clear error (with the fix) when it was not baked."""
        if size not in self.lookups:
            where = self.meta.get("path", "template.npz")
            raise MissingLookupError(
                f"{where}: no lookup table for size {size} (has: {sorted(self.lookups) or 'none'}); "
                f"add it with: python blender_scripts/uv_template.py --template {where} "
                f"--size {size}")
        return self.lookups[size]

    def add_lookup(self, lookup: Lookup) -> None:
        self.lookups[lookup.size] = lookup
        self.cache = {k: v for k, v in self.cache.items() if v[0].size != lookup.size}

    def derived(self, key, size: int, make, also=None):
        """``make()``, made once and kept in :attr:`cache` under ``key`` (a tuple, by custom
        ``(kind, size, ...)``) for as long as the lookup of ``size`` (and ``also``, compared
        by identity, e.g. the model of a fit) stay the same objects."""
        table = self.lookup(size)
        hit = self.cache.get(key)
        if hit is not None and hit[0] is table and hit[1] is also:
            return hit[2]
        value = make()
        self.cache[key] = (table, also, value)
        return value

    def _sparse_rows(self, size, dtype):
        """scipy's matrix of the lookup (made once per size and dtype), or None without scipy."""
        def make():
            try:
                return image_rows(self.lookup(size), self.faces, self.num_vertices, dtype)
            except ImportError:
                return None
        return self.derived(("rows", int(size), np.dtype(dtype).name), size, make)

    def mask(self, size: int) -> np.ndarray:
        return self.lookup(size).mask

    def position_map(self, vertices, size: int = 256, encoding: str = "float",
                     value_range=None, background: float = 0.0):
        """UV position maps of vertices (V, 3) or (N, V, 3).

        ``encoding="float"`` returns metric maps (H, W, 3) or (N, H, W, 3) float32 in the units
        of the input. ``"bbox"`` / ``"range"`` return :class:`posmap.EncodedMaps` (values in
        [0, 1] plus the offset and scale that decode them).
        """
        verts = np.asarray(vertices)
        single = verts.ndim == 2
        batch = verts[None] if single else verts
        if batch.dtype != np.float64:
            batch = batch.astype(np.float32, copy=False)
        if batch.shape[1] != self.num_vertices:
            raise ValueError(f"vertices have {batch.shape[1]} points; the template has "
                             f"{self.num_vertices}")
        table = self.lookup(size)
        maps = gather(table, self.faces, batch, background, self._sparse_rows(size, batch.dtype))
        if encoding == "float":
            return maps[0] if single else maps
        return encode(maps, table.mask, batch, encoding, value_range)

    def resample(self, maps, size: int = None, method: str = "lsq", lam: float = None,
                 iterations: int = 1, model=None):
        """Per-vertex positions (N, V, 3) (or (V, 3) for one map) from position maps.

        maps: metric maps (H, W, 3) / (N, H, W, 3) or :class:`posmap.EncodedMaps`.
        ``lam`` (lsq): weight of the smoothness term (relative, see
        :class:`resample.LeastSquaresResampler`). By default it is chosen per map from the map's
        noise (what no affine function explains inside triangles, see
        :class:`resample.TriangleProbe`): exact maps (float, 16-bit) keep 1e-6 and come back
        exact where the pixels determine a vertex; noisy ones (8-bit, or a network's
        predictions) get the smoothing that measured best for that noise (see
        :func:`resample.lam_for_noise`). ``iterations`` (lsq): rounds that carry the rest
        shape's local detail into vertices without data (needs ``rest_vertices``).
        ``method="smpl"`` (needs ``model``): the vertices of the SMPL body fitted to the maps
        (:func:`fit.fit_maps`, which also gives the parameters).

        The work is :func:`resample_dispatch.resample`'s (which sits above ``resample`` and
        ``fit``; neither imports this module).
        """
        from .resample_dispatch import resample
        return resample(self, maps, size, method, lam, iterations, model)

    def vertices_with_pixels(self, size: int) -> np.ndarray:
        """(V,) bool: vertices with a covered pixel of their own at ``size``."""
        table = self.lookup(size)
        own = np.zeros(self.num_vertices, bool)
        corners = self.faces[table.face]
        own[corners[table.bary > 0]] = True
        return own


# ---- reading a template file: every member checked ---------------------------------------------
_LOOKUP_MEMBERS = ("pixel", "face", "bary", "margin_pixel", "margin_nbr", "margin_coef",
                   "margin_offsets", "settings")
_WEIGHT_TOL = 1e-3   # barycentric weights / margin coefficients: sum to 1 within this
_CENTRE_TOL = 0.05   # px: a covered pixel's weights give its centre within this (Cycles'
                     # baked weights: 0.002 px, the rasterizer's: 1e-5)


def _where(flat: int, shape) -> str:
    """A flat index as the array index it is: "3" or "(3, 1)"."""
    index = tuple(int(i) for i in np.unravel_index(flat, shape))
    return str(index[0]) if len(index) == 1 else str(index)


def _one_line(exc) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


class _TemplateFile:
    """The members of a template .npz read as plain arrays (never a pickle), then checked;
    every problem a :class:`TemplateError` naming the file and the member."""

    def __init__(self, path: str):
        self.path = path
        self.arrays = self._read()

    def fail(self, key, expected, found):
        raise TemplateError(f"{self.path}: key '{key}': expected {expected}, found {found}")

    def _read(self) -> dict:
        path = self.path
        if not os.path.isfile(path):
            raise TemplateError(f"{path}: no such file" if not os.path.exists(path) else
                                f"{path}: not a UV template .npz: expected a file, found a folder")
        try:
            archive = zipfile.ZipFile(path)
        except (zipfile.BadZipFile, OSError, ValueError, EOFError) as exc:
            raise TemplateError(f"{path}: not a UV template .npz: expected a zip archive of .npy "
                                f"members, found {_one_line(exc)} (not an .npz, or cut short)"
                                ) from exc
        out = {}
        with archive:
            for info in archive.infolist():
                key = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
                if zip_bomb(info):
                    self.fail(key, "an .npy array", zip_bomb(info))
                try:
                    with archive.open(info) as fh:
                        out[key] = self._read_member(key, fh, info.file_size)
                except TemplateError:
                    raise
                except Exception as exc:   # damaged member: CRC, cut short, not .npy, ...
                    self.fail(key, "an .npy array", f"a member that cannot be read "
                              f"({_one_line(exc)})")
        return out

    def _read_member(self, key, fh, size: int):
        """One .npy member, read once: its header first (a pickled object array is refused
        before any of it is read), then exactly its bytes (the zip's CRC checked at the end)."""
        version = np.lib.format.read_magic(fh)
        header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                  else np.lib.format.read_array_header_2_0)
        shape, fortran, dtype = header(fh)
        if dtype.hasobject:
            self.fail(key, "a plain array (no pickled objects)", f"dtype {dtype}")
        count = int(np.prod(shape, dtype=np.int64))
        if count * dtype.itemsize > size:   # a header that promises more than the member holds
            self.fail(key, f"at most {size} bytes of data (the member's size)",
                      f"a header of shape {shape}, dtype {dtype}")
        flat = np.empty(count, dtype)
        raw = memoryview(flat.view(np.uint8))
        got = 0
        while got < len(raw):
            step = fh.readinto(raw[got:])
            if not step:
                break
            got += step
        if got != len(raw) or fh.read(1):
            self.fail(key, f"{len(raw)} bytes of data", f"{got if got < len(raw) else 'more'} "
                      "(the member is cut short or damaged)")
        return flat.reshape(shape[::-1]).T if fortran else flat.reshape(shape)

    # ---- checks -------------------------------------------------------------------------
    def array(self, key, kind: str, shape, required: bool = True):
        """The member ``key`` with dtype kind ``kind`` ("i": integers, "f": floats, finite)
        and ``shape`` (None entries: any length), or None when absent and not required."""
        if key not in self.arrays:
            if not required:
                return None
            self.fail(key, "this member", f"none (members: {sorted(self.arrays)})")
        arr = self.arrays[key]
        kinds, what = ("iu", "integers") if kind == "i" else ("f", "floats")
        if arr.dtype.kind not in kinds:
            self.fail(key, what, f"dtype {arr.dtype}")
        want = "(" + ", ".join("N" if n is None else str(n) for n in shape) + \
            ("," if len(shape) == 1 else "") + ")"
        if arr.ndim != len(shape) or any(n is not None and n != m
                                         for n, m in zip(shape, arr.shape)):
            self.fail(key, f"shape {want}", f"shape {arr.shape}")
        if kind == "f":
            bad = ~np.isfinite(arr)
            if bad.any():
                self.fail(key, "finite values", f"{int(bad.sum())} NaN/inf entries (first at "
                          f"{_where(int(np.argmax(bad)), arr.shape)})")
        return arr

    def indices(self, key, arr, low: int, high: int, what: str, allow=None):
        """Indices in [low, high) (``allow``: one more value that is fine, e.g. -1)."""
        if not arr.size:
            return arr
        bad = (arr < low) | (arr >= high)
        if allow is not None:
            bad &= arr != allow
        if bad.any():
            first = int(np.argmax(bad.reshape(-1)))
            self.fail(key, f"{what} in [{low}, {high})", f"{arr.reshape(-1)[first]} at "
                      f"{_where(first, arr.shape)} ({int(bad.sum())} out of range)")
        return arr

    def ascending(self, key, arr, strict: bool):
        step = np.diff(arr)
        bad = step <= 0 if strict else step < 0
        if bad.any():
            k = int(np.argmax(bad))
            self.fail(key, "strictly ascending values" if strict else "non-decreasing values",
                      f"{arr[k]} then {arr[k + 1]} at {k}")

    def sums_to_one(self, key, weights, what):
        total = weights[:, 0].astype(np.float64)
        for k in range(1, weights.shape[1]):   # column by column: 5x faster than sum(axis=1)
            total += weights[:, k]
        bad = np.abs(total - 1.0) > _WEIGHT_TOL
        if bad.any():
            k = int(np.argmax(bad))
            self.fail(key, f"{what} that sum to 1", f"row {k} sums to {total[k]:.6g} "
                      f"({int(bad.sum())} such rows)")

    def meta(self) -> dict:
        raw = self.array_any("meta")
        if raw.dtype.kind not in "US" or raw.size != 1:
            self.fail("meta", "a JSON text (0-d string array)",
                      f"dtype {raw.dtype}, shape {raw.shape}")
        text = raw.reshape(()).item()
        try:
            meta = json.loads(text.decode("utf-8") if isinstance(text, bytes) else text)
        except (ValueError, UnicodeDecodeError, RecursionError) as exc:
            self.fail("meta", "a JSON object", f"text that is not JSON ({_one_line(exc)})")
        if not isinstance(meta, dict):
            self.fail("meta", "a JSON object", type(meta).__name__)
        if meta.get("convention_version") != CONVENTION_VERSION:
            self.fail("meta", f"convention_version {CONVENTION_VERSION}",
                      meta.get("convention_version"))
        count = meta.get("num_vertices")
        if isinstance(count, bool) or not isinstance(count, int) or count < 1:
            self.fail("meta", "num_vertices, a positive integer",
                      repr(count) if "num_vertices" in meta else "none")
        return meta

    def array_any(self, key):
        if key not in self.arrays:
            self.fail(key, "this member", f"none (members: {sorted(self.arrays)})")
        return self.arrays[key]

    def count(self, meta, name, value, what):
        if name in meta and (isinstance(meta[name], bool) or meta[name] != value):
            self.fail("meta", f"{name} {value} ({what})", repr(meta[name]))

    def lookup_sizes(self, meta) -> list:
        sizes = set()
        for key in self.arrays:
            if not key.startswith("lookup"):
                continue
            head, _, name = key[len("lookup"):].partition("_")
            if not head.isdigit() or not name:
                self.fail(key, "a member named lookup<size>_<name>", repr(key))
            sizes.add(int(head))
        listed = meta.get("lookup_sizes", [])
        if not isinstance(listed, list) or not all(isinstance(s, int) and not isinstance(s, bool)
                                                   for s in listed):
            self.fail("meta", "lookup_sizes, a list of integers", repr(listed))
        sizes |= set(listed)
        for size in sizes:
            if not 1 <= size <= MAX_SIZE:
                self.fail(f"lookup{size}_pixel", f"an image size in [1, {MAX_SIZE}]", size)
        return sorted(sizes)

    def lookup(self, size: int, num_faces: int, texcoords=None, vt_faces=None) -> Lookup:
        """The checked lookup of ``size``: covered pixels ascending, in the image, on existing
        triangles with weights that sum to 1 and put the pixel's centre on its triangle (with
        ``texcoords`` and ``vt_faces``); margin passes that only read pixels filled before
        them, with coefficients that sum to 1, and are the passes its covered pixels give."""
        def key(name):
            return f"lookup{size}_{name}"
        area = size * size
        settings = self.array(key("settings"), "i", (2,))
        if settings[0] < 0 or not 0 <= settings[1] < len(MARGIN_MODES):
            self.fail(key("settings"), f"(margin >= 0, mode in [0, {len(MARGIN_MODES)}))",
                      settings.tolist())
        pixel = self.indices(key("pixel"), self.array(key("pixel"), "i", (None,)), 0, area,
                             "pixel indices")
        self.ascending(key("pixel"), pixel, strict=True)
        n = len(pixel)
        if n == 0:
            self.fail(key("pixel"), "covered pixels (a lookup of the body's UV layout)",
                      "none")
        self.indices(key("face"), self.array(key("face"), "i", (n,)), 0, num_faces,
                     "triangle indices")
        bary = self.array(key("bary"), "f", (n, 3))
        if bary.size and (bary.min() < -_WEIGHT_TOL or bary.max() > 1 + _WEIGHT_TOL):
            self.fail(key("bary"), "barycentric weights in [0, 1]",
                      f"values in [{bary.min():.6g}, {bary.max():.6g}]")
        self.sums_to_one(key("bary"), bary, "weights")
        if texcoords is not None and n:
            self._on_their_triangles(key, size, pixel, self.arrays[key("face")], bary,
                                     texcoords, vt_faces)
        margin_pixel = self.indices(key("margin_pixel"), self.array(key("margin_pixel"), "i",
                                                                    (None,)),
                                    0, area, "pixel indices")
        m = len(margin_pixel)
        offsets = self.array(key("margin_offsets"), "i", (None,))
        if len(offsets) < 1 or offsets[0] != 0 or offsets[-1] != m:
            self.fail(key("margin_offsets"), f"offsets from 0 to {m} (the margin pixels)",
                      offsets[:1].tolist() + ["..."] + offsets[-1:].tolist())
        self.ascending(key("margin_offsets"), offsets, strict=False)
        nbr = self.indices(key("margin_nbr"), self.array(key("margin_nbr"), "i", (m, 8)), 0,
                           area, "pixel indices (or -1)", allow=-1)
        coef = self.array(key("margin_coef"), "f", (m, 8))
        self.sums_to_one(key("margin_coef"), np.where(nbr >= 0, coef, 0.0), "coefficients")
        # fill order: covered pixels first (0), then pass k (k + 1); unfilled last
        order = np.full(area, np.iinfo(np.int32).max, np.int32)
        order[pixel] = 0
        passes = np.repeat(np.arange(1, len(offsets), dtype=np.int32), np.diff(offsets))
        if m and np.any(order[margin_pixel] == 0):
            k = int(np.argmax(order[margin_pixel] == 0))
            self.fail(key("margin_pixel"), "pixels outside the covered ones",
                      f"covered pixel {margin_pixel[k]} at {k}")
        order[margin_pixel] = passes
        if m and np.count_nonzero(order < np.iinfo(np.int32).max) != n + m:
            self.fail(key("margin_pixel"), "each pixel once", "repeated pixels")
        late = (nbr >= 0) & (order[np.maximum(nbr, 0)] >= passes[:, None])
        if late.any():
            k = int(np.argmax(late.any(axis=1)))
            self.fail(key("margin_nbr"), "neighbours filled in an earlier pass",
                      f"margin pixel {margin_pixel[k]} reads a pixel filled later or never "
                      f"({int(late.any(axis=1).sum())} such pixels)")
        # the margin is derived from the coverage alone (posmap.margin_passes): one that is
        # not (weights of 1e4 and 1 - 1e4 still sum to 1) would write values far off the body
        covered = np.zeros(area, bool)
        covered[pixel] = True
        derived = margin_passes(covered.reshape(size, size), int(settings[0]),
                                MARGIN_MODES[int(settings[1])])
        for name, stored, want in zip(("margin_pixel", "margin_nbr", "margin_coef",
                                       "margin_offsets"), (margin_pixel, nbr, coef, offsets),
                                      derived):
            same = stored.shape == want.shape and (
                np.allclose(stored, want, rtol=0, atol=1e-5) if name == "margin_coef"
                else np.array_equal(stored, want))
            if not same:
                self.fail(key(name), f"the margin passes its covered pixels give (margin "
                          f"{int(settings[0])}, {MARGIN_MODES[int(settings[1])]})",
                          "other values")
        return Lookup.from_arrays(size, {name: self.arrays[key(name)]
                                         for name in _LOOKUP_MEMBERS})

    def _on_their_triangles(self, key, size, pixel, face, bary, texcoords, vt_faces):
        """Each covered pixel's weights, applied to its triangle's UV corners, give its centre
        (:func:`.pixels.uv_to_pixel`): a lookup that points pixels at other triangles spreads
        the map across the wrong part of the body."""
        tc, vtf = np.asarray(texcoords, np.float64), np.asarray(vt_faces)
        off = np.empty(len(pixel))
        for a in range(0, len(pixel), 1 << 18):      # a block at a time: 4096 px is 10 M pixels
            b = min(a + (1 << 18), len(pixel))
            corners = tc[vtf[face[a:b]]]                                     # (k, 3, 2)
            at = uv_to_pixel(np.einsum("pk,pkd->pd", np.asarray(bary[a:b], np.float64),
                                       corners), size)
            off[a:b] = np.abs(at - np.stack(np.divmod(pixel[a:b], size), axis=1)).max(axis=1)
        worst = int(np.argmax(off))
        if off[worst] > _CENTRE_TOL:
            self.fail(key("face"), "triangles and weights that give each pixel's centre",
                      f"pixel {int(pixel[worst])} {off[worst]:.3g} px off "
                      f"({int(np.count_nonzero(off > _CENTRE_TOL))} such pixels)")

    def template(self, cls) -> "UVTemplate":
        meta = self.meta()
        nv = meta["num_vertices"]
        texcoords = self.array("texcoords", "f", (None, 2))
        nt = len(texcoords)
        vt_faces = self.indices("vt_faces", self.array("vt_faces", "i", (None, 3)), 0, nt,
                                "UV vertex indices (rows of texcoords)")
        nf = len(vt_faces)
        faces = self.indices("faces", self.array("faces", "i", (nf, 3)), 0, nv,
                             "vertex indices (meta num_vertices)")
        vt_to_v = self.indices("vt_to_v", self.array("vt_to_v", "i", (nt,)), 0, nv,
                               "vertex indices (meta num_vertices)")
        self.ascending("vt_to_v", vt_to_v, strict=False)
        wrong = vt_to_v[vt_faces] != faces
        if wrong.any():
            k = int(np.argmax(wrong.any(axis=1)))
            self.fail("faces", "the vertices of vt_faces' UV vertices (vt_to_v[vt_faces])",
                      f"triangle {k} {faces[k].tolist()} where vt_to_v gives "
                      f"{vt_to_v[vt_faces[k]].tolist()} ({int(wrong.any(axis=1).sum())} such)")
        self.count(meta, "num_uv_vertices", nt, "the rows of texcoords")
        self.count(meta, "num_faces", nf, "the rows of faces")
        offsets = self.array("v_to_vt_offsets", "i", (nv + 1,), required=False)
        if offsets is not None and not np.array_equal(
                offsets, np.searchsorted(vt_to_v, np.arange(nv + 1))):
            self.fail("v_to_vt_offsets", "the offsets of vt_to_v", "other values")
        rest = self.array("rest_vertices", "f", (nv, 3), required=False)
        lookups = {size: self.lookup(size, nf, texcoords, vt_faces)
                   for size in self.lookup_sizes(meta)}
        tpl = cls(texcoords, vt_faces.astype(np.int64), faces.astype(np.int64),
                  vt_to_v.astype(np.int64), nv, meta, lookups, rest)
        tpl.meta["path"] = self.path
        if tpl.meta.get("template_version", 1) < 2 and tpl.rest_vertices is not None:
            tpl.meta["rest_frame"] = "mesh file"
        return tpl


def distinct_corners(corner_v: np.ndarray, corner_uv: np.ndarray):
    """UV vertices of corners: (texcoords, vt_to_v, corner -> vt) in the documented order."""
    uv = np.asarray(corner_uv, dtype=np.float32)
    keys = np.rec.fromarrays([corner_v.astype(np.int64), uv[:, 0], uv[:, 1]])
    uniq, inverse = np.unique(keys, return_inverse=True)
    texcoords = np.stack([uniq["f1"], uniq["f2"]], axis=1).astype(np.float32)
    return texcoords, uniq["f0"].astype(np.int64), inverse.reshape(-1)


def build_template(num_vertices: int, loop_start: np.ndarray, loop_total: np.ndarray,
                   corner_v: np.ndarray, corner_uv: np.ndarray, model_faces=None, meta=None):
    """UV template of a polygon mesh.

    loop_start, loop_total: (P,) polygon corner ranges; corner_v: (L,) vertex per corner;
    corner_uv: (L, 2) UV per corner. With ``model_faces`` (F, 3) the triangles are exactly
    those (each quad split along the model's diagonal); otherwise each polygon is fanned from
    its first corner. Returns ``(template, unmatched)`` with the model triangles (indices) that
    no polygon contains; those are left out of the template.
    """
    loop_start, loop_total = np.asarray(loop_start), np.asarray(loop_total)
    corner_v = np.asarray(corner_v, dtype=np.int64)
    texcoords, vt_to_v, corner_vt = distinct_corners(corner_v, corner_uv)
    if model_faces is None:
        faces, vt_faces = [], []
        for start, total in zip(loop_start, loop_total):
            for k in range(1, total - 1):
                idx = [start, start + k, start + k + 1]
                faces.append(corner_v[idx])
                vt_faces.append(corner_vt[idx])
        faces = np.array(faces, dtype=np.int64).reshape(-1, 3)
        vt_faces = np.array(vt_faces, dtype=np.int64).reshape(-1, 3)
        unmatched = np.zeros(0, dtype=np.int64)
    else:
        faces, vt_faces, unmatched = _match_model_faces(
            num_vertices, loop_start, loop_total, corner_v, corner_vt, np.asarray(model_faces))
    template = UVTemplate(texcoords, vt_faces, faces, vt_to_v, int(num_vertices), dict(meta or {}))
    return template, unmatched


def _match_model_faces(num_vertices, loop_start, loop_total, corner_v, corner_vt, model_faces):
    """Corner UV vertices of each model triangle from the polygon that contains it."""
    poly_of_corner = np.repeat(np.arange(len(loop_start)), loop_total)
    order = np.argsort(corner_v, kind="stable")
    offsets = np.searchsorted(corner_v[order], np.arange(num_vertices + 1))
    vt_faces = np.full(model_faces.shape, -1, dtype=np.int64)
    for f, (a, b, c) in enumerate(model_faces):
        corners_a = order[offsets[a]:offsets[a + 1]]
        for ca in corners_a:
            p = poly_of_corner[ca]
            s, n = loop_start[p], loop_total[p]
            verts = corner_v[s:s + n]
            hit_b, hit_c = np.flatnonzero(verts == b), np.flatnonzero(verts == c)
            if len(hit_b) and len(hit_c):
                vt_faces[f] = (corner_vt[ca], corner_vt[s + hit_b[0]], corner_vt[s + hit_c[0]])
                break
    matched = np.all(vt_faces >= 0, axis=1)
    return (model_faces[matched].astype(np.int64), vt_faces[matched],
            np.flatnonzero(~matched))


def check_vertex_order(vertices: np.ndarray, model_vertices: np.ndarray, source: str,
                       model_source: str = "model", tolerance: float = 1e-3) -> dict:
    """Check that a mesh is the model's template up to a similarity transform.

    FBX units and axes differ from the model's, so scale, rotation and translation are fitted
    first. ``tolerance`` is the largest allowed residual, relative to the model's height.
    Returns the fit; raises :class:`TemplateError` when the counts or the order do not match.
    """
    nv, nm = len(vertices), len(model_vertices)
    if nv != nm:
        raise TemplateError(f"{source}: mesh has {nv} vertices, {model_source} has {nm}: "
                            "not the same body")
    scale, rot, trans, res = fit_similarity(vertices, model_vertices)
    height = float(np.ptp(model_vertices, axis=0).max())
    worst = float(res.max())
    fit = {"scale": scale, "rotation": rot.tolist(), "translation": trans.tolist(),
           "residual_max": worst, "residual_rms": float(np.sqrt(np.mean(res ** 2))),
           "model_height": height}
    if worst > tolerance * height:
        far = int(np.sum(res > tolerance * height))
        raise TemplateError(
            f"{source}: vertex order does not match {model_source}: after the best similarity "
            f"fit, {far} of {nv} vertices are off by up to {worst:.4g} (model units; allowed "
            f"{tolerance * height:.3g}). The mesh's vertices are not in the model's order.")
    return fit


# A template belongs to a model when its triangles, laid on the model's rest mesh, are as small
# as the model's own: on the synthetic body the model's edges have a median of 0.015 m and a
# 95th percentile of 0.04 m; another body's template (same vertex count, other order) 0.85 m
# and 1.6 m; the same quads triangulated along the other diagonals stay within 1.3x. And, when
# the template carries its rest mesh, that mesh must be the model's body up to a similarity
# (an FBX's centimetres and z up): SMPL's male / female / neutral bodies share one topology and
# differ by about 1% of the height rms; a mesh in another vertex order is off by a third.
FIT_EDGE_RATIO = (2.0, 3.0)   # allowed median, 95th-percentile edge length over the model's
FIT_REST_RMS = 0.05           # allowed rms residual of the rest mesh, relative to the height


def _edge_quantiles(faces: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """Median and 95th percentile (nearest rank) of the edge lengths of triangles ``faces``
    on ``vertices`` (V, 3); a shared edge counts once per triangle."""
    f = np.asarray(faces, np.int64)
    if not len(f):
        return np.zeros(2)
    start, end = f.reshape(-1), f[:, [1, 2, 0]].reshape(-1)
    sq = sum((x[end] - x[start]) ** 2 for x in np.ascontiguousarray(vertices.T))
    ranks = [len(sq) // 2, int(0.95 * (len(sq) - 1))]
    return np.sqrt(np.partition(sq, ranks)[ranks])


def _foreign_triangles(faces, model_faces, num_vertices: int) -> np.ndarray:
    """(F,) bool: triangles of ``faces`` with an edge that is neither an edge of
    ``model_faces`` nor the other diagonal of a quad two of its triangles make (the FBX's
    quads are split along either diagonal; any other edge joins vertices the model's surface
    does not)."""
    def keys(a, b):
        return np.minimum(a, b) * num_vertices + np.maximum(a, b)
    mf = np.asarray(model_faces, np.int64)
    edge = keys(mf.reshape(-1), mf[:, [1, 2, 0]].reshape(-1))
    opposite = mf[:, [2, 0, 1]].reshape(-1)              # the corner across each edge
    order = np.argsort(edge, kind="stable")
    edge_sorted, across = edge[order], opposite[order]
    shared = edge_sorted[1:] == edge_sorted[:-1]          # two triangles on one edge: a quad
    allowed = np.union1d(edge, keys(across[:-1][shared], across[1:][shared]))
    f = np.asarray(faces, np.int64)
    mine = keys(f.reshape(-1), f[:, [1, 2, 0]].reshape(-1))
    return ~np.isin(mine, allowed).reshape(-1, 3).all(axis=1)


def check_template_fits_model(template: UVTemplate, model, template_name: str = None,
                              model_name: str = None) -> dict:
    """Check that ``template`` was made for ``model`` (an ``smpl.SMPLModel``): the same vertex
    count, its triangles (vertex indices) as small on the model's rest mesh as the model's own
    ``f`` (a template of another body with the same vertex count spreads them across the body),
    and, when the template has ``rest_vertices``, that rest mesh the model's body after the best
    similarity fit (any scale, rotation and translation: an FBX-built template keeps the
    file's units and axes). Vectorised, a few ms for SMPL's 6890 vertices: meant for every job
    start. Returns the measures; raises :class:`TemplateError` with one line naming both files
    (``template_name`` / ``model_name``, default the template's path and the model's source)
    and what disagrees."""
    tname = template_name or template.meta.get("path") or "template"
    mname = model_name or getattr(model, "source", "") or "model"
    rest = np.asarray(model.v_template, np.float64)
    nv = len(rest)
    if template.num_vertices != nv:
        raise TemplateError(f"{tname}: the template has {template.num_vertices} vertices, "
                            f"{mname} has {nv}: not the same body")
    faces = np.asarray(template.faces)
    if faces.size and (faces.min() < 0 or faces.max() >= nv):
        raise TemplateError(f"{tname}: triangles refer to vertices outside [0, {nv}) of {mname}")
    own = _edge_quantiles(model.faces, rest)
    theirs = _edge_quantiles(faces, rest)
    ratio = theirs / np.maximum(own, 1e-12)
    out = {"edge_median": float(theirs[0]), "edge_p95": float(theirs[1]),
           "model_edge_median": float(own[0]), "model_edge_p95": float(own[1]),
           "edge_ratio": ratio.tolist()}
    if ratio[0] > FIT_EDGE_RATIO[0] or ratio[1] > FIT_EDGE_RATIO[1]:
        raise TemplateError(
            f"{tname}: not a template of {mname}: its triangles, laid on {mname}'s rest mesh, "
            f"have edges of median {theirs[0]:.3g} and 95th percentile {theirs[1]:.3g} where "
            f"the model's own have {own[0]:.3g} and {own[1]:.3g} ({ratio[0]:.1f}x, "
            f"{ratio[1]:.1f}x; allowed {FIT_EDGE_RATIO[0]:g}x, {FIT_EDGE_RATIO[1]:g}x): the "
            f"template was built from another mesh with the same vertex count ({nv})")
    foreign = _foreign_triangles(faces, model.faces, nv) if faces.size else np.zeros(0, bool)
    if foreign.any():
        k = int(np.argmax(foreign))
        raise TemplateError(
            f"{tname}: not a template of {mname}: {int(foreign.sum())} of its {len(faces)} "
            f"triangles (the first: {k}, vertices {faces[k].tolist()}) join vertices that no "
            f"edge of {mname}'s triangles joins, nor a quad's other diagonal")
    if template.rest_vertices is not None:
        scale, _, _, res = fit_similarity(template.rest_vertices, rest)
        height = float(np.ptp(rest, axis=0).max())
        rms = float(np.sqrt(np.mean(res ** 2)))
        out.update(rest_scale=scale, rest_rms=rms, rest_max=float(res.max()), model_height=height)
        if not rms <= FIT_REST_RMS * height:
            raise TemplateError(
                f"{tname}: its rest mesh is not {mname}'s body: after the best similarity fit "
                f"its vertices are off by {rms:.3g} rms, up to {float(res.max()):.3g} (model "
                f"units; allowed {FIT_REST_RMS * height:.3g} rms, {FIT_REST_RMS:.0%} of the "
                f"height): the template was built from another mesh with the same vertex "
                f"count ({nv}), or in another vertex order")
    return out
