"""The frame work of one chunk: annot.h5 rows -> screened, posed, aligned bodies -> map buffers.

NumPy only; the image files are written by a ``write_map`` function the caller passes
(:mod:`.writers`). A row that cannot give a correct map is not written but skipped, with its
reason kept in the chunk's part records (and listed in report.json):

========  ===========================================================================
code      reason
========  ===========================================================================
1         non-finite values in the annotation row
2         values no real dataset holds (pose, shape, frame size, joint coordinates)
3         gt2d or gt3d collapsed to a point or a line (no alignment exists)
4         the alignment failed (scale not positive or not finite)
5         non-finite values after the conversions (e.g. float32 overflow)
6         the crop around the 2D joints is far larger than the frame
7         the body lies outside --value-range (--encoding fixed)
8         the frame is not larger than --size in both dimensions (--densebody-frames)
========  ===========================================================================
"""
from __future__ import annotations

import numpy as np

from ..core import align as align_mod
from .options import JobOptions, image_name, map_name

__all__ = ["PART_DTYPE", "SKIP_REASONS", "FrameMaps", "FrameUnreadable", "crop_box",
           "encoding_of", "screen_rows", "process_chunk"]

PART_DTYPE = np.dtype([
    ("row", "<i8"), ("kept", "?"), ("reflected", "?"), ("skip", "i1"), ("gt2d", "<f8", (14, 2)),
    ("gt3d", "<f8", (14, 3)), ("map_offset", "<f8", (3,)), ("map_scale", "<f8", (3,)),
    ("align_rotation", "<f8", (3, 3)), ("align_scale", "<f8"), ("align_translation", "<f8", (3,)),
    ("align_centre", "<f8", (3,)), ("crop", "<i8", (3,))])

NONFINITE, OUT_OF_RANGE, DEGENERATE, ALIGN_FAILED, OVERFLOW, CROP_TOO_LARGE, OUTSIDE_VALUE_RANGE \
    = range(1, 8)
SMALL_FRAME, UNREADABLE_FRAME = 8, 9
SKIP_REASONS = {
    NONFINITE: "non-finite values in pose, shape, gt2d, gt3d, height or width",
    OUT_OF_RANGE: "values no real dataset holds (|pose| > 4 pi, |shape| > 20, height or width "
                  "outside 1..100000 px, joints beyond 1e6 px or 1e4 m)",
    DEGENERATE: "gt2d or gt3d collapsed to a point or a line",
    ALIGN_FAILED: "alignment scale not positive or not finite",
    OVERFLOW: "non-finite values after conversion to the map's precision",
    CROP_TOO_LARGE: "crop around the 2D joints more than twice the frame's size",
    OUTSIDE_VALUE_RANGE: "body outside --value-range",
    SMALL_FRAME: "frame not larger than --size in both dimensions (DenseBody's washing rule, "
                 "--densebody-frames)",
    UNREADABLE_FRAME: "frame image that does not decode (--images)",
}


class FrameUnreadable(Exception):
    """A frame image (--images) that does not decode: its row is skipped, not the job."""
POSE_MAX = 4 * np.pi        # axis-angle components: real data stay within one turn
SHAPE_MAX = 20.0            # betas: real bodies lie within about +-5
SIZE_MIN, SIZE_MAX = 1.0, 100000.0
GT2D_MAX, GT3D_MAX = 1e6, 1e4


def screen_rows(rows: dict) -> np.ndarray:
    """(n,) int8: 0 for a row the job can use, else its first reason (see the module)."""
    n = len(rows["valid"])
    reason = np.zeros(n, np.int8)
    reason[~rows["valid"]] = NONFINITE
    with np.errstate(all="ignore"):
        wild = ((np.abs(rows["pose"]) > POSE_MAX).any(axis=1)
                | (np.abs(rows["shape"]) > SHAPE_MAX).any(axis=1)
                | ~((rows["height"] >= SIZE_MIN) & (rows["height"] <= SIZE_MAX))
                | ~((rows["width"] >= SIZE_MIN) & (rows["width"] <= SIZE_MAX))
                | (np.abs(rows["gt2d"]) > GT2D_MAX).any(axis=(1, 2))
                | (np.abs(rows["gt3d"]) > GT3D_MAX).any(axis=(1, 2)))
    reason[(reason == 0) & wild] = OUT_OF_RANGE
    ok = np.flatnonzero(reason == 0)
    if len(ok):
        flat = np.zeros(len(ok), bool)
        for key in ("gt2d", "gt3d"):
            pts = rows[key][ok]
            centred = pts - pts.mean(axis=1, keepdims=True)
            sv = np.linalg.svd(centred, compute_uv=False)          # (k, 2 or 3), descending
            # a point (no spread) or a line (no second direction): nothing to align to
            flat |= (sv[:, 0] <= 1e-9) | (sv[:, 1] <= 1e-6 * sv[:, 0])
        reason[ok[flat]] = DEGENERATE
    return reason


