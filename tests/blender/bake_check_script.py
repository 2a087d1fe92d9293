"""Run by Debian's blender (3.4): Cycles' own bake of posed positions vs the NumPy maps.

    blender -b -P tests/blender/bake_check_script.py -- OUT.json
"""
import json
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402

from densebody_addon.blender import bake, scene  # noqa: E402
from densebody_addon.cli_util import script_argv  # noqa: E402
from densebody_addon.core import synthetic, uvmap  # noqa: E402

out_path = script_argv()[0]
body = synthetic.make_body(seed=3, resolution=0.4)
tpl = uvmap.UVTemplate(body.texcoords, body.faces_vt, body.faces, body.vt_to_v,
                       len(body.v_template))
scene.reset_scene()
result = {}
for margin in (0, 3):
    tpl.add_lookup(bake.bake_lookup(tpl, 128, margin=margin))
    rng = np.random.default_rng(margin)
    verts = body.model().forward(rng.normal(size=72) * 0.35, dtype=np.float64).vertices[0]
    ours = tpl.position_map(verts.astype(np.float32), 128)
    ref, ref_mask = bake.bake_positions(tpl, verts, 128, margin=margin)
    mask = tpl.mask(128)
    result[str(margin)] = {"masks_equal": bool(np.array_equal(mask, ref_mask)),
                           "max_diff": float(np.abs(ours[mask] - ref[mask]).max()),
                           "pixels": int(mask.sum())}
with open(out_path, "w") as fh:
    json.dump(result, fh)
