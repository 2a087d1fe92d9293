"""Ctrl-C in the job's start-up, at the moments a timer rarely hits: a real SIGINT sent to the
job's own process just as it begins to import one module (NumPy from inside its own
``__init__``, the datetime module NumPy's C core imports, scipy.sparse, h5py, the job's modules). Each run ends with status 130 and the
one line, never a traceback; an interrupt inside NumPy's import used to leave it half-imported,
and the line's own code then failed on it ("module 'numpy' has no attribute 'ndarray'")."""
import os
import subprocess
import sys

import pytest

from tests.dataset_helpers import ROOT, SCRIPT, job_args, run_job, tree_digest

# runs the entry point as `python SCRIPT ...` does, with one import finder in front that
# sends this process SIGINT when the named module's import begins (once)
TRIP = """\
import os, runpy, signal, sys
target = sys.argv.pop(1)

class Trip:
    def find_spec(self, name, path=None, target_=None):
        if name == target:
            sys.meta_path.remove(self)
            os.kill(os.getpid(), signal.SIGINT)
        return None

sys.meta_path.insert(0, Trip())
sys.argv[0] = {script!r}
runpy.run_path({script!r}, run_name="__main__")
"""

TARGETS = ["datetime", "numpy.linalg", "densebody_addon.job.runner", "densebody_addon.job.inputs",
           "scipy.sparse", "h5py", "densebody_addon.core.smpl", "densebody_addon.job.frames"]


@pytest.fixture(scope="module")
def trip_script(tmp_path_factory):
    path = tmp_path_factory.mktemp("trip") / "trip.py"
    path.write_text(TRIP.format(script=SCRIPT))
    return path


@pytest.mark.parametrize("target", TARGETS)
def test_ctrl_c_as_a_module_is_imported_ends_in_one_line(job_inputs, tmp_path, trip_script,
                                                         target):
    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=ROOT)
    args = [a for a in map(str, job_args(job_inputs, out, "--workers", "0")) if a != "--quiet"]
    res = subprocess.run([sys.executable, str(trip_script), target, *args], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 130, (target, res.returncode, res.stderr[-2000:])
    assert "Traceback" not in res.stderr, (target, res.stderr[-2000:])
    assert res.stderr.strip().splitlines() == [
        "interrupted; run the same command again to go on"], (target, res.stderr[-2000:])
    if target == TARGETS[0]:     # and the run it broke off goes on to an uninterrupted run's bytes
        clean = tmp_path / "clean"
        assert run_job(*job_args(job_inputs, clean)).returncode == 0
        res = run_job(*job_args(job_inputs, out))
        assert res.returncode == 0, res.stderr
        assert tree_digest(out) == tree_digest(clean)
