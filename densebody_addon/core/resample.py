"""From UV maps back to per-vertex values.

- ``lsq``: the map is ``rows @ X`` (see :func:`posmap.pixel_rows`), so X is the least-squares
  solution over all pixels with a value, plus ``lam * |L X|^2`` with L the mesh's umbrella
  Laplacian. ``lam`` is tiny: where pixels determine a vertex the data win (exact on float maps);
  vertices the pixels leave undetermined are filled from their neighbours, then refined to the
  rest mesh's local shape (:class:`LeastSquaresResampler`). The normal matrix is factorised once
  per (template, size, lam) and reused (scipy, imported here only).
- ``bilinear``: sample at each UV vertex, average over a vertex's UV vertices (DecoMR's way).
- ``densebody``: DenseBody's original lookup: the filled pixels around each UV vertex, averaged.

The template's side: :func:`least_squares` (the factorised resampler of a template's lookup,
kept in ``template.cache``) and :func:`resample_lsq` (maps -> vertices with each map's lam set
by its noise). Templates are taken as they come (anything with ``lookup(size)``, ``faces``,
``num_vertices``, ``rest_vertices`` and ``derived``, i.e. a ``uvmap.UVTemplate``): this module
imports neither ``uvmap`` nor ``fit``; ``resample_dispatch`` (``UVTemplate.resample``) sits
above it.
"""
from __future__ import annotations

import numpy as np

from .pixels import uv_to_pixel
from .posmap import Lookup, pixel_rows

__all__ = ["checked_maps", "check_finite_on", "LeastSquaresResampler", "resample_bilinear",
           "resample_densebody", "least_squares", "resample_lsq", "lam_for_noise", "METHODS", "EXACT_LAM"]


def checked_maps(maps, size=None):
    """(maps (N, S, S, 3), whether one map (S, S, 3) was given) of position maps as given,
    checked: numbers, three channels, square, at least one, of ``size``. A ValueError says
    what is wrong."""
    m = np.asarray(maps)
    if m.dtype.kind not in "biuf":
        raise ValueError(f"maps of dtype {m.dtype}: expected numbers")
    single = m.ndim == 3
    m = m[None] if single else m
    if m.ndim != 4 or m.shape[3] != 3 or m.shape[1] != m.shape[2]:
        raise ValueError(f"maps have shape {np.shape(maps)}; expected (S, S, 3) or "
                         "(N, S, S, 3): square, three channels (x, y, z)")
    if len(m) == 0:
        raise ValueError("no maps (N = 0)")
    size = m.shape[1] if size is None else size
    if m.shape[1:3] != (size, size):
        raise ValueError(f"maps are {m.shape[1]}x{m.shape[2]}, expected {size}x{size}")
    return m, single


def check_finite_on(maps, mask) -> None:
    """A ValueError unless maps (N, S, S, 3) are finite on ``mask`` (S, S) (off it a map may
    hold anything): NaN on the mask spreads through every solve into most vertices."""
    if maps.dtype.kind != "f":
        return
    bad = ~np.isfinite(maps).all(axis=3) & mask                  # (N, S, S)
    if bad.any():
        per_map = bad.reshape(len(maps), -1).sum(axis=1)
        k = int(np.argmax(per_map > 0))
        r, c = (int(x) for x in np.argwhere(bad[k])[0])
        raise ValueError(f"map {k} holds NaN or inf at {int(per_map[k])} of its "
                         f"{int(mask.sum())} pixels on the mask (the first: row {r}, column "
                         f"{c}); {int(np.count_nonzero(per_map))} of {len(maps)} maps do")


METHODS = ("lsq", "bilinear", "densebody", "smpl")

EXACT_LAM = 1e-6   # relative lam for exact maps: only decides what the pixels leave free
# lam for noisy maps: absolute lam' = NOISE_GAIN * (sigma / tau) ** 1.5, sigma the maps' noise
# (per component), tau the rms umbrella Laplacian of the body; fitted to the best lam of a grid
# (quarter decades) over Gaussian noise of 0.5-20 mm at 128, 256 and 512 on the synthetic body
NOISE_GAIN = 4.2
# Without a rest mesh: the body's rms umbrella Laplacian per unit of probed edge length
# (TriangleProbe), as measured on the synthetic body: 0.17-0.25 at 256, 0.20-0.28 at 512
NOMINAL_LAPLACIAN_PER_EDGE = 0.2