class FrameMaps:
    """One map at a time, straight into the buffer the format's writer takes.

    ``kind``: ``"u8"`` / ``"u16"``: (S, S, 3) uint8 / uint16, row 0 at the top, each encoded
    value v in [0, 1] stored as floor(v * M + 0.5) (M = 255 / 65535: Blender's own rounding
    of floats into its byte and 16-bit images), or with ``truncate`` as floor(v * 255 + 1e-4)
    (DenseBody's ``uint8(map * 255)``); ``"float"``: (S, S, 3) float32, row 0 at the top
    (``.npy``, HDF5 floats); ``"blender"``: Blender's pixel layout, (S * S, 4) float32 with
    row 0 at the *bottom* and a fourth column (1 on the mask, 0 off it; RGB files do not store
    it). ``image=True`` / ``False`` (the old spelling) are ``"blender"`` / ``"float"``.

    One sparse product per map (scipy), from vertex values already encoded: every pixel of a
    map is a convex combination of vertex values (barycentric weights, margin means: all
    weights >= 0, summing to 1), so the map of encoded vertices is the encoded map, and the
    map of ``v * M + 0.5`` is the map scaled and offset for rounding: the quantised map is a
    cast of the product, no pass over the pixels. The product is of the (3 S^2, 3 V) matrix
    kron(rows, I3) with the (3 V,) vertex values: interleaved RGB straight out of one
    single-vector product (1.5x faster than the (V, 3) multi-vector one, the same sums in the
    same order). The buffer returned is reused by the next call.
    """

    KINDS = ("u8", "u16", "float", "blender")

    def __init__(self, template, size: int, image: bool = None, kind: str = None,
                 truncate: bool = False):
        from ..core.posmap import image_rows
        if kind is None:
            kind = "blender" if image else "float"
        if kind not in self.KINDS:
            raise ValueError(f"FrameMaps kind: expected one of {self.KINDS}, found {kind!r}")
        self.size, self.kind, self.truncate = int(size), kind, bool(truncate)
        self.image = kind == "blender"
        self.mask = template.mask(size)
        rows = image_rows(template.lookup(size), template.faces, template.num_vertices,
                          np.float32)
        nv, npix = template.num_vertices, self.size * self.size
        self._x = np.empty(3 * nv, np.float32)       # one frame's (encoded) vertex values
        if self.image:   # Blender's rows run bottom-up
            order = np.arange(npix).reshape(size, size)[::-1].reshape(-1)
            self.rows = rows[order].tocsr()
            self._values = np.ones((nv, 4), np.float32)
            return
        self.rows = rows.tocsr()
        self.rows3 = _interleaved(self.rows)
        sums = np.asarray(self.rows.sum(axis=1)).reshape(-1)
        # weights >= 0 summing to at most 1: a pixel lies within its vertices' values
        self._convex = bool(self.rows.data.min(initial=0.0) >= 0 and sums.max(initial=0) < 1.0001)
        self._y = np.empty(3 * npix, np.float32)
        self.dtype = {"u8": np.uint8, "u16": np.uint16, "float": np.float32}[kind]
        if kind != "float":
            self.levels = 255.0 if kind == "u8" else 65535.0
            self._add = np.float32(1e-4 if truncate else 0.5)
            self._q = np.empty((self.size, self.size, 3), self.dtype)

    def _product(self, x) -> np.ndarray:
        """self._y = rows3 @ x (scipy's own kernel into a buffer kept between maps)."""
        y = self._y
        try:
            from scipy.sparse import _sparsetools
            y[:] = 0
            r = self.rows3
            _sparsetools.csr_matvec(r.shape[0], r.shape[1], r.indptr, r.indices, r.data, x, y)
        except (ImportError, AttributeError, TypeError, ValueError):   # another scipy
            y[:] = self.rows3 @ x
        return y

    def _encoded(self, values, offset, scale) -> np.ndarray:
        """self._x = (values - offset) / scale in float32, in place (one vertex buffer that
        stays in the cache, where a chunk's encoded vertices at once are 5 MB)."""
        x = self._x.reshape(-1, 3)
        if offset is None:
            x[:] = values
        else:
            np.subtract(values, np.asarray(offset, np.float32), out=x, casting="unsafe")
            np.divide(x, np.asarray(scale, np.float32), out=x)
        return x

    def _scaled(self, x) -> np.ndarray:
        np.multiply(x, np.float32(self.levels), out=x)
        x += self._add
        if not self._convex:
            np.clip(x, 0, self.levels + 0.5, out=x)
        return self._x

    def _cast(self, y) -> np.ndarray:
        if not self._convex:
            np.clip(y, 0, self.levels + 0.5, out=y)
        q = self._q.reshape(-1)
        np.copyto(q, y, casting="unsafe")            # truncation: floor of values >= 0
        return self._q

    def render(self, values, offset=None, scale=None) -> np.ndarray:
        """values (V, 3) -> one map buffer (see the class docstring); with ``offset`` and
        ``scale`` (3,) the values are encoded first: (values - offset) / scale, float32."""
        if self.image:
            self._values[:, :3] = self._encoded(values, offset, scale)
            return self.rows @ self._values
        x = self._encoded(values, offset, scale)
        if self.kind == "float":
            return self._product(self._x).reshape(self.size, self.size, 3)
        return self._cast(self._product(self._scaled(x)))

    def quantize(self, values) -> np.ndarray:
        """Encoded values (..., 3) in [0, 1] -> their stored levels, the rule of this kind."""
        v = np.asarray(values, np.float32) * np.float32(self.levels) + self._add
        return np.clip(np.floor(v), 0, self.levels).astype(self.dtype)

    def from_map(self, rgb) -> np.ndarray:
        """An (S, S, 3) top-down encoded map (e.g. a Cycles bake) -> the same kind of buffer."""
        rgb = np.asarray(rgb, np.float32)
        if self.kind == "float":
            return rgb
        if not self.image:
            self._q[:] = self.quantize(rgb)
            return self._q
        out = np.zeros((self.size, self.size, 4), np.float32)
        out[..., :3] = rgb[::-1]
        out[..., 3] = self.mask[::-1]
        return out.reshape(-1, 4)

    def set_pixels(self, buf, pixels, values) -> None:
        """Pixels (K,) (flat, row 0 at the top) of a buffer made by this object set to
        values (K, 3) (and its mask column, image buffers)."""
        r, c = np.divmod(np.asarray(pixels, np.int64), self.size)
        if self.image:
            at = (self.size - 1 - r) * self.size + c
            buf[at, :3] = values
            buf[at, 3] = 1.0
        elif self.kind == "float":
            buf[r, c] = values
        else:
            buf[r, c] = self.quantize(values)


