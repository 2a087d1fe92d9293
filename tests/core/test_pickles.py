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


# ---- the official files' object state, written without the project's writer ----------------
from tests.core import pickle_fixtures as fx  # noqa: E402


def _official_layout(body, dirty_first):
    """A basicModel/HMR-like dict: chumpy Ch with chumpy's full state, old-scipy csc."""
    ch = lambda a, dirty: fx.Py2Object("chumpy.ch", "Ch", fx.chumpy_state(a, dirty))  # noqa
    csc = lambda a: fx.Py2Object("scipy.sparse.csc", "csc_matrix", fx.csc_state(a))  # noqa
    return {"v_template": ch(body.v_template, dirty_first), "shapedirs": ch(body.shapedirs, False),
            "posedirs": body.posedirs, "weights": ch(body.weights, not dirty_first),
            "J_regressor": csc(body.J_regressor), "cocoplus_regressor": csc(body.cocoplus_regressor),
            "kintree_table": body.kintree_table, "f": body.faces.astype(np.uint32),
            "J": ch(body.joints, True), "bs_style": "lbs", "bs_type": "lrotmin",
            "pose_training_info": {"sigma_deg": 0, "pose_prior_weight": 0}}


@pytest.mark.parametrize("writer", ["py2_protocol0", "py3_protocol2", "dump_py2"])
def test_official_object_state_loads_to_the_same_arrays(small_body, tmp_path, writer):
    layout = _official_layout(small_body, dirty_first=writer != "py3_protocol2")
    path = tmp_path / "basicModel_neutral_lbs_10_207_0_v1.0.0.pkl"
    if writer == "dump_py2":   # the project's writer must produce the same full state
        body = small_body
        data = {**layout, "v_template": pickles.ChumpyArray(body.v_template, dirty=True),
                "shapedirs": pickles.ChumpyArray(body.shapedirs),
                "weights": pickles.ChumpyArray(body.weights),
                "J": pickles.ChumpyArray(body.joints, dirty=True),
                "J_regressor": pickles.SparseMatrix.from_dense(body.J_regressor),
                "cocoplus_regressor": pickles.SparseMatrix.from_dense(body.cocoplus_regressor)}
        pickles.dump_py2(data, path)
    else:
        path.write_bytes(getattr(fx, writer)(layout))
    raw = path.read_bytes()
    if writer == "py2_protocol0":
        assert raw[:1] != b"\x80" and b"copy_reg\n_reconstructor" in raw
    else:
        assert raw[:2] == b"\x80\x02"
    assert b"__builtin__\nset" in raw   # every official file names it
    model = smpl.load_model(path)
    np.testing.assert_array_equal(model.v_template, small_body.v_template)
    np.testing.assert_array_equal(model.shapedirs, small_body.shapedirs)
    np.testing.assert_array_equal(model.weights, small_body.weights)
    np.testing.assert_array_equal(model.J_regressor, small_body.J_regressor)
    np.testing.assert_array_equal(model.regressors["cocoplus"], small_body.cocoplus_regressor)
    np.testing.assert_array_equal(model.faces, small_body.faces)


def test_dump_py2_writes_chumpys_full_state(tmp_path):
    """What the synthetic files hold is chumpy's and old scipy's whole state, not just 'x'."""
    path = tmp_path / "x.pkl"
    pickles.dump_py2({"a": pickles.ChumpyArray(np.ones(3), dirty=True),
                      "b": pickles.ChumpyArray(np.zeros(2)),
                      "s": pickles.SparseMatrix.from_dense(np.eye(2))}, path)

    class Names(pickle.Unpickler):   # the real classes' state, read back as dicts
        def find_class(self, module, name):
            if module in ("chumpy.ch", "scipy.sparse.csc"):
                return type(name, (), {"__setstate__": lambda self, st: setattr(self, "st", st)})
            return super().find_class(module, name)

    with open(path, "rb") as fh:
        back = Names(fh, encoding="latin1").load()
    assert set(back["a"].st) == {"x", "_dirty_vars", "_itr", "_make_dense", "_make_sparse",
                                 "_depends_on_deps"}
    assert back["a"].st["_dirty_vars"] == {"x"} and back["b"].st["_dirty_vars"] == set()
    assert back["a"].st["_itr"] is None and back["a"].st["_make_dense"] is False
    assert set(back["s"].st) >= {"_shape", "maxprint", "format", "data", "indices", "indptr"}