def _per_vertex_mean(values_vt: np.ndarray, vt_to_v: np.ndarray, num_vertices: int):
    """(N, T, C) UV-vertex values -> (N, V, C) means over each vertex's UV vertices."""
    counts = np.bincount(vt_to_v, minlength=num_vertices).astype(values_vt.dtype)
    out = np.zeros((values_vt.shape[0], num_vertices, values_vt.shape[2]), values_vt.dtype)
    np.add.at(out, (slice(None), vt_to_v), values_vt)
    return out / np.maximum(counts, 1)[None, :, None]


def resample_bilinear(maps: np.ndarray, texcoords: np.ndarray, vt_to_v: np.ndarray,
                      num_vertices: int) -> np.ndarray:
    """maps (N, S, S, C) -> (N, V, C) by bilinear sampling at the texcoords."""
    n, h, w, _ = maps.shape
    rc = uv_to_pixel(texcoords, (h, w))
    r0 = np.clip(np.floor(rc[:, 0]).astype(np.int64), 0, h - 2)
    c0 = np.clip(np.floor(rc[:, 1]).astype(np.int64), 0, w - 2)
    fr = np.clip(rc[:, 0] - r0, 0, 1)[None, :, None]
    fc = np.clip(rc[:, 1] - c0, 0, 1)[None, :, None]
    m = maps.astype(np.float64)
    top = m[:, r0, c0] * (1 - fc) + m[:, r0, c0 + 1] * fc
    bottom = m[:, r0 + 1, c0] * (1 - fc) + m[:, r0 + 1, c0 + 1] * fc
    return _per_vertex_mean(top * (1 - fr) + bottom * fr, vt_to_v, num_vertices)


def resample_densebody(maps: np.ndarray, mask: np.ndarray, texcoords: np.ndarray,
                       vt_to_v: np.ndarray, num_vertices: int) -> np.ndarray:
    """DenseBody's original resample: mean of the filled pixels in the 3x3 block at each UV vertex."""
    n, h, w, ch = maps.shape
    rc = np.rint(uv_to_pixel(texcoords, (h, w))).astype(np.int64)
    total = np.zeros((n, len(texcoords), ch))
    count = np.zeros(len(texcoords))
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            r = np.clip(rc[:, 0] + dr, 0, h - 1)
            c = np.clip(rc[:, 1] + dc, 0, w - 1)
            ok = mask[r, c]
            total += maps[:, r, c].astype(np.float64) * ok[None, :, None]
            count += ok
    return _per_vertex_mean(total / np.maximum(count, 1)[None, :, None], vt_to_v, num_vertices)


