"""blender_scripts/fit_maps.py: map files back to SMPL parameters and meshes."""
import numpy as np

from densebody_addon.blender import images
from densebody_addon.core import uvmap

from .conftest import run_script


def test_fit_maps_command(job_inputs, small_model, tmp_path):
    t = uvmap.UVTemplate.load(job_inputs["template"])
    rng = np.random.default_rng(8)
    pose = rng.normal(size=(2, 72)) * 0.25
    betas = rng.normal(size=(2, 10))
    verts = small_model.forward(pose, betas, dtype=np.float64).vertices
    np.save(tmp_path / "a.npy", t.position_map(verts[0], 96).astype(np.float32))
    images.save_position_map(tmp_path / "b.png", t.position_map(verts[1:], 96, "bbox"), 0, 16)
    out = tmp_path / "fits.npz"
    res = run_script("fit_maps.py", "--template", job_inputs["template"], "--smpl",
                     job_inputs["model"], "--size", 96, "--maps", tmp_path / "a.npy",
                     tmp_path / "b.png", "--out", out, "--meshes", tmp_path / "meshes")
    assert res.returncode == 0, res.stderr[-2000:]
    with np.load(out, allow_pickle=False) as data:
        np.testing.assert_allclose(data["betas"][0], betas[0], atol=1e-4)
        np.testing.assert_allclose(data["betas"][1], betas[1], atol=0.05)   # 16-bit map
        assert data["pose"].shape == (2, 72) and data["converged"][0]
        assert data["residual"][0] < 1e-6            # the exact map: fitted to rounding
    lines = (tmp_path / "meshes" / "a.obj").read_text().splitlines()
    assert sum(line.startswith("v ") for line in lines) == small_model.num_vertices


def test_fit_maps_bad_input(job_inputs, tmp_path):
    np.save(tmp_path / "small.npy", np.zeros((64, 64, 3), np.float32))
    cases = [(tmp_path / "missing.npy", "no such file"),
             (tmp_path / "small.npy", "expected a 96x96 map")]
    for path, message in cases:
        res = run_script("fit_maps.py", "--template", job_inputs["template"], "--smpl",
                         job_inputs["model"], "--size", 96, "--maps", path,
                         "--out", tmp_path / "out.npz")
        assert res.returncode == 2 and message in res.stderr, res.stderr
        assert len(res.stderr.strip().splitlines()) == 1
        assert not (tmp_path / "out.npz").exists()