def test_a_set_of_other_items_loads_but_nothing_in_it_runs(tmp_path):
    marker = tmp_path / "pwned"
    odd = {"_dirty_vars": {("x", 1), 2.5, None, frozenset({"y"})}, "x": np.ones(2)}
    path = tmp_path / "odd.pkl"
    path.write_bytes(fx.py2_protocol0({"v": fx.Py2Object("chumpy.ch", "Ch", odd)}))
    assert np.array_equal(pickles.load(path)["v"], np.ones(2))
    # a set whose item would run code: refused when the item's global is met, before any call
    evil = pickle.dumps({"s": {_Evil(os.system, f"touch {marker}")}}, protocol=2)
    with pytest.raises(pickles.UnsafePickleError, match="refusing to load global"):
        pickles.loads(evil, "evil.pkl")
    # set() called on something that is not a list of items
    for payload in (b"c__builtin__\nset\n(c__builtin__\nobject\ntR.",
                    b"cbuiltins\nfrozenset\n(S'abc'\ntR."):
        with pytest.raises(pickles.UnsafePickleError, match="only a list or tuple"):
            pickles.loads(payload, "odd.pkl")
    assert not marker.exists()


@pytest.mark.parametrize("module, name", [
    ("builtins", "getattr"), ("__builtin__", "open"), ("builtins", "eval"), ("shutil", "rmtree"),
    ("numpy", "save"), ("numpy", "load"), ("collections", "OrderedDict"), ("copy_reg", "add_extension"),
    ("__builtin__", "set_trace"), ("posix", "system"), ("numpy.core.multiarray", "fromfile"),
])
def test_unlisted_globals_are_refused_naming_file_and_global(tmp_path, module, name):
    path = tmp_path / "m.pkl"
    path.write_bytes(f"c{module}\n{name}\n(tR.".encode())
    with pytest.raises(smpl.ModelFileError) as err:
        smpl.load_model(path)
    assert f"{path}: refusing to load global '{module}.{name}'" in str(err.value)


def test_dump_py2_writes_python2_str_opcodes(tmp_path):
    """Keys and ASCII text as Python 2 ``str`` (BINSTRING), never Python 3's unicode opcodes."""
    import pickletools
    path = tmp_path / "x.pkl"
    pickles.dump_py2({"bs_style": "lbs", "v_template": np.zeros((2, 3)),
                      "long": "x" * 300, "raw": b"\x00\xff"}, path)
    ops = [op.name for op, _, _ in pickletools.genops(path.read_bytes())]
    assert "SHORT_BINSTRING" in ops and "BINSTRING" in ops
    assert not {"BINUNICODE", "SHORT_BINUNICODE", "BINUNICODE8", "BINBYTES",
                "SHORT_BINBYTES"} & set(ops)
    assert ops[0] == "PROTO" and "FRAME" not in ops


def test_sparse_csr_and_coo_states_load(tmp_path, rng):
    dense = np.where(rng.random((5, 7)) < 0.4, rng.normal(size=(5, 7)), 0.0)
    rows, cols = np.nonzero(dense)
    csr = fx.csc_state(dense.T)            # a csc of the transpose is the csr of the matrix
    csr["format"] = "csr"
    csr["_shape"] = dense.shape
    coo = {"_shape": dense.shape, "maxprint": 50, "row": rows.astype(np.int32),
           "col": cols.astype(np.int32), "data": dense[rows, cols], "format": "coo"}
    for module, name, state in (("scipy.sparse.csr", "csr_matrix", csr),
                                ("scipy.sparse.coo", "coo_matrix", coo)):
        path = tmp_path / f"{name}.pkl"
        path.write_bytes(fx.py2_protocol0({"m": fx.Py2Object(module, name, state)}))
        np.testing.assert_array_equal(pickles.load(path)["m"], dense, err_msg=name)