def _interleaved(rows):
    """kron(rows, I3) as CSR float32: row 3 p + c holds row p's weights on columns 3 v + c
    (interleaved RGB in, interleaved RGB out; each row's sum in the order of ``rows``)."""
    import scipy.sparse as sp
    out = sp.kron(rows, sp.identity(3, np.float32, format="csr"), format="csr")
    out = out.astype(np.float32)
    out.sort_indices()
    return out


def crop_box(gt2d, height, margin: int = 40):
    """DenseBody's square crop around a frame's 2D joints: (left, top, side) in frame pixels
    (origin top left), from gt2d (14, 2) in the y-up convention; integers, so the same crop
    comes out wherever it is computed."""
    x = gt2d[:, 0]
    y = height - gt2d[:, 1]                                     # back to y down
    side = int(np.ceil(max(np.ptp(x), np.ptp(y)) + 2 * margin))
    left = int(np.floor(0.5 * (x.min() + x.max()) - side / 2))
    top = int(np.floor(0.5 * (y.min() + y.max()) - side / 2))
    return left, top, max(side, 1)


def _value_range(options):
    from .options import JobError
    if options.value_range is None:
        raise JobError("--encoding fixed needs --value-range LO_X LO_Y LO_Z HI_X HI_Y HI_Z")
    return np.asarray(options.value_range[:3], float), np.asarray(options.value_range[3:], float)


