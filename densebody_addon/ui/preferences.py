"""Add-on preferences: the files a user points at every session (kept in Blender's user
preferences, so they survive a restart). Empty scene fields fall back to them."""
from __future__ import annotations

import bpy
from bpy.props import StringProperty


def addon_name() -> str:
    """The add-on's module name as Blender knows it: the package for a legacy install,
    ``bl_ext.<repo>.<id>`` for an extension (whose root imports this package)."""
    parts = __package__.split(".")
    return ".".join(parts[:3]) if parts[0] == "bl_ext" else parts[0]


def preferences(context=None):
    """The add-on's preferences, or None (registered by hand, not enabled as an add-on)."""
    context = context or bpy.context
    addon = context.preferences.addons.get(addon_name())
    return addon.preferences if addon is not None else None


def model_path(context) -> str:
    prefs = preferences(context)
    return context.scene.densebody.model_path or (prefs.model_path if prefs else "")


def template_path(context) -> str:
    prefs = preferences(context)
    return context.scene.densebody.template_path or (prefs.template_path if prefs else "")


class DenseBodyPreferences(bpy.types.AddonPreferences):
    bl_idname = addon_name()

    model_path: StringProperty(
        name="SMPL model", subtype="FILE_PATH",
        description="Default model file (.pkl / .npz) when the scene names none")
    template_path: StringProperty(
        name="UV template", subtype="FILE_PATH",
        description="Default UV template (.npz) when the scene names none")
    template_dir: StringProperty(
        name="Template folder", subtype="DIR_PATH",
        description="Where Import SMPL FBX saves the templates it makes (empty: beside the FBX)")

    def draw(self, context):
        layout = self.layout
        layout.prop(self, "model_path")
        layout.prop(self, "template_path")
        layout.prop(self, "template_dir")


CLASSES = (DenseBodyPreferences,)

register, unregister = bpy.utils.register_classes_factory(CLASSES)
