"""What the dataset job's tests share: running the script, its arguments, OUT's digest."""
import contextlib
import hashlib
import os
import shutil
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(ROOT, "blender_scripts", "bake_dataset.py")
NAN_ROWS = (5, 77)


def run_job(*args, timeout=300, env=None):
    env = dict(os.environ if env is None else env, PYTHONPATH=ROOT)
    return subprocess.run([sys.executable, SCRIPT, *map(str, args)], capture_output=True,
                          text=True, cwd=ROOT, timeout=timeout, env=env)


def run_main(capsys, *args):
    """The job's command line in this process: (exit status, stderr lines)."""
    from densebody_addon.job import cli
    capsys.readouterr()
    code = cli.main(["bake_dataset.py", *map(str, args)])
    return code, capsys.readouterr().err.strip().splitlines()


def job_args(inputs, out, *extra):
    return ["--annot", inputs["annot"], "--smpl", inputs["model"], "--template",
            inputs["template"], "--out", out, "--format", "npy", "--size", "64", "--quiet",
            *extra]


def annot_at(folder, data, name="annot.h5"):
    """``data`` written as annot.h5 (``name``) in ``folder``; its path."""
    from densebody_addon.core import annot
    path = folder / name
    annot.write_annot(path, data)
    return path


def in_process_args(inputs, annot_path, out, *extra):
    """:func:`job_args` with another annot.h5, the frames in this process (--workers 0)."""
    args = job_args(inputs, out, "--workers", "0", *extra)
    args[args.index("--annot") + 1] = annot_path
    return args


def tree_digest(out):
    """sha256 of every file in OUT but the logs, by relative path."""
    digests = {}
    for root, _, files in os.walk(out):
        for name in files:
            if name.endswith(".log"):
                continue
            path = os.path.join(root, name)
            with open(path, "rb") as fh:
                digests[os.path.relpath(path, out)] = hashlib.sha256(fh.read()).hexdigest()
    return digests




@contextlib.contextmanager
def small_disk(folder, kilobytes: int):
    """A tmpfs of ``kilobytes`` mounted on ``folder`` (made) for a test of a disk that fills;
    yields ``grow(kilobytes)``, which remounts it larger (the user freeing space). Skips the
    test where this process may not mount (not root, or a container that refuses)."""
    import pytest
    os.makedirs(folder, exist_ok=True)
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={int(kilobytes)}k",
                              "tmpfs", str(folder)], capture_output=True, text=True)
    if mounted.returncode:
        pytest.skip(f"cannot mount a small tmpfs here ({mounted.stderr.strip()})")

    def grow(size):
        subprocess.run(["mount", "-o", f"remount,size={int(size)}k", str(folder)], check=True)
    try:
        yield grow
    finally:
        subprocess.run(["umount", "-l", str(folder)], capture_output=True)


@contextlib.contextmanager
def case_insensitive_disk(folder):
    """A case-insensitive file system (tests/casefold_fs.py, FUSE) mounted on ``folder``
    (made), over a backing folder beside it. Skips the test where FUSE cannot mount here
    (no fusepy or libfuse, no /dev/fuse, a container that refuses)."""
    import pytest
    try:
        import fuse  # noqa: F401
    except (ImportError, OSError, EnvironmentError) as exc:
        pytest.skip(f"no FUSE for Python here ({exc})")
    if not os.path.exists("/dev/fuse") or shutil.which("fusermount") is None:
        pytest.skip("no /dev/fuse or fusermount here")
    folder = os.fspath(folder)
    backing = folder + ".backing"
    os.makedirs(folder, exist_ok=True)
    os.makedirs(backing, exist_ok=True)
    proc = subprocess.Popen([sys.executable, os.path.join(ROOT, "tests", "casefold_fs.py"),
                             backing, folder], stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 20
    while not os.path.ismount(folder):
        if proc.poll() is not None or time.time() > deadline:
            proc.kill()
            pytest.skip(f"FUSE did not mount here ({proc.stderr.read().strip()[-300:]})")
        time.sleep(0.02)
    try:
        yield folder
    finally:
        subprocess.run(["fusermount", "-u", "-z", folder], capture_output=True)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


def folder_kilobytes(out) -> int:
    """The bytes of every file in ``out``, in kB (rounded up)."""
    total = sum(os.path.getsize(os.path.join(root, f)) for root, _, files in os.walk(out)
                for f in files)
    return -(-total // 1024)
