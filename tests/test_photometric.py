"""refine="photometric": the symmetric-object gate, Sim(3), render_fn, Jacobians vs finite
differences, the image kernels vs numpy / scipy, the camera identity the residual relies on,
forwarding through register / merge, and every documented error."""

from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import splatreg
from splatreg.render.cameras import camera_ring, look_at, pinhole_intrinsics, source_cameras
from splatreg.core.types import Gaussians
from splatreg.residuals import photometric as ph
from splatreg.residuals.base import prepare_state
from splatreg.residuals.image_ops import dssim_map, fit_exposure, gaussian_blur
from splatreg.synthetic import make_pair, pose_error
from splatreg.synthetic.primitives import rotation_matrix

# the reduced default-run size of the gate (the slow variant uses the documented defaults)
SMALL = dict(width=32, height=32, n_views=4, max_iters=12)


@pytest.fixture(scope="module")
def bottle_pair():
    """The coloured bottle, rotated 20 deg about its symmetry axis, float32."""
    return make_pair("symmetric", 2000, rotation_deg=np.array([0.0, 0.0, 20.0]),
                     translation=np.array([0.1, 0.05, 0.0]), seed=0)


# --------------------------------------------------------------------------- gate


def test_gate_symmetric_object_photometric_fixes_the_axis_rotation(bottle_pair):
    target, source, T_gt = bottle_pair
    res = splatreg.register(target, source, refine="photometric", refine_kwargs=SMALL)
    info = res.info["refine"]
    # the stage starts from the geometric solve, which cannot see the rotation about the axis
    assert pose_error(info["T_initial"], T_gt)["rot_deg"] >= 5.0
    err = pose_error(res.T, T_gt)
    assert err["rot_deg"] < 1.0, err
    assert info["n_iters"] == 12 and len(info["levels"]) == 3
    assert info["cost"] < info["levels"][0]["cost_initial"]
    assert info["renderer"] == "splatreg.render" and info["capacity"] >= 1024
    assert np.allclose(info["exposure"]["gain"], 1.0, atol=0.05)  # same exposure both sides


@pytest.mark.slow
@pytest.mark.parametrize("transform", ["se3", "sim3"])
def test_gate_symmetric_object_default_settings(transform):
    target, source, T_gt = make_pair("symmetric", 8000, rotation_deg=np.array([0, 0, 25.0]),
                                     translation=np.array([0.05, -0.08, 0.02]),
                                     scale=1.15 if transform == "sim3" else 1.0,
                                     transform=transform, seed=3)
    geo = splatreg.register(target, source, transform=transform)
    assert pose_error(geo.T, T_gt)["rot_deg"] >= 5.0
    res = splatreg.register(target, source, transform=transform, refine="photometric")
    err = pose_error(res.T, T_gt)
    assert err["rot_deg"] < 1.0 and err["scale_err"] < 0.01, err


# --------------------------------------------------------------------------- a tiny renderer


@partial(jax.jit, static_argnames=("width", "height", "sh_degree", "log_scales"))
def blob_render(means, quats, scales, opacities, colors, T_WC, K, width, height, *,
                sh_degree=None, log_scales=False):
    """Order-free soft-splat renderer (isotropic screen blobs), for render_fn tests."""
    ii, jj = jnp.meshgrid(jnp.arange(height) + 0.5, jnp.arange(width) + 0.5, indexing="ij")
    s = jnp.exp(scales) if log_scales else scales
    o = jax.nn.sigmoid(opacities)

    def one(T):
        p = (means - T[:3, 3]) @ T[:3, :3]
        z = p[:, 2]
        u = K[0, 0] * p[:, 0] / z + K[0, 2]
        v = K[1, 1] * p[:, 1] / z + K[1, 2]
        r = K[0, 0] * jnp.mean(s, -1) / z + 0.7
        d2 = (jj[..., None] - u) ** 2 + (ii[..., None] - v) ** 2
        w = o * jnp.exp(-0.5 * d2 / r**2)
        acc = jnp.sum(w, -1)
        alpha = 1.0 - jnp.exp(-acc)
        rgb = jnp.einsum("hwn,nc->hwc", w, colors) / (acc[..., None] + 1e-6) * alpha[..., None]
        return rgb, alpha

    rgb, alpha = jax.vmap(one)(T_WC)
    return {"rgb": rgb, "alpha": alpha}


