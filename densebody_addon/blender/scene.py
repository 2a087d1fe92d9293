"""Building SMPL-structured Blender objects from arrays (the synthetic body, posed meshes)."""
from __future__ import annotations

import contextlib

import bpy
import numpy as np

from ..core.smpl import JOINT_NAMES

# SMPL is y up, Blender z up: a +90 degree turn about x.
SMPL_TO_BLENDER = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])


def to_blender(points: np.ndarray) -> np.ndarray:
    return np.asarray(points) @ SMPL_TO_BLENDER.T


def reset_scene():
    bpy.ops.wm.read_factory_settings(use_empty=True)


def mesh_object(name, vertices, sizes, corner_v, corner_uv=None, uv_name="UVMap",
                validate=True):
    """A mesh object from arrays: vertices (V, 3), polygon sizes (P,), corner vertex ids (L,),
    corner UVs (L, 2) or None."""
    mesh = bpy.data.meshes.new(name)
    sizes = np.asarray(sizes, np.int32)
    mesh.vertices.add(len(vertices))
    mesh.vertices.foreach_set("co", np.asarray(vertices, np.float32).ravel())
    mesh.loops.add(int(sizes.sum()))
    mesh.loops.foreach_set("vertex_index", np.asarray(corner_v, np.int32).ravel())
    mesh.polygons.add(len(sizes))
    mesh.polygons.foreach_set("loop_start", (np.cumsum(sizes) - sizes).astype(np.int32))
    if bpy.app.version < (4, 0):  # read-only (derived from loop_start) since 4.0
        mesh.polygons.foreach_set("loop_total", sizes)
    if corner_uv is not None:
        layer = mesh.uv_layers.new(name=uv_name)
        layer.data.foreach_set("uv", np.asarray(corner_uv, np.float32).ravel())
    mesh.update(calc_edges=True)
    if validate:
        mesh.validate(clean_customdata=False)
    obj = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def make_mesh_object(name, vertices, polygons, polygon_uvs=None, uv_name="UVMap"):
    """A mesh object from vertices (V, 3) and polygons (lists of vertex ids).

    polygon_uvs: per polygon, a (k, 2) array of corner UVs, in the polygon's corner order.
    """
    uvs = None if polygon_uvs is None else np.concatenate(polygon_uvs)
    return mesh_object(name, vertices, [len(p) for p in polygons], np.concatenate(polygons),
                       uvs, uv_name)


def make_smpl_rig(body, mesh_name="m_avg"):
    """Armature + skinned mesh + shape keys in the structure of the official SMPL FBX.

    Bones ``<mesh>_root`` and ``<mesh>_<Joint>``, vertex groups holding the LBS weights, shape keys
    ``Shape000``.. (betas) and ``Pose000``.. (pose correctives) relative to ``Basis``.
    """
    verts = to_blender(body.v_template)
    obj = make_mesh_object(mesh_name, verts, body.polygons,
                           [body.texcoords[t] for t in body.polygon_vt])
    arm_data = bpy.data.armatures.new("Armature")
    arm = bpy.data.objects.new("Armature", arm_data)
    bpy.context.scene.collection.objects.link(arm)
    bpy.context.view_layer.objects.active = arm
    bpy.ops.object.mode_set(mode="EDIT")
    joints = to_blender(body.joints)
    root = arm_data.edit_bones.new(f"{mesh_name}_root")
    root.head, root.tail = (0, 0, 0), (0, 0, 0.1)
    bones = []
    for j, name in enumerate(JOINT_NAMES):
        bone = arm_data.edit_bones.new(f"{mesh_name}_{name}")
        bone.head = joints[j]
        children = [c for c in range(24) if body.parents[c] == j]
        tail = joints[children].mean(0) if children else joints[j] + (0, 0, 0.05)
        if np.linalg.norm(tail - joints[j]) < 1e-3:
            tail = joints[j] + (0, 0, 0.05)
        bone.tail = tail
        bones.append(bone)
    for j, bone in enumerate(bones):
        bone.parent = root if body.parents[j] < 0 else bones[body.parents[j]]
    bpy.ops.object.mode_set(mode="OBJECT")
    for pose_bone in arm.pose.bones:
        pose_bone.rotation_mode = "QUATERNION"
    for j, name in enumerate(JOINT_NAMES):
        group = obj.vertex_groups.new(name=f"{mesh_name}_{name}")
        for value in np.unique(body.weights[:, j][body.weights[:, j] > 0]):
            ids = np.flatnonzero(body.weights[:, j] == value).tolist()
            group.add(ids, float(value), "REPLACE")
    obj.parent = arm
    mod = obj.modifiers.new("Armature", "ARMATURE")
    mod.object = arm
    obj.shape_key_add(name="Basis")
    keys = [(f"Shape{k:03d}", body.shapedirs[:, :, k]) for k in range(body.shapedirs.shape[2])]
    keys += [(f"Pose{k:03d}", body.posedirs[:, :, k]) for k in range(body.posedirs.shape[2])]
    for name, disp in keys:
        block = obj.shape_key_add(name=name, from_mix=False)
        block.data.foreach_set("co", to_blender(body.v_template + disp).astype(np.float32).ravel())
    return obj, arm


def export_fbx(path, global_scale=1.0):
    """Blender's own FBX exporter, keeping shape keys and the rest pose (no modifiers); the
    same scene gives the same bytes (see :func:`_reproducible_fbx`)."""
    with _reproducible_fbx():
        bpy.ops.export_scene.fbx(filepath=str(path), use_selection=False,
                                 object_types={"ARMATURE", "MESH"}, use_mesh_modifiers=False,
                                 add_leaf_bones=False, bake_anim=False, mesh_smooth_type="OFF",
                                 global_scale=global_scale, axis_forward="-Z", axis_up="Y")


@contextlib.contextmanager
def _reproducible_fbx():
    """Blender's FBX exporter stamps the file with the time and derives its object ids from
    Python's ``hash`` of their names, which is salted per process: two exports of one scene
    differ. For the synthetic files (inputs whose hashes identify a job) the stamp is fixed and
    the ids come from a digest of the names, with the exporter's id tables fresh."""
    import datetime
    import functools
    import hashlib
    from io_scene_fbx import export_fbx_bin, fbx_utils

    def stable_hash(key):
        return int.from_bytes(hashlib.sha1(repr(key).encode()).digest()[:8], "little") >> 1

    header = export_fbx_bin.fbx_header_elements
    tables = fbx_utils._keys_to_uuids.copy(), fbx_utils._uuids_to_keys.copy()
    fbx_utils._keys_to_uuids.clear()
    fbx_utils._uuids_to_keys.clear()
    export_fbx_bin.fbx_header_elements = functools.partial(
        header, time=datetime.datetime(2000, 1, 1))
    fbx_utils.hash = stable_hash          # found before the builtin by the module's code
    try:
        yield
    finally:
        del fbx_utils.hash
        export_fbx_bin.fbx_header_elements = header
        fbx_utils._keys_to_uuids.clear()
        fbx_utils._uuids_to_keys.clear()
        fbx_utils._keys_to_uuids.update(tables[0])
        fbx_utils._uuids_to_keys.update(tables[1])


def write_synthetic_fbx(body, path, mesh_name="m_avg", global_scale=100.0):
    """The synthetic body as an FBX in the official structure (in a fresh scene)."""
    reset_scene()
    make_smpl_rig(body, mesh_name)
    export_fbx(path, global_scale)
