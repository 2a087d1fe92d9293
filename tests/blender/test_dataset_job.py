"""The dataset job with Blender: PNG / EXR files, Cycles as the engine, the FBX route, Debian's
Blender 3.4.1 as the binary."""
import json
import os
import subprocess

import numpy as np
import pytest

from densebody_addon.core import align, dataset
from tests.dataset_helpers import ROOT, SCRIPT, job_args, run_job, tree_digest
from tests.png_reader import read_png

from .conftest import BLENDER


def _reference_maps(inputs, model, template, rows, size):
    """Maps of the rows' bodies aligned by DenseBody's formula, from the template's lookup."""
    data = inputs["data"]
    verts = model.forward(data["pose"][rows], data["shape"][rows], dtype=np.float64).vertices
    joints = model.regress(verts, "lsp")
    gt2d = data["gt2d"].reshape(-1, 14, 3)[rows, :, :2] * [1, -1] + [0, 1000]
    gt3d = data["gt3d"].reshape(-1, 14, 3)[rows] * [1, -1, -1]
    rot, s, t, c, _ = align.align_to_image(joints, gt3d, gt2d)
    aligned = align.apply_alignment(verts, rot, s, t, c, dtype=np.float64)
    return aligned, np.ascontiguousarray(template.position_map(aligned, size))


def _job(inputs, out, *extra):
    # argparse keeps the last of a repeated option: the extras override these defaults
    res = run_job(*job_args(inputs, out, "--format", "png8", "--limit", "70", *extra))
    assert res.returncode == 0, res.stderr[-3000:]
    return dataset.load_dataset(out)


def test_png8_maps_hold_the_aligned_bodies(job_inputs, small_model, tmp_path):
    """Read with a PNG reader that is not Blender's: row 0 of the file is row 0 of the map,
    x, y, z in R, G, B, each the bbox-encoded value rounded to 8 bits."""
    data = _job(job_inputs, tmp_path / "out", "--workers", "2")
    t = data["template"]
    mask = t.mask(64)
    rows = [0, 3, 60]
    aligned, maps = _reference_maps(job_inputs, small_model, t, rows, 64)
    for j, row in enumerate(rows):
        k = list(data["imagename"]).index(job_inputs["data"]["imagename"][row])
        pixels, depth = read_png(tmp_path / "out" / data["mapname"][k])
        assert depth == 8 and pixels.shape == (64, 64, 3)
        lo, hi = aligned[j].min(0), aligned[j].max(0)
        np.testing.assert_allclose(data["map_offset"][k], lo, rtol=1e-5, atol=1e-3)
        np.testing.assert_allclose(data["map_scale"][k], hi - lo, rtol=1e-5, atol=1e-3)
        want = np.rint((maps[j] - lo) / (hi - lo) * 255)
        diff = np.abs(pixels.astype(float) - want)[mask]
        assert diff.max() <= 1 and diff.mean() < 0.05, (diff.max(), diff.mean())
        assert np.all(pixels[~mask] == 0)


@pytest.mark.parametrize("fmt", ["png16", "exr"])
def test_png16_and_exr_files(job_inputs, small_model, tmp_path, fmt):
    from densebody_addon.blender import images
    enc = ["--encoding", "float"] if fmt == "exr" else []
    data = _job(job_inputs, tmp_path / "out", "--workers", "1", "--format", fmt, *enc)
    t = data["template"]
    mask = t.mask(64)
    aligned, maps = _reference_maps(job_inputs, small_model, t, [1], 64)
    path = tmp_path / "out" / data["mapname"][1]
    if fmt == "png16":
        pixels, depth = read_png(path)
        assert depth == 16
        got = dataset.decode_map(pixels / 65535.0, data["map_offset"][1], data["map_scale"][1])
        tolerance = float(data["map_scale"][1].max()) / 65535
    else:
        got = images.load_image(path)
        tolerance = 1e-3   # image pixels, float32
    np.testing.assert_allclose(got[mask], maps[0][mask], atol=tolerance)


