"""Conventions pinned against an independent statement of them (issue 20): DenseBody's y flip
with the frame's height, its crop in y-down pixels, the chunks in row order, the order of a
chunk's writes, files written whole, the process group on cancel, the fit's first guess and
loss. Most cases use a frame that is not square (1400 x 1000), where height and width differ.
"""
import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from densebody_addon.core import align, annot, files
from densebody_addon.job import cli, events, folder, frames, inputs, options as job_options

h5py = pytest.importorskip("h5py")
pytest.importorskip("scipy")

from tests.dataset_helpers import (NAN_ROWS, annot_at, in_process_args, job_args,  # noqa: E402
                                   run_main, tree_digest)

HEIGHT, WIDTH = 1000, 1400          # the synthetic frames are 1000 x 1000: widened by 400 px


def _data(job_inputs, n=None):
    d = {k: (list(v) if k == "imagename" else np.array(v)) for k, v in job_inputs["data"].items()}
    if n is not None:
        d = {k: v[:n] for k, v in d.items()}
    return d


def _wide(job_inputs, n=None, shift_x=200.0):
    """The synthetic annotation in a 1400 x 1000 frame (width x height): the bodies moved
    right by ``shift_x`` px (200: still centred), y (down, from the top) unchanged."""
    d = _data(job_inputs, n)
    g = d["gt2d"].reshape(len(d["pose"]), 14, 3).copy()
    g[:, :, 0] += shift_x
    d["gt2d"] = g.reshape(len(d["pose"]), 42)
    d["width"] = np.full(len(d["pose"]), WIDTH, np.int64)
    d["height"] = np.full(len(d["pose"]), HEIGHT, np.int64)
    return d




# ---- annot.h5 (core/annot.py) -------------------------------------------------------------
def test_gt2d_y_is_flipped_with_the_frames_height_not_its_width(job_inputs, tmp_path):
    """DenseBody: ``gt2d[:, 1] = height - gt2d[:, 1]`` (y up from the frame's bottom)."""
    data = _wide(job_inputs, 10)
    with annot.open_annot(annot_at(tmp_path, data)) as a:
        rows = a.rows(0, 10)
    raw = data["gt2d"].reshape(10, 14, 3)
    np.testing.assert_array_equal(rows["gt2d"][:, :, 0], raw[:, :, 0])
    np.testing.assert_array_equal(rows["gt2d"][:, :, 1], HEIGHT - raw[:, :, 1])
    assert rows["height"].tolist() == [HEIGHT] * 10 and rows["width"].tolist() == [WIDTH] * 10


def test_densebodys_weidth_spelling_is_the_width(job_inputs, tmp_path):
    data = _wide(job_inputs, 10)
    data["weidth"] = data.pop("width")
    with annot.open_annot(annot_at(tmp_path, data)) as a:
        rows = a.rows(0, 10)
    assert rows["width"].tolist() == [WIDTH] * 10 and rows["height"].tolist() == [HEIGHT] * 10
    np.testing.assert_array_equal(rows["gt2d"][:, :, 1],
                                  HEIGHT - data["gt2d"].reshape(10, 14, 3)[:, :, 1])


@pytest.mark.parametrize("key,index", [("gt2d", 7), ("gt2d", 41), ("gt3d", 0), ("gt3d", 40),
                                       ("pose", 3), ("shape", 9), ("height", None),
                                       ("width", None)])
def test_a_non_finite_value_anywhere_in_a_row_makes_it_invalid(job_inputs, tmp_path, key,
                                                               index):
    data = _data(job_inputs, 8)
    data["pose"][list(NAN_ROWS[:1])] = 0.0
    arr = np.array(data[key], np.float64)
    if index is None:
        arr[3] = np.inf
    else:
        arr[3, index] = np.nan
    data[key] = arr
    with annot.open_annot(annot_at(tmp_path, data)) as a:
        valid = a.rows(0, 8)["valid"]
    assert valid.tolist() == [k != 3 for k in range(8)]


@pytest.mark.parametrize("name,ok", [("../x.jpg", False), ("a/../x.jpg", False),
                                     ("a/..", False), ("..", False), ("a\\b.jpg", False),
                                     ("/", False), ("", False),
                                     ("/S1/x.jpg", True), ("//x.jpg", True), ("a..b.jpg", True),
                                     ("..x/y.jpg", True), ("S1/x...jpg", True)])
def test_image_names_without_parent_steps_are_kept_as_given(job_inputs, tmp_path, name, ok):
    """'..' as a path component is refused (nothing is written outside OUT); a leading '/'
    is DenseBody's form of a relative name: kept as given, its map under OUT."""
    data = _data(job_inputs, 4)
    data["imagename"][2] = name
    with annot.open_annot(annot_at(tmp_path, data)) as a:
        if ok:
            assert a.names(0, 4)[2] == name
        else:
            with pytest.raises(annot.AnnotError, match="key 'imagename'.*row 2"):
                a.names(0, 4)
    if ok:
        assert job_options.normalise_name(name) == name.lstrip("/")
        mapped = job_options.map_name(name, job_options.JobOptions(format="npy"))
        assert mapped.startswith("maps/") and ".." not in mapped.split("/")[1:2]


# ---- the alignment (core/align.py) --------------------------------------------------------
def _horn_rotation(source, target):
    """The proper rotation Q minimising sum |Q a_i - b_i|^2 (a, b centred), by Horn's unit
    quaternion method: the eigenvector of the largest eigenvalue of his 4 x 4 matrix. No SVD,
    no reflection to fix: an independent statement of the Kabsch solution."""
    s = source.T @ target                                       # sum a_i b_i^T
    xx, xy, xz, yx, yy, yz, zx, zy, zz = s.ravel()
    n = np.array([[xx + yy + zz, yz - zy, zx - xz, xy - yx],
                  [yz - zy, xx - yy - zz, xy + yx, zx + xz],
                  [zx - xz, xy + yx, -xx + yy - zz, yz + zy],
                  [xy - yx, zx + xz, yz + zy, -xx - yy + zz]])
    w, v = np.linalg.eigh(n)
    q0, qx, qy, qz = v[:, -1]
    return np.array([
        [q0 * q0 + qx * qx - qy * qy - qz * qz, 2 * (qx * qy - q0 * qz), 2 * (qx * qz + q0 * qy)],
        [2 * (qy * qx + q0 * qz), q0 * q0 - qx * qx + qy * qy - qz * qz, 2 * (qy * qz - q0 * qx)],
        [2 * (qz * qx - q0 * qy), 2 * (qz * qy + q0 * qx), q0 * q0 - qx * qx - qy * qy + qz * qz]])


def test_a_mirrored_gt3d_gets_the_best_proper_rotation(rng):
    """With gt3d a mirror image of the joints, the rotation is the best *proper* one (Kabsch:
    the singular vector of the smallest singular value flipped), Horn's quaternion solution."""
    for _ in range(20):
        j = rng.normal(size=(1, 14, 3)) * [0.3, 0.8, 0.15]      # three distinct spreads
        turn = _horn_rotation(rng.normal(size=(5, 3)), rng.normal(size=(5, 3)))
        g3 = (j @ turn) * [-1.0, 1.0, 1.0] + rng.normal(size=(1, 14, 3)) * 0.01
        g2 = g3[:, :, :2] * 300 + 500
        rot, scale, trans, centre, reflected = align.align_to_image(j, g3, g2)
        assert reflected[0]
        jc = j[0] - j[0].mean(0)
        gc = g3[0] - g3[0].mean(0)
        want = _horn_rotation(jc, gc).T                          # row vectors: jc @ R
        np.testing.assert_allclose(rot[0], want, atol=1e-8)


# ---- the crop and the fixed range (job/frames.py, job/inputs.py) --------------------------
def test_crop_box_is_square_around_the_joints_in_y_down_pixels(rng):
    """DenseBody's crop: (left, top, side) in the frame's pixels with the origin top left, a
    square of the joints' larger extent plus the margin on each side, centred on them."""
    for _ in range(20):
        down = np.stack([rng.uniform(100, 1300, 14), rng.uniform(50, 450, 14)], 1)  # upper half
        gt2d = np.stack([down[:, 0], HEIGHT - down[:, 1]], 1)      # the job's y up
        margin = int(rng.integers(0, 60))
        left, top, side = frames.crop_box(gt2d, HEIGHT, margin)
        extent = max(np.ptp(down[:, 0]), np.ptp(down[:, 1])) + 2 * margin
        assert side == int(np.ceil(extent))
        mid = 0.5 * (down.min(0) + down.max(0))
        assert abs(left + side / 2 - mid[0]) <= 1 and abs(top + side / 2 - mid[1]) <= 1
        assert left <= down[:, 0].min() - margin and top <= down[:, 1].min() - margin
        # (integers: the floor of the corner may leave the far edge under a pixel short)
        assert left + side > down[:, 0].max() + margin - 1
        assert top + side > down[:, 1].max() + margin - 1


