"""Linear blend skinning for SMPL-style models, in NumPy.

Small pure functions, batched over a leading dimension N. Shapes use
V vertices, J joints, B shape coefficients, P = 9 * (J - 1) pose-corrective coefficients.
"""
from __future__ import annotations

import numpy as np

__all__ = ["rodrigues", "as_rotation_matrices", "topological_order", "rigid_transforms",
           "blend_shapes", "skin", "lbs"]


def rodrigues(axis_angle: np.ndarray) -> np.ndarray:
    """Rotation matrices of axis-angle vectors.

    axis_angle: (..., 3). Returns (..., 3, 3) in the same float dtype.

    R = I + a K + b K^2 with K the cross-product matrix of the *unnormalised* vector,
    a = sin(t)/t and b = (1 - cos t)/t^2 written through ``sinc``: exact at t = 0 (no epsilon),
    smooth everywhere, and right at t = pi and 2 pi.
    """
    r = np.asarray(axis_angle)
    dtype = r.dtype if r.dtype in (np.float32, np.float64) else np.float64
    r64 = r.astype(np.float64)
    theta = np.sqrt(np.sum(r64 * r64, axis=-1))
    a = np.sinc(theta / np.pi)
    b = 0.5 * np.sinc(theta / (2.0 * np.pi)) ** 2
    x, y, z = r64[..., 0], r64[..., 1], r64[..., 2]
    zero = np.zeros_like(x)
    k = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=-1).reshape(r.shape[:-1] + (3, 3))
    rot = np.eye(3) + a[..., None, None] * k + b[..., None, None] * (k @ k)
    return rot.astype(dtype, copy=False)


def as_rotation_matrices(pose: np.ndarray, num_joints: int, dtype=np.float32) -> np.ndarray:
    """Per-joint rotation matrices from any accepted pose layout.

    pose: (N, J*3) or (N, J, 3) axis-angle, (N, J, 3, 3) rotation matrices, or one of these
    without the batch axis. Returns (N, J, 3, 3) of ``dtype``.
    """
    p = np.asarray(pose, dtype=np.float64 if dtype == np.float64 else None)
    if p.dtype not in (np.float32, np.float64):
        p = p.astype(np.float64)
    if p.shape[-2:] == (3, 3) and p.ndim >= 3 and p.shape[-3] == num_joints:
        mats = p.reshape((-1, num_joints, 3, 3))
        return mats.astype(dtype, copy=False)
    if p.shape[-1] == num_joints * 3:
        p = p.reshape(p.shape[:-1] + (num_joints, 3))
    if p.shape[-2:] != (num_joints, 3):
        raise ValueError(
            f"pose has shape {np.shape(pose)}; expected (N, {num_joints * 3}), "
            f"(N, {num_joints}, 3) or (N, {num_joints}, 3, 3)")
    return rodrigues(p.reshape((-1, num_joints, 3)).astype(dtype, copy=False))


def topological_order(parents: np.ndarray) -> np.ndarray:
    """Joint indices ordered so that every parent comes before its children.

    parents: (J,) with -1 for the root. Raises ValueError when it is not a single tree.
    """
    parents = np.asarray(parents)
    num = len(parents)
    roots = np.flatnonzero(parents < 0)
    if len(roots) != 1:
        raise ValueError(f"kinematic tree must have exactly one root, found {len(roots)}")
    if np.any(parents >= num):
        raise ValueError(f"parent index out of range 0..{num - 1}: {parents.tolist()}")
    order, seen = [int(roots[0])], {int(roots[0])}
    frontier = order[:]
    while frontier:
        frontier = [j for j in range(num) if parents[j] in frontier and j not in seen]
        order += frontier
        seen.update(frontier)
    if len(order) != num:
        missing = sorted(set(range(num)) - seen)
        raise ValueError(f"joints {missing} are not connected to the root (cycle?)")
    return np.asarray(order)


