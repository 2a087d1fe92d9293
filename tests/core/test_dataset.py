"""The dataset job without Blender: --format npy runs under plain Python (NumPy, h5py, scipy)."""
import json
import os
import random
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from densebody_addon.core import align, annot, dataset, synthetic, uvmap
from densebody_addon.job import folder, options as job_options

h5py = pytest.importorskip("h5py")
pytest.importorskip("scipy")

from tests.dataset_helpers import NAN_ROWS, ROOT, SCRIPT, job_args, run_job, tree_digest  # noqa: E402,F401


@pytest.fixture(scope="session")
def clean_run(job_inputs, tmp_path_factory):
    out = tmp_path_factory.mktemp("clean") / "out"
    res = run_job(*job_args(job_inputs, out, "--workers", "2"))
    assert res.returncode == 0, res.stderr
    return out


# ---- DenseBody's alignment ---------------------------------------------------------------------
def _densebody_map_3d_to_2d(mesh, joints, gt3d, gt2d):
    """DenseBody's procrustes.map_3d_to_2d as its paper and code describe it, one frame at a
    time (the reference: plain per-frame NumPy, no batching)."""
    mu_j, mu_g = joints.mean(axis=0), gt3d.mean(axis=0)
    x, y = joints - mu_j, gt3d - mu_g
    u, _, vt = np.linalg.svd(y.T @ x)
    rot = vt.T @ u.T
    reg = (x @ rot)[:, :2]
    g2 = gt2d - gt2d.mean(axis=0)
    s = np.sum(reg * g2) / np.sum(reg * reg)
    return (mesh - mu_j) @ rot * s + np.append(gt2d.mean(axis=0), 0.0)


def test_alignment_is_densebodys(small_model, rng):
    verts = small_model.forward(rng.normal(size=(6, 72)) * 0.3, dtype=np.float64).vertices
    joints = small_model.regress(verts, "lsp")
    gt3d = joints @ np.linalg.qr(rng.normal(size=(3, 3)))[0] + rng.normal(size=(6, 1, 3))
    gt3d += rng.normal(size=gt3d.shape) * 0.01
    gt2d = rng.uniform(200, 800, size=(6, 14, 2))
    rot, s, t, c, reflected = align.align_to_image(joints, gt3d, gt2d)
    mine = align.apply_alignment(verts, rot, s, t, c, dtype=np.float64)
    for k in range(6):
        if not reflected[k]:
            ref = _densebody_map_3d_to_2d(verts[k], joints[k], gt3d[k], gt2d[k])
            np.testing.assert_allclose(mine[k], ref, atol=1e-9)


def test_alignment_recovers_a_known_placement(small_model, rng):
    """gt made from the body by a rotation, a scale and an orthographic projection: the aligned
    joints land on gt2d exactly."""
    verts = small_model.forward(rng.normal(size=(4, 72)) * 0.3, dtype=np.float64).vertices
    joints = small_model.regress(verts, "lsp")
    q = np.linalg.qr(rng.normal(size=(4, 3, 3)))[0]
    q *= np.sign(np.linalg.det(q))[:, None, None]          # proper rotations
    turned = (joints - joints.mean(1, keepdims=True)) @ q
    gt3d = turned + rng.normal(size=(4, 1, 3))
    gt2d = 180.0 * turned[:, :, :2] + np.array([500.0, 400.0])
    rot, s, t, c, reflected = align.align_to_image(joints, gt3d, gt2d)
    aligned = align.apply_alignment(joints, rot, s, t, c, dtype=np.float64)
    np.testing.assert_allclose(aligned[:, :, :2], gt2d, atol=1e-6)
    np.testing.assert_allclose(s, 180.0, rtol=1e-9)
    assert not reflected.any()


def test_a_mirrored_gt3d_gives_a_proper_rotation_and_is_flagged(small_model, rng):
    verts = small_model.forward(rng.normal(size=(2, 72)) * 0.3, dtype=np.float64).vertices
    joints = small_model.regress(verts, "lsp")
    gt3d = joints * np.array([-1.0, 1.0, 1.0])               # a mirror image
    rot, s, t, c, reflected = align.align_to_image(joints, gt3d, joints[:, :, :2] * 100)
    assert reflected.all()
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-9)