class TriangleProbe:
    """What a map says about its own noise and size, without fitting the mesh.

    Inside one triangle the map of any mesh is affine in the barycentric weights. So for the
    ``per_face`` pixels spread over each of up to ``max_faces`` triangles that have that many
    (5 on small maps), with B (k, 3) their weights:

    - the part of their values that no affine function explains, ``(I - B B^+) m``, is noise
      alone: ``noise`` gives its per-component size, without bias for independent noise;
    - the affine fit ``B^+ m`` gives the triangle's corners, so its edges: ``edge_scale`` gives
      their rms length (less the known bias the noise adds). Local edge lengths barely move
      with the pose (LBS), so the ratio of a map's edge scale to the rest mesh's is the map's
      scale in the rest mesh's units, whatever units, offset or pose the map has.

    ``q`` (R, K) and ``edges`` (3G, K) (rows: the three edges of each triangle, scaled by the
    square root of ``edge_weight``) are scipy CSR over the image pixels ``pixels`` (K,);
    ``faces`` (G,) the triangles used; ``dof`` the noise's degrees of freedom; ``edge_bias``
    the sum of squares of ``edges``, the noise variance's share in the squared fitted edges.
    """

    def __init__(self, lookup: Lookup, max_faces: int = 800, per_face: int = 6):
        import scipy.sparse as sp
        order = np.argsort(lookup.face, kind="stable")
        faces, start, count = np.unique(lookup.face[order], return_index=True,
                                        return_counts=True)
        k = per_face if np.sum(count >= per_face) >= max_faces // 10 else 5   # small maps: 5
        pick = np.flatnonzero(count >= k)
        self.faces = np.zeros(0, np.int64)
        self.q = None
        self.pixels, self.dof = np.zeros(0, np.int64), 0
        if not len(pick):
            return
        pick = pick[np.unique(np.linspace(0, len(pick) - 1, min(max_faces, len(pick))).astype(int))]
        spread = np.rint(np.linspace(0, 1, k)[None] * (count[pick, None] - 1)).astype(np.int64)
        idx = order[start[pick, None] + spread]                                 # (G, k) pixels
        b = lookup.bary[idx].astype(np.float64)                                  # (G, k, 3)
        pinv = np.linalg.pinv(b)                                                 # (G, 3, k)
        proj = np.eye(k) - b @ pinv                                              # (G, k, k)
        self.dof = int(np.sum(k - np.linalg.matrix_rank(b)))
        used, compact = np.unique(idx, return_inverse=True)
        compact = compact.reshape(idx.shape)
        rows = np.repeat(np.arange(idx.size).reshape(idx.shape), k, axis=1).ravel()
        cols = np.repeat(compact[:, None, :], k, axis=1).ravel()
        self.q = sp.csr_matrix((proj.ravel(), (rows, cols)), shape=(idx.size, len(used)))
        # Edges 1-0, 2-0, 2-1 of the fitted corners. Corners extrapolated from a few pixels
        # amplify noise by b (the sum of squares of a triangle's edge operators): each
        # triangle is weighted by 1 / b (inverse variance), those that amplify most (the worst
        # quarter, or a rank-deficient B) left out.
        diff = np.array([[-1.0, 1, 0], [-1, 0, 1], [0, -1, 1]])
        edge_ops = np.einsum("ec,gck->gek", diff, pinv)                         # (G, 3, k)
        gain = np.sum(edge_ops ** 2, axis=(1, 2))                                # (G,)
        full = np.linalg.matrix_rank(b) == 3
        keep = full & (gain <= np.quantile(gain[full], 0.75)) if full.any() else full
        self.edge_weight = np.where(keep, 1.0 / np.where(keep, gain, 1.0), 0.0)   # (G,)
        edge_ops = edge_ops * np.sqrt(self.edge_weight)[:, None, None]
        rows = np.repeat(np.arange(3 * len(idx)), k)
        cols = np.repeat(compact, 3, axis=0).ravel()
        self.edges = sp.csr_matrix((edge_ops.ravel(), (rows, cols)),
                                   shape=(3 * len(idx), len(used)))
        self.edge_bias = float(np.sum(edge_ops ** 2))
        self.faces = faces[pick]
        self.pixels = lookup.pixel[used]

    def noise(self, values, n, ch):
        """Per-component noise (N,) of values (K, N*C) at ``pixels``."""
        if self.q is None:
            return np.zeros(n)
        r = self.q @ values
        return np.sqrt(np.einsum("rc,rc->c", r, r).reshape(n, ch).sum(axis=1) / (self.dof * ch))

    def edge_scale(self, values, n, ch, noise):
        """Weighted rms edge length (N,) of the probed triangles in values (K, N*C), the noise
        (N,) taken out of it."""
        if self.q is None or not self.edge_weight.any():
            return np.ones(n)
        e = self.edges @ values
        sq = np.einsum("rc,rc->c", e, e).reshape(n, ch).sum(axis=1)
        sq = sq - ch * np.asarray(noise) ** 2 * self.edge_bias
        sq = np.maximum(sq, 1e-3 * np.abs(sq).max(initial=0) + 1e-300)
        return np.sqrt(sq / (3 * self.edge_weight.sum()))

    def rest_edge_scale(self, faces, rest):
        """The same weighted rms edge length of the rest mesh (V, 3)."""
        if self.q is None or not self.edge_weight.any():
            return 1.0
        corners = rest[np.asarray(faces)[self.faces]]                             # (G, 3, 3)
        sq = np.sum((corners[:, [1, 2, 2]] - corners[:, [0, 0, 1]]) ** 2, axis=(1, 2))
        return float(np.sqrt(np.sum(self.edge_weight * sq) / (3 * self.edge_weight.sum())))


def _rms(vectors):
    return float(np.sqrt(np.mean(np.sum(vectors * vectors, axis=-1))))


def lam_for_noise(noise, laplacian_scale, resampler) -> np.ndarray:
    """The relative lam (N,) for maps of per-component noise ``noise`` (N,) whose body has the
    rms umbrella Laplacian ``laplacian_scale`` (N,), both in the maps' units (see
    :meth:`LeastSquaresResampler.noise_and_laplacian_scale`), for the size and mesh of
    ``resampler``: ``EXACT_LAM`` when the noise is negligible, else on a grid of quarter decades
    up to 100 (a few factorisations serve all maps). Only the ratio of the two enters, so the
    units of the maps do not."""
    lam = NOISE_GAIN * (np.asarray(noise) / np.asarray(laplacian_scale)) ** 1.5
    lam /= resampler.data_scale
    grid = 10.0 ** (np.round(4 * np.log10(np.maximum(lam, 1e-30))) / 4)
    return np.where(lam < 3 * EXACT_LAM, EXACT_LAM, np.minimum(grid, 100.0))


