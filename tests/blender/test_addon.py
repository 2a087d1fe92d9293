"""The add-on as a user drives it: register, add a body, shape and pose it, show its map."""
import json
import os
import shutil
import subprocess

import numpy as np
import pytest

import bpy
import densebody_addon
from densebody_addon.blender import body, images
from densebody_addon.core import posmap, uvmap

from .conftest import BLENDER, ROOT, blender_env

SIZE = 64


@pytest.fixture(scope="module")
def files(small_body, tmp_path_factory):
    d = tmp_path_factory.mktemp("addon")
    model = d / "model.npz"
    small_body.model().save_npz(model)
    t = uvmap.UVTemplate(small_body.texcoords, small_body.faces_vt, small_body.faces,
                         small_body.vt_to_v, len(small_body.v_template),
                         rest_vertices=small_body.v_template)
    t.add_lookup(posmap.rasterized_lookup(t.texcoords, t.vt_faces, SIZE, 2))
    template = d / "template.npz"
    t.save(template)
    return model, template, t


def _add_body(model, template=None):
    settings = bpy.context.scene.densebody
    settings.model_path = str(model)
    settings.template_path = str(template or "")
    assert bpy.ops.densebody.add_body() == {"FINISHED"}
    return bpy.context.active_object


def test_the_body_stands_up_in_blender(addon, files, small_body):
    """Blender is z up: the body's height (SMPL's y extent) is its z extent in the scene, its
    face (SMPL's +z) looks along Blender's -y, in world space as Blender evaluates it."""
    obj = _add_body(files[0], files[1])
    bpy.context.view_layer.update()
    world = np.array([obj.matrix_world @ v.co for v in obj.data.vertices])
    height = np.ptp(small_body.v_template[:, 1])
    np.testing.assert_allclose(np.ptp(world[:, 2]), height, rtol=1e-6)
    np.testing.assert_allclose(obj.dimensions.z, height, rtol=1e-6)
    top = np.argmax(small_body.v_template[:, 1])
    assert world[top, 2] == pytest.approx(world[:, 2].max())
    front = np.argmax(small_body.v_template[:, 2])
    assert world[front, 1] == pytest.approx(world[:, 1].min())


def test_shape_and_pose_sliders_move_the_mesh_like_the_model(addon, files, small_body):
    model = small_body.model()
    obj = _add_body(files[0], files[1])
    props = obj.densebody
    assert props.is_body and len(obj.data.polygons) == len(small_body.faces)
    np.testing.assert_allclose(body.vertices_of(obj), small_body.v_template, atol=1e-6)
    uv = np.empty(len(obj.data.loops) * 2, np.float32)
    obj.data.uv_layers.active.data.foreach_get("uv", uv)
    np.testing.assert_allclose(uv.reshape(-1, 3, 2),
                               small_body.texcoords[small_body.faces_vt], atol=1e-7)

    props.betas[1] = 1.5
    betas = np.zeros(10)
    betas[1] = 1.5
    expect = model.forward(np.zeros(72), betas, dtype=np.float64).vertices[0]
    np.testing.assert_allclose(body.vertices_of(obj), expect, atol=1e-6)

    props.joint = "L_Knee"
    props.joint_rotation = (0.8, 0.0, 0.1)
    pose = np.zeros((24, 3))
    pose[4] = (0.8, 0.0, 0.1)
    np.testing.assert_allclose(np.array([list(r) for r in props.pose]), pose, atol=1e-7)
    expect = model.forward(pose[None], betas[None], dtype=np.float64).vertices[0]
    np.testing.assert_allclose(body.vertices_of(obj), expect, atol=1e-6)
    assert np.abs(expect - small_body.v_template).max() > 0.05   # the knee really moved

    props.pose[0] = (0.3, -0.2, 0.1)            # the root's turn is kept
    assert bpy.ops.densebody.random_pose(seed=3, scale=0.4) == {"FINISHED"}
    pose = np.array([list(r) for r in props.pose])
    assert np.abs(pose[1:]).max() > 0.1
    np.testing.assert_allclose(pose[0], (0.3, -0.2, 0.1), atol=1e-7)
    expect = model.forward(pose[None], betas[None], dtype=np.float64).vertices[0]
    np.testing.assert_allclose(body.vertices_of(obj), expect, atol=1e-6)

    assert bpy.ops.densebody.reset_body() == {"FINISHED"}
    np.testing.assert_allclose(body.vertices_of(obj), small_body.v_template, atol=1e-6)