# ---- annot.h5 ------------------------------------------------------------------------------
def test_annot_conventions(job_inputs):
    data = job_inputs["data"]
    with annot.open_annot(job_inputs["annot"]) as a:
        rows = a.rows(0, 10)
    gt2d = data["gt2d"].reshape(-1, 14, 3)[:10]
    np.testing.assert_allclose(rows["gt2d"][:, :, 0], gt2d[:, :, 0])
    np.testing.assert_allclose(rows["gt2d"][:, :, 1], 1000 - gt2d[:, :, 1])   # height - y
    gt3d = data["gt3d"].reshape(-1, 14, 3)[:10]
    np.testing.assert_allclose(rows["gt3d"], gt3d * [1, -1, -1])
    assert rows["imagename"][0] == data["imagename"][0]
    assert rows["valid"].tolist() == [k not in NAN_ROWS for k in range(10)]


def _bad_annot(tmp_path, job_inputs, change):
    data = {k: (list(v) if k == "imagename" else np.array(v)) for k, v in job_inputs["data"].items()}
    change(data)
    path = tmp_path / "annot.h5"
    if "_raw_names" in data:
        names = data.pop("_raw_names")
        data.pop("imagename", None)
        annot.write_annot(path, data)
        with h5py.File(path, "a") as fh:
            fh.create_dataset("imagename", data=names)
    else:
        annot.write_annot(path, data)
    return path


BAD_ANNOTS = {
    "missing key": (lambda d: d.pop("gt3d"), "missing keys ['gt3d']"),
    "lengths": (lambda d: d.__setitem__("shape", d["shape"][:-1]),
                "key 'shape': expected 300 rows"),
    "gt2d shape": (lambda d: d.__setitem__("gt2d", d["gt2d"][:, :40]),
                   "key 'gt2d': expected shape (N, 42) or (N, 14, 3)"),
    "names": (lambda d: d.__setitem__("_raw_names", np.array([b"\xff\xfe.jpg"] * 300)),
              "key 'imagename': expected UTF-8 names"),
    "duplicate": (lambda d: d["imagename"].__setitem__(9, d["imagename"][3]),
                  "key 'imagename': expected unique names"),
    "strings": (lambda d: d.__setitem__("pose", np.array([["x"] * 72] * 300, dtype="S")),
                "key 'pose': expected numbers"),
}


@pytest.mark.parametrize("case", sorted(BAD_ANNOTS))
def test_bad_annot_exits_2_with_one_line_and_writes_nothing(job_inputs, tmp_path, case):
    change, message = BAD_ANNOTS[case]
    path = _bad_annot(tmp_path, job_inputs, change)
    out = tmp_path / "out"
    args = job_args(job_inputs, out)
    args[args.index("--annot") + 1] = path
    res = run_job(*args)
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0] and message in lines[0], lines
    assert not out.exists()


def test_bad_options_and_files_exit_2(job_inputs, small_body, tmp_path):
    out = tmp_path / "out"
    basic = tmp_path / "basicModel_neutral_lbs_10_207_0_v1.0.0.pkl"
    synthetic.write_basic_model_pkl(small_body, basic)            # no cocoplus regressor
    other = synthetic.make_body(seed=4, resolution=0.3)
    t = uvmap.UVTemplate(other.texcoords, other.faces_vt, other.faces, other.vt_to_v,
                         len(other.v_template))
    t.save(tmp_path / "other.npz")
    cases = [
        (["--smpl", basic], "key 'cocoplus_regressor'"),
        (["--template", tmp_path / "other.npz"], "not the same body"),
        (["--annot", tmp_path / "none.h5"], "no such file"),
        (["--annot", job_inputs["model"]], "not an HDF5 file"),
        (["--encoding", "float", "--format", "png8"], None),
        (["--shard", "3/3"], "--shard"),
    ]
    cases.append((["--size", "128"], "no lookup table for size 128"))   # one rule, bpy or not
    for change, message in cases:
        args = job_args(job_inputs, out)
        for k in range(0, len(change), 2):
            if change[k] in args:
                args[args.index(change[k]) + 1] = change[k + 1]
            else:
                args += change[k:k + 2]
        res = run_job(*args)
        assert res.returncode == 2, (change, res.stderr)
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: "), (change, lines)
        if message:
            assert message in lines[0], (change, lines)
        assert not out.exists(), change


