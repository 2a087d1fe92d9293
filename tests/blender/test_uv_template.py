import json

import numpy as np
import pytest

import bpy
from densebody_addon.blender import importer, scene, template
from densebody_addon.core import uvmap

from .conftest import BLENDER, permuted_body, run_script


def _assert_same_as_generator(tpl, body, exact=True):
    np.testing.assert_array_equal(tpl.vt_to_v, body.vt_to_v)
    np.testing.assert_array_equal(tpl.faces, body.faces)
    np.testing.assert_array_equal(tpl.vt_faces, body.faces_vt)
    np.testing.assert_array_equal(tpl.texcoords, body.texcoords)
    offsets = tpl.v_to_vt_offsets
    for v in (0, len(offsets) // 2, len(offsets) - 2):
        np.testing.assert_array_equal(tpl.v_to_vt[v], np.flatnonzero(body.vt_to_v == v))


def test_fbx_has_the_official_structure(small_fbx, small_body):
    mesh = importer.import_mesh(small_fbx[0])
    assert mesh.object_name == "m_avg" and mesh.armature == "Armature"
    assert "m_avg_root" in mesh.bones and "m_avg_L_Hip" in mesh.bones and len(mesh.bones) == 25
    assert mesh.shape_keys[1:11] == [f"Shape{k:03d}" for k in range(10)]
    assert mesh.shape_keys[-1] == "Pose206" and len(mesh.shape_keys) == 1 + 10 + 207
    assert len(mesh.vertex_groups) == 24
    assert set(np.unique(mesh.loop_total)) == {3, 4}
    assert len(mesh.uv_layers) == 1
    arm = bpy.data.objects[mesh.armature]
    assert all(pb.rotation_mode == "QUATERNION" for pb in arm.pose.bones)
    # vertex groups carry the LBS weights
    obj = bpy.data.objects[mesh.object_name]
    group = obj.vertex_groups["m_avg_L_Knee"].index
    weights = np.zeros(len(obj.data.vertices))
    for v in obj.data.vertices:
        for g in v.groups:
            if g.group == group:
                weights[v.index] = g.weight
    np.testing.assert_allclose(weights, small_body.weights[:, 4], atol=1e-6)


def test_fbx_round_trip_gives_the_generators_template(small_fbx, small_body):
    tpl, report = template.template_from_file(*small_fbx)
    _assert_same_as_generator(tpl, small_body)
    assert report["model_fit"]["residual_max"] < 1e-6
    assert report["model_fit"]["scale"] == pytest.approx(0.01)  # exported at global scale 100
    rep = report["template"]
    counts = np.bincount(small_body.vt_to_v)
    assert rep["seam_vertices"] == int(np.sum(counts > 1))
    assert rep["uv_vertices"] == len(small_body.texcoords)
    assert rep["charts"] == len(small_body.chart_names)
    assert rep["overlapping_uv_triangles"] == 0 and rep["flipped_uv_triangles"] == 0


def test_obj_export_round_trip_gives_the_same_template(small_fbx, small_body, tmp_path):
    importer.import_mesh(small_fbx[0])
    obj_path = tmp_path / "body_template.obj"
    bpy.ops.wm.obj_export(filepath=str(obj_path), export_selected_objects=False, export_uv=True,
                          export_normals=False, export_materials=False, apply_modifiers=False)
    scene.reset_scene()
    tpl, _ = template.template_from_file(obj_path, small_fbx[1])
    _assert_same_as_generator(tpl, small_body)


@pytest.mark.blender_binary
@pytest.mark.skipif(BLENDER is None, reason="Debian's blender is not installed")
def test_obj_round_trip_under_debian_blender(small_fbx, small_body, tmp_path):
    """The OBJ written by Blender 5.0 gives the generator's template under Blender 3.4.1 too
    (its OBJ importer is another operator)."""
    importer.import_mesh(small_fbx[0])
    obj_path = tmp_path / "body_template.obj"
    bpy.ops.wm.obj_export(filepath=str(obj_path), export_selected_objects=False, export_uv=True,
                          export_normals=False, export_materials=False, apply_modifiers=False)
    out = tmp_path / "t.npz"
    proc = run_script("uv_template.py", "--mesh", obj_path, "--smpl", small_fbx[1], "--out", out,
                      blender=True)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    _assert_same_as_generator(uvmap.UVTemplate.load(out), small_body)


def test_blend_file_is_accepted(small_fbx, small_body, tmp_path):
    importer.import_mesh(small_fbx[0])
    blend = tmp_path / "body.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    scene.reset_scene()
    tpl, report = template.template_from_file(blend, small_fbx[1])
    _assert_same_as_generator(tpl, small_body)
    assert report["mesh"]["object"] == "m_avg"


def test_without_model_triangulation_is_deterministic_fans(small_fbx, small_body):
    tpl, report = template.template_from_file(small_fbx[0])
    sizes = np.array([len(p) for p in small_body.polygons])
    assert len(tpl.faces) == int(np.sum(sizes - 2))
    np.testing.assert_array_equal(tpl.texcoords, small_body.texcoords)
    np.testing.assert_array_equal(tpl.vt_to_v[tpl.vt_faces], tpl.faces)
    assert "model_fit" not in report
    # the documented rule: polygon (c0, c1, ..., cn) -> (c0, ck, ck+1), in polygon order
    scene.reset_scene()
    mesh = importer.import_mesh(small_fbx[0])
    expect = [(mesh.corner_v[s], mesh.corner_v[s + k], mesh.corner_v[s + k + 1])
              for s, n in zip(mesh.loop_start, mesh.loop_total) for k in range(1, n - 1)]
    np.testing.assert_array_equal(tpl.faces, np.array(expect))
    # fans keep each polygon's orientation: no UV triangle turns over
    assert report["template"]["flipped_uv_triangles"] == 0
    assert report["template"]["degenerate_uv_triangles"] == 0
    scene.reset_scene()
    again, _ = template.template_from_file(small_fbx[0])
    np.testing.assert_array_equal(again.faces, tpl.faces)


def test_unmatched_model_triangles_are_reported(small_fbx, small_body, tmp_path):
    model = small_body.model()
    faces = model.faces.copy()
    quad = next(p for p in small_body.polygons if len(p) == 4)
    k = int(np.flatnonzero(np.all(np.isin(faces, quad), axis=1))[0])
    far = int(np.argmax(np.linalg.norm(small_body.v_template - small_body.v_template[quad[0]],
                                       axis=1)))
    faces[k] = (quad[0], quad[1], far)  # a triangle that lies in no polygon
    model.faces = faces
    path = tmp_path / "odd_model.npz"
    model.save_npz(path)
    with pytest.raises(uvmap.TemplateError, match="1 triangles .* lie in no polygon"):
        template.template_from_file(small_fbx[0], path)
    scene.reset_scene()
    tpl, report = template.template_from_file(small_fbx[0], path, allow_unmatched=True)
    assert report["unmatched_model_triangles"] == [k] and len(tpl.faces) == len(faces) - 1


def test_template_file_round_trip_and_metadata(small_fbx, tmp_path):
    tpl, _ = template.template_from_file(*small_fbx)
    path = tmp_path / "t.npz"
    tpl.save(path)
    back = uvmap.UVTemplate.load(path)
    for key in ("texcoords", "vt_faces", "faces", "vt_to_v"):
        np.testing.assert_array_equal(getattr(back, key), getattr(tpl, key))
    assert back.meta["uv_layer"] == "UVMap" and len(back.meta["source_sha256"]) == 64
    assert back.meta["convention_version"] == uvmap.CONVENTION_VERSION
    assert back.meta["num_vertices"] == tpl.num_vertices
    assert back.meta["num_uv_vertices"] == len(tpl.texcoords)
    assert back.meta["num_faces"] == len(tpl.faces)
    with np.load(path, allow_pickle=False) as data:  # plain arrays only
        assert "v_to_vt_offsets" in data.files


def test_fbx_template_keeps_its_rest_mesh_in_the_model_frame(small_fbx, small_body, tmp_path):
    """The FBX holds centimetres, z up; the template's rest mesh is the model's metres, y up."""
    mesh = importer.import_mesh(small_fbx[0])
    assert np.ptp(mesh.vertices[:, 2]) > 50 * np.ptp(small_body.v_template[:, 1]) / 1.01
    tpl, _ = template.template_from_file(*small_fbx)
    np.testing.assert_allclose(tpl.rest_vertices, small_body.v_template, atol=1e-5)
    tpl.save(tmp_path / "t.npz")
    back = uvmap.UVTemplate.load(tmp_path / "t.npz")
    assert back.meta["rest_frame"] == "model" and back.meta["template_version"] == 2
    # a version-1 file (rest mesh in the FBX's frame) still loads, and says so
    with np.load(tmp_path / "t.npz", allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    meta = json.loads(str(arrays["meta"]))
    del meta["template_version"], meta["rest_frame"]
    arrays["meta"] = np.array(json.dumps(meta))
    arrays["rest_vertices"] = mesh.vertices.astype(np.float32)
    np.savez(tmp_path / "v1.npz", **arrays)
    old = uvmap.UVTemplate.load(tmp_path / "v1.npz")
    assert old.meta["rest_frame"] == "mesh file"
    np.testing.assert_array_equal(old.rest_vertices, mesh.vertices.astype(np.float32))


def test_shuffled_vertex_order_is_caught(small_body, small_fbx, tmp_path):
    bad = tmp_path / "shuffled.fbx"
    scene.write_synthetic_fbx(permuted_body(small_body), bad)
    scene.reset_scene()
    with pytest.raises(uvmap.TemplateError, match="vertex order does not match"):
        template.template_from_file(bad, small_fbx[1])


# ---- command line: bad input gets one line, exit status 2, no output file ----

def _write_no_mesh_fbx(path):
    scene.reset_scene()
    arm = bpy.data.objects.new("Armature", bpy.data.armatures.new("Armature"))
    bpy.context.scene.collection.objects.link(arm)
    scene.export_fbx(path)


def _write_no_uv_fbx(path, body):
    scene.reset_scene()
    scene.make_mesh_object("m_avg", scene.to_blender(body.v_template), body.polygons)
    scene.export_fbx(path)


@pytest.fixture(scope="module")
def bad_inputs(small_body, small_fbx, tmp_path_factory):
    from densebody_addon.core import synthetic
    d = tmp_path_factory.mktemp("bad")
    (d / "text.fbx").write_text("this is not an FBX file\n")
    _write_no_mesh_fbx(d / "no_mesh.fbx")
    _write_no_uv_fbx(d / "no_uv.fbx", small_body)
    other = synthetic.make_body(seed=3, resolution=0.3).model()
    other.save_npz(d / "other_model.npz")
    scene.write_synthetic_fbx(permuted_body(small_body), d / "shuffled.fbx")
    fbx, model = small_fbx
    return {
        "not_fbx": ([d / "text.fbx"], "not an FBX file"),
        "no_mesh": ([d / "no_mesh.fbx"], "no mesh object"),
        "no_uv": ([d / "no_uv.fbx"], "has no UV layer"),
        "vertex_count": ([fbx, d / "other_model.npz"], "vertices, "),
        "vertex_order": ([d / "shuffled.fbx", model], "vertex order does not match"),
        "missing_mesh": ([d / "missing.fbx"], "no such file"),
        "missing_model": ([fbx, d / "missing_model.pkl"], "no such file"),
    }


@pytest.mark.parametrize("case", ["not_fbx", "no_mesh", "no_uv", "vertex_count", "vertex_order",
                                  "missing_mesh", "missing_model"])
def test_bad_input_exits_2_with_one_line(bad_inputs, case, tmp_path, capsys):
    from blender_scripts import uv_template
    files, expect = bad_inputs[case]
    out = tmp_path / "t.npz"
    args = ["--mesh", str(files[0]), "--out", str(out)]
    if len(files) > 1:
        args += ["--smpl", str(files[1])]
    with pytest.raises(SystemExit) as exit_info:
        uv_template.main(["uv_template.py"] + args)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and expect in err[0]
    assert str(files[-1] if case == "missing_model" else files[0]) in err[0]
    assert not out.exists() and not list(tmp_path.iterdir())


def test_command_line_under_python(small_fbx, tmp_path):
    out, js = tmp_path / "t.npz", tmp_path / "r.json"
    proc = run_script("uv_template.py", "--mesh", small_fbx[0], "--smpl", small_fbx[1],
                      "--out", out, "--json", js)
    assert proc.returncode == 0, proc.stderr
    assert "seam vertices" in proc.stdout and "vertex order matches" in proc.stdout
    assert json.loads(js.read_text())["template"]["charts"] == 64
    bad = run_script("uv_template.py", "--mesh", tmp_path / "nope.fbx", "--out", tmp_path / "x.npz")
    assert bad.returncode == 2 and "nope.fbx: no such file" in bad.stderr


@pytest.mark.blender_binary
@pytest.mark.skipif(BLENDER is None, reason="Debian's blender is not installed")
def test_command_line_under_debian_blender(small_fbx, small_body, tmp_path):
    out = tmp_path / "t.npz"
    proc = run_script("uv_template.py", "--mesh", small_fbx[0], "--smpl", small_fbx[1],
                      "--out", out, blender=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    _assert_same_as_generator(uvmap.UVTemplate.load(out), small_body)
    bad = run_script("uv_template.py", "--mesh", tmp_path / "nope.fbx", "--out", tmp_path / "x.npz",
                     blender=True)
    assert bad.returncode == 2 and "nope.fbx: no such file" in bad.stderr
