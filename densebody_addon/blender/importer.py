"""Importing a body mesh (FBX, OBJ or .blend) with Blender's own importers.

The body is found by structure, not by name: the mesh with a UV layer, preferring one skinned
to an armature, with the most vertices. What was found is reported in :class:`ImportedMesh`.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field

import bpy
import numpy as np


class MeshImportError(ValueError):
    """The file does not give a usable body mesh; the message names the file and the problem."""


@dataclass
class ImportedMesh:
    source: str
    object_name: str
    vertices: np.ndarray        # (V, 3) world coordinates of the rest mesh (no shape keys)
    loop_start: np.ndarray      # (P,)
    loop_total: np.ndarray      # (P,)
    corner_v: np.ndarray        # (L,)
    corner_uv: np.ndarray       # (L, 2)
    uv_layer: str
    uv_layers: list
    armature: str | None = None
    bones: list = field(default_factory=list)
    shape_keys: list = field(default_factory=list)
    vertex_groups: list = field(default_factory=list)
    objects: list = field(default_factory=list)     # (name, type) of everything imported

    def report(self) -> dict:
        sizes = np.bincount(self.loop_total)
        return {
            "source": self.source, "object": self.object_name, "armature": self.armature,
            "objects": [f"{n} ({t})" for n, t in self.objects],
            "vertices": int(len(self.vertices)), "polygons": int(len(self.loop_total)),
            "polygon_sizes": {int(k): int(v) for k, v in enumerate(sizes) if v},
            "uv_layer": self.uv_layer, "uv_layers": list(self.uv_layers),
            "shape_keys": len(self.shape_keys),
            "shape_key_names": _summarise_names(self.shape_keys),
            "bones": len(self.bones), "bone_names": _summarise_names(self.bones),
            "vertex_groups": len(self.vertex_groups),
        }


def _summarise_names(names, keep=4):
    names = list(names)
    if len(names) <= 2 * keep:
        return names
    return names[:keep] + [f"... ({len(names) - 2 * keep} more)"] + names[-keep:]


def _check_file(path: str) -> str:
    if not os.path.isfile(path):
        raise MeshImportError(f"{path}: no such file")
    ext = os.path.splitext(path)[1].lower()
    with open(path, "rb") as fh:
        head = fh.read(64)
    if ext == ".fbx":
        if not (head.startswith(b"Kaydara FBX Binary") or head.lstrip().startswith(b"; FBX")):
            raise MeshImportError(f"{path}: not an FBX file (no 'Kaydara FBX Binary' header "
                                  "and no ASCII FBX header)")
    elif ext == ".blend":
        if not head.startswith((b"BLENDER", b"\x1f\x8b", b"\x28\xb5\x2f\xfd")):  # plain, gzip, zstd
            raise MeshImportError(f"{path}: not a .blend file")
    elif ext == ".obj":
        if b"\0" in head:
            raise MeshImportError(f"{path}: not a text OBJ file")
    else:
        raise MeshImportError(f"{path}: unsupported file type '{ext}' (expected .fbx, .obj or "
                              ".blend)")
    return ext


def _run_importer(path: str, ext: str) -> list:
    before = set(bpy.data.objects)
    try:
        if ext == ".fbx":
            bpy.ops.import_scene.fbx(filepath=path)
        elif ext == ".obj":
            if hasattr(bpy.ops.wm, "obj_import"):
                bpy.ops.wm.obj_import(filepath=path)
            else:  # pragma: no cover - Blender < 3.2
                bpy.ops.import_scene.obj(filepath=path, split_mode="OFF")
        else:
            with bpy.data.libraries.load(path, link=False) as (src, dst):
                dst.objects = list(src.objects)
            for obj in dst.objects:
                if obj is not None:
                    bpy.context.scene.collection.objects.link(obj)
    except Exception as exc:  # Blender's importers raise RuntimeError with a report
        first = str(exc).strip().splitlines()
        raise MeshImportError(f"{path}: Blender could not import it "
                              f"({first[-1] if first else type(exc).__name__})") from exc
    return [o for o in bpy.data.objects if o not in before]


def _armature_of(obj):
    for mod in obj.modifiers:
        if mod.type == "ARMATURE" and mod.object is not None:
            return mod.object
    if obj.parent is not None and obj.parent.type == "ARMATURE":
        return obj.parent
    return None


def _pick_mesh(path, objects, object_name):
    meshes = [o for o in objects if o.type == "MESH"]
    found = ", ".join(f"{o.name} ({o.type})" for o in objects) or "nothing"
    if object_name is not None:
        named = [o for o in meshes if o.name == object_name]
        if not named:
            raise MeshImportError(f"{path}: no mesh object named '{object_name}' (found: {found})")
        return named[0]
    if not meshes:
        raise MeshImportError(f"{path}: no mesh object in the file (found: {found})")
    with_uv = [o for o in meshes if len(o.data.uv_layers)]
    if not with_uv:
        names = ", ".join(o.name for o in meshes)
        raise MeshImportError(f"{path}: mesh {names} has no UV layer")
    return max(with_uv, key=lambda o: (_armature_of(o) is not None, len(o.data.vertices)))


def _pick_uv_layer(path, obj, name):
    layers = obj.data.uv_layers
    if name is not None:
        if name not in layers:
            raise MeshImportError(f"{path}: mesh '{obj.name}' has no UV layer '{name}' "
                                  f"(has: {', '.join(l.name for l in layers)})")
        return layers[name]
    for layer in layers:
        if getattr(layer, "active_render", False):
            return layer
    return layers.active or layers[0]


def import_mesh(path, object_name=None, uv_layer=None) -> ImportedMesh:
    """Import ``path`` into the current scene and read the body mesh's rest geometry and UVs."""
    path = os.fspath(path)
    ext = _check_file(path)
    objects = _run_importer(path, ext)
    obj = _pick_mesh(path, objects, object_name)
    if not len(obj.data.uv_layers):
        raise MeshImportError(f"{path}: mesh '{obj.name}' has no UV layer")
    layer = _pick_uv_layer(path, obj, uv_layer)
    mesh = obj.data
    nv, npoly, nloop = len(mesh.vertices), len(mesh.polygons), len(mesh.loops)
    co = np.empty(nv * 3, np.float32)
    mesh.vertices.foreach_get("co", co)
    world = np.array(obj.matrix_world, dtype=np.float64)
    verts = co.reshape(-1, 3).astype(np.float64) @ world[:3, :3].T + world[:3, 3]
    loop_start = np.empty(npoly, np.int32)
    loop_total = np.empty(npoly, np.int32)
    mesh.polygons.foreach_get("loop_start", loop_start)
    mesh.polygons.foreach_get("loop_total", loop_total)
    corner_v = np.empty(nloop, np.int32)
    mesh.loops.foreach_get("vertex_index", corner_v)
    uv = np.empty(nloop * 2, np.float32)
    layer.data.foreach_get("uv", uv)
    arm = _armature_of(obj)
    keys = [k.name for k in mesh.shape_keys.key_blocks] if mesh.shape_keys else []
    return ImportedMesh(
        source=path, object_name=obj.name, vertices=verts, loop_start=loop_start,
        loop_total=loop_total, corner_v=corner_v, corner_uv=uv.reshape(-1, 2),
        uv_layer=layer.name, uv_layers=[l.name for l in mesh.uv_layers],
        armature=arm.name if arm else None, bones=[b.name for b in arm.data.bones] if arm else [],
        shape_keys=keys, vertex_groups=[g.name for g in obj.vertex_groups],
        objects=[(o.name, o.type) for o in objects])