def test_cycles_engine_agrees_with_the_lookup(job_inputs, tmp_path):
    lookup = _job(job_inputs, tmp_path / "lookup", "--limit", "3", "--format", "exr",
                  "--encoding", "float", "--workers", "0")
    baked = _job(job_inputs, tmp_path / "cycles", "--limit", "3", "--format", "exr",
                 "--encoding", "float", "--workers", "0", "--engine", "blender")
    from densebody_addon.blender import images
    mask = lookup["template"].mask(64)
    for k in range(3):
        a = images.load_image(tmp_path / "lookup" / lookup["mapname"][k])
        b = images.load_image(tmp_path / "cycles" / baked["mapname"][k])
        # image pixels (values ~ 300-700; Cycles samples ~0.002 map pixels off the centres,
        # and a map pixel spans ~15 image pixels here)
        diff = np.abs(a - b)[mask]
        assert diff.max() < 0.1 and diff.mean() < 0.01, (diff.max(), diff.mean())
        assert a[mask][:, :2].min() > 100          # x, y: the body in the frame, not zeros


def test_densebody_layout_is_what_its_loader_reads(job_inputs, small_model, tmp_path):
    """Maps at imagename itself (.jpg: cv2.imread goes by content, so PNG bytes there stay
    lossless), x, y, z stored as OpenCV's B, G, R, truncated as uint8(map * 255)."""
    data = _job(job_inputs, tmp_path / "out", "--layout", "densebody", "--workers", "1")
    t = data["template"]
    mask = t.mask(64)
    name = job_inputs["data"]["imagename"][2]
    folder = "human36m_UV_map_smpl_fbx"          # DenseBody's uv_root (issue 21)
    assert data["mapname"][2] == os.path.join(folder, name) and name.endswith(".jpg")
    pixels, _ = read_png(tmp_path / "out" / folder / name)
    bgr = pixels[:, :, ::-1]             # what cv2.imread returns: B, G, R = x, y, z
    aligned, maps = _reference_maps(job_inputs, small_model, t, [2], 64)
    lo, hi = aligned[0].min(0), aligned[0].max(0)
    want = np.floor((maps[0] - lo) / (hi - lo) * 255 + 1e-4)
    diff = np.abs(bgr.astype(float) - want)[mask]
    assert diff.max() <= 1 and np.mean(diff == 0) > 0.98


@pytest.mark.blender_binary
@pytest.mark.skipif(BLENDER is None, reason="Debian's blender is not installed")
def test_demo_under_debian_blender_equals_the_bpy_module(tmp_path):
    """`blender -b -P bake_dataset.py -- --demo OUT --limit 20` (Blender 3.4.1, its workers
    Blenders too) against the bpy module's run of the same command."""
    outs = {}
    for how in ("module", "binary"):
        out = tmp_path / how
        if how == "module":
            res = run_job("--demo", out, "--limit", 20, "--quiet", timeout=900)
        else:
            res = subprocess.run([BLENDER, "-b", "--factory-startup", "-noaudio", "-P", SCRIPT,
                                  "--", "--demo", out, "--limit", "20", "--quiet"],
                                 capture_output=True, text=True, cwd=ROOT, timeout=900)
        assert res.returncode == 0, res.stderr[-3000:]
        outs[how] = dataset.load_dataset(out / "dataset")
    a, b = outs["module"], outs["binary"]
    assert len(a["imagename"]) == 20 and list(a["imagename"]) == list(b["imagename"])
    for key in ("gt2d", "gt3d", "pose", "shape", "align_rotation", "align_scale",
                "map_offset", "map_scale"):
        np.testing.assert_allclose(a[key], b[key], rtol=1e-4, atol=1e-4, err_msg=key)
    mask = a["template"].mask(256)
    np.testing.assert_array_equal(mask, b["template"].mask(256))
    for k in (0, 19):
        pa, _ = read_png(tmp_path / "module" / "dataset" / a["mapname"][k])
        pb, _ = read_png(tmp_path / "binary" / "dataset" / b["mapname"][k])
        assert np.abs(pa.astype(int) - pb.astype(int)).max() <= 1


