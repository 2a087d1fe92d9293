"""The dataset job's fast formats without Blender: 8-bit PNG through fpng, ``--format h5``
(OUT/maps.h5 over per-chunk parts) and its reader (core.map_store), workers forked from the
job (issue 19)."""
import os
import pickle
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

h5py = pytest.importorskip("h5py")

from densebody_addon.core import dataset  # noqa: E402
from densebody_addon.core.map_store import MapStore, MapStoreError  # noqa: E402
from tests.dataset_helpers import (NAN_ROWS, ROOT, SCRIPT, job_args, run_job,  # noqa: E402
                                   tree_digest)
from tests.png_reader import read_png  # noqa: E402

needs_fpng = pytest.mark.skipif(
    __import__("densebody_addon.job.png", fromlist=["x"]).fpng_encoder() is None,
    reason="fpng is not installed")


def _args(inputs, out, fmt, *extra):
    args = job_args(inputs, out, *extra)
    args[args.index("--format") + 1] = fmt
    return args


def run_without_fpng(tmp_path, *args):
    """The job with a package ``fpng`` first on the path whose import fails, as where fpng is
    not installed."""
    shadow = tmp_path / "shadow" / "fpng"
    shadow.mkdir(parents=True, exist_ok=True)
    (shadow / "__init__.py").write_text("raise ImportError('fpng: simulated missing')\n")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(shadow.parent), ROOT]))
    return subprocess.run([sys.executable, SCRIPT, *map(str, args)], capture_output=True,
                          text=True, cwd=ROOT, timeout=300, env=env)


@pytest.fixture(scope="module")
def h5_run(job_inputs, tmp_path_factory):
    out = tmp_path_factory.mktemp("h5") / "out"
    res = run_job(*_args(job_inputs, out, "h5", "--workers", "2"))
    assert res.returncode == 0, res.stderr[-3000:]
    return out


@needs_fpng
def test_h5_maps_are_the_png8_pixels_and_the_reader_reads_them(job_inputs, h5_run, tmp_path):
    """maps.h5 holds the maps the png8 job (fpng) writes, pixel for pixel, in annotation
    order, with their decode parameters; the reader reads every one by index."""
    png = tmp_path / "png"
    res = run_job(*_args(job_inputs, png, "png8", "--workers", "1", "--limit", "130"))
    assert res.returncode == 0, res.stderr[-3000:]
    ann, ann_png = dataset.load_dataset(h5_run), dataset.load_dataset(png)
    assert ann["producer"]["options"]["encoder"].startswith("h5py ")
    assert ann_png["producer"]["options"]["encoder"].startswith("fpng ")
    store = MapStore(h5_run)
    assert len(store) == len(ann["imagename"]) == 300 - len(NAN_ROWS)
    assert list(ann["mapname"][:2]) == ["maps.h5"] * 2
    np.testing.assert_array_equal(ann["map_index"], np.arange(len(store)))
    np.testing.assert_array_equal(store.mask, ann["template"].mask(64))
    for k in range(len(ann_png["imagename"])):
        pixels, depth = read_png(png / ann_png["mapname"][k])
        item = store[k]
        assert depth == 8 and item["imagename"] == ann_png["imagename"][k]
        np.testing.assert_array_equal(item["map"], pixels)
        np.testing.assert_array_equal(item["offset"], ann["map_offset"][k])
        np.testing.assert_array_equal(item["scale"], ann["map_scale"][k])
    # through the virtual dataset (plain h5py) the same maps
    with h5py.File(h5_run / "maps.h5", "r") as fh:
        for k in (0, 63, 64, len(store) - 1):
            np.testing.assert_array_equal(fh["maps"][k], store[k]["map"])


