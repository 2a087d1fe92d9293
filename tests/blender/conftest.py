import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from densebody_addon.blender import scene  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
BLENDER = shutil.which("blender")


@pytest.fixture(autouse=True)
def empty_scene():
    scene.reset_scene()
    yield


@pytest.fixture(scope="session")
def small_fbx(small_body, tmp_path_factory):
    """The small synthetic body as an FBX in the official structure, plus its model file."""
    d = tmp_path_factory.mktemp("fbx")
    fbx = d / "basicModel_m_lbs_10_207_0_v1.0.2.fbx"
    scene.write_synthetic_fbx(small_body, fbx)
    model = d / "model.npz"
    small_body.model().save_npz(model)
    return fbx, model


def blender_env():
    """The environment for Debian's blender without an activated venv: its embedded Python
    finds "python3" on PATH, and a venv's pyvenv.cfg beside it brings in the venv's
    site-packages (whose h5py carries another HDF5 than the one Blender has loaded: errors
    and hangs)."""
    env = {k: v for k, v in os.environ.items() if k != "VIRTUAL_ENV"}
    env["PATH"] = os.pathsep.join(
        p for p in env.get("PATH", "").split(os.pathsep)
        if p and not os.path.isfile(os.path.join(os.path.dirname(p), "pyvenv.cfg")))
    return env


def run_script(name, *args, blender=False):
    """Run a blender_scripts entry point as a user would; returns CompletedProcess."""
    script = os.path.join(ROOT, "blender_scripts", name)
    if blender:
        cmd = [BLENDER, "-b", "--factory-startup", "-noaudio", "-P", script, "--", *map(str, args)]
    else:
        cmd = [sys.executable, script, *map(str, args)]
    return subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=600,
                          env=blender_env() if blender else None)


def permuted_body(body, seed=0):
    """The same body with its vertices in another order (as a wrongly converted file would be)."""
    import dataclasses
    perm = np.random.default_rng(seed).permutation(len(body.v_template))
    new_id = np.empty_like(perm)
    new_id[perm] = np.arange(len(perm))
    return dataclasses.replace(body, v_template=body.v_template[perm],
                               polygons=[new_id[p] for p in body.polygons],
                               weights=body.weights[perm], shapedirs=body.shapedirs[perm],
                               posedirs=body.posedirs[perm])


@pytest.fixture
def addon():
    """The add-on registered for one test, unregistered after it."""
    import densebody_addon
    densebody_addon.register()
    yield
    densebody_addon.unregister()

