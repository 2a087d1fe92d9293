import numpy as np
import pytest

from densebody_addon.core import pickles, smpl


@pytest.mark.parametrize("layout", ["basic", "hmr", "smplx", "own"])
def test_every_layout_loads_the_same_model(model_files, small_body, layout):
    m = smpl.load_model(model_files[layout])
    np.testing.assert_array_equal(m.v_template, small_body.v_template)
    np.testing.assert_array_equal(m.shapedirs, small_body.shapedirs)
    np.testing.assert_array_equal(m.posedirs, small_body.posedirs)
    np.testing.assert_array_equal(m.J_regressor, small_body.J_regressor)
    np.testing.assert_array_equal(m.weights, small_body.weights)
    np.testing.assert_array_equal(m.faces, small_body.faces)
    np.testing.assert_array_equal(m.parents, smpl.SMPL_PARENTS)
    assert ("cocoplus" in m.regressors) == (layout in ("hmr", "own"))


def test_own_npz_has_no_pickles(model_files):
    with np.load(model_files["own"], allow_pickle=False) as data:
        assert data["format"] == smpl.NPZ_FORMAT
        assert all(data[k].dtype != object for k in data.files)


def _set(arr, index, value):
    arr = arr.copy()
    arr[index] = value
    return arr


def _write(tmp_path, data, name="bad.pkl"):
    path = tmp_path / name
    pickles.dump_py2(data, path)
    return path


def _good(body):
    return {"v_template": body.v_template, "shapedirs": body.shapedirs,
            "posedirs": body.posedirs, "J_regressor": pickles.SparseMatrix.from_dense(
                body.J_regressor), "weights": body.weights,
            "kintree_table": body.kintree_table, "f": body.faces}


@pytest.mark.parametrize("key, change, expect", [
    ("posedirs", None, "key 'posedirs': expected this key to be present"),
    ("v_template", lambda a: a[:, :2], "key 'v_template': expected shape (V, 3)"),
    ("shapedirs", lambda a: a[:-1], "key 'shapedirs': expected shape"),
    ("weights", lambda a: np.where(np.arange(a.shape[0])[:, None] == 5, np.nan, a),
     "key 'weights': expected finite values"),
    ("J_regressor", lambda a: pickles.SparseMatrix.from_dense(1.5 * a.to_array()),
     "key 'J_regressor': expected rows that sum to 1"),
    ("J_regressor", lambda a: pickles.SparseMatrix.from_dense(
        a.to_array() * np.where(np.arange(a.shape[0]) == 3, 1.02, 1.0)[:, None]),
     "key 'J_regressor': expected rows that sum to 1, found row 3 sums to 1.0200"),
    ("weights", lambda a: a * 0.98, "key 'weights': expected rows that sum to 1"),
    ("kintree_table", lambda a: _set(a, (0, 3), 6), "key 'kintree_table': expected a tree"),
    ("f", lambda a: a + 10 ** 6, "key 'f': expected vertex indices"),
    # finite in float64, past float32's range: the LBS buffers would overflow
    ("v_template", lambda a: a * 1e39, "key 'v_template': expected values within +-10000"),
    # a body 1e8 m from its origin: float32 keeps nothing of its shape
    ("v_template", lambda a: a + 1e8, "key 'v_template': expected values within +-10000"),
    ("shapedirs", lambda a: _set(a, (3, 1, 2), 5e4), "key 'shapedirs': expected values within"),
    ("posedirs", lambda a: _set(a, (3, 1, 2), -5e4), "key 'posedirs': expected values within"),
])
def test_bad_model_files_name_file_key_and_problem(tmp_path, small_body, key, change, expect):
    data = _good(small_body)
    if change is None:
        del data[key]
    else:
        data[key] = change(data[key])
    path = _write(tmp_path, data)
    with pytest.raises(smpl.ModelFileError) as err:
        smpl.load_model(path)
    assert str(path) in str(err.value)
    assert expect in str(err.value)


def test_missing_and_garbage_files(tmp_path):
    with pytest.raises(smpl.ModelFileError, match="no such file"):
        smpl.load_model(tmp_path / "nope.pkl")
    junk = tmp_path / "junk.pkl"
    junk.write_bytes(b"this is not a pickle")
    with pytest.raises(smpl.ModelFileError, match="junk.pkl"):
        smpl.load_model(junk)


def test_transposed_regressors_are_accepted(tmp_path, small_body):
    data = _good(small_body)
    data["J_regressor"] = small_body.J_regressor.T.copy()
    data["cocoplus_regressor"] = small_body.cocoplus_regressor.T.copy()
    m = smpl.load_model(_write(tmp_path, data))
    np.testing.assert_array_equal(m.J_regressor, small_body.J_regressor)
    assert m.regressor("lsp").shape == (14, small_body.v_template.shape[0])