def test_h5_decoded_maps_equal_the_npy_job_within_a_level(job_inputs, h5_run, tmp_path):
    npy = tmp_path / "npy"
    assert run_job(*_args(job_inputs, npy, "npy", "--workers", "0", "--limit", "70")
                   ).returncode == 0
    ann = dataset.load_dataset(npy)
    store = MapStore(h5_run)
    mask = store.mask
    for k in (0, 1, len(ann["imagename"]) - 1):
        want = dataset.decode_map(np.load(npy / ann["mapname"][k]), ann["map_offset"][k],
                                  ann["map_scale"][k])
        got = store.decoded(k)
        step = store.scale[k] / 255
        assert np.all(np.abs(got - want)[mask] <= step * 0.5 + 1e-3)
        assert np.all(got[~mask] == 0)


def test_the_reader_is_a_dataset_for_forked_and_spawned_workers(h5_run):
    """Random access in any order, pickled (a spawned DataLoader worker) and after a fork,
    each process with its own handle."""
    store = MapStore(h5_run)
    order = np.random.default_rng(0).permutation(len(store))[:40]
    first = {int(k): store[k]["map"].copy() for k in order}
    again = pickle.loads(pickle.dumps(store))  # safe: bytes made by this test
    for k in order[::-1]:
        np.testing.assert_array_equal(again[k]["map"], first[int(k)])
    read_end, write_end = os.pipe()
    pid = os.fork()
    if pid == 0:
        ok = all(np.array_equal(store[k]["map"], first[int(k)]) for k in order)
        os.write(write_end, b"1" if ok else b"0")
        os._exit(0)
    os.close(write_end)
    assert os.read(read_end, 1) == b"1"
    os.waitpid(pid, 0)
    assert store[-1]["index"] == len(store) - 1
    with pytest.raises(IndexError):
        store[len(store)]
    with pytest.raises(MapStoreError, match="no such file"):
        MapStore(h5_run / "parts")