def encoding_of(options: JobOptions, vertices):
    """(offset (N, 3), scale (N, 3)) of a chunk: ``value = offset + stored * scale``."""
    n = len(vertices)
    if options.encoding == "float":
        return np.zeros((n, 3)), np.ones((n, 3))
    if options.encoding == "fixed":
        lo, hi = _value_range(options)
        lo, hi = np.broadcast_to(lo, (n, 3)), np.broadcast_to(hi, (n, 3))
    else:   # DenseBody's per-mesh, per-axis box of the vertices
        # each component's strided row reduced on its own: NumPy reduces the middle axis of
        # an (n, V, 3) array (an inner loop of 3) 15x slower (1.4 ms of a frame's 7)
        lo = np.stack([vertices[:, :, c].min(axis=1) for c in range(3)], 1).astype(np.float64)
        hi = np.stack([vertices[:, :, c].max(axis=1) for c in range(3)], 1).astype(np.float64)
    return np.array(lo), np.maximum(np.asarray(hi) - lo, 1e-12)


def _finite_rows(*arrays) -> np.ndarray:
    n = len(arrays[0])
    ok = np.ones(n, bool)
    for a in arrays:
        ok &= np.isfinite(np.asarray(a).reshape(n, -1)).all(axis=1)
    return ok


def process_chunk(model, template, options: JobOptions, rows: dict, first_row: int,
                  write_map, frame_maps: FrameMaps, bake=None, crop_image=None):
    """Maps and part records of one chunk of rows (from ``AnnotFile.rows``).

    ``write_map(relative_path, buffer)`` writes one file from a :class:`FrameMaps` buffer;
    ``bake(vertices (V, 3)) -> (S, S, 3)``, when given, replaces the lookup (``--engine
    blender``); ``crop_image(imagename, relative_path, left, top, side)``, with
    ``options.images``, writes the frame's crop (:func:`crop_box`) resized to the map's size;
    the body, its alignment and gt2d then move into the crop's pixels (y up), so image and map
    line up pixel for pixel. Returns (part records, meshes (k, V, 3) or None, joints (k, 14, 3)
    or None) with k the kept rows. Nothing is written for a skipped row.
    """
    n = len(rows["valid"])
    part = np.zeros(n, PART_DTYPE)
    part["row"] = first_row + np.arange(n)
    reason = screen_rows(rows)
    if options.densebody_frames:    # DenseBody keeps height > size and width > size only
        with np.errstate(invalid="ignore"):
            small = ~((rows["height"] > options.size) & (rows["width"] > options.size))
        reason[(reason == 0) & small] = SMALL_FRAME
    keep = np.flatnonzero(reason == 0)
    names = rows["imagename"]
    meshes = joints = None
    if len(keep):
        with np.errstate(all="ignore"):   # overflow is looked for below, row by row
            keep, got = _bodies(model, options, rows, keep, reason)
        verts, lsp, rot, scale, trans, centre, reflected, gt2d, crops, offset, map_scale = got
        densebody = options.layout == "densebody"
        if densebody:
            fill = getattr(frame_maps, "densebody_fill", None)
            if fill is None:      # once per FrameMaps (per template and size)
                from ..core.densebody_template import block_fill
                fill = frame_maps.densebody_fill = block_fill(template, options.size)
        for j, r in enumerate(keep):
            if crop_image is not None:
                try:
                    crop_image(names[r], image_name(names[r], options), *crops[j])
                except FrameUnreadable:
                    reason[r] = UNREADABLE_FRAME      # no crop, so no map: the row is skipped
                    continue
            if bake is None:   # encoded (float32) by the FrameMaps, in its own buffer
                flip = slice(None, None, -1) if densebody else slice(None)
                buf = frame_maps.render(verts[j][:, flip], offset[j][flip], map_scale[j][flip])
            else:
                baked = bake(verts[j])
                enc = np.where(frame_maps.mask[..., None], (baked - offset[j]) / map_scale[j],
                               0.0)
                buf = frame_maps.from_map(enc[..., ::-1] if densebody else enc)
            if densebody:
                # a pixel for each texcoord whose 2x2 block DenseBody's resample finds empty
                # (it would stop there), off our mask; DenseBody's uint8(map * 255) with
                # OpenCV (truncated, x, y, z as B, G, R) is the FrameMaps' own rule here
                # (kind u8, truncate: the runner's choice for this layout)
                pix, owner = fill
                if len(pix):
                    vals = (verts[j][owner] - offset[j]) / map_scale[j]
                    frame_maps.set_pixels(buf, pix, vals[:, ::-1])
            write_map(map_name(names[r], options), buf)
        written = reason[keep] == 0
        if not written.all():
            keep = keep[written]
            gt2d, crops, offset, map_scale, rot, scale, trans, centre, reflected, verts, lsp = (
                a[written] if a is not None else None
                for a in (gt2d, crops, offset, map_scale, rot, scale, trans,
                          centre, reflected, verts, lsp))
        part["gt2d"][keep] = gt2d
        part["crop"][keep] = crops
        part["gt3d"][keep] = rows["gt3d"][keep]
        part["map_offset"][keep] = offset
        part["map_scale"][keep] = map_scale
        part["align_rotation"][keep] = rot
        part["align_scale"][keep] = scale
        part["align_translation"][keep] = trans
        part["align_centre"][keep] = centre
        part["reflected"][keep] = reflected
        if options.mesh:
            meshes, joints = verts.astype(np.float32), lsp.astype(np.float32)
    part["skip"] = reason
    part["kept"] = reason == 0
    return part, meshes, joints


