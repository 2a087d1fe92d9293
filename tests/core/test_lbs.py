import numpy as np
import pytest
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from densebody_addon.core import lbs

from . import reference_smpl


def _random_axis_angles(rng, n, scale=1.0):
    return rng.normal(size=(n, 3)) * scale


def test_rodrigues_matches_matrix_exponential(rng):
    r = _random_axis_angles(rng, 200, 1.5)
    expected = np.array([expm(reference_smpl.skew(x)) for x in r])
    np.testing.assert_allclose(lbs.rodrigues(r), expected, atol=1e-12)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-8, 1e-4, np.pi - 1e-9, np.pi, np.pi + 1e-9,
                                   2 * np.pi - 1e-9, 2 * np.pi, 3.5 * np.pi])
def test_rodrigues_is_exact_at_awkward_angles(angle, rng):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    r = lbs.rodrigues(angle * axis)
    expected = Rotation.from_rotvec(angle * axis).as_matrix()
    np.testing.assert_allclose(r, expected, atol=2e-15 * max(1.0, angle))
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-14)


def test_rodrigues_float32_stays_float32(rng):
    r = _random_axis_angles(rng, 10).astype(np.float32)
    out = lbs.rodrigues(r)
    assert out.dtype == np.float32
    np.testing.assert_allclose(out, lbs.rodrigues(r.astype(np.float64)), atol=1e-6)


def test_topological_order_rejects_cycles_and_forests():
    assert list(lbs.topological_order(np.array([-1, 0, 0, 1]))) == [0, 1, 2, 3]
    assert list(lbs.topological_order(np.array([2, -1, 1]))) == [1, 2, 0]
    with pytest.raises(ValueError, match="exactly one root"):
        lbs.topological_order(np.array([-1, -1, 0]))
    with pytest.raises(ValueError, match="not connected"):
        lbs.topological_order(np.array([-1, 2, 1]))


def test_forward_matches_slow_reference(small_model, rng):
    pose = rng.normal(size=(3, 72)) * 0.5
    betas = rng.normal(size=(3, 10))
    out = small_model.forward(pose, betas, dtype=np.float64)
    for k in range(3):
        verts, joints = reference_smpl.forward(small_model, pose[k], betas[k])
        np.testing.assert_allclose(out.vertices[k], verts, atol=1e-6, rtol=0)
        np.testing.assert_allclose(out.joints[k], joints, atol=1e-6, rtol=0)
    assert np.max(np.abs(out.vertices - small_model.v_template)) > 0.05  # it did pose


def test_full_size_model_matches_reference_on_one_body(full_body, rng):
    model = full_body.model()
    pose, betas = rng.normal(size=72) * 0.4, rng.normal(size=10)
    out = model.forward(pose, betas, dtype=np.float64)
    verts, joints = reference_smpl.forward(model, pose, betas)
    np.testing.assert_allclose(out.vertices[0], verts, atol=1e-6, rtol=0)
    out32 = model.forward(pose, betas)
    assert out32.vertices.dtype == np.float32
    np.testing.assert_allclose(out32.vertices[0], verts, atol=2e-5, rtol=0)


def test_zero_pose_gives_shaped_template(small_model, rng):
    betas = rng.normal(size=(2, 10))
    out = small_model.forward(np.zeros((2, 72)), betas, dtype=np.float64)
    shaped = small_model.v_template + np.einsum("vck,nk->nvc", small_model.shapedirs, betas)
    np.testing.assert_allclose(out.vertices, shaped, atol=1e-12)
    np.testing.assert_allclose(out.joints, small_model.J_regressor @ shaped, atol=1e-12)


def test_global_rotation_rotates_about_the_root(small_model, rng):
    pose = rng.normal(size=(1, 72)) * 0.3
    rotated = pose.copy()
    rotated[0, :3] = rng.normal(size=3)
    base = small_model.forward(np.concatenate([np.zeros((1, 3)), pose[:, 3:]], 1),
                               dtype=np.float64)
    turned = small_model.forward(rotated, dtype=np.float64)
    rot = lbs.rodrigues(rotated[0, :3])
    root = small_model.rest_joints()[0]
    np.testing.assert_allclose(turned.vertices[0], (base.vertices[0] - root) @ rot.T + root,
                               atol=1e-12)


def test_translation_translates(small_model, rng):
    pose = rng.normal(size=(2, 72)) * 0.3
    t = rng.normal(size=(2, 3))
    a = small_model.forward(pose, dtype=np.float64)
    b = small_model.forward(pose, trans=t, dtype=np.float64)
    np.testing.assert_allclose(b.vertices - a.vertices, np.broadcast_to(t[:, None], a.vertices.shape),
                               atol=1e-12)
    np.testing.assert_allclose(b.joints - a.joints, np.broadcast_to(t[:, None], a.joints.shape),
                               atol=1e-12)


def test_pose_layouts_agree(small_model, rng):
    pose = rng.normal(size=(2, 72)) * 0.5
    mats = lbs.rodrigues(pose.reshape(2, 24, 3))
    ref = small_model.forward(pose, dtype=np.float64).vertices
    for layout in (pose.reshape(2, 24, 3), mats):
        np.testing.assert_allclose(small_model.forward(layout, dtype=np.float64).vertices, ref,
                                   atol=1e-12)
    single = small_model.forward(pose[0], dtype=np.float64).vertices
    np.testing.assert_allclose(single[0], ref[0], atol=1e-12)