def umbrella_laplacian(faces: np.ndarray, num_vertices: int):
    """(V, V) scipy CSR: x_i minus the mean of its edge neighbours."""
    import scipy.sparse as sp
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    edges = np.unique(np.sort(edges, axis=1), axis=0)
    i, j = np.concatenate([edges[:, 0], edges[:, 1]]), np.concatenate([edges[:, 1], edges[:, 0]])
    adj = sp.csr_matrix((np.ones(len(i)), (i, j)), shape=(num_vertices, num_vertices))
    degree = np.asarray(adj.sum(1)).ravel()
    inv = sp.diags(1.0 / np.maximum(degree, 1))
    return (sp.identity(num_vertices, format="csr") - inv @ adj).tocsr()


def spd_solver(matrix):
    """A solve function for a sparse symmetric positive definite matrix, factorised once.

    CHOLMOD (scikit-sparse) when it is installed: its supernodal solves ran about twice as fast
    as SuperLU's here (with METIS' nested dissection, when CHOLMOD has it, 15% faster than with
    AMD); otherwise scipy's SuperLU in symmetric mode. ``solve(rhs (n, k))``.
    """
    try:
        from sksparse.cholmod import cholesky
    except ImportError:
        from scipy.sparse.linalg import splu
        lu = splu(matrix.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                  options={"SymmetricMode": True})
        return lambda rhs: lu.solve(np.asfortranarray(rhs))
    try:
        factor = cholesky(matrix.tocsc(), mode="supernodal", ordering_method="nesdis")
    except Exception:  # a CHOLMOD built without METIS
        factor = cholesky(matrix.tocsc(), mode="supernodal")
    return lambda rhs: factor(np.asfortranarray(rhs))


def _inverse_transpose(m):
    """m (3, 3, ...) -> (inverse transpose (3, 3, ...), determinant (...)), by cofactors.

    Components lead, so each is one contiguous array: elementwise work on many small matrices
    at once (``np.linalg`` loops over them one by one).
    """
    (a, b, c), (d, e, f), (g, h, i) = m
    cof = np.empty(m.shape, m.dtype)
    np.subtract(e * i, f * h, out=cof[0, 0])
    np.subtract(f * g, d * i, out=cof[0, 1])
    np.subtract(d * h, e * g, out=cof[0, 2])
    np.subtract(c * h, b * i, out=cof[1, 0])
    np.subtract(a * i, c * g, out=cof[1, 1])
    np.subtract(b * g, a * h, out=cof[1, 2])
    np.subtract(b * f, c * e, out=cof[2, 0])
    np.subtract(c * d, a * f, out=cof[2, 1])
    np.subtract(a * e, b * d, out=cof[2, 2])
    det = a * cof[0, 0] + b * cof[0, 1] + c * cof[0, 2]
    cof /= np.where(np.abs(det) < 1e-300, 1e-300, det)
    return cof, det


def closest_rotation(m, iterations: int = 6):
    """m (3, 3, ...) -> (the rotation nearest each m (3, 3, ...), which converged (...)).

    Newton's polar iteration with determinant scaling (Higham); converged means orthogonal to
    1e-6 with a positive determinant (a reflection or a rank-deficient m does not converge).
    Works through the matrices in blocks that keep the iteration's temporaries in the cache
    (3x faster than all at once for 100 k matrices here).
    """
    flat = m.reshape(3, 3, -1)
    rot = np.empty(flat.shape)
    good = np.empty(flat.shape[2], bool)
    block = 8192
    for b in range(0, flat.shape[2], block):
        r = np.ascontiguousarray(flat[:, :, b:b + block])  # broadcasting leaves odd strides
        for _ in range(iterations):
            inv_t, det = _inverse_transpose(r)
            size = np.abs(det)
            gamma = np.where(size > 1e-300, np.maximum(size, 1e-300) ** (-1.0 / 3.0), 1.0)
            r = 0.5 * (gamma * r + inv_t / gamma)
        inv_t, det = _inverse_transpose(r)
        rot[:, :, b:b + block] = r
        good[b:b + block] = (det > 0) & (np.abs(inv_t - r).max(axis=(0, 1)) < 1e-6)
    return rot.reshape(m.shape), good.reshape(m.shape[2:])


