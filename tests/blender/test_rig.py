"""The rigged body: Blender's own evaluation of the armature, shape keys and drivers against the
NumPy LBS (the reference), keyframes on the timeline, motion files in and out, FBX out and in."""
import json

import numpy as np
import pytest

import bpy
import densebody_addon
from densebody_addon.blender import body, rig, scene
from densebody_addon.core import motion
from densebody_addon.core.smpl import JOINT_NAMES

TOL = 1e-5          # metres


@pytest.fixture(scope="module")
def model_file(small_model, tmp_path_factory):
    path = tmp_path_factory.mktemp("rig") / "model.npz"
    small_model.save_npz(path)
    return path


def _rigged(model_file):
    settings = bpy.context.scene.densebody
    settings.model_path, settings.template_path = str(model_file), ""
    assert bpy.ops.densebody.add_body() == {"FINISHED"}
    obj = bpy.context.active_object
    return obj, body.rig_of(obj)


def _world(obj):
    """The evaluated mesh in world space, in SMPL's axes."""
    verts = rig.evaluated_vertices(obj)
    m = np.array(obj.evaluated_get(bpy.context.evaluated_depsgraph_get()).matrix_world)
    to_b = scene.SMPL_TO_BLENDER
    return (scene.to_blender(verts) @ m[:3, :3].T + m[:3, 3]) @ to_b


def _drivers(obj, arm):
    return list(arm.animation_data.drivers) + list(obj.data.shape_keys.animation_data.drivers)


def test_the_rig_has_smpls_joints_weights_shape_keys_and_simple_drivers(addon, model_file,
                                                                       small_model):
    obj, arm = _rigged(model_file)
    assert arm is not None and obj.parent == arm and arm.type == "ARMATURE"
    names = [b.name for b in arm.data.bones]
    assert set(JOINT_NAMES) <= set(names) and rig.ROOT in names
    assert len(names) == 1 + 2 * len(JOINT_NAMES)
    for j, joint in enumerate(JOINT_NAMES):               # SMPL's tree, heads at rest joints
        bone = arm.data.bones[joint]
        parent = small_model.parents[j]
        assert bone.parent.name == (JOINT_NAMES[parent] if parent >= 0 else rig.ROOT)
        assert not bone.use_deform and arm.data.bones[rig.deform_name(joint)].use_deform
        np.testing.assert_allclose(np.array(bone.head_local) @ scene.SMPL_TO_BLENDER,
                                   small_model.rest_joints()[j], atol=1e-6)
        assert arm.pose.bones[joint].rotation_mode == "QUATERNION"
    # vertex groups hold the model's skinning weights
    weights = np.zeros((len(obj.data.vertices), len(JOINT_NAMES)))
    index = {g.index: JOINT_NAMES.index(g.name[len(rig.DEFORM_PREFIX):])
             for g in obj.vertex_groups}
    for v in obj.data.vertices:
        for g in v.groups:
            weights[v.index, index[g.group]] = g.weight
    np.testing.assert_allclose(weights, small_model.weights, atol=1e-7)
    keys = [k.name for k in obj.data.shape_keys.key_blocks]
    assert keys == ["Basis"] + [f"Shape{k:03d}" for k in range(10)] + \
        [f"Pose{k:03d}" for k in range(207)]
    drivers = _drivers(obj, arm)
    assert len(drivers) == 10 + 6 * 24 + 207
    # Blender's simple expressions: evaluated without Python, so they run in untrusted files
    assert all(fc.driver.is_simple_expression and fc.driver.is_valid for fc in drivers)
    assert all(len(fc.keyframe_points) == 0 and len(fc.modifiers) == 0 for fc in drivers)


@pytest.mark.parametrize("correctives", [True, False])
def test_blenders_evaluation_of_the_rig_is_the_numpy_lbs(addon, model_file, small_model,
                                                        correctives):
    """Random poses, non-zero shapes and a root translation: the depsgraph's evaluated mesh
    equals the LBS of core to 1e-5 m, with the pose correctives on and off."""
    obj, arm = _rigged(model_file)
    obj.densebody.pose_correctives = correctives
    rng = np.random.default_rng(11)
    for trial in range(4):
        pose = rng.normal(size=(24, 3)) * 0.5
        betas = rng.normal(size=10) * 1.5
        trans = rng.normal(size=3) * 0.4
        rig.set_pose(arm, pose, betas, trans)
        want = small_model.forward(pose[None], betas[None], trans[None], dtype=np.float64,
                                   pose_correctives=correctives)
        got = rig.evaluated_vertices(obj)
        assert np.abs(got - want.vertices[0]).max() < TOL, trial
        # the joints: each control bone's posed head is SMPL's posed joint (of the shaped
        # rest joints, which follow the betas)
        heads = np.array([arm.pose.bones[j].head for j in JOINT_NAMES]) @ scene.SMPL_TO_BLENDER
        np.testing.assert_allclose(heads, want.joints[0], atol=TOL)
        other = small_model.forward(pose[None], betas[None], trans[None], dtype=np.float64,
                                    pose_correctives=not correctives).vertices[0]
        assert np.abs(other - want.vertices[0]).max() > 10 * TOL     # the toggle matters
        np.testing.assert_allclose(rig.get_pose(arm, small_model)[0], pose, atol=1e-6)


