import numpy as np
import pytest

from densebody_addon.core import annot, posmap, synthetic, uvmap
from tests.dataset_helpers import NAN_ROWS


@pytest.fixture(scope="session")
def small_body():
    """A low-resolution synthetic body (about 1,200 vertices) for fast tests."""
    return synthetic.make_body(seed=3, resolution=0.4)


@pytest.fixture(scope="session")
def full_body():
    return synthetic.make_body(seed=0)


@pytest.fixture(scope="session")
def small_model(small_body):
    return small_body.model()


@pytest.fixture(scope="session")
def model_files(small_body, tmp_path_factory):
    """The small body written in every supported layout."""
    d = tmp_path_factory.mktemp("models")
    paths = {"basic": d / "basicModel_neutral_lbs_10_207_0_v1.0.0.pkl",
             "hmr": d / "neutral_smpl_with_cocoplus_reg.pkl",
             "smplx": d / "SMPL_NEUTRAL.npz", "own": d / "model.npz"}
    synthetic.write_basic_model_pkl(small_body, paths["basic"])
    synthetic.write_hmr_pkl(small_body, paths["hmr"])
    synthetic.write_smplx_npz(small_body, paths["smplx"])
    small_body.model().save_npz(paths["own"])
    return paths


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@pytest.fixture(scope="session")
def job_inputs(small_body, tmp_path_factory):
    """HMR-layout model, a template with lookups at 64 and 96, an annot.h5 of 300 rows (two
    with NaN), written as the real files are."""
    d = tmp_path_factory.mktemp("job_inputs")
    model_path = d / "neutral_smpl_with_cocoplus_reg.pkl"
    synthetic.write_hmr_pkl(small_body, model_path)
    t = uvmap.UVTemplate(small_body.texcoords, small_body.faces_vt, small_body.faces,
                         small_body.vt_to_v, len(small_body.v_template),
                         rest_vertices=small_body.v_template)
    for size in (64, 96):
        t.add_lookup(posmap.rasterized_lookup(t.texcoords, t.vt_faces, size, 4, "extend"))
    t.save(d / "uv_template.npz")
    data = synthetic.make_annot(small_body.model(), 300, seed=2)
    for r in NAN_ROWS:
        data["pose"][r, 7] = np.nan
    annot.write_annot(d / "annot.h5", data)
    return {"model": model_path, "template": d / "uv_template.npz", "annot": d / "annot.h5",
            "data": data, "dir": d}


