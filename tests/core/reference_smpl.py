"""A slow SMPL forward pass written straight from the equations, for comparison only.

Per-vertex loops, float64, rotations from the matrix exponential of the cross-product matrix
(scipy), so it shares no code with densebody_addon.core.lbs.
"""
import numpy as np
from scipy.linalg import expm


def skew(r):
    return np.array([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]], dtype=float)


def rotation(r):
    return expm(skew(np.asarray(r, float)))


def forward(model, pose, betas):
    """pose (72,), betas (B,) -> vertices (V, 3), joints (24, 3)."""
    nv, nj = model.num_vertices, model.num_joints
    betas = np.concatenate([betas, np.zeros(model.num_betas - len(betas))])
    v_shaped = np.empty((nv, 3))
    for i in range(nv):
        v_shaped[i] = model.v_template[i] + model.shapedirs[i] @ betas
    joints = np.zeros((nj, 3))
    for j in range(nj):
        for i in np.flatnonzero(model.J_regressor[j]):
            joints[j] += model.J_regressor[j, i] * v_shaped[i]
    rots = [rotation(pose[3 * j:3 * j + 3]) for j in range(nj)]
    feature = np.concatenate([(rots[j] - np.eye(3)).ravel() for j in range(1, nj)])
    v_posed = np.empty((nv, 3))
    for i in range(nv):
        v_posed[i] = v_shaped[i] + model.posedirs[i] @ feature
    world = [None] * nj
    for j in range(nj):  # SMPL's parents come before their children
        local = np.eye(4)
        local[:3, :3] = rots[j]
        parent = model.parents[j]
        local[:3, 3] = joints[j] - (joints[parent] if parent >= 0 else 0)
        world[j] = local if parent < 0 else world[parent] @ local
    skinning = []
    for j in range(nj):
        rest = np.eye(4)
        rest[:3, 3] = -joints[j]
        skinning.append(world[j] @ rest)
    verts = np.empty((nv, 3))
    for i in range(nv):
        m = sum(model.weights[i, j] * skinning[j] for j in range(nj))
        verts[i] = (m @ np.append(v_posed[i], 1.0))[:3]
    return verts, np.array([w[:3, 3] for w in world])