def test_rest_joints_follow_the_betas(addon, model_file, small_model):
    obj, arm = _rigged(model_file)
    betas = np.array([2.0, -1.5, 1.0, 0.5, -2.0, 1.0, 0.0, 0.3, -0.7, 1.2])
    rig.set_pose(arm, np.zeros((24, 3)), betas)
    bpy.context.view_layer.update()
    heads = np.array([arm.pose.bones[j].head for j in JOINT_NAMES]) @ scene.SMPL_TO_BLENDER
    rest = small_model.rest_joints(betas)
    np.testing.assert_allclose(heads, rest, atol=1e-6)
    assert np.abs(rest - small_model.rest_joints()).max() > 0.01        # they did move
    np.testing.assert_allclose(rig.evaluated_vertices(obj), small_model.v_template +
                               small_model.shapedirs @ betas, atol=1e-6)


def _lerp_pose(arm, q0, q1, t):
    """The SMPL pose Blender shows between two keys: quaternions interpolated component by
    component (Blender normalises them), in each bone's frame."""
    q = (1 - t) * q0 + t * q1
    return np.einsum("jac,jc->ja", rig.bone_frames(arm), motion.quaternion_to_axis_angle(q))


def test_keyed_shape_and_pose_play_on_the_timeline(addon, model_file, small_model):
    """Keys at frames 1 and 11: the mesh at each key is the LBS of its pose and shape; between
    them, of the interpolated betas and quaternions (so a keyed beta changes the mesh from
    frame to frame, rest joints included)."""
    obj, arm = _rigged(model_file)
    scn = bpy.context.scene
    rng = np.random.default_rng(3)
    poses = rng.normal(size=(2, 24, 3)) * 0.4
    betas = np.array([np.zeros(10), rng.normal(size=10) * 2])
    trans = np.array([[0.0, 0.0, 0.0], [0.5, 0.1, -0.3]])
    for frame, p, b, t in zip((1, 11), poses, betas, trans):
        scn.frame_set(frame)
        rig.set_pose(arm, p, b, t)
        assert bpy.ops.densebody.key_pose() == {"FINISHED"}
    for fc in rig.action_fcurves(arm):
        for point in fc.keyframe_points:
            point.interpolation = "LINEAR"
    frames = rig.bone_frames(arm)
    q = motion.axis_angle_to_quaternion(np.einsum("jca,tjc->tja", frames, poses))
    meshes = {}
    for frame in (1, 6, 11):
        scn.frame_set(frame)
        t = (frame - 1) / 10
        pose = _lerp_pose(arm, q[0], q[1], t)
        want = small_model.forward(pose[None], (1 - t) * betas[0] + t * betas[1],
                                   (1 - t) * trans[0] + t * trans[1], dtype=np.float64)
        meshes[frame] = rig.evaluated_vertices(obj)
        assert np.abs(meshes[frame] - want.vertices[0]).max() < TOL, frame
        np.testing.assert_allclose(rig.get_betas(arm), (1 - t) * betas[0] + t * betas[1],
                                   atol=1e-6)
    assert np.abs(meshes[6] - meshes[1]).max() > 0.01 < np.abs(meshes[6] - meshes[11]).max()


def test_a_turned_root_bone_is_folded_into_the_written_pose(addon, model_file, small_model):
    obj, arm = _rigged(model_file)
    rng = np.random.default_rng(5)
    pose, betas = rng.normal(size=(24, 3)) * 0.3, rng.normal(size=10)
    rig.set_pose(arm, pose, betas, (0.1, 0.2, 0.3))
    root = arm.pose.bones[rig.ROOT]
    root.rotation_quaternion = motion.axis_angle_to_quaternion(
        rig.root_frame(arm).T @ np.array([0.3, -0.8, 0.2])).tolist()
    seen = rig.evaluated_vertices(obj)
    p, b, t = rig.get_pose(arm, small_model)
    np.testing.assert_allclose(small_model.forward(p[None], b[None], t[None],
                                                   dtype=np.float64).vertices[0], seen, atol=TOL)


