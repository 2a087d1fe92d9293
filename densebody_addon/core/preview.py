"""Pictures a person can look at: the UV atlas by chart, the mask, an encoded map (NumPy)."""
from __future__ import annotations

import numpy as np

from .raster import rasterize
from .uvmap import _charts


def chart_colours(num: int, seed: int = 0) -> np.ndarray:
    """(num, 3) distinct light colours in [0, 1]."""
    hue = (np.arange(num) * 0.61803398875 + seed * 0.1) % 1.0
    h6 = hue * 6
    k = np.stack([(5 + h6) % 6, (3 + h6) % 6, (1 + h6) % 6], axis=1)
    rgb = 1 - np.clip(np.minimum(k, 4 - k), 0, 1)          # HSV with s = v = 1
    return 0.45 + 0.5 * rgb


def atlas_image(template, size: int = 1024) -> np.ndarray:
    """(size, size, 3): triangles filled by chart colour, edges drawn dark."""
    tris = template.texcoords[template.vt_faces].astype(np.float64)
    charts = _charts(template.vt_faces, len(template.texcoords))
    colours = chart_colours(int(charts.max()) + 1)
    img = np.ones((size * size, 3)) * 0.08
    pixel, face, _ = rasterize(tris, size)
    img[pixel] = colours[charts[face]]
    img = img.reshape(size, size, 3)
    for a, b in ((0, 1), (1, 2), (2, 0)):
        p, q = tris[:, a], tris[:, b]
        steps = int(np.ceil(np.abs(q - p).max() * size * 2)) + 1
        t = np.linspace(0, 1, max(steps, 2))
        pts = p[:, None] + (q - p)[:, None] * t[None, :, None]
        col = np.clip((pts[..., 0] * size).astype(int), 0, size - 1)
        row = np.clip(((1 - pts[..., 1]) * size).astype(int), 0, size - 1)
        img[row, col] = img[row, col] * 0.35
    return img


def mask_image(lookup) -> np.ndarray:
    """(S, S, 3): covered pixels white, margin pixels grey, the rest black."""
    img = np.zeros((lookup.size * lookup.size, 3))
    img[lookup.margin_pixel] = 0.45
    img[lookup.pixel] = 1.0
    return img.reshape(lookup.size, lookup.size, 3)
