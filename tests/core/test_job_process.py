"""The dataset job as the add-on runs it: a child process group, progress from its own log
lines, cancel (kill of the group) and resume."""
import os
import sys
import time

import pytest

from densebody_addon.core import job_process
from tests.dataset_helpers import NAN_ROWS, ROOT, job_args, run_job, tree_digest

pytest.importorskip("h5py")


def test_progress_lines_are_read():
    p = job_process.JobProgress()
    p.read("/out: rows 0..300 (shard 1/1): 300 rows, 64 done before, 236 to do; 64x64 npy\n")
    assert (p.done, p.total) == (64, 300) and p.status() == "64/300 rows"
    p.read("  192/300 rows, 96 rows/s, ETA 1 s\n")
    assert (p.done, p.rate, p.eta) == (192, 96.0, 1.0)
    assert p.status() == "192/300 rows, 96 rows/s, ETA 1 s" and p.fraction == 0.64
    p.read("/out/annot_convert.npy: 298 frames, 2 rows skipped (report.json)\n")
    assert p.frames == 298 and p.done == 300 and p.status().startswith("done: 298 frames")


def _args(job_inputs, out):
    return [a for a in job_args(job_inputs, out) if a != "--quiet"] + ["--workers", "1"]


def _env():
    return dict(os.environ, PYTHONPATH=ROOT)


def _wait(job, timeout=300):
    end = time.monotonic() + timeout
    while job.poll() is None:
        assert time.monotonic() < end, job.progress.lines
        time.sleep(0.05)
    return job.proc.returncode


def test_job_runs_to_the_end_with_its_result(job_inputs, tmp_path):
    out = tmp_path / "out"
    cmd = job_process.job_command(_args(job_inputs, out))
    assert cmd[:2] == [sys.executable, job_process.job_script()]
    job = job_process.JobProcess(cmd, env=_env())
    assert _wait(job) == 0, job.progress.lines
    assert job.progress.total == 300 and job.progress.frames == 300 - len(NAN_ROWS)
    assert job.progress.fraction == 1.0
    assert (out / "annot_convert.npy").is_file()


def test_cancelled_job_resumes_to_the_same_bytes(job_inputs, tmp_path):
    clean = tmp_path / "clean"
    assert run_job(*job_args(job_inputs, clean)).returncode == 0
    out = tmp_path / "out"
    job = job_process.JobProcess(job_process.job_command(_args(job_inputs, out)), env=_env())
    while job.poll() is None and not job.progress.total:
        time.sleep(0.01)                          # the job has checked its inputs, started
    job.cancel()
    assert job.proc.returncode != 0, "the job finished before it could be cancelled"
    assert not (out / "annot_convert.npy").exists()
    again = job_process.JobProcess(job_process.job_command(_args(job_inputs, out)), env=_env())
    assert _wait(again) == 0, again.progress.lines
    assert tree_digest(out) == tree_digest(clean)


def test_bad_input_ends_with_the_jobs_message(job_inputs, tmp_path):
    args = _args(job_inputs, tmp_path / "out")
    args[args.index("--annot") + 1] = str(tmp_path / "missing.h5")
    job = job_process.JobProcess(job_process.job_command(args), env=_env())
    assert _wait(job) == 2
    assert "missing.h5" in job.error()
    assert not (tmp_path / "out").exists()


def test_blender_command_runs_the_script_under_blender():
    cmd = job_process.job_command(["--demo", "x"], blender_binary="/opt/blender/blender")
    assert cmd[:6] == ["/opt/blender/blender", "-b", "--factory-startup", "-noaudio", "-P",
                       job_process.job_script()]
    assert cmd[6:] == ["--", "--demo", "x"]