def test_fixed_encodings_default_range_is_from_the_frames_larger_side(job_inputs, tmp_path,
                                                                      capsys):
    """Without --value-range: (-0.25, -0.25, -0.75) to (1.25, 1.25, 0.75) times the larger side
    of the largest frame (image pixels); bodies at the right of a wide frame stay inside."""
    data = _wide(job_inputs, 64, shift_x=750.0)        # bodies around x = 1250 of 1400
    data["pose"][list(NAN_ROWS[:1])] = 0.0
    path = annot_at(tmp_path, data)
    with annot.open_annot(path) as a:
        got = inputs.default_value_range(a, job_options.JobOptions(encoding="fixed"))
        assert got == [-350.0, -350.0, -1050.0, 1750.0, 1750.0, 1050.0]
        assert inputs.default_value_range(a, job_options.JobOptions(
            encoding="fixed", align="none")) == [-1.25] * 3 + [1.25] * 3
    out = tmp_path / "out"
    code, lines = run_main(capsys, *in_process_args(job_inputs, path, out, "--encoding", "fixed"))
    assert code == 0, lines
    report = json.loads((out / "report.json").read_text())
    assert report["skipped"] == 0 and report["kept"] == 64, report["skipped_rows"][:3]


# ---- the job's folder (job/folder.py, job/options.py) -------------------------------------
def test_map_names_replace_the_images_extension():
    npy, png = job_options.JobOptions(format="npy"), job_options.JobOptions(format="png16")
    assert job_options.map_name("S1/x.jpg", npy) == "maps/S1/x.npy"
    assert job_options.map_name("/S1/a.b.jpeg", png) == "maps/S1/a.b.png"
    assert job_options.map_name("x", npy) == "maps/x.npy"
    dense = job_options.JobOptions(layout="densebody")
    assert job_options.map_name("/S1/x.jpg", dense).endswith("/S1/x.jpg")  # DenseBody's own


def test_read_part_refuses_arrays_of_another_layout(tmp_path):
    out = str(tmp_path)
    os.makedirs(os.path.join(out, "parts"))
    good = np.zeros(64, frames.PART_DTYPE)
    good["row"] = np.arange(64, 128)
    np.save(folder.part_path(out, 1), good)
    assert folder.read_part(out, 1, 64, 128) is not None
    other = np.zeros(64, [("row", "<i8"), ("kept", "?")])        # another layout, same rows
    other["row"] = np.arange(64, 128)
    two_d = good.reshape(1, 64)
    for bad in (other, two_d, np.arange(64, 128), good.astype(frames.PART_DTYPE.newbyteorder())):
        np.save(folder.part_path(out, 1), bad)
        assert folder.read_part(out, 1, 64, 128) is None, bad.dtype
        assert folder.pending_chunks(out, [(1, 64, 128)]) == [(1, 64, 128)]


@pytest.fixture
def small_chunks(monkeypatch):
    """Chunks of 16 rows: a 200-row job has 13 (chunk 10 after chunk 9, not after 1)."""
    monkeypatch.setattr(job_options, "CHUNK", 16)


def test_chunks_merge_in_row_order_past_ten_chunks_and_over_shards(job_inputs, small_model,
                                                                   small_chunks, tmp_path,
                                                                   capsys):
    """13 chunks in 3 shards, merged: every row of annot_convert.npy, mesh.npy and joints.npy
    is the annotation's row it names, in h5 order."""
    out = tmp_path / "out"
    for k in range(3):
        code, lines = run_main(capsys, *job_args(job_inputs, out, "--workers", "0", "--limit",
                                                 "200", "--mesh", "--shard", f"{k}/3"))
        assert code == 0, lines
    assert len(os.listdir(out / "parts")) == 3 * 13
    code, lines = run_main(capsys, "--merge", out)
    assert code == 0, lines
    from densebody_addon.core import dataset
    ds = dataset.load_dataset(out)
    data = job_inputs["data"]
    kept = [r for r in range(200) if r not in NAN_ROWS]
    assert list(ds["imagename"]) == [data["imagename"][r] for r in kept]
    np.testing.assert_array_equal(ds["pose"], data["pose"][kept])
    np.testing.assert_array_equal(ds["gt3d"], data["gt3d"].reshape(-1, 14, 3)[kept]
                                  * [1, -1, -1])
    verts = small_model.forward(data["pose"][kept], data["shape"][kept]).vertices
    lsp = small_model.regress(verts, "lsp")
    placed = align.apply_alignment(verts, ds["align_rotation"], ds["align_scale"],
                                   ds["align_translation"], ds["align_centre"])
    np.testing.assert_allclose(ds["mesh"], placed, atol=1e-2)
    np.testing.assert_allclose(ds["joints"], align.apply_alignment(
        lsp, ds["align_rotation"], ds["align_scale"], ds["align_translation"],
        ds["align_centre"]), atol=1e-2)
    gt2d = data["gt2d"].reshape(-1, 14, 3)[kept]
    np.testing.assert_array_equal(ds["gt2d"], np.stack([gt2d[..., 0], 1000 - gt2d[..., 1]], -1))
    report = json.loads((out / "report.json").read_text())
    assert report["skipped_rows"] == [
        {"row": r, "imagename": data["imagename"][r],
         "reason": frames.SKIP_REASONS[frames.NONFINITE]} for r in NAN_ROWS]
    # the maps named, in order, are the rows' own (the map of row r from its vertices)
    assert [os.path.basename(m) for m in ds["mapname"]] == [
        os.path.splitext(data["imagename"][r])[0] + ".npy" for r in kept]


class _Killed(KeyboardInterrupt):
    """Ctrl-C at one exact place: between two writes of a chunk."""


@pytest.fixture(scope="module")
def clean_mesh_run(job_inputs, tmp_path_factory):
    """The digest of an uninterrupted --mesh run of 128 rows."""
    clean = tmp_path_factory.mktemp("clean") / "out"
    assert cli.main(["bake_dataset.py", *map(str, job_args(
        job_inputs, clean, "--workers", "0", "--limit", "128", "--mesh"))]) == 0
    return tree_digest(clean)


@pytest.mark.parametrize("after", [1, 2, 3])
def test_a_kill_between_a_chunks_writes_resumes_to_the_same_bytes(job_inputs, clean_mesh_run,
                                                                  tmp_path, capsys,
                                                                  monkeypatch, after):
    """The part file marks a chunk done, so it is written last: a stop after any of the
    chunk's writes (mesh, joints, part) resumes to the files of an uninterrupted run."""
    common = ("--limit", "128", "--mesh")
    out = tmp_path / "out"
    real = folder.save_npy
    calls = []

    def save_npy(path, *a, **k):
        real(path, *a, **k)
        if os.sep + "parts" + os.sep in str(path) and str(path).endswith("000001.npy"):
            calls.append(path)
            if len(calls) == after:
                raise _Killed()
    monkeypatch.setattr(folder, "save_npy", save_npy)
    code, lines = run_main(capsys, *job_args(job_inputs, out, "--workers", "0", *common))
    assert code == 130 and len(calls) == after, (code, lines, calls)
    monkeypatch.setattr(folder, "save_npy", real)
    code, lines = run_main(capsys, *job_args(job_inputs, out, "--workers", "0", *common))
    assert code == 0, lines
    assert tree_digest(out) == clean_mesh_run


# ---- files written whole (core/files.py) --------------------------------------------------
def _watch_writes(monkeypatch, path, seen):
    """While a writer writes (inside write_array / the text file's write), what is at
    ``path`` and which temporaries are beside it."""
    real_write = np.lib.format.write_array

    def look():
        folder_now = sorted(os.listdir(os.path.dirname(path)))
        body = open(path, "rb").read() if os.path.exists(path) else None
        seen.append((folder_now, body))

    def write_array(fh, *a, **k):
        look()
        real_write(fh, *a, **k)
        fh.flush()
        look()
    monkeypatch.setattr(np.lib.format, "write_array", write_array)
    real_open = open

    class Watched:
        def __init__(self, fh):
            self.fh = fh

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return self.fh.__exit__(*exc)

        def __getattr__(self, name):
            return getattr(self.fh, name)

        def write(self, text):
            look()
            n = self.fh.write(text)
            self.fh.flush()
            look()
            return n

    def watched_open(name, mode="r", *a, **k):
        fh = real_open(name, mode, *a, **k)
        return Watched(fh) if "w" in mode and "b" not in mode else fh   # text files
    monkeypatch.setattr(files, "open", watched_open, raising=False)


