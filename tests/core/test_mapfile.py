"""core.mapfile: a map file's decode parameters from its sidecar or its dataset job's
annot_convert.npy, and the one error type for what is wrong with them (no Blender)."""
import json
import os

import numpy as np
import pytest

from densebody_addon.core import mapfile, uvmap
from densebody_addon.core.dataset import load_dataset
from densebody_addon.core.mapfile import MapFileError, UnknownUnitsError
from tests.dataset_helpers import job_args, run_job


def _map_with_sidecar(tmp_path, info, name="m.npy", size=8):
    path = tmp_path / name
    np.save(path, np.full((size, size, 3), 0.5, np.float32))
    side = str(path) + ".json"
    with open(side, "w") as fh:
        fh.write(info if isinstance(info, str) else json.dumps(info))
    return path, side


def test_sidecar_parameters_decode_the_map(tmp_path):
    path, side = _map_with_sidecar(tmp_path, {"encoding": "bbox", "offset": [1, 2, 3],
                                              "scale": [0.5, 2.0, 4.0], "bits": 16})
    params = mapfile.decode_parameters(path)
    assert params.known and params.units == "metres" and params.bits == 16
    assert params.encoding == "bbox" and params.source == side
    mask = np.zeros((8, 8), bool)
    mask[2:5, 3:6] = True
    found = mapfile.read_map(path)
    decoded = found.decoded(mask)
    np.testing.assert_allclose(decoded[mask], np.tile([1.25, 3.0, 5.0], (mask.sum(), 1)))
    assert np.all(decoded[~mask] == 0) and found.size == 8
    enc = found.encoded(mask)
    np.testing.assert_allclose(enc.decode()[0], decoded, atol=1e-6)
    assert enc.bits == 16 and enc.offset.shape == (1, 3)
    # what save_position_map writes for float maps (json's own number types, null bits)
    path, _ = _map_with_sidecar(tmp_path, '{"encoding": "float", "offset": [0.0, 0.0, 0.0], '
                                '"scale": [1, 1, 1], "bits": null, "decode": "x = ..."}', "f.npy")
    assert mapfile.decode_parameters(path).bits is None


BAD_SIDECARS = [
    ("{offset: [0, 0, 0]", "not JSON"),
    ("", "not JSON"),
    ("[1, 2, 3]", "expected a JSON object"),
    ('{"scale": [1, 1, 1]}', "no 'offset'"),
    ('{"offset": [0, 0, 0]}', "no 'scale'"),
    ('{"offset": [0, 0], "scale": [1, 1, 1]}', "'offset' holds 2 numbers"),
    ('{"offset": [0, 0, 0], "scale": [1, 1, 1, 1]}', "'scale' holds 4 numbers"),
    ('{"offset": [0, NaN, 0], "scale": [1, 1, 1]}', "'offset' holds NaN or inf"),
    ('{"offset": [0, 0, 0], "scale": [1, Infinity, 1]}', "'scale' holds NaN or inf"),
    ('{"offset": "0 0 0", "scale": [1, 1, 1]}', "'offset' must be a list of 3 numbers"),
    ('{"offset": [0, "1", 0], "scale": [1, 1, 1]}', "'offset' must be a list of 3 numbers"),
    ('{"offset": [0, true, 0], "scale": [1, 1, 1]}', "'offset' must be a list of 3 numbers"),
    ('{"offset": [0, 0, 0], "scale": [1, 0, 1]}', "'scale' holds a 0"),
    ('{"offset": [0, 0, 0], "scale": [1, 1, 1], "bits": "16"}', "'bits'"),
    ('{"offset": [0, 0, 0], "scale": [1, 1, 1], "encoding": 3}', "'encoding'"),
]


@pytest.mark.parametrize("text,message", BAD_SIDECARS)
def test_a_bad_sidecar_is_one_error_naming_the_file_and_the_key(tmp_path, text, message):
    """D20: not JSON, not an object, no offset / scale, wrong lengths, non-finite numbers:
    MapFileError (a ValueError), one line naming the sidecar."""
    path, side = _map_with_sidecar(tmp_path, text)
    for call in (lambda: mapfile.decode_parameters(path), lambda: mapfile.read_map(path),
                 lambda: mapfile.read_map(path, map_units=True)):
        with pytest.raises(MapFileError) as err:
            call()
        msg = str(err.value)
        assert message in msg and msg.startswith(side + ":") and "\n" not in msg
        assert isinstance(err.value, ValueError) and not isinstance(err.value, UnknownUnitsError)


def test_a_sidecar_that_is_not_utf8_or_not_a_file(tmp_path):
    path, side = _map_with_sidecar(tmp_path, "{}")
    with open(side, "wb") as fh:
        fh.write(b"\xff\xfe\x00{")
    with pytest.raises(MapFileError, match="not JSON"):
        mapfile.decode_parameters(path)
    os.remove(side)
    os.mkdir(side)
    with pytest.raises(MapFileError, match="cannot read it"):
        mapfile.decode_parameters(path)