def test_position_map_shown_on_the_mesh_is_the_numpy_map(addon, files):
    obj = _add_body(files[0], files[1])
    assert bpy.ops.densebody.random_pose(seed=1) == {"FINISHED"}
    bpy.context.scene.densebody.map_size = SIZE
    assert bpy.ops.densebody.show_position_map() == {"FINISHED"}
    image = bpy.data.images[body.MAP_IMAGE]
    assert tuple(image.size) == (SIZE, SIZE)
    expect = files[2].position_map(body.vertices_of(obj), SIZE, encoding="bbox")
    np.testing.assert_allclose(images.image_to_array(image), expect.maps[0], atol=1e-6)
    assert obj.data.materials[0].name == body.MAP_MATERIAL
    tex = [n for n in obj.data.materials[0].node_tree.nodes if n.bl_idname == "ShaderNodeTexImage"]
    assert tex[0].image == image


def test_bad_choices_are_reported_and_leave_nothing(addon, files, tmp_path):
    settings = bpy.context.scene.densebody
    before = len(bpy.data.objects)
    settings.model_path = str(tmp_path / "missing.pkl")
    with pytest.raises(RuntimeError, match="missing.pkl: no such file"):
        bpy.ops.densebody.add_body()
    garbage = tmp_path / "garbage.pkl"
    garbage.write_bytes(b"\x80\x02cos\nsystem\nq\x00X\x02\x00\x00\x00idq\x01\x85q\x02Rq\x03.")
    settings.model_path = str(garbage)
    with pytest.raises(RuntimeError, match="garbage.pkl: refusing to load global 'os.system'"):
        bpy.ops.densebody.add_body()
    assert len(bpy.data.objects) == before
    obj = _add_body(files[0], files[1])
    bpy.context.scene.densebody.map_size = 128                  # the template has 64 only
    with pytest.raises(RuntimeError, match="--size 128"):
        bpy.ops.densebody.show_position_map()
    assert body.MAP_IMAGE not in bpy.data.images and not obj.data.materials


def test_body_without_template_has_the_model_triangles_and_no_map(addon, files, small_body):
    obj = _add_body(files[0])
    assert not obj.data.uv_layers
    faces = np.empty(len(obj.data.polygons) * 3, np.int32)
    obj.data.polygons.foreach_get("vertices", faces)
    np.testing.assert_array_equal(faces.reshape(-1, 3), small_body.faces)
    assert not bpy.ops.densebody.show_position_map.poll()


def test_unregister_removes_everything(files):
    densebody_addon.register()
    assert hasattr(bpy.types.Object, "densebody") and hasattr(bpy.ops.densebody, "add_body")
    densebody_addon.unregister()
    assert not hasattr(bpy.types.Object, "densebody")
    assert not hasattr(bpy.types.Scene, "densebody")
    assert "VIEW3D_PT_densebody_body" not in dir(bpy.types)