@pytest.mark.parametrize("kind", ["npy", "npz", "json", "text"])
def test_a_file_is_never_seen_half_written(tmp_path, monkeypatch, kind):
    """Watching the folder while a file is written: the final name holds the old file whole
    (or nothing) until the new one is renamed over it; the temporary beside it carries the
    writer's pid (workers share folders)."""
    path = str(tmp_path / f"f.{kind}")
    write = {"npy": lambda v: files.save_npy(path, np.full(1000, v)),
             "npz": lambda v: files.save_npz(path, {"a": np.full(1000, v)}),
             "json": lambda v: files.save_json(path, {"v": [v] * 100}),
             "text": lambda v: files.save_text(path, str(v) * 1000)}[kind]
    write(1.0)
    old = open(path, "rb").read()
    seen = []
    _watch_writes(monkeypatch, path, seen)
    write(2.0)
    assert seen, "the watch saw no write"
    for names, body in seen:
        assert body == old
        temps = [n for n in names if n != os.path.basename(path)]
        assert len(temps) == 1 and str(os.getpid()) in temps[0], names
    assert open(path, "rb").read() != old
    assert sorted(os.listdir(tmp_path)) == [os.path.basename(path)]


def test_temporary_names_differ_between_processes(tmp_path, monkeypatch):
    path = tmp_path / "maps" / "x.npy"
    names = set()
    for pid in (101, 202):
        monkeypatch.setattr(os, "getpid", lambda pid=pid: pid)
        beside = files.temporary_name(path)
        inside = files.temporary_name(path, tmp_path / ".tmp-0-of-1")
        assert os.path.dirname(beside) == str(path.parent)
        assert os.path.dirname(inside) == str(tmp_path / ".tmp-0-of-1")
        assert str(pid) in os.path.basename(beside) and str(pid) in os.path.basename(inside)
        names |= {beside, inside}
    assert len(names) == 4 and str(path) not in names


# ---- the job as a child process (job/watch.py) --------------------------------------------
def _alive(pid):
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_cancel_stops_the_whole_process_group(tmp_path):
    """A job's workers are its children: cancel ends them too, not only the leader."""
    from densebody_addon.job import watch
    pidfile = tmp_path / "child.pid"
    leader = ("import subprocess, sys, time\n"
              "p = subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(60)'])\n"
              "open(sys.argv[1] + '.part', 'w').write(str(p.pid))\n"
              "import os; os.replace(sys.argv[1] + '.part', sys.argv[1])\n"
              "time.sleep(60)\n")
    job = watch.JobProcess([sys.executable, "-c", leader, str(pidfile)])
    child = None
    try:
        deadline = time.monotonic() + 20
        while not pidfile.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        child = int(pidfile.read_text())
        assert _alive(child)
        job.cancel(timeout=5)
        assert job.proc.poll() is not None
        deadline = time.monotonic() + 5
        while _alive(child) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(child), "the worker outlived the cancel"
    finally:
        if job.proc.poll() is None:
            job.proc.kill()
            job.proc.wait()
        if child is not None and _alive(child):
            os.kill(child, 9)


# ---- the fit (core/fit.py) ----------------------------------------------------------------
@pytest.fixture(scope="module")
def pelvis_off_origin(small_model):
    """The small model with its rest pose moved so the pelvis sits where SMPL's does, off the
    origin (the synthetic one is at 0, where a turn about the root moves nothing)."""
    import dataclasses
    return dataclasses.replace(small_model, v_template=small_model.v_template
                               + np.array([0.002, -0.23, 0.028]), _buffers={})


def test_initial_guess_places_a_turned_scaled_body_exactly(pelvis_off_origin, rng):
    """X = s V(pose) + t (the fit's placement, V from the LBS with its root joint off the
    origin): with only the root turned, the torso is rigid and the guess is exact."""
    from densebody_addon.core import fit
    model = pelvis_off_origin
    body = fit._Body(model)
    root = model.J_regressor[0] @ model.v_template
    assert np.linalg.norm(root) > 0.2
    for _ in range(3):
        pose = np.zeros(72)
        pose[:3] = rng.normal(size=3) * 0.8
        s, t = rng.uniform(100, 400), rng.uniform(-300, 300, 3)
        verts = model.forward(pose[None], np.zeros((1, 10)), dtype=np.float64).vertices[0]
        pose0, s0, t0 = fit.initial_guess(body, s * verts + t)
        assert abs(s0 - s) < 1e-6 * s
        np.testing.assert_allclose(t0, t, atol=1e-6 * s)
        np.testing.assert_allclose(pose0[:3], pose[:3], atol=1e-6)


def test_coarse_rows_weigh_each_vertex_by_its_weight(small_model, rng):
    """The coarse stage's loss is sum_i w_i |X_i - Y_i|^2 (each vertex as much as its share of
    the pixels): its rows are sqrt(w), so that rows^T rows = diag(w)."""
    from densebody_addon.core import fit
    body = fit._Body(small_model)
    ids = np.sort(rng.choice(small_model.num_vertices, 40, replace=False))
    w = rng.uniform(0.5, 9.0, 40)
    rows = fit._Rows.of_vertices(ids, w, body)
    placed = rng.normal(size=(40, 3))
    target_vertices = rng.normal(size=(40, 3))
    residual = fit._Residual(rows, rows.rows @ target_vertices)
    loss, _ = residual.evaluate(placed)
    assert loss == pytest.approx(np.sum(w * np.sum((placed - target_vertices) ** 2, axis=1)))
    np.testing.assert_allclose(rows.lumped, w)


def test_huber_loss_against_its_definition(small_model, rng):
    """rho(e) = e^2 for e <= k, 2 k e - k^2 beyond (value and slope continuous at k) on each
    row's error vector; the reweighting w = rho'(e) / (2 e): 1 inside, k / e beyond."""
    import scipy.sparse as sp
    from densebody_addon.core import fit
    body = fit._Body(small_model)
    n, k = 200, 0.7
    rows = fit._Rows(sp.identity(n, format="csr"), np.arange(n), body)
    target = np.zeros((n, 3))
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    e = np.concatenate([rng.uniform(0, 3 * k, n - 4), [k, k * (1 - 1e-9), k * (1 + 1e-9), 0]])
    placed = direction * e[:, None]
    loss, (r, w) = fit._Residual(rows, target, robust=k).evaluate(placed)
    rho = np.where(e <= k, e * e, 2 * k * e - k * k)
    assert loss == pytest.approx(rho.sum(), rel=1e-12)
    for a, b in ((k * (1 - 1e-9), k * (1 + 1e-9)),):            # continuous at k
        one = fit._Residual(rows, target, robust=k).evaluate(direction * a)[0]
        two = fit._Residual(rows, target, robust=k).evaluate(direction * b)[0]
        assert abs(one - two) < 1e-6 * one
    np.testing.assert_allclose(w, np.where(e <= k, 1.0, k / np.maximum(e, 1e-300)))
    # the loss's gradient (2 w r) against differences of the loss
    g, _ = fit._Residual(rows, target, robust=k).vertex_terms((r, w))
    h = 1e-6
    for i in (0, 1, n - 4, n - 2):
        step = np.zeros((n, 3))
        step[i, 0] = h
        up = fit._Residual(rows, target, robust=k).evaluate(placed + step)[0]
        down = fit._Residual(rows, target, robust=k).evaluate(placed - step)[0]
        assert (up - down) / (2 * h) == pytest.approx(2 * g[i, 0], rel=1e-5, abs=1e-8)


def test_fit_maps_command_passes_per_axis_scale_to_the_fit(job_inputs, tmp_path, capsys,
                                                          monkeypatch):
    """--per-axis-scale asks the fit for a scale per axis on maps that have their decode
    parameters (without it, only maps that lost them get one)."""
    from blender_scripts import fit_maps
    from densebody_addon.core import fit
    out = tmp_path / "job"
    assert run_main(capsys, *job_args(job_inputs, out, "--workers", "0", "--limit", "4"))[0] == 0
    maps = sorted(str(p) for p in (out / "maps").rglob("*.npy"))[:2]
    asked = []

    def fake_fit(model, template, m, size, per_axis_scale=False, **kw):
        asked.append(per_axis_scale)
        n, nv = len(m), template.num_vertices
        return fit.FitResult(np.zeros((n, 72)), np.zeros((n, 10)),
                             np.ones((n, 3)) if per_axis_scale else np.ones(n), np.zeros((n, 3)),
                             np.zeros((n, nv, 3)), np.zeros(n), np.ones(n, int), np.ones(n, bool))
    monkeypatch.setattr(fit, "fit_maps", fake_fit)
    for flag, want in (([], False), (["--per-axis-scale"], True)):
        asked.clear()
        fit_maps.main(["fit_maps.py", "--dataset", str(out), "--smpl", str(job_inputs["model"]),
                       "--maps", *maps, "--out", str(tmp_path / "fit.npz"), "--workers", "1",
                       *flag])
        assert asked == [want]
        assert np.load(tmp_path / "fit.npz")["per_axis_scale"].tolist() == [want] * 2


# ---- the lock's rules, one by one (job/lock.py; survivors of the mutation run) -------------
def test_alive_against_the_process_table():
    from densebody_addon.job import lock as lock_mod
    assert lock_mod.alive(os.getpid())
    for bad in (0, -1, None, True, "1", 2 ** 70, 1.5):
        assert not lock_mod.alive(bad), bad
    done = subprocess.Popen([sys.executable, "-c", "pass"])
    done.wait()
    assert not lock_mod.alive(done.pid)                      # gone (reaped)
    zombie = subprocess.Popen([sys.executable, "-c", "pass"])
    try:
        deadline = time.monotonic() + 10
        while _alive(zombie.pid) and time.monotonic() < deadline:   # exited, not reaped
            time.sleep(0.02)
        assert os.path.exists(f"/proc/{zombie.pid}") and not lock_mod.alive(zombie.pid)
    finally:
        zombie.wait()


