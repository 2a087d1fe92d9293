import numpy as np

from densebody_addon.core import smpl, synthetic


def _uv_areas(body):
    uv = body.texcoords[body.faces_vt].astype(np.float64)
    e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    return 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])


def test_full_body_has_smpl_like_size_and_polygons(full_body):
    nv, nf = len(full_body.v_template), len(full_body.faces)
    assert 6500 <= nv <= 7500 and 13000 <= nf <= 14500
    sizes = np.array([len(p) for p in full_body.polygons])
    assert set(sizes) == {3, 4} and np.mean(sizes == 4) > 0.85
    assert np.sum(np.where(sizes == 4, 2, 1)) == nf
    assert len(full_body.texcoords) > nv * 1.05   # seams: more UV vertices than vertices


def test_body_is_human_shaped_in_smpl_frame(full_body):
    v, j = full_body.v_template, full_body.joints
    height = np.ptp(v[:, 1])
    assert 1.6 < height < 1.85
    np.testing.assert_allclose(j[0], 0, atol=0.02)                      # pelvis at the origin
    names = smpl.JOINT_NAMES
    at = {n: j[i] for i, n in enumerate(names)}
    assert at["Head"][1] > at["Neck"][1] > at["Spine3"][1] > at["Pelvis"][1] > at["L_Knee"][1]
    assert at["L_Hip"][0] > 0 > at["R_Hip"][0] and at["L_Wrist"][0] > 0.5   # x to the left
    assert at["L_Foot"][2] > at["L_Ankle"][2]                                # feet point to +z
    np.testing.assert_allclose(full_body.J_regressor @ v, j, atol=1e-12)
    assert np.all(full_body.J_regressor >= 0) and np.count_nonzero(full_body.J_regressor) < 24 * 60


def test_uv_atlas_is_a_valid_demanding_layout(full_body):
    tc = full_body.texcoords
    assert tc.min() >= 0 and tc.max() <= 1
    areas = _uv_areas(full_body)
    assert np.all(areas > 0), "no flipped UV triangles"
    # charts do not overlap: their bounding boxes are disjoint
    poly_tc = [tc[p] for p in full_body.polygon_vt]
    boxes = []
    for c in range(len(full_body.chart_names)):
        pts = np.concatenate([poly_tc[k] for k in np.flatnonzero(full_body.polygon_chart == c)])
        boxes.append((pts.min(0), pts.max(0)))
    for a in range(len(boxes)):
        for b in range(a + 1, len(boxes)):
            sep = np.any(boxes[a][1] <= boxes[b][0]) or np.any(boxes[b][1] <= boxes[a][0])
            assert sep, (full_body.chart_names[a], full_body.chart_names[b])
    assert len(boxes) >= 40
    assert 0.5 < areas.sum() < 0.75                 # tightly packed, as a real layout
    pixel = 1.0 / 256 ** 2
    assert np.mean(areas < pixel) > 0.25            # many triangles smaller than a pixel at 256
    assert areas.max() / areas.min() > 30


def test_texcoords_are_distinct_vertex_uv_pairs_sorted(full_body):
    corner_v = np.concatenate(full_body.polygons)
    corner_t = np.concatenate(full_body.polygon_vt)
    np.testing.assert_array_equal(full_body.vt_to_v[corner_t], corner_v)
    keys = np.column_stack([full_body.vt_to_v, full_body.texcoords])
    assert len(np.unique(keys, axis=0)) == len(keys)
    order = np.lexsort((full_body.texcoords[:, 1], full_body.texcoords[:, 0], full_body.vt_to_v))
    np.testing.assert_array_equal(order, np.arange(len(order)))
    # faces and faces_vt agree corner by corner
    np.testing.assert_array_equal(full_body.vt_to_v[full_body.faces_vt], full_body.faces)


def test_faces_split_the_polygons(full_body):
    poly_of = {}
    for k, p in enumerate(full_body.polygons):
        poly_of.setdefault(frozenset(p.tolist()), k)
    tri_sets = [frozenset(f.tolist()) for f in full_body.faces]
    covered = {}
    for t in tri_sets:
        owners = [k for s, k in poly_of.items() if t <= s] if t not in poly_of else [poly_of[t]]
        assert len(owners) == 1
        covered[owners[0]] = covered.get(owners[0], 0) + 1
    assert len(covered) == len(full_body.polygons)


def test_weights_are_smooth_sparse_partitions_of_unity(full_body):
    w = full_body.weights
    np.testing.assert_allclose(w.sum(1), 1, atol=1e-12)
    assert np.all(w >= 0) and np.count_nonzero(w, axis=1).max() <= 4
    edges = np.concatenate([full_body.faces[:, [0, 1]], full_body.faces[:, [1, 2]]])
    jump = np.abs(w[edges[:, 0]] - w[edges[:, 1]]).sum(1)
    assert np.percentile(jump, 99) < 0.5 and jump.max() < 1.5
    assert np.all(w.max(0) > 0.3), "every joint drives some vertices"


def test_shape_directions_change_the_body_in_human_ways(full_body):
    m = full_body.model()
    height = lambda b: np.ptp(m.forward(np.zeros(72), b, dtype=np.float64).vertices[0, :, 1])  # noqa
    base = height(np.zeros(10))
    assert height(np.eye(10)[0] * 2) > base * 1.05
    legs = m.forward(np.zeros(72), np.eye(10)[2] * 2, dtype=np.float64)
    knee_drop = legs.joints[0, 4, 1] - full_body.joints[4, 1]
    assert knee_drop < -0.01
    assert np.linalg.matrix_rank(full_body.shapedirs.reshape(-1, 10)) == 10
    assert np.linalg.matrix_rank(full_body.posedirs.reshape(-1, 207)) == 207
    assert np.abs(full_body.posedirs).max() < 0.05


def test_deterministic_for_a_seed():
    a, b = synthetic.make_body(seed=5, resolution=0.3), synthetic.make_body(seed=5, resolution=0.3)
    c = synthetic.make_body(seed=6, resolution=0.3)
    np.testing.assert_array_equal(a.v_template, b.v_template)
    np.testing.assert_array_equal(a.faces, b.faces)
    np.testing.assert_array_equal(a.posedirs, b.posedirs)
    assert not np.array_equal(a.faces, c.faces)


def test_writers_produce_files_that_load(tmp_path, small_body):
    synthetic.write_basic_model_pkl(small_body, tmp_path / "m.pkl")
    raw = (tmp_path / "m.pkl").read_bytes()
    assert b"chumpy.ch" in raw and b"J_regressor_prior" in raw and b"bs_style" in raw
    m = smpl.load_model(tmp_path / "m.pkl")
    np.testing.assert_array_equal(m.faces, small_body.faces)


def test_basic_model_pkl_has_the_official_keys(tmp_path, small_body):
    """Every key of the official basicModel pkl is there (the loader must pass over the ones it
    does not use), and vert_sym_idxs pairs each vertex with its mirror image."""
    from densebody_addon.core import pickles
    synthetic.write_basic_model_pkl(small_body, tmp_path / "m.pkl")
    data = pickles.load(tmp_path / "m.pkl")
    assert set(data) == {"J_regressor_prior", "f", "J_regressor", "kintree_table", "J",
                         "weights_prior", "weights", "vert_sym_idxs", "posedirs",
                         "pose_training_info", "bs_style", "v_template", "shapedirs", "bs_type"}
    sym = np.asarray(data["vert_sym_idxs"])
    v = small_body.v_template
    assert np.array_equal(sym[sym], np.arange(len(v)))
    np.testing.assert_allclose(v[sym] * [-1, 1, 1], v, atol=1e-9)
