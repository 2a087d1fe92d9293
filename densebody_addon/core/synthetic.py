"""A synthetic SMPL-like body, written in the official SMPL file layouts.

The real SMPL model is licensed, so tests and the demo use this body instead. It is built to
exercise everything the real one does:

- SMPL's frame (y up, x to the body's left, z forward, metres, about 1.7 m, pelvis at the
  origin), the 24 SMPL joints with SMPL's kinematic tree;
- a mesh of SMPL's size (``resolution=1``: about 6,950 vertices, 13,800 triangles) made of
  closed generalised cylinders (torso, head, limbs, feet, hands, ten fingers), stored as
  polygons that are mostly quads with triangle fans closing each part, plus the triangle list
  ``f`` that splits each quad along a randomly chosen diagonal (rows shuffled, corners rotated);
- vertices in a shuffled order (a vertex order is not a part order, as in SMPL);
- a UV atlas of 64 charts (front/back torso, face/back of head, one per limb, palm/back per
  hand, one per finger, a disk per cap) packed tightly with uniform texel density, so hands,
  fingers, feet and caps get tiny triangles, as in a real layout;
- smooth LBS weights, 10 human shape directions, 207 small smooth pose correctives, a sparse
  ``J_regressor`` and a 19-row cocoplus regressor whose first 14 rows are the LSP joints.

:func:`make_body` is deterministic for a seed. :func:`write_basic_model_pkl`,
:func:`write_hmr_pkl` and :func:`write_smplx_npz` write it as the real files are written.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import pickles
from .smpl import SMPL_PARENTS, SMPLModel
from .uvmap import distinct_corners

__all__ = ["SyntheticBody", "make_body", "write_basic_model_pkl", "write_hmr_pkl",
           "write_smplx_npz"]

_L, _R = 1.0, -1.0


@dataclass
class _Tube:
    """A closed generalised cylinder: rings through control points, capped at both ends."""

    name: str
    controls: list            # [(point (3,), a, b), ...]: a along the frame normal, b binormal
    rings: int                # total rings, at least len(controls)
    segments: int             # vertices per ring (multiple of 4)
    hint: tuple               # direction the frame normal points to (theta = 0)
    cuts: tuple               # ring columns where the lateral surface is cut into charts
    joints: tuple             # LBS joints this part may be weighted to
    ring_joints: dict = field(default_factory=dict)   # joint -> control index it sits on
    domes: tuple = (0.3, 0.3)  # cap pole offset along the axis, in units of the end radius
    texel: float = 1.0         # relative UV scale (real layouts shrink hands and feet)


FEET, HANDS, FINGERS = 0.6, 0.5, 0.35


def _skeleton():
    """Control data of all parts; ring centres at controls are the joints."""
    tubes = [_Tube(
        "torso",
        [((0, -0.13, 0.0), 0.090, 0.140), ((0, 0.0, 0.0), 0.110, 0.170),
         ((0, 0.10, -0.01), 0.100, 0.150), ((0, 0.23, 0.0), 0.110, 0.160),
         ((0, 0.29, 0.01), 0.120, 0.170), ((0, 0.41, -0.005), 0.110, 0.180),
         ((0, 0.50, -0.01), 0.070, 0.120), ((0, 0.53, -0.01), 0.050, 0.070)],
        28, 32, (0, 0, 1), (8, 24), (0, 1, 2, 3, 6, 9, 13, 14, 16, 17, 12),
        {0: 1, 3: 2, 6: 3, 9: 4})]
    tubes.append(_Tube(
        "head",
        [((0, 0.44, -0.01), 0.060, 0.060), ((0, 0.50, -0.01), 0.055, 0.055),
         ((0, 0.55, 0.0), 0.060, 0.060), ((0, 0.58, 0.03), 0.090, 0.082),
         ((0, 0.63, 0.02), 0.100, 0.090), ((0, 0.68, 0.015), 0.102, 0.092),
         ((0, 0.73, 0.01), 0.088, 0.080), ((0, 0.765, 0.005), 0.050, 0.046),
         ((0, 0.78, 0.0), 0.012, 0.011)],
        30, 40, (0, 0, 1), (10, 30), (9, 12, 15), {12: 1, 15: 3}, domes=(0.3, 0.6)))
    for s, side in ((_L, "L"), (_R, "R")):
        hip, knee, ankle, foot = (1, 4, 7, 10) if s > 0 else (2, 5, 8, 11)
        collar, shoulder, elbow, wrist, hand = (13, 16, 18, 20, 22) if s > 0 else \
            (14, 17, 19, 21, 23)
        tubes.append(_Tube(
            f"{side}_leg",
            [((s * 0.09, 0.03, 0.0), 0.085, 0.085), ((s * 0.09, -0.08, 0.0), 0.085, 0.085),
             ((s * 0.095, -0.28, 0.0), 0.070, 0.068), ((s * 0.10, -0.47, 0.005), 0.050, 0.048),
             ((s * 0.105, -0.62, -0.01), 0.056, 0.052), ((s * 0.11, -0.87, -0.03), 0.035, 0.034),
             ((s * 0.11, -0.90, -0.03), 0.030, 0.030)],
            28, 16, (0, 0, 1), (8,), (0, hip, knee, ankle), {hip: 1, knee: 3, ankle: 5}))
        tubes.append(_Tube(
            f"{side}_foot",
            [((s * 0.11, -0.93, -0.075), 0.030, 0.035), ((s * 0.11, -0.92, -0.02), 0.040, 0.042),
             ((s * 0.12, -0.94, 0.10), 0.025, 0.046), ((s * 0.125, -0.945, 0.16), 0.014, 0.034)],
            18, 24, (0, 1, 0), (18,), (ankle, foot), {foot: 2}, domes=(0.4, 0.5), texel=FEET))
        tubes.append(_Tube(
            f"{side}_arm",
            [((s * 0.04, 0.42, -0.005), 0.050, 0.050), ((s * 0.07, 0.41, -0.005), 0.055, 0.055),
             ((s * 0.18, 0.44, -0.01), 0.055, 0.055), ((s * 0.31, 0.435, -0.015), 0.045, 0.047),
             ((s * 0.44, 0.43, -0.02), 0.038, 0.040), ((s * 0.55, 0.43, -0.015), 0.036, 0.038),
             ((s * 0.69, 0.43, -0.01), 0.025, 0.028), ((s * 0.70, 0.43, -0.01), 0.024, 0.027)],
            22, 16, (0, 1, 0), (12,), (9, collar, shoulder, elbow, wrist),
            {collar: 1, shoulder: 2, elbow: 4, wrist: 6}))
        tubes.append(_Tube(
            f"{side}_hand",
            [((s * 0.685, 0.43, -0.01), 0.018, 0.030), ((s * 0.77, 0.43, -0.01), 0.016, 0.045),
             ((s * 0.80, 0.43, -0.01), 0.014, 0.044)],
            14, 24, (0, 1, 0), (6, 18), (wrist, hand), {hand: 1}, texel=HANDS))
        for k, dz in enumerate((-0.043, -0.021, 0.001, 0.023)):
            length = (0.075, 0.085, 0.08, 0.065)[k]
            tubes.append(_Tube(
                f"{side}_finger{k}",
                [((s * 0.79, 0.43, dz), 0.0085, 0.0095),
                 ((s * (0.79 + length / 2), 0.429, dz), 0.008, 0.0085),
                 ((s * (0.79 + length), 0.428, dz), 0.0065, 0.007)],
                12, 12, (0, 1, 0), (9,), (hand,), {}, domes=(0.3, 0.8), texel=FINGERS))
        tubes.append(_Tube(
            f"{side}_thumb",
            [((s * 0.72, 0.425, 0.02), 0.011, 0.012), ((s * 0.75, 0.422, 0.045), 0.0095, 0.010),
             ((s * 0.775, 0.42, 0.07), 0.008, 0.0085)],
            12, 12, (0, 1, 0), (9,), (wrist, hand), {}, domes=(0.3, 0.8), texel=FINGERS))
    return tubes


# Bone segments used for LBS weights: joint -> (start, end) in rest positions.
def _bones(joints):
    ends = {10: joints[10] + (0, 0, 0.06), 11: joints[11] + (0, 0, 0.06),
            15: joints[15] + (0, 0.18, 0), 22: joints[22] + (0.08, 0, 0),
            23: joints[23] + (-0.08, 0, 0), 0: joints[0] + (0, -0.10, 0)}
    bones = {}
    for j in range(24):
        children = [c for c in range(24) if SMPL_PARENTS[c] == j]
        if j in ends:
            end = ends[j]
        elif j == 9:
            end = joints[12]
        else:
            end = np.mean([joints[c] for c in children], axis=0)
        bones[j] = (joints[j], end)
    return bones


def _segment_distance(points, a, b):
    ab = b - a
    t = np.clip(((points - a) @ ab) / max(ab @ ab, 1e-12), 0.0, 1.0)
    return np.linalg.norm(points - (a + t[:, None] * ab), axis=1)


def _frames(centers, hint):
    tangent = np.gradient(centers, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    hint = np.asarray(hint, float)
    normal = hint - (tangent @ hint)[:, None] * tangent
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    return tangent, normal, np.cross(tangent, normal)


def _ring_params(tube):
    """Ring centres and radii; each control is a ring, the rest spread by length."""
    pts = np.array([c[0] for c in tube.controls], float)
    rad = np.array([(c[1], c[2]) for c in tube.controls], float)
    seg_len = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    spare = tube.rings - len(pts)
    share = seg_len / seg_len.sum() * spare
    extra = np.floor(share).astype(int)
    extra[np.argsort(share - extra)[::-1][:spare - extra.sum()]] += 1
    centers, radii, control_ring = [pts[:1]], [rad[:1]], [0]
    for k in range(len(seg_len)):
        t = np.arange(1, extra[k] + 2)[:, None] / (extra[k] + 1)
        centers.append(pts[k] + t * (pts[k + 1] - pts[k]))
        radii.append(rad[k] + t * (rad[k + 1] - rad[k]))
        control_ring.append(control_ring[-1] + extra[k] + 1)
    return np.concatenate(centers), np.concatenate(radii), control_ring


@dataclass
class _Part:
    vertices: np.ndarray      # (n, 3)
    axis: np.ndarray          # (n, 3) ring centre of each vertex
    polygons: list            # [array of vertex ids (local)]
    corner_uv: list           # [array (k, 2) chart-local, metres]
    poly_chart: list          # chart id (local) per polygon
    chart_names: list
    ring_vertices: dict       # joint -> local vertex ids of its ring
    pole_ids: tuple           # (start pole, end pole) local ids


def _build_part(tube: _Tube) -> _Part:
    centers, radii, control_ring = _ring_params(tube)
    tangent, normal, binormal = _frames(centers, tube.hint)
    nr, ns = len(centers), tube.segments
    theta = 2 * np.pi * np.arange(ns) / ns
    ring = (centers[:, None] + radii[:, 0, None, None] * np.cos(theta)[None, :, None]
            * normal[:, None] + radii[:, 1, None, None] * np.sin(theta)[None, :, None]
            * binormal[:, None])
    end_r = radii.min(axis=1)
    poles = np.array([centers[0] - tube.domes[0] * end_r[0] * tangent[0],
                      centers[-1] + tube.domes[1] * end_r[-1] * tangent[-1]])
    verts = np.concatenate([ring.reshape(-1, 3), poles])
    axis = np.concatenate([np.repeat(centers, ns, axis=0), poles])
    vid = np.arange(nr * ns).reshape(nr, ns)
    start_pole, end_pole = nr * ns, nr * ns + 1

    # Lateral charts: columns cut..next cut (inclusive), u around at the mean perimeter.
    perim = np.pi * (radii[:, 0] + radii[:, 1])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(centers, axis=0), axis=1))])
    cuts = sorted(tube.cuts)
    polygons, corner_uv, poly_chart, names = [], [], [], []
    for c, start in enumerate(cuts):
        stop = cuts[(c + 1) % len(cuts)] + (ns if c + 1 == len(cuts) else 0)
        width = perim.mean() / ns
        names.append(f"{tube.name}_side{c}" if len(cuts) > 1 else tube.name)
        for i in range(nr - 1):
            for col in range(start, stop):
                j0, j1 = col % ns, (col + 1) % ns
                polygons.append(np.array([vid[i, j0], vid[i, j1], vid[i + 1, j1], vid[i + 1, j0]]))
                u0, u1 = (col - start) * width, (col + 1 - start) * width
                corner_uv.append(np.array([[u0, arc[i]], [u1, arc[i]], [u1, arc[i + 1]],
                                           [u0, arc[i + 1]]]))
                poly_chart.append(c)
    # Caps: a disk chart each, the ring's own ellipse.
    for end, (ri, pole) in enumerate(((0, start_pole), (nr - 1, end_pole))):
        chart = len(names)
        names.append(f"{tube.name}_cap{end}")
        disk = np.stack([radii[ri, 0] * np.cos(theta), radii[ri, 1] * np.sin(theta)], axis=1)
        for j in range(ns):
            j1 = (j + 1) % ns
            tri = [pole, vid[ri, j1], vid[ri, j]] if end == 0 else [pole, vid[ri, j], vid[ri, j1]]
            uv = [(0.0, 0.0), disk[j1], disk[j]] if end == 0 else [(0.0, 0.0), disk[j], disk[j1]]
            polygons.append(np.array(tri))
            corner_uv.append(np.array(uv, float))
            poly_chart.append(chart)
    ring_vertices = {j: vid[control_ring[k]] for j, k in tube.ring_joints.items()}
    return _Part(verts, axis, polygons, corner_uv, poly_chart, names, ring_vertices,
                 (start_pole, end_pole))


def _signed_volume(verts, polygons):
    vol = 0.0
    for poly in polygons:
        p = verts[poly]
        for k in range(1, len(poly) - 1):
            vol += np.dot(p[0], np.cross(p[k], p[k + 1]))
    return vol / 6.0


def _signed_area(uv):
    x, y = uv[:, 0], uv[:, 1]
    return 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)


def _shelf_pack(sizes, gap):
    """Place rectangles (w, h) in rows; returns offsets and the total height for width 1."""
    order = np.argsort(-sizes[:, 1], kind="stable")
    offsets = np.zeros_like(sizes)
    x = y = row_h = 0.0
    for k in order:
        w, h = sizes[k]
        if x > 0 and x + w + 2 * gap > 1.0:
            y += row_h + gap
            x = row_h = 0.0
        offsets[k] = (x + gap, y + gap)
        x += w + gap
        row_h = max(row_h, h)
    return offsets, y + row_h + 2 * gap


def _pack_charts(chart_uv, gap):
    """Scale all charts alike and pack them into [0, 1]^2; tall charts stand upright."""
    sizes, mins, rotate = [], [], []
    for uv in chart_uv:
        lo, hi = uv.min(axis=0), uv.max(axis=0)
        w, h = hi - lo
        rotate.append(w > h)
        sizes.append((h, w) if w > h else (w, h))
        mins.append(lo)
    sizes = np.array(sizes)
    if np.any(sizes[:, 0] > 1):
        raise ValueError("chart wider than the atlas")
    lo_s, hi_s = 0.0, 1.0 / sizes.max()
    for _ in range(40):
        mid = 0.5 * (lo_s + hi_s)
        _, height = _shelf_pack(sizes * mid, gap)
        lo_s, hi_s = (mid, hi_s) if height <= 1.0 else (lo_s, mid)
    offsets, _ = _shelf_pack(sizes * lo_s, gap)
    placed = []
    for uv, lo, rot, off, size in zip(chart_uv, mins, rotate, offsets, sizes * lo_s):
        local = (uv - lo) * lo_s
        if rot:  # quarter turn that keeps orientation: (u, v) -> (h - v, u)
            local = np.stack([size[0] - local[:, 1], local[:, 0]], axis=1)
        placed.append(local + off)
    return placed


@dataclass
class SyntheticBody:
    """The synthetic body: mesh, UV atlas and SMPL model arrays, all in SMPL's vertex order."""

    v_template: np.ndarray       # (V, 3)
    polygons: list               # [array of vertex ids], the FBX/OBJ polygons
    polygon_vt: list             # [array of texcoord ids], corner by corner
    texcoords: np.ndarray        # (T, 2) float32 values in [0, 1]
    vt_to_v: np.ndarray          # (T,) vertex of each texcoord (sorted by vertex, u, v)
    faces: np.ndarray            # (F, 3) SMPL's ``f``
    faces_vt: np.ndarray         # (F, 3) texcoord ids of the corners of ``f``
    polygon_chart: np.ndarray    # (P,) chart id
    chart_names: list
    joints: np.ndarray           # (24, 3) rest joints, = J_regressor @ v_template
    weights: np.ndarray          # (V, 24)
    shapedirs: np.ndarray        # (V, 3, 10)
    posedirs: np.ndarray         # (V, 3, 207)
    J_regressor: np.ndarray      # (24, V)
    cocoplus_regressor: np.ndarray  # (19, V)
    parents: np.ndarray = field(default_factory=lambda: np.array(SMPL_PARENTS))

    def model(self) -> SMPLModel:
        return SMPLModel(self.v_template, self.shapedirs, self.posedirs, self.J_regressor,
                         self.weights, self.parents.copy(), self.faces,
                         {"cocoplus": self.cocoplus_regressor}, source="synthetic")

    @property
    def vert_sym_idxs(self) -> np.ndarray:
        """(V,) the vertex nearest each vertex's mirror image in x (the official pkl's key)."""
        mirrored = self.v_template * np.array([-1.0, 1.0, 1.0])
        out = np.empty(len(mirrored), np.int64)
        for a in range(0, len(mirrored), 512):
            d = np.sum((mirrored[a:a + 512, None] - self.v_template[None]) ** 2, axis=2)
            out[a:a + 512] = np.argmin(d, axis=1)
        return out

    @property
    def kintree_table(self) -> np.ndarray:
        table = np.array([self.parents, np.arange(24)], dtype=np.int64)
        table[0, 0] = 4294967295
        return table