def test_a_holder_is_stale_exactly_when_the_rules_say(tmp_path):
    from densebody_addon.job import lock as lock_mod
    env = {"SLURM_ARRAY_JOB_ID": "77", "SLURM_ARRAY_TASK_ID": "3", "SLURM_RESTART_COUNT": "2"}
    lk = lock_mod.JobLock(tmp_path, "0-of-1", host="here", environ=env, lease=60, grace=10)
    me = lk._me()
    assert (me["host"], me["pid"], me["slurm_job"], me["slurm_task"], me["slurm_restart"]) == \
        ("here", os.getpid(), "77", "3", "2")
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    why = lk._why_stale
    assert why(None, 10.5) == "unreadable" and why(None, 10.0) is None and why(None, 0) is None
    here = dict(me)
    assert why(here, 1e6) is None                            # alive here: never stale
    assert why(dict(here, pid=dead.pid), 0) == "its process is gone"
    assert why(dict(here, boot="other-boot"), 0) == (
        "the machine restarted since" if me["boot"] else None)
    assert why(dict(here, pid_ns="pid:[1]", pid=dead.pid), 0) is None   # another namespace
    assert why(dict(here, host="there", pid=dead.pid), 59.0) is None
    assert why(dict(here, host="there", pid=dead.pid), 61.0) == "not refreshed for 61 s"
    other = {"host": "node2", "pid": 1, "slurm_job": "77", "slurm_task": "3"}
    assert why(dict(other, slurm_restart="1"), 0) == "SLURM re-queued its task"
    assert why(other, 0) == "SLURM re-queued its task"                  # no count: 0
    assert why(dict(other, slurm_restart="2"), 0) is None
    assert why(dict(other, slurm_restart="3"), 0) is None
    assert why(dict(other, slurm_restart="x"), 0) is None
    assert why(dict(other, slurm_task="4", slurm_restart="0"), 0) is None
    assert why(dict(other, slurm_job="78", slurm_restart="0"), 0) is None
    plain = lock_mod.JobLock(tmp_path, "0-of-1", host="here", environ={})
    assert plain._why_stale({"host": "node2", "pid": 1}, 0) is None     # no SLURM on either
    assert plain._why_stale({"host": "node2", "pid": 1, "slurm_restart": "0"}, 0) is None


def test_refresh_renews_only_a_lock_that_is_still_ours(tmp_path):
    from densebody_addon.job import lock as lock_mod
    path = tmp_path / ".lock-0-of-1"
    for change in ("none", "removed", "unreadable", "other token"):
        lk = lock_mod.JobLock(tmp_path, "0-of-1", heartbeat=3600).acquire()
        t = time.time() - 30
        os.utime(path, (t, t))
        if change == "removed":
            os.remove(path)
        elif change == "unreadable":
            path.write_text("{trunc")
        elif change == "other token":
            path.write_text(json.dumps(dict(json.loads(path.read_text()), token="other")))
        got = lk.refresh()
        if change == "none":
            assert got is True and not lk.lost and os.stat(path).st_mtime > time.time() - 5
        else:
            assert got is False and lk.lost, change
        lk.release()
        if path.exists():
            path.unlink()


def test_crop_box_defaults_and_a_single_point():
    """DenseBody's margin is 40 px; a crop is at least one pixel."""
    g = np.array([[100.0, 900.0], [300.0, 500.0]] * 7)
    assert frames.crop_box(g, HEIGHT) == frames.crop_box(g, HEIGHT, 40)
    assert frames.crop_box(g, HEIGHT)[2] == 400 + 80
    point = np.full((14, 2), 250.0)
    assert frames.crop_box(point, HEIGHT, 0) == (250, 750, 1)


def test_densebody_resample_against_its_loop(rng):
    """DenseBody's resample, one UV vertex at a time: the pixel nearest its texcoord (row
    (1 - v) S - 0.5, column u S - 0.5), the filled pixels of the 3 x 3 block around it (the
    block clamped to the image), their mean; then the mean over each vertex's UV vertices."""
    from densebody_addon.core import resample as rs
    n, s, nv = 2, 12, 9
    tc = np.concatenate([rng.uniform(0, 1, (30, 2)),
                         [[0, 0], [1, 1], [0, 1], [1, 0], [0.5, 0], [0, 0.5]]])
    vt_to_v = np.concatenate([np.sort(rng.integers(0, nv - 1, len(tc) - 1)), [nv - 2]])
    maps = rng.normal(size=(n, s, s, 3)).astype(np.float32)
    mask = rng.uniform(size=(s, s)) < 0.6
    mask[0, :] = mask[:, 0] = True                 # the edges filled: clamping counts there
    mask[5:8, 5:8] = False
    mask[6, 6] = True                              # a block with one filled pixel
    tc[0] = [6.5 / s, 1 - 6.5 / s]
    got = rs.resample_densebody(maps, mask, tc, vt_to_v, nv)
    per_vt = np.zeros((n, len(tc), 3))
    for t, (u, v) in enumerate(tc):
        row, col = int(np.rint((1 - v) * s - 0.5)), int(np.rint(u * s - 0.5))
        total, count = np.zeros((n, 3)), 0
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                r, c = min(max(row + dr, 0), s - 1), min(max(col + dc, 0), s - 1)
                if mask[r, c]:
                    total += maps[:, r, c]
                    count += 1
        per_vt[:, t] = total / max(count, 1)
    want = np.zeros((n, nv, 3))
    for v in range(nv):
        if np.any(vt_to_v == v):
            want[:, v] = per_vt[:, vt_to_v == v].mean(axis=1)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    assert got.shape == (n, nv, 3) and not np.any(got[:, nv - 1])        # no UV vertex: 0


def test_bilinear_resample_against_its_definition(rng):
    """At each texcoord (row (1 - v) S - 0.5, column u S - 0.5, clamped to the pixel centres'
    range: the edge value beyond them), the bilinear mix of the four pixels around it; then
    the mean over each vertex's UV vertices."""
    from densebody_addon.core import resample as rs
    n, h, w, nv = 2, 10, 13, 7
    tc = np.concatenate([rng.uniform(0, 1, (25, 2)),
                         [[0, 0], [1, 1], [0, 1], [1, 0], [0.5, 0], [0, 0.5], [1, 0.5]]])
    vt_to_v = np.sort(rng.integers(0, nv, len(tc)))
    maps = rng.normal(size=(n, h, w, 3)).astype(np.float32)
    got = rs.resample_bilinear(maps, tc, vt_to_v, nv)
    m = maps.astype(np.float64)
    per_vt = np.zeros((n, len(tc), 3))
    for t, (u, v) in enumerate(tc):
        r = min(max((1 - v) * h - 0.5, 0.0), h - 1.0)
        c = min(max(u * w - 0.5, 0.0), w - 1.0)
        r0, c0 = min(int(np.floor(r)), h - 2), min(int(np.floor(c)), w - 2)
        a, b = r - r0, c - c0
        per_vt[:, t] = ((1 - a) * (1 - b) * m[:, r0, c0] + (1 - a) * b * m[:, r0, c0 + 1]
                        + a * (1 - b) * m[:, r0 + 1, c0] + a * b * m[:, r0 + 1, c0 + 1])
    want = np.zeros((n, nv, 3))
    for v in range(nv):
        if np.any(vt_to_v == v):
            want[:, v] = per_vt[:, vt_to_v == v].mean(axis=1)
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)


