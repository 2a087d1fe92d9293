"""Build a UV template (v/vt maps) from a mesh with a UV layer: FBX, OBJ or .blend.

    python blender_scripts/uv_template.py --mesh basicModel_m.fbx --smpl model.pkl --out t.npz
    blender -b -P blender_scripts/uv_template.py -- --mesh body.obj --out t.npz

Works for any mesh with a UV layer (SMPL, custom layouts, other bodies). With --smpl, the
vertex order is checked against the model and the triangles are the model's own; with
--template and --smpl, the template is checked to be the model's (not another body's).
Bad input (also a damaged or inconsistent template file): one line on stderr naming the file
and the problem, exit status 2, no output.
"""
import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from densebody_addon.cli_util import fail, script_argv  # noqa: E402


def format_report(report) -> str:
    mesh, tpl = report["mesh"], report["template"]
    lines = [f"mesh       {mesh['source']}: object '{mesh['object']}'"
             f"{', armature ' + repr(mesh['armature']) if mesh['armature'] else ''}",
             f"           imported: {', '.join(mesh['objects'])}",
             f"           {mesh['vertices']} vertices, {mesh['polygons']} polygons "
             f"(sizes {mesh['polygon_sizes']}), UV layer '{mesh['uv_layer']}' of "
             f"{mesh['uv_layers']}",
             f"           {mesh['shape_keys']} shape keys {mesh['shape_key_names']}",
             f"           {mesh['bones']} bones {mesh['bone_names']}, "
             f"{mesh['vertex_groups']} vertex groups"]
    if "model_fit" in report:
        fit = report["model_fit"]
        lines.append(f"model fit  scale {fit['scale']:.6g}, residual max {fit['residual_max']:.3g} "
                     f"rms {fit['residual_rms']:.3g} (model height {fit['model_height']:.3g}): "
                     "vertex order matches")
        lines.append(f"           unmatched model triangles: {len(report['unmatched_model_triangles'])}")
    lines += [f"template   v {tpl['vertices']}, vt {tpl['uv_vertices']}, faces {tpl['faces']}, "
              f"seam vertices {tpl['seam_vertices']}, charts {tpl['charts']}",
              f"           UV area used {tpl['uv_area_used']:.1%}, overlapping UV triangles "
              f"{tpl['overlapping_uv_triangles']}, flipped {tpl['flipped_uv_triangles']}, "
              f"degenerate {tpl['degenerate_uv_triangles']}, UVs outside [0,1] "
              f"{tpl['uvs_outside_unit_square']}, vertices without UV "
              f"{tpl['vertices_without_uv']}"]
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mesh", help=".fbx, .obj or .blend with a UV layer")
    parser.add_argument("--template", help="existing template .npz to add lookup sizes to "
                                           "(instead of --mesh)")
    parser.add_argument("--size", type=int, nargs="*", default=[],
                        help="bake pixel lookup tables at these image sizes (e.g. 256 512)")
    parser.add_argument("--margin", type=int, default=4, help="margin in pixels (default 4)")
    parser.add_argument("--margin-mode", choices=["extend", "densebody"], default="extend",
                        help="extend: Blender's EXTEND bake margin; densebody: the seed "
                             "note's 8-neighbour dilation")
    parser.add_argument("--smpl", help="SMPL model file (.pkl/.npz) to check the vertex order "
                                       "against and take the triangles from (with --template: "
                                       "check that the template is this model's)")
    parser.add_argument("--out", help="template .npz to write (default with --template: "
                                      "the same file)")
    parser.add_argument("--object", help="mesh object to use (default: found by structure)")
    parser.add_argument("--uv-layer", help="UV layer to use (default: the active render one)")
    parser.add_argument("--allow-unmatched", action="store_true",
                        help="leave out model triangles that no polygon contains")
    parser.add_argument("--json", help="also write the report as JSON here")
    args = parser.parse_args(script_argv(argv))
    if (args.mesh is None) == (args.template is None):
        parser.error("give exactly one of --mesh or --template")
    out = args.out or args.template
    if out is None:
        parser.error("--out is required with --mesh")
    from densebody_addon.core.posmap import MAX_SIZE
    if any(s < 8 or s > MAX_SIZE for s in args.size):
        parser.error(f"--size must be between 8 and {MAX_SIZE}")
    try:
        import bpy  # noqa: F401
    except ImportError:
        fail("needs Blender: run under `blender -b -P` or install the module (pip install "
             "bpy==5.0.1)")
    from densebody_addon.blender import bake, importer, scene, template
    from densebody_addon.core import smpl, uvmap
    scene.reset_scene()
    report = None
    try:
        if args.template:
            tpl = uvmap.UVTemplate.load(args.template)
            if args.smpl:   # a template of another body with the same vertex count: refused
                uvmap.check_template_fits_model(tpl, smpl.load_model(args.smpl), args.template,
                                                args.smpl)
        else:
            tpl, report = template.template_from_file(args.mesh, args.smpl, args.object,
                                                      args.uv_layer, args.allow_unmatched)
        for size in args.size:
            table = bake.bake_lookup(tpl, size, args.margin, args.margin_mode)
            tpl.add_lookup(table)
        tpl.save(out)
    except (importer.MeshImportError, uvmap.TemplateError, smpl.ModelFileError) as exc:
        fail(str(exc))
    if report is not None:
        print(format_report(report))
    for size in args.size:
        table = tpl.lookups[size]
        print(f"lookup     {size}x{size}: {len(table.pixel)} covered pixels "
              f"({len(table.pixel) / size ** 2:.1%}), {len(table.margin_pixel)} margin pixels "
              f"({table.margin_mode}, {table.margin} px), {int((~tpl.vertices_with_pixels(size)).sum())} "
              f"vertices without a pixel of their own")
    print(f"wrote      {out} (lookup sizes: {sorted(tpl.lookups) or 'none'})")
    if args.json and report is not None:
        with open(args.json, "w") as fh:
            json.dump(report, fh, indent=1)


if __name__ == "__main__":
    main()