def test_shape_and_pose_written_back_and_read_again(addon, model_file, small_model, tmp_path):
    obj, arm = _rigged(model_file)
    scn = bpy.context.scene
    rng = np.random.default_rng(8)
    poses, betas = rng.normal(size=(5, 24, 3)) * 0.4, np.tile(rng.normal(size=10), (5, 1))
    trans = rng.normal(size=(5, 3)) * 0.2
    rig.key_motion(arm, poses, betas, trans, frame_start=3)
    scn.frame_start, scn.frame_end = 3, 7
    scn.frame_set(5)
    out = tmp_path / "motion.npz"
    assert bpy.ops.densebody.save_pose(filepath=str(out)) == {"FINISHED"}
    assert scn.frame_current == 5                                  # put back
    back = motion.read_motion(out)
    assert back.up == "y" and back.fps == pytest.approx(scn.render.fps / scn.render.fps_base)
    np.testing.assert_allclose(back.poses, poses, atol=1e-5)
    np.testing.assert_allclose(back.betas, betas, atol=1e-6)
    np.testing.assert_allclose(back.trans, trans, atol=1e-6)
    one = tmp_path / "pose.json"
    assert bpy.ops.densebody.save_pose(filepath=str(one), frames="CURRENT") == {"FINISHED"}
    saved = json.loads(one.read_text())
    np.testing.assert_allclose(np.reshape(saved["pose"], (24, 3)), poses[2], atol=1e-5)
    np.testing.assert_allclose(saved["betas"], betas[2], atol=1e-6)
    np.testing.assert_allclose(saved["trans"], trans[2], atol=1e-6)
    # and loaded onto another body: the same meshes
    assert bpy.ops.densebody.add_body() == {"FINISHED"}
    other = bpy.context.active_object
    assert bpy.ops.densebody.load_motion(filepath=str(out), frame_start=20) == {"FINISHED"}
    scn.frame_set(22)
    np.testing.assert_allclose(rig.evaluated_vertices(other), small_model.forward(
        poses[2][None], betas[2][None], trans[2][None], dtype=np.float64).vertices[0], atol=TOL)


def test_an_amass_smplh_sequence_plays_standing_at_its_frame_rate(addon, model_file,
                                                                 small_model, tmp_path):
    """AMASS's SMPL-H layout (156 values: 22 body joints, then 15 per hand; the first joint of
    each hand for SMPL's hand joints), 120 fps, z up: keyed every 4th frame at 30 fps, the
    world-space mesh at each key is the LBS of the file's frame in AMASS's own (z up) world,
    which is Blender's."""
    obj, arm = _rigged(model_file)
    rng = np.random.default_rng(21)
    frames = 12
    poses = rng.normal(size=(frames, 156)) * 0.3
    trans = rng.normal(size=(frames, 3)) * 0.3
    betas = rng.normal(size=16)
    path = tmp_path / "walk_poses.npz"
    np.savez(path, poses=poses, trans=trans, betas=betas, mocap_framerate=120.0,
             gender="female", dmpls=np.zeros((frames, 8)))
    assert bpy.ops.densebody.load_motion(filepath=str(path), frame_start=1, step=4) == \
        {"FINISHED"}
    scn = bpy.context.scene
    assert scn.render.fps / scn.render.fps_base == pytest.approx(30.0)
    assert (scn.frame_start, scn.frame_end) == (1, 3)
    smpl = np.concatenate([poses[:, :66], poses[:, 66:69], poses[:, 111:114]], 1)
    for k, frame in enumerate((1, 2, 3)):
        scn.frame_set(frame)
        i = 4 * k
        want = small_model.forward(smpl[i], betas[:10], trans[i], dtype=np.float64).vertices[0]
        world = _world(obj) @ scene.SMPL_TO_BLENDER.T                  # Blender's axes
        np.testing.assert_allclose(world, want, atol=TOL)               # z up as AMASS's
    saved = tmp_path / "again.npz"                    # written back in the file's world
    assert bpy.ops.densebody.save_pose(filepath=str(saved)) == {"FINISHED"}
    back = motion.read_motion(saved)
    assert back.up == "z" and len(back) == 3
    np.testing.assert_allclose(back.poses.reshape(3, 72), smpl[::4], atol=1e-5)
    np.testing.assert_allclose(back.trans, trans[::4], atol=1e-6)
    with pytest.raises(RuntimeError, match="72 .SMPL., 156 .SMPL-H. or 165"):
        np.savez(tmp_path / "bad.npz", poses=np.zeros((3, 70)))
        bpy.ops.densebody.load_motion(filepath=str(tmp_path / "bad.npz"))


