import os
import pickle
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from densebody_addon.core import pickles, smpl


class _Evil:
    def __init__(self, func, *args):
        self.func, self.args = func, args

    def __reduce__(self):
        return (self.func, self.args)


@pytest.mark.parametrize("make_payload", [
    lambda marker: _Evil(os.system, f"touch {marker}"),
    lambda marker: _Evil(eval, f"open({str(marker)!r}, 'w')"),
    lambda marker: _Evil(subprocess.call, ["touch", str(marker)]),
    lambda marker: {"v_template": np.zeros((2, 3)), "x": _Evil(os.system, f"touch {marker}")},
])
def test_malicious_pickle_is_refused_before_it_runs(tmp_path, make_payload):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps(make_payload(marker), protocol=2))
    with pytest.raises(smpl.ModelFileError) as err:
        smpl.load_model(path)
    assert not marker.exists()
    assert str(path) in str(err.value) and "refusing to load global" in str(err.value)


def test_refusal_names_the_class(tmp_path):
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps(_Evil(os.system, "true"), protocol=0))
    with pytest.raises(pickles.UnsafePickleError, match=r"(posix|os)\.system"):
        pickles.load(path)


def test_malicious_object_array_in_npz_is_refused(tmp_path):
    marker = tmp_path / "pwned"
    arr = np.empty(1, dtype=object)
    arr[0] = _Evil(os.system, f"touch {marker}")
    path = tmp_path / "evil.npz"
    np.savez(path, v_template=arr)
    with pytest.raises(smpl.ModelFileError, match="refusing"):
        smpl.load_model(path)
    assert not marker.exists()


def test_round_trip_of_py2_layout(tmp_path):
    data = {"a": np.arange(6.0).reshape(2, 3), "ch": pickles.ChumpyArray(np.ones((2, 2))),
            "sp": pickles.SparseMatrix.from_dense(np.array([[0.0, 1.5], [2.0, 0.0], [0, 3]])),
            "s": "lbs", "nested": {"k": [1, 2]}}
    path = tmp_path / "x.pkl"
    pickles.dump_py2(data, path)
    raw = path.read_bytes()
    assert raw[:2] == b"\x80\x02"  # protocol 2, as Python 2's cPickle wrote
    assert b"chumpy.ch\nCh\n" in raw and b"scipy.sparse.csc\ncsc_matrix\n" in raw
    assert b"numpy.core.multiarray\n_reconstruct\n" in raw and b"_codecs" not in raw
    back = pickles.load(path)
    np.testing.assert_array_equal(back["a"], data["a"])
    np.testing.assert_array_equal(back["ch"], np.ones((2, 2)))
    np.testing.assert_array_equal(back["sp"], [[0, 1.5], [2, 0], [0, 3]])
    assert back["s"] == "lbs" and back["nested"] == {"k": [1, 2]}


def test_sparse_pickle_is_what_scipy_reads(tmp_path):
    """Our csc layout unpickles with the real scipy into the same matrix."""
    scipy_sparse = pytest.importorskip("scipy.sparse")
    dense = np.array([[0.0, 0.25, 0.75], [1.0, 0.0, 0.0]])
    path = tmp_path / "sparse.pkl"
    pickles.dump_py2(pickles.SparseMatrix.from_dense(dense), path)
    class ScipyOnlyUnpickler(pickle.Unpickler):   # restricted: NumPy and scipy.sparse only
        def find_class(self, module, name):
            if module.startswith(("numpy", "scipy.sparse")) or (module, name) in (
                    ("copyreg", "_reconstructor"), ("builtins", "object")):
                return super().find_class(module, name)
            raise pickle.UnpicklingError(f"{module}.{name}")

    with open(path, "rb") as fh:
        real = ScipyOnlyUnpickler(fh, encoding="latin1").load()
    assert scipy_sparse.issparse(real) and real.format == "csc"
    np.testing.assert_array_equal(real.toarray(), dense)


def test_official_layouts_load_without_chumpy_or_scipy(model_files):
    code = textwrap.dedent(f"""
        import sys
        sys.modules["chumpy"] = None
        sys.modules["scipy"] = None
        from densebody_addon.core import smpl
        for p in {[str(model_files['basic']), str(model_files['hmr'])]!r}:
            m = smpl.load_model(p)
            assert m.shapedirs.shape[1:] == (3, 10), m.shapedirs.shape
        assert "scipy.sparse" not in sys.modules and "bpy" not in sys.modules
        print("ok")
    """)
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"
