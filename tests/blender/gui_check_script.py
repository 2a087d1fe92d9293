"""Run by Debian's blender (3.4) with a window (under xvfb-run): the add-on's panels drawn in
the real sidebar next to a posed body showing its position map; a screenshot of it all.

    xvfb-run blender --factory-startup EMPTY.blend -P tests/blender/gui_check_script.py -- \
        MODEL TEMPLATE SIZE OUT.png

(opening a .blend file skips the first-run splash that would cover the view)

Panels are drawn only on the sidebar's active tab, which a script cannot choose in 3.4, so the
script registers copies of the add-on's panels on the tab that is active at start ("Item").
Prints DRAWN <panel> for each panel drawn and exits when the screenshot is written.
"""
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)

import addon_utils  # noqa: E402
import bpy  # noqa: E402

from densebody_addon.cli_util import script_argv  # noqa: E402

args = script_argv()
model_path, template_path, size, out_path = args[:4]
mode = args[4] if len(args) > 4 else "map"     # "heat": the resample check's heat map
addon_utils.enable("densebody_addon", default_set=False)
from densebody_addon.ui import panels  # noqa: E402

def announcing(cls):
    def draw(self, context):
        cls.draw(self, context)
        print("DRAWN", cls.__name__, flush=True)
    return draw


for cls in panels.CLASSES:
    bpy.utils.register_class(type(cls.__name__ + "_item", (cls,), {
        "bl_idname": cls.__name__ + "_item", "bl_category": "Item", "bl_order": -1,
        "draw": announcing(cls)}))

settings = bpy.context.scene.densebody
settings.model_path, settings.template_path = model_path, template_path
settings.map_size = int(size)
for obj in list(bpy.data.objects):
    if obj.type == "MESH":
        bpy.data.objects.remove(obj)
bpy.ops.densebody.add_body()
bpy.ops.densebody.random_pose(seed=4, scale=0.35)
bpy.ops.densebody.show_position_map()
if mode == "heat":
    bpy.ops.densebody.resample_check(method="densebody")


def setup_view():
    for area in bpy.context.screen.areas:
        if area.type == "VIEW_3D":
            space = area.spaces.active
            space.show_region_ui = True
            space.shading.type = "SOLID"
            space.shading.color_type = "VERTEX" if mode == "heat" else "TEXTURE"
            region = next(r for r in area.regions if r.type == "WINDOW")
            with bpy.context.temp_override(area=area, region=region):
                bpy.ops.view3d.view_axis(type="FRONT")
                bpy.ops.view3d.view_selected()
    return None


def shoot():
    bpy.ops.screen.screenshot(filepath=out_path)
    print("SCREENSHOT", out_path, flush=True)
    bpy.ops.wm.quit_blender()


bpy.app.timers.register(setup_view, first_interval=1.0)
bpy.app.timers.register(shoot, first_interval=4.0)
