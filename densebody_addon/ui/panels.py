"""The sidebar tab (View3D > Sidebar > DenseBody)."""
from __future__ import annotations

import bpy

from .operators import active_body


class DenseBodyPanel:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "DenseBody"


class BodyPanel(DenseBodyPanel):
    """Shown while the active object is a body."""

    @classmethod
    def poll(cls, context):
        return active_body(context) is not None


class VIEW3D_PT_densebody_body(DenseBodyPanel, bpy.types.Panel):
    bl_label = "Body"

    def draw(self, context):
        layout = self.layout
        settings = context.scene.densebody
        layout.prop(settings, "model_path")
        layout.prop(settings, "template_path")
        layout.operator("densebody.add_body", icon="OUTLINER_OB_ARMATURE")
        layout.operator("densebody.mesh_from_map", icon="IMAGE_DATA")


class VIEW3D_PT_densebody_pose(BodyPanel, bpy.types.Panel):
    bl_label = "Shape and Pose"

    def draw(self, context):
        layout = self.layout
        props = active_body(context).densebody
        layout.label(text="Shape")
        grid = layout.grid_flow(row_major=True, columns=2, even_columns=True, align=True)
        for i in range(len(props.betas)):
            grid.prop(props, "betas", index=i, text=f"{i}", slider=True)
        col = layout.column(align=True)
        col.label(text="Pose")
        col.prop(props, "joint", text="")
        col.prop(props, "joint_rotation", text="")
        row = layout.row(align=True)
        row.operator("densebody.random_pose", icon="MOD_NOISE")
        row.operator("densebody.reset_body", icon="LOOP_BACK")


class VIEW3D_PT_densebody_map(BodyPanel, bpy.types.Panel):
    bl_label = "UV Position Map"

    def draw(self, context):
        layout = self.layout
        obj = active_body(context)
        if not obj.densebody.template_path:
            layout.label(text="This body was added without a UV template", icon="INFO")
            return
        layout.prop(context.scene.densebody, "map_size")
        layout.operator("densebody.show_position_map", icon="TEXTURE")
        layout.label(text="Solid view: Color > Texture")


CLASSES = (VIEW3D_PT_densebody_body, VIEW3D_PT_densebody_pose, VIEW3D_PT_densebody_map)


register, unregister = bpy.utils.register_classes_factory(CLASSES)