def _scaled(tube: _Tube, resolution: float) -> _Tube:
    if resolution == 1.0:
        return tube
    seg = max(4, int(round(tube.segments * resolution / 4)) * 4)
    rings = max(len(tube.controls), int(round(tube.rings * resolution)))
    cuts = tuple(sorted({int(round(c * seg / tube.segments)) % seg for c in tube.cuts}))
    return _Tube(tube.name, tube.controls, rings, seg, tube.hint, cuts, tube.joints,
                 tube.ring_joints, tube.domes, tube.texel)


def _shape_directions(verts, axis, part_of, parts, joints):
    """Ten human shape directions, displacement (V, 3) per unit coefficient."""
    y = verts[:, 1]
    radial = verts - axis
    is_torso = np.isin(part_of, [parts.index("torso")])
    is_head = np.isin(part_of, [parts.index("head")])
    limb = np.array([n.endswith(("arm", "hand", "thumb")) or "finger" in n for n in parts])[part_of]
    smooth = lambda x, lo, hi: np.clip((x - lo) / (hi - lo), 0, 1) ** 2 * (  # noqa: E731
        3 - 2 * np.clip((x - lo) / (hi - lo), 0, 1))
    hip_y, shoulder_x = joints[1, 1], joints[16, 0]
    dirs = np.zeros((len(verts), 3, 10))
    dirs[:, :, 0] = 0.05 * verts                                        # overall size
    dirs[:, :, 1] = 0.10 * radial * np.where(is_torso, 1.0, 0.5)[:, None]  # girth
    dirs[:, 1, 2] = 0.06 * np.minimum(y - hip_y, 0)                      # leg length
    dirs[:, 0, 3] = 0.06 * np.sign(verts[:, 0]) * np.maximum(np.abs(verts[:, 0]) - shoulder_x, 0)
    dirs[:, 0, 4] = 0.015 * np.sign(verts[:, 0]) * smooth(np.abs(verts[:, 0]), 0.03, 0.16) * \
        smooth(y, 0.25, 0.40)                                            # shoulder width
    belly = np.exp(-((y - 0.12) ** 2) / (2 * 0.09 ** 2)) * smooth(radial[:, 2], 0.0, 0.1)
    dirs[:, 2, 5] = 0.03 * belly * is_torso                              # belly
    dirs[:, 0, 6] = 0.015 * np.sign(verts[:, 0]) * np.exp(-((y + 0.05) ** 2) / (2 * 0.12 ** 2)) \
        * ~limb                                                          # hip width
    dirs[:, :, 7] = 0.06 * (verts - joints[15]) * (is_head * smooth(y, 0.5, 0.58))[:, None]
    dirs[:, 1, 8] = 0.04 * np.maximum(y, 0) * (y > hip_y)                # torso length
    chest = np.exp(-((y - 0.33) ** 2) / (2 * 0.06 ** 2)) * smooth(radial[:, 2], 0.0, 0.1)
    dirs[:, 2, 9] = 0.02 * chest * is_torso                              # chest
    return dirs