def test_images_are_cropped_and_line_up_with_gt2d_and_the_body(job_inputs, small_model,
                                                               tmp_path):
    """Frames with a bright square at each 2D joint: in the crops the squares sit where the
    annotation's gt2d says, and the aligned body's joints fall on them."""
    from densebody_addon.blender import images
    from densebody_addon.core import annot, synthetic
    data = synthetic.make_annot(small_model, 6, seed=11)
    annot.write_annot(tmp_path / "annot.h5", data)
    frames = tmp_path / "frames"
    for k, name in enumerate(data["imagename"]):
        img = np.zeros((1000, 1000, 3), np.float32)
        for x, y, _ in data["gt2d"][k].reshape(14, 3):
            img[int(y) - 15:int(y) + 16, int(x) - 15:int(x) + 16] = 1.0
        images.save_image(frames / name.replace(".jpg", ".png"), img, 8)
        os.replace(frames / name.replace(".jpg", ".png"), frames / name)   # PNG bytes, .jpg name
    inputs = dict(job_inputs, annot=tmp_path / "annot.h5")
    out = tmp_path / "out"
    res = run_job(*job_args(inputs, out, "--format", "png8", "--images", frames,
                            "--workers", "1"))
    assert res.returncode == 0, res.stderr[-3000:]
    ds = dataset.load_dataset(out)
    for k in range(6):
        left, top, side = ds["crop"][k]
        raw = data["gt2d"][k].reshape(14, 3)[:, :2]
        assert raw.min(0).min() >= min(left, top) and side >= np.ptp(raw, axis=0).max() + 80
        zoom = 64 / side
        want = np.stack([(raw[:, 0] - left) * zoom, 64 - (raw[:, 1] - top) * zoom], axis=1)
        np.testing.assert_allclose(ds["gt2d"][k], want, atol=1e-9)
        crop = images.load_image(out / ds["image"][k]) * 255   # a JPEG, as its name says
        assert crop.shape[:2] == (64, 64)
        rows = np.clip((64 - want[:, 1]).astype(int), 0, 63)
        cols = np.clip(want[:, 0].astype(int), 0, 63)
        assert crop[rows, cols, 0].mean() > 200 and crop[..., 0].mean() < 128
        # the aligned body's LSP joints in the crop's pixels
        verts = small_model.forward(data["pose"][k], data["shape"][k], dtype=np.float64).vertices
        lsp = small_model.regress(verts, "lsp")[0]
        placed = (lsp - ds["align_centre"][k]) @ ds["align_rotation"][k] * ds["align_scale"][k] \
            + ds["align_translation"][k]
        assert np.abs(placed[:, :2] - ds["gt2d"][k]).mean() < 1.0


