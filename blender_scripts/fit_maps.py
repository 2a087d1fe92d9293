"""Fit SMPL (pose, betas, scale, translation) to UV position map files: a network's predictions
back to bodies and parameters.

    python blender_scripts/fit_maps.py --template T.npz --smpl MODEL --maps a.png b.exr c.npy
        --out fits.npz [--size S] [--per-axis-scale] [--robust K] [--meshes DIR] [--mesh-format obj|ply]
        [--workers N]
    blender -b -P blender_scripts/fit_maps.py -- (the same arguments)

Maps: .npy / .exr hold values as they are (metres, image pixels...); a PNG (or any map) with
its .json sidecar (``save_position_map``, the dataset job's decode parameters) is decoded first;
a PNG without one keeps its [0, 1] values (use --per-axis-scale, as for DenseBody's own
predictions, whose box encoding is lost). ``.npy`` maps and .npz output need no Blender;
PNG / EXR files and --meshes (Blender's OBJ / PLY exporters) do.
"""
import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

from densebody_addon.cli_util import fail, script_argv  # noqa: E402


def _read_map(path, template, size):
    from densebody_addon.core.posmap import EncodedMaps
    ext = os.path.splitext(path)[1].lower()
    if not os.path.isfile(path):
        fail(f"{path}: no such file")
    if ext == ".npy":
        try:
            rgb = np.load(path, allow_pickle=False).astype(np.float64)
        except ValueError as exc:
            fail(f"{path}: not a plain .npy array ({exc})")
    else:
        try:
            from densebody_addon.blender import images
        except ImportError:
            fail(f"{path}: reading {ext} files needs Blender: run under `blender -b -P` or "
                 "pip install bpy==5.0.1 (.npy maps need none)")
        try:
            rgb = images.load_image(path).astype(np.float64)
        except (OSError, RuntimeError, ValueError) as exc:
            fail(f"{path}: not a readable image ({exc})")
    if rgb.shape != (size, size, 3):
        fail(f"{path}: expected a {size}x{size} map with 3 channels, found shape {rgb.shape}")
    side = path + ".json"
    if os.path.exists(side):
        with open(side) as fh:
            info = json.load(fh)
        enc = EncodedMaps(rgb[None], np.array([info["offset"]]), np.array([info["scale"]]),
                          info.get("encoding", "bbox"), template.mask(size), info.get("bits"))
        return enc.decode()[0]
    return rgb


def _export_meshes(folder, names, vertices, faces, fmt):
    import bpy
    from densebody_addon.blender import scene
    os.makedirs(folder, exist_ok=True)
    for name, verts in zip(names, vertices):
        scene.reset_scene()
        obj = scene.mesh_object("fit", scene.to_blender(verts), np.full(len(faces), 3),
                                np.asarray(faces).reshape(-1))
        bpy.context.view_layer.objects.active = obj
        obj.select_set(True)
        path = os.path.join(folder, os.path.splitext(os.path.basename(name))[0] + "." + fmt)
        tmp = path + ".part." + fmt
        if fmt == "obj":
            if hasattr(bpy.ops.wm, "obj_export"):
                bpy.ops.wm.obj_export(filepath=tmp, export_selected_objects=True,
                                      export_materials=False, export_uv=False)
            else:
                bpy.ops.export_scene.obj(filepath=tmp, use_selection=True, use_materials=False)
        else:
            if hasattr(bpy.ops.wm, "ply_export"):
                bpy.ops.wm.ply_export(filepath=tmp, export_selected_objects=True)
            else:
                bpy.ops.export_mesh.ply(filepath=tmp, use_selection=True)
        os.replace(tmp, path)


def main(argv=None):
    p = argparse.ArgumentParser(prog="fit_maps.py", description=__doc__.splitlines()[0])
    p.add_argument("--template", required=True)
    p.add_argument("--smpl", required=True)
    p.add_argument("--maps", nargs="+", required=True)
    p.add_argument("--out", required=True, help="parameters (.npz)")
    p.add_argument("--size", type=int, help="map size (default: the template's only lookup)")
    p.add_argument("--per-axis-scale", action="store_true")
    p.add_argument("--robust", type=float, help="Huber threshold in map units")
    p.add_argument("--meshes", help="folder for the fitted meshes (Blender's exporters)")
    p.add_argument("--mesh-format", default="obj", choices=["obj", "ply"])
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                   help="processes sharing the maps (default: one a core)")
    args = p.parse_args(script_argv(argv))
    if args.workers < 1:
        fail(f"--workers {args.workers}: expected 1 or more")
    from densebody_addon.core import fit, smpl
    from densebody_addon.core.files import save_npz
    from densebody_addon.core.uvmap import TemplateError, UVTemplate
    try:
        template = UVTemplate.load(args.template)
    except TemplateError as exc:
        fail(str(exc))
    try:
        model = smpl.load_model(args.smpl)
    except smpl.ModelFileError as exc:
        fail(str(exc))
    if template.num_vertices != model.num_vertices:
        fail(f"{args.template}: the template has {template.num_vertices} vertices, {args.smpl} "
             f"has {model.num_vertices}: not the same body")
    size = args.size
    if size is None:
        if len(template.lookups) != 1:
            fail(f"{args.template}: lookups at {sorted(template.lookups)}: pass --size")
        size = next(iter(template.lookups))
    if size not in template.lookups:
        fail(f"{args.template}: no lookup table for size {size} (has: {sorted(template.lookups)})")
    if args.meshes:
        try:
            import bpy  # noqa: F401
        except ImportError:
            fail("--meshes needs Blender's exporters: run under `blender -b -P` or pip install "
                 "bpy==5.0.1")
    maps = np.stack([_read_map(path, template, size) for path in args.maps])
    if not np.all(np.isfinite(maps)):
        fail(f"{args.maps[int(np.flatnonzero(~np.isfinite(maps).all(axis=(1, 2, 3)))[0])]}: "
             "holds NaN or inf values")
    res = fit.fit_maps(model, template, maps, size, per_axis_scale=args.per_axis_scale,
                       robust=args.robust, workers=args.workers)
    save_npz(args.out, {"pose": res.pose, "betas": res.betas, "scale": res.scale,
                        "translation": res.translation, "residual": res.residual,
                        "iterations": res.iterations, "converged": res.converged,
                        "maps": np.array([os.path.abspath(m) for m in args.maps])})
    if args.meshes:
        _export_meshes(args.meshes, args.maps, res.vertices, template.faces, args.mesh_format)
    for name, rms, it in zip(args.maps, res.residual, res.iterations):
        print(f"{name}: rms residual {rms:.4g} (map units), {it} iterations")
    print(f"wrote {args.out}" + (f" and {len(args.maps)} meshes in {args.meshes}"
                                 if args.meshes else ""))


if __name__ == "__main__":
    main()
