"""DenseBody tools for Blender: SMPL import, UV templates and UV position maps.

Importing this package needs only NumPy; Blender's ``bpy`` is imported in :func:`register`.
The NumPy core (``densebody_addon.core``) can be used from any training script.
"""

bl_info = {
    "name": "DenseBody UV Position Maps",
    "author": "DenseBody tools developers",
    "version": (0, 2, 0),
    "blender": (3, 4, 0),
    "location": "View3D > Sidebar > DenseBody",
    "description": "Import SMPL, pose it with NumPy LBS, bake and inspect UV position maps",
    "category": "Import-Export",
}


def register():
    from . import ui
    ui.register()


def unregister():
    from . import ui
    ui.unregister()
