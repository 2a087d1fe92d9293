"""UV position maps: pixel lookup tables, margins, the per-frame gather, encodings, resampling.

A lookup table of size S says, for every *covered* pixel (its centre lies in a UV triangle),
which triangle and which barycentric weights; Blender bakes it (``blender/bake.py``). Margin
pixels around charts are then *fixed linear combinations of pixels*, derived here in passes:

- ``"extend"``: Blender's ``EXTEND`` bake margin. Each pass fills the empty pixels 4-adjacent
  to the filled region with the weighted mean of their filled 8-neighbours (weight 2 for edge
  neighbours, 1 for diagonal ones).
- ``"densebody"``: DenseBody's original dilation. Each pass fills the empty pixels that have both
  filled and empty 8-neighbours with the plain mean of the filled ones.

So a map is a sparse linear function of the vertices: ``map = rows @ vertices``. The gather
(:func:`gather`) evaluates it fast; :func:`pixel_rows` gives the matrix for resampling.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Lookup", "MissingLookupError", "rasterized_lookup", "coverage_from_bake", "margin_passes", "gather",
           "pixel_rows", "EncodedMaps", "encode", "MARGIN_MODES", "MAX_SIZE"]

MARGIN_MODES = ("extend", "densebody")
# the largest map (and lookup) side anything here makes or reads: a lookup's checks and a
# store's mask hold a few arrays of size^2 (DenseBody's maps: 256)
MAX_SIZE = 4096
_NEIGHBOURS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))


class MissingLookupError(KeyError):
    """A lookup table that is missing or inconsistent."""

    def __str__(self):
        return str(self.args[0]) if self.args else ""


@dataclass
class Lookup:
    """Pixel -> triangle lookup of one image size, with its margin passes.

    pixel (P,): flat index ``row * S + col`` (row 0 at the top) of covered pixels, ascending;
    face (P,), bary (P, 3): triangle and weights; margin_pixel (M,), margin_nbr (M, 8) flat
    indices of the neighbours used (-1: none), margin_coef (M, 8), margin_offsets (passes + 1,).
    """

    size: int
    pixel: np.ndarray
    face: np.ndarray
    bary: np.ndarray
    margin_pixel: np.ndarray
    margin_nbr: np.ndarray
    margin_coef: np.ndarray
    margin_offsets: np.ndarray
    margin: int = 0
    margin_mode: str = "extend"

    def to_arrays(self) -> dict:
        return {"pixel": self.pixel, "face": self.face, "bary": self.bary,
                "margin_pixel": self.margin_pixel, "margin_nbr": self.margin_nbr,
                "margin_coef": self.margin_coef, "margin_offsets": self.margin_offsets,
                "settings": np.array([self.margin, MARGIN_MODES.index(self.margin_mode)])}

    @classmethod
    def from_arrays(cls, size: int, arrays: dict) -> "Lookup":
        margin, mode = (int(x) for x in arrays["settings"])
        return cls(int(size), arrays["pixel"].astype(np.int64), arrays["face"].astype(np.int64),
                   arrays["bary"].astype(np.float32), arrays["margin_pixel"].astype(np.int64),
                   arrays["margin_nbr"].astype(np.int64),
                   arrays["margin_coef"].astype(np.float32),
                   arrays["margin_offsets"].astype(np.int64), margin, MARGIN_MODES[mode])

    @classmethod
    def from_coverage(cls, size: int, pixel, face, bary, margin: int = 4,
                      mode: str = "extend") -> "Lookup":
        """The lookup of covered pixels (ascending) plus its derived margin passes."""
        covered = np.zeros(size * size, bool)
        covered[pixel] = True
        passes = margin_passes(covered.reshape(size, size), margin, mode)
        return cls(size, pixel, face, bary, *passes, margin, mode)

    def _flags(self, *index_arrays) -> np.ndarray:
        m = np.zeros(self.size * self.size, bool)
        for idx in index_arrays:
            m[idx] = True
        return m.reshape(self.size, self.size)

    @property
    def mask(self) -> np.ndarray:
        """(S, S) bool: pixels that hold a value (covered or margin)."""
        return self._flags(self.pixel, self.margin_pixel)

    @property
    def covered_mask(self) -> np.ndarray:
        return self._flags(self.pixel)

    def with_margin(self, margin: int, mode: str = "extend") -> "Lookup":
        """The same coverage with other margin passes (derived in NumPy, no bake needed)."""
        return Lookup.from_coverage(self.size, self.pixel, self.face, self.bary, margin, mode)


def rasterized_lookup(texcoords, vt_faces, size: int, margin: int = 4,
                      mode: str = "extend") -> Lookup:
    """The lookup computed in NumPy instead of baked (no Blender needed).

    Pixel centres as documented; Cycles' bake samples about 0.002 px away from them (measured),
    so weights differ from a baked table by that shift, and a centre on an edge shared by two
    triangles may go to the other one. Use the baked table where Blender is available.
    """
    from .raster import rasterize
    pixel, face, bary = rasterize(np.asarray(texcoords)[vt_faces], size)
    pixel, first = np.unique(pixel, return_index=True)
    return Lookup.from_coverage(size, pixel, face[first], bary[first].astype(np.float32),
                                margin, mode)


def coverage_from_bake(face_image: np.ndarray, bary_image: np.ndarray, num_faces: int,
                       tolerance: float = 1e-4):
    """Covered pixels of a margin-0 bake: where the barycentric weights sum to 1.

    face_image (S, S): baked triangle index; bary_image (S, S, 3). Returns (pixel, face, bary)
    with pixel ascending. The weights are renormalised to sum to exactly 1.
    """
    flat_w = bary_image.reshape(-1, 3).astype(np.float64)
    flat_f = face_image.reshape(-1).astype(np.float64)
    total = flat_w.sum(1)
    covered = (np.abs(total - 1) < tolerance) & np.all(flat_w > -tolerance, axis=1)
    ids = np.rint(flat_f)
    bad_id = covered & ((np.abs(flat_f - ids) > 1e-3) | (ids < 0) | (ids >= num_faces))
    if np.any(bad_id):
        raise MissingLookupError(f"{int(bad_id.sum())} covered pixels have no valid triangle id")
    pixel = np.flatnonzero(covered)
    bary = np.clip(flat_w[pixel], 0, None)
    bary /= bary.sum(1, keepdims=True)
    return pixel, ids[pixel].astype(np.int64), bary.astype(np.float32)


def margin_passes(covered: np.ndarray, margin: int, mode: str = "extend"):
    """Margin passes around a coverage mask (S, S); see the module docstring for the rules.

    Returns (margin_pixel (M,), margin_nbr (M, 8), margin_coef (M, 8), offsets (passes + 1,)).
    """
    if mode not in MARGIN_MODES:
        raise ValueError(f"margin mode must be one of {MARGIN_MODES}, not {mode!r}")
    h, w = covered.shape
    filled = np.pad(covered.astype(bool), 1)
    weights = np.array([1, 2, 1, 2, 2, 1, 2, 1] if mode == "extend" else [1] * 8, np.float64)
    out_p, out_n, out_c, offsets = [], [], [], [0]
    rows, cols = np.mgrid[1:h + 1, 1:w + 1]
    for _ in range(int(margin)):
        nb = np.stack([filled[1 + dr:h + 1 + dr, 1 + dc:w + 1 + dc] for dr, dc in _NEIGHBOURS])
        empty = ~filled[1:-1, 1:-1]
        if mode == "extend":
            edge = nb[[1, 3, 4, 6]].any(0)
            new = empty & edge
        else:
            pad_empty = ~filled
            nb_empty = np.stack([pad_empty[1 + dr:h + 1 + dr, 1 + dc:w + 1 + dc]
                                 for dr, dc in _NEIGHBOURS])
            new = empty & nb.any(0) & nb_empty.any(0)
        r, c = rows[new], cols[new]
        if len(r) == 0:
            break
        use = nb[:, new].T                                   # (M, 8)
        coef = use * weights
        coef /= coef.sum(1, keepdims=True)
        nbr = np.stack([(r - 1 + dr) * w + (c - 1 + dc) for dr, dc in _NEIGHBOURS], axis=1)
        out_p.append((r - 1) * w + (c - 1))
        out_n.append(np.where(use, nbr, -1))
        out_c.append(coef.astype(np.float32))
        offsets.append(offsets[-1] + len(r))
        filled[1:-1, 1:-1] |= new
    if not out_p:
        return (np.zeros(0, np.int64), np.zeros((0, 8), np.int64), np.zeros((0, 8), np.float32),
                np.array([0]))
    return (np.concatenate(out_p), np.concatenate(out_n), np.concatenate(out_c),
            np.array(offsets))


def gather(lookup: Lookup, faces: np.ndarray, values: np.ndarray, background: float = 0.0,
           sparse=None) -> np.ndarray:
    """Maps of per-vertex values.

    faces (F, 3) vertex ids; values (N, V, C). Returns (N, S, S, C) in the dtype of ``values``
    (float32 stays float32); pixels outside coverage and margin hold ``background``.

    The result is computed pixel-major, (S * S, N * C), and returned as a view of that shape
    (N, S, S, C): no transpose is paid for (for N = 1 it is contiguous; use
    ``np.ascontiguousarray`` on a batch to have each map contiguous). NumPy gathers whole rows
    along the first axis far faster than along the others, and with ``sparse`` (the scipy
    matrix of :func:`image_rows`) the map is one sparse product per chunk of maps.
    """
    n, nv, ch = values.shape
    s = lookup.size
    vals = np.ascontiguousarray(values.transpose(1, 0, 2)).reshape(nv, n * ch)   # (V, N*C)
    if sparse is not None:
        out = np.empty((s * s, n * ch), dtype=values.dtype)
        # 16 maps of 3 floats are 3 whole cache lines of a pixel's row; written as plain
        # slices (every pixel has a row) this beat scattering 8 maps into the covered pixels
        # by 1.3-1.4x at batch 8 and 64
        for a in range(0, n, 16):
            cols = slice(a * ch, min(n, a + 16) * ch)
            out[:, cols] = sparse @ np.ascontiguousarray(vals[:, cols])
        if background != 0:
            out[~lookup.mask.reshape(-1)] = background
        return out.reshape(s, s, n, ch).transpose(2, 0, 1, 3)
    out = np.empty((s * s + 1, n * ch), dtype=values.dtype)                  # last row: none
    out[~np.append(lookup.mask.reshape(-1), True)] = background
    out[s * s] = 0
    corner = faces[lookup.face]                                          # (P, 3)
    bary = lookup.bary.astype(values.dtype)
    acc = vals[corner[:, 0]] * bary[:, 0, None]
    for k in (1, 2):
        part = vals[corner[:, k]]
        part *= bary[:, k, None]
        acc += part
    out[lookup.pixel] = acc
    nbr = np.where(lookup.margin_nbr < 0, s * s, lookup.margin_nbr)
    coef = lookup.margin_coef.astype(values.dtype)
    for a, b in zip(lookup.margin_offsets[:-1], lookup.margin_offsets[1:]):
        mix = out[nbr[a:b, 0]] * coef[a:b, 0, None]
        for k in range(1, 8):
            part = out[nbr[a:b, k]]
            part *= coef[a:b, k, None]
            mix += part
        out[lookup.margin_pixel[a:b]] = mix
    return out[:s * s].reshape(s, s, n, ch).transpose(2, 0, 1, 3)


def image_rows(lookup: Lookup, faces: np.ndarray, num_vertices: int, dtype=np.float64):
    """:func:`pixel_rows` with a row for every pixel of the image (empty where the map has no
    value): (S * S, V) scipy CSR of ``dtype``; ``map.reshape(-1, C) == rows @ values`` there."""
    import scipy.sparse as sp
    rows, pixels = pixel_rows(lookup, faces, num_vertices)
    coo = rows.tocoo()
    return sp.csr_matrix((coo.data.astype(dtype), (pixels[coo.row], coo.col)),
                         shape=(lookup.size ** 2, num_vertices))


def pixel_rows(lookup: Lookup, faces: np.ndarray, num_vertices: int):
    """The sparse matrix (scipy CSR, float64) from vertices to every pixel with a value.

    Returns ``(rows, pixels)``: ``map.reshape(-1, C)[pixels] == rows @ vertex_values``.
    """
    import scipy.sparse as sp  # only the resampling needs scipy
    s = lookup.size
    npix = len(lookup.pixel)
    covered = sp.csr_matrix(
        (lookup.bary.astype(np.float64).ravel(),
         (np.repeat(np.arange(npix), 3), faces[lookup.face].ravel())),
        shape=(npix, num_vertices))
    row_of_pixel = np.full(s * s, -1, np.int64)
    row_of_pixel[lookup.pixel] = np.arange(npix)
    blocks, count = [covered], npix
    for a, b in zip(lookup.margin_offsets[:-1], lookup.margin_offsets[1:]):
        nbr, coef = lookup.margin_nbr[a:b], lookup.margin_coef[a:b].astype(np.float64)
        use = nbr >= 0
        src = row_of_pixel[nbr[use]]
        if np.any(src < 0):
            raise MissingLookupError("margin pass refers to a pixel filled later")
        mix = sp.csr_matrix((coef[use], (np.nonzero(use)[0], src)), shape=(b - a, count))
        stacked = sp.vstack(blocks).tocsr() if len(blocks) > 1 else blocks[0]
        blocks = [stacked, mix @ stacked]
        row_of_pixel[lookup.margin_pixel[a:b]] = np.arange(count, count + b - a)
        count += b - a
    rows = sp.vstack(blocks).tocsr() if len(blocks) > 1 else blocks[0].tocsr()
    return rows, np.concatenate([lookup.pixel, lookup.margin_pixel])


@dataclass
class EncodedMaps:
    """Maps in [0, 1] plus what turns them back into model units: ``x = offset + map * scale``.

    maps (N, S, S, 3); offset, scale (N, 3); mask (S, S) pixels that hold a value;
    bits: the integer precision the maps went through (8 or 16 for PNGs), None for float.
    """

    maps: np.ndarray
    offset: np.ndarray
    scale: np.ndarray
    encoding: str
    mask: np.ndarray
    bits: int = None

    def quantized(self, bits: int) -> "EncodedMaps":
        """The maps as an integer image of ``bits`` would store them (for tests and studies)."""
        levels = float(2 ** bits - 1)
        q = (np.round(self.maps * levels) / levels).astype(np.float32)
        return EncodedMaps(q, self.offset, self.scale, self.encoding, self.mask, bits)

    def decode(self) -> np.ndarray:
        """Metric maps (N, S, S, 3), float32 (float64 for float64 maps); 0 off the mask."""
        dtype = np.float64 if self.maps.dtype == np.float64 else np.float32
        out = self.maps * self.scale.astype(dtype)[:, None, None, :]
        out += self.offset.astype(dtype)[:, None, None, :]
        np.copyto(out, 0, where=~self.mask[None, :, :, None])   # faster than out[:, ~mask] = 0
        return out


def encode(maps: np.ndarray, mask: np.ndarray, vertices: np.ndarray, encoding: str,
           value_range=None) -> EncodedMaps:
    """Encode metric maps (N, S, S, 3) to [0, 1].

    ``"bbox"``: per mesh and axis, the vertices' bounding box (DenseBody's normalisation; the
    box is returned, not lost). ``"range"``: one fixed ``value_range = (lo (3,), hi (3,))`` for
    a whole dataset, which keeps the scale between frames.
    """
    n = maps.shape[0]
    if encoding == "bbox":
        lo, hi = vertices.min(axis=1), vertices.max(axis=1)
    elif encoding == "range":
        if value_range is None:
            raise ValueError("encoding 'range' needs value_range=(lo, hi)")
        lo = np.broadcast_to(np.asarray(value_range[0], np.float64), (n, 3))
        hi = np.broadcast_to(np.asarray(value_range[1], np.float64), (n, 3))
    else:
        raise ValueError(f"unknown encoding {encoding!r} (float, bbox or range)")
    scale = np.maximum(np.asarray(hi, np.float64) - lo, 1e-12)
    enc = (maps - lo[:, None, None, :]) / scale[:, None, None, :]
    outside = int(np.sum(np.any((enc < -1e-6) | (enc > 1 + 1e-6), axis=3)[:, mask]))
    if outside:
        import warnings
        warnings.warn(f"{outside} pixels fall outside the value range {value_range!r} and are "
                      "clipped; widen the range", RuntimeWarning, stacklevel=3)
    enc = np.clip(enc, 0, 1).astype(np.float32)
    enc[:, ~mask] = 0
    return EncodedMaps(enc, np.asarray(lo, np.float64), scale, encoding, mask)