def _blob_splat(n=120, seed=0, dtype=np.float64):
    rng = np.random.default_rng(seed)
    means = rng.normal(size=(n, 3)) * [0.5, 0.3, 0.2]
    return Gaussians(
        means=jnp.asarray(means, dtype), quats=jnp.asarray(np.tile([1.0, 0, 0, 0], (n, 1)), dtype),
        scales=jnp.asarray(np.full((n, 3), 0.06), dtype),
        opacities=jnp.asarray(np.full(n, 1.0), dtype),
        colors=jnp.asarray(rng.uniform(0.15, 0.9, size=(n, 3)), dtype))


def _moved(g, T):
    from splatreg.geometry.transform import apply_transform

    return apply_transform(g, np.linalg.inv(T))


def _T(axis, deg, t, s=1.0):
    T = np.eye(4)
    T[:3, :3] = s * rotation_matrix(axis, deg)
    T[:3, 3] = t
    return T


# (D-SSIM off in these render_fn cases: its rows are checked by the Jacobian test)
BLOB = dict(width=24, height=24, n_views=3, render_fn=blob_render, ladder=(2, 1),
            dssim_weight=0.0)


@pytest.mark.parametrize("transform", [
    "sim3", pytest.param("se3", marks=pytest.mark.slow)])  # se3: the gate, with the real renderer
def test_render_fn_is_used_and_recovers_the_pose(transform):
    calls = []

    def counting(*a, **k):
        calls.append(1)
        return blob_render(*a, **k)

    target = _blob_splat()
    T_gt = _T([1, 2, 0.5], 6.0, [0.05, -0.03, 0.02], 1.08 if transform == "sim3" else 1.0)
    source = _moved(target, T_gt)
    T, info = ph.refine_photometric(target, source, np.eye(4), transform=transform,
                                    **dict(BLOB, render_fn=counting), max_iters=10)
    err = pose_error(T, T_gt)
    assert calls and info["renderer"].startswith("<function")
    assert err["rot_deg"] < 0.05 and err["trans"] < 1e-3 and err["scale_err"] < 1e-3, err
    assert isinstance(T, np.ndarray) and T.dtype == np.float64 and T.shape == (4, 4)


def test_refine_kwargs_reach_the_renderer():
    """n_views, width / height, radius, fov_deg and sh_degree are what the renderer is called
    with (a recording render_fn); radius_mult sizes the ring when radius is None."""
    calls = []

    def recording(means, quats, scales, opacities, colors, T_WC, K, width, height, *,
                  sh_degree=None, log_scales=False):
        calls.append(dict(shape=T_WC.shape, K=K, width=width, height=height, sh=sh_degree,
                          dist=jnp.linalg.norm(T_WC[:, :3, 3], axis=-1), k=colors.shape[1]))
        rgb = colors[:, 0, :] * 0.28209479177387814 + 0.5  # SH degree 0
        return blob_render(means, quats, scales, opacities, rgb, T_WC, K, width, height,
                           log_scales=log_scales)

    target = _blob_splat()
    rng = np.random.default_rng(5)
    target = target.replace(colors=jnp.asarray(rng.normal(size=(len(target), 4, 3)) * 0.3))
    source = _moved(target, _T([0, 0, 1], 2.0, [0.02, 0, 0]))
    c = np.asarray(target.means).mean(0)
    r95 = np.percentile(np.linalg.norm(np.asarray(target.means) - c, axis=1), 95)
    T, info = ph.refine_photometric(target, source, np.eye(4), n_views=5, width=20, height=16,
                                    radius=3.0, fov_deg=50.0, sh_degree=0, render_fn=recording,
                                    ladder=(1,), max_iters=1, dssim_weight=0.0)
    first = calls[0]  # the target render, eager, in the normalised (unit target radius) frame
    assert first["shape"] == (5, 4, 4) and (first["width"], first["height"]) == (20, 16)
    assert first["sh"] == 0 and first["k"] == 4
    np.testing.assert_allclose(np.asarray(first["dist"]), 3.0 / r95, rtol=1e-9)
    np.testing.assert_allclose(float(first["K"][0, 0]), 10.0 / np.tan(np.deg2rad(25.0)))
    assert info["radius"] == 3.0 and info["n_views"] == 5 and info["n_iters"] == 1
    assert info["dssim_weight"] == 0.0 and info["dssim"] is None and info["l1"] is not None
    cams, K, _ = ph.ring_for(target, 4, 20, 16, radius_mult=2.0)
    np.testing.assert_allclose(np.linalg.norm(cams[:, :3, 3] - c, axis=-1), 2.0 * r95)


