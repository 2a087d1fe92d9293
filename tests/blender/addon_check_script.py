"""Run by Debian's blender (3.4): the add-on enabled the legacy way (bl_info), driven through
its operators and properties; what it did goes to OUT.json.

    blender -b --factory-startup -P tests/blender/addon_check_script.py -- MODEL TEMPLATE SIZE OUT
"""
import json
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)

import addon_utils  # noqa: E402
import bpy  # noqa: E402
import numpy as np  # noqa: E402

from densebody_addon.cli_util import script_argv  # noqa: E402

model_path, template_path, size, out_path = script_argv()
module = addon_utils.enable("densebody_addon", default_set=False)
from densebody_addon.blender import body, images  # noqa: E402

result = {"enabled": module is not None, "blender": list(bpy.app.version)}
settings = bpy.context.scene.densebody
settings.model_path, settings.template_path = model_path, template_path
settings.map_size = int(size)
result["add"] = sorted(bpy.ops.densebody.add_body())
obj = bpy.context.active_object
props = obj.densebody
props.betas[0] = 1.0
result["pose"] = sorted(bpy.ops.densebody.random_pose(seed=2, scale=0.3))
pose = np.array([list(r) for r in props.pose])
model = body.load_model(model_path)
expect = model.forward(pose[None], np.array(props.betas)[None], dtype=np.float64).vertices[0]
result["vertex_error"] = float(np.abs(body.vertices_of(obj) - expect).max())
result["map"] = sorted(bpy.ops.densebody.show_position_map())
template = body.load_template(template_path)
want = template.position_map(body.vertices_of(obj), int(size), encoding="bbox").maps[0]
got = images.image_to_array(bpy.data.images[body.MAP_IMAGE])
result["map_error"] = float(np.abs(got - want).max())
addon_utils.disable("densebody_addon")
result["unregistered"] = not hasattr(bpy.types.Object, "densebody")
with open(out_path, "w") as fh:
    json.dump(result, fh)
