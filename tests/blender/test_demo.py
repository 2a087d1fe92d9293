import numpy as np

from densebody_addon.core import uvmap

from .conftest import run_script


def test_demo_runs_the_whole_path(tmp_path):
    proc = run_script("demo.py", "--out", tmp_path, "--frames", 2, "--size", 128)
    assert proc.returncode == 0, proc.stderr[-2000:]
    for name in ("basicModel_neutral_lbs_10_207_0_v1.0.0.pkl", "SMPL_NEUTRAL.npz",
                 "basicModel_m_lbs_10_207_0_v1.0.2.fbx", "uv_template.npz", "maps/0001.png",
                 "maps/0001.png.json", "maps/0001.exr", "previews/render.png",
                 "previews/atlas.png", "previews/mask.png", "previews/position_map.png"):
        assert (tmp_path / name).is_file(), name
    tpl = uvmap.UVTemplate.load(tmp_path / "uv_template.npz")
    assert sorted(tpl.lookups) == [128]
    lines = [l for l in proc.stdout.splitlines() if l.strip().startswith(("exr", "png16"))]
    errors = {tuple(l.split()[:2]): float(l.split()[2]) for l in lines}
    assert errors[("png16", "lsq")] * 3 < errors[("png16", "densebody")]
    assert not list(tmp_path.glob("**/*.part*"))


def test_previews_show_something(tmp_path):
    from densebody_addon.blender import images
    proc = run_script("demo.py", "--out", tmp_path, "--frames", 1, "--size", 128)
    assert proc.returncode == 0, proc.stderr[-2000:]
    render = images.load_image(tmp_path / "previews" / "render.png")
    background = render[0, 0]
    body = np.any(np.abs(render - background) > 0.1, axis=2)
    assert 0.1 < body.mean() < 0.6                       # a body, not an empty frame
    atlas = images.load_image(tmp_path / "previews" / "atlas.png")
    assert len(np.unique((atlas * 255).astype(int).reshape(-1, 3), axis=0)) > 40
    mask = images.load_image(tmp_path / "previews" / "mask.png")
    assert set(np.unique(np.round(mask[..., 0].astype(np.float64), 2)).tolist()) <= {0.0, 0.45, 1.0}


def test_preview_of_a_missing_size_says_how_to_add_it(small_fbx, tmp_path):
    out = tmp_path / "t.npz"
    assert run_script("uv_template.py", "--mesh", small_fbx[0], "--out", out).returncode == 0
    proc = run_script("uv_preview.py", "--template", out, "--size", 64, "--out", tmp_path / "p")
    assert proc.returncode == 2
    assert "no lookup table for size 64" in proc.stderr and "--size 64" in proc.stderr
    assert not (tmp_path / "p").exists()
