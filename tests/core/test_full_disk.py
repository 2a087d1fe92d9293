"""A disk that really fills (a small tmpfs under OUT, where this machine lets the tests mount
one): the job stops with one line naming a file and "No space left on device", exit 1, leaves
no half-written file in place, and once space is freed the same command ends with the bytes
of a run that never met a full disk. The formats written without Blender; PNG 16-bit and
OpenEXR (Blender's image save) are in tests/blender/test_job_faults.py."""
import pytest

from tests.dataset_helpers import (folder_kilobytes, job_args, run_job, run_main, small_disk,
                                   tree_digest)

pytest.importorskip("h5py")


def _args(job_inputs, out, fmt, *extra):
    args = job_args(job_inputs, out, "--limit", 200, *extra)
    args[args.index("--format") + 1] = fmt
    return [str(a) for a in args]


def _run_command(args):
    done = run_job(*args)
    return done.returncode, done.stderr.strip().splitlines()


def full_disk_then_resume(tmp_path, args_of, run, fraction=0.5):
    """The job run on a disk holding ``fraction`` of its output, then again after the disk
    grew: (first status, its lines, second status, OUT's digest, the clean run's digest)."""
    clean = tmp_path / "clean"
    assert run(args_of(clean))[0] == 0
    disk = tmp_path / "disk"
    with small_disk(disk, max(64, int(folder_kilobytes(clean) * fraction))) as grow:
        out = disk / "out"
        code, lines = run(args_of(out))
        grow(folder_kilobytes(clean) * 4 + 4096)
        again, _ = run(args_of(out))
        return code, lines, again, tree_digest(out), tree_digest(clean)


@pytest.mark.parametrize("fmt", ["npy", "png8", "h5"])
def test_a_full_disk_ends_in_one_line_and_the_resumed_job_is_the_clean_one(
        job_inputs, tmp_path, capsys, fmt):
    if fmt == "png8":
        pytest.importorskip("fpng")
    code, lines, again, digest, clean = full_disk_then_resume(
        tmp_path, lambda out: _args(job_inputs, out, fmt, "--workers", "0"),
        lambda args: run_main(capsys, *args))
    assert code == 1, lines
    assert len(lines) == 1 and "No space left on device" in lines[0], lines
    assert "Traceback" not in lines[0]
    assert again == 0 and digest == clean


def test_a_full_disk_under_the_workers_ends_in_one_line_and_resumes(job_inputs, tmp_path):
    """The same with the default forked workers, as a user runs the command."""
    pytest.importorskip("fpng")
    code, lines, again, digest, clean = full_disk_then_resume(
        tmp_path, lambda out: [a for a in _args(job_inputs, out, "png8") if a != "--quiet"],
        _run_command)
    errors = [x for x in lines if x.startswith("error:")]
    assert code == 1 and len(errors) == 1, lines
    assert "No space left on device" in errors[0] and "Traceback" not in "\n".join(lines)
    assert errors[0].count("what is done is kept") == 1, errors[0]
    assert again == 0 and digest == clean
