"""A template file is checked before use (issue 16): damaged or inconsistent files are refused
with one line naming the file and the member (D10, D11), and a template of another body with
the same vertex count is refused against the model (D2)."""
import json
import zipfile

import numpy as np
import pytest

from densebody_addon.core import posmap, synthetic, uvmap
from densebody_addon.core.files import save_npz

SIZE = 32


def _template(body, rest=True):
    return uvmap.UVTemplate(body.texcoords, body.faces_vt, body.faces, body.vt_to_v,
                            len(body.v_template),
                            rest_vertices=body.v_template if rest else None)


@pytest.fixture(scope="module")
def other_body(small_body):
    """Another synthetic body of the small body's resolution: the same vertex count, its own
    vertex order and triangles."""
    other = synthetic.make_body(seed=4, resolution=0.4)
    assert len(other.v_template) == len(small_body.v_template)
    assert not np.array_equal(other.faces, small_body.faces)
    return other


@pytest.fixture(scope="module")
def good_file(small_body, tmp_path_factory):
    """A valid template with a lookup (margin 2) and its arrays."""
    t = _template(small_body)
    t.add_lookup(posmap.rasterized_lookup(t.texcoords, t.vt_faces, SIZE, 2, "extend"))
    path = tmp_path_factory.mktemp("good") / "uv_template.npz"
    t.save(path)
    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    return path, arrays


def _assert_refused(path, member=None, *words):
    with pytest.raises(uvmap.TemplateError) as err:
        uvmap.UVTemplate.load(path)
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(f"{path}: "), msg
    if member is not None:
        assert f"key '{member}': expected " in msg and ", found " in msg, msg
    for w in words:
        assert w in msg, msg
    return msg


# ---- D2: the template belongs to the model ---------------------------------------------------

def test_the_models_own_template_passes(small_body, small_model, good_file):
    fit = uvmap.check_template_fits_model(uvmap.UVTemplate.load(good_file[0]), small_model)
    assert fit["edge_ratio"] == pytest.approx([1, 1]) and fit["rest_rms"] < 1e-9


def test_template_of_another_body_is_refused(small_model, other_body):
    """The job used to accept it and spread the model's edges over the template's
    triangles."""
    for rest in (True, False):       # the edge test alone decides without a rest mesh
        with pytest.raises(uvmap.TemplateError) as err:
            uvmap.check_template_fits_model(_template(other_body, rest), small_model,
                                            "other_uv.npz", "model.pkl")
        msg = str(err.value)
        assert "\n" not in msg and msg.startswith("other_uv.npz: not a template of model.pkl")
        assert "median" in msg and "same vertex count" in msg


def test_rest_mesh_of_another_body_is_refused(small_body, small_model, other_body):
    """The model's triangles but the rest mesh of another vertex order: the rest-mesh fit
    alone catches it."""
    t = _template(small_body)
    t.rest_vertices = other_body.v_template.astype(np.float32)
    with pytest.raises(uvmap.TemplateError, match=r"^t\.npz: its rest mesh is not m\.npz's "
                                                  r"body: .* off by"):
        uvmap.check_template_fits_model(t, small_model, "t.npz", "m.npz")


@pytest.mark.parametrize("share", [0.04, 0.002])
def test_a_template_with_a_few_rewired_triangles_is_refused(small_body, small_model, share):
    """4% (or a few) of the triangles joining UV vertices at random, the rest the model's:
    the edge-length quantiles did not see it (median and 95th percentile unchanged), and the
    maps spread those triangles across the body."""
    t = _template(small_body)
    rng = np.random.default_rng(3)
    rows = rng.choice(len(t.vt_faces), max(1, int(share * len(t.vt_faces))), replace=False)
    t.vt_faces = t.vt_faces.copy()
    t.vt_faces[rows] = rng.integers(0, len(t.texcoords), (len(rows), 3))
    t.faces = t.vt_to_v[t.vt_faces]
    with pytest.raises(uvmap.TemplateError) as err:
        uvmap.check_template_fits_model(t, small_model)
    assert f"{len(rows)} of its {len(t.faces)} triangles" in str(err.value), err.value
    assert "nor a quad's other diagonal" in str(err.value)