def _pose_correctives(verts, joints, rng):
    """207 smooth, small displacement fields localised around joints 1..23."""
    v = verts.shape[0]
    dirs = np.zeros((v, 3, 207))
    for j in range(1, 24):
        d = verts - joints[j]
        falloff = np.exp(-np.sum(d * d, axis=1) / (2 * 0.08 ** 2))
        falloff[falloff < 1e-6] = 0.0
        for e in range(9):
            lin = rng.normal(size=(3, 3)) * 0.05
            const = rng.normal(size=3) * 0.004
            dirs[:, :, 9 * (j - 1) + e] = falloff[:, None] * (const + d @ lin)
    return dirs


def _surface_point_rows(verts, targets, k=4):
    """Regressor rows that average the k vertices nearest each target, by inverse distance."""
    rows = np.zeros((len(targets), len(verts)))
    for r, t in enumerate(targets):
        dist = np.linalg.norm(verts - t, axis=1)
        near = np.argsort(dist)[:k]
        w = 1.0 / (dist[near] + 1e-3)
        rows[r, near] = w / w.sum()
    return rows


def make_body(seed: int = 0, resolution: float = 1.0, uv_gap: float = 0.004) -> SyntheticBody:
    """Build the synthetic body; ``resolution`` scales ring and segment counts."""
    rng = np.random.default_rng(seed)
    tubes = [_scaled(t, resolution) for t in _skeleton()]
    built = [_build_part(t) for t in tubes]
    names = [t.name for t in tubes]

    # Concatenate parts, fixing each part's winding to face outwards.
    verts, axis, part_of, polygons, corner_uv, poly_chart, chart_names = [], [], [], [], [], [], []
    ring_vertices, poles, base = {}, {}, 0
    for p_idx, (tube, part) in enumerate(zip(tubes, built)):
        flip = _signed_volume(part.vertices, part.polygons) < 0
        for poly, uv, chart in zip(part.polygons, part.corner_uv, part.poly_chart):
            polygons.append((poly[::-1] if flip else poly) + base)
            corner_uv.append((uv[::-1] if flip else uv) * tube.texel)
            poly_chart.append(chart + len(chart_names))
        chart_names += part.chart_names
        for j, ids in part.ring_vertices.items():
            ring_vertices[j] = ids + base
        poles[tube.name] = (part.pole_ids[0] + base, part.pole_ids[1] + base)
        verts.append(part.vertices)
        axis.append(part.axis)
        part_of.append(np.full(len(part.vertices), p_idx))
        base += len(part.vertices)
    verts, axis, part_of = np.concatenate(verts), np.concatenate(axis), np.concatenate(part_of)
    poly_chart = np.array(poly_chart)
    nv = len(verts)

    # UV atlas: mirror charts whose triangles run clockwise, then pack all of them.
    chart_uv = []
    for c in range(len(chart_names)):
        members = np.flatnonzero(poly_chart == c)
        if sum(_signed_area(corner_uv[m]) for m in members) < 0:
            for m in members:
                corner_uv[m] = corner_uv[m] * (-1.0, 1.0)
        chart_uv.append(np.concatenate([corner_uv[m] for m in members]))
    placed = _pack_charts(chart_uv, uv_gap)
    for c in range(len(chart_names)):
        members = np.flatnonzero(poly_chart == c)
        sizes = np.cumsum([0] + [len(corner_uv[m]) for m in members])
        for m, a, b in zip(members, sizes[:-1], sizes[1:]):
            corner_uv[m] = placed[c][a:b]

    # Joints, regressors, weights and blend shapes in construction order.
    j_reg = np.zeros((24, nv))
    for j, ids in ring_vertices.items():
        j_reg[j, ids] = 1.0 / len(ids)
    if np.any(j_reg.sum(axis=1) == 0):
        raise AssertionError("every joint needs a ring")
    joints = j_reg @ verts
    bones = _bones(joints)
    weights = np.zeros((nv, 24))
    sigma = 0.1
    for p_idx, tube in enumerate(tubes):
        sel = np.flatnonzero(part_of == p_idx)
        allowed = list(tube.joints)
        dist = np.stack([_segment_distance(verts[sel], *bones[j]) for j in allowed], axis=1)
        logit = -(dist / sigma) ** 2
        w = np.exp(logit - logit.max(axis=1, keepdims=True))
        if w.shape[1] > 4:  # keep the four strongest, as SMPL's weights are sparse
            np.put_along_axis(w, np.argsort(w, axis=1)[:, :-4], 0.0, axis=1)
        w[w < 1e-4] = 0.0
        weights[np.ix_(sel, allowed)] = w / w.sum(axis=1, keepdims=True)
    shapedirs = _shape_directions(verts, axis, part_of, names, joints)
    posedirs = _pose_correctives(verts, joints, rng)

    head_top = poles["head"][1]
    head = joints[15]
    lsp_rows = []
    for j in (8, 5, 2, 1, 4, 7, 21, 19, 17, 16, 18, 20, 12):
        lsp_rows.append(j_reg[j])
    top = np.zeros(nv)
    top[head_top] = 1.0
    lsp_rows.append(top)
    face = _surface_point_rows(verts, [head + (0, 0.05, 0.11), head + (0.033, 0.09, 0.09),
                                       head + (-0.033, 0.09, 0.09), head + (0.092, 0.07, -0.01),
                                       head + (-0.092, 0.07, -0.01)])
    cocoplus = np.concatenate([np.array(lsp_rows), face])

    # Shuffle into "SMPL order": vertices, polygons, triangles and triangle corners.
    order = rng.permutation(nv)
    new_id = np.empty(nv, dtype=np.int64)
    new_id[order] = np.arange(nv)
    poly_perm = rng.permutation(len(polygons))
    polygons = [new_id[polygons[k]] for k in poly_perm]
    corner_uv = [corner_uv[k] for k in poly_perm]
    poly_chart = poly_chart[poly_perm]

    # Texcoords: the distinct (vertex, uv) pairs, sorted by vertex, then u, then v.
    corner_v = np.concatenate(polygons)
    # UVs on a 1e-6 grid: the float32 values survive OBJ's six decimals exactly.
    corner_t = np.round(np.concatenate(corner_uv), 6).astype(np.float32)
    texcoords, vt_to_v, corner_vt = distinct_corners(corner_v, corner_t)
    sizes = np.cumsum([0] + [len(p) for p in polygons])
    polygon_vt = [corner_vt[a:b] for a, b in zip(sizes[:-1], sizes[1:])]

    tris, tris_vt = [], []
    for poly, pvt in zip(polygons, polygon_vt):
        if len(poly) == 3:
            picks = [(0, 1, 2)]
        elif rng.random() < 0.5:
            picks = [(0, 1, 2), (0, 2, 3)]
        else:
            picks = [(0, 1, 3), (1, 2, 3)]
        for pick in picks:
            tris.append(poly[list(pick)])
            tris_vt.append(pvt[list(pick)])
    tris, tris_vt = np.array(tris), np.array(tris_vt)
    tri_perm = rng.permutation(len(tris))
    roll = rng.integers(0, 3, size=len(tris))
    cols = (np.arange(3)[None, :] + roll[tri_perm][:, None]) % 3
    faces = np.take_along_axis(tris[tri_perm], cols, axis=1)
    faces_vt = np.take_along_axis(tris_vt[tri_perm], cols, axis=1)

    return SyntheticBody(
        v_template=verts[order], polygons=polygons, polygon_vt=polygon_vt, texcoords=texcoords,
        vt_to_v=vt_to_v, faces=faces.astype(np.int64), faces_vt=faces_vt.astype(np.int64),
        polygon_chart=poly_chart, chart_names=chart_names, joints=joints,
        weights=weights[order], shapedirs=shapedirs[order], posedirs=posedirs[order],
        J_regressor=j_reg[:, order], cocoplus_regressor=cocoplus[:, order])


