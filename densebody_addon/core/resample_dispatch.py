"""Position maps back to vertices, by any of :data:`resample.METHODS`: what
``UVTemplate.resample`` does.

It sits above both :mod:`.resample` (lsq, bilinear, densebody) and :mod:`.fit` (``"smpl"``);
neither of them imports it nor :mod:`.uvmap`, so ``UVTemplate.resample`` can delegate here
without an import circle. Call :func:`resample` directly, or ``template.resample(...)``.
"""
from __future__ import annotations

import numpy as np

from . import resample as rs
from .posmap import EncodedMaps

__all__ = ["resample"]


def resample(template, maps, size: int = None, method: str = "lsq", lam: float = None,
             iterations: int = 1, model=None):
    """Per-vertex positions (N, V, 3) (or (V, 3) for one map) of ``template`` from position
    maps; see ``UVTemplate.resample`` for the methods and arguments."""
    if isinstance(maps, EncodedMaps):
        maps = maps.decode()
    m, single = rs.checked_maps(maps, size)
    size = m.shape[1] if size is None else size
    if method == "lsq":                # it reads the mask's pixels: those must be finite (the
        rs.check_finite_on(m, template.lookup(size).mask)      # fit checks its own)
    if method == "lsq":
        out = rs.resample_lsq(template, m, size, lam, iterations)
    elif method == "bilinear":
        out = rs.resample_bilinear(m, template.texcoords, template.vt_to_v,
                                   template.num_vertices)
    elif method == "smpl":
        if model is None:
            raise ValueError("method 'smpl' needs the SMPL model: resample(..., model=m)")
        from .fit import fit_maps
        out = fit_maps(model, template, m, size).vertices
    elif method == "densebody":
        out = rs.resample_densebody(m, template.lookup(size).mask, template.texcoords,
                                    template.vt_to_v, template.num_vertices)
    else:
        raise ValueError(f"unknown method {method!r} (one of {rs.METHODS})")
    if method in ("bilinear", "densebody"):
        # they read a few pixels around each UV vertex, on the mask or beside it: NaN or inf
        # in those (a NaN background beside a chart) comes through as vertices of NaN
        bad = ~np.isfinite(out).all(axis=2)                      # (N, V)
        if bad.any():
            k = int(np.argmax(bad.any(axis=1)))
            raise ValueError(f"map {k}: NaN or inf among the pixels {method} reads, at "
                             f"{int(bad[k].sum())} of its {bad.shape[1]} vertices; "
                             f"{int(bad.any(axis=1).sum())} of {len(out)} maps")
    return out[0] if single else out
