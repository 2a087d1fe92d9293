"""Fitting SMPL to UV position maps: the Jacobian, recovery of known bodies, noise, options."""
import numpy as np
import pytest

from densebody_addon.core import fit, posmap, uvmap

pytest.importorskip("scipy")


def _template(body, size):
    t = uvmap.UVTemplate(body.texcoords, body.faces_vt, body.faces, body.vt_to_v,
                         len(body.v_template), rest_vertices=body.v_template)
    t.add_lookup(posmap.rasterized_lookup(t.texcoords, t.vt_faces, size, 4, "extend"))
    return t


@pytest.fixture(scope="module")
def small_template_64(small_body, small_model):
    """The small body's template at 64 and three posed maps of it (metres)."""
    t = _template(small_body, 64)
    rng = np.random.default_rng(5)
    verts = small_model.forward(rng.normal(size=(3, 72)) * 0.2, rng.normal(size=(3, 10)),
                                dtype=np.float64).vertices
    return t, np.ascontiguousarray(t.position_map(verts, 64))


@pytest.fixture(scope="module")
def full_case(full_body):
    """The real-size body at 256, four posed and shaped bodies in image pixels (180 per metre,
    any heading), as --align image gives them."""
    model = full_body.model()
    rng = np.random.default_rng(21)
    pose = rng.normal(size=(4, 72)) * 0.3
    pose[:, :3] = rng.normal(size=(4, 3)) * 1.2
    betas = rng.normal(size=(4, 10))
    verts = model.forward(pose, betas, dtype=np.float64).vertices * 180 + [300.0, 250, 10]
    t = _template(full_body, 256)
    return model, t, pose, betas, verts, np.ascontiguousarray(t.position_map(verts, 256))


def test_jacobian_matches_finite_differences(small_model, rng):
    body = fit._Body(small_model)
    pose, betas = rng.normal(size=72) * 0.4, rng.normal(size=10)
    pose[3:6] = 0.0                                 # a joint exactly at rest (r = 0)
    verts, jac = fit.body_jacobian(body, pose, betas)
    ref = small_model.forward(pose[None], betas[None], dtype=np.float64).vertices[0]
    np.testing.assert_allclose(verts, ref, atol=1e-12)
    params, eps = np.concatenate([pose, betas]), 1e-6
    for q in range(82):
        d = np.zeros(82)
        d[q] = eps
        hi, _ = fit.body_jacobian(body, (params + d)[:72], (params + d)[72:], False)
        lo, _ = fit.body_jacobian(body, (params - d)[:72], (params - d)[72:], False)
        fd = (hi - lo) / (2 * eps)
        np.testing.assert_allclose(jac[:, :, q], fd, atol=1e-7 * max(1.0, np.abs(fd).max()),
                                   err_msg=f"parameter {q}")


def _placed_reference_jacobian(body, params, per_axis):
    """dX/dparams (V, 3, P) of X = s * V + t from body_jacobian (the one checked against
    finite differences), the independent reference of the fast terms."""
    nj, nb = body.nj, body.nb
    ns = 3 if per_axis else 1
    verts, jac = fit.body_jacobian(body, params[:3 * nj], params[3 * nj:3 * nj + nb])
    scale = np.broadcast_to(params[3 * nj + nb:3 * nj + nb + ns], (3,))
    full = np.zeros((len(verts), 3, len(params)))
    full[:, :, :3 * nj + nb] = jac * scale[None, :, None]
    k = 3 * nj + nb
    if per_axis:
        for c in range(3):
            full[:, c, k + c] = verts[:, c]
    else:
        full[:, :, k] = verts
    full[:, :, k + ns:] = np.eye(3)[None]
    return verts * scale + params[-3:], full


