"""Baking with Cycles: pixel lookup tables of a UV template, and direct bakes of attributes.

Cycles ``EMIT`` bakes of attributes, one sample, denoising off (on 3.4 nothing is baked with
it on). A face-corner colour attribute holding (1,0,0), (0,1,0), (0,0,1) per triangle bakes the
barycentric weights; a face attribute holding the index bakes the triangle. Images come back in
the project's convention (row 0 at the top; see ``core/uvmap.py``).
"""
from __future__ import annotations

import bpy
import numpy as np

from ..core import posmap
from . import scene

MARGIN_TYPES = ("EXTEND", "ADJACENT_FACES")


def triangle_mesh_object(name, vertices, faces, uv_tris):
    """A triangle mesh object: vertices (V, 3), faces (F, 3), corner UVs (F, 3, 2)."""
    return scene.mesh_object(name, vertices, np.full(len(faces), 3), faces,
                             np.asarray(uv_tris).reshape(-1, 2), validate=False)


def set_color_attribute(obj, name, values, domain):
    """A FLOAT_COLOR attribute from (K, 3) values (alpha 1) on 'CORNER' or 'POINT'."""
    mesh = obj.data
    if name in mesh.attributes:
        mesh.attributes.remove(mesh.attributes[name])
    attr = mesh.attributes.new(name, "FLOAT_COLOR", domain)
    rgba = np.ones((len(values), 4), np.float32)
    rgba[:, :3] = values
    attr.data.foreach_set("color", rgba.ravel())


def set_float_attribute(obj, name, values, domain):
    mesh = obj.data
    if name in mesh.attributes:
        mesh.attributes.remove(mesh.attributes[name])
    attr = mesh.attributes.new(name, "FLOAT", domain)
    attr.data.foreach_set("value", np.asarray(values, np.float32))


def emission_material(name, source_type):
    """A material whose surface emits the colour of one new node of ``source_type``.

    Returns ``(material, source node, connect)``: set the source node up, then call
    ``connect(output_name)`` to feed that output to the emission colour.
    """
    mat = bpy.data.materials.new(name)
    if bpy.app.version < (5, 0):  # node trees are always on from 5.0
        mat.use_nodes = True
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    nodes.clear()
    source = nodes.new(source_type)
    emit = nodes.new("ShaderNodeEmission")
    emit.inputs["Strength"].default_value = 1.0
    out = nodes.new("ShaderNodeOutputMaterial")
    links.new(emit.outputs["Emission"], out.inputs["Surface"])

    def connect(output):
        links.new(source.outputs[output], emit.inputs["Color"])

    return mat, source, connect


def _emission_material(attribute, image, output="Color"):
    mat, attr, connect = emission_material(f"bake_{attribute}", "ShaderNodeAttribute")
    attr.attribute_name = attribute
    attr.attribute_type = "GEOMETRY"
    connect(output)
    nodes = mat.node_tree.nodes
    tex = nodes.new("ShaderNodeTexImage")
    tex.image = image
    tex.select = True
    nodes.active = tex
    return mat


def _prepare_cycles(scene):
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = 1
    scene.cycles.use_denoising = False
    if hasattr(scene.cycles, "use_adaptive_sampling"):
        scene.cycles.use_adaptive_sampling = False


def bake_attribute(obj, attribute, size, margin=0, margin_type="EXTEND", output="Color"):
    """Bake one attribute of ``obj`` to an (S, S, 3) float32 array (row 0 at the top)."""
    if margin_type not in MARGIN_TYPES:
        raise ValueError(f"margin_type must be one of {MARGIN_TYPES}")
    scene = bpy.context.scene
    _prepare_cycles(scene)
    image = bpy.data.images.new(f"bake_{attribute}", size, size, alpha=True, float_buffer=True)
    image.colorspace_settings.name = "Non-Color"
    mat = _emission_material(attribute, image, output)
    obj.data.materials.clear()
    obj.data.materials.append(mat)
    for other in scene.objects:
        other.select_set(False)
    obj.select_set(True)
    bpy.context.view_layer.objects.active = obj
    bake = scene.render.bake
    bake.margin = margin
    if hasattr(bake, "margin_type"):
        bake.margin_type = margin_type
    bake.use_clear = True
    bake.target = "IMAGE_TEXTURES"
    bpy.ops.object.bake(type="EMIT", margin=margin, use_clear=True)
    pixels = np.empty(size * size * 4, np.float32)
    image.pixels.foreach_get(pixels)
    bpy.data.images.remove(image)
    bpy.data.materials.remove(mat)
    return pixels.reshape(size, size, 4)[::-1, :, :3].copy()


def template_object(template, name="uv_template"):
    """The template's triangles laid out flat in UV space (z = 0), with its UVs."""
    uv = template.texcoords[template.vt_faces].astype(np.float64)
    verts = np.zeros((3 * len(template.faces), 3))
    verts[:, :2] = uv.reshape(-1, 2)
    faces = np.arange(3 * len(template.faces)).reshape(-1, 3)
    return triangle_mesh_object(name, verts, faces, uv)


def bake_lookup(template, size, margin=4, margin_mode="extend") -> posmap.Lookup:
    """Bake the pixel -> (triangle, barycentric weights) lookup of ``template`` at ``size``.

    Two margin-0 bakes (weights, triangle index) give the covered pixels exactly; the margin is
    then derived as fixed combinations of pixels (``posmap.margin_passes``).
    """
    obj = template_object(template)
    nf = len(template.faces)
    set_color_attribute(obj, "bary", np.tile(np.eye(3), (nf, 1)), "CORNER")
    set_float_attribute(obj, "face_id", np.arange(nf), "FACE")
    bary = bake_attribute(obj, "bary", size, 0)
    face = bake_attribute(obj, "face_id", size, 0, output="Fac")[..., 0]
    mesh = obj.data
    bpy.data.objects.remove(obj)
    bpy.data.meshes.remove(mesh)
    pixel, face_ids, weights = posmap.coverage_from_bake(face, bary, nf)
    return posmap.Lookup.from_coverage(size, pixel, face_ids, weights, margin, margin_mode)


def bake_positions(template, vertices, size, margin=0, margin_type="EXTEND"):
    """Reference: Cycles' own bake of the vertex positions (V, 3) through the template's UVs.

    The positions are shifted to be positive while baking and shifted back.
    """
    verts = np.asarray(vertices, np.float64)
    shift = 1.0 - verts.min(0)
    uv = template.texcoords[template.vt_faces]
    obj = triangle_mesh_object("posed", verts, template.faces, uv)
    set_color_attribute(obj, "P", verts + shift, "POINT")
    baked = bake_attribute(obj, "P", size, margin, margin_type)
    mesh = obj.data
    bpy.data.objects.remove(obj)
    bpy.data.meshes.remove(mesh)
    return baked - shift.astype(np.float32), np.any(baked != 0, axis=2)
