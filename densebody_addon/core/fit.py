"""From UV position maps back to SMPL: pose, shape and placement fitted to the pixels.

A map is ``rows @ X`` with X = s * V(pose, betas) + t the placed SMPL body (:mod:`.posmap`), so
an SMPL body can be fitted to it by least squares over the covered pixels: 72 + 10 + 4 numbers
against tens of thousands of pixels average the noise of a prediction down, and give the
parameters as well as a mesh that is an SMPL mesh by construction.

- :func:`body_jacobian`: vertices and their analytic derivatives through the LBS (Rodrigues,
  the kinematic chain, shape and pose blend shapes, skinning).
- :func:`initial_guess`: from the ``lsq`` resample alone: scale, rotation and translation by
  Procrustes of the torso, then each joint's rotation along the chain from its own part.
- :func:`fit_maps`: Levenberg-Marquardt per map (Gauss-Newton steps, adaptive damping) on a
  spread subset of the covered pixels, then rounds on all of them; optional Huber loss.

Shapes: V vertices, J joints (24), B betas used (10), P = 3J + B + scale (1 or 3) + 3.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np

from .lbs import rodrigues, topological_order
from .uvmap import fit_similarity

__all__ = ["FitResult", "fit_maps", "body_jacobian", "initial_guess", "rodrigues_derivative"]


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
        pd = model.posedirs[ids]                                         # (V, 3, 9(J-1))
        self.posedirs_flat = np.ascontiguousarray(pd.reshape(nv * 3, -1))
        self.posedirs_by_joint = np.ascontiguousarray(
            pd.reshape(nv * 3, nj - 1, 9).transpose(1, 0, 2))            # (J-1, 3V, 9)
        self.weights = np.ascontiguousarray(model.weights[ids])          # (V, J)
        self.subtree_weights_t = np.ascontiguousarray((self.weights @ self.subtree.T).T)

    def subset(self, vertices):
        return _Body(self.model, self.nb, vertices)


def body_jacobian(body: "_Body", pose, betas, with_jacobian=True, blend_terms=True):
    """Vertices (V, 3) of one body and dV/d(pose, betas) (V, 3, 3J + B) (or None).
    ``blend_terms=False`` leaves the pose correctives' share out of the derivatives (a third
    of their cost, a small part of their value: good enough to steer the first rounds)."""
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
    world_r = np.empty_like(rot)
    world_j = np.empty_like(joints)
    for j in body.order:
        p = body.parents[j]
        if p < 0:
            world_r[j], world_j[j] = rot[j], joints[j]
        else:
            world_r[j] = world_r[p] @ rot[j]
            world_j[j] = world_j[p] + world_r[p] @ (joints[j] - joints[p])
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
    if blend_terms:
        dfeat = d_rot[1:].reshape(nj - 1, 9, 3)                           # (J-1, 9, 3c)
        dpoints = body.posedirs_by_joint @ dfeat                          # (J-1, 3V, 3c)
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


class _PixelData:
    """Covered pixels of a lookup (or a spread subset): their triangles' corners and weights,
    over only the vertices they touch (``body``: the model restricted to those)."""

    def __init__(self, template, size, sample, body):
        table = template.lookup(size)
        keep = np.arange(len(table.pixel))
        if sample is not None and sample < len(keep):
            keep = np.unique(np.linspace(0, len(keep) - 1, sample).astype(np.int64))
        self.pixel = table.pixel[keep]
        corners = template.faces[table.face[keep]]
        self.vertices, local = np.unique(corners, return_inverse=True)
        self.corners = local.reshape(corners.shape)
        self.bary = table.bary[keep].astype(np.float64)
        self.body = body.subset(self.vertices)

    def predict(self, x):
        """Pixel values (K, 3) of vertex positions x (V', 3) of ``self.vertices``."""
        b, c = self.bary, self.corners
        return (b[:, 0, None] * x[c[:, 0]] + b[:, 1, None] * x[c[:, 1]]
                + b[:, 2, None] * x[c[:, 2]])

    def bind(self, flat_map, robust):
        """A view of these pixels holding one map's values (maps are fitted on threads)."""
        bound = copy.copy(self)
        bound.target = flat_map[self.pixel]
        bound.robust = robust
        bound.size = bound.target.size
        bound.energy = float(np.sum(bound.target * bound.target))
        return bound

    def evaluate(self, placed):
        """(loss, state) of placed vertices (V', 3): squared or Huber residuals of the pixels."""
        r = self.predict(placed) - self.target
        if self.robust is None:
            return float(np.sum(r * r)), (r, None)
        a, k = np.abs(r), self.robust
        w = np.where(a <= k, 1.0, k / np.maximum(a, 1e-300))
        return float(np.sum(np.where(a <= k, r * r, 2 * k * a - k * k))), (r, w)

    def gradient(self, jac, state):
        return self.normal(jac, state)[1]

    def normal(self, jac, state, chunk=4000):
        """J^T W J (P, P) and J^T W r (P,) of the pixels, from vertex derivatives (V', 3, P)
        and the state of :meth:`evaluate`, in chunks of pixels."""
        res, weights = state
        npar = jac.shape[2]
        h, g = np.zeros((npar, npar)), np.zeros(npar)
        b, c = self.bary, self.corners
        for a in range(0, len(self.pixel), chunk):
            sl = slice(a, a + chunk)
            jp = (b[sl, 0, None, None] * jac[c[sl, 0]] + b[sl, 1, None, None] * jac[c[sl, 1]]
                  + b[sl, 2, None, None] * jac[c[sl, 2]]).reshape(-1, npar)
            r = res[sl].reshape(-1)
            if weights is not None:
                w = weights[sl].reshape(-1)
                h += jp.T @ (jp * w[:, None])
                g += jp.T @ (r * w)
            else:
                h += jp.T @ jp
                g += jp.T @ r
        return h, g

class _NormalData:
    """Every covered pixel at once, least squares only: with R the pixel rows (K, V), the
    Gauss-Newton matrix is sum_c J_c^T N J_c with N = R^T R (V, V) made once, so a round costs
    sparse products with the vertices instead of a pass of the Jacobian over every pixel.
    Residuals themselves are R X - m (exact to the last bit near a perfect fit)."""

    def __init__(self, template, size, body):
        import scipy.sparse as sp
        table = template.lookup(size)
        # only the vertices some covered pixel touches (the others do not enter the loss)
        self.vertices, local = np.unique(template.faces[table.face], return_inverse=True)
        nv = len(self.vertices)
        self.rows = sp.csr_matrix((table.bary.astype(np.float64).ravel(),
                                   (np.repeat(np.arange(len(table.pixel)), 3), local.ravel())),
                                  shape=(len(table.pixel), nv))
        self.rows_t = self.rows.T.tocsr()
        self.normal_matrix = (self.rows_t @ self.rows).tocsr()
        self.pixel = table.pixel
        self.body = body.subset(self.vertices)

    def bind(self, flat_map, robust):
        bound = copy.copy(self)
        bound.target = flat_map[self.pixel]
        bound.energy = float(np.sum(bound.target * bound.target))
        bound.size = bound.target.size
        return bound

    def evaluate(self, placed):
        r = self.rows @ placed - self.target
        return float(np.sum(r * r)), r

    def gradient(self, jac, res):
        back = self.rows_t @ res                                          # (V, 3)
        return np.einsum("vcp,vc->p", jac, back)

    def normal(self, jac, res):
        npar = jac.shape[2]
        h, g = np.zeros((npar, npar)), np.zeros(npar)
        back = self.rows_t @ res                                          # (V, 3)
        for c in range(3):
            jc = np.ascontiguousarray(jac[:, c, :])
            h += jc.T @ (self.normal_matrix @ jc)
            g += jc.T @ back[:, c]
        return h, g


def _placed_jacobian(body, params, per_axis, with_jacobian=True, blend_terms=True):
    nj, nb = body.nj, body.nb
    pose, betas = params[:3 * nj], params[3 * nj:3 * nj + nb]
    k = 3 * nj + nb
    ns = 3 if per_axis else 1
    scale = params[k:k + ns]
    trans = params[k + ns:k + ns + 3]
    verts, jac = body_jacobian(body, pose, betas, with_jacobian, blend_terms)
    placed = verts * scale + trans
    if not with_jacobian:
        return placed, None
    full = np.zeros((len(verts), 3, len(params)))
    full[:, :, :k] = jac * (scale[:, None] if per_axis else scale)[None]
    if per_axis:
        for c in range(3):
            full[:, c, k + c] = verts[:, c]
    else:
        full[:, :, k] = verts
    full[:, :, k + ns:k + ns + 3] = np.eye(3)[None]
    return placed, full


def _lm(data, params, per_axis, max_iter, tol, reuse=1, exact=True):
    """Levenberg-Marquardt on one map's pixels ``data`` (bound to the map); returns (params,
    rms, iterations, converged). Damping: Marquardt's scaled diagonal, down 10x after a step
    that lowers the loss, up 10x until one does; stops when the loss falls by less than
    ``tol`` (relative).

    Cheap rounds first: the Jacobian leaves out the pose correctives' share and is kept for
    ``reuse`` rounds (only the gradient is remade from the new residuals). A failed step remakes
    it; so does convergence, and with ``exact`` the rounds go on with the exact Jacobian until
    they converge with a fresh one: the end point is a true stationary point."""
    body = data.body
    lam = 1e-4
    full = exact and reuse == 1           # steered exactly from the start
    placed, jac = _placed_jacobian(body, params, per_axis, blend_terms=full)
    loss, state = data.evaluate(placed)
    converged = False
    it, gain = 0, np.inf
    fresh, h = True, None
    for it in range(1, max_iter + 1):
        if fresh or h is None:
            h, g = data.normal(jac, state)
        else:
            g = data.gradient(jac, state)
        diag = np.maximum(np.diag(h), 1e-12 * max(np.diag(h).max(), 1e-300))
        improved = False
        for _ in range(12):
            try:
                step = np.linalg.solve(h + lam * np.diag(diag), -g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            trial = params + step
            placed_t, _ = _placed_jacobian(body, trial, per_axis, with_jacobian=False)
            loss_t, state_t = data.evaluate(placed_t)
            if loss_t < loss:
                improved = True
                break
            lam *= 10
        if not improved:
            if not fresh or (exact and not full):   # stale or inexact: remake, try again
                full = full or exact
                placed, jac = _placed_jacobian(body, params, per_axis, blend_terms=full)
                fresh = True
                continue
            converged = True      # no step lowers the loss: a minimum (to rounding)
            break
        gain = (loss - loss_t) / max(loss, 1e-300)
        params, loss, state = trial, loss_t, state_t
        lam = max(lam / 10, 1e-12)
        done = gain < tol or loss <= 1e-24 * data.energy   # no more to gain, or an exact fit
        if done and fresh and (full or not exact):
            converged = True
            break
        if done and exact:
            full = True
        fresh = done or it % reuse == 0
        if fresh:
            placed, jac = _placed_jacobian(body, params, per_axis, blend_terms=full)
    # out of rounds but nearly stationary (the last step gained < 0.01%): converged too
    return params, float(np.sqrt(loss / max(data.size, 1))), it, converged or gain < 1e-4


# covered pixels of the rounds before the ones on every pixel: one cheap stage, then every
# pixel through the normal matrix (measured: a 6,000-pixel middle stage cost 1.5x for nothing)
STAGES = (1500,)


def fit_maps(model, template, maps, size=None, per_axis_scale=False, robust=None,
             num_betas=10, stages=STAGES, max_iter=40, polish=14, init=None, tol=1e-9,
             threads=None):
    """Fit SMPL's pose, betas, scale and translation to position maps.

    maps: (N, S, S, 3) metric maps (any units: image pixels, metres, ...) or
    :class:`posmap.EncodedMaps` (decoded first); ``per_axis_scale``: a scale per axis (maps
    whose per-axis box encoding was lost, as DenseBody's own predictions are); ``robust``:
    Huber threshold in map units (outliers such as background bleed), None for least squares;
    ``stages``: covered pixels (spread over the layout) of the first rounds, after which up to
    ``polish`` rounds use them all. ``init``: (pose (N, 72), betas (N, B), scale, translation)
    to start from instead of the built-in guess (lsq resample, Procrustes, joint chain).
    ``threads``: maps fitted at once on threads (default 1: measured here, two threads ran
    1.5x slower than one, NumPy's small operations holding the GIL and BLAS on both cores).
    Returns a :class:`FitResult`; ``vertices`` are X = scale * V(pose, betas) + translation.
    """
    from .posmap import EncodedMaps
    if isinstance(maps, EncodedMaps):
        maps = maps.decode()
    m = np.asarray(maps, np.float64)
    if m.ndim == 3:
        m = m[None]
    if m.ndim != 4 or m.shape[3] != 3 or m.shape[1] != m.shape[2]:
        raise ValueError(f"maps have shape {np.shape(maps)}; expected (N, S, S, 3)")
    size = m.shape[1] if size is None else size
    if m.shape[1] != size:
        raise ValueError(f"maps are {m.shape[1]}x{m.shape[2]}, expected {size}x{size}")
    if template.num_vertices != model.num_vertices:
        raise ValueError(f"the template has {template.num_vertices} vertices, the model "
                         f"{model.num_vertices}: not the same body")
    if not np.all(np.isfinite(m)):
        raise ValueError("maps hold NaN or inf values")
    body = _Body(model, num_betas)
    rounds = [(_PixelData(template, size, k, body), max_iter) for k in stages]
    rounds.append((_PixelData(template, size, None, body) if robust is not None else
                   _NormalData(template, size, body), polish))
    nj, nb = body.nj, body.nb
    ns = 3 if per_axis_scale else 1
    n = len(m)
    out = {k: [] for k in ("pose", "betas", "scale", "trans", "verts", "rms", "it", "ok")}
    if init is None:
        from . import resample as rs
        guess = template.resample(m.astype(np.float32), size, method="lsq")
        known = template._least_squares(size, rs.EXACT_LAM).determined
    def one(k):
        flat = m[k].reshape(-1, 3)
        if init is None:
            pose0, s0, t0 = initial_guess(body, guess[k], known)
            betas0 = np.zeros(nb)
        else:
            pose0, betas0 = np.asarray(init[0][k], float), np.asarray(init[1][k], float)[:nb]
            s0, t0 = init[2][k], np.asarray(init[3][k], float)
        params = np.concatenate([pose0, betas0, np.broadcast_to(np.asarray(s0, float),
                                                                  (ns,)), t0])
        total = 0
        for data, iters in rounds:
            params, rms, it, ok = _lm(data.bind(flat, robust), params, per_axis_scale,
                                      iters, tol, reuse=1 if data is rounds[0][0] else 4,
                                      exact=data is rounds[-1][0])
            total += it
        return params, rms, total, ok

    workers = 1 if threads is None else max(1, min(n, int(threads)))
    if workers > 1:
        from concurrent.futures import ThreadPoolExecutor
        with ThreadPoolExecutor(workers) as pool:
            results = list(pool.map(one, range(n)))
    else:
        results = [one(k) for k in range(n)]
    for params, rms, total, ok in results:
        placed, _ = _placed_jacobian(body, params, per_axis_scale, with_jacobian=False)
        out["pose"].append(params[:3 * nj])
        out["betas"].append(params[3 * nj:3 * nj + nb])
        sc = params[3 * nj + nb:3 * nj + nb + ns]
        out["scale"].append(sc if per_axis_scale else sc[0])
        out["trans"].append(params[3 * nj + nb + ns:])
        out["verts"].append(placed)
        out["rms"].append(rms)
        out["it"].append(total)
        out["ok"].append(ok)
    return FitResult(np.array(out["pose"]), np.array(out["betas"]), np.array(out["scale"]),
                     np.array(out["trans"]), np.array(out["verts"]), np.array(out["rms"]),
                     np.array(out["it"]), np.array(out["ok"]))