def test_units_unknown_without_sidecar_or_dataset(tmp_path):
    path = tmp_path / "pred.npy"
    np.save(path, np.random.default_rng(0).random((8, 8, 3)).astype(np.float32))
    assert mapfile.decode_parameters(path) is None
    with pytest.raises(UnknownUnitsError, match="units unknown") as err:
        mapfile.read_map(path)
    assert str(err.value).startswith(str(path)) and err.value.dataset is None
    found = mapfile.read_map(path, map_units=True)
    assert not found.params.known and found.units == mapfile.MAP_UNITS
    np.testing.assert_array_equal(found.decoded(), np.load(path))


def test_the_stored_values_of_npy_maps(tmp_path):
    def save(name, arr, **kw):
        np.save(tmp_path / name, arr, **kw)
        return tmp_path / name
    cases = [(tmp_path / "none.npy", "no such file"),
             (save("obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True),
              "not a plain .npy array"),
             (save("text.npy", np.array(["a", "b"])), "expected numbers"),
             (save("grey.npy", np.zeros((8, 8))), "expected a map of 3 channels"),
             (save("rgba.npy", np.zeros((8, 8, 4))), "expected a map of 3 channels"),
             (save("wide.npy", np.zeros((8, 16, 3))), "expected a square")]
    for path, message in cases:
        with pytest.raises(MapFileError, match=message):
            mapfile.read_map(path, map_units=True)
    with open(tmp_path / "junk.npy", "wb") as fh:
        fh.write(b"\x93NUMPY junk")
    with pytest.raises(MapFileError, match="not a plain .npy array"):
        mapfile.read_map(tmp_path / "junk.npy", map_units=True)
    with pytest.raises(MapFileError, match="needs Blender's image API"):
        np.save(tmp_path / "m.npy", np.zeros((8, 8, 3)))
        os.replace(tmp_path / "m.npy", tmp_path / "m.png")
        mapfile.read_map(tmp_path / "m.png", map_units=True)
    # an image reader's failure is the same error
    np.save(tmp_path / "b.npy", np.zeros((8, 8, 3)))
    os.replace(tmp_path / "b.npy", tmp_path / "b.exr")

    def broken(path):
        raise RuntimeError("Error: Cannot read file")
    with pytest.raises(MapFileError, match="not a readable image"):
        mapfile.read_map(tmp_path / "b.exr", map_units=True, load_image=broken)


@pytest.fixture(scope="module")
def npy_job(job_inputs, tmp_path_factory):
    """The dataset job's own .npy maps (box-encoded, [0, 1]) with the aligned meshes."""
    out = tmp_path_factory.mktemp("npy_job") / "out"
    res = run_job(*job_args(job_inputs, out, "--limit", "3", "--workers", "0", "--mesh"))
    assert res.returncode == 0, res.stderr[-2000:]
    return out


def test_a_dataset_jobs_maps_decode_to_its_bodies(npy_job):
    """The job writes no sidecar: its maps' decode parameters are its annot_convert.npy's rows
    (mapname, map_offset, map_scale), and decode to the maps of its aligned meshes."""
    data = load_dataset(npy_job)
    t = uvmap.UVTemplate.load(npy_job / "uv_template.npz")
    mask = t.mask(64)
    index = mapfile.DatasetMaps(npy_job)
    assert len(index) == 3
    for k, name in enumerate(data["mapname"]):
        path = npy_job / str(name)
        assert not os.path.exists(str(path) + ".json")
        assert mapfile.decode_parameters(path) is None
        with pytest.raises(UnknownUnitsError, match="dataset job") as err:
            mapfile.read_map(path)                 # the hint: where its parameters are
        assert os.path.samefile(err.value.dataset, npy_job)
        assert os.path.samefile(mapfile.find_dataset(path), npy_job)
        for dataset in (npy_job, str(npy_job), index):
            params = mapfile.decode_parameters(path, dataset)
            np.testing.assert_array_equal(params.offset, data["map_offset"][k])
            np.testing.assert_array_equal(params.scale, data["map_scale"][k])
            assert params.units == "pixels"        # --align image
            assert params.source == os.path.join(str(npy_job), "annot_convert.npy")
        found = mapfile.read_map(path, index)
        stored = np.load(path)
        assert stored[mask].max() <= 1.0 and stored[mask].min() >= 0.0
        expect = t.position_map(np.asarray(data["mesh"][k], np.float64), 64)
        np.testing.assert_allclose(found.decoded(mask), expect, atol=1e-3)   # pixels


def test_a_map_not_listed_in_the_dataset(npy_job, tmp_path):
    index = mapfile.DatasetMaps(npy_job)
    stray = tmp_path / "stray.npy"
    np.save(stray, np.zeros((64, 64, 3), np.float32))
    inside = npy_job / "maps" / "stray.npy"
    np.save(inside, np.zeros((64, 64, 3), np.float32))
    try:
        for path in (stray, inside):
            with pytest.raises(MapFileError, match="not listed in .*annot_convert.npy "
                                                   r"\('mapname'") as err:
                mapfile.read_map(path, index, map_units=True)
            assert str(err.value).startswith(str(path))
        # a sidecar beside it comes first
        with open(str(stray) + ".json", "w") as fh:
            json.dump({"offset": [0, 0, 0], "scale": [2, 2, 2]}, fh)
        assert mapfile.decode_parameters(stray, index).scale.tolist() == [2, 2, 2]
    finally:
        os.remove(inside)
    assert mapfile.find_dataset(stray) is None


def test_a_folder_that_is_no_finished_job(npy_job, tmp_path):
    with pytest.raises(MapFileError, match="annot_convert.npy: no such file"):
        mapfile.DatasetMaps(tmp_path)
    with open(tmp_path / "annot_convert.npy", "wb") as fh:
        fh.write(b"not an array")
    with pytest.raises(MapFileError, match="annot_convert.npy") as err:
        mapfile.DatasetMaps(tmp_path)
    assert "\n" not in str(err.value)
    np.save(tmp_path / "annot_convert.npy", np.zeros(3))
    with pytest.raises(MapFileError, match="annot_convert.npy"):
        mapfile.DatasetMaps(tmp_path)
    data = np.load(npy_job / "annot_convert.npy", allow_pickle=True).item()
    np.save(tmp_path / "annot_convert.npy", np.array(data, dtype=object), allow_pickle=True)
    with pytest.raises(MapFileError, match="mesh.npy") as err:     # --mesh's arrays missing
        mapfile.DatasetMaps(tmp_path)
    assert "\n" not in str(err.value)
    del data["mesh"], data["joints"], data["map_scale"]
    np.save(tmp_path / "annot_convert.npy", np.array(data, dtype=object), allow_pickle=True)
    with pytest.raises(MapFileError, match="no 'map_scale'"):
        mapfile.DatasetMaps(tmp_path)
    data["map_scale"] = np.ones((2, 3))
    np.save(tmp_path / "annot_convert.npy", np.array(data, dtype=object), allow_pickle=True)
    with pytest.raises(MapFileError, match=r"key 'map_scale': expected 3 rows \(as 'imagename' "
                       r"has\), found shape \(2, 3\)"):
        mapfile.DatasetMaps(tmp_path)


@pytest.mark.parametrize("change,words", [
    (lambda d: d.update(producer="[" * 100000 + "]" * 100000), "key 'producer'"),
    (lambda d: d.update(producer=json.dumps([1, 2])), "key 'producer'"),
    (lambda d: d.update(producer=json.dumps({"options": [1]})), "key 'producer'"),
    (lambda d: d.update(pose=d["pose"][:2]), "key 'pose': expected 3 rows"),
    (lambda d: d.update(gt2d=np.zeros(3)), "key 'gt2d': expected shape (3, 14, 2)"),
])
def test_an_annot_convert_that_does_not_hold_together_is_refused(npy_job, tmp_path, change,
                                                                 words):
    """annot_convert.npy edited or damaged: a producer record nested past the recursion
    limit or of the wrong shape (RecursionError, AttributeError), per-frame arrays of other
    lengths or shapes (read silently, one frame's pose beside another's joints): one
    DatasetError naming the file and the key."""
    import shutil
    from densebody_addon.core import dataset
    out = tmp_path / "out"
    shutil.copytree(npy_job, out)
    data = np.load(out / "annot_convert.npy", allow_pickle=True).item()
    change(data)
    np.save(out / "annot_convert.npy", np.array(data, dtype=object), allow_pickle=True)
    with pytest.raises(dataset.DatasetError) as err:
        dataset.ConvertedRows(out / "annot_convert.npy")
    said = str(err.value)
    assert said.startswith(str(out / "annot_convert.npy")) and words in said, said


def test_a_sidecar_nested_too_deeply_is_one_error(tmp_path):
    from densebody_addon.core import mapfile as mf
    path = tmp_path / "m.npy"
    np.save(path, np.zeros((4, 4, 3), np.float32))
    (tmp_path / "m.npy.json").write_text("[" * 100000 + "]" * 100000)
    with pytest.raises(MapFileError, match="nested too deeply"):
        mf.read_map(path)


def test_densebody_layout_channels_are_put_back_in_xyz_order():
    """--layout densebody stores x, y, z as B, G, R: an RGB reader sees z, y, x."""
    params = mapfile.DecodeParameters(np.array([1.0, 2.0, 3.0]), np.array([1.0, 10.0, 100.0]),
                                      channels="zyx")
    stored = np.zeros((2, 2, 3))
    stored[..., 0] = 0.5          # R: z
    np.testing.assert_allclose(params.decode(stored)[0, 0], [1.0, 2.0, 53.0])