def rigid_transforms(rot: np.ndarray, joints: np.ndarray, parents: np.ndarray,
                     order: np.ndarray | None = None):
    """World transforms of the kinematic chain.

    rot: (N, J, 3, 3) local rotations; joints: (N, J, 3) rest joint locations;
    parents: (J,). Returns ``(posed_joints (N, J, 3), skinning (N, J, 3, 4))`` where
    ``skinning[:, j]`` maps a rest-pose point to its posed location under joint j.
    """
    n, num = rot.shape[:2]
    order = topological_order(parents) if order is None else order
    rel = joints.copy()
    nonroot = parents >= 0
    rel[:, nonroot] -= joints[:, parents[nonroot]]
    world_r = np.empty_like(rot)
    world_t = np.empty_like(joints)
    for j in order:
        p = parents[j]
        if p < 0:
            world_r[:, j] = rot[:, j]
            world_t[:, j] = rel[:, j]
        else:
            world_r[:, j] = world_r[:, p] @ rot[:, j]
            world_t[:, j] = world_t[:, p] + np.einsum("nab,nb->na", world_r[:, p], rel[:, j])
    skinning = np.empty((n, num, 3, 4), dtype=rot.dtype)
    skinning[..., :3] = world_r
    skinning[..., 3] = world_t - np.einsum("njab,njb->nja", world_r, joints)
    return world_t, skinning


def blend_shapes(coeffs: np.ndarray, template: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """template + coeffs @ dirs.

    coeffs: (N, K); template: (D,); dirs: (K, D). Returns (N, D).
    """
    out = coeffs @ dirs
    out += template
    return out


def skin(weights_t: np.ndarray, skinning: np.ndarray, points_cv: np.ndarray,
         chunk: int = 8) -> np.ndarray:
    """Linear blend skinning in component-major layout.

    weights_t: (J, V) transposed LBS weights; skinning: (N, J, 3, 4);
    points_cv: (N, 3, V) rest-pose points. Returns (N, V, 3).

    Per-vertex transforms are one matrix product (12 n, J) @ (J, V) per chunk of n bodies; the
    affine map is then applied on contiguous (n, V) rows. Chunks keep those rows in cache,
    which is what bounds this step (memory traffic, not arithmetic).
    """
    n, num = skinning.shape[:2]
    nv = weights_t.shape[1]
    rows = np.ascontiguousarray(skinning.reshape(n, num, 12).transpose(0, 2, 1))
    out = np.empty((n, nv, 3), dtype=skinning.dtype)
    chunk = max(1, min(chunk, n))
    per_vertex = np.empty((chunk * 12, nv), dtype=skinning.dtype)
    linear = np.empty((chunk, 3, nv), dtype=skinning.dtype)
    for s in range(0, n, chunk):
        k = min(n, s + chunk) - s
        pv = np.matmul(rows[s:s + k].reshape(k * 12, num), weights_t, out=per_vertex[:k * 12])
        pv = pv.reshape(k, 3, 4, nv)
        np.einsum("nckv,nkv->ncv", pv[:, :, :3], points_cv[s:s + k], out=linear[:k])
        np.add(linear[:k], pv[:, :, 3], out=out[s:s + k].transpose(0, 2, 1))
    return out


def lbs(betas, rot, template_cv, dirs_cv, joint_template, joint_dirs, parents, weights_t,
        pose_correctives=True, order=None):
    """The SMPL forward pass on prepared buffers.

    betas: (N, B) (all B of them); rot: (N, J, 3, 3); template_cv: (3V,) rest template, component-major;
    dirs_cv: (B + P, 3V) shape directions then pose correctives, component-major;
    joint_template: (J*3,) regressed rest joints; joint_dirs: (B, J*3) joint regressor applied to
    the shape directions; parents: (J,); weights_t: (J, V).
    Returns ``(vertices (N, V, 3), joints (N, J, 3))``, joints being the posed kinematic joints.
    """
    n, num = rot.shape[:2]
    nb = betas.shape[1]
    joints = (joint_template + betas @ joint_dirs).reshape(n, num, 3)
    if pose_correctives:
        feat = (rot[:, 1:] - np.eye(3, dtype=rot.dtype)).reshape(n, -1)
        points = blend_shapes(np.concatenate([betas, feat], axis=1), template_cv, dirs_cv)
    else:
        points = blend_shapes(betas, template_cv, dirs_cv[:nb])
    posed_joints, skinning = rigid_transforms(rot, joints, parents, order)
    verts = skin(weights_t, skinning, points.reshape(n, 3, -1))
    return verts, posed_joints
