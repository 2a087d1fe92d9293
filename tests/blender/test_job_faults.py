"""The dataset job where Blender is in the way: Ctrl-C while bpy starts, the Cycles engine
with PNG maps, a failure under `blender -b -P` (its exit status), and Bake Dataset from an
add-on installed the legacy way (the package folder alone) in Debian's Blender 3.4.1."""
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from tests.dataset_helpers import ROOT, SCRIPT, job_args, run_job, tree_digest
from tests.png_reader import read_png

from .conftest import BLENDER, blender_env

needs_blender = pytest.mark.skipif(BLENDER is None, reason="Debian's blender is not installed")


def _png_args(job_inputs, out, *extra):
    args = job_args(job_inputs, out, "--workers", "1", *extra)
    args[args.index("--format") + 1] = "png8"
    return [a for a in args if a != "--quiet"]


def _wait_until_sigint_is_held(pid, timeout=60):
    """Until the process blocks SIGINT (its SigBlk mask in /proc), or has ended."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        try:
            with open(f"/proc/{pid}/status") as fh:
                fields = dict(line.split(":", 1) for line in fh if ":" in line)
        except OSError:
            return
        if int(fields.get("SigBlk", "0").strip(), 16) & (1 << (signal.SIGINT - 1)):
            return
        time.sleep(0.002)


def test_ctrl_c_at_any_early_moment_stops_the_job_cleanly(job_inputs, tmp_path):
    """SIGINT to the whole process group (a terminal's Ctrl-C) at moments through the first
    seconds of a png job (imports, bpy's start-up in the worker, the first maps): each run
    ends with status 130 and one line, never a crash or a run to the end; running the same
    command again then ends with the bytes of an uninterrupted run."""
    from densebody_addon.core import annot
    from tests.core.test_job_hostile import _tiled
    annot.write_annot(tmp_path / "big.h5", _tiled(job_inputs, 6000))
    job_inputs = dict(job_inputs, annot=tmp_path / "big.h5")
    clean = tmp_path / "clean"
    assert run_job(*_png_args(job_inputs, clean)).returncode == 0
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=ROOT)
    # from the script's first line on: fixed delays, then the moments its first map and its
    # first chunk's record appear (whatever the machine's speed)
    for delay in (0.0, 0.2, 0.6, "maps/**/*.png", "parts/*.npy"):
        proc = subprocess.Popen([sys.executable, SCRIPT, *map(str, _png_args(job_inputs, out))],
                                stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True,
                                cwd=ROOT, env=env, start_new_session=True)
        _wait_until_sigint_is_held(proc.pid)   # the script's first line ran (Python's start-up
        if isinstance(delay, float):           # before it is out of any script's reach)
            time.sleep(delay)
        else:
            before = set(out.glob(delay))
            while proc.poll() is None and not set(out.glob(delay)) - before:
                time.sleep(0.002)
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == 130, (delay, proc.returncode, err[-2000:])
        assert err.strip().splitlines()[-1].startswith("interrupted"), (delay, err[-2000:])
        assert "Traceback" not in err, (delay, err[-2000:])
    res = run_job(*_png_args(job_inputs, out))
    assert res.returncode == 0, res.stderr
    assert tree_digest(out) == tree_digest(clean)


def test_cycles_engine_writes_png8_maps(job_inputs, tmp_path):
    """--engine blender with png8 (Cycles' bake between two map writes) writes every map and
    they agree with the lookup's to a few 8-bit levels."""
    outs = {}
    for engine in ("lookup", "blender"):
        out = tmp_path / engine
        res = run_job(*_png_args(job_inputs, out, "--limit", "3", "--engine", engine))
        assert res.returncode == 0, res.stderr
        outs[engine] = out
    names = sorted(p.name for p in (outs["lookup"] / "maps").iterdir())
    assert len(names) == 3
    for name in names:
        a = read_png(outs["lookup"] / "maps" / name)[0].astype(int)
        b = read_png(outs["blender"] / "maps" / name)[0].astype(int)
        assert np.median(np.abs(a - b)) <= 1 and np.percentile(np.abs(a - b), 99) <= 8


@needs_blender
def test_a_failure_under_debian_blender_exits_non_zero(job_inputs, tmp_path):
    """A failure no check foresees (OUT/parts is a file) inside `blender -b -P`: Blender
    would exit 0 after a Python exception; the job exits 1 with its one line."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "parts").write_text("not a folder")
    cmd = [BLENDER, "-b", "--factory-startup", "-noaudio", "-P", SCRIPT, "--",
           *map(str, job_args(job_inputs, out, "--workers", "0"))]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300,
                         env=blender_env())
    assert res.returncode == 1, res.stdout[-2000:] + res.stderr[-2000:]
    assert res.stderr.strip().splitlines()[-1].startswith(f"error: {out / 'parts'}: File exists")


@needs_blender
def test_densebody_maps_through_blenders_png_writer_in_debian_blender(job_inputs, tmp_path):
    """--layout densebody under Debian's Blender (no fpng: Blender's own PNG save): its maps
    are PNG named after their .jpg frames, and each is judged whole by its bytes, kept, and
    decodes to the map the fpng writer makes of the same row."""
    out = tmp_path / "out"
    args = [a for a in job_args(job_inputs, out, "--workers", "0", "--limit", 40,
                                "--layout", "densebody")]
    args[args.index("--format") + 1] = "png8"
    cmd = [BLENDER, "-b", "--factory-startup", "-noaudio", "--python-exit-code", "1", "-P",
           SCRIPT, "--", *map(str, args)]
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300,
                         env=blender_env())
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    maps = sorted((out / "human36m_UV_map_smpl_fbx").rglob("*.*"))
    assert len(maps) >= 30 and all(m.read_bytes()[:4] == b"\x89PNG" for m in maps)
    fast = tmp_path / "fast"
    fast_args = [str(a) for a in args]
    fast_args[fast_args.index("--out") + 1] = str(fast)
    if run_job(*fast_args).returncode == 0:          # where fpng is installed
        for m in maps[:5]:
            other = fast / m.relative_to(out)
            assert np.array_equal(read_png(str(m))[0], read_png(str(other))[0]), m


LEGACY = """
import sys, bpy, addon_utils
annot, model, template, out = sys.argv[sys.argv.index("--") + 1:]
addon_utils.enable("densebody_addon", default_set=True)
s = bpy.context.scene.densebody
s.annot_path, s.model_path, s.template_path, s.map_size = annot, model, template, 64
result = bpy.ops.densebody.bake_dataset(out_dir=out, size=64, format="npy", workers=1, limit=40)
print("RESULT", result, s.job_status)
"""


@needs_blender
def test_bake_dataset_from_a_legacy_install_in_debian_blender(job_inputs, tmp_path):
    """Blender 3.4.1 with the add-on copied into scripts/addons (no blender_scripts beside
    it): Bake Dataset runs the job, from the entry point inside the package."""
    addons = tmp_path / "scripts" / "addons"
    shutil.copytree(os.path.join(ROOT, "densebody_addon"), addons / "densebody_addon",
                    ignore=shutil.ignore_patterns("__pycache__"))
    script = tmp_path / "legacy.py"
    script.write_text(LEGACY)
    out = tmp_path / "out"
    env = dict(blender_env(), BLENDER_USER_SCRIPTS=str(tmp_path / "scripts"))
    res = subprocess.run([BLENDER, "-b", "--factory-startup", "-noaudio", "-P", str(script),
                          "--", str(job_inputs["annot"]), str(job_inputs["model"]),
                          str(job_inputs["template"]), str(out)],
                         capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path)
    assert "RESULT {'FINISHED'} done: 39 frames, 1 rows skipped" in res.stdout, \
        res.stdout[-3000:] + res.stderr[-3000:]
    assert (out / "annot_convert.npy").is_file()


@pytest.mark.parametrize("fmt", ["png16", "exr"])
def test_a_full_disk_under_blenders_image_save_ends_in_one_line_and_resumes(
        job_inputs, tmp_path, capsys, fmt):
    """Blender's image save on a full disk raises nothing and leaves a truncated file (or a
    RuntimeError without the errno): blender/images.blender_save checks the file whole, so
    the job stops in one line naming the map, exit 1, and the resumed job is the clean one."""
    from tests.core.test_full_disk import full_disk_then_resume
    from tests.dataset_helpers import run_main

    def run(args):
        return run_main(capsys, *args)

    def args_of(out):
        args = [str(a) for a in job_args(job_inputs, out, "--workers", "0", "--limit", 200)]
        args[args.index("--format") + 1] = fmt
        return args
    code, lines, again, digest, clean = full_disk_then_resume(tmp_path, args_of, run)
    assert code == 1 and len(lines) == 1, lines
    assert "No space left on device" in lines[0] and f".{fmt[:3]}" in lines[0], lines
    assert again == 0 and digest == clean


@pytest.mark.parametrize("fmt, ext", [("png8", ".png"), ("png16", ".png"), ("exr", ".exr")])
def test_an_image_file_is_whole_only_to_its_last_byte(tmp_path, fmt, ext):
    """images._written_whole on the files Blender's writers make: each is whole, and every
    cut of it (empty, one byte, inside the header, half, all but the last byte) is not."""
    from densebody_addon.blender import images
    rng = np.random.default_rng(3)
    writer = images.MapWriter(32, fmt, tmp_dir=tmp_path)
    path = str(tmp_path / f"map{ext}")
    writer.write(path, rng.random((32 * 32, 4)).astype(np.float32))
    writer.close()
    data = open(path, "rb").read()
    assert images._written_whole(path)
    for cut in (0, 1, 20, len(data) // 2, len(data) - 1):
        short = tmp_path / f"cut{cut}{ext}"
        short.write_bytes(data[:cut])
        assert not images._written_whole(str(short)), cut
    named_jpg = str(tmp_path / "densebody_map.jpg")     # DenseBody's maps: PNG named .jpg
    writer = images.MapWriter(32, fmt, tmp_dir=tmp_path)
    writer.write(named_jpg, rng.random((32 * 32, 4)).astype(np.float32))
    writer.close()
    assert images._written_whole(named_jpg)
    (tmp_path / "cut_named.jpg").write_bytes(open(named_jpg, "rb").read()[:-3])
    assert not images._written_whole(str(tmp_path / "cut_named.jpg"))
    (tmp_path / "text.png").write_bytes(b"not an image at all, but long enough")
    assert not images._written_whole(str(tmp_path / "text.png"))
    jpg = tmp_path / "frame.jpg"
    import bpy
    img = bpy.data.images.new("whole_check", 16, 16)
    img.filepath_raw, img.file_format = str(jpg), "JPEG"
    img.save()
    bpy.data.images.remove(img)
    assert images._written_whole(str(jpg))
    (tmp_path / "cut.jpg").write_bytes(jpg.read_bytes()[:-1])
    assert not images._written_whole(str(tmp_path / "cut.jpg"))


@pytest.mark.parametrize("ext", [".bmp", ".tif", ""])
def test_crops_of_frames_of_any_name_are_written(tmp_path, ext):
    """crop_frame saves PNG for every frame name that is not .jpg/.jpeg: the check that the
    file is whole goes by its bytes, so a .bmp, .tif or extensionless crop is kept."""
    import bpy
    from densebody_addon.blender import images
    src = tmp_path / "frame.png"
    img = bpy.data.images.new("crop_source", 40, 30)
    img.filepath_raw, img.file_format = str(src), "PNG"
    img.save()
    bpy.data.images.remove(img)
    dst = tmp_path / f"crop{ext}"
    images.crop_frame(str(src), str(dst), 2, 3, 20, 16, tmp_dir=str(tmp_path))
    assert dst.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and images._written_whole(str(dst))