def test_exposure_compensation_absorbs_a_colour_gain():
    """The source is the target, moved and darkened per channel: the fitted exposure undoes the
    gain (up to the ridge towards 1) and the pose is still recovered."""
    target = _blob_splat()
    gain = np.array([0.7, 0.8, 0.9])
    T_gt = _T([1, 2, 0.5], 5.0, [0.04, -0.02, 0.03], 1.05)
    source = _moved(target, T_gt)
    source = source.replace(colors=source.colors * jnp.asarray(gain))
    T, info = ph.refine_photometric(target, source, np.eye(4), transform="sim3",
                                    **dict(BLOB, max_iters=10))
    err = pose_error(T, T_gt)
    assert err["rot_deg"] < 0.1 and err["scale_err"] < 1e-3, err
    np.testing.assert_allclose(info["exposure"]["gain"], 1.0 / gain, rtol=0.06)
    np.testing.assert_allclose(info["exposure"]["bias"], 0.0, atol=0.05)


def test_max_iters_zero_returns_T_unchanged():
    g = _blob_splat()
    T0 = _T([0, 0, 1], 3.0, [0.1, 0, 0])
    T, info = ph.refine_photometric(g, g, T0, **dict(BLOB, max_iters=0))
    assert np.array_equal(T, T0) and info["n_iters"] == 0


@pytest.mark.parametrize("transform", ["sim3", pytest.param("se3", marks=pytest.mark.slow)])
def test_jacobian_matches_central_differences(transform):
    """float64: the linearised Jacobian (both jac_modes) vs central differences of the rows."""
    target = _blob_splat()
    source = _moved(target, _T([1, 0, 1], 4.0, [0.03, 0.01, 0.0], 1.05))
    res = ph.Photometric(n_views=2, width=16, height=16, render_fn=blob_render, dssim_weight=0.3)
    state = prepare_state(res, target, source, quality=None, transform="se3")
    state = eqx.tree_at(lambda st: st.sigma, state, jnp.asarray(1.0))
    T = jnp.asarray(_T([0, 1, 0], 2.0, [0.01, 0.02, -0.01], 1.02))
    dof = 6 if transform == "se3" else 7
    J = eqx.filter_jit(lambda r, st: r.linearize(T, st, transform)[1])(res, state)
    rows_at = eqx.filter_jit(lambda r, st, d: r.rows(splatreg.lie.retract(T, d), st).r[:, 0])
    eps = 1e-6
    fd = np.stack([(np.asarray(rows_at(res, state, eps * e)) -
                    np.asarray(rows_at(res, state, -eps * e))) / (2 * eps)
                   for e in jnp.eye(dof)], -1)
    np.testing.assert_allclose(np.asarray(J[:, 0, :]), fd, atol=1e-6 * np.abs(fd).max() + 1e-9)


@pytest.mark.slow
def test_jac_mode_vmap_equals_fwd():
    target = _blob_splat()
    source = _moved(target, _T([1, 0, 1], 4.0, [0.03, 0.01, 0.0], 1.05))
    T = jnp.asarray(_T([0, 1, 0], 2.0, [0.01, 0.02, -0.01], 1.02))
    Js = []
    for mode in ("fwd", "vmap"):
        res = ph.Photometric(n_views=2, width=16, height=16, render_fn=blob_render,
                             dssim_weight=0.3, jac_mode=mode)
        state = prepare_state(res, target, source, quality=None, transform="se3")
        Js.append(eqx.filter_jit(lambda r, st: r.linearize(T, st, "sim3")[1])(res, state))
    np.testing.assert_allclose(np.asarray(Js[1]), np.asarray(Js[0]), rtol=1e-9, atol=1e-12)


# --------------------------------------------------------------------------- the camera identity


def test_source_cameras_render_the_transformed_source():
    """Projecting T(source) from a camera == projecting the source from source_cameras (Sim(3)),
    and SH colours of the moved splat (SH rotated) == colours of the unmoved one there."""
    from splatreg.render.projection import splat_colors
    from splatreg.geometry.transform import apply_transform

    rng = np.random.default_rng(1)
    g = Gaussians(means=jnp.asarray(rng.normal(size=(50, 3))),
                  quats=jnp.asarray(rng.normal(size=(50, 4))),
                  scales=jnp.asarray(rng.uniform(0.01, 0.1, (50, 3))),
                  opacities=jnp.zeros(50), colors=jnp.asarray(rng.normal(size=(50, 16, 3))))
    T = _T([0.3, -1, 0.4], 37.0, [0.4, -0.2, 1.1], 1.3)
    moved = apply_transform(g, T)
    cams = jnp.asarray(camera_ring([0.4, -0.2, 1.1], 6.0, 3))
    src = source_cameras(jnp.asarray(T), cams)
    K = jnp.asarray(pinhole_intrinsics(64, 48))
    for c, cs in zip(cams, src):
        assert np.allclose(np.asarray(cs[:3, :3].T @ cs[:3, :3]), np.eye(3), atol=1e-12)
        uv = _project(moved.means, c, K)
        uv_s = _project(g.means, cs, K)
        np.testing.assert_allclose(uv, uv_s, atol=1e-9)
        np.testing.assert_allclose(np.asarray(splat_colors(moved.colors, moved.means, c)),
                                   np.asarray(splat_colors(g.colors, g.means, cs)), atol=1e-9)


