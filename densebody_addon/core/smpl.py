"""SMPL model files and the body model built on them.

Reads the official ``basicModel_*_lbs_10_207_0_v1.*.pkl`` files, HMR's
``neutral_smpl_with_cocoplus_reg.pkl``, smplx-style ``SMPL_*.npz`` and our own pickle-free
``.npz`` (:meth:`SMPLModel.save_npz`). Pickles go through :mod:`.pickles` (allow-list, no
chumpy or scipy needed). Every array is checked; a problem raises :class:`ModelFileError`
naming the file, the key, what was expected and what was found.
"""
from __future__ import annotations

import os
import zipfile
from dataclasses import dataclass, field

import numpy as np

from . import lbs, pickles
from .files import zip_bomb

__all__ = ["JOINT_NAMES", "LSP_NAMES", "COCOPLUS_NAMES", "ModelFileError", "SMPLModel",
           "SMPLOutput", "load_model", "read_model_arrays"]

JOINT_NAMES = ("Pelvis", "L_Hip", "R_Hip", "Spine1", "L_Knee", "R_Knee", "Spine2", "L_Ankle",
               "R_Ankle", "Spine3", "L_Foot", "R_Foot", "Neck", "L_Collar", "R_Collar", "Head",
               "L_Shoulder", "R_Shoulder", "L_Elbow", "R_Elbow", "L_Wrist", "R_Wrist", "L_Hand",
               "R_Hand")
SMPL_PARENTS = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21)
LSP_NAMES = ("R_Ankle", "R_Knee", "R_Hip", "L_Hip", "L_Knee", "L_Ankle", "R_Wrist", "R_Elbow",
             "R_Shoulder", "L_Shoulder", "L_Elbow", "L_Wrist", "Neck", "Head_Top")
COCOPLUS_NAMES = LSP_NAMES + ("Nose", "L_Eye", "R_Eye", "L_Ear", "R_Ear")
NPZ_FORMAT = "densebody-smpl-1"
_ROW_SUM_TOL = 1e-2
# the largest magnitude a real model file's arrays hold, with a wide margin: SMPL's rest body
# lies within 1.5 m of its origin (1,500 in millimetres), its directions and regressor weights
# within +-1 (+-1,000 in millimetres)
_VALUE_MAX = {"v_template": 1e4, "shapedirs": 1e4, "posedirs": 1e4,
              "J_regressor": 100.0, "weights": 100.0, "cocoplus_regressor": 100.0}


class ModelFileError(ValueError):
    """A model file that cannot be used as it is; the message says where and why."""


def _npz_arrays(path: str) -> dict:
    """Arrays of an .npz; object members go through the restricted unpickler, not np.load."""
    out = {}
    try:
        zf = zipfile.ZipFile(path)
    except zipfile.BadZipFile as exc:
        raise ModelFileError(f"{path}: not an .npz archive ({exc})") from exc
    with zf:
        for info in zf.infolist():
            member = info.filename
            key = member[:-4] if member.endswith(".npy") else member
            bomb = zip_bomb(info)
            if bomb:
                raise ModelFileError(f"{path}: key '{key}': expected an array, found {bomb}")
            with zf.open(member) as fh:
                version = np.lib.format.read_magic(fh)
                read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                               else np.lib.format.read_array_header_2_0)
                _, _, dtype = read_header(fh)
                if dtype.hasobject:
                    out[key] = pickles.loads(fh.read(), f"{path}[{key}]")
                    continue
            with zf.open(member) as fh:
                out[key] = np.lib.format.read_array(fh, allow_pickle=False)
    return out