def test_python3_bytes_through_codecs_encode_load():
    """A Python 3 protocol-2 pickle stores array bytes as _codecs.encode(str, 'latin1')."""
    raw = fx.py3_protocol2({"x": np.arange(5.0)})
    assert b"_codecs\nencode" in raw
    np.testing.assert_array_equal(pickles.loads(raw)["x"], np.arange(5.0))


# ---- what mutation testing found untested (tests/MUTATION.md) ---------------------------------
def test_a_chumpy_state_without_x_is_refused():
    raw = fx.py2_protocol0({"v": fx.Py2Object("chumpy.ch", "Ch", {"_itr": None})})
    with pytest.raises(pickle.UnpicklingError, match="no 'x' array"):
        pickles.loads(raw, "m.pkl")


def test_new_scipy_sparse_state_without_format_keeps_its_class(rng):
    """scipy >= 1.x no longer stores 'format': the class says csr; 'shape' spelt either way."""
    dense = np.where(rng.random((4, 6)) < 0.5, rng.normal(size=(4, 6)), 0.0).astype(np.float32)
    state = fx.csc_state(dense.T, old_scipy=False)       # csc of the transpose = csr buffers
    state["shape"] = state.pop("_shape")[::-1]
    state["data"] = state["data"].astype(np.float32)
    raw = fx.py2_protocol0({"m": fx.Py2Object("scipy.sparse.csr", "csr_matrix", state)})
    back = pickles.loads(raw)["m"]
    np.testing.assert_array_equal(back, dense)
    assert back.dtype == np.float32                       # the data's dtype is kept


def test_reconstructor_of_a_class_that_is_no_stand_in_is_refused():
    raw = (b"ccopy_reg\n_reconstructor\n(cnumpy\ndtype\nc__builtin__\nobject\nNtR.")
    with pytest.raises(pickles.UnsafePickleError, match="_reconstructor"):
        pickles.loads(raw)


def test_python3_protocol_0_names_copyreg():
    """Python 3's protocol 0 without fix_imports names copyreg._reconstructor and builtins."""
    class Ch:   # noqa: E306 - a class of chumpy's path, pickled by Python 3 itself
        pass
    Ch.__module__, Ch.__qualname__ = "chumpy.ch", "Ch"
    obj = Ch.__new__(Ch)
    obj.__dict__.update({"x": np.arange(3.0), "_dirty_vars": {"x"}})
    import types
    mods = {"chumpy": types.ModuleType("chumpy"), "chumpy.ch": types.ModuleType("chumpy.ch")}
    mods["chumpy.ch"].Ch = Ch
    saved = {k: sys.modules.get(k) for k in mods}
    sys.modules.update(mods)
    try:
        raw = pickle.dumps(obj, protocol=0, fix_imports=False)
    finally:
        for k, v in saved.items():
            sys.modules.pop(k) if v is None else sys.modules.__setitem__(k, v)
    assert b"copyreg\n_reconstructor" in raw and b"builtins\nset" in raw
    np.testing.assert_array_equal(pickles.loads(raw), np.arange(3.0))


def test_codecs_encode_only_for_latin1():
    raw = b"c_codecs\nencode\n(Vabc\nVutf-8\ntR."
    with pytest.raises(pickles.UnsafePickleError, match="latin1"):
        pickles.loads(raw)
    assert pickles.loads(b"c_codecs\nencode\n(Vabc\nVlatin-1\ntR.") == b"abc"


def test_garbage_says_it_is_not_a_pickle():
    with pytest.raises(pickle.UnpicklingError, match="x.pkl: not a readable pickle"):
        pickles.loads(b"\x80\x02}q\x00(X", "x.pkl")


@pytest.mark.parametrize("text", ["a" * 200, "b" * 255, "c" * 256, "d" * 70000, "grün"])
def test_dump_py2_strings_of_every_length_round_trip(tmp_path, text):
    path = tmp_path / "s.pkl"
    pickles.dump_py2({"s": text, text: 1}, path)
    back = pickles.load(path)
    assert back["s"] == text and back[text] == 1


def test_numpy_dtype_classes_load():
    if not hasattr(np, "dtypes"):
        pytest.skip("NumPy without numpy.dtypes")
    raw = pickle.dumps(np.dtypes.Float64DType, protocol=2)
    assert pickles.loads(raw) is np.dtypes.Float64DType
