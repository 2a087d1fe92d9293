import numpy as np
import pytest

from densebody_addon.core import synthetic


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
