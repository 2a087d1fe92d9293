"""Operators: add a body, pose it, show its UV position map on it."""
from __future__ import annotations

import pickle

import bpy
import numpy as np
from bpy.props import EnumProperty, FloatProperty, IntProperty, StringProperty

from ..blender import body
from .properties import evaluate

# what a bad or unsafe file or a missing lookup size raises: reported, nothing half-made
USER_ERRORS = (OSError, ValueError, KeyError, pickle.UnpicklingError)


def _message(err):
    return err.args[0] if isinstance(err, KeyError) and err.args else str(err)


def _make_active(context, obj):
    """The only selected object, and the active one."""
    for other in context.selected_objects:
        other.select_set(False)
    obj.select_set(True)
    context.view_layer.objects.active = obj


def active_body(context):
    obj = context.active_object
    return obj if obj is not None and obj.type == "MESH" and obj.densebody.is_body else None


class DENSEBODY_OT_add_body(bpy.types.Operator):
    """Add an SMPL body (rest pose) from the scene's model file and UV template"""
    bl_idname = "densebody.add_body"
    bl_label = "Add Body"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return context.mode == "OBJECT"

    def execute(self, context):
        settings = context.scene.densebody
        if not settings.model_path:
            self.report({"ERROR"}, "Choose an SMPL model file first")
            return {"CANCELLED"}
        try:
            model = body.load_model(settings.model_path)
            template = body.load_template(settings.template_path) \
                if settings.template_path else None
            obj = body.create_body("SMPL body", model, template)
        except USER_ERRORS as err:
            self.report({"ERROR"}, _message(err))
            return {"CANCELLED"}
        props = obj.densebody
        props.template_path = settings.template_path
        props.model_path = settings.model_path
        props.is_body = True
        _make_active(context, obj)
        return {"FINISHED"}


class DENSEBODY_OT_mesh_from_map(bpy.types.Operator):
    """Turn a UV position map file (PNG, EXR or .npy, with its .json decode parameters when it
    has them) back into a mesh through the scene's UV template"""
    bl_idname = "densebody.mesh_from_map"
    bl_label = "Mesh from Map"
    bl_options = {"REGISTER", "UNDO"}

    filepath: StringProperty(subtype="FILE_PATH")
    filter_glob: StringProperty(default="*.png;*.exr;*.npy", options={"HIDDEN"})
    method: EnumProperty(name="Resample", default="lsq", items=[
        ("lsq", "Least squares", "Exact where the pixels determine a vertex"),
        ("bilinear", "Bilinear", "Sample at each UV vertex (DecoMR)"),
        ("densebody", "DenseBody", "The seed note's neighbouring pixels"),
        ("smpl", "SMPL fit", "The SMPL body (of the scene's model file) fitted to the map: "
         "noise averaged away, an SMPL mesh by construction")])

    @classmethod
    def poll(cls, context):
        return context.mode == "OBJECT" and bool(context.scene.densebody.template_path)

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def execute(self, context):
        try:
            settings = context.scene.densebody
            template = body.load_template(settings.template_path)
            model = None
            if self.method == "smpl":
                if not settings.model_path:
                    raise ValueError("the SMPL fit needs the model file: choose it in the Body "
                                     "panel")
                model = body.load_model(bpy.path.abspath(settings.model_path))
            obj, decoded = body.mesh_from_map(bpy.path.abspath(self.filepath), template,
                                              self.method, model)
        except USER_ERRORS as err:
            self.report({"ERROR"}, _message(err))
            return {"CANCELLED"}
        if not decoded:
            self.report({"WARNING"}, f"{self.filepath}: no .json decode parameters beside it; "
                                     "the mesh is in the map's own units")
        _make_active(context, obj)
        return {"FINISHED"}


class BodyOperator:
    """An operator on the active body: ``run`` does the work; a bad file or a missing lookup
    size is reported as an error."""
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return active_body(context) is not None

    def execute(self, context):
        try:
            self.run(context, active_body(context))
        except USER_ERRORS as err:
            self.report({"ERROR"}, _message(err))
            return {"CANCELLED"}
        return {"FINISHED"}


class DENSEBODY_OT_random_pose(BodyOperator, bpy.types.Operator):
    """Give the active body a random pose (normal axis-angles; the root keeps its turn)"""
    bl_idname = "densebody.random_pose"
    bl_label = "Random Pose"

    scale: FloatProperty(name="Scale", default=0.3, min=0.0, max=2.0,
                         description="Standard deviation of each axis-angle component (radians)")
    seed: IntProperty(name="Seed", default=0, min=0)

    def run(self, context, obj):
        props = obj.densebody
        pose = np.random.default_rng(self.seed).normal(size=(len(props.pose), 3)) * self.scale
        pose[0] = props.pose[0]
        props.pose = pose.tolist()


class DENSEBODY_OT_reset_body(BodyOperator, bpy.types.Operator):
    """Rest pose and mean shape"""
    bl_idname = "densebody.reset_body"
    bl_label = "Reset"

    def run(self, context, obj):
        props = obj.densebody
        props.is_body = False                 # one evaluation, after both are zero
        props.betas = [0.0] * len(props.betas)
        props.pose = [[0.0] * 3] * len(props.pose)
        props.is_body = True
        evaluate(props)


class DENSEBODY_OT_show_position_map(BodyOperator, bpy.types.Operator):
    """Compute the UV position map of the active body as posed and show it on the mesh"""
    bl_idname = "densebody.show_position_map"
    bl_label = "Show Position Map"

    @classmethod
    def poll(cls, context):
        obj = active_body(context)
        return obj is not None and bool(obj.densebody.template_path)

    def run(self, context, obj):
        size = context.scene.densebody.map_size
        template = body.load_template(obj.densebody.template_path)
        _, encoded = body.show_position_map(obj, template, size)
        lo, hi = encoded.offset[0], encoded.offset[0] + encoded.scale[0]
        self.report({"INFO"}, f"{size}x{size} map in '{body.MAP_IMAGE}'; box "
                              f"{np.round(lo, 3).tolist()} .. {np.round(hi, 3).tolist()} m")


CLASSES = (DENSEBODY_OT_add_body, DENSEBODY_OT_mesh_from_map, DENSEBODY_OT_random_pose,
           DENSEBODY_OT_reset_body, DENSEBODY_OT_show_position_map)

register, unregister = bpy.utils.register_classes_factory(CLASSES)