def test_h5_shards_merge_and_kill_9_resume_give_the_bytes_of_one_run(job_inputs, h5_run,
                                                                    tmp_path):
    """Shards then --merge, and a run killed (-9, the whole group) then run again, end with
    the files of one uninterrupted run, maps.h5 and its parts included."""
    clean = tree_digest(h5_run)
    assert "maps.h5" in clean and "parts/maps-000004.h5" in clean
    sharded = tmp_path / "sharded"
    for k in range(2):
        assert run_job(*_args(job_inputs, sharded, "h5", "--workers", "1",
                              "--shard", f"{k}/2")).returncode == 0
    assert run_job("--merge", sharded, "--quiet").returncode == 0
    assert tree_digest(sharded) == clean
    out = tmp_path / "killed"
    env = dict(os.environ, PYTHONPATH=ROOT)
    proc = subprocess.Popen([sys.executable, SCRIPT, *map(str, _args(job_inputs, out, "h5",
                                                                     "--workers", "2"))],
                            cwd=ROOT, env=env, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    while time.time() < deadline and not (out / "parts" / "maps-000001.h5").exists():
        time.sleep(0.01)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (out / "annot_convert.npy").exists()
    assert run_job(*_args(job_inputs, out, "h5", "--workers", "2")).returncode == 0
    assert tree_digest(out) == clean


@needs_fpng
def test_png8_through_fpng_needs_no_blender_and_resumes_to_the_same_bytes(job_inputs, tmp_path):
    """The png8 job where only fpng writes PNG (this environment may have no bpy at all):
    the maps are the quantised maps, the bytes the same across runs and across a resume."""
    a, b = tmp_path / "a", tmp_path / "b"
    args = _args(job_inputs, a, "png8", "--workers", "2", "--limit", "200")
    assert run_job(*args).returncode == 0
    ann = dataset.load_dataset(a)
    assert ann["producer"]["options"]["encoder"].startswith("fpng ")
    assert run_job(*_args(job_inputs, b, "png8", "--workers", "1", "--limit", "200")
                   ).returncode == 0
    assert tree_digest(a) == tree_digest(b)
    # a run that stopped after chunk 1's maps, before its part record: run again
    chunk1 = set(job_inputs["data"]["imagename"][64:128])
    for name, mapname in zip(ann["imagename"], ann["mapname"]):
        if name in chunk1:
            os.remove(b / mapname)
    os.remove(b / "parts" / "chunk-000001.npy")
    os.remove(b / "annot_convert.npy")
    assert run_job(*_args(job_inputs, b, "png8", "--workers", "2", "--limit", "200")
                   ).returncode == 0
    assert tree_digest(a) == tree_digest(b)
    for k in (0, 5, 100):
        pixels, depth = read_png(a / ann["mapname"][k])
        assert depth == 8 and pixels.shape == (64, 64, 3)
        assert np.all(pixels[~ann["template"].mask(64)] == 0)


@needs_fpng
def test_a_job_is_written_by_one_encoder(job_inputs, tmp_path):
    """Where fpng cannot be imported, png8 falls back to Blender's writer (without Blender:
    refused, one line); a folder fpng began is never finished by another encoder."""
    out = tmp_path / "out"
    assert run_job(*_args(job_inputs, out, "png8", "--workers", "1", "--limit", "64")
                   ).returncode == 0
    res = run_without_fpng(tmp_path, *_args(job_inputs, out, "png8", "--workers", "1",
                                            "--limit", "64"))
    assert res.returncode == 2, res.stderr[-2000:]
    (line,) = [l for l in res.stderr.splitlines() if l.startswith("error:")]
    try:
        import bpy  # noqa: F401
        assert "written by fpng" in line and "blender" in line, line
    except ImportError:
        assert "needs Blender" in line and "fpng" in line, line


def test_h5_options_are_checked(job_inputs, tmp_path):
    for extra, said in ((["--format", "npy", "--h5-dtype", "uint8"], "--h5-dtype is"),
                        (["--format", "h5", "--encoding", "float", "--h5-dtype", "uint8"],
                         "holds levels")):
        res = run_job(*job_args(job_inputs, tmp_path / "out", *extra))
        assert res.returncode == 2 and said in res.stderr, res.stderr[-2000:]
        assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("dtype", ["uint16", "float16"])
def test_h5_dtypes(job_inputs, h5_run, tmp_path, dtype):
    out = tmp_path / "out"
    extra = ["--encoding", "float"] if dtype == "float16" else []
    assert run_job(*_args(job_inputs, out, "h5", "--workers", "0", "--limit", "64",
                          "--h5-dtype", dtype, *extra)).returncode == 0
    store, base = MapStore(out), MapStore(h5_run)
    assert store.dtype == np.dtype(dtype)
    k = 3
    if dtype == "uint16":   # the same encoded map, 257 levels for each 8-bit one
        a = store[k]["map"].astype(float) / 65535
        b = base[k]["map"].astype(float) / 255
        assert np.abs(a - b).max() <= 0.5 / 255 + 1e-6
    else:                   # float: the map itself (image pixels), float16's precision
        ref = base.decoded(k)
        got = store.decoded(k)
        m = store.mask
        assert np.abs(got - ref)[m].max() <= 0.5 * base.scale[k].max() / 255 + 1.0


def test_a_job_json_without_the_new_options_resumes(job_inputs, tmp_path):
    """A folder whose job.json predates `encoder` and `h5_dtype` (their defaults: None) goes
    on (npy: no encoder), and ends with the bytes of a run of this version."""
    import json
    clean, out = tmp_path / "clean", tmp_path / "out"
    args = lambda o: _args(job_inputs, o, "npy", "--workers", "0", "--limit", "128")  # noqa: E731
    assert run_job(*args(clean)).returncode == 0
    assert run_job(*args(out)).returncode == 0
    os.remove(out / "annot_convert.npy")
    os.remove(out / "parts" / "chunk-000001.npy")
    job = json.loads((out / "job.json").read_text())
    for key in ("encoder", "h5_dtype"):
        del job["job"][key]
    (out / "job.json").write_text(json.dumps(job))
    res = run_job(*args(out))
    assert res.returncode == 0, res.stderr[-2000:]
    assert tree_digest(out) == tree_digest(clean)


def _edited_store(h5_run, tmp_path, edit):
    """A copy of the h5 run's OUT whose maps.h5 ``edit(fh)`` changed (h5py, mode a)."""
    import shutil
    out = tmp_path / "store"
    shutil.copytree(h5_run, out)
    with h5py.File(out / "maps.h5", "a") as fh:
        edit(fh)
    return out


def _replace(key, value):
    def edit(fh):
        if key in fh:
            del fh[key]
        fh[key] = value
    return edit


def _swap_parts(fh):
    files = fh["part_file"][()].copy()
    files[[0, 1]] = files[[1, 0]]
    del fh["part_file"]
    fh["part_file"] = files


HOSTILE_STORES = {
    "part_start cut short": (_replace("part_start", np.array([0])), "part_start"),
    "part_start scalar": (_replace("part_start", np.int64(0)), "part_start"),
    "part_file one entry": (lambda fh: _replace("part_file", fh["part_file"][:1])(fh),
                            "part_start"),
    "parts listed out of order": (_swap_parts, "part_file"),
    "map_offset scalar": (_replace("map_offset", 0.5), "map_offset"),
    "map_scale NaN": (lambda fh: _replace("map_scale", np.where(
        np.arange(len(fh["map_scale"]))[:, None] == 3, np.nan, fh["map_scale"][()]))(fh),
        "map_scale"),
    "imagename floats": (lambda fh: _replace("imagename", np.zeros(len(fh["imagename"])))(fh),
                         "imagename"),
    "image of 3 rows": (_replace("image", np.array([b"a", b"b", b"c"])), "image"),
    "levels an array": (lambda fh: fh.attrs.__setitem__("levels", np.arange(3.0)), "levels"),
    "levels NaN": (lambda fh: fh.attrs.__setitem__("levels", np.nan), "levels"),
    "levels of uint16 on uint8 maps": (lambda fh: fh.attrs.__setitem__("levels", 65535.0),
                                       "levels"),
    "mask empty": (lambda fh: _replace("mask", np.zeros(fh["mask"].shape, np.uint8))(fh),
                   "mask"),
    "a part file gone, no part index": (lambda fh: _drop_index_and_a_part(fh), "maps"),
    "maps 12000 px a side": (lambda fh: _huge_maps(fh), "maps"),
}


def _drop_index_and_a_part(fh):
    first = fh["part_file"][0].decode()
    del fh["part_start"], fh["part_file"]
    os.remove(os.path.join(os.path.dirname(fh.filename), first))


def _huge_maps(fh):
    """Self-consistent shapes of 12,000 px a side, never written (8 kB of file)."""
    n = len(fh["row"])
    del fh["maps"], fh["mask"], fh["part_start"], fh["part_file"]
    fh.create_dataset("maps", (n, 12000, 12000, 3), "u1", chunks=(1, 100, 100, 3))
    fh.create_dataset("mask", (12000, 12000), "u1", chunks=(100, 100))


@pytest.mark.parametrize("case", sorted(HOSTILE_STORES))
def test_a_hostile_maps_h5_is_one_store_error(h5_run, tmp_path, case):
    """A maps.h5 edited by hand or damaged: one MapStoreError naming the file and the key,
    at open; these raised IndexError, TypeError or AttributeError from inside, or (parts
    listed out of order, levels NaN) read other maps, or NaN maps, without a word."""
    edit, key = HOSTILE_STORES[case]
    out = _edited_store(h5_run, tmp_path, edit)
    with pytest.raises(MapStoreError) as err:
        MapStore(out)
    said = str(err.value)
    assert said.startswith(str(out / "maps.h5")) and "\n" not in said, said
    assert f"'{key}'" in said, said


def test_the_store_reads_each_map_as_its_virtual_dataset_has_it(h5_run):
    """The fast read (a part file at an offset) and h5py's read of the virtual dataset give
    the same map for every index."""
    store = MapStore(h5_run)
    with h5py.File(h5_run / "maps.h5") as fh:
        for k in range(0, len(store), 7):
            assert np.array_equal(store.stored(k), fh["maps"][k]), k
    store.close()