def test_fewer_betas_are_zero_padded_and_broadcast(small_model, rng):
    pose = rng.normal(size=(3, 72)) * 0.3
    short = rng.normal(size=4)
    padded = np.concatenate([short, np.zeros(6)])
    a = small_model.forward(pose, short, dtype=np.float64).vertices
    b = small_model.forward(pose, np.tile(padded, (3, 1)), dtype=np.float64).vertices
    np.testing.assert_allclose(a, b, atol=1e-12)
    with pytest.raises(ValueError, match="betas"):
        small_model.forward(pose, np.zeros(11))
    with pytest.raises(ValueError, match="pose has shape"):
        small_model.forward(np.zeros((2, 70)))


def test_pose_correctives_can_be_switched_off(small_model, rng):
    pose = rng.normal(size=(1, 72)) * 0.5
    on = small_model.forward(pose, dtype=np.float64).vertices
    off = small_model.forward(pose, dtype=np.float64, pose_correctives=False).vertices
    assert np.abs(on - off).max() > 1e-4
    # without correctives the result is pure skinning of the rest template
    _, skinning = lbs.rigid_transforms(lbs.rodrigues(pose.reshape(1, 24, 3)),
                                       small_model.rest_joints()[None], small_model.parents)
    homo = np.concatenate([small_model.v_template, np.ones((small_model.num_vertices, 1))], 1)
    per_vertex = np.einsum("vj,jab->vab", small_model.weights, skinning[0])
    np.testing.assert_allclose(off[0], np.einsum("vab,vb->va", per_vertex, homo), atol=1e-12)


def test_skin_chunking_does_not_change_results(small_model, rng):
    rot = lbs.rodrigues(rng.normal(size=(5, 24, 3)) * 0.4)
    joints = np.broadcast_to(small_model.rest_joints(), (5, 24, 3)).copy()
    _, skinning = lbs.rigid_transforms(rot, joints, small_model.parents)
    pts = np.ascontiguousarray(np.broadcast_to(small_model.v_template.T, (5, 3,
                                                                          small_model.num_vertices)))
    wt = np.ascontiguousarray(small_model.weights.T)
    ref = lbs.skin(wt, skinning, pts, chunk=5)
    for chunk in (1, 2, 3):
        np.testing.assert_allclose(lbs.skin(wt, skinning, pts, chunk=chunk), ref, atol=1e-12)


# ---- what mutation testing found untested (tests/MUTATION.md) ---------------------------------
def test_rodrigues_of_integers_is_float64():
    from densebody_addon.core import lbs
    rot = lbs.rodrigues(np.array([[0, 0, 0], [3, 0, 0]]))
    assert rot.dtype == np.float64
    np.testing.assert_allclose(rot[1], lbs.rodrigues(np.array([3.0, 0, 0])), atol=0)


def test_pose_as_rotation_matrices_without_a_batch_axis(small_model, rng):
    from densebody_addon.core import lbs
    pose = rng.normal(size=(24, 3)) * 0.3
    mats = lbs.rodrigues(pose)                                    # (24, 3, 3): one body
    got = lbs.as_rotation_matrices(mats.astype(np.float32), 24, np.float64)
    assert got.shape == (1, 24, 3, 3) and got.dtype == np.float64
    np.testing.assert_allclose(got[0], mats, atol=1e-7)
    a = small_model.forward(mats, dtype=np.float64).vertices
    b = small_model.forward(pose, dtype=np.float64).vertices
    np.testing.assert_allclose(a, b, atol=1e-12)


def test_topological_order_refuses_parents_out_of_range():
    from densebody_addon.core import lbs
    with pytest.raises(ValueError, match="out of range 0..2"):
        lbs.topological_order(np.array([-1, 0, 3]))


def test_subnormal_flush_zeroes_exactly_the_values_below_the_smallest_normal():
    """smpl._flush_subnormals, block by block, against its definition on one whole array:
    every value below float32's smallest normal number (either sign) is 0, every other one
    untouched, across block edges and a last short block."""
    from densebody_addon.core.smpl import _flush_subnormals
    rng = np.random.default_rng(5)
    tiny = np.finfo(np.float32).tiny
    x = rng.normal(size=10_007).astype(np.float32)
    at = rng.choice(len(x), 300, replace=False)
    x[at] = (rng.uniform(-1, 1, 300) * tiny).astype(np.float32)     # subnormal or 0
    x[[0, 99, 100, 10_006]] = [tiny, -tiny * 0.5, np.nextafter(tiny, 0), -tiny]
    want = np.where(np.abs(x) < tiny, np.float32(0), x)
    got = x.copy()
    _flush_subnormals(got, block=100)
    assert np.array_equal(got, want) and got[0] == tiny and got[10_006] == -tiny
    assert np.count_nonzero(got != x) == np.count_nonzero((np.abs(x) < tiny) & (x != 0))


def test_the_models_buffers_hold_no_subnormal_number(small_model):
    """SMPLModel's float32 buffers (every one, the joints' shape directions included, which
    NumPy's einsum leaves in another memory order) are flushed of values below float32's
    smallest normal number: directions of 1e-41 become 0, not subnormals."""
    import copy
    model = copy.deepcopy(small_model)
    model._buffers = {}
    model.shapedirs = model.shapedirs.copy()
    model.shapedirs[:, :, 0] = 1e-41
    buffers = model._prepared(np.float32)
    tiny = np.finfo(np.float32).tiny
    for name, arr in buffers.items():
        if arr.dtype.kind == "f":
            a = np.abs(arr)
            assert not np.any((a > 0) & (a < tiny)), name
    assert not buffers["joint_dirs"][0].any() and not buffers["dirs_cv"][0].any()
