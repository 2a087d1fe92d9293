"""From UV position maps back to SMPL: pose, shape and placement fitted to the pixels.

A map is ``rows @ X`` with X = s * V(pose, betas) + t the placed SMPL body (:mod:`.posmap`), so
an SMPL body can be fitted to it by least squares over the covered pixels: 72 + 10 + 4 numbers
against tens of thousands of pixels average the noise of a prediction down, and give the
parameters as well as a mesh that is an SMPL mesh by construction.

- :func:`body_jacobian`: vertices and their analytic derivatives through the LBS (Rodrigues,
  the kinematic chain, shape and pose blend shapes, skinning): the reference the fast terms
  are tested against (and it against finite differences).
- :func:`pose_gradient`: J^T q without J, from moments of q over the skinning weights.
- :func:`lumped_hessian`: J^T D J without the rigid share of J, from the joints' arms.
- :func:`initial_guess`: from the ``lsq`` resample alone: scale, rotation and translation by
  Procrustes of the torso, then each joint's rotation along the chain from its own part.
- :func:`fit_maps`: per map, a coarse Levenberg-Marquardt on spread lsq vertices, then the
  full one on every covered pixel (exact loss and gradient, lumped Gauss-Newton matrix);
  optional Huber loss; maps shared by forked workers.

Shapes: V vertices, J joints (24), B betas used (10), P = 3J + B + scale (1 or 3) + 3.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import resample as rs
from .align import fit_similarity
from .lbs import rodrigues, topological_order

__all__ = ["FitResult", "fit_maps", "body_jacobian", "initial_guess", "lumped_hessian",
           "pose_gradient", "rodrigues_derivative"]


def rodrigues_derivative(axis_angle: np.ndarray) -> np.ndarray:
    """dR/dr (..., 3, 3, 3): ``out[..., c]`` is the derivative of ``rodrigues(r)`` with respect
    to ``r[c]`` (Gallego and Yezzi's formula; ``[e_c]_x`` at r = 0)."""
    r = np.asarray(axis_angle, np.float64)
    rot = rodrigues(r)
    theta2 = np.sum(r * r, axis=-1)
    eye = np.eye(3)
    out = np.empty(r.shape[:-1] + (3, 3, 3))
    skew = _skew(r)
    for c in range(3):
        e = eye[c]
        v = np.cross(r, np.einsum("...ab,b->...a", eye - rot, e))
        num = r[..., c, None, None] * skew + _skew(v)
        small = theta2 < 1e-16
        safe = np.where(small, 1.0, theta2)[..., None, None]
        d = (num @ rot) / safe
        out[..., c] = np.where(small[..., None, None], _skew(np.broadcast_to(e, r.shape)), d)
    return out


def _skew(v):
    v = np.asarray(v, np.float64)
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack([z, -w, y, w, z, -x, -y, x, z], axis=-1).reshape(v.shape[:-1] + (3, 3))


def _vee(m):
    return np.stack([m[..., 2, 1], m[..., 0, 2], m[..., 1, 0]], axis=-1)


class _Body:
    """The model's buffers in the layout the Jacobian wants (float64), made once; ``subset``
    keeps only some vertices (those the fitted pixels touch)."""

    def __init__(self, model, num_betas=10, vertices=None):
        self.model = model
        nb = min(num_betas, model.num_betas)
        self.nb = nb
        self.parents = np.asarray(model.parents)
        self.order = topological_order(self.parents)
        self.nj = nj = model.num_joints
        self.joint_template = model.J_regressor @ model.v_template       # (J, 3)
        self.joint_dirs = np.einsum("jv,vcb->jcb", model.J_regressor,
                                    model.shapedirs[:, :, :nb])          # (J, 3, B)
        sub = np.eye(nj)
        for j in self.order[::-1]:      # children before parents: subtree indicator
            p = self.parents[j]
            if p >= 0:
                sub[p] += sub[j]
        self.subtree = (sub > 0).astype(np.float64)                      # (J, J): k -> j
        ids = slice(None) if vertices is None else np.asarray(vertices)
        self.template = model.v_template[ids]
        nv = len(self.template)
        self.shapedirs = np.ascontiguousarray(model.shapedirs[ids, :, :nb])  # (V, 3, B)
        self.shapedirs_flat = self.shapedirs.reshape(nv * 3, nb)
        self.shapedirs32 = self.shapedirs.astype(np.float32)
        pd = model.posedirs[ids]                                         # (V, 3, 9(J-1))
        self.posedirs_flat = np.ascontiguousarray(pd.reshape(nv * 3, -1))
        self.posedirs_by_joint = np.ascontiguousarray(
            pd.reshape(nv * 3, nj - 1, 9).transpose(1, 0, 2))            # (J-1, 3V, 9)
        self.posedirs_by_joint32 = self.posedirs_by_joint.astype(np.float32)
        self.weights = np.ascontiguousarray(model.weights[ids])          # (V, J)
        self.subtree_weights = self.weights @ self.subtree.T                 # (V, K)
        self.subtree_weights_t = np.ascontiguousarray(self.subtree_weights.T)
        import scipy.sparse as sp        # SMPL's weights: at most 4 joints a vertex
        self.weights_sparse = sp.csr_matrix(self.weights)
        self.weights_sparse_t = self.weights_sparse.T.tocsr()
        self.weight_rows = np.repeat(np.arange(nv), np.diff(self.weights_sparse.indptr))

    def subset(self, vertices):
        return _Body(self.model, self.nb, vertices)


def _chain(body, rot, joints):
    """World rotations (J, 3, 3) and posed joint positions (J, 3) down the kinematic tree."""
    world_r, world_j = np.empty_like(rot), np.empty_like(joints)
    for j in body.order:
        p = body.parents[j]
        if p < 0:
            world_r[j], world_j[j] = rot[j], joints[j]
        else:
            world_r[j] = world_r[p] @ rot[j]
            world_j[j] = world_j[p] + world_r[p] @ (joints[j] - joints[p])
    return world_r, world_j


def body_jacobian(body: "_Body", pose, betas, with_jacobian=True):
    """Vertices (V, 3) of one body and dV/d(pose, betas) (V, 3, 3J + B) (or None), written
    out term by term: the fit's reference (the fit itself never forms it)."""
    nj, nb = body.nj, body.nb
    r = np.asarray(pose, np.float64).reshape(nj, 3)
    b = np.zeros(nb)
    bb = np.asarray(betas, np.float64).reshape(-1)[:nb]
    b[:len(bb)] = bb
    nv = len(body.template)
    rot = rodrigues(r)                                                    # (J, 3, 3)
    joints = body.joint_template + body.joint_dirs @ b                    # (J, 3)
    feat = (rot[1:] - np.eye(3)).reshape(-1)
    points = body.template + (body.shapedirs_flat @ b + body.posedirs_flat @ feat).reshape(nv, 3)
    world_r, world_j = _chain(body, rot, joints)
    shift = world_j - np.einsum("jab,jb->ja", world_r, joints)            # (J, 3)
    # skinning: per vertex the weighted mix of the joints' affine maps (V, 3, 4), from one
    # product with the (sparse in effect) weights
    blend = (body.weights @ np.concatenate([world_r, shift[:, :, None]], axis=2)
             .reshape(nj, 12)).reshape(nv, 3, 4)
    verts = _apply3(blend[:, :, :3], points) + blend[:, :, 3]
    if not with_jacobian:
        return verts, None
    jac = np.empty((nv, 3, 3 * nj + nb))
    # pose, rigid part: joint k's c-th component turns its subtree about its posed joint by
    # the world rotation vector omega[k, c]: d x = omega x (x - joint), x the part of the
    # vertex that the subtree's weights carry
    d_rot = rodrigues_derivative(r)                                       # (J, 3, 3, 3)
    parent_r = np.stack([world_r[p] if p >= 0 else np.eye(3) for p in body.parents])
    omega = _vee(np.einsum("kab,kbdc,ked,kfe->kcaf", parent_r, d_rot, rot, parent_r))
    maps = np.concatenate([world_r, shift[:, :, None]], axis=2).reshape(nj, 12)
    sub = (body.weights @ (body.subtree[:, :, None] * maps[None]).transpose(1, 0, 2)
           .reshape(nj, nj * 12)).reshape(nv, nj, 3, 4)                   # (V, K, 3, 4)
    arm = (np.einsum("vkab,vb->vka", sub[:, :, :, :3], points) + sub[:, :, :, 3]
           - body.subtree_weights_t.T[:, :, None] * world_j[None])        # (V, K, 3)
    # omega x arm for every (k, c): (V, K, 3c, 3a)
    o = omega[None]                                                       # (1, K, 3c, 3)
    a = arm[:, :, None, :]
    rigid = np.empty((nv, nj, 3, 3))
    rigid[..., 0] = o[..., 1] * a[..., 2] - o[..., 2] * a[..., 1]
    rigid[..., 1] = o[..., 2] * a[..., 0] - o[..., 0] * a[..., 2]
    rigid[..., 2] = o[..., 0] * a[..., 1] - o[..., 1] * a[..., 0]
    jac[:, :, :3 * nj] = rigid.transpose(0, 3, 1, 2).reshape(nv, 3, 3 * nj)
    # pose, blend-shape part: d points / d r_kc through the 9 features of joint k (k >= 1)
    blend_rot = blend[:, :, :3]
    dfeat = d_rot[1:].reshape(nj - 1, 9, 3)                               # (J-1, 9, 3c)
    dpoints = body.posedirs_by_joint @ dfeat                              # (J-1, 3V, 3c)
    dpoints = dpoints.reshape(nj - 1, nv, 3, 3).transpose(1, 2, 0, 3).reshape(nv, 3, -1)
    jac[:, :, 3:3 * nj] += _apply3(blend_rot, dpoints)
    # betas: the rest points and the joints move
    d_joints = body.joint_dirs                                            # (J, 3, B)
    d_world = np.empty_like(d_joints)
    for j in body.order:
        p = body.parents[j]
        d_world[j] = d_joints[j] if p < 0 else (
            d_world[p] + world_r[p] @ (d_joints[j] - d_joints[p]))
    d_shift = d_world - world_r @ d_joints                                # (J, 3, B)
    jac[:, :, 3 * nj:] = _apply3(blend_rot, body.shapedirs) + (
        body.weights @ d_shift.reshape(nj, 3 * nb)).reshape(nv, 3, nb)
    return verts, jac


def _apply3(mats, vecs):
    """Per-vertex 3x3 matrices (V, 3, 3) applied to (V, 3) or (V, 3, K): nine vectorised
    products (NumPy's matmul loops over tiny matrices one by one)."""
    if vecs.ndim == 2:
        return (mats[:, :, 0] * vecs[:, 0, None] + mats[:, :, 1] * vecs[:, 1, None]
                + mats[:, :, 2] * vecs[:, 2, None])
    return (mats[:, :, 0, None] * vecs[:, None, 0] + mats[:, :, 1, None] * vecs[:, None, 1]
            + mats[:, :, 2, None] * vecs[:, None, 2])


# ---- initial guess from the lsq vertices ---------------------------------------------------------
TORSO = (0, 3, 6, 9)   # pelvis, spine 1-3: the part that moves least with the pose


def initial_guess(body: "_Body", vertices, known=None):
    """(pose (3J,), scale, translation (3,)) of a body seen as ``vertices`` (V, 3) (an lsq
    resample; ``known`` (V,) bool: the vertices the pixels determine).

    Scale, rotation and translation: Procrustes of the torso's vertices (dominant weight on
    the pelvis or spine) against the rest template; then, along the chain, each joint's world
    rotation from the vertices of its own part, turned about its posed joint position."""
    x = np.asarray(vertices, np.float64)
    known = np.ones(len(x), bool) if known is None else known
    owner = np.argmax(body.weights, axis=1)
    rest = body.template
    torso = np.isin(owner, TORSO) & known
    s, rot0, t, _ = fit_similarity(rest[torso], x[torso])
    seen = (x - t) / s                       # the body in model units, still turned
    nj = body.nj
    world_r = np.empty((nj, 3, 3))
    world_j = np.empty((nj, 3))
    local = np.zeros((nj, 3))
    joints = body.joint_template
    for j in body.order:
        p = body.parents[j]
        base = joints[j] if p < 0 else world_j[p] + world_r[p] @ (joints[j] - joints[p])
        world_j[j] = rot0 @ base if p < 0 else base
        part = (owner == j) & known
        if p < 0:
            world_r[j] = rot0
        elif part.sum() >= 8:
            # a rotation about the joint only (Kabsch with the joint pinned)
            offsets = rest[part] - joints[j]
            cov = (seen[part] - world_j[j]).T @ offsets
            u, _, vt = np.linalg.svd(cov)
            d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
            world_r[j] = u @ d @ vt
        else:
            world_r[j] = world_r[p]
        parent = np.eye(3) if p < 0 else world_r[p]
        local[j] = _axis_angle(parent.T @ world_r[j])
    # translation: X = s V + t with V rotating about the root joint
    root = int(body.order[0])
    t = t + s * (rot0 @ joints[root] - joints[root])
    return local.reshape(-1), s, t


def _axis_angle(rot):
    """(3, 3) rotation -> axis-angle, stable near pi (through the quaternion)."""
    m = rot
    tr = np.trace(m)
    cands = np.array([tr, m[0, 0], m[1, 1], m[2, 2]])
    k = int(np.argmax(cands))
    if k == 0:
        w = np.sqrt(max(1 + tr, 1e-300)) / 2
        q = np.array([w, (m[2, 1] - m[1, 2]) / (4 * w), (m[0, 2] - m[2, 0]) / (4 * w),
                      (m[1, 0] - m[0, 1]) / (4 * w)])
    else:
        i = k - 1
        j, l = (i + 1) % 3, (i + 2) % 3
        v = np.zeros(3)
        v[i] = np.sqrt(max(1 + m[i, i] - m[j, j] - m[l, l], 1e-300)) / 2
        w = (m[l, j] - m[j, l]) / (4 * v[i])
        v[j] = (m[j, i] + m[i, j]) / (4 * v[i])
        v[l] = (m[l, i] + m[i, l]) / (4 * v[i])
        q = np.array([w, *v])
    if q[0] < 0:
        q = -q
    norm = np.linalg.norm(q[1:])
    return q[1:] / max(norm, 1e-300) * 2 * np.arctan2(norm, q[0])


def _spread_vertices(body, candidates, count, per_joint=24):
    """About ``count`` of the candidate vertices, spread: evenly over each joint's part (the
    vertices it weighs most), at least ``per_joint`` of each part, so that no joint's
    rotation is left to a handful of vertices."""
    owner = np.argmax(body.weights[candidates], axis=1)
    share = count / max(len(candidates), 1)
    picked = []
    for j in range(body.nj):
        part = candidates[owner == j]
        k = min(len(part), max(per_joint, int(round(share * len(part)))))
        if k:
            picked.append(part[np.unique(np.linspace(0, len(part) - 1, k).astype(np.int64))])
    return np.sort(np.concatenate(picked))


def _canonical(params, nj):
    """The same rotations with every axis-angle's angle in [0, pi] (a poorly seen joint can
    wander past a full turn, where the steps lose their scale)."""
    r = params[:3 * nj].reshape(nj, 3)
    angle = np.linalg.norm(r, axis=1)
    wrap = angle > np.pi
    if np.any(wrap):
        params = params.copy()
        a = angle[wrap]
        turned = np.mod(a + np.pi, 2 * np.pi) - np.pi          # in [-pi, pi)
        params[:3 * nj].reshape(nj, 3)[wrap] = r[wrap] * (turned / a)[:, None]
    return params


# ---- the fit -------------------------------------------------------------------------------------
@dataclass
class FitResult:
    pose: np.ndarray          # (N, 72)
    betas: np.ndarray         # (N, B)
    scale: np.ndarray         # (N,) or (N, 3) with per_axis_scale
    translation: np.ndarray   # (N, 3)
    vertices: np.ndarray      # (N, V, 3) in the maps' units
    residual: np.ndarray      # (N,) rms per pixel component, the maps' units
    iterations: np.ndarray    # (N,)
    converged: np.ndarray = field(default=None)   # (N,) bool


class _Rows:
    """Linear observations of the body: rows R (K, V') over only the vertices they touch
    (``body``: the model restricted to those), observed values R X. ``lumped``: the row sums of
    R^T R, the diagonal that stands in for it in the Gauss-Newton matrix."""

    def __init__(self, rows, vertices, body):
        self.rows = rows.tocsr()
        self.rows_t = self.rows.T.tocsr()
        self.vertices = vertices
        self.body = body.subset(vertices)
        self.lumped = self.rows_t @ (self.rows @ np.ones(self.rows.shape[1]))

    @classmethod
    def of_pixels(cls, template, size, body):
        """The covered pixels of the lookup: a map's pixels are R X (barycentric rows)."""
        import scipy.sparse as sp
        table = template.lookup(size)
        vertices, local = np.unique(template.faces[table.face], return_inverse=True)
        rows = sp.csr_matrix((table.bary.astype(np.float64).ravel(),
                              (np.repeat(np.arange(len(table.pixel)), 3), local.ravel())),
                             shape=(len(table.pixel), len(vertices)))
        out = cls(rows, vertices, body)
        out.pixel = table.pixel
        return out

    @classmethod
    def of_vertices(cls, vertices, weights, body):
        """Vertices seen directly, each with a weight (the coarse stage's lsq vertices)."""
        import scipy.sparse as sp
        return cls(sp.diags(np.sqrt(weights)), np.asarray(vertices), body)


class _Residual:
    """Observed values (K, 3) against placed vertices: the loss (squares, or Huber's on each
    row's error vector), dloss/dX / 2 as vertex vectors (V', 3) and the lumped Gauss-Newton
    weights (V',) (with Huber's, those of the reweighted squares)."""

    def __init__(self, rows, target, robust=None):
        self.observed = rows
        self.target = target
        self.robust = robust
        self.size = self.target.size
        self.energy = float(np.sum(self.target * self.target))

    def evaluate(self, placed):
        r = self.observed.rows @ placed - self.target
        if self.robust is None:
            return float(np.sum(r * r)), (r, None)
        e = np.sqrt(np.sum(r * r, axis=1))
        k = self.robust
        w = np.where(e <= k, 1.0, k / np.maximum(e, 1e-300))
        return float(np.sum(np.where(e <= k, e * e, 2 * k * e - k * k))), (r, w)

    def vertex_terms(self, state):
        r, w = state
        rows = self.observed
        if w is None:
            return rows.rows_t @ r, rows.lumped
        return rows.rows_t @ (r * w[:, None]), rows.rows_t @ (w * (rows.rows @ np.ones(
            rows.rows.shape[1])))


class _Pose:
    """A body at one parameter vector (pose, betas, scale, translation) with what its
    derivatives need: rest points, the joints' world transforms, the per-vertex skinning."""

    def __init__(self, body, params, per_axis):
        nj, nb = body.nj, body.nb
        self.body, self.per_axis = body, per_axis
        self.r = params[:3 * nj].reshape(nj, 3)
        betas = params[3 * nj:3 * nj + nb]
        k = 3 * nj + nb
        ns = 3 if per_axis else 1
        self.scale = np.broadcast_to(params[k:k + ns], (3,)).copy()
        trans = params[k + ns:k + ns + 3]
        nv = len(body.template)
        self.rot = rot = rodrigues(self.r)
        joints = body.joint_template + body.joint_dirs @ betas
        feat = (rot[1:] - np.eye(3)).reshape(-1)
        self.points = body.template + (body.shapedirs_flat @ betas
                                       + body.posedirs_flat @ feat).reshape(nv, 3)
        self.world_r, self.world_j = world_r, world_j = _chain(body, rot, joints)
        self.shift = world_j - np.einsum("jab,jb->ja", world_r, joints)
        self.affine = np.concatenate([world_r, self.shift[:, :, None]], axis=2).reshape(nj, 12)
        self.blend = (body.weights_sparse @ self.affine).reshape(nv, 3, 4)
        self.verts = _apply3(self.blend[:, :, :3], self.points) + self.blend[:, :, 3]
        self.placed = self.verts * self.scale + trans
        self._derivatives = None

    def derivatives(self):
        """omega (J, 3c, 3): the world rotation vector of d r[k, c]; dR/dr (J, 3, 3, 3);
        d shift / d betas (J, 3, B)."""
        if self._derivatives is None:
            body, world_r = self.body, self.world_r
            d_rot = rodrigues_derivative(self.r)
            parent_r = np.stack([world_r[p] if p >= 0 else np.eye(3) for p in body.parents])
            omega = _vee(np.einsum("kab,kbdc,ked,kfe->kcaf", parent_r, d_rot, self.rot,
                                   parent_r))
            d_joints = body.joint_dirs
            d_world = np.empty_like(d_joints)
            for j in body.order:
                p = body.parents[j]
                d_world[j] = d_joints[j] if p < 0 else (
                    d_world[p] + world_r[p] @ (d_joints[j] - d_joints[p]))
            self._derivatives = omega, d_rot, d_world - world_r @ d_joints
        return self._derivatives

    def num_params(self):
        return 3 * self.body.nj + self.body.nb + (3 if self.per_axis else 1) + 3


def pose_gradient(pose: "_Pose", q):
    """J^T q (P,) for vertex vectors q (V, 3) (q = dloss/dX / 2 gives the loss's half
    gradient), exact and without the Jacobian: every term is a moment of q over the skinning
    weights. The rigid share of joint k is omega[k, c] . sum_v arm[v, k] x q_v, with the arm
    a sum over the joints j of k's subtree, so it comes from per-joint moments sum_v w_vj p_v q_v^T."""
    body = pose.body
    nj, nb = body.nj, body.nb
    qv = q * pose.scale
    omega, d_rot, d_shift = pose.derivatives()
    g = np.zeros(pose.num_params())
    wt = body.weights_sparse_t
    moment_q = wt @ qv                                                    # (J, 3)
    outer = (pose.points[:, :, None] * qv[:, None, :]).reshape(-1, 9)
    moment_pq = pose.world_r @ (wt @ outer).reshape(nj, 3, 3)             # G_j sum w p q^T
    per_joint = np.stack([moment_pq[:, 1, 2] - moment_pq[:, 2, 1],
                          moment_pq[:, 2, 0] - moment_pq[:, 0, 2],
                          moment_pq[:, 0, 1] - moment_pq[:, 1, 0]], axis=-1)
    per_joint += np.cross(pose.shift, moment_q)
    z = body.subtree @ per_joint - np.cross(pose.world_j, body.subtree @ moment_q)
    g[:3 * nj] = np.einsum("kca,ka->kc", omega, z).ravel()
    # the rest points move with the pose correctives and the betas, turned by the skinning
    u = np.einsum("vab,va->vb", pose.blend[:, :, :3], qv).ravel()         # blend^T (s q)
    dfeat = d_rot[1:].reshape(nj - 1, 9, 3)
    g[3:3 * nj] += np.einsum("kf,kfc->kc", (body.posedirs_flat.T @ u).reshape(nj - 1, 9),
                             dfeat).ravel()
    g[3 * nj:3 * nj + nb] = body.shapedirs_flat.T @ u + np.einsum("ja,jab->b", moment_q,
                                                                  d_shift)
    k = 3 * nj + nb
    if pose.per_axis:
        g[k:k + 3] = np.sum(pose.verts * q, axis=0)
        g[k + 3:] = q.sum(axis=0)
    else:
        g[k] = np.sum(pose.verts * q)
        g[k + 1:] = q.sum(axis=0)
    return g


_LEVI_CIVITA = np.zeros((3, 3, 3))
_LEVI_CIVITA[0, 1, 2] = _LEVI_CIVITA[1, 2, 0] = _LEVI_CIVITA[2, 0, 1] = 1.0
_LEVI_CIVITA[0, 2, 1] = _LEVI_CIVITA[2, 1, 0] = _LEVI_CIVITA[1, 0, 2] = -1.0


def _gram(a):
    """a^T a of a float32 (K, n) matrix: BLAS's syrk (half of a general product's work)."""
    from scipy.linalg.blas import ssyrk
    upper = ssyrk(1.0, a.T, trans=0)    # a.T is Fortran-ordered: no copy; upper triangle
    return np.triu(upper) + np.triu(upper, 1).T


def _arms(pose: "_Pose"):
    """(V, J, 3): for each vertex and joint k, x - joint_k of the part of the vertex that k's
    subtree carries (sum over the joints j below k of w_vj (G_j p_v + t_j - joint_k)), from
    the skinning weights' nonzeros only (SMPL: at most 4 a vertex)."""
    import scipy.sparse as sp
    body = pose.body
    ws = body.weights_sparse
    rows, cols = body.weight_rows, ws.indices
    moved = (np.matmul(pose.world_r[cols], pose.points[rows][:, :, None])[:, :, 0]
             + pose.shift[cols]) * ws.data[:, None]                      # (nnz, 3)
    nv = ws.shape[0]
    arm = np.empty((nv, body.nj, 3))
    for c in range(3):
        part = sp.csr_matrix((moved[:, c], ws.indices, ws.indptr), shape=ws.shape)
        arm[:, :, c] = part @ body.subtree.T - body.subtree_weights * pose.world_j[:, c]
    return arm


def lumped_hessian(pose: "_Pose", weights):
    """J^T diag(weights) J (P, P) over the vertices (each weight on all 3 coordinates): the
    Gauss-Newton matrix with R^T R lumped to its row sums (R's rows sum to one; measured: its
    eigenvalues against the true one's within 0.92-1.0). The rigid pose share never forms the
    (V, 3, 72) Jacobian: it is [arm]x omega, so its block is omega^T T(A^T W A) omega from the
    arms A (V, 72), and its coupling to the other columns an epsilon contraction of A^T W E.
    (The pose correctives' share is two thirds of the cost, and kept: without it the steps
    on an SMPL-like body were measured 4x as many.)"""
    body = pose.body
    nj, nb = body.nj, body.nb
    nv = len(body.template)
    npar = pose.num_params()
    omega, d_rot, d_shift = pose.derivatives()
    scale = pose.scale
    arm = _arms(pose).reshape(nv, 3 * nj)
    # the other columns, ordinary, from parameter 3 on: pose correctives (3..3J), betas,
    # scale, shift; float32 (an approximate matrix either way; half the memory traffic)
    first = 3
    ne = npar - first
    other = np.empty((nv, 3, ne), np.float32)
    blend_rot = (pose.blend[:, :, :3] * scale[None, :, None]).astype(np.float32)
    dfeat = d_rot[1:].reshape(nj - 1, 9, 3).astype(np.float32)
    dpoints = np.empty((nv * 3, nj - 1, 3), np.float32)                   # (3V, J-1, 3c)
    np.matmul(body.posedirs_by_joint32, dfeat, out=dpoints.transpose(1, 0, 2))
    dpoints = dpoints.reshape(nv, 3, -1)
    k = 3 * nj - 3
    other[:, :, :k] = np.matmul(blend_rot, dpoints)
    other[:, :, k:k + nb] = np.matmul(blend_rot, body.shapedirs32) + (
        body.weights_sparse @ d_shift.reshape(nj, 3 * nb)).reshape(nv, 3, nb) * scale[
            None, :, None]
    k += nb
    other[:, :, k:] = 0.0
    if pose.per_axis:
        for c in range(3):
            other[:, c, k + c] = pose.verts[:, c]
        k += 3
    else:
        other[:, :, k] = pose.verts
        k += 1
    other[:, :, k:] = np.eye(3)[None]
    flat = other.reshape(nv * 3, ne)
    root = np.repeat(np.sqrt(weights).astype(np.float32), 3)[:, None]
    weighted = flat * root
    h = np.zeros((npar, npar))
    h[first:, first:] = _gram(weighted)
    weighted *= root
    # rigid x rigid: sum_m D_m C[k,c,m,b] M[(k,b),(l,d)] C[l,e,m,d], C = [omega_kc]x, D = s^2
    moment = (arm.T @ (arm * weights[:, None])).reshape(nj, 3, nj, 3)
    cross_mat = np.einsum("mab,kca->kcmb", _LEVI_CIVITA, omega)           # (J, 3c, 3m, 3b)
    h[:3 * nj, :3 * nj] += np.einsum("m,kcmb,kbld,lemd->kcle", scale * scale, cross_mat,
                                     moment, cross_mat, optimize=True).reshape(3 * nj, 3 * nj)
    # rigid x other: omega[k, c] . sum_v w_v arm[v, k] x (s * other_v)
    scaled = (weighted.reshape(nv, 3, ne) * scale[None, :, None].astype(np.float32)).reshape(
        nv, 3 * ne)
    arm_other = (arm.astype(np.float32).T @ scaled).reshape(nj, 3, 3, ne).astype(np.float64)
    coupling = np.einsum("kca,abg,kbge->kce", omega, _LEVI_CIVITA, arm_other).reshape(3 * nj, ne)
    h[:3 * nj, first:] += coupling
    h[first:, :3 * nj] += coupling.T
    return h


def _solve(residual, params, per_axis, max_iter, tol, reuse=3, slow_gain=0.0, slow_steps=3,
           far=0.01):
    """Levenberg-Marquardt on one map with the exact loss and gradient at every step and the
    lumped Gauss-Newton matrix, remade after every step that moved far and kept for up to
    ``reuse`` small ones (the gradient is exact, so an older matrix only slows convergence; it
    does not move the end point). Damping: Marquardt's scaled diagonal, down 5x after a step
    that lowers the loss, up 10x until one does (an older matrix is remade first). Stops when
    the Newton decrement g^T H^-1 g (what a full step would still remove) is under ``tol`` of
    the loss, or the fit is exact, or no step lowers the loss.
    Returns (params, rms, iterations, converged)."""
    body = residual.observed.body
    pose = _Pose(body, params, per_axis)
    loss, state = residual.evaluate(pose.placed)
    q, weights = residual.vertex_terms(state)
    g = pose_gradient(pose, q)
    h, age = lumped_hessian(pose, weights), 0
    lam = 1e-3
    converged = False
    it = slow = 0
    for it in range(1, max_iter + 1):
        diag = np.maximum(np.diag(h), 1e-12 * max(np.diag(h).max(), 1e-300))
        try:
            decrement = float(g @ np.linalg.solve(h + 1e-12 * np.diag(diag), g))
        except np.linalg.LinAlgError:
            decrement = np.inf
        if decrement <= tol * loss or loss <= 1e-24 * residual.energy:
            converged = True
            break
        improved = False
        for _ in range(16):
            try:
                step = np.linalg.solve(h + lam * np.diag(diag), -g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            trial = _Pose(body, params + step, per_axis)
            loss_t, state_t = residual.evaluate(trial.placed)
            if loss_t < loss:
                improved = True
                break
            if age:                   # an older matrix: remake it before more damping
                h, age = lumped_hessian(pose, weights), 0
                diag = np.maximum(np.diag(h), 1e-12 * max(np.diag(h).max(), 1e-300))
            else:
                lam *= 10
        if not improved:
            converged = True          # no step lowers the loss: a minimum (to rounding)
            break
        gain = (loss - loss_t) / loss
        slow = slow + 1 if gain < slow_gain else 0
        stepped = params + step
        params = _canonical(stepped, body.nj)
        if params is not stepped:     # a joint wrapped: its derivatives follow the new angles
            trial = _Pose(body, params, per_axis)
            loss_t, state_t = residual.evaluate(trial.placed)
        pose, loss, state = trial, loss_t, state_t
        if slow >= slow_steps:      # steps in a row that each gained less than slow_gain
            converged = True
            break
        lam = max(lam / 5, 1e-9)
        q, weights = residual.vertex_terms(state)
        g = pose_gradient(pose, q)
        age += 1
        if gain > far or age >= reuse:
            h, age = lumped_hessian(pose, weights), 0
    return params, float(np.sqrt(loss / max(residual.size, 1))), it, converged


def _placed(body, params, per_axis):
    return _Pose(body, np.asarray(params, np.float64), per_axis).placed


def fit_maps(model, template, maps, size=None, per_axis_scale=False, robust=None,
             num_betas=10, max_iter=60, init=None, tol=1e-4, reuse=3, coarse=800,
             coarse_tol=1e-3, workers=1):
    """Fit SMPL's pose, betas, scale and translation to position maps.

    maps: (N, S, S, 3) metric maps (any units: image pixels, metres, ...) or
    :class:`posmap.EncodedMaps` (decoded first); ``per_axis_scale``: a scale per axis (maps
    whose per-axis box encoding was lost, as DenseBody's own predictions are); ``robust``:
    Huber threshold on each pixel's error (map units; outliers such as background bleed), None
    for least squares. ``init``: (pose (N, 72), betas (N, B), scale, translation) to start from
    instead of the built-in guess (lsq resample, Procrustes, joint chain, then a coarse fit to
    ``coarse`` spread lsq vertices). ``tol``: the Newton decrement (the loss a full
    Gauss-Newton step would still remove) relative to the loss at which a fit stops;
    ``reuse``: small steps between remakes of the Gauss-Newton matrix. ``workers``: processes
    that share the maps (forked, where the platform forks; one BLAS thread each).
    Returns a :class:`FitResult`; ``vertices`` are X = scale * V(pose, betas) + translation.
    """
    from .posmap import EncodedMaps
    if isinstance(maps, EncodedMaps):
        maps = maps.decode()
    m, _ = rs.checked_maps(maps, size)
    size = m.shape[1] if size is None else size
    mask = template.lookup(size).mask
    m = m.astype(np.float64)
    rs.check_finite_on(m, mask)
    if template.num_vertices != model.num_vertices:
        raise ValueError(f"the template has {template.num_vertices} vertices, the model "
                         f"{model.num_vertices}: not the same body")
    flat = np.ptp(m[:, mask], axis=1).max(axis=1) == 0          # (N,): one value everywhere
    if flat.any():
        raise ValueError(f"map {int(np.argmax(flat))} holds one value on the whole mask: no "
                         f"body to fit ({int(flat.sum())} of {len(m)} maps)")
    job = _FitJob(model, template, m, size, per_axis_scale, robust, num_betas, max_iter, init,
                  tol, reuse, coarse, coarse_tol)
    results = _run(job, len(m), workers)
    nj, nb, ns = job.body.nj, job.body.nb, job.ns
    params = np.array([r[0] for r in results]).reshape(len(m), -1)
    scale = params[:, 3 * nj + nb:3 * nj + nb + ns]
    return FitResult(params[:, :3 * nj], params[:, 3 * nj:3 * nj + nb],
                     scale if per_axis_scale else scale[:, 0], params[:, 3 * nj + nb + ns:],
                     np.array([_placed(job.body, p, per_axis_scale) for p in params]),
                     np.array([r[1] for r in results]), np.array([r[2] for r in results]),
                     np.array([r[3] for r in results]))


def _model_rows(model, template, size, num_betas):
    """(_Body, pixel _Rows) of a model and a template's lookup, kept in the template's cache
    (``template.derived``) for the next call with the same model and lookup (a training loop
    fits batch after batch)."""
    def make():
        body = _Body(model, num_betas)
        return body, _Rows.of_pixels(template, size, body)
    return template.derived(("fit", int(size), num_betas), size, make, also=model)


class _FitJob:
    """What every map's fit shares, made once (before workers fork): the model's buffers,
    the pixel rows, the lsq guess and the coarse stage's vertices."""

    def __init__(self, model, template, maps, size, per_axis, robust, num_betas, max_iter,
                 init, tol, reuse, coarse, coarse_tol):
        self.maps, self.per_axis, self.robust, self.init = maps, per_axis, robust, init
        self.max_iter, self.tol, self.reuse = max_iter, tol, reuse
        self.coarse, self.coarse_tol = coarse, coarse_tol
        self.body, self.pixels = body, pixels = _model_rows(model, template, size, num_betas)
        self.ns = 3 if per_axis else 1
        if init is None:
            self.guess = rs.resample_lsq(template, maps.astype(np.float32), size)
            self.known = rs.least_squares(template, size).determined
            # the coarse stage: spread determined vertices, weighted by their share of pixels
            weight = np.zeros(template.num_vertices)
            weight[pixels.vertices] = pixels.lumped
            self.coarse_ids = _spread_vertices(body, np.flatnonzero(self.known & (weight > 0)),
                                               coarse)
            self.coarse_rows = _Rows.of_vertices(self.coarse_ids, weight[self.coarse_ids], body)

    def solve(self, k):
        """(params, rms, iterations, converged) of map k."""
        nb = self.body.nb
        if self.init is None:
            pose0, s0, t0 = initial_guess(self.body, self.guess[k], self.known)
            betas0 = np.zeros(nb)
        else:
            pose0 = np.asarray(self.init[0][k], float)
            betas0 = np.asarray(self.init[1][k], float)[:nb]
            s0, t0 = self.init[2][k], np.asarray(self.init[3][k], float)
        params = np.concatenate([pose0, betas0,
                                 np.broadcast_to(np.asarray(s0, float), (self.ns,)), t0])
        it0 = 0
        if self.init is None and self.coarse:
            seen = self.coarse_rows.rows @ self.guess[k][self.coarse_ids].astype(np.float64)
            # a start for the full fit only: stops at the first step that gains under 1%
            params, _, it0, _ = _solve(_Residual(self.coarse_rows, seen), params,
                                       self.per_axis, self.max_iter, self.coarse_tol,
                                       self.reuse, slow_gain=0.01, slow_steps=1)
        residual = _Residual(self.pixels, self.maps[k].reshape(-1, 3)[self.pixels.pixel],
                             self.robust)
        params, rms, it, ok = _solve(residual, params, self.per_axis, self.max_iter, self.tol,
                                     self.reuse)
        return params, rms, it + it0, ok


def _run(job, n, workers):
    """Every map's fit, in order: here, or on ``workers`` forked processes, each with a
    contiguous share of the maps. Plain fork and a pipe of raw float64 rows (no pickles, no
    multiprocessing: its pool's exit hooks crash Blender 3.4 at quit when forked from it)."""
    import os
    workers = max(1, min(int(workers or 1), n))
    if workers == 1 or not hasattr(os, "fork"):
        return [job.solve(k) for k in range(n)]
    children = []
    try:
        for share in np.array_split(np.arange(n), workers):
            read_end, write_end = os.pipe()
            pid = os.fork()
            if pid == 0:                                  # the worker
                os.close(read_end)
                _work_share(job, share, write_end)        # never returns
            os.close(write_end)
            children.append((pid, read_end, share))
        results, errors = [], []
        for pid, read_end, share in children:
            with os.fdopen(read_end, "rb") as fh:
                data = fh.read()
            os.waitpid(pid, 0)
            if data[:1] != b"R":
                errors.append(data[1:].decode("utf-8", "replace") or "worker died")
                continue
            rows = np.frombuffer(data[1:], np.float64).reshape(len(share), -1)
            results += [(r[:-3].copy(), float(r[-3]), int(r[-2]), bool(r[-1])) for r in rows]
        children = []
    finally:
        for pid, read_end, _ in children:                # interrupted: leave no worker behind
            try:
                os.kill(pid, 9)
                os.waitpid(pid, 0)
            except OSError:
                pass
    if errors:
        raise RuntimeError(f"a fit worker failed: {errors[0]}")
    return results


def _work_share(job, share, write_end):
    import os
    code = 0
    try:
        from .blas import set_threads
        set_threads(1)
        rows = [np.concatenate([p, [rms, it, ok]]) for p, rms, it, ok in map(job.solve, share)]
        data = b"R" + np.array(rows, np.float64).tobytes()
    except BaseException as exc:                          # reported by the parent
        data, code = b"E" + f"{type(exc).__name__}: {exc}".encode(), 1
    try:
        with os.fdopen(write_end, "wb") as fh:
            fh.write(data)
    finally:
        os._exit(code)