def test_alive_reads_the_state_after_the_last_parenthesis(monkeypatch):
    """/proc/PID/stat: ``pid (comm) state ...`` where comm may hold ')' and ' Z ': the state is
    the field after the *last* ')'. Checking sends no signal (signal 0); init (pid 1) is a
    process; a pid this user may not signal is alive; no /proc: alive."""
    from densebody_addon.job import lock as lock_mod
    name = "a) Z (b"
    child = subprocess.Popen([sys.executable, "-c",
                              "import ctypes, signal, sys, time\n"
                              "signal.signal(signal.SIGHUP, signal.SIG_DFL)\n"   # nohup's"
                              "ctypes.CDLL(None).prctl(15, sys.argv[1].encode(), 0, 0, 0)\n"
                              "print('ok', flush=True)\n"
                              "time.sleep(60)\n", name], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "ok"
        with open(f"/proc/{child.pid}/stat") as fh:
            assert fh.read().startswith(f"{child.pid} ({name}) ")
        assert lock_mod.alive(child.pid)
        time.sleep(0.2)
        assert child.poll() is None, "alive() sent the process a signal"
    finally:
        child.kill()
        child.wait()
    assert lock_mod.alive(1)

    def denied(pid, sig):
        raise PermissionError(1, "Operation not permitted")
    monkeypatch.setattr(lock_mod.os, "kill", denied)
    assert lock_mod.alive(999999)
    monkeypatch.undo()

    def no_proc(path, *a, **k):
        raise OSError(2, "No such file", path)
    monkeypatch.setattr(lock_mod, "open", no_proc, raising=False)
    assert lock_mod.alive(os.getpid())


def test_without_boot_ids_a_holder_here_is_judged_by_its_pid(tmp_path, monkeypatch):
    """Where /proc gives no boot id (and no PID namespace), a lock written here without them
    is this machine's: a dead pid makes it stale at once."""
    from densebody_addon.job import lock as lock_mod
    monkeypatch.setattr(lock_mod, "boot_id", lambda: "")
    monkeypatch.setattr(lock_mod, "pid_namespace", lambda: "")
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    lk = lock_mod.JobLock(tmp_path, "0-of-1", host="here", environ={})
    assert lk._why_stale({"host": "here", "pid": dead.pid}, 0) == "its process is gone"
    assert lk._why_stale({"host": "here", "pid": os.getpid()}, 1e6) is None


def _degenerate(data, rows):
    for r in rows:
        data["gt3d"][r] = 0.0                                     # a point: skipped


def test_mesh_parts_merge_around_chunks_with_no_kept_row(job_inputs, small_model, small_chunks,
                                                         tmp_path, capsys):
    """A chunk whose rows are all skipped writes no mesh part: the first one, or one in the
    middle, and the merged mesh.npy / joints.npy still hold every kept row, in order."""
    data = _data(job_inputs, 64)
    skipped = list(range(0, 16)) + list(range(32, 48))
    _degenerate(data, skipped)
    path = annot_at(tmp_path, data)
    out = tmp_path / "out"
    code, lines = run_main(capsys, *in_process_args(job_inputs, path, out, "--mesh"))
    assert code == 0, lines
    from densebody_addon.core import dataset
    ds = dataset.load_dataset(out)
    kept = [r for r in range(64) if r not in skipped and r not in NAN_ROWS]
    assert list(ds["imagename"]) == [data["imagename"][r] for r in kept]
    verts = small_model.forward(data["pose"][kept], data["shape"][kept]).vertices
    placed = align.apply_alignment(verts, ds["align_rotation"], ds["align_scale"],
                                   ds["align_translation"], ds["align_centre"])
    assert ds["mesh"].shape == placed.shape and ds["joints"].shape == (len(kept), 14, 3)
    np.testing.assert_allclose(ds["mesh"], placed, atol=1e-2)


def test_mesh_of_a_job_with_no_kept_row_is_empty(job_inputs, tmp_path, capsys):
    data = _data(job_inputs, 20)
    _degenerate(data, range(20))
    out = tmp_path / "out"
    code, lines = run_main(capsys, *in_process_args(job_inputs, annot_at(tmp_path, data), out, "--mesh"))
    assert code == 0, lines
    from densebody_addon.core import dataset
    ds = dataset.load_dataset(out)
    assert len(ds["imagename"]) == 0 and len(ds["mesh"]) == 0 and len(ds["joints"]) == 0
    assert ds["mesh"].dtype == np.float32 and ds["mesh"].shape[-1] == 3


def test_huber_lumped_weights_are_the_row_sums_of_the_reweighted_normal_matrix(small_model,
                                                                               rng):
    """With Huber's loss, the Gauss-Newton diagonal is the row sums of R^T W R (W the
    reweighting): for rows that do not sum to 1 too."""
    import scipy.sparse as sp
    from densebody_addon.core import fit
    body = fit._Body(small_model)
    k_rows, nv = 60, 25
    dense = rng.uniform(0, 2, (k_rows, nv)) * (rng.uniform(size=(k_rows, nv)) < 0.2)
    rows = fit._Rows(sp.csr_matrix(dense), np.arange(nv), body)
    residual = fit._Residual(rows, rng.normal(size=(k_rows, 3)) * 3, robust=5.0)
    _, state = residual.evaluate(rng.normal(size=(nv, 3)))
    _, lumped = residual.vertex_terms(state)
    w = state[1]
    assert (w < 1).any() and (w == 1).any()
    np.testing.assert_allclose(lumped, (dense.T @ np.diag(w) @ dense).sum(axis=1), rtol=1e-12)


def test_merge_names_what_is_missing_or_wrong_in_the_jobs_record(job_inputs, tmp_path, capsys):
    """--merge: one line naming the file: no job.json; an option job.json does not know; the
    annot.h5 or model file it names gone."""
    import shutil
    empty = tmp_path / "empty"
    empty.mkdir()
    code, lines = run_main(capsys, "--merge", empty)
    assert code == 2 and len(lines) == 1 and str(empty / "job.json") in lines[0] \
        and "not a job folder" in lines[0], lines
    inputs_dir = tmp_path / "inputs"
    inputs_dir.mkdir()
    annot_path, model = inputs_dir / "annot.h5", inputs_dir / "model.pkl"
    shutil.copy(job_inputs["annot"], annot_path)
    shutil.copy(job_inputs["model"], model)
    out = tmp_path / "out"
    args = in_process_args(job_inputs, annot_path, out, "--limit", "64")
    args[args.index("--smpl") + 1] = model
    assert run_main(capsys, *args)[0] == 0
    for path, words in ((model, "the job's model, job.json key 'smpl'"),
                        (annot_path, "the job's annot, job.json key 'annot'")):
        path.rename(str(path) + ".away")
        code, lines = run_main(capsys, "--merge", out)
        assert code == 2 and len(lines) == 1 and f"{path}: no such file ({words})" in lines[0], \
            lines
        os.rename(str(path) + ".away", path)
    record = json.loads((out / "job.json").read_text())
    record["job"]["bogus"] = 1
    (out / "job.json").write_text(json.dumps(record))
    code, lines = run_main(capsys, "--merge", out)
    assert code == 2 and len(lines) == 1 and lines[0].startswith(f"error: {out / 'job.json'}: ") \
        and "unknown options ['bogus']" in lines[0], lines


def test_progress_counts_the_rows_of_the_chunks_whose_record_is_there(tmp_path):
    """folder.rows_done (the parent's progress while workers run, in-process here so that
    mutation testing reaches it): the rows of each chunk whose part record exists, the short
    last chunk with its own count; other files in parts/ (a chunk's mesh, a temporary, an
    h5 part) count for nothing; no parts/ folder is 0 rows."""
    out = str(tmp_path)
    chunks = job_options.chunks_of(300, None)             # 4 x 64 and a last chunk of 44
    assert folder.rows_done(out, chunks) == 0
    os.makedirs(os.path.join(out, "parts"))
    for c in (1, 4):
        open(folder.part_path(out, c), "wb").close()
    for name in ("mesh-000002.npy", "chunk-000003.npy.tmp", "maps-000000.h5", "chunk-3.npy"):
        open(os.path.join(out, "parts", name), "wb").close()
    assert folder.rows_done(out, chunks) == 64 + 44
    assert folder.rows_done(out, chunks[:2]) == 64
    assert folder.rows_done(out, chunks[2:4]) == 0


@pytest.mark.parametrize("name, crop", [
    ("s_01/frame_1.jpg", "images/s_01/frame_1.jpg"),
    ("/s_01/frame_1.jpg", "images/s_01/frame_1.jpg"),      # DenseBody's leading '/'
    ("./s_01//frame_1.jpg", "images/s_01/frame_1.jpg"),
    ("frame.png", "images/frame.png")])
def test_crop_names_mirror_the_image_names_under_images(name, crop):
    """options.image_name (in-process: the crops themselves need Blender): a frame's crop
    keeps the image's own name and extension under OUT/images, whatever form of the same
    relative name the annotation spells."""
    assert job_options.image_name(name) == crop
    assert job_options.image_name(name, job_options.JobOptions()) == crop


# ---- survivors of the session-6 mutation run (tests/MUTATION.md) ---------------------------
def test_a_lock_holders_lease_and_slurm_counts_at_their_edges(tmp_path):
    """lock._why_stale at the lease's exact age (not yet stale) and with SLURM restart counts
    missing on either side (a first attempt has none: count 0)."""
    from densebody_addon.job import lock as lock_mod
    task = {"SLURM_ARRAY_JOB_ID": "77", "SLURM_ARRAY_TASK_ID": "3"}
    first = lock_mod.JobLock(tmp_path, "0-of-1", host="here", environ=task, lease=60)
    holder = {"host": "node2", "pid": 1, "slurm_job": "77", "slurm_task": "3"}
    assert first._why_stale(holder, 60.0) is None                 # exactly the lease: live
    assert first._why_stale(holder, 60.5) == "not refreshed for 60 s"
    assert first._why_stale(holder, 0) is None                    # both first attempts
    assert first._why_stale(dict(holder, slurm_restart="0"), 0) is None
    again = lock_mod.JobLock(tmp_path, "0-of-1", host="here",
                             environ=dict(task, SLURM_RESTART_COUNT="1"), lease=60)
    assert again._why_stale(holder, 0) == "SLURM re-queued its task"   # 1 > none (0)
    assert again._why_stale(dict(holder, slurm_restart="1"), 0) is None


def test_job_progress_of_a_shard_an_error_and_other_events():
    """events.JobProgress.read / status for every kind of event, each changing only what it
    says, and the events kept as read."""
    p = events.JobProgress()
    assert p.status() == "starting..." and p.fraction == 0.0
    start = {"event": "start", "rows": 128, "done": 64}
    p.read(start)
    p.read({"event": "progress", "done": 96, "total": 128, "rate": 12.0, "eta": None})
    assert p.status() == "96/128 rows, 12 rows/s" and p.eta is None
    p.read({"event": "note"})                                     # another kind: kept only
    assert (p.done, p.total, p.rate, p.error, p.frames) == (96, 128, 12.0, None, None)
    p.read({"event": "error", "message": "boom", "status": 1})
    assert p.error == "boom" and p.status() == "failed: boom" and p.done == 96
    assert p.events[0] is start and [e["event"] for e in p.events] == [
        "start", "progress", "note", "error"]
    q = events.JobProgress()
    q.read({"event": "start", "rows": 128, "done": 0})
    q.read({"event": "shard_done", "shard": [1, 2], "rate": None})
    assert (q.done, q.total, q.frames, q.error) == (128, 128, None, None)
    assert q.status() == "128/128 rows" and q.fraction == 1.0


@pytest.mark.parametrize("data, says", [
    ([], ["key 'job'", "an object", "list"]),
    ({"bogus": 1, "size": 64}, ["key 'job'", "unknown options ['bogus']"]),
    ({"format_version": "densebody-dataset-1"}, ["key 'format_version'",
                                                 "densebody-dataset-1"]),
    ({"inputs": ["abc"]}, ["key 'inputs'", "['abc']"]),
    ({"inputs": {"annot": 3}}, ["key 'inputs'", "'annot': 3"]),
    ({"format": "tiff"}, ["--format", "tiff"]),
])
def test_a_jobs_record_of_its_options_is_refused_unless_it_is_the_jobs_own(data, says):
    """JobOptions.from_json (job.json's "job" object): each way it can be another job's or
    no job's is one JobError naming the file and the key; the job's own reads back equal."""
    with pytest.raises(job_options.JobError) as err:
        job_options.JobOptions.from_json(data, "/out/job.json")
    assert str(err.value).startswith("/out/job.json: "), err.value
    for part in says:
        assert part in str(err.value), (part, err.value)
    opts = job_options.JobOptions(size=128, format="h5", inputs={"annot": "ab", "fbx": None})
    assert job_options.JobOptions.from_json(opts.to_json(), "j") == opts
    assert job_options.JobOptions.from_json({}, "j") == job_options.JobOptions()


def test_a_fixed_encoding_without_a_range_says_what_it_needs():
    opts = job_options.JobOptions(encoding="fixed")
    with pytest.raises(job_options.JobError, match="--encoding fixed needs --value-range"):
        frames.encoding_of(opts, np.zeros((1, 4, 3), np.float32))
    opts.value_range = [-1, -2, -3, 1, 2, 3]
    offset, scale = frames.encoding_of(opts, np.zeros((2, 4, 3), np.float32))
    assert offset.dtype == scale.dtype == np.float64
    assert np.array_equal(offset, [[-1, -2, -3]] * 2) and np.array_equal(scale, [[2, 4, 6]] * 2)


@pytest.fixture(scope="module")
def frame_template(small_body):
    from densebody_addon.core import posmap, uvmap
    b = small_body
    t = uvmap.UVTemplate(b.texcoords, b.faces_vt, b.faces, b.vt_to_v, len(b.v_template),
                         rest_vertices=b.v_template)
    t.add_lookup(posmap.rasterized_lookup(t.texcoords, t.vt_faces, 48, 2, "extend"))
    return t


def _reference_map(template, size, values):
    """The map of vertex values by its definition: each pixel the weighted sum of its
    vertices' values (posmap.image_rows, densely, in float64); (S, S, 3)."""
    from densebody_addon.core.posmap import image_rows
    rows = image_rows(template.lookup(size), template.faces, template.num_vertices).toarray()
    return (rows @ np.asarray(values, np.float64)).reshape(size, size, 3)


@pytest.mark.parametrize("kind, levels, truncate", [("u8", 255, False), ("u16", 65535, False),
                                                    ("u8", 255, True)])
def test_quantised_maps_are_the_definitions_levels(frame_template, rng, kind, levels,
                                                   truncate):
    """FrameMaps of 8- and 16-bit levels (png8, png16, h5) against the map's definition: the
    encoded map's levels, rounded (truncated: DenseBody's uint8(map * 255)), zero off the
    mask; quantize, from_map and set_pixels by the same rule."""
    t, size = frame_template, 48
    fm = frames.FrameMaps(t, size, kind=kind, truncate=truncate)
    verts = rng.normal(size=(t.num_vertices, 3)).astype(np.float32)
    offset, scale = verts.min(axis=0) - 0.01, np.ptp(verts, axis=0) + 0.02
    got = fm.render(verts, offset, scale).copy()
    enc = (verts.astype(np.float64) - offset) / scale
    want = np.floor(_reference_map(t, size, enc) * levels + (1e-4 if truncate else 0.5))
    diff = np.abs(got.astype(np.int64) - want)
    assert got.dtype == (np.uint8 if kind == "u8" else np.uint16) and got.shape == (48, 48, 3)
    assert diff.max() <= 1 and np.count_nonzero(diff) <= 0.002 * diff.size, diff.max()
    assert not got[~fm.mask].any() and got[fm.mask].any()
    q = fm.quantize(np.array([[0.0, 0.5, 1.0], [1.2, -0.3, 0.25]]))
    half = np.floor(0.5 * levels + (1e-4 if truncate else 0.5))
    assert q.tolist() == [[0, half, levels], [levels, 0, np.floor(0.25 * levels + (
        1e-4 if truncate else 0.5))]]
    top_down = _reference_map(t, size, enc)
    assert np.array_equal(fm.from_map(top_down), fm.quantize(top_down))
    buf = np.zeros((size, size, 3), fm.dtype)
    fm.set_pixels(buf, [0, size + 2], np.array([[1.0, 0.0, 0.5], [0.25, 0.75, 1.0]]))
    assert buf[0, 0].tolist() == fm.quantize([1.0, 0.0, 0.5]).tolist()
    assert buf[1, 2].tolist() == fm.quantize([0.25, 0.75, 1.0]).tolist()
    assert np.count_nonzero(buf.any(axis=2)) == 2


def test_blender_kind_buffers_run_bottom_up_with_the_mask_as_alpha(frame_template, rng):
    """FrameMaps kind "blender" (Blender's pixel layout: row 0 at the bottom, a fourth
    column 1 on the mask): render, from_map and set_pixels against the top-down map."""
    t, size = frame_template, 48
    fm = frames.FrameMaps(t, size, kind="blender")
    verts = rng.normal(size=(t.num_vertices, 3)).astype(np.float32)
    top_down = _reference_map(t, size, verts)
    got = fm.render(verts).reshape(size, size, 4)
    assert np.allclose(got[::-1, :, :3], top_down, atol=1e-5)
    baked = fm.from_map(top_down).reshape(size, size, 4)
    assert np.allclose(baked[::-1, :, :3], top_down, atol=1e-6)
    assert np.array_equal(baked[::-1, :, 3], fm.mask.astype(np.float32))
    buf = np.zeros((size * size, 4), np.float32)
    fm.set_pixels(buf, [2 * size + 3], np.array([[0.1, 0.2, 0.3]]))     # row 2 from the top
    row = buf.reshape(size, size, 4)[size - 3, 3]
    assert np.allclose(row, [0.1, 0.2, 0.3, 1.0]) and np.count_nonzero(buf) == 4


def test_the_name_checkers_own_refusals(tmp_path):
    """options.NameChecker on its own (the annotation's reader refuses NUL and '..' first;
    these are the checker's for every other source of names), and DenseBody's annotation
    file never made a folder of a crop's path."""
    def refused(name, **opts):
        checker = job_options.NameChecker(str(tmp_path), job_options.JobOptions(**opts), "A.h5")
        with pytest.raises(job_options.JobError) as err:
            checker.add(7, name)
        assert str(err.value).startswith("A.h5: key 'imagename': row 7 "), err.value
        return str(err.value)
    assert "a NUL byte in the name" in refused("s/a\x00.jpg")
    assert "found '..'" in refused("s/../a.jpg")
    assert "found '..'" in refused("s/a/..")
    said = refused("h36m.pickle/frame.jpg", layout="densebody", images=str(tmp_path))
    assert "where DenseBody's annotation goes" in said
    ok = job_options.NameChecker(str(tmp_path), job_options.JobOptions(layout="densebody",
                                                                       images=str(tmp_path)),
                                 "A.h5")
    ok.add(0, "h36m.pickle.d/frame.jpg")                 # a name that only starts the same


def _chunk_rows(job_inputs, n=12):
    a = annot.open_annot(job_inputs["annot"])
    try:
        rows = a.rows(0, n)
    finally:
        a.close()
    keep = np.flatnonzero(rows["valid"])
    return rows, keep


def test_bodies_move_into_their_crops_as_the_crop_box_says(job_inputs, small_model):
    """frames._bodies with --images (in-process: the crops themselves need Blender): each
    row's crop is crop_box of its gt2d, and its body, alignment and gt2d are the uncropped
    ones moved to the crop's bottom-left corner (y up) and zoomed to the map's size."""
    rows, keep = _chunk_rows(job_inputs)
    plain = job_options.JobOptions(size=64)
    cropped = job_options.JobOptions(size=64, images="/frames", crop_margin=30)
    with np.errstate(all="ignore"):
        k0, got0 = frames._bodies(small_model, plain, rows, keep.copy(), np.zeros(12, np.int8))
        k1, got1 = frames._bodies(small_model, cropped, rows, keep.copy(),
                                  np.zeros(12, np.int8))
    assert np.array_equal(k0, k1) and len(k1) == len(keep)
    v0, lsp0, rot0, s0, t0, *_ = got0
    v1, lsp1, rot1, s1, t1, _, _, g1, crops, _, _ = got1
    for j, r in enumerate(k1):
        h = rows["height"][r]
        left, top, side = frames.crop_box(rows["gt2d"][r], h, 30)
        assert tuple(crops[j]) == (left, top, side)
        corner = np.array([left, h - top - side, 0.0])
        zoom = 64 / side
        assert np.allclose(g1[j], (rows["gt2d"][r] - corner[:2]) * zoom)
        assert np.allclose(v1[j], (v0[j] - corner) * zoom, atol=1e-3 * zoom * side)
        assert np.allclose(lsp1[j], (lsp0[j] - corner) * zoom, atol=1e-6 * side)
        assert np.isclose(s1[j], s0[j] * zoom) and np.allclose(t1[j], (t0[j] - corner) * zoom)
        assert np.array_equal(rot1[j], rot0[j])


def test_a_crop_far_larger_than_its_frame_is_skipped_with_its_reason(job_inputs, small_model):
    rows, keep = _chunk_rows(job_inputs)
    r = keep[1]
    rows["height"][r] = rows["width"][r] = 8.0     # a tiny frame around joints hundreds wide
    reason = np.zeros(12, np.int8)
    with np.errstate(all="ignore"):
        kept, got = frames._bodies(small_model, job_options.JobOptions(size=64, images="/f"),
                                   rows, keep.copy(), reason)
    assert r not in kept and reason[r] == frames.CROP_TOO_LARGE
    assert set(kept) == set(keep) - {r} and np.all(got[8][:, 2] >= 1)


def test_bodies_without_alignment_are_the_models_own(job_inputs, small_model):
    """--align none: the posed model itself, an identity alignment, nothing reflected."""
    rows, keep = _chunk_rows(job_inputs)
    with np.errstate(all="ignore"):
        kept, got = frames._bodies(small_model, job_options.JobOptions(size=64, align="none"),
                                   rows, keep.copy(), np.zeros(12, np.int8))
    verts, lsp, rot, scale, trans, centre, reflected = got[:7]
    want = small_model.forward(rows["pose"][kept], rows["shape"][kept]).vertices
    assert np.array_equal(verts, want) and lsp is None
    assert rot.shape == (len(kept), 3, 3) and np.array_equal(rot, np.broadcast_to(
        np.eye(3), rot.shape))
    assert np.array_equal(scale, np.ones(len(kept))) and not trans.any() and not centre.any()
    assert reflected.dtype == bool and reflected.shape == (len(kept),) and not reflected.any()


@pytest.mark.parametrize("change, ok", [
    ({"size": 8}, True), ({"size": 7}, False), ({"size": 4096}, True), ({"size": 4097}, False),
    ({"limit": 1}, True), ({"limit": 0}, False),
    ({"crop_margin": 0}, True), ({"crop_margin": 100000}, True),
    ({"crop_margin": 100001}, False), ({"crop_margin": -1}, False),
    ({"value_range": [0, 0, 0, 1, 1, 1]}, True), ({"value_range": [0, 0, 2, 1, 1, 1]}, False),
    ({"value_range": [0, 5, 0, 1, 1, 1]}, False), ({"value_range": [-3, -2, -1, 1, 2, 3]}, True),
    ({"format": "h5", "h5_dtype": "uint16"}, True), ({"format": "h5", "h5_dtype": "int8"}, False),
    ({"format": "h5", "encoding": "float", "h5_dtype": "uint8"}, False),
    ({"format": "h5", "encoding": "float", "h5_dtype": "float16"}, True),
    ({"format": "h5", "encoding": "bbox", "h5_dtype": "uint8"}, True),
    ({"format": "png8", "encoding": "float"}, False), ({"format": "npy", "encoding": "float"}, True),
    ({"dataset_name": "h36m"}, True), ({"dataset_name": "Xsens_XX"}, True),
    ({"dataset_name": "a/b"}, False),
    ({"dataset_name": "a\\b"}, False), ({"uv_map_name": "x\x00"}, False),
])
def test_option_checks_at_their_edges(change, ok):
    """JobOptions.check at each bound it holds: the last value allowed passes, the next does
    not (one JobError line naming the flag)."""
    opts = job_options.JobOptions(**change)
    if ok:
        assert opts.check() is opts
    else:
        with pytest.raises(job_options.JobError, match="^--"):
            opts.check()


def test_slurm_arrays_without_their_range_variables_are_zero_based_and_dense():
    """parse_shard with only SLURM_ARRAY_TASK_ID and _COUNT (older SLURM, or a shell that
    set them by hand): tasks 0..N-1, step 1; a step or range given is used; gaps refused."""
    env = {"SLURM_ARRAY_TASK_ID": "3", "SLURM_ARRAY_TASK_COUNT": "4"}
    assert job_options.parse_shard(None, env) == (3, 4)
    assert job_options.parse_shard(None, dict(env, SLURM_ARRAY_TASK_ID="0")) == (0, 4)
    stepped = dict(env, SLURM_ARRAY_TASK_ID="6", SLURM_ARRAY_TASK_STEP="2")
    assert job_options.parse_shard(None, stepped) == (3, 4)                # 0, 2, 4, 6
    with pytest.raises(job_options.JobError, match=r"has gaps: pass --shard K/N"):
        job_options.parse_shard(None, dict(env, SLURM_ARRAY_TASK_MAX="9"))
    with pytest.raises(job_options.JobError, match=r"\(0-6:2, 4 tasks\) has gaps"):
        job_options.parse_shard(None, dict(stepped, SLURM_ARRAY_TASK_ID="5"))
    with pytest.raises(job_options.JobError, match="SLURM_ARRAY_TASK_COUNT is not"):
        job_options.parse_shard(None, {"SLURM_ARRAY_TASK_ID": "1"})
    assert job_options.parse_shard(None, {"slurm_array_task_id": "1"}) == (0, 1)
    one_based = dict(env, SLURM_ARRAY_TASK_ID="4", SLURM_ARRAY_TASK_MIN="1",
                     SLURM_ARRAY_TASK_MAX="4")                           # --array=1-4
    assert job_options.parse_shard(None, one_based) == (3, 4)


def test_progress_lines_say_rate_and_eta_when_known():
    describe = events.describe
    base = {"event": "progress", "done": 64, "total": 300}
    assert describe(dict(base, rate=None, eta=None)) == "  64/300 rows"
    assert describe(dict(base, rate=31.6, eta=None)) == "  64/300 rows, 32 rows/s"
    assert describe(dict(base, rate=31.6, eta=7.4)) == "  64/300 rows, 32 rows/s, ETA 7 s"
    assert describe({"event": "shard_done", "shard": [1, 4], "out": "/o"}).startswith(
        "shard 1/4 done; when every shard is: bake_dataset.py --merge /o")
    assert describe({"event": "error", "message": "bad"}) == "error: bad"


@pytest.mark.parametrize("kind, levels", [("u8", 255), ("u16", 65535)])
def test_a_lookup_whose_weights_leave_the_triangle_is_clipped_not_wrapped(frame_template, rng,
                                                                          kind, levels):
    """A template file may hold weights that sum to 1 but go negative (a pixel outside its
    triangle; the loader checks the sums only): its map values leave [0, 1], and FrameMaps
    clips them to the levels' ends instead of letting the cast wrap (255 + 1 -> 0)."""
    import copy
    t = copy.deepcopy(frame_template)
    lk = t.lookup(48)
    lk.bary[::3] = lk.bary[::3] * 4 - 1                       # still sums to 1, leaves [0, 1]
    assert (lk.bary < 0).any() and np.allclose(lk.bary.sum(axis=1), 1)
    fm = frames.FrameMaps(t, 48, kind=kind)
    assert not fm._convex
    verts = rng.normal(size=(t.num_vertices, 3)).astype(np.float32)
    offset, scale = verts.min(axis=0), np.ptp(verts, axis=0)
    got = fm.render(verts, offset, scale).astype(np.int64)
    enc = (verts.astype(np.float64) - offset) / scale
    exact = _reference_map(t, 48, enc) * levels + 0.5
    want = np.clip(np.floor(exact), 0, levels)
    assert (exact < 0).any() and (exact > levels + 1).any()      # the clips are needed
    diff = np.abs(got - want)
    assert diff.max() <= 1 and np.count_nonzero(diff) <= 0.005 * diff.size   # float32 sums
    assert got[exact < -1].max() == 0 and got[exact > levels + 2].min() == levels


@pytest.mark.parametrize("shape", [(), (1,)])
def test_a_frame_size_stored_once_is_every_rows_size(small_model, tmp_path, shape):
    """annot.h5 files that store height and width once (a scalar or a one-element dataset,
    every frame of a camera the same size): each chunk's rows, not only the first's, get it."""
    from densebody_addon.core import synthetic
    data = synthetic.make_annot(small_model, 150, seed=2)
    data["height"] = np.full(shape, 1002.0)
    data["width"] = np.full(shape, 998.0)
    path = tmp_path / "annot.h5"
    annot.write_annot(path, data)
    a = annot.open_annot(path)
    try:
        for lo, hi in ((0, 64), (64, 128), (128, 150)):
            rows = a.rows(lo, hi)
            assert rows["height"].shape == rows["width"].shape == (hi - lo,)
            assert np.all(rows["height"] == 1002.0) and np.all(rows["width"] == 998.0)
            assert rows["valid"].shape == (hi - lo,)
    finally:
        a.close()


def test_gt3d_stored_as_joints_by_xyz_reads_as_the_flat_layout(small_model, tmp_path):
    """annot.h5 files differ in gt3d's layout: HMR's writer stores (N, 42), others (N, 14, 3);
    both read to the same rows."""
    from densebody_addon.core import synthetic
    data = synthetic.make_annot(small_model, 70, seed=4)
    flat, nested = tmp_path / "flat.h5", tmp_path / "nested.h5"
    annot.write_annot(flat, data)
    annot.write_annot(nested, dict(data, gt3d=data["gt3d"].reshape(-1, 14, 3)))
    with annot.open_annot(flat) as a, annot.open_annot(nested) as b:
        for lo, hi in ((0, 64), (64, 70)):
            ra, rb = a.rows(lo, hi), b.rows(lo, hi)
            assert np.array_equal(ra["gt3d"], rb["gt3d"]) and np.array_equal(ra["gt2d"],
                                                                             rb["gt2d"])


def test_a_group_where_a_table_goes_and_undecodable_names_are_one_error(small_model,
                                                                        tmp_path):
    """An annot.h5 with a group at a table's key, or image names that are not UTF-8: an
    AnnotError naming the file and the key, not a TypeError."""
    import h5py
    from densebody_addon.core import synthetic
    data = synthetic.make_annot(small_model, 10, seed=5)
    path = tmp_path / "group.h5"
    annot.write_annot(path, data)
    with h5py.File(path, "a") as fh:
        del fh["pose"]
        fh.create_group("pose")
    with pytest.raises(annot.AnnotError, match=r"group\.h5.*'pose'"):
        annot.open_annot(path)
    names = tmp_path / "names.h5"
    annot.write_annot(names, data)
    with h5py.File(names, "a") as fh:
        raw = fh["imagename"][()]
        raw[3] = b"\xff\xfe.jpg"
        del fh["imagename"]
        fh["imagename"] = raw
    with annot.open_annot(names) as a:
        with pytest.raises(annot.AnnotError, match=r"names\.h5.*'imagename'.*row 3"):
            a.names(0, 10)


def test_progress_lines_end_each_line_where_no_terminal_is_watching(capsys, tmp_path):
    """events.Reporter: a progress line ends in "\\r" (overwritten) only on a terminal; to a
    pipe or file (a cluster's log) every line ends in a newline."""
    rep = events.Reporter(None, quiet=False)
    rep.emit("progress", done=1, total=4, rate=None, eta=None)
    rep.emit("progress", done=2, total=4, rate=None, eta=None)
    err = capsys.readouterr().err
    assert "\r" not in err and err == "  1/4 rows\n  2/4 rows\n"


def test_report_counts_the_jobs_rows(job_inputs, tmp_path, capsys):
    out = tmp_path / "out"
    code, _ = run_main(capsys, *job_args(job_inputs, out, "--workers", "0", "--limit", 100))
    report = json.loads((out / "report.json").read_text())
    assert code == 0 and report["rows"] == 100
    assert report["kept"] + report["skipped"] == 100


def test_small_but_real_joint_spreads_are_not_flat(job_inputs):
    """frames.screen_rows refuses points and lines (no spread to align to), not small bodies:
    the same frames with gt3d shrunk to a tenth (a child far away, a crouch) are all kept."""
    rows, keep = _chunk_rows(job_inputs)
    small = dict(rows, gt3d=rows["gt3d"] * 0.1)
    assert np.array_equal(frames.screen_rows(small) == 0, frames.screen_rows(rows) == 0)
    assert (frames.screen_rows(small)[keep] == 0).all()


def test_a_name_whose_grandparent_folder_is_another_names_file(tmp_path):
    checker = job_options.NameChecker(str(tmp_path), job_options.JobOptions(format="npy"), "A")
    checker.add(0, "d/e.jpg")                               # writes maps/d/e.npy
    with pytest.raises(job_options.JobError, match="needs the folder"):
        checker.add(1, "d/e.npy/f/g.jpg")                   # needs maps/d/e.npy/ as a folder


def test_a_frame_that_does_not_decode_leaves_its_chunk_without_that_row(job_inputs,
                                                                       small_model):
    """frames.process_chunk with a cropper that cannot decode one frame (in-process, the crop
    itself needs Blender): that row is skipped (UNREADABLE_FRAME), no map of it is written,
    and the other rows' records are those of the chunk where every frame decodes."""
    from densebody_addon.core.uvmap import UVTemplate
    rows, keep = _chunk_rows(job_inputs)
    template = UVTemplate.load(job_inputs["template"])
    opts = job_options.JobOptions(size=64, format="png8", images="/frames", mesh=True)
    fm = frames.FrameMaps(template, 64, kind="u8")
    bad = rows["imagename"][keep[2]]

    def run(failing):
        written = {}

        def crop(name, rel, left, top, side):
            if name == failing:
                raise frames.FrameUnreadable(f"/frames/{name}: not an image")
        with np.errstate(all="ignore"):
            part, meshes, joints = frames.process_chunk(
                small_model, template, opts, rows, 0,
                lambda rel, buf: written.__setitem__(rel, buf.copy()), fm, crop_image=crop)
        assert len(meshes) == len(joints) == part["kept"].sum()     # --mesh: kept rows only
        return part, written
    good, maps = run(None)
    part, some = run(bad)
    skipped = part[keep[2]]       # a skipped row's record: its row number and reason only
    assert not skipped["gt2d"].any() and not skipped["crop"].any() and not skipped[
        "map_scale"].any()
    assert part["skip"][keep[2]] == frames.UNREADABLE_FRAME and not part["kept"][keep[2]]
    assert set(some) == set(maps) - {job_options.map_name(bad, opts)}
    others = part["kept"]
    assert np.array_equal(others, good["kept"] & (np.arange(len(part)) != keep[2]))
    assert np.array_equal(part[others], good[others])
    for rel, buf in some.items():
        assert np.array_equal(buf, maps[rel])


def test_events_on_a_standard_descriptor_leave_it_open():
    """--events-fd 1 or 2: the stream is a duplicate, and the job's own stdout / stderr stay
    open (only a descriptor above 2, handed over for the events alone, is closed)."""
    for fd in (1, 2):
        stream = events.open_events(fd=fd)
        try:
            os.fstat(fd)                                   # still the job's own
        finally:
            stream.close()
        os.fstat(fd)
    r, w = os.pipe()
    stream = events.open_events(fd=w)
    with pytest.raises(OSError):
        os.fstat(w)                                        # handed over: closed
    stream.close()
    os.close(r)


def test_the_template_kept_in_out_does_not_depend_on_where_it_was_read(job_inputs, tmp_path,
                                                                       capsys):
    """OUT/uv_template.npz is the template without the path it was read from: the same job
    from a copy of the template elsewhere writes the same bytes."""
    import shutil
    other = tmp_path / "elsewhere" / "my_template.npz"
    other.parent.mkdir()
    shutil.copy(job_inputs["template"], other)
    outs = []
    for k, path in enumerate((job_inputs["template"], other)):
        out = tmp_path / f"out{k}"
        args = job_args(job_inputs, out, "--workers", "0", "--limit", 10)
        args[args.index("--template") + 1] = path
        assert run_main(capsys, *args)[0] == 0
        outs.append((out / "uv_template.npz").read_bytes())
    assert outs[0] == outs[1]