def test_legitimate_variants_pass(small_body, small_model):
    """Other diagonals of the quads (fans from the first corner), a rest mesh in an FBX's
    centimetres and z up, a rest mesh of another shape of the same model (as SMPL's male
    template against the neutral model)."""
    t = _template(small_body)
    t.faces = np.array([(p[0], p[k], p[k + 1]) for p in small_body.polygons
                        for k in range(1, len(p) - 1)])
    turn = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
    t.rest_vertices = (small_body.v_template @ turn.T * 100 + 7).astype(np.float32)
    assert uvmap.check_template_fits_model(t, small_model)["rest_scale"] == pytest.approx(0.01)
    t.rest_vertices = small_model.forward(np.zeros((1, 72)), np.full((1, 10), 2.0),
                                          dtype=np.float64).vertices[0]
    uvmap.check_template_fits_model(t, small_model)


def test_vertex_count_disagrees(small_model, tmp_path):
    small = synthetic.make_body(seed=3, resolution=0.3)
    with pytest.raises(uvmap.TemplateError, match=r"^a\.npz: the template has \d+ vertices, "
                                                  r"b\.pkl has \d+"):
        uvmap.check_template_fits_model(_template(small), small_model, "a.npz", "b.pkl")


def test_uv_template_command_checks_template_against_model(good_file, small_body, other_body,
                                                           tmp_path, capsys):
    pytest.importorskip("bpy")
    from blender_scripts import uv_template
    own, other = tmp_path / "own.npz", tmp_path / "other.npz"
    small_body.model().save_npz(own)
    other_body.model().save_npz(other)
    out = tmp_path / "t.npz"
    with pytest.raises(SystemExit) as exit_info:
        uv_template.main(["uv_template.py", "--template", str(good_file[0]), "--smpl",
                          str(other), "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert exit_info.value.code == 2 and len(err) == 1 and not out.exists()
    assert err[0].startswith(f"error: {good_file[0]}: ") and str(other) in err[0]
    uv_template.main(["uv_template.py", "--template", str(good_file[0]), "--smpl", str(own),
                      "--out", str(out)])
    assert out.exists()


def test_uv_preview_command_checks_template_against_model(good_file, other_body, tmp_path,
                                                          capsys):
    pytest.importorskip("bpy")
    from blender_scripts import uv_preview
    other = tmp_path / "other.npz"
    other_body.model().save_npz(other)
    out = tmp_path / "previews"
    with pytest.raises(SystemExit) as exit_info:
        uv_preview.main(["uv_preview.py", "--template", str(good_file[0]), "--size", str(SIZE),
                         "--smpl", str(other), "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert exit_info.value.code == 2 and len(err) == 1 and not out.exists()
    assert err[0].startswith(f"error: {good_file[0]}: not a template of {other}")


# ---- D10: files that are not templates, or damaged ones --------------------------------------

def _meta(arrays, **change):
    meta = json.loads(str(arrays["meta"]))
    for key, value in change.items():
        if value is None:
            meta.pop(key)
        else:
            meta[key] = value
    return np.array(json.dumps(meta))


FILE_CASES = {
    # name: (change of the arrays, the member named, words in the message)
    "pickled member": (lambda a: a.update(texcoords=np.array([{"x": 1}], dtype=object)),
                       "texcoords", "pickled"),
    "pickled extra member": (lambda a: a.update(extra=np.array([None], dtype=object)),
                             "extra", "pickled"),
    "meta not JSON": (lambda a: a.update(meta=np.array("{num_vertices: 3")), "meta", "JSON"),
    "meta a list": (lambda a: a.update(meta=np.array("[1, 2]")), "meta", "JSON object"),
    "meta a number": (lambda a: a.update(meta=np.arange(3)), "meta", "JSON"),
    "count missing": (lambda a: a.update(meta=_meta(a, num_vertices=None)), "meta",
                      "num_vertices"),
    "count not a number": (lambda a: a.update(meta=_meta(a, num_vertices="many")), "meta",
                           "'many'"),
    "count negative": (lambda a: a.update(meta=_meta(a, num_vertices=-5)), "meta", "-5"),
    "count disagrees": (lambda a: a.update(meta=_meta(a, num_uv_vertices=7)), "meta",
                        "num_uv_vertices"),
    "convention": (lambda a: a.update(meta=_meta(a, convention_version=9)), "meta",
                   "convention_version 1"),
    "member missing": (lambda a: a.pop("texcoords"), "texcoords", "none"),
    "lookup without settings": (lambda a: a.pop(f"lookup{SIZE}_settings"),
                                f"lookup{SIZE}_settings", "none"),
    "lookup listed, not there": (lambda a: a.update(meta=_meta(a, lookup_sizes=[SIZE, 64])),
                                 "lookup64_settings", "none"),
    "lookup name": (lambda a: a.update(lookupXL_pixel=np.zeros(3, np.int64)),
                    "lookupXL_pixel", "lookup<size>_<name>"),
    "texcoords shape": (lambda a: a.update(texcoords=np.zeros((len(a["texcoords"]), 3),
                                                              np.float32)),
                        "texcoords", "shape (N, 2)"),
    "texcoords dtype": (lambda a: a.update(texcoords=a["texcoords"].astype(np.int64)),
                        "texcoords", "floats"),
    "faces dtype": (lambda a: a.update(faces=a["faces"].astype(np.float64)), "faces",
                    "integers"),
    "faces rows": (lambda a: a.update(faces=a["faces"][:-1]), "faces", "shape"),
    "bary shape": (lambda a: a.update(**{f"lookup{SIZE}_bary": a[f"lookup{SIZE}_bary"][:, :2]}),
                   f"lookup{SIZE}_bary", "shape"),
    "rest shape": (lambda a: a.update(rest_vertices=a["rest_vertices"][:-1]), "rest_vertices",
                   "shape"),
}


@pytest.mark.parametrize("case", sorted(FILE_CASES))
def test_bad_members_are_refused_naming_file_and_key(good_file, tmp_path, case):
    change, member, words = FILE_CASES[case]
    arrays = dict(good_file[1])
    change(arrays)
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)          # np.savez: pickles object arrays, as a foreign writer would
    _assert_refused(path, member, words)


def test_files_that_are_no_npz_are_refused(good_file, tmp_path):
    raw = good_file[0].read_bytes()
    cut = tmp_path / "cut.npz"
    cut.write_bytes(raw[:len(raw) // 2])
    _assert_refused(cut, None, "not a UV template .npz")
    text = tmp_path / "text.npz"
    text.write_text("not a template\n")
    _assert_refused(text, None, "not a UV template .npz")
    _assert_refused(tmp_path / "missing.npz", None, "no such file")
    # a member whose bytes were damaged (the zip's CRC no longer matches)
    damaged = tmp_path / "damaged.npz"
    at = raw.find(good_file[1]["texcoords"].tobytes()[:64]) + 100
    damaged.write_bytes(raw[:at] + bytes([raw[at] ^ 0xFF]) + raw[at + 1:])
    _assert_refused(damaged, "texcoords", "cannot be read")
    # a member that is not .npy at all
    junk = tmp_path / "junk.npz"
    with zipfile.ZipFile(junk, "w") as zf:
        for key, value in good_file[1].items():
            with zf.open(f"{key}.npy", "w") as fh:
                np.lib.format.write_array(fh, value)
        zf.writestr("notes.npy", b"plain text")
    _assert_refused(junk, "notes", "cannot be read")


# ---- D11: values a template cannot have --------------------------------------------------------

def _set(key, index, value):
    def change(arrays):
        arr = arrays[key].copy()
        arr[index] = value
        arrays[key] = arr
    return change


L = f"lookup{SIZE}_"
VALUE_CASES = {
    "bary NaN": (_set(L + "bary", (3, 1), np.nan), L + "bary", "finite"),
    "bary inf": (_set(L + "bary", (0, 0), np.inf), L + "bary", "finite"),
    "bary sum": (_set(L + "bary", 5, (0.2, 0.2, 0.2)), L + "bary", "sum to 1"),
    "bary negative": (_set(L + "bary", 5, (-0.5, 0.75, 0.75)), L + "bary", "[0, 1]"),
    "lookup face too large": (_set(L + "face", 2, 10 ** 6), L + "face", "triangle indices"),
    "lookup face negative": (_set(L + "face", 2, -1), L + "face", "-1"),
    "pixel too large": (_set(L + "pixel", -1, SIZE * SIZE), L + "pixel", "pixel indices"),
    "pixel negative": (_set(L + "pixel", 0, -3), L + "pixel", "-3"),
    "pixel order": (_set(L + "pixel", 1, 0), L + "pixel", "ascending"),
    "margin neighbour out": (_set(L + "margin_nbr", (0, 0), SIZE * SIZE + 5), L + "margin_nbr",
                             "pixel indices"),
    "margin neighbour later": (lambda a: _set(L + "margin_nbr", (0, 0),
                                              int(a[L + "margin_pixel"][-1]))(a),
                               L + "margin_nbr", "earlier pass"),
    "margin coef NaN": (_set(L + "margin_coef", (1, 0), np.nan), L + "margin_coef", "finite"),
    "margin on covered": (lambda a: _set(L + "margin_pixel", 0, int(a[L + "pixel"][0]))(a),
                          L + "margin_pixel", "covered"),
    "margin offsets": (_set(L + "margin_offsets", -1, 10 ** 6), L + "margin_offsets",
                       "offsets"),
    "settings mode": (_set(L + "settings", 1, 7), L + "settings", "mode"),
    "texcoords NaN": (_set("texcoords", (4, 0), np.nan), "texcoords", "finite"),
    "texcoords inf": (_set("texcoords", (4, 1), -np.inf), "texcoords", "finite"),
    "faces too large": (lambda a: _set("faces", (0, 1), int(a["faces"].max()) + 1)(a), "faces",
                        "vertex indices"),
    "faces negative": (_set("faces", (0, 1), -1), "faces", "vertex indices"),
    "faces and vt_faces disagree": (lambda a: _set("faces", 0, a["faces"][1])(a), "faces",
                                    "vt_to_v[vt_faces]"),
    "vt_faces too large": (_set("vt_faces", (2, 2), 10 ** 6), "vt_faces", "UV vertex indices"),
    "vt_to_v too large": (lambda a: _set("vt_to_v", -1, int(a["vt_to_v"].max()) + 1)(a),
                          "vt_to_v", "vertex indices"),
    "vt_to_v negative": (_set("vt_to_v", 0, -1), "vt_to_v", "vertex indices"),
    "rest NaN": (_set("rest_vertices", (0, 0), np.nan), "rest_vertices", "finite"),
    # found by the session-7 attack: weights that sum to 1, in range, but lie
    "lookup faces elsewhere": (lambda a: _set(L + "face", slice(0, None, 20),
                                              (a[L + "face"][::20] + 7) % len(a["faces"]))(a),
                               L + "face", "each pixel's centre"),
    "bary of another pixel": (lambda a: _set(L + "bary", 5, np.roll(a[L + "bary"][5], 1))(a),
                              L + "face", "each pixel's centre"),
    "margin coef far off": (lambda a: _far_off_margin(a), L + "margin_coef",
                            "the margin passes its covered pixels give"),
}


def _far_off_margin(arrays):
    """Margin pixel 0's coefficients 1e4 and 1 - 1e4 on two of its neighbours: the row still
    sums to 1, and the pixel's value lands thousands of box widths off the body."""
    coef = arrays[L + "margin_coef"].copy()
    used = np.flatnonzero(arrays[L + "margin_nbr"][0] >= 0)
    assert len(used) >= 2
    coef[0] = 0
    coef[0, used[:2]] = (1e4, 1 - 1e4)
    arrays[L + "margin_coef"] = coef


@pytest.mark.parametrize("case", sorted(VALUE_CASES))
def test_bad_values_are_refused_at_load(good_file, tmp_path, case):
    change, member, words = VALUE_CASES[case]
    arrays = dict(good_file[1])
    change(arrays)
    path = tmp_path / "bad.npz"
    save_npz(path, arrays)
    _assert_refused(path, member, words)


def test_command_line_refuses_bad_template_with_one_line(good_file, tmp_path, capsys):
    """uv_template.py --template with a damaged file: one line, exit 2, nothing written."""
    pytest.importorskip("bpy")
    from blender_scripts import uv_template
    arrays = dict(good_file[1])
    VALUE_CASES["bary NaN"][0](arrays)
    bad = tmp_path / "bad.npz"
    save_npz(bad, arrays)
    before = bad.read_bytes()
    out = tmp_path / "out.npz"
    for args in (["--out", str(out)], []):          # also into the same file (the default)
        with pytest.raises(SystemExit) as exit_info:
            uv_template.main(["uv_template.py", "--template", str(bad), *args])
        err = capsys.readouterr().err.strip().splitlines()
        assert exit_info.value.code == 2 and len(err) == 1, err
        assert err[0].startswith(f"error: {bad}: key '{L}bary': expected finite values")
        assert not out.exists() and bad.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.npz"]


def test_a_lookup_of_a_huge_size_or_no_pixels_is_refused(good_file, tmp_path):
    """A lookup declared at 16384 px a side with empty members (52 kB of file) made the load
    take 9 GB; one with no covered pixel loaded and failed later, deep in the resample."""
    arrays = dict(good_file[1])
    for name in ("pixel", "face", "bary", "margin_pixel", "margin_nbr", "margin_coef",
                 "margin_offsets", "settings"):
        arrays[f"lookup16384_{name}"] = arrays[L + name]
    meta = json.loads(str(arrays["meta"]))
    meta["lookup_sizes"] = meta["lookup_sizes"] + [16384]
    arrays["meta"] = np.array(json.dumps(meta))
    path = tmp_path / "huge.npz"
    save_npz(path, arrays)
    _assert_refused(path, "lookup16384_pixel", "an image size in [1, 4096]")
    arrays = dict(good_file[1])
    arrays[L + "pixel"] = arrays[L + "pixel"][:0]
    arrays[L + "face"] = arrays[L + "face"][:0]
    arrays[L + "bary"] = arrays[L + "bary"][:0]
    path = tmp_path / "empty.npz"
    save_npz(path, arrays)
    _assert_refused(path, L + "pixel", "covered pixels")


def test_a_zip_bomb_template_is_refused_before_it_unpacks(good_file, tmp_path):
    path = tmp_path / "bomb.npz"
    with zipfile.ZipFile(good_file[0]) as good, \
            zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        for info in good.infolist():
            if info.filename != "texcoords.npy":
                zf.writestr(info.filename, good.read(info))
        with zf.open("texcoords.npy", "w", force_zip64=True) as fh:
            np.lib.format.write_array_header_2_0(
                fh, {"descr": "<f4", "fortran_order": False, "shape": (1 << 23, 2)})
            for _ in range(1 << 6):              # 64 MiB of zeros
                fh.write(bytes(1 << 20))
    _assert_refused(path, "texcoords", "zip bomb")