@pytest.mark.parametrize("per_axis", [False, True])
def test_fast_gradient_and_lumped_matrix_equal_the_jacobian_products(small_model, rng, per_axis):
    """The solver never forms the Jacobian: its gradient (moments over the skinning weights)
    and its Gauss-Newton matrix (joint arms) must equal J^T q and J^T W J made from it."""
    body = fit._Body(small_model)
    ns = 3 if per_axis else 1
    params = np.concatenate([rng.normal(size=72) * 0.4, rng.normal(size=10),
                             rng.uniform(0.5, 2.0, ns), rng.normal(size=3)])
    placed, jac = _placed_reference_jacobian(body, params, per_axis)
    pose = fit._Pose(body, params, per_axis)
    np.testing.assert_allclose(pose.placed, placed, atol=1e-12)
    q = rng.normal(size=placed.shape)
    ref = np.einsum("vcp,vc->p", jac, q)
    np.testing.assert_allclose(fit.pose_gradient(pose, q), ref, atol=1e-10 * np.abs(ref).max())
    weights = rng.uniform(0.0, 2.0, len(placed))
    flat = jac.reshape(-1, jac.shape[2])
    ref_h = flat.T @ (flat * np.repeat(weights, 3)[:, None])
    h = fit.lumped_hessian(pose, weights)
    np.testing.assert_allclose(h, ref_h, atol=1e-6 * np.abs(ref_h).max())   # float32 inside


def test_canonical_angles_keep_the_rotations(rng):
    from densebody_addon.core.lbs import rodrigues
    params = rng.normal(size=82)
    params[:3] *= 9.0 / np.linalg.norm(params[:3])            # past a full turn
    params[3:6] *= (np.pi + 0.1) / np.linalg.norm(params[3:6])
    out = fit._canonical(params, 24)
    assert np.all(np.linalg.norm(out[:72].reshape(24, 3), axis=1) <= np.pi + 1e-12)
    np.testing.assert_allclose(rodrigues(out[:72].reshape(24, 3)),
                               rodrigues(params[:72].reshape(24, 3)), atol=1e-12)
    np.testing.assert_array_equal(out[6:], params[6:])


def test_coarse_stage_sees_every_joint(full_body):
    body = fit._Body(full_body.model())
    ids = fit._spread_vertices(body, np.arange(len(body.template)), 1500)
    owner = np.argmax(body.weights, axis=1)
    counts = np.bincount(owner[ids], minlength=24)
    parts = np.bincount(owner, minlength=24)
    assert np.all(counts >= np.minimum(parts, 24)), counts
    assert 1400 <= len(ids) <= 2100 and len(np.unique(ids)) == len(ids)


def test_rodrigues_derivative_at_zero_and_pi(rng):
    for r in (np.zeros(3), np.array([np.pi - 1e-9, 0, 0]), rng.normal(size=3)):
        d = fit.rodrigues_derivative(r)
        for c in range(3):
            e = np.zeros(3)
            e[c] = 1e-7
            from densebody_addon.core.lbs import rodrigues
            fd = (rodrigues(r + e) - rodrigues(r - e)) / 2e-7
            np.testing.assert_allclose(d[:, :, c], fd, atol=1e-6)


def _angles(pose_a, pose_b):
    """Per joint, the angle (degrees) between two local rotations."""
    from densebody_addon.core.lbs import rodrigues
    ra, rb = rodrigues(pose_a.reshape(-1, 3)), rodrigues(pose_b.reshape(-1, 3))
    cos = (np.einsum("jab,jab->j", ra, rb) - 1) / 2
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def test_exact_maps_give_back_the_parameters(full_case):
    model, t, pose, betas, verts, maps = full_case
    res = fit.fit_maps(model, t, maps, 256)
    np.testing.assert_allclose(res.vertices, verts, atol=1e-6)          # image pixels
    np.testing.assert_allclose(res.betas, betas, atol=1e-6)
    np.testing.assert_allclose(res.scale, 180, rtol=1e-9)
    for k in range(len(maps)):
        assert _angles(res.pose[k], pose[k]).max() < 0.1
    assert np.all(res.residual < 1e-6) and np.all(res.converged)