def read_model_arrays(path) -> dict:
    """The raw key -> value dict of a model file (.pkl or .npz), without checks."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ModelFileError(f"{path}: no such file")
    with open(path, "rb") as fh:
        head = fh.read(4)
    try:
        if head.startswith(b"PK"):
            return _npz_arrays(path)
        data = pickles.load(path)
    except pickles.UnsafePickleError as exc:
        raise ModelFileError(str(exc)) from exc
    except ModelFileError:
        raise
    except Exception as exc:
        raise ModelFileError(f"{path}: not a model pickle or .npz ({exc})") from exc
    if not isinstance(data, dict):
        raise ModelFileError(f"{path}: expected a dict of model arrays, found {type(data).__name__}")
    return data


class _Checker:
    """Turns raw model arrays into checked float64/int64 arrays, with file-and-key errors."""

    def __init__(self, path: str, raw: dict):
        self.path, self.raw = path, raw

    def fail(self, key, expected, found):
        raise ModelFileError(f"{self.path}: key '{key}': expected {expected}, found {found}")

    def get(self, key, required=True):
        if key not in self.raw:
            if required:
                self.fail(key, "this key to be present",
                          f"keys {sorted(str(k) for k in self.raw)}")
            return None
        value = self.raw[key]
        if isinstance(value, (list, tuple)):
            _small_nesting(self, key, value)
        try:
            arr = np.asarray(value)
        except Exception:  # pragma: no cover - defensive
            self.fail(key, "an array", type(value).__name__)
        if arr.dtype.hasobject or arr.dtype.kind not in "biuf":
            self.fail(key, "a numeric array", f"dtype {arr.dtype}")
        if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
            self.fail(key, "finite values", f"{int(np.sum(~np.isfinite(arr)))} NaN/inf entries")
        if key in _VALUE_MAX and arr.size:
            # a body near the origin in metres, centimetres or millimetres; far beyond that,
            # float32 (the LBS buffers) loses the body to rounding or overflows, and no real
            # model file holds it
            biggest = float(np.max(np.abs(arr)))
            if biggest > _VALUE_MAX[key]:
                self.fail(key, f"values within +-{_VALUE_MAX[key]:g} (a body in metres, "
                          "centimetres or millimetres, near its origin)", f"{biggest:.4g}")
        return arr

    def matrix(self, key, rows, cols, required=True):
        """A (rows, cols) matrix; a (cols, rows) one is transposed (files vary)."""
        arr = self.get(key, required)
        if arr is None:
            return None
        if arr.ndim == 2 and arr.shape[0] == cols and arr.shape[1] != cols and (
                rows is None or arr.shape[1] == rows):
            arr = arr.T
        if arr.ndim != 2 or (rows is not None and arr.shape[0] != rows) or arr.shape[1] != cols:
            self.fail(key, f"shape ({rows if rows is not None else 'K'}, {cols})", arr.shape)
        return arr.astype(np.float64)

    def dirs(self, key, num_vertices, count=None):
        arr = self.get(key).astype(np.float64)
        if arr.ndim == 2 and arr.shape[0] == num_vertices * 3:
            arr = arr.reshape(num_vertices, 3, -1)
        if arr.ndim != 3 or arr.shape[:2] != (num_vertices, 3) or (
                count is not None and arr.shape[2] != count):
            self.fail(key, f"shape ({num_vertices}, 3, {count if count else 'K'})", arr.shape)
        return arr

    def row_sums(self, key, arr):
        sums = arr.sum(axis=1)
        bad = np.flatnonzero(np.abs(sums - 1.0) > _ROW_SUM_TOL)
        if len(bad):
            self.fail(key, "rows that sum to 1", f"row {bad[0]} sums to {sums[bad[0]]:.4f} "
                      f"({len(bad)} such rows)")


def _small_nesting(check: _Checker, key, value, budget: int = 10 ** 8) -> None:
    """A list (not an array) read as an array: at most ``budget`` numbers in all, counted
    without building it and each shared list once (lists that hold one list twice, 30 deep,
    are 2^30 numbers in 31 lists)."""
    count, opened, stack = {}, set(), [(value, False)]
    while stack:
        node, children_done = stack.pop()
        if id(node) in count:
            continue
        if not children_done:
            if id(node) in opened:        # a list that holds itself
                check.fail(key, "an array", "a list that holds itself")
            opened.add(id(node))
            stack.append((node, True))
            stack.extend((c, False) for c in node
                         if isinstance(c, (list, tuple)) and id(c) not in count)
            continue
        count[id(node)] = sum(count.get(id(c), 1) if isinstance(c, (list, tuple)) else 1
                              for c in node)
        if count[id(node)] > budget:
            check.fail(key, f"an array of at most {budget:,} numbers", "a list of more")


def _parents_from_kintree(check: _Checker, num_joints: int) -> np.ndarray:
    if "kintree_table" in check.raw:
        table = check.get("kintree_table").astype(np.int64)
        if table.ndim != 2 or table.shape != (2, num_joints):
            check.fail("kintree_table", f"shape (2, {num_joints})", table.shape)
        parents = table[0].copy()
        if np.any(table[1] != np.arange(num_joints)):
            # Row 1 names the joints; put parents in joint-index order.
            order = np.argsort(table[1])
            parents = parents[order]
    else:
        parents = check.get("parents").astype(np.int64).reshape(-1)
        if len(parents) != num_joints:
            check.fail("parents", f"{num_joints} entries (one per joint)", len(parents))
    parents[(parents < 0) | (parents >= num_joints)] = -1
    try:
        lbs.topological_order(parents)
    except ValueError as exc:
        check.fail("kintree_table", "a tree with one root", f"{exc}; parents {parents.tolist()}")
    return parents


@dataclass
class SMPLOutput:
    vertices: np.ndarray   # (N, V, 3)
    joints: np.ndarray     # (N, J, 3) posed kinematic joints (SMPL's J_transformed)


def _flush_subnormals(flat, block: int = 1 << 16) -> None:
    """Values of ``flat`` (a contiguous 1-D float array) below its dtype's smallest normal
    number set to 0, in place, a cache-sized block at a time (the model's 17 MB of
    directions in one pass instead of three)."""
    tiny = np.finfo(flat.dtype).tiny
    scratch = np.empty(min(block, flat.size), flat.dtype)
    for a in range(0, flat.size, block):
        part = flat[a:a + block]
        s = np.abs(part, out=scratch[:part.size])
        small = s < tiny
        if small.any():
            part[small] = 0


@dataclass
class SMPLModel:
    """The buffers of an SMPL-style model (float64 masters) and its forward pass."""

    v_template: np.ndarray           # (V, 3)
    shapedirs: np.ndarray            # (V, 3, B)
    posedirs: np.ndarray             # (V, 3, 9 * (J - 1))
    J_regressor: np.ndarray          # (J, V) dense
    weights: np.ndarray              # (V, J)
    parents: np.ndarray              # (J,) -1 for the root
    faces: np.ndarray                # (F, 3) int64
    regressors: dict = field(default_factory=dict)   # name -> (K, V); "cocoplus" when present
    source: str = ""
    _buffers: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def num_vertices(self) -> int:
        return self.v_template.shape[0]

    @property
    def num_joints(self) -> int:
        return self.J_regressor.shape[0]

    @property
    def num_betas(self) -> int:
        return self.shapedirs.shape[2]

    def rest_joints(self, betas=None) -> np.ndarray:
        """Regressed rest-pose joints (J, 3) of the shaped template (mean shape by default)."""
        v = self.v_template
        if betas is not None:
            b = np.asarray(betas, np.float64).reshape(-1)
            v = v + self.shapedirs[:, :, :len(b)] @ b
        return self.J_regressor @ v

    def _prepared(self, dtype):
        """Component-major buffers in ``dtype``, made once per dtype.

        Values below the dtype's smallest normal number are flushed to zero: subnormal
        floats make the blend-shape product tens of times slower.
        """
        key = np.dtype(dtype).name
        if key not in self._buffers:
            nv, nb = self.num_vertices, self.num_betas
            # (B + P, 3, V) filled from the (V, 3, K) directions in one strided cast each
            dirs = np.empty((nb + self.posedirs.shape[2], 3, nv), dtype)
            dirs[:nb] = self.shapedirs.transpose(2, 1, 0)
            dirs[nb:] = self.posedirs.transpose(2, 1, 0)
            joint_dirs = np.einsum("jv,vck->kjc", self.J_regressor, self.shapedirs)
            buffers = dict(
                template_cv=self.v_template.T.reshape(-1).astype(dtype),
                dirs_cv=dirs.reshape(len(dirs), 3 * nv),
                joint_template=(self.J_regressor @ self.v_template).reshape(-1).astype(dtype),
                joint_dirs=np.ascontiguousarray(joint_dirs.reshape(nb, -1), dtype),
                weights_t=np.ascontiguousarray(self.weights.T, dtype=dtype),
                order=lbs.topological_order(self.parents))
            for arr in buffers.values():
                if arr.dtype.kind == "f":    # each contiguous: reshape(-1) is a view of it
                    _flush_subnormals(arr.reshape(-1))
            self._buffers[key] = buffers
        return self._buffers[key]

    def prepare(self, dtype=np.float32) -> None:
        """Make the buffers :meth:`forward` uses in ``dtype`` now (else on its first call)."""
        self._prepared(dtype)

    def forward(self, pose, betas=None, trans=None, dtype=np.float32,
                pose_correctives=True) -> SMPLOutput:
        """Posed and shaped bodies.

        pose: (N, 72), (N, 24, 3) axis-angle or (N, 24, 3, 3) rotation matrices (batch axis
        optional); betas: (N, b) or (b,) with b <= B, missing ones are zero; trans: (N, 3) or (3,).
        """
        dtype = np.dtype(dtype)
        if dtype not in (np.float32, np.float64):
            raise ValueError(f"dtype must be float32 or float64, not {dtype}")
        rot = lbs.as_rotation_matrices(pose, self.num_joints, dtype)
        n = rot.shape[0]
        b = np.zeros((1, 0)) if betas is None else np.asarray(betas, dtype=np.float64)
        b = b.reshape(1, -1) if b.ndim == 1 else b
        if b.ndim != 2 or b.shape[1] > self.num_betas:
            raise ValueError(f"betas has shape {np.shape(betas)}; expected (N, <= {self.num_betas})")
        full = np.zeros((max(n, b.shape[0]), self.num_betas), dtype=dtype)
        full[:, :b.shape[1]] = b
        if n != full.shape[0]:
            if n != 1:
                raise ValueError(f"pose batch {n} and betas batch {b.shape[0]} differ")
            rot = np.broadcast_to(rot, (full.shape[0],) + rot.shape[1:]).copy()
        buf = self._prepared(dtype)
        verts, joints = lbs.lbs(full, rot, buf["template_cv"], buf["dirs_cv"],
                                buf["joint_template"], buf["joint_dirs"], self.parents,
                                buf["weights_t"], pose_correctives, buf["order"])
        if trans is not None:
            t = np.asarray(trans, dtype=dtype).reshape(-1, 1, 3)
            verts += t
            joints += t
        return SMPLOutput(verts, joints)

    def regressor(self, name: str) -> np.ndarray:
        """(K, V) regressor: "smpl" (24 joints), "cocoplus" (19) or "lsp" (its first 14)."""
        if name == "smpl":
            return self.J_regressor
        if name in ("cocoplus", "lsp") and "cocoplus" in self.regressors:
            reg = self.regressors["cocoplus"]
            return reg[:14] if name == "lsp" else reg
        if name in self.regressors:
            return self.regressors[name]
        raise KeyError(f"{self.source or 'model'} has no '{name}' regressor "
                       f"(has: smpl{''.join(', ' + k for k in self.regressors)}"
                       f"{', lsp' if 'cocoplus' in self.regressors else ''})")

    def regress(self, vertices, name: str = "smpl") -> np.ndarray:
        """Keypoints (N, K, 3) of vertices (N, V, 3) or (V, 3)."""
        v = np.asarray(vertices)
        reg = self.regressor(name).astype(v.dtype if v.dtype == np.float32 else np.float64)
        return reg @ v

    def save_npz(self, path) -> None:
        """A plain, pickle-free .npz that :func:`load_model` reads back exactly."""
        extra = {f"regressor_{k}": v for k, v in self.regressors.items()}
        np.savez(path, format=np.array(NPZ_FORMAT), v_template=self.v_template,
                 shapedirs=self.shapedirs, posedirs=self.posedirs, J_regressor=self.J_regressor,
                 weights=self.weights, parents=self.parents, f=self.faces, **extra)


def load_model(path) -> SMPLModel:
    """Load and check an SMPL-style model file; see the module docstring for the formats."""
    path = os.fspath(path)
    raw = read_model_arrays(path)
    check = _Checker(path, raw)
    v_template = check.get("v_template").astype(np.float64)
    if v_template.ndim != 2 or v_template.shape[1] != 3:
        check.fail("v_template", "shape (V, 3)", v_template.shape)
    nv = v_template.shape[0]
    weights = check.get("weights").astype(np.float64)
    if weights.ndim != 2 or nv not in weights.shape:
        check.fail("weights", f"shape ({nv}, J)", weights.shape)
    weights = weights.T if weights.shape[0] != nv else weights
    nj = weights.shape[1]
    check.row_sums("weights", weights)
    j_reg = check.matrix("J_regressor", nj, nv)
    check.row_sums("J_regressor", j_reg)
    shapedirs = check.dirs("shapedirs", nv)
    posedirs = check.dirs("posedirs", nv, 9 * (nj - 1))
    parents = _parents_from_kintree(check, nj)
    faces = check.get("f").astype(np.int64)
    if faces.ndim != 2 or faces.shape[1] != 3:
        check.fail("f", "shape (F, 3)", faces.shape)
    if faces.size and (faces.min() < 0 or faces.max() >= nv):
        check.fail("f", f"vertex indices in 0..{nv - 1}", f"range {faces.min()}..{faces.max()}")
    regressors = {}
    for key in raw:
        name = str(key)
        if name == "cocoplus_regressor" or name.startswith("regressor_"):
            reg_name = "cocoplus" if name == "cocoplus_regressor" else name[len("regressor_"):]
            reg = check.matrix(name, None, nv)
            check.row_sums(name, reg)
            regressors[reg_name] = reg
    return SMPLModel(v_template, shapedirs, posedirs, j_reg, weights, parents, faces,
                     regressors, source=path)