def test_snap_to_ground_moves_the_root_and_its_keys(addon, model_file):
    obj, arm = _rigged(model_file)
    rng = np.random.default_rng(2)
    poses = rng.normal(size=(3, 24, 3)) * 0.3
    rig.key_motion(arm, poses, np.zeros((3, 10)), [[0, 0.3, 0], [0, 0.5, 0], [0, 0.4, 0]])
    bpy.context.scene.frame_set(2)
    before = rig.ground_offset(obj)
    assert abs(before) > 0.1
    assert bpy.ops.densebody.snap_to_ground() == {"FINISHED"}
    assert rig.ground_offset(obj) == pytest.approx(0.0, abs=1e-6)
    bpy.context.scene.frame_set(3)                    # the whole root track moved with it
    bpy.context.scene.frame_set(2)
    assert rig.ground_offset(obj) == pytest.approx(0.0, abs=1e-6)


def test_the_exported_fbx_imports_again_with_its_animation(addon, model_file, small_model,
                                                           tmp_path):
    obj, arm = _rigged(model_file)
    rng = np.random.default_rng(4)
    count = 4
    poses, betas = rng.normal(size=(count, 24, 3)) * 0.4, rng.normal(size=(count, 10))
    trans = rng.normal(size=(count, 3)) * 0.3
    rig.key_motion(arm, poses, betas, trans, frame_start=1)
    scn = bpy.context.scene
    scn.frame_start, scn.frame_end = 1, count
    out = tmp_path / "body.fbx"
    assert bpy.ops.densebody.export_animation(filepath=str(out), format="FBX") == {"FINISHED"}
    obj.hide_viewport = arm.hide_viewport = True
    before = set(bpy.data.objects)
    bpy.ops.import_scene.fbx(filepath=str(out), anim_offset=0.0)
    new = set(bpy.data.objects) - before
    (mesh,) = [o for o in new if o.type == "MESH"]
    assert any(o.type == "ARMATURE" for o in new)
    assert len(mesh.data.shape_keys.key_blocks) == 218
    for frame in (1, 3, 4):
        scn.frame_set(frame)
        k = frame - 1
        want = small_model.forward(poses[k][None], betas[k][None], trans[k][None],
                                   dtype=np.float64).vertices[0]
        np.testing.assert_allclose(_world(mesh), want, atol=TOL)


def test_alembic_is_offered_only_where_blender_has_it(addon, monkeypatch):
    from densebody_addon.ui import motion as ui_motion
    monkeypatch.setattr(ui_motion, "_alembic", lambda: False)
    assert [i[0] for i in ui_motion.export_format_items(None, None)] == ["FBX"]
    monkeypatch.setattr(ui_motion, "_alembic", lambda: True)
    assert [i[0] for i in ui_motion.export_format_items(None, None)] == ["ABC", "FBX"]


def test_the_panels_tools_read_the_rigged_bodys_evaluated_mesh(addon, model_file, small_body,
                                                              tmp_path):
    """Show Position Map works on what Blender shows: the rig's evaluation."""
    from densebody_addon.blender import images
    from densebody_addon.core import posmap, uvmap
    t = uvmap.UVTemplate(small_body.texcoords, small_body.faces_vt, small_body.faces,
                         small_body.vt_to_v, len(small_body.v_template),
                         rest_vertices=small_body.v_template)
    t.add_lookup(posmap.rasterized_lookup(t.texcoords, t.vt_faces, 64, 2))
    tpl = tmp_path / "t.npz"
    t.save(tpl)
    settings = bpy.context.scene.densebody
    settings.model_path, settings.template_path, settings.map_size = str(model_file), str(tpl), 64
    assert bpy.ops.densebody.add_body() == {"FINISHED"}
    obj = bpy.context.active_object
    rig.set_pose(body.rig_of(obj), np.random.default_rng(1).normal(size=(24, 3)) * 0.3,
                 np.ones(10))
    assert bpy.ops.densebody.show_position_map() == {"FINISHED"}
    want = t.position_map(rig.evaluated_vertices(obj), 64, encoding="bbox").maps[0]
    np.testing.assert_allclose(images.image_to_array(bpy.data.images[body.MAP_IMAGE]), want,
                               atol=1e-6)
    rest = t.position_map(small_body.v_template, 64, encoding="bbox").maps[0]
    assert np.abs(want - rest).max() > 0.05                      # not the rest mesh's map