# ---- the job end to end ----------------------------------------------------------------------
def test_job_output_and_loader(job_inputs, clean_run, small_model):
    data = dataset.load_dataset(clean_run)
    kept = [k for k in range(300) if k not in NAN_ROWS]
    assert list(data["imagename"]) == [job_inputs["data"]["imagename"][k] for k in kept]
    np.testing.assert_array_equal(data["pose"], job_inputs["data"]["pose"][kept])
    report = json.load(open(os.path.join(clean_run, "report.json")))
    assert report["kept"] == 298 and [r["row"] for r in report["skipped_rows"]] == list(NAN_ROWS)
    assert all("non-finite" in r["reason"] for r in report["skipped_rows"])
    # every map is the position map of the body aligned by DenseBody's formula (reference)
    t = data["template"]
    mask = t.mask(64)
    for j in (0, 4, 150, 297):
        k = kept[j]
        row = {key: job_inputs["data"][key][k] for key in ("pose", "shape", "gt2d", "gt3d")}
        verts = small_model.forward(row["pose"], row["shape"], dtype=np.float64).vertices[0]
        joints = small_model.regress(verts, "lsp")
        gt2d = row["gt2d"].reshape(14, 3)[:, :2] * [1, -1] + [0, 1000]
        gt3d = row["gt3d"].reshape(14, 3) * [1, -1, -1]
        aligned = _densebody_map_3d_to_2d(verts, joints, gt3d, gt2d)
        want = t.position_map(aligned, 64)
        stored = np.load(os.path.join(clean_run, data["mapname"][j]))
        got = dataset.decode_map(stored, data["map_offset"][j], data["map_scale"][j])
        np.testing.assert_allclose(got[mask], want[mask], atol=2e-3)   # image px (float32)
        assert np.all(stored[~mask] == 0)
        assert stored[mask].min() >= -1e-6 and stored[mask].max() <= 1 + 1e-6
        np.testing.assert_allclose(data["gt2d"][j], gt2d)