def _project(means, T, K):
    p = (np.asarray(means) - np.asarray(T[:3, 3])) @ np.asarray(T[:3, :3])
    return (p[:, :2] / p[:, 2:]) @ np.asarray(K[:2, :2]).T + np.asarray(K[:2, 2])


def test_camera_ring_looks_at_the_center():
    c = np.array([1.0, -2.0, 0.5])
    cams = camera_ring(c, 3.0, 7)
    for T in cams:
        assert np.isclose(np.linalg.norm(T[:3, 3] - c), 3.0)
        assert np.allclose(T[:3, 2], (c - T[:3, 3]) / 3.0)  # optical axis through the centre
        assert np.isclose(np.linalg.det(T[:3, :3]), 1.0)
    with pytest.raises(ValueError, match="coincide"):
        look_at(c, c)


# --------------------------------------------------------------------------- image kernels


def test_gaussian_blur_matches_normalised_scipy_filter():
    from scipy.ndimage import gaussian_filter

    x = np.random.default_rng(2).uniform(size=(2, 13, 17, 3))
    sigma = 1.7
    got = np.asarray(jax.jit(gaussian_blur)(jnp.asarray(x), sigma))
    kw = dict(sigma=(0, sigma, sigma, 0), mode="constant", truncate=40.0)
    want = gaussian_filter(x, **kw) / gaussian_filter(np.ones_like(x), **kw)
    np.testing.assert_allclose(got, want, atol=1e-10)
    np.testing.assert_array_equal(np.asarray(gaussian_blur(jnp.asarray(x), 0.0)), x)


def test_dssim_map_matches_a_direct_numpy_ssim():
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(3)
    x = rng.uniform(size=(11, 14, 3))
    y = np.clip(x + 0.2 * rng.normal(size=x.shape), 0, 1)
    kw = dict(sigma=(1.5, 1.5, 0), mode="constant", truncate=40.0)
    g = lambda a: gaussian_filter(a, **kw) / gaussian_filter(np.ones_like(a), **kw)  # noqa
    mx, my = g(x), g(y)
    vx, vy, cxy = g(x * x) - mx**2, g(y * y) - my**2, g(x * y) - mx * my
    c1, c2 = 1e-4, 9e-4
    ssim = (2 * mx * my + c1) * (2 * cxy + c2) / ((mx**2 + my**2 + c1) * (vx + vy + c2))
    dssim = jax.jit(dssim_map)
    np.testing.assert_allclose(np.asarray(dssim(jnp.asarray(x), jnp.asarray(y))),
                               ((1 - ssim) / 2).mean(-1), atol=1e-10)
    assert np.allclose(np.asarray(dssim(jnp.asarray(x), jnp.asarray(x))), 0, atol=1e-12)


def test_fit_exposure_recovers_gain_and_bias():
    rng = np.random.default_rng(4)
    s = rng.uniform(size=(2, 9, 9, 3))
    a, b = np.array([0.8, 1.1, 1.3]), np.array([0.05, -0.02, 0.1])
    w = (rng.uniform(size=(2, 9, 9)) > 0.3).astype(float)
    ga, gb = fit_exposure(jnp.asarray(s), jnp.asarray(a * s + b), jnp.asarray(w), ridge=0.0)
    np.testing.assert_allclose(np.asarray(ga), a, atol=1e-10)
    np.testing.assert_allclose(np.asarray(gb), b, atol=1e-10)
    ga, gb = fit_exposure(jnp.asarray(s), jnp.asarray(s), jnp.zeros((2, 9, 9)))
    np.testing.assert_allclose(np.asarray(ga), 1.0)
    np.testing.assert_allclose(np.asarray(gb), 0.0, atol=1e-12)


# --------------------------------------------------------------------------- forwarding