def write_basic_model_pkl(body: SyntheticBody, path) -> None:
    """``basicModel_*_lbs_10_207_0_v1.0.0.pkl`` layout: chumpy shapedirs, csc regressors.

    Objects carry their writers' whole state (chumpy's ``__getstate__``, old scipy's
    ``__dict__``), so the file names ``__builtin__.set`` as the licensed ones do.
    """
    j_reg = pickles.SparseMatrix.from_dense(body.J_regressor)
    data = {
        "J_regressor_prior": j_reg, "f": body.faces.astype(np.uint32),
        "J_regressor": j_reg, "kintree_table": body.kintree_table, "J": body.joints,
        "weights_prior": body.weights, "weights": body.weights, "posedirs": body.posedirs,
        "vert_sym_idxs": body.vert_sym_idxs,
        "pose_training_info": {"sigma_deg": 0, "pose_prior_weight": 0},
        "bs_style": "lbs", "v_template": body.v_template,
        "shapedirs": pickles.ChumpyArray(body.shapedirs, dirty=True), "bs_type": "lrotmin",
    }
    pickles.dump_py2(data, path)


def write_hmr_pkl(body: SyntheticBody, path) -> None:
    """HMR's ``neutral_smpl_with_cocoplus_reg.pkl`` layout: chumpy arrays, csc regressors."""
    ch = pickles.ChumpyArray
    data = {
        "J_regressor": pickles.SparseMatrix.from_dense(body.J_regressor),
        "cocoplus_regressor": pickles.SparseMatrix.from_dense(body.cocoplus_regressor),
        "weights": ch(body.weights), "posedirs": ch(body.posedirs, dirty=True),
        "f": body.faces.astype(np.int32), "kintree_table": body.kintree_table,
        "J": ch(body.joints, dirty=True), "v_template": ch(body.v_template),
        "shapedirs": ch(body.shapedirs),
        "bs_style": "lbs", "bs_type": "lrotmin",
    }
    pickles.dump_py2(data, path)


