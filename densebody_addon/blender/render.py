"""Rendering a posed body with a UV map as its texture (Cycles, no lights needed)."""
from __future__ import annotations

import math

import bpy

from . import bake, scene


def render_textured(template, vertices, texture_path, path, width=384, height=512, samples=8):
    """Render vertices (V, 3) in SMPL's frame with the image file as its emission colour."""
    scene.reset_scene()
    uv = template.texcoords[template.vt_faces]
    obj = bake.triangle_mesh_object("body", scene.to_blender(vertices), template.faces, uv)
    img = bpy.data.images.load(str(texture_path))
    img.colorspace_settings.name = "Non-Color"
    mat, tex, connect = bake.emission_material("map", "ShaderNodeTexImage")
    tex.image = img
    tex.interpolation = "Closest"
    connect("Color")
    obj.data.materials.append(mat)
    lo, hi = obj.bound_box[0], obj.bound_box[6]
    centre = [(a + b) / 2 for a, b in zip(lo, hi)]
    cam_data = bpy.data.cameras.new("camera")
    cam_data.type = "ORTHO"
    cam_data.ortho_scale = max(hi[2] - lo[2], (hi[0] - lo[0]) * height / width) * 1.08
    cam = bpy.data.objects.new("camera", cam_data)
    bpy.context.scene.collection.objects.link(cam)
    cam.location = (centre[0], centre[1] - 5.0, centre[2])   # in front: SMPL +z is Blender -y
    cam.rotation_euler = (math.pi / 2, 0, 0)
    sc = bpy.context.scene
    sc.camera = cam
    sc.render.engine = "CYCLES"
    sc.cycles.device = "CPU"
    sc.cycles.samples = samples
    sc.cycles.use_denoising = False
    sc.render.resolution_x, sc.render.resolution_y = width, height
    sc.render.resolution_percentage = 100
    sc.render.film_transparent = False
    if sc.world is None:
        sc.world = bpy.data.worlds.new("world")
    sc.world.color = (0.05, 0.05, 0.05)
    sc.view_settings.view_transform = "Standard"
    sc.render.image_settings.file_format = "PNG"
    sc.render.image_settings.color_depth = "8"
    sc.render.filepath = str(path)
    bpy.ops.render.render(write_still=True)