def test_noisy_and_8_bit_maps_within_the_floors(full_case):
    """5 mm of noise: <= 1 mm mean vertex error (lsq: about 2.6); 8-bit: <= 0.5 mm."""
    model, t, pose, betas, verts, maps = full_case
    px_per_mm = 180 / 1000
    noisy = maps + 5 * px_per_mm * np.random.default_rng(3).normal(size=maps.shape)
    res = fit.fit_maps(model, t, noisy, 256)
    err = np.linalg.norm(res.vertices - verts, axis=2).mean() / px_per_mm
    assert err <= 1.0, err
    lsq = np.linalg.norm(t.resample(noisy.astype(np.float32), 256) - verts, axis=2).mean()
    assert err * 2 < lsq / px_per_mm
    enc = t.position_map(verts, 256, encoding="bbox").quantized(8)
    res8 = fit.fit_maps(model, t, enc, 256)
    err8 = np.linalg.norm(res8.vertices - verts, axis=2).mean() / px_per_mm
    assert err8 <= 0.5, err8


def test_per_axis_scale_for_maps_whose_box_was_lost(full_case):
    """DenseBody's own predictions: per-axis box-encoded values, box unknown."""
    model, t, pose, betas, verts, maps = full_case
    enc = t.position_map(verts[:2], 256, encoding="bbox")
    res = fit.fit_maps(model, t, enc.maps, 256, per_axis_scale=True)
    back = res.vertices * enc.scale[:, None] + enc.offset[:, None]
    np.testing.assert_allclose(back, verts[:2], atol=1e-4)
    assert res.scale.shape == (2, 3)
    np.testing.assert_allclose(res.scale, 180 / enc.scale, rtol=1e-6)


