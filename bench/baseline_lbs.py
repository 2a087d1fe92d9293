"""The textbook NumPy translation of smplx's ``lbs`` (einsum everywhere), as a baseline."""
import numpy as np

from densebody_addon.core.lbs import rodrigues


class TextbookLBS:
    def __init__(self, model, dtype=np.float32):
        self.v_template = model.v_template.astype(dtype)
        self.shapedirs = model.shapedirs.astype(dtype)
        self.posedirs = model.posedirs.reshape(-1, model.posedirs.shape[2]).T.astype(dtype)
        self.J_regressor = model.J_regressor.astype(dtype)
        self.weights = model.weights.astype(dtype)
        self.parents = model.parents
        self.dtype = dtype

    def forward(self, pose, betas):
        n = pose.shape[0]
        v_shaped = self.v_template + np.einsum("bl,mkl->bmk", betas, self.shapedirs)
        joints = np.einsum("bik,ji->bjk", v_shaped, self.J_regressor)
        rot = rodrigues(pose.reshape(n, -1, 3).astype(self.dtype))
        feature = (rot[:, 1:] - np.eye(3, dtype=self.dtype)).reshape(n, -1)
        v_posed = v_shaped + (feature @ self.posedirs).reshape(n, -1, 3)
        num = len(self.parents)
        transforms = np.zeros((n, num, 4, 4), self.dtype)
        transforms[:, :, :3, :3] = rot
        transforms[:, :, 3, 3] = 1
        rel = joints.copy()
        rel[:, 1:] -= joints[:, self.parents[1:]]
        transforms[:, :, :3, 3] = rel
        chain = [transforms[:, 0]]
        for j in range(1, num):
            chain.append(chain[self.parents[j]] @ transforms[:, j])
        world = np.stack(chain, axis=1)
        posed_joints = world[:, :, :3, 3]
        rest = np.einsum("njab,njb->nja", world[:, :, :3, :3], joints)
        world[:, :, :3, 3] -= rest
        per_vertex = np.einsum("vj,njab->nvab", self.weights, world)
        homo = np.concatenate([v_posed, np.ones(v_posed.shape[:2] + (1,), self.dtype)], axis=2)
        verts = np.einsum("nvab,nvb->nva", per_vertex, homo)[..., :3]
        return verts, posed_joints
