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
  :func:`uv_to_pixel` computes both.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field

import numpy as np

from .posmap import EncodedMaps, Lookup, MissingLookupError, encode, gather, image_rows
from .raster import rasterize

__all__ = ["CONVENTION_VERSION", "TemplateError", "UVTemplate", "build_template",
           "fit_similarity", "uv_to_pixel", "file_sha256", "triangle_areas"]

CONVENTION_VERSION = 1   # texcoords, UV-vertex order, pixel centres
TEMPLATE_VERSION = 2     # 2: rest_vertices in the model's frame when built with a model


class TemplateError(ValueError):
    """The mesh cannot give a UV template as asked; the message says why."""


def uv_to_pixel(texcoords, size, convention="densebody_addon"):
    """Continuous (row, col) of texcoords (T, 2) in an image of ``size`` (H or (H, W))."""
    h, w = (size, size) if np.isscalar(size) else size
    uv = np.asarray(texcoords, dtype=np.float64)
    if convention == "densebody_addon":
        return np.stack([(1.0 - uv[:, 1]) * h - 0.5, uv[:, 0] * w - 0.5], axis=1)
    if convention == "densebody":
        return np.stack([(1.0 - uv[:, 1]) * (h - 1), uv[:, 0] * (w - 1)], axis=1)
    raise ValueError(f"unknown convention {convention!r}")


def file_sha256(path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def triangle_areas(uv_tris: np.ndarray) -> np.ndarray:
    """Signed areas (F,) of triangles (F, 3, 2); positive is counter-clockwise."""
    e1 = uv_tris[:, 1] - uv_tris[:, 0]
    e2 = uv_tris[:, 2] - uv_tris[:, 0]
    return 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])