class LeastSquaresResampler:
    """Least squares over the pixels, ``(R^T R + lam' L^T L) X = R^T M``, for one lookup.

    ``lam`` is relative: ``lam' = lam * mean(diag(R^T R))``. A tiny one (``EXACT_LAM``) only
    decides the vertices the pixels leave undetermined (``self.determined`` tells which are
    determined; ``self.unseen`` marks parts no pixel sees, pinned at the origin); a larger one
    also smooths noise away (:func:`lam_for_noise`). With ``rest_vertices`` (V, 3) (any
    units), each refinement round then moves the undetermined vertices U (all of them when lam
    is large, as for 8-bit maps) by ``A_UU dX = lam' L_U^T (delta - L X)``: a step that takes
    the Laplacian of the estimate towards ``delta``, the rest mesh's Laplacian coordinates
    turned and scaled like their cluster of the current estimate (as-rigid-as-possible style).
    So vertices without data take the local shape of the rest mesh instead of being flattened.
    All factorisations are made once and reused for every map and round. ``threads``: how many
    threads compute R^T M (default: the cores, at most 4); the solves run on one.
    """

    # Rotations are estimated per cluster of active vertices: one cell of a grid with this many
    # cells along the rest mesh's longest side (7 cm for a body; e.g. a hand). Measured at 128,
    # 256 and 512 on float, 16- and 8-bit maps: 25 beat 50 (noisier rotations) everywhere and
    # took a third of the time on 8-bit maps; 15 began to lose at 512.
    cluster_cells = 25

    def __init__(self, lookup: Lookup, faces: np.ndarray, num_vertices: int,
                 lam: float = EXACT_LAM, rest_vertices=None, threads: int = None):
        import os
        import scipy.sparse as sp
        self.threads = min(4, os.cpu_count() or 1) if threads is None else max(1, int(threads))
        self.rows, self.pixels = pixel_rows(lookup, faces, num_vertices)
        normal = (self.rows.T @ self.rows).tocsc()
        self.lap = umbrella_laplacian(faces, num_vertices)
        self.data_scale = float(normal.diagonal().mean())
        self.lam = lam * self.data_scale
        reg = (self.lap.T @ self.lap).tocsc()
        # A part of the mesh that no pixel sees has no position in the map at all: pin it (at
        # the origin) so that the system stays positive definite; ``unseen`` marks it.
        from scipy.sparse.csgraph import connected_components
        _, part = connected_components(self.lap, directed=False)
        self.unseen = ~np.isin(part, np.unique(part[normal.diagonal() > 0]))
        pin = sp.diags(self.unseen * (1e-6 * self.data_scale))
        self.rows_t = self.rows.tocsr().T   # CSC: the product walks the pixel rows in order
        self.lap_t = self.lap.T.tocsr()
        self.num_vertices = num_vertices
        self.faces = np.asarray(faces)
        # Determined vertices do not move when the regulariser's target moves (measured with a
        # tiny weight, so that it is a property of the pixels, not of lam).
        probe_lam = EXACT_LAM * self.data_scale
        probe = np.random.default_rng(0).normal(size=(num_vertices, 3))
        moved = spd_solver(normal + probe_lam * reg + pin)(probe_lam * (reg @ probe))
        self.determined = np.linalg.norm(moved, axis=1) < 1e-4 * np.sqrt(3)
        # With a small lam the regulariser only decides what the pixels leave free; rows of L
        # that touch no undetermined vertex add a constant to the energy on those freedoms, so
        # dropping them leaves the minimiser as it is (up to O(lam)) and the factor a quarter
        # sparser. From 1e-3 on (noisy maps: 8-bit, predictions) it smooths every vertex: all
        # rows stay, and every vertex is refined. (16-bit maps measure about 3e-5 and lose
        # nothing on the sparse path.)
        self.smooths_all = self.lam > 1e-3 * self.data_scale
        if not self.smooths_all:
            free = (~self.determined).astype(np.float64)
            near = self.lap[np.flatnonzero(abs(self.lap) @ free > 0)]
            reg = (near.T @ near).tocsc()
        system = (normal + self.lam * reg + pin).tocsc()
        self._system = system.tocsr()
        self.solve_system = spd_solver(system)
        self.rest = None
        # the body's rms umbrella Laplacian per unit of probed edge length, for lam_for_noise:
        # of the rest mesh (any units and frame) when there is one
        self.laplacian_per_edge = NOMINAL_LAPLACIAN_PER_EDGE
        self.lookup = lookup
        self._probe = None
        if rest_vertices is not None:
            self._prepare_rest(np.asarray(rest_vertices, np.float64), sp)
            self.laplacian_per_edge = (_rms(self.lap @ self.rest)
                                       / self.probe.rest_edge_scale(self.faces, self.rest))

    def _prepare_rest(self, rest, sp):
        nv, faces = self.num_vertices, self.faces
        edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
        edges = np.unique(np.sort(edges, axis=1), axis=0)
        ei = np.concatenate([edges[:, 0], edges[:, 1]])
        ej = np.concatenate([edges[:, 1], edges[:, 0]])
        # With a tiny lam only the undetermined vertices feel the regulariser; with a large one
        # (noisy 8-bit maps) all do, and all are refined.
        refined = np.ones(nv, bool) if self.smooths_all else ~self.determined
        active = refined.copy()
        active[ei[refined[ej]]] = True
        self.refined = np.flatnonzero(refined)
        self.active = np.flatnonzero(active)
        # clusters (see cluster_cells) move nearly rigidly
        cell = np.ptp(rest, axis=0).max() / self.cluster_cells
        keys = np.floor(rest[self.active] / cell).astype(np.int64)
        _, cluster = np.unique(keys, axis=0, return_inverse=True)
        cluster = cluster.reshape(-1)
        by_cluster = np.argsort(cluster, kind="stable")   # so a cluster's vertices are adjacent
        self.active, cluster = self.active[by_cluster], cluster[by_cluster]
        self.cluster_counts = np.bincount(cluster)
        cluster_of = np.full(nv, -1)
        cluster_of[self.active] = cluster
        keep = active[ei]
        self.edge_i, self.edge_j = ei[keep], ej[keep]
        nc = int(cluster.max()) + 1 if len(cluster) else 0
        self.cluster_edges = sp.csr_matrix(
            (np.ones(len(self.edge_i)), (cluster_of[self.edge_i], np.arange(len(self.edge_i)))),
            shape=(nc, len(self.edge_i)))
        touching = np.flatnonzero(active[faces].any(axis=1))
        self.normal_faces = faces[touching]
        face_cluster = cluster_of[self.normal_faces]
        ok = face_cluster >= 0
        self.cluster_faces = sp.csr_matrix(
            (np.ones(int(ok.sum())), (face_cluster[ok], np.nonzero(ok)[0])),
            shape=(nc, len(touching)))
        rest_edges = rest[self.edge_j] - rest[self.edge_i]                         # (E, 3)
        # cov_c = sum over the cluster's edges of (x_j - x_i) rest_edge^T = sum_v x_v g_cv^T:
        # one sparse (C, V) matrix per component of g.
        ce = cluster_of[self.edge_i]
        self.edge_cov = sp.vstack([
            sp.csr_matrix((np.concatenate([rest_edges[:, k], -rest_edges[:, k]]),
                           (np.concatenate([ce, ce]), np.concatenate([self.edge_j, self.edge_i]))),
                          shape=(nc, nv)) for k in range(3)]).tocsr()             # (3C, V)
        self.rest_normals = self._cluster_normals(rest[:, None])[:, 0]            # (C, 3)
        # two rest tangents per cluster: the current normal is the cross product of their images
        helper = np.where(np.abs(self.rest_normals[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
        t1 = np.cross(self.rest_normals, helper)
        t1 /= np.maximum(np.linalg.norm(t1, axis=1, keepdims=True), 1e-30)
        self.rest_tangents = np.stack([t1, np.cross(self.rest_normals, t1)], axis=1)  # (C, 2, 3)
        self.rest_ring = self.cluster_edges @ np.sum(rest_edges ** 2, axis=1)      # (C,)
        self.delta0 = (self.lap @ rest)[self.active]                               # (A, 3)
        self.rest = rest
        # Refinement rounds only change the right-hand side on active vertices, and only
        # undetermined vertices move: a round solves with the (smaller, sparser) block of those.
        # (A dense inverse of the block was tried: it only wins from about 150 right-hand sides
        # on, and reading its 35 MB made small batches 5x slower.)
        self.solve_uu = (self.solve_system if len(self.refined) == nv else
                         spd_solver(self._system[self.refined][:, self.refined]))
        self.lap_t_ua = self.lap_t[self.refined][:, self.active].tocsr()
        self.lap_act = self.lap[self.active].tocsr()

    def _cluster_normals(self, x):
        """Mean unit normal (C, N, 3) of each cluster's faces; x: (V, N, 3)."""
        f = self.normal_faces
        fn = np.cross(x[f[:, 1]] - x[f[:, 0]], x[f[:, 2]] - x[f[:, 0]])         # (F, N, 3)
        cn = (self.cluster_faces @ fn.reshape(len(f), -1)).reshape(-1, x.shape[1], 3)
        return cn / np.maximum(np.linalg.norm(cn, axis=2, keepdims=True), 1e-30)

    def _rest_delta_now(self, x):
        """Rest Laplacian coordinates of the active vertices, turned and scaled like their
        clusters in x (V, N, 3). Returns (A, N, 3) and which clusters had a rotation (A, N).

        Per cluster: the rotation closest to the covariance of current vs rest edges (plus the
        mean normals, so that it has full rank); the scale from the edges.
        """
        n = x.shape[1]
        # (3C, V) @ (V, N*3) -> [rest component k, cluster, map, current component i]; the
        # 3x3 components lead from here on (contiguous (C, N) arrays, see _inverse_transpose)
        ring = (self.edge_cov @ x.reshape(len(x), -1)).reshape(3, -1, n, 3)
        ring = np.ascontiguousarray(ring.transpose(3, 0, 1, 2))                  # (3, 3, C, N)
        weight = np.sqrt(np.sum(ring * ring, axis=(0, 1)))                        # (C, N)
        # ring ~ s R on the rest tangent plane, so R n0 ~ (ring t1) x (ring t2)
        t1, t2 = self.rest_tangents[:, 0].T[:, :, None], self.rest_tangents[:, 1].T[:, :, None]
        normal_now = np.cross(np.sum(ring * t1, axis=1), np.sum(ring * t2, axis=1), axis=0)
        normal_now /= np.maximum(np.sqrt(np.sum(normal_now ** 2, axis=0)), 1e-30)
        rest_n = self.rest_normals.T[:, :, None]                                  # (3, C, 1)
        cov = ring + weight * (normal_now[:, None] * rest_n[None])
        rot, good = closest_rotation(cov / np.maximum(weight, 1e-30))
        scale = np.sum(rot * ring, axis=(0, 1)) / np.maximum(self.rest_ring, 1e-30)[:, None]
        turned = rot * np.where(good, scale, 0.0)                                # (3, 3, C, N)
        per_vertex = np.repeat(turned, self.cluster_counts, axis=2)               # (3, 3, A, N)
        delta0 = self.delta0.T[:, :, None]                                        # (3, A, 1)
        out = np.stack([np.sum(per_vertex[i] * delta0, axis=0) for i in range(3)], axis=2)
        return out, np.repeat(good, self.cluster_counts, axis=0)

    @staticmethod
    def _values_at(maps, pixels):
        """(values, rows): ``values[rows]`` is (K, N*C), the maps' values at the image pixels
        ``pixels`` (K,), without a copy of the batch when the maps are ``position_map``'s
        pixel-major view."""
        n, s, _, ch = maps.shape
        pixel_major = maps.transpose(1, 2, 0, 3)
        if pixel_major.flags.c_contiguous:
            return pixel_major.reshape(s * s, n * ch), pixels
        flat = np.take(maps.reshape(n, s * s, ch), pixels, axis=1)
        return flat.transpose(1, 0, 2).reshape(len(pixels), n * ch), slice(None)

    def _in_chunks(self, work, columns, step):
        """work(column slice) for slices of ``step`` columns, on up to ``threads`` threads:
        NumPy's gathers and casts and scipy's sparse products release the GIL (1.8x on 2
        cores here)."""
        chunks = [slice(c, c + step) for c in range(0, columns, step)]
        if self.threads > 1 and len(chunks) > 1:
            from concurrent.futures import ThreadPoolExecutor
            # a pool per call: nothing to go stale in a forked data-loader worker
            with ThreadPoolExecutor(min(self.threads, len(chunks))) as pool:
                list(pool.map(work, chunks))
        else:
            for cols in chunks:
                work(cols)

    def _right_hand_sides(self, maps):
        """R^T M: maps (N, S, S, C) -> (V, N*C) float64, Fortran order (what the solvers take).

        In chunks of 8 maps, so that the pixel rows, their float64 copy and the product stay in
        the cache (a third faster than one pass over the batch here).
        """
        flat, rows = self._values_at(maps, self.pixels)
        out = np.empty((self.num_vertices, flat.shape[1]), order="F")

        def chunk(cols):
            out[:, cols] = self.rows_t @ flat[rows, cols].astype(np.float64)

        self._in_chunks(chunk, flat.shape[1], 8 * maps.shape[3])
        return out

    @property
    def probe(self) -> TriangleProbe:
        if self._probe is None:
            self._probe = TriangleProbe(self.lookup)
        return self._probe

    def noise(self, maps) -> np.ndarray:
        """The maps' noise (N,), per component, in their units (see :class:`TriangleProbe`)."""
        return self.noise_and_laplacian_scale(maps)[0]

    def noise_and_laplacian_scale(self, maps):
        """Per map, (noise (N,), the body's rms umbrella Laplacian (N,)), both in the maps'
        units: the Laplacian is the rest mesh's, scaled by the map's probed edge lengths over
        the rest mesh's, so maps in metres, millimetres or image pixels, posed any way, get the
        same ratio of the two."""
        probe = self.probe
        n, ch = maps.shape[0], maps.shape[3]
        values, rows = self._values_at(maps, probe.pixels)
        values = values[rows].astype(np.float64)
        noise = probe.noise(values, n, ch)
        return noise, self.laplacian_per_edge * probe.edge_scale(values, n, ch, noise)

    def solve(self, maps) -> np.ndarray:
        """The least-squares vertices (V, N, C) of maps (N, S, S, C), before any refinement."""
        n, s, _, ch = maps.shape
        x = np.ascontiguousarray(self.solve_system(self._right_hand_sides(maps)))
        return x.reshape(self.num_vertices, n, ch)

    def refine(self, x, iterations: int = 1) -> np.ndarray:
        """Refinement rounds on x (V, N, C) from :meth:`solve`, in place; returns x."""
        n, ch = x.shape[1:]
        if self.rest is None or ch != 3 or not len(self.refined):
            return x
        act, und = self.active, self.refined
        for _ in range(iterations):
            current = (self.lap_act @ x.reshape(self.num_vertices, -1)).reshape(-1, n, ch)
            turned, good = self._rest_delta_now(x)
            change = np.where(good[..., None], turned - current, 0.0)            # (A, N, 3)
            rhs = self.lap_t_ua @ change.reshape(len(act), -1)
            x[und] += self.solve_uu(self.lam * rhs).reshape(len(und), n, ch)
        return x

    def __call__(self, maps: np.ndarray, iterations: int = 1) -> np.ndarray:
        """maps (N, S, S, C) -> (N, V, C) float64: :meth:`solve`, then :meth:`refine`."""
        return self.refine(self.solve(maps), iterations).transpose(1, 0, 2)


# ---- a template's lsq resamplers --------------------------------------------------------------
def least_squares(template, size: int, lam: float = EXACT_LAM) -> LeastSquaresResampler:
    """The :class:`LeastSquaresResampler` of ``template``'s lookup of ``size`` and relative
    ``lam``, with the template's rest mesh: factorised on first use, then kept in
    ``template.cache`` (``template.derived``) for as long as that lookup is the template's.

    ``least_squares(t, size).determined`` says which vertices the pixels determine."""
    return template.derived(
        ("lsq", int(size), float(lam)), size,
        lambda: LeastSquaresResampler(template.lookup(size), template.faces,
                                      template.num_vertices, lam, template.rest_vertices))


def resample_lsq(template, maps: np.ndarray, size: int, lam: float = None,
                 iterations: int = 1) -> np.ndarray:
    """lsq vertices (N, V, C) float64 of metric maps (N, S, S, C) of ``template``'s lookup of
    ``size``. ``lam`` None: each map's lam from its measured noise (:func:`lam_for_noise`; maps
    alike share one solve of the batch, else one solve per lam); otherwise that relative lam
    for all. ``iterations``: refinement rounds (see :class:`LeastSquaresResampler`)."""
    if lam is not None:
        return least_squares(template, size, lam)(maps, iterations)
    exact = least_squares(template, size, EXACT_LAM)
    lams = lam_for_noise(*exact.noise_and_laplacian_scale(maps), exact)
    level = np.log10(lams)
    if lams.min() > EXACT_LAM and np.ptp(level) <= 0.5:
        # maps alike (two neighbouring levels of the grid): one lam, one solve of the batch
        lams[:] = 10.0 ** (np.round(4 * np.median(level)) / 4)
    if np.all(lams == lams[0]):
        return least_squares(template, size, float(lams[0]))(maps, iterations)
    out = np.empty((len(maps), template.num_vertices, maps.shape[3]))
    for value in np.unique(lams):
        pick = np.flatnonzero(lams == value)
        out[pick] = least_squares(template, size, float(value))(maps[pick], iterations)
    return out