def write_smplx_npz(body: SyntheticBody, path) -> None:
    """smplx-style ``SMPL_NEUTRAL.npz``: the pkl keys as plain arrays, dense regressor."""
    np.savez(path, v_template=body.v_template, shapedirs=body.shapedirs,
             posedirs=body.posedirs, J_regressor=body.J_regressor, weights=body.weights,
             kintree_table=body.kintree_table, f=body.faces.astype(np.int32), J=body.joints)


ACTIONS = ("Directions", "Discussion", "Eating", "Greeting", "Phoning", "Posing", "Purchases",
           "Sitting", "SittingDown", "Smoking", "TakingPhoto", "Waiting", "Walking", "WalkDog",
           "WalkTogether")
CAMERAS = ("54138969", "55011271", "58860488", "60457274")


def make_annot(model, frames: int = 300, seed: int = 0, image_size: int = 1000,
               focal: float = 1145.0) -> dict:
    """A Human3.6M-style annotation (HMR's annot.h5 keys) of ``model`` posed and shaped.

    Plausible poses (joint rotations of a few tens of degrees, any heading about the camera's
    vertical axis), shapes of N(0, 0.7); the body stands 4.5-5.5 m in front of a pinhole
    camera of ``focal`` px at the centre of a square ``image_size`` frame (camera frame: y down,
    z forward, as Human3.6M's). ``gt3d`` are the 14 LSP joints in that frame (metres),
    ``gt2d`` their projections (pixels, y down) with confidence 1, ``smpl_joint`` the 24
    kinematic joints. Image names as HMR's Human3.6M files: ``S9_Walking_1.54138969_000001.jpg``.
    """
    rng = np.random.default_rng(seed)
    pose = rng.normal(size=(frames, 72)) * 0.18
    pose[:, 3:] *= np.where(np.arange(3, 72) < 9 * 3, 1.5, 1.0)   # hips move most
    heading = rng.uniform(-np.pi, np.pi, frames)
    # camera frame: y down, so the upright body is turned by pi about x, then about y
    flip = np.array([[0.0, 1, 0, 0]])                     # pi about x, as (w, x, y, z)
    turn = np.stack([np.cos(heading / 2), 0 * heading, np.sin(heading / 2), 0 * heading], 1)
    glob = _quat_mul(_quat_mul(np.repeat(flip, frames, 0), turn), _quat(pose[:, :3]))
    pose[:, :3] = _quat_axis_angle(glob)
    shape = rng.normal(size=(frames, 10)) * 0.7
    trans = np.stack([rng.uniform(-0.4, 0.4, frames), rng.uniform(-0.2, 0.2, frames),
                      rng.uniform(4.5, 5.5, frames)], axis=1)
    out = model.forward(pose, shape, trans, dtype=np.float64)
    lsp = model.regress(out.vertices, "lsp")
    c = image_size / 2.0
    uv = focal * lsp[:, :, :2] / lsp[:, :, 2:3] + c
    gt2d = np.concatenate([uv, np.ones((frames, 14, 1))], axis=2)
    names = []
    for k in range(frames):
        subject = (1, 5, 6, 7, 8, 9, 11)[k * 7 // frames]
        names.append(f"S{subject}_{ACTIONS[k % len(ACTIONS)]}_{1 + (k // 15) % 2}."
                     f"{CAMERAS[k % 4]}_{k + 1:06d}.jpg")
    return {"center": 0.5 * (uv.min(axis=1) + uv.max(axis=1)), "gt2d": gt2d.reshape(frames, 42),
            "gt3d": lsp.reshape(frames, 42), "height": np.full(frames, image_size, np.int64),
            "width": np.full(frames, image_size, np.int64), "imagename": names,
            "pose": pose, "shape": shape, "smpl_joint": out.joints}


def _quat(axis_angle):
    angle = np.linalg.norm(axis_angle, axis=1, keepdims=True)
    axis = axis_angle / np.maximum(angle, 1e-12)
    return np.concatenate([np.cos(angle / 2), np.sin(angle / 2) * axis], axis=1)


def _quat_mul(a, b):
    w1, x1, y1, z1 = a.T
    w2, x2, y2, z2 = b.T
    return np.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2],
                    axis=1)


def _quat_axis_angle(q):
    """(N, 4) unit quaternions -> (N, 3) axis-angle, stable at every angle."""
    v = q[:, 1:]
    norm = np.linalg.norm(v, axis=1, keepdims=True)
    angle = 2 * np.arctan2(norm, q[:, :1])
    return v / np.maximum(norm, 1e-12) * angle