def fit_similarity(source: np.ndarray, target: np.ndarray):
    """Scale s, rotation R (3, 3) and translation t minimising |s R source + t - target|.

    Umeyama's closed form; returns ``(s, R, t, residuals (V,))`` with residuals in target units.
    """
    src, dst = np.asarray(source, np.float64), np.asarray(target, np.float64)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    cov = b.T @ a / len(src)
    u, sing, vt = np.linalg.svd(cov)
    d = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        d[-1] = -1
    rot = u @ np.diag(d) @ vt
    var = np.sum(a * a) / len(src)
    scale = float(np.sum(sing * d) / var) if var > 0 else 1.0
    trans = mu_d - scale * rot @ mu_s
    residuals = np.linalg.norm(src @ rot.T * scale + trans - dst, axis=1)
    return scale, rot, trans, residuals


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
    """v/vt maps of a UV layout; see the module docstring for the conventions."""

    texcoords: np.ndarray          # (T, 2) float, in [0, 1]
    vt_faces: np.ndarray           # (F, 3) int, into texcoords
    faces: np.ndarray              # (F, 3) int, into vertices
    vt_to_v: np.ndarray            # (T,) int
    num_vertices: int
    meta: dict = field(default_factory=dict)
    lookups: dict = field(default_factory=dict)   # size -> posmap.Lookup
    rest_vertices: np.ndarray = None   # (V, 3) rest mesh (optional; helps lsq); meta rest_frame
    _resamplers: dict = field(default_factory=dict, repr=False, compare=False)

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
        from .files import save_npz
        save_npz(path, arrays)   # the same bytes for the same template

    @classmethod
    def load(cls, path) -> "UVTemplate":
        path = os.fspath(path)
        try:
            data = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise TemplateError(f"{path}: not a UV template .npz ({exc})") from exc
        with data:
            missing = [k for k in ("texcoords", "vt_faces", "faces", "vt_to_v", "meta")
                       if k not in data.files]
            if missing:
                raise TemplateError(f"{path}: not a UV template (missing keys {missing})")
            meta = json.loads(str(data["meta"]))
            if meta.get("convention_version") != CONVENTION_VERSION:
                raise TemplateError(f"{path}: key 'meta': expected convention_version "
                                    f"{CONVENTION_VERSION}, found {meta.get('convention_version')}")
            raw = {}
            for key in data.files:
                if key.startswith("lookup"):
                    size, name = key[len("lookup"):].split("_", 1)
                    raw.setdefault(int(size), {})[name] = data[key]
            lookups = {size: Lookup.from_arrays(size, arrays) for size, arrays in raw.items()}
            tpl = cls(data["texcoords"], data["vt_faces"].astype(np.int64),
                       data["faces"].astype(np.int64), data["vt_to_v"].astype(np.int64),
                       int(meta["num_vertices"]), meta, lookups,
                       data["rest_vertices"] if "rest_vertices" in data.files else None)
            tpl.meta["path"] = path
            if tpl.meta.get("template_version", 1) < 2 and tpl.rest_vertices is not None:
                tpl.meta["rest_frame"] = "mesh file"
            return tpl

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
        self._resamplers = {k: v for k, v in self._resamplers.items()
                            if lookup.size not in k[:2]}

    def _sparse_rows(self, size, dtype):
        """scipy's matrix of the lookup (made once per size and dtype), or None without scipy."""
        key = ("rows", size, np.dtype(dtype).name)
        if key not in self._resamplers:
            try:
                self._resamplers[key] = image_rows(self.lookup(size), self.faces,
                                                   self.num_vertices, dtype)
            except ImportError:
                self._resamplers[key] = None
        return self._resamplers[key]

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
        """
        from . import resample as rs
        if isinstance(maps, EncodedMaps):
            maps = maps.decode()
        m = np.asarray(maps)
        single = m.ndim == 3
        m = m[None] if single else m
        size = m.shape[1] if size is None else size
        if m.shape[1:3] != (size, size):
            raise ValueError(f"maps are {m.shape[1]}x{m.shape[2]}, expected {size}x{size}")
        if method == "lsq":
            out = (self._least_squares(size, lam)(m, iterations) if lam is not None else
                   self._resample_by_noise(m, size, iterations))
        elif method == "bilinear":
            out = rs.resample_bilinear(m, self.texcoords, self.vt_to_v, self.num_vertices)
        elif method == "smpl":
            if model is None:
                raise ValueError("method 'smpl' needs the SMPL model: resample(..., model=m)")
            from .fit import fit_maps
            out = fit_maps(model, self, m, size).vertices
        elif method == "densebody":
            out = rs.resample_densebody(m, self.lookup(size).mask, self.texcoords, self.vt_to_v,
                                        self.num_vertices)
        else:
            raise ValueError(f"unknown method {method!r} (one of {rs.METHODS})")
        return out[0] if single else out

    def _resample_by_noise(self, m, size, iterations):
        """lsq with each map's lam set by its measured noise (one solve per map)."""
        from . import resample as rs
        exact = self._least_squares(size, rs.EXACT_LAM)
        lams = rs.lam_for_noise(*exact.noise_and_laplacian_scale(m), exact)
        level = np.log10(lams)
        if lams.min() > rs.EXACT_LAM and np.ptp(level) <= 0.5:
            # maps alike (two neighbouring levels of the grid): one lam, one solve of the batch
            lams[:] = 10.0 ** (np.round(4 * np.median(level)) / 4)
        if np.all(lams == lams[0]):
            return self._least_squares(size, float(lams[0]))(m, iterations)
        out = np.empty((len(m), self.num_vertices, m.shape[3]))
        for value in np.unique(lams):
            pick = np.flatnonzero(lams == value)
            out[pick] = self._least_squares(size, float(value))(m[pick], iterations)
        return out

    def _least_squares(self, size, lam):
        """The lsq resampler of ``size`` and ``lam``, factorised on first use."""
        from . import resample as rs
        key = (size, lam)
        if key not in self._resamplers:
            self._resamplers[key] = rs.LeastSquaresResampler(
                self.lookup(size), self.faces, self.num_vertices, lam, self.rest_vertices)
        return self._resamplers[key]

    def vertices_with_pixels(self, size: int) -> np.ndarray:
        """(V,) bool: vertices with a covered pixel of their own at ``size``."""
        table = self.lookup(size)
        own = np.zeros(self.num_vertices, bool)
        corners = self.faces[table.face]
        own[corners[table.bary > 0]] = True
        return own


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