def _bodies(model, options, rows, keep, reason):
    """Posed, aligned (and cropped) bodies of the rows ``keep``, and their encoding; rows that
    fail on the way get their ``reason`` and leave ``keep``."""
    verts = model.forward(rows["pose"][keep], rows["shape"][keep]).vertices   # float32
    lsp = model.regress(verts, "lsp") if (options.align == "image" or options.mesh) else None
    k = len(keep)
    if options.align == "image":
        rot, scale, trans, centre, reflected = align_mod.align_to_image(
            lsp, rows["gt3d"][keep], rows["gt2d"][keep])
        failed = ~(_finite_rows(rot, trans, centre) & np.isfinite(scale) & (scale > 0))
        reason[keep[failed]] = ALIGN_FAILED
        verts = align_mod.apply_alignment(verts, rot, scale, trans, centre)
        lsp = align_mod.apply_alignment(lsp, rot, scale, trans, centre)
    else:
        rot, scale = np.broadcast_to(np.eye(3), (k, 3, 3)), np.ones(k)
        trans, centre, reflected = np.zeros((k, 3)), np.zeros((k, 3)), np.zeros(k, bool)
    gt2d = rows["gt2d"][keep]
    crops = np.zeros((k, 3), np.int64)
    if options.images:
        height, width = rows["height"][keep], rows["width"][keep]
        for j in range(k):
            if reason[keep[j]]:
                continue
            box = crop_box(gt2d[j], height[j], options.crop_margin)
            if box[2] > 2 * max(height[j], width[j]) + 2 * options.crop_margin:
                reason[keep[j]] = CROP_TOO_LARGE
            else:
                crops[j] = box
        crops[crops[:, 2] == 0, 2] = 1
        zoom = options.size / crops[:, 2]
        # the crop's bottom-left corner in the y-up frame, then the resize
        corner = np.stack([crops[:, 0], height - crops[:, 1] - crops[:, 2],
                           np.zeros(k)], axis=1).astype(np.float64)
        gt2d = (gt2d - corner[:, None, :2]) * zoom[:, None, None]
        if options.align == "image":
            scale, trans = scale * zoom, (trans - corner) * zoom[:, None]
            verts = ((verts - corner[:, None].astype(np.float32))
                     * zoom[:, None, None].astype(np.float32))
            lsp = (lsp - corner[:, None]) * zoom[:, None, None]
    offset, map_scale = encoding_of(options, verts)
    overflow = ~_finite_rows(verts, offset, map_scale, gt2d, scale, trans)
    reason[keep[overflow & (reason[keep] == 0)]] = OVERFLOW
    if options.encoding == "fixed":
        outside = np.any((verts < offset[:, None] - 1e-6)
                         | (verts > (offset + map_scale)[:, None] + 1e-6), axis=(1, 2))
        reason[keep[outside & (reason[keep] == 0)]] = OUTSIDE_VALUE_RANGE
    sel = reason[keep] == 0
    rot = np.asarray(rot)
    got = [a[sel] if a is not None else None
           for a in (verts, lsp, rot, scale, trans, centre, reflected, gt2d, crops, offset,
                     map_scale)]
    return keep[sel], got