def test_regressors(small_model, rng):
    out = small_model.forward(rng.normal(size=(3, 72)) * 0.2)
    nv = small_model.num_vertices
    assert small_model.regress(out.vertices, "lsp").shape == (3, 14, 3)
    assert small_model.regress(out.vertices, "cocoplus").shape == (3, 19, 3)
    smpl_joints = small_model.regress(out.vertices, "smpl")
    assert smpl_joints.shape == (3, 24, 3)
    np.testing.assert_allclose(small_model.regress(out.vertices, "lsp"),
                               small_model.regress(out.vertices, "cocoplus")[:, :14])
    # the LSP rows of the synthetic regressor sit on SMPL joints (R ankle = 8, L wrist = 20...)
    np.testing.assert_allclose(small_model.regress(out.vertices, "lsp")[:, [0, 11, 12]],
                               smpl_joints[:, [8, 20, 12]], atol=1e-5)
    with pytest.raises(KeyError, match="no 'h36m' regressor"):
        small_model.regress(np.zeros((nv, 3)), "h36m")


def test_row_sums_within_the_tolerance_load(tmp_path, small_body):
    data = _good(small_body)
    data["weights"] = small_body.weights * 1.005      # files store float32-rounded weights
    smpl.load_model(_write(tmp_path, data))


def test_kintree_with_joints_out_of_order_and_flat_shapedirs(tmp_path, small_body):
    """kintree_table's second row names the joints: columns in any order give the same
    parents; shapedirs stored as (V * 3, B) (some conversions flatten it) are reshaped."""
    data = _good(small_body)
    order = np.random.default_rng(0).permutation(24)
    data["kintree_table"] = small_body.kintree_table[:, order]
    data["shapedirs"] = small_body.shapedirs.reshape(-1, small_body.shapedirs.shape[2])
    m = smpl.load_model(_write(tmp_path, data))
    np.testing.assert_array_equal(m.parents, smpl.SMPL_PARENTS)
    np.testing.assert_array_equal(m.shapedirs, small_body.shapedirs)


def test_a_pickle_of_shared_lists_loads_in_linear_time(tmp_path):
    """'Billion laughs': a list holding one list twice, 30 levels deep, is 200 bytes of
    pickle and 2^30 numbers; the loader walked every reference (hours, hundreds of GB) and
    np.asarray would have built them. Refused at once."""
    import pickle
    import time
    nested = [0.0]
    for _ in range(30):
        nested = [nested, nested]
    path = tmp_path / "laughs.pkl"
    path.write_bytes(pickle.dumps({"v_template": nested}, protocol=2))
    assert path.stat().st_size < 400
    start = time.perf_counter()
    with pytest.raises(smpl.ModelFileError) as err:
        smpl.load_model(path)
    assert "key 'v_template': expected an array of at most 100,000,000 numbers" in str(err.value)
    assert time.perf_counter() - start < 10


def test_a_zip_bomb_npz_is_refused_before_it_unpacks(tmp_path, small_model):
    """An .npz member of zeros deflated a thousandfold (64 MiB here; 1 GiB took 2 GB and 13 s):
    refused from the zip's own sizes, before a byte is unpacked."""
    import zipfile
    path = tmp_path / "bomb.npz"
    small_model.save_npz(tmp_path / "good.npz")
    with zipfile.ZipFile(tmp_path / "good.npz") as good, \
            zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        for info in good.infolist():
            if info.filename != "shapedirs.npy":
                zf.writestr(info.filename, good.read(info))
        with zf.open("shapedirs.npy", "w", force_zip64=True) as fh:
            header = {"descr": "<f8", "fortran_order": False, "shape": (1 << 23,)}
            np.lib.format.write_array_header_2_0(fh, header)
            block = bytes(1 << 20)
            for _ in range(1 << 6):              # 64 MiB of zeros
                fh.write(block)
    assert path.stat().st_size < 4 << 20
    with pytest.raises(smpl.ModelFileError) as err:
        smpl.load_model(path)
    assert "key 'shapedirs'" in str(err.value) and "zip bomb" in str(err.value), err.value


def test_parents_of_the_wrong_length_are_refused(tmp_path, small_model):
    import dataclasses
    path = tmp_path / "m.npz"
    dataclasses.replace(small_model, parents=small_model.parents[:5]).save_npz(path)
    with pytest.raises(smpl.ModelFileError) as err:
        smpl.load_model(path)
    assert "key 'parents': expected 24 entries (one per joint), found 5" in str(err.value)