def test_register_and_merge_forward_the_stage(monkeypatch, bottle_pair):
    target, source, _ = bottle_pair
    calls = []

    def stub(t, s, T, **kw):
        calls.append(kw)
        return np.asarray(T, np.float64), {"stub": True}

    import splatreg.pipelines.photometric_refine as stage

    monkeypatch.setattr(stage, "refine_photometric", stub)  # register imports it at call time
    res = splatreg.register(target, source, refine="photometric",
                            refine_kwargs={"n_views": 3, "max_iters": 5})
    assert res.info["refine"] == {"stub": True}
    assert calls[-1] == {"transform": "se3", "n_views": 3, "max_iters": 5}
    splatreg.merge([target, source], transform="se3", init=None, refine="photometric",
                   refine_kwargs={"width": 48})
    assert calls[-1]["width"] == 48 and calls[-1]["transform"] == "se3"
    assert calls[-1]["max_iters"] == splatreg.resolve_quality("full").refine_iters


# --------------------------------------------------------------------------- errors


def test_splats_without_colours_raise_naming_which():
    g = _blob_splat()
    bare = g.replace(colors=None)
    with pytest.raises(ValueError, match="source splat has no colours"):
        ph.refine_photometric(g, bare, np.eye(4), **BLOB)
    with pytest.raises(ValueError, match="target splat has no colours"):
        ph.refine_photometric(bare, g, np.eye(4), **BLOB)


def test_register_checks_the_stage_before_its_geometric_solve(monkeypatch):
    """No colours, an unknown or invalid refine_kwargs key, or 'transform' in refine_kwargs:
    register / merge raise before any solving starts."""
    def boom(*a, **k):
        raise AssertionError("the geometric solve should not start")

    monkeypatch.setattr(splatreg.pipelines.register, "_solve", boom)
    g = _blob_splat()
    bare = g.replace(colors=None)
    with pytest.raises(ValueError, match="source splat has no colours"):
        splatreg.register(g, bare, refine="photometric")
    with pytest.raises(ValueError, match="target splat has no colours"):
        splatreg.merge([bare, g], init=None, refine="photometric")
    for kw, match in (({"n_view": 3}, "unknown key"), ({"width": 2}, "width"),
                      ({"transform": "sim3"}, "transform="), ({"max_iters": None}, "max_iters"),
                      ({"ladder": (0.5,)}, "ladder")):
        with pytest.raises(ValueError, match=match):
            splatreg.register(g, g, refine="photometric", refine_kwargs=kw)
    with pytest.raises(ValueError, match="refine"):
        splatreg.register(g, g, refine="photo")


@pytest.mark.parametrize("kw, match", [
    ({"n_view": 3}, "unknown key"),
    ({"jac_mode": "rev"}, "jac_mode"),
    ({"n_views": 0}, "n_views"),
    ({"width": 4}, "width"),
    ({"dssim_weight": 1.5}, "dssim_weight"),
    ({"radius": -1.0}, "radius"),
    ({"max_iters": -2}, "max_iters"),
    ({"ladder": ()}, "ladder"),
    ({"ladder": (2, 0.5)}, "ladder"),
    ({"sh_degree": 5}, "sh_degree"),
    ({"render_fn": 3}, "render_fn"),
    ({"transform": "affine"}, "transform"),
])
def test_bad_keywords_raise(kw, match):
    g = _blob_splat()
    with pytest.raises(ValueError, match=match):
        ph.refine_photometric(g, g, np.eye(4), **{**BLOB, **kw})


def test_bad_transform_and_inputs_raise():
    g = _blob_splat()
    with pytest.raises(ValueError, match="scale"):
        ph.refine_photometric(g, g, _T([0, 0, 1], 1.0, [0, 0, 0], 1.2), **BLOB)
    with pytest.raises(ValueError, match=r"\(4, 4\)"):
        ph.refine_photometric(g, g, np.eye(3), **BLOB)
    with pytest.raises(ValueError, match="det"):
        ph.refine_photometric(g, g, np.diag([1.0, 1.0, -1.0, 1.0]), **BLOB)
    with pytest.raises(ValueError, match="Gaussians"):
        ph.refine_photometric(np.zeros((5, 3)), g, np.eye(4), **BLOB)


def test_photometric_residual_in_register():
    """The residual on its own in register(residuals=[...]) (bucket padding is hidden)."""
    target = _blob_splat(dtype=np.float32)
    T_gt = _T([1, 2, 0.5], 4.0, [0.05, -0.03, 0.02])
    res = splatreg.register(target, _moved(target, T_gt), max_iters=15, residuals=[
        splatreg.Photometric(width=24, height=24, n_views=3, render_fn=blob_render,
                             dssim_weight=0.0)])
    err = pose_error(res.T, T_gt)
    assert err["rot_deg"] < 0.01 and err["trans"] < 1e-4, err