@pytest.mark.blender_binary
@pytest.mark.skipif(BLENDER is None, reason="Debian's blender is not installed")
def test_legacy_addon_works_in_debian_blender(files, tmp_path):
    out = tmp_path / "addon.json"
    script = os.path.join(ROOT, "tests", "blender", "addon_check_script.py")
    proc = subprocess.run([BLENDER, "-b", "--factory-startup", "-noaudio", "-P", script, "--",
                           str(files[0]), str(files[1]), str(SIZE), str(out)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0 and out.exists(), proc.stdout[-3000:] + proc.stderr[-3000:]
    res = json.loads(out.read_text())
    assert res["enabled"] and res["blender"][:2] == [3, 4], res
    assert res["add"] == res["pose"] == res["map"] == res["export"] == ["FINISHED"]
    assert res["vertex_error"] < 1e-5 and res["map_error"] < 1e-6, res
    assert res["rigged"] and max(res["rig_errors"]) < 1e-5, res
    assert res["export_formats"] == ["FBX"]                # 3.4.1 was built without Alembic
    assert res["sequence"] == ["FINISHED"] and res["sequence_file"]
    assert max(res["fbx_errors"]) < 1e-5, res
    assert res["unregistered"]


@pytest.mark.blender_binary
@pytest.mark.skipif(BLENDER is None or shutil.which("xvfb-run") is None,
                    reason="needs Debian's blender and xvfb-run")
def test_panels_draw_in_the_window_of_debian_blender(files, tmp_path):
    empty = tmp_path / "empty.blend"
    subprocess.run([BLENDER, "-b", "--factory-startup", "--python-expr",
                    f"import bpy; bpy.ops.wm.save_as_mainfile(filepath={str(empty)!r})"],
                   capture_output=True, timeout=300, check=True)
    shot = tmp_path / "gui.png"
    script = os.path.join(ROOT, "tests", "blender", "gui_check_script.py")
    for mode in ("map", "heat"):
        shot = tmp_path / f"gui_{mode}.png"
        proc = subprocess.run(["xvfb-run", "-a", "-s", "-screen 0 1280x1280x24", BLENDER,
                               "--factory-startup", str(empty), "-noaudio", "-P", script, "--",
                               str(files[0]), str(files[1]), str(SIZE), str(shot), mode],
                              capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
        for panel in ("body", "pose", "motion", "map", "inspect", "dataset", "rows"):
            assert f"DRAWN VIEW3D_PT_densebody_{panel}" in proc.stdout, proc.stdout[-3000:]
        assert "Traceback" not in proc.stdout + proc.stderr
        # every text of every panel (the longest reports too) fits the sidebar's default
        # width, as Blender's font code measures it in this window
        fit = int(proc.stdout.split("FIT ", 1)[1].split()[0])
        cut = [line for line in proc.stdout.splitlines() if line.startswith("CUT")]
        assert fit > 60 and not cut, "\n".join(cut)
        # the shading that shows the map / the heat map, and the user's back after Restore
        shown = "SOLID VERTEX" if mode == "heat" else "SOLID TEXTURE"
        assert f"SHADING {shown}" in proc.stdout and "RESTORED MATERIAL" in proc.stdout
        picture = images.load_image(shot)
        assert picture.shape[0] == picture.shape[1] == 1280 and picture.std() > 0.05
        if mode == "heat":   # the body in the heat map's colours: strong blues and reds
            r, b = picture[..., 0], picture[..., 2]
            assert np.sum((b > 0.6) & (r < 0.3)) > 500 and np.sum((r > 0.6) & (b < 0.3)) > 50
        keep = os.environ.get("DENSEBODY_KEEP_SCREENSHOTS")
        if keep:
            shutil.copy(shot, os.path.join(keep, shot.name))


def test_mesh_from_a_map_file_comes_back_in_metres(addon, files, small_body, small_model,
                                                   tmp_path):
    """A 16-bit PNG with its decode parameters, as a training pipeline writes it, becomes a mesh
    at the posed body's place; without them, in the map's [0, 1] units."""
    t = files[2]
    verts = small_model.forward(np.random.default_rng(7).normal(size=72) * 0.3,
                                dtype=np.float64).vertices[0]
    encoded = t.position_map(verts, SIZE, encoding="bbox")
    png = tmp_path / "frame.png"
    images.save_position_map(png, encoded, bits=16)
    bpy.context.scene.densebody.template_path = str(files[1])
    assert bpy.ops.densebody.mesh_from_map(filepath=str(png)) == {"FINISHED"}
    obj = bpy.context.active_object
    got = body.vertices_of(obj)
    expect = t.resample(images.load_position_map(png, t.mask(SIZE)), SIZE)[0]
    np.testing.assert_allclose(got, expect, atol=2e-6)
    err = np.linalg.norm(got - verts, axis=1)
    assert np.median(err) < 1e-3 and not obj.densebody.is_body
    assert obj.data.materials[0].node_tree.nodes.active.image.filepath.endswith("frame.png")

    os.remove(str(png) + ".json")
    with pytest.raises(RuntimeError, match="units unknown"):    # no guess at the units
        bpy.ops.densebody.mesh_from_map(filepath=str(png))
    assert bpy.ops.densebody.mesh_from_map(filepath=str(png), units="MAP") == {"FINISHED"}
    unit = body.vertices_of(bpy.context.active_object)
    normalised = (verts - encoded.offset[0]) / encoded.scale[0]
    assert np.median(np.linalg.norm(unit - normalised, axis=1)) < 1e-2
    with pytest.raises(RuntimeError, match="no such file"):
        bpy.ops.densebody.mesh_from_map(filepath=str(tmp_path / "none.png"))


def test_mesh_from_map_with_the_smpl_fit(addon, files, small_model, tmp_path):
    t = files[2]
    rng = np.random.default_rng(9)
    verts = small_model.forward(rng.normal(size=72) * 0.3, rng.normal(size=10),
                                dtype=np.float64).vertices[0]
    path = tmp_path / "pred.npy"
    np.save(path, t.position_map(verts, SIZE) + rng.normal(size=(SIZE, SIZE, 3)) * 0.004)
    settings = bpy.context.scene.densebody
    settings.template_path = str(files[1])
    settings.model_path = ""
    with pytest.raises(RuntimeError, match="needs the model file"):
        bpy.ops.densebody.mesh_from_map(filepath=str(path), method="smpl", units="MAP")
    settings.model_path = str(files[0])
    assert bpy.ops.densebody.mesh_from_map(filepath=str(path), method="smpl",
                                           units="MAP") == {"FINISHED"}
    fitted = body.vertices_of(bpy.context.active_object)
    assert np.linalg.norm(fitted - verts, axis=1).mean() < 0.6 * np.linalg.norm(
        t.resample(np.load(path)[None].astype(np.float32), SIZE)[0] - verts, axis=1).mean()


@pytest.mark.blender_binary
@pytest.mark.skipif(BLENDER is None or shutil.which("xvfb-run") is None,
                    reason="needs Debian's blender and xvfb-run")
def test_a_users_walk_through_in_a_debian_blender_window(small_fbx, job_inputs, tmp_path):
    """Blender 3.4.1's own window and event loop: import the FBX, a dataset row over its image
    through the frame camera, the heat map, the map in an Image Editor split off the 3D view,
    a pose change undone, and Bake Dataset running modally with its progress, to the end."""
    from tests.png_reader import write_png
    fbx, _ = small_fbx
    data = job_inputs["data"]
    images_dir, shots, out = tmp_path / "images", tmp_path / "shots", tmp_path / "job"
    shots.mkdir()
    name = data["imagename"][40]
    (images_dir / os.path.dirname(name)).mkdir(parents=True, exist_ok=True)
    w, h = int(np.ravel(data["width"])[0]), int(np.ravel(data["height"])[0])
    picture = np.zeros((h, w, 3), np.uint8)
    picture[..., 1] = 200                                 # green: found in the screenshot
    write_png(images_dir / name, picture)
    empty = tmp_path / "empty.blend"
    subprocess.run([BLENDER, "-b", "--factory-startup", "--python-expr",
                    f"import bpy; bpy.ops.wm.save_as_mainfile(filepath={str(empty)!r})"],
                   capture_output=True, timeout=300, check=True)
    script = os.path.join(ROOT, "tests", "blender", "gui_workflow_script.py")
    proc = subprocess.run(["xvfb-run", "-a", "-s", "-screen 0 1280x1280x24", BLENDER,
                           "--factory-startup", "--enable-event-simulate", str(empty),
                           "-noaudio", "-P", script, "--",
                           str(fbx), str(job_inputs["model"]), str(job_inputs["annot"]),
                           str(images_dir), str(out), str(shots)],
                          capture_output=True, text=True, timeout=600, env=blender_env())
    log = proc.stdout
    assert proc.returncode == 0 and "DONE" in log, log[-4000:] + proc.stderr[-3000:]
    assert "Traceback" not in log + proc.stderr, log[-4000:] + proc.stderr[-3000:]
    for step in ("import", "body", "check", "view_map"):
        assert f"STEP {step} {{'FINISHED'}}" in log, log[-4000:]
    assert "STEP job {'RUNNING_MODAL'}" in log                     # modal: the UI goes on
    for panel in ("body", "pose", "map", "inspect", "dataset", "job"):
        assert f"DRAWN VIEW3D_PT_densebody_{panel}" in log, panel
    assert "AREA 1 DenseBody position map" in log
    undo = json.loads(log.split("UNDO ", 1)[1].splitlines()[0])
    assert undo == {"changed": True, "pose_back": True, "mesh_back": True}
    statuses = [line[len("STATUS "):] for line in log.splitlines() if line.startswith("STATUS")]
    assert any(s.endswith("/300 rows") or "rows/s" in s for s in statuses), statuses
    assert statuses[-1] == "done: 298 frames, 2 rows skipped", statuses
    assert (out / "annot_convert.npy").is_file()
    cancelled = log.split("CANCELLED ", 1)[1].splitlines()[0]
    assert cancelled.startswith("cancelled at ") and "again goes on" in cancelled, cancelled
    assert log.split("RESUMED ", 1)[1].splitlines()[0] == "done: 298 frames, 2 rows skipped"
    esc = tmp_path / "job_esc"
    from tests.dataset_helpers import tree_digest
    mine, theirs = tree_digest(esc), tree_digest(out)
    del mine["job.json"], theirs["job.json"]                 # absolute paths of OUT
    assert mine == theirs                                    # cancelled + resumed = one run
    over = images.load_image(shots / "2_frame_over_image.png")
    green = (over[..., 1] > 0.6) & (over[..., 0] < 0.2) & (over[..., 2] < 0.2)
    assert green.sum() > 20000                             # the frame's image behind the body
    heat = images.load_image(shots / "3_heat_map.png")
    r, b = heat[..., 0], heat[..., 2]
    assert np.sum((b > 0.6) & (r < 0.3)) > 500 and np.sum((r > 0.6) & (b < 0.3)) > 50
    keep = os.environ.get("DENSEBODY_KEEP_SCREENSHOTS")
    if keep:
        for shot in shots.glob("*.png"):
            shutil.copy(shot, os.path.join(keep, "walk_" + shot.name))


def test_the_bake_dataset_dialog_says_scenes_size_and_all_rows(addon):
    """The dialog never shows "Size 0" / "Limit 0": 0 is what the job's arguments take for
    the scene's size and for all rows; the dialog shows those words instead, and a number
    field only for a number."""
    from densebody_addon.ui import dataset_job
    from tests.blender import label_fit
    bpy.context.scene.densebody.map_size = 192
    props = bpy.context.window_manager.operator_properties_last("densebody.bake_dataset")

    def drawn():
        out = []
        root = label_fit.Recorder(400, out)
        fake = type("Dialog", (), {"layout": root, "__getattr__":
                                   lambda self, k: getattr(props, k)})()
        dataset_job.DENSEBODY_OT_bake_dataset.draw(fake, bpy.context)
        for rec in root.every:
            rec.close()
        return [r["text"] for r in out]

    texts = drawn()
    assert "Scene's size (192)" in texts and "All rows" in texts
    assert not any(t.startswith(("Size", "Limit", "First")) for t in texts), texts
    props.scene_size, props.all_rows = False, False
    assert props.size == 192 and props.limit == 100
    texts = drawn()
    assert any(t.startswith("Size:") for t in texts) and any(t.startswith("First:")
                                                             for t in texts)
    props.scene_size = props.all_rows = True
    assert props.size == 0 and props.limit == 0