def _run_and_kill(args, out, parts_before_kill, extra_delay):
    """Start the job in its own process group; once ``parts_before_kill`` chunks are done (or
    the job ends), wait ``extra_delay`` s and kill the whole group with SIGKILL."""
    env = dict(os.environ, PYTHONPATH=ROOT)
    proc = subprocess.Popen([sys.executable, SCRIPT, *map(str, args)], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.time() + 120
    while proc.poll() is None and time.time() < deadline:
        parts = out / "parts"
        if parts.exists() and sum(n.startswith("chunk-") for n in os.listdir(parts)) \
                >= parts_before_kill:
            break
        time.sleep(0.01)
    time.sleep(extra_delay)
    try:
        os.killpg(proc.pid, signal.SIGKILL)   # the whole group, workers included
    except ProcessLookupError:
        pass
    proc.wait()
    deadline = time.time() + 10
    while time.time() < deadline:   # workers gone too
        if subprocess.run(["pgrep", "-g", str(proc.pid)], capture_output=True).returncode:
            break
        time.sleep(0.1)


def test_kill_9_and_resume_is_byte_identical(job_inputs, small_body, tmp_path):
    """The whole process group killed at random moments of a run, three times; the resumed
    run ends with the bytes of an uninterrupted one (and each kill found work half done)."""
    big = dict(synthetic.make_annot(small_body.model(), 2400, seed=9))
    big["pose"][100, 3] = np.inf
    annot.write_annot(tmp_path / "big.h5", big)
    inputs = dict(job_inputs, annot=tmp_path / "big.h5")
    clean = tmp_path / "clean"
    assert run_job(*job_args(inputs, clean, "--workers", "2", "--mesh")).returncode == 0
    out = tmp_path / "out"
    args = job_args(inputs, out, "--workers", "2", "--mesh")
    rnd = random.Random(7)
    chunks = len(job_options.chunks_of(2400))
    partial = 0
    for k in range(3):   # at random points of the work, each kill further on than the last
        _run_and_kill(args, out, rnd.randint(1 + 10 * k, 10 + 10 * k), rnd.uniform(0, 0.05))
        done = sum(n.startswith("chunk-") for n in os.listdir(out / "parts"))
        partial += not (out / "annot_convert.npy").exists() and 0 < done < chunks
    assert partial >= 2, "the kills came too late to interrupt anything"
    res = run_job(*args)
    assert res.returncode == 0, res.stderr
    assert tree_digest(out) == tree_digest(clean)
    mesh = np.load(out / "mesh.npy", mmap_mode="r")
    data = dataset.load_dataset(out)
    assert mesh.shape == (2399, data["template"].num_vertices, 3)
    np.testing.assert_array_equal(data["mesh"][10], mesh[10])
    assert not any(name.startswith(("mesh-", "joints-")) for name in os.listdir(out / "parts"))
    # a second run of a finished job changes nothing
    assert run_job(*args).returncode == 0
    assert tree_digest(out) == tree_digest(clean)


def test_shards_and_merge_equal_one_run(job_inputs, clean_run, tmp_path):
    out = tmp_path / "out"
    for k in range(3):
        res = run_job(*job_args(job_inputs, out, "--workers", "1", "--shard", f"{k}/3"))
        assert res.returncode == 0, res.stderr
        assert not (out / "annot_convert.npy").exists()
    res = run_job("--merge", out, "--quiet")
    assert res.returncode == 0, res.stderr
    assert tree_digest(out) == tree_digest(clean_run)


def test_merge_before_every_shard_is_done_says_so(job_inputs, tmp_path):
    out = tmp_path / "out"
    assert run_job(*job_args(job_inputs, out, "--shard", "0/2")).returncode == 0
    res = run_job("--merge", out)
    assert res.returncode == 2 and "not done yet" in res.stderr


def test_slurm_array_variables_pick_the_shard(job_inputs, tmp_path):
    out = tmp_path / "out"
    env = dict(os.environ, SLURM_ARRAY_TASK_ID="1", SLURM_ARRAY_TASK_COUNT="2")
    res = run_job(*job_args(job_inputs, out, "--workers", "1"), env=env)
    assert res.returncode == 0, res.stderr
    done = sorted(int(p[6:12]) for p in os.listdir(out / "parts"))
    chunks = job_options.shard_of(job_options.chunks_of(300), 1, 2)
    assert done == [c for c, _, _ in chunks]


def test_a_live_lock_refuses_a_second_run_and_a_stale_one_is_taken(job_inputs, tmp_path):
    import socket
    out = tmp_path / "out"
    out.mkdir()
    from densebody_addon.job.lock import boot_id, pid_namespace
    lock = out / ".lock-0-of-1"
    me = {"host": socket.gethostname(), "boot": boot_id(), "pid_ns": pid_namespace(),
          "token": "t"}
    lock.write_text(json.dumps(dict(me, pid=os.getpid())))
    (out / ".tmp-0-of-1.t").mkdir()
    (out / ".tmp-0-of-1.t" / "1-x.npy").write_bytes(b"the live run's")
    res = run_job(*job_args(job_inputs, out))
    assert res.returncode == 2 and "another run of this shard" in res.stderr
    assert (out / ".tmp-0-of-1.t" / "1-x.npy").exists()    # the refused run touched nothing
    dead = subprocess.Popen(["true"])
    dead.wait()
    lock.write_text(json.dumps(dict(me, pid=dead.pid)))
    res = run_job(*job_args(job_inputs, out))
    assert res.returncode == 0, res.stderr
    assert not lock.exists() and (out / "annot_convert.npy").exists()


def test_another_jobs_folder_is_refused(job_inputs, clean_run, tmp_path):
    import shutil
    out = tmp_path / "out"
    shutil.copytree(clean_run, out)
    res = run_job(*job_args(job_inputs, out, "--align", "none"))
    assert res.returncode == 2 and "holds another job (different align)" in res.stderr


def test_loader_refuses_code_in_the_annotation(tmp_path):
    class Evil:
        def __reduce__(self):
            return (os.system, ("true",))
    np.save(tmp_path / "annot_convert.npy", np.array({"x": Evil()}, dtype=object),
            allow_pickle=True)
    from densebody_addon.core import pickles
    with pytest.raises(pickles.UnsafePickleError, match="refusing to load global"):
        dataset.load_dataset(tmp_path)


def test_a_run_sweeps_only_its_own_shards_temporaries(job_inputs, tmp_path):
    """Temporaries live in the run's own folder (.tmp-K-of-N.<token>): a run holding shard
    0's lock removes shard 0's earlier ones (those runs are gone), never another shard's (it
    may be alive on another node), and never a map whose image name looks like a
    temporary."""
    out = tmp_path / "out"
    data = dict(job_inputs["data"])
    data["imagename"] = list(data["imagename"])
    data["imagename"][3] = ".x.999999.part.jpg"
    annot.write_annot(tmp_path / "a.h5", data)
    inputs = dict(job_inputs, annot=tmp_path / "a.h5")
    (out / ".tmp-0-of-2.dead").mkdir(parents=True)
    (out / ".tmp-1-of-2.live").mkdir()
    stale = out / ".tmp-0-of-2.dead" / "123-x.npy"
    live = out / ".tmp-1-of-2.live" / "456-y.npy"
    stale.write_bytes(b"half")
    live.write_bytes(b"in flight")
    res = run_job(*job_args(inputs, out, "--workers", "1", "--shard", "0/2"))
    assert res.returncode == 0, res.stderr
    assert not stale.exists() and live.exists()
    assert [n for n in os.listdir(out) if n.startswith(".tmp-0-of-2")] == []
    assert (out / "maps" / ".x.999999.part.npy").exists()


@pytest.mark.parametrize("fmt", ["npy", "h5"])
def test_the_maps_do_not_depend_on_the_blas_threads_or_the_workers(job_inputs, tmp_path, fmt):
    """The same job in this process with two BLAS threads, with one, and in two forked
    workers: the same bytes. A product split over two threads rounds differently from one
    over one, so a run resumed with another --workers (or on a node with more cores) wrote
    maps that differ from the first run's in their last bits."""
    digests = {}
    for label, workers, threads in (("in-process, 2 threads", "0", "2"),
                                    ("in-process, 1 thread", "0", "1"),
                                    ("2 workers", "2", "2")):
        out = tmp_path / label.replace(" ", "_").replace(",", "")
        env = dict(os.environ, OPENBLAS_NUM_THREADS=threads, OMP_NUM_THREADS=threads)
        args = job_args(job_inputs, out, "--workers", workers, "--mesh")
        args[args.index("--format") + 1] = fmt
        res = run_job(*args, env=env)
        assert res.returncode == 0, res.stderr
        digests[label] = tree_digest(out)
    first = next(iter(digests.values()))
    for label, digest in digests.items():
        assert digest == first, label


def test_a_late_worker_skips_no_chunk(job_inputs, tmp_path):
    """Workers share the chunks by striding over the shard's whole list: worker 1 of 2 done
    before worker 0 even starts (a slow Blender start), and still every chunk gets done."""
    out = tmp_path / "out"
    assert run_job(*job_args(job_inputs, out)).returncode == 0
    clean = tree_digest(out)
    chunks = job_options.chunks_of(300, None)
    for c, _, _ in chunks:
        os.remove(folder.part_path(str(out), c))
    os.remove(out / "annot_convert.npy")

    def worker(index):
        return subprocess.run([sys.executable, SCRIPT, "--worker", str(out), "--shard", "0/1",
                               "--worker-index", str(index), "--worker-count", "2"],
                              capture_output=True, text=True, timeout=300,
                              env=dict(os.environ, PYTHONPATH=ROOT))

    assert worker(1).returncode == 0
    done = {c for c, _, _ in chunks if os.path.exists(folder.part_path(str(out), c))}
    assert done == {c for c, _, _ in chunks[1::2]}
    assert worker(0).returncode == 0
    missing = [c for c, _, _ in chunks if not os.path.exists(folder.part_path(str(out), c))]
    assert missing == [], missing
    assert run_job(*job_args(job_inputs, out)).returncode == 0
    assert tree_digest(out) == clean


@pytest.mark.parametrize("entry", ["script", "module"])
def test_the_commands_last_words_arrive_and_its_status_is_kept(job_inputs, tmp_path, entry):
    """The entry points end the process without the interpreter's teardown (cli.exit_process):
    what the job said still arrives whole, its lines on a pipe and its events in a file, in
    both entry forms, and the status is the job's own (0 done, 2 bad input)."""
    command = ([sys.executable, SCRIPT] if entry == "script"
               else [sys.executable, "-m", "densebody_addon.job"])
    out, events = tmp_path / "out", tmp_path / "events.jsonl"
    args = [a for a in job_args(job_inputs, out, "--limit", 70) if a != "--quiet"]
    env = dict(os.environ, PYTHONPATH=ROOT)
    done = subprocess.run(command + [str(a) for a in args] + ["--events", str(events)],
                          capture_output=True, text=True, cwd=ROOT, env=env, timeout=300)
    assert done.returncode == 0, done.stderr
    lines = [x for x in done.stderr.splitlines() if x.strip()]
    assert lines[0].startswith(f"{out}: 70 rows"), lines
    kept = json.loads((out / "report.json").read_text())["kept"]
    assert lines[-1].startswith(f"{out / 'annot_convert.npy'}: {kept} frames"), lines
    said = [json.loads(x)["event"] for x in events.read_text().splitlines()]
    assert said[0] == "start" and said[-1] == "finished", said
    bad = subprocess.run(command + [str(a) for a in args] + ["--size", "-3"],
                         capture_output=True, text=True, cwd=ROOT, env=env, timeout=300)
    assert bad.returncode == 2
    assert bad.stderr.startswith("error: ") and len(bad.stderr.strip().splitlines()) == 1
