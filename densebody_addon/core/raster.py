"""Pixel-centre rasterisation of UV triangles, vectorised in NumPy.

Used for layout checks (overlaps) and as an independent reference for Blender's bakes.
Pixel (r, c) has its centre at u = (c + 0.5) / W, v = 1 - (r + 0.5) / H (see ``uvmap``).
"""
from __future__ import annotations

import numpy as np

__all__ = ["rasterize"]


def rasterize(uv_tris: np.ndarray, size, eps: float = 0.0, chunk: int = 2_000_000):
    """Pixel centres inside each triangle.

    uv_tris: (F, 3, 2) texcoords; size: H or (H, W). A centre is inside when all barycentric
    weights are >= -eps (eps < 0 asks for strictly inside). Returns ``(pixel (K,), face (K,),
    weights (K, 3))`` with ``pixel = row * W + col``; a centre on a shared edge is listed for
    each triangle that contains it.
    """
    h, w = (size, size) if np.isscalar(size) else size
    tris = np.asarray(uv_tris, dtype=np.float64)
    col = tris[..., 0] * w - 0.5
    row = (1.0 - tris[..., 1]) * h - 0.5
    c0 = np.clip(np.ceil(col.min(1) - 1e-9), 0, w - 1).astype(np.int64)
    c1 = np.clip(np.floor(col.max(1) + 1e-9), 0, w - 1).astype(np.int64)
    r0 = np.clip(np.ceil(row.min(1) - 1e-9), 0, h - 1).astype(np.int64)
    r1 = np.clip(np.floor(row.max(1) + 1e-9), 0, h - 1).astype(np.int64)
    nw, nh = np.maximum(c1 - c0 + 1, 0), np.maximum(r1 - r0 + 1, 0)
    counts = nw * nh
    det = ((col[:, 1] - col[:, 0]) * (row[:, 2] - row[:, 0])
           - (col[:, 2] - col[:, 0]) * (row[:, 1] - row[:, 0]))
    counts[det == 0] = 0
    out_p, out_f, out_w = [], [], []
    starts = np.concatenate([[0], np.cumsum(counts)])
    cuts = np.searchsorted(starts[1:], np.arange(chunk, starts[-1], chunk))
    face_bounds = np.unique(np.concatenate([[0], np.minimum(cuts, len(tris)), [len(tris)]]))
    for a, b in zip(face_bounds[:-1], face_bounds[1:]):
        if b <= a:
            continue
        faces = np.repeat(np.arange(a, b), counts[a:b])
        local = np.arange(len(faces)) - np.repeat(starts[a:b] - starts[a], counts[a:b])
        cc = c0[faces] + local % nw[faces]
        rr = r0[faces] + local // nw[faces]
        x0, y0 = col[faces, 0], row[faces, 0]
        dx1, dy1 = col[faces, 1] - x0, row[faces, 1] - y0
        dx2, dy2 = col[faces, 2] - x0, row[faces, 2] - y0
        px, py = cc - x0, rr - y0
        inv = 1.0 / det[faces]
        l1 = (px * dy2 - py * dx2) * inv
        l2 = (py * dx1 - px * dy1) * inv
        l0 = 1.0 - l1 - l2
        inside = (l0 >= -eps) & (l1 >= -eps) & (l2 >= -eps)
        out_p.append((rr * w + cc)[inside])
        out_f.append(faces[inside])
        out_w.append(np.stack([l0, l1, l2], axis=1)[inside])
    if not out_p:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3))
    return np.concatenate(out_p), np.concatenate(out_f), np.concatenate(out_w)