def test_robust_loss_ignores_background_bleed(full_case):
    model, t, pose, betas, verts, maps = full_case
    bad = maps[:1].copy()
    mask = t.mask(256)
    rng = np.random.default_rng(5)
    covered = np.argwhere(mask)
    pick = covered[rng.choice(len(covered), len(covered) // 50, replace=False)]
    bad[0, pick[:, 0], pick[:, 1]] = 0.0                     # 2% of pixels: background
    plain = fit.fit_maps(model, t, bad, 256)
    robust = fit.fit_maps(model, t, bad, 256, robust=2.0)
    err_plain = np.linalg.norm(plain.vertices[0] - verts[0], axis=1).mean()
    err_robust = np.linalg.norm(robust.vertices[0] - verts[0], axis=1).mean()
    assert err_robust < 0.15 and err_plain > 10 * err_robust, (err_robust, err_plain)


def test_bad_input(full_case, small_model):
    model, t, *_ = full_case
    with pytest.raises(ValueError, match="expected"):
        fit.fit_maps(model, t, np.zeros((2, 256, 200, 3)))
    with pytest.raises(ValueError, match="not the same body"):
        fit.fit_maps(small_model, t, np.zeros((1, 256, 256, 3)))
    with pytest.raises(ValueError, match="NaN"):
        fit.fit_maps(model, t, np.full((1, 256, 256, 3), np.nan))


def test_workers_share_the_maps(full_case):
    """Forked workers give the fits one process gives: one BLAS thread each, so sums differ in
    the last bits and a fit may stop a step apart, far inside the noise (0.5 px here)."""
    model, t, pose, betas, verts, maps = full_case
    noisy = maps[:3] + 0.5 * np.random.default_rng(8).normal(size=maps[:3].shape)
    one = fit.fit_maps(model, t, noisy, 256)
    two = fit.fit_maps(model, t, noisy, 256, workers=2)
    np.testing.assert_allclose(two.vertices, one.vertices, atol=1e-3)
    np.testing.assert_allclose(two.pose, one.pose, atol=1e-4)
    np.testing.assert_array_equal(two.converged, one.converged)


def test_blas_threads_can_be_set_in_a_worker():
    import subprocess
    import sys
    code = ("from densebody_addon.core import blas\n"
            "import numpy\n"
            "n = blas.set_threads(1)\n"
            "print(n, blas.get_threads())\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    if out[0] == "0":
        pytest.skip("NumPy's BLAS here is not OpenBLAS/MKL")
    assert out[1] == "1", out


def test_fit_buffers_are_kept_in_the_templates_declared_cache(small_body, small_model):
    """fit_maps reuses its buffers for the same model and lookup through template.derived
    (issue 17: not poked into the instance's __dict__); another model gets its own."""
    import dataclasses
    t = _template(small_body, 32)
    maps = t.position_map(small_model.forward(np.zeros((1, 72))).vertices, 32)
    kept = []
    for model in (small_model, small_model, small_body.model()):
        fit.fit_maps(model, t, maps, 32, max_iter=1, coarse=0)
        kept.append(t.cache[("fit", 32, 10)][2])
    assert kept[1] is kept[0] and kept[2] is not kept[0]
    assert set(vars(t)) == {f.name for f in dataclasses.fields(t)}


@pytest.mark.parametrize("method", ["lsq", "bilinear", "densebody"])
def test_maps_that_cannot_be_resampled_are_one_value_error(small_template_64, method):
    """NaN on the mask (one pixel made 88% of lsq's vertices NaN without a word), an empty
    batch, a map without its channels, four channels (vertices of four coordinates came
    back): each a ValueError saying what is wrong. NaN off the mask is no matter to lsq."""
    t, maps = small_template_64
    size = maps.shape[1]
    mask = t.lookup(size).mask
    r, c = np.argwhere(mask)[10]
    bad = maps.copy()
    bad[1, r, c, 2] = np.nan
    said = (rf"map 1 holds NaN or inf at 1 of its {mask.sum()} pixels on the mask \(the "
            rf"first: row {r}, column {c}\)" if method == "lsq" else
            rf"map 1: NaN or inf among the pixels {method} reads")
    with pytest.raises(ValueError, match=said):
        t.resample(bad, size, method=method)
    for wrong, said in ((maps[:0], "no maps"), (maps[0, ..., 0], "expected \\(S, S, 3\\)"),
                        (np.concatenate([maps, maps[..., :1]], axis=3), "three channels")):
        with pytest.raises(ValueError, match=said):
            t.resample(wrong, size, method=method)
    off = maps.copy()
    off[:, ~mask] = np.nan
    if method == "lsq":            # it reads the mask's pixels only
        assert np.isfinite(t.resample(off, size, method=method)).all()
    else:                          # these read some beside it too: as many as come out NaN
        with pytest.raises(ValueError, match=f"NaN or inf among the pixels {method} reads"):
            t.resample(off, size, method=method)
        if method == "bilinear":   # NaN far from every chart: no matter to it (densebody's
            far = maps.copy()      # search for a filled block can reach that far)
            far[:, ~_near(mask, 8)] = np.nan
            assert np.isfinite(t.resample(far, size, method=method)).all()


def _near(mask, pixels):
    """``mask`` grown by ``pixels`` in every direction."""
    grown = mask.copy()
    for _ in range(pixels):
        g = grown.copy()
        g[1:] |= grown[:-1]
        g[:-1] |= grown[1:]
        g[:, 1:] |= grown[:, :-1]
        g[:, :-1] |= grown[:, 1:]
        grown = g
    return grown


def test_a_map_of_one_value_is_no_body_to_fit(small_model, small_template_64):
    t, maps = small_template_64
    with pytest.raises(ValueError, match="map 0 holds one value on the whole mask"):
        fit.fit_maps(small_model, t, np.zeros((1,) + maps.shape[1:]), maps.shape[1])