@pytest.mark.blender_binary
@pytest.mark.skipif(BLENDER is None, reason="Debian's blender is not installed")
def test_bad_input_under_debian_blender_exits_2(job_inputs, tmp_path):
    out = tmp_path / "out"
    res = subprocess.run([BLENDER, "-b", "--factory-startup", "-noaudio", "-P", SCRIPT, "--",
                          "--annot", tmp_path / "none.h5", "--smpl", job_inputs["model"],
                          "--template", job_inputs["template"], "--out", out],
                         capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert res.returncode == 2
    assert [l for l in res.stderr.splitlines() if l.startswith("error:")] == [
        f"error: {tmp_path / 'none.h5'}: no such file"]
    assert not out.exists()


def test_the_demo_writes_the_same_bytes_twice(tmp_path):
    """Two runs of `--demo OUT` from scratch (each making its synthetic FBX, whose object ids
    Blender derives from a per-process salted hash) leave the same files in OUT."""
    import hashlib
    out = tmp_path / "demo"
    digests = []
    for _ in range(2):
        import shutil
        shutil.rmtree(out, ignore_errors=True)
        res = run_job("--demo", out, "--limit", 12, "--workers", 1, "--quiet", timeout=900)
        assert res.returncode == 0, res.stderr[-3000:]
        digests.append({str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest()
                        for p in sorted(out.rglob("*")) if p.is_file() and p.suffix != ".log"})
    assert digests[0] == digests[1]
    assert "inputs/basicModel_m_lbs_10_207_0_v1.0.2.fbx" in digests[0]


@pytest.mark.parametrize("ext", [".jpg", ".png"])
def test_a_frame_cut_short_skips_its_row(job_inputs, small_model, tmp_path, ext):
    """--images with one frame file cut short at 60% of its bytes (a copy broken off):
    Blender's loader decodes what is there and fills the rest, so its crop would be part
    grey; the row is skipped with its reason instead. The other frames, a JPEG with bytes
    after its end-of-image marker and a PNG with bytes after IEND among them, and a JPEG
    with a stray byte between two segments (which libjpeg skips), are whole and kept. Frames written by OpenCV, the way a dataset's frames are extracted."""
    cv2 = pytest.importorskip("cv2")
    from densebody_addon.core import annot, synthetic
    from densebody_addon.job import frames as frames_mod
    data = synthetic.make_annot(small_model, 6, seed=12)
    annot.write_annot(tmp_path / "annot.h5", data)
    folder = tmp_path / "frames"
    names = [n.decode() if isinstance(n, bytes) else str(n) for n in data["imagename"]]
    rng = np.random.default_rng(0)
    for k, name in enumerate(names):
        frame = rng.integers(0, 256, (1000, 1000, 3), np.uint8)
        ok, coded = cv2.imencode(ext, frame)
        assert ok
        blob = coded.tobytes()
        if k == 2:
            blob = blob[:int(len(blob) * 0.6)]
        if k == 4:
            blob += b"\xff\xd8 a camera's trailer \x00" * 4
        if k == 5 and ext == ".jpg":   # a stray byte between two segments: libjpeg skips it
            at = 4 + int.from_bytes(blob[4:6], "big")
            blob = blob[:at] + b"\x00" + blob[at:]
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_bytes(blob)
    out = tmp_path / "out"
    args = job_args(dict(job_inputs, annot=tmp_path / "annot.h5"), out, "--format", "png8",
                    "--images", folder, "--workers", "1")
    res = run_job(*args)
    assert res.returncode == 0, res.stderr[-3000:]
    report = json.loads((out / "report.json").read_text())
    skipped = {s["row"]: s["reason"] for s in report.get("skipped_rows", [])}
    assert skipped == {2: frames_mod.SKIP_REASONS[frames_mod.UNREADABLE_FRAME]}, skipped
    assert not (out / "images" / names[2]).exists()
    assert (out / "images" / names[4]).exists() and (out / "images" / names[5]).exists()


def test_a_frame_that_does_not_decode_skips_its_row_not_the_job(job_inputs, small_model,
                                                                tmp_path):
    """--images with one frame file that is not an image (Blender's loader gives an empty
    image for it, and its crop would be black): that row is skipped with its reason in
    report.json, no crop or map of it is written, every other row is; the same command again
    changes nothing."""
    from densebody_addon.blender import images
    from densebody_addon.core import annot, synthetic
    from densebody_addon.job import frames as frames_mod
    data = synthetic.make_annot(small_model, 6, seed=12)
    annot.write_annot(tmp_path / "annot.h5", data)
    folder = tmp_path / "frames"
    names = [n.decode() if isinstance(n, bytes) else str(n) for n in data["imagename"]]
    for name in names:
        images.save_image(folder / (name + ".png"), np.full((1000, 1000, 3), 0.5, np.float32),
                          8)
        os.replace(folder / (name + ".png"), folder / name)
    (folder / names[2]).write_bytes(b"\xff\xd8 this was a frame before the disk went bad")
    inputs = dict(job_inputs, annot=tmp_path / "annot.h5")
    out = tmp_path / "out"
    args = job_args(inputs, out, "--format", "png8", "--images", folder, "--workers", "1")
    res = run_job(*args)
    assert res.returncode == 0, res.stderr[-3000:]
    report = json.loads((out / "report.json").read_text())
    skipped = {s["row"]: s["reason"] for s in report["skipped_rows"]} \
        if "skipped_rows" in report else None
    assert skipped is not None, report.keys()
    assert skipped.get(2) == frames_mod.SKIP_REASONS[frames_mod.UNREADABLE_FRAME], skipped
    ds = dataset.load_dataset(out)
    assert names[2] not in [str(n) for n in ds["imagename"]]
    assert len(ds["imagename"]) == 6 - len(skipped)
    assert not (out / "images" / names[2]).exists()
    for k in range(len(ds["imagename"])):
        crop = images.load_image(out / ds["image"][k])
        assert crop.shape[:2] == (64, 64) and 0.3 < crop.mean() < 0.6     # grey, not black
    before = tree_digest(out)
    assert run_job(*args).returncode == 0 and tree_digest(out) == before
