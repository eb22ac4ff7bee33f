"""splatreg.render: tiled rasteriser vs a brute-force per-pixel renderer, gradients vs finite
differences (float64), jit / vmap / batched cameras, SH colour, alpha / depth sanity, errors."""

import importlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import splatreg
from splatreg.core.lie import retract, se3_exp
from splatreg.core.types import Gaussians
from splatreg.render import (capacity_bucket, count_overlaps, overlap_capacity, render,
                             render_gaussians)
from splatreg.geometry.sh import eval_sh

W, H = 24, 20  # not a multiple of the tile: exercises padding / cropping
TILE = 8
FAST = dict(tile=TILE, chunk=4)  # several chunks per tile: exercises the chunk scan and skips


# --------------------------------------------------------------------------- brute force


@jax.jit
def _pinhole_and_jacobian(p, K):
    """Pinhole map of a camera point and its Jacobian by autodiff (independent of the kernel)."""
    pinhole = lambda q: K[:2, :2] @ (q[:2] / q[2]) + K[:2, 2]  # noqa: E731
    return pinhole(p), jax.jacfwd(pinhole)(p)


def _reference_projection(p_cam, Sigma_cam, K, near, eps2d):
    """Per-Gaussian (mean2d, conic), ``None`` behind ``near``."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    out = []
    for p, S in zip(p_cam, Sigma_cam):
        if p[2] <= near:
            out.append(None)
            continue
        # the documented frustum clamp of x/z, y/z (15% of the image beyond each edge)
        xz = np.clip(p[0] / p[2], -cx / fx - 0.15 * W / fx, (W - cx) / fx + 0.15 * W / fx)
        yz = np.clip(p[1] / p[2], -cy / fy - 0.15 * H / fy, (H - cy) / fy + 0.15 * H / fy)
        _, J = _pinhole_and_jacobian(jnp.asarray([xz * p[2], yz * p[2], p[2]]), jnp.asarray(K))
        mean2d, _ = _pinhole_and_jacobian(jnp.asarray(p), jnp.asarray(K))
        J = np.asarray(J)
        cov = J @ S @ J.T + eps2d * np.eye(2)
        out.append((np.asarray(mean2d), np.linalg.inv(cov)))
    return out


def render_reference(means, quats, scales, opac, rgb, T_WC, K, background=None, near=0.01,
                     eps2d=0.3, alpha_min=1.0 / 255.0):
    """Per-pixel compositing over ALL Gaussians sorted by depth (numpy float64).

    ``opac`` activated, ``rgb (N, 3)`` the per-Gaussian colours already evaluated."""
    means, quats, scales, opac, rgb, T_WC, K = (
        np.asarray(a, np.float64) for a in (means, quats, scales, opac, rgb, T_WC, K)
    )
    R = Rotation.from_quat(quats, scalar_first=True).as_matrix()
    Sigma = R @ (scales[:, :, None] ** 2 * np.swapaxes(R, 1, 2))
    R_WC, t_WC = T_WC[:3, :3], T_WC[:3, 3]
    p_cam = (means - t_WC) @ R_WC
    proj = _reference_projection(p_cam, R_WC.T @ Sigma @ R_WC, K, near, eps2d)
    jj, ii = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    pix = np.stack([jj.ravel(), ii.ravel()], -1)
    alpha = np.zeros((len(pix), len(means)))
    for n, pr in enumerate(proj):
        if pr is None:
            continue
        d = pix - pr[0]
        a = np.minimum(0.99, opac[n] * np.exp(-0.5 * np.einsum("pi,ij,pj->p", d, pr[1], d)))
        alpha[:, n] = np.where(a >= alpha_min, a, 0.0)
    order = np.argsort(p_cam[:, 2], kind="stable")
    a = alpha[:, order]
    trans = np.cumprod(np.concatenate([np.ones((len(pix), 1)), 1 - a], 1), 1)
    w = a * trans[:, :-1]
    bg = np.zeros(3) if background is None else np.asarray(background)
    img = w @ rgb[order] + trans[:, -1:] * bg
    acc = 1 - trans[:, -1]
    dep = w @ p_cam[order, 2]
    depth = np.where(acc >= 1e-6, dep / np.where(acc >= 1e-6, acc, 1), 0)
    return img.reshape(H, W, 3), depth.reshape(H, W), acc.reshape(H, W)


# --------------------------------------------------------------------------- scenes


def _camera(seed=0, dtype=np.float64):
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(size=3) * 0.5).as_matrix()
    T[:3, 3] = rng.normal(size=3)
    K = np.array([[30.0, 0.0, W / 2 + 0.7], [0.0, 28.0, H / 2 - 0.4], [0.0, 0.0, 1.0]])
    return T.astype(dtype), K.astype(dtype)


def _scene(n=12, seed=0, sh_degree=None, dtype=np.float64, T_WC=None, K=None):
    """Gaussians in front of the camera ``T_WC`` (depths 2..4, covering the image)."""
    rng = np.random.default_rng(seed + 100)
    z = rng.uniform(2.0, 4.0, n)
    uv = rng.uniform([-2, -2], [W + 2, H + 2], (n, 2))
    x = (uv[:, 0] - K[0, 2]) / K[0, 0] * z
    y = (uv[:, 1] - K[1, 2]) / K[1, 1] * z
    p_cam = np.stack([x, y, z], -1)
    means = p_cam @ T_WC[:3, :3].T + T_WC[:3, 3]
    quats = rng.normal(size=(n, 4))
    scales = rng.uniform(0.06, 0.3, (n, 3))
    logits = rng.uniform(-1.0, 1.7, n)  # sigmoid in ~[0.27, 0.85]: never hits the 0.99 clamp
    if sh_degree is None:
        colors = rng.uniform(0.0, 1.0, (n, 3))
    else:
        colors = rng.normal(scale=0.3, size=(n, (sh_degree + 1) ** 2, 3))
    c = lambda a: jnp.asarray(a, dtype)  # noqa: E731
    return Gaussians(c(means), c(quats), c(scales), c(logits), c(colors))


@pytest.fixture(scope="module")
def cam():
    return _camera(0)


@pytest.fixture(scope="module")
def scene(cam):
    return _scene(12, 0, T_WC=cam[0], K=cam[1])


def _ref_of(g, T, K, rgb=None, **kw):
    opac = jax.nn.sigmoid(g.opacities)
    rgb = g.colors if rgb is None else rgb
    return render_reference(g.means, g.quats, g.scales, opac, rgb, T, K, **kw)


# --------------------------------------------------------------------------- exactness


def test_matches_brute_force(scene, cam):
    T, K = cam
    bg = np.array([0.2, 0.3, 0.1])
    out = render_gaussians(scene, T, K, W, H, background=bg, t_min=0.0, return_info=True, **FAST)
    rgb, depth, acc = _ref_of(scene, T, K, background=bg)
    assert int(out["info"]["n_truncated_tiles"]) == 0 and int(out["info"]["n_dropped"]) == 0
    assert acc.max() > 0.5 and (acc > 1e-3).mean() > 0.5  # the scene really covers the image
    np.testing.assert_allclose(out["rgb"], rgb, atol=1e-9)
    np.testing.assert_allclose(out["alpha"], acc, atol=1e-9)
    np.testing.assert_allclose(out["depth"], depth, atol=1e-7)


def test_float32_close_to_brute_force_with_early_stop(cam):
    T, K = cam
    g = _scene(12, 3, dtype=np.float32, T_WC=T, K=K)
    out = render_gaussians(g, T.astype(np.float32), K.astype(np.float32), W, H)  # defaults
    assert out["rgb"].dtype == jnp.float32 and out["depth"].dtype == jnp.float32
    rgb, depth, acc = _ref_of(g, T, K)
    np.testing.assert_allclose(out["rgb"], rgb, atol=1e-4)
    np.testing.assert_allclose(out["alpha"], acc, atol=1e-4)


def _per_tile_max(img):
    out = np.zeros((3, 3))
    for ty in range(3):
        for tx in range(3):
            out[ty, tx] = img[ty * TILE:(ty + 1) * TILE, tx * TILE:(tx + 1) * TILE].max()
    return out


def test_max_per_tile_keeps_the_nearest_and_is_reported(scene, cam):
    T, K = cam
    k = 3
    full = render_gaussians(scene, T, K, W, H, t_min=0.0, return_info=True, **FAST)
    cut = render_gaussians(scene, T, K, W, H, t_min=0.0, max_per_tile=k, return_info=True,
                           **FAST)
    counts = np.asarray(cut["info"]["tile_counts"])
    np.testing.assert_array_equal(counts, full["info"]["tile_counts"])
    assert int(cut["info"]["n_truncated_tiles"]) == int((counts > k).sum()) > 0
    # untruncated tiles are exact; truncated tiles differ
    diff = _per_tile_max(np.abs(np.asarray(cut["rgb"]) - np.asarray(full["rgb"])).max(-1))
    assert np.all(diff[counts <= k] < 1e-12)
    assert np.any(diff[counts > k] > 1e-6)
    # ... and equal brute force over each tile's k nearest Gaussians
    z = np.asarray((scene.means - T[:3, 3]) @ T[:3, :3])[:, 2]
    ty, tx = np.argwhere(counts > k)[0]
    near = []
    for n in np.argsort(z):
        _, _, acc = _ref_of(scene.subset(np.array([n])), T, K)
        if acc[ty * TILE:(ty + 1) * TILE, tx * TILE:(tx + 1) * TILE].max() > 0:
            near.append(n)
    rgb, _, _ = _ref_of(scene.subset(np.array(near[:k])), T, K)
    sl = np.s_[ty * TILE:(ty + 1) * TILE, tx * TILE:(tx + 1) * TILE]
    np.testing.assert_allclose(np.asarray(cut["rgb"])[sl], rgb[sl], atol=1e-9)


def test_capacity_drops_the_farthest_overlaps(scene, cam):
    T, K = cam
    full = render_gaussians(scene, T, K, W, H, t_min=0.0, return_info=True, **FAST)
    z = np.asarray((scene.means - T[:3, 3]) @ T[:3, :3])[:, 2]
    far, rest = np.argmax(z), np.argsort(z)[:-1]
    n_far = int(render_gaussians(scene.subset(np.array([far])), T, K, W, H,
                                 return_info=True, **FAST)["info"]["n_overlaps"])
    total = int(full["info"]["n_overlaps"])
    assert n_far > 0 and total == int(np.asarray(full["info"]["tile_counts"]).sum())
    assert count_overlaps(scene.means, scene.quats, scene.scales, scene.opacities, T, K, W, H,
                          tile=TILE) == total
    # eager default: capacity sized from the count (a bucket), nothing dropped
    assert int(full["info"]["capacity"]) == capacity_bucket(total)
    cut = render_gaussians(scene, T, K, W, H, t_min=0.0, capacity=total - n_far,
                           return_info=True, **FAST)
    assert int(cut["info"]["n_dropped"]) == n_far
    rgb, _, _ = _ref_of(scene.subset(rest), T, K)
    np.testing.assert_allclose(cut["rgb"], rgb, atol=1e-9)


def test_overlap_capacity_is_the_bucket_of_the_largest_count(scene, cam):
    T, K = cam
    parts = (scene, scene.subset(np.arange(4)))  # two views: the scene and a part of it
    views = [(g.means, g.quats, g.scales, g.opacities, T, g.log_scales) for g in parts]
    counts = [count_overlaps(*v[:5], K, W, H, log_scales=v[5]) for v in views]
    assert counts[0] > counts[1] > 0
    assert overlap_capacity(views, K, W, H) == capacity_bucket(2 * counts[0])
    # a margin past the smallest bucket: the capacity follows the larger count and the margin
    big = overlap_capacity(views[::-1], K, W, H, margin=400)
    assert big == capacity_bucket(400 * counts[0]) > capacity_bucket(400 * counts[1])
    assert overlap_capacity(views[1:], K, W, H, margin=400) == capacity_bucket(400 * counts[1])


def test_counts_cover_every_contributing_gaussian(scene, cam):
    T, K = cam
    out = render_gaussians(scene, T, K, W, H, return_info=True, **FAST)
    counts = np.array(out["info"]["tile_counts"])
    # brute force: Gaussians with alpha >= alpha_min on some pixel of the tile
    for n in range(len(scene)):
        single = scene.subset(np.array([n]))
        _, _, acc = _ref_of(single, T, K)
        for ty in range(3):
            for tx in range(3):
                if acc[ty * TILE:(ty + 1) * TILE, tx * TILE:(tx + 1) * TILE].max() > 0:
                    counts[ty, tx] -= 1
    assert counts.min() >= 0


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_sh_colours_match_reference(cam, degree):
    T, K = cam
    g = _scene(10, 7, sh_degree=3, T_WC=T, K=K)
    # degree 3 goes through sh_degree=None (the full degree of the coefficients)
    out = render_gaussians(g, T, K, W, H, sh_degree=None if degree == 3 else degree, t_min=0.0,
                           **FAST)
    dirs = np.asarray(g.means) - T[:3, 3]
    k = (degree + 1) ** 2
    rgb_n = np.maximum(np.asarray(eval_sh(g.colors[:, :k], jnp.asarray(dirs))) + 0.5, 0.0)
    rgb, _, _ = _ref_of(g, T, K, rgb=rgb_n)
    np.testing.assert_allclose(out["rgb"], rgb, atol=1e-9)
    if degree > 0:  # view dependence is really there
        dc = render_gaussians(g, T, K, W, H, sh_degree=0, t_min=0.0, **FAST)
        assert np.abs(np.asarray(dc["rgb"]) - np.asarray(out["rgb"])).max() > 1e-3


# --------------------------------------------------------------------------- gradients


def _gradient_setup(cam):
    """A scene with a Gaussian behind the camera and one on its centre (must not poison the
    gradients), and a loss of (pose tangent, every splat array)."""
    T, K = cam
    g = _scene(12, 2, T_WC=T, K=K)
    bad = np.asarray(g.means).copy()
    bad[0] = T[:3, 3] - T[:3, 2]
    bad[1] = T[:3, 3]
    g = g.replace(means=jnp.asarray(bad))
    target = jnp.asarray(np.random.default_rng(6).uniform(0, 1, (H, W, 3)))

    def loss(delta, *arrays):
        out = render(*arrays, retract(T, delta), K, W, H, **FAST)
        return jnp.sum((out["rgb"] - target) ** 2) + 0.1 * jnp.sum(out["depth"] * out["alpha"])

    args = (jnp.asarray([0.01, -0.02, 0.015, 0.01, 0.005, -0.01]),
            g.means, g.quats, g.scales, g.opacities, g.colors)
    return jax.jit(loss), args


def test_gradients_match_finite_differences(cam):
    """Pose tangent (6-dof, right perturbation) and every splat array, central FD in float64."""
    loss, args = _gradient_setup(cam)
    grads = jax.jit(jax.grad(loss, argnums=tuple(range(6))))(*args)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in grads)
    eps = 1e-6

    def fd(i, v):
        shift = lambda s: loss(*[a + s * v if j == i else a for j, a in enumerate(args)])  # noqa
        return float((shift(eps) - shift(-eps)) / (2 * eps))

    pose_fd = np.array([fd(0, e) for e in jnp.eye(6)])
    assert np.abs(grads[0]).max() > 1e-2
    np.testing.assert_allclose(grads[0], pose_fd, rtol=1e-5, atol=1e-6 * np.abs(pose_fd).max())
    assert np.abs(np.asarray(grads[1])).max() > 1e-3 and np.abs(np.asarray(grads[5])).max() > 1e-3
    rng = np.random.default_rng(7)
    for i in range(1, 6):
        v = jnp.asarray(rng.normal(size=args[i].shape))
        np.testing.assert_allclose(jnp.vdot(grads[i], v), fd(i, v), rtol=1e-5, atol=1e-8)


@pytest.mark.slow
def test_forward_mode_matches_reverse_mode(cam):
    """jacfwd goes through the same chunk skips (lax.cond) as grad."""
    loss, args = _gradient_setup(cam)
    pose = lambda d: loss(d, *args[1:])  # noqa: E731
    np.testing.assert_allclose(jax.jacfwd(pose)(args[0]), jax.grad(pose)(args[0]), rtol=1e-9,
                               atol=1e-12)


# --------------------------------------------------------------------------- transforms


def test_jit_equals_eager(scene, cam):
    T, K = cam
    f = jax.jit(lambda T_: render_gaussians(scene, T_, K, W, H, **FAST))
    a, b = f(jnp.asarray(T)), render_gaussians(scene, T, K, W, H, **FAST)
    for key in ("rgb", "depth", "alpha"):
        np.testing.assert_allclose(a[key], b[key], atol=1e-12)


def test_vmap_and_batched_cameras_equal_loop(scene, cam):
    T, K = cam
    deltas = np.array([[0, 0, 0, 0, 0, 0], [0.05, 0, 0, 0, 0.03, 0], [0, -0.04, 0.1, 0.02, 0, 0]])
    Ts = jnp.asarray(T) @ se3_exp(jnp.asarray(deltas, jnp.float64))
    loop = [render_gaussians(scene, t, K, W, H, **FAST) for t in Ts]
    vm = jax.vmap(lambda t: render_gaussians(scene, t, K, W, H, **FAST))(Ts)
    batched = render_gaussians(scene, Ts, np.stack([K] * 3), W, H, **FAST)  # per-camera K
    for key in ("rgb", "depth", "alpha"):
        ref = np.stack([np.asarray(o[key]) for o in loop])
        np.testing.assert_allclose(vm[key], ref, atol=1e-12)
        np.testing.assert_allclose(batched[key], ref, atol=1e-12)


# --------------------------------------------------------------------------- sanity


def test_empty_view_gives_zero_alpha_and_background(scene, cam):
    T, K = cam
    away = np.asarray(T) @ np.diag([-1.0, 1.0, -1.0, 1.0])  # turned around (still a rotation)
    bg = np.array([0.1, 0.5, 0.9])
    out = render_gaussians(scene, away, K, W, H, background=bg, return_info=True, **FAST)
    assert float(jnp.max(out["alpha"])) == 0.0 and float(jnp.max(out["depth"])) == 0.0
    np.testing.assert_allclose(out["rgb"], np.broadcast_to(bg, (H, W, 3)), atol=0)
    assert int(out["info"]["tile_counts"].sum()) == 0


def test_opaque_gaussian_depth_and_alpha():
    K = np.array([[40.0, 0, W / 2], [0, 40.0, H / 2], [0, 0, 1]])
    g = Gaussians(jnp.asarray([[0.0, 0.0, 3.0]]), jnp.asarray([[1.0, 0, 0, 0]]),
                  jnp.asarray([[20.0, 20.0, 20.0]]), jnp.log(jnp.asarray([9.0])),  # sigmoid: 0.9
                  jnp.asarray([[1.0, 0.5, 0.0]]))
    out = render_gaussians(g, np.eye(4), K, W, H, return_info=True, **FAST)
    np.testing.assert_allclose(out["depth"], 3.0, atol=1e-12)
    np.testing.assert_allclose(out["alpha"], 0.9, atol=2e-3)  # huge Gaussian: flat at its peak
    np.testing.assert_allclose(out["rgb"][..., 1], 0.5 * out["alpha"], atol=1e-12)
    assert float(out["alpha"].max()) <= 0.9


def test_log_scales_and_activated_opacity_conventions(scene, cam):
    T, K = cam
    a = render_gaussians(scene, T, K, W, H, **FAST)
    b = render(scene.means, scene.quats, jnp.log(scene.scales), jax.nn.sigmoid(scene.opacities),
               scene.colors, T, K, W, H, log_scales=True, opacity_is_logit=False, **FAST)
    np.testing.assert_allclose(a["rgb"], b["rgb"], atol=1e-12)


def test_callable_module_and_exports(scene, cam):
    T, K = cam
    mod = importlib.import_module("splatreg.render")
    a = mod(scene.means, scene.quats, scene.scales, scene.opacities, scene.colors, T, K, W, H,
            **FAST)
    b = splatreg.render(scene.means, scene.quats, scene.scales, scene.opacities, scene.colors,
                        T, K, W, H, **FAST)
    np.testing.assert_allclose(a["rgb"], b["rgb"], atol=0)
    from splatreg import functional

    assert splatreg.render is mod and functional.render is render
    assert callable(splatreg.render_gaussians) and callable(splatreg.count_overlaps)


# --------------------------------------------------------------------------- errors


@pytest.mark.parametrize("change, match", [
    (dict(K=np.eye(3)[:2]), "K"),
    (dict(K=np.eye(4)), "K"),
    (dict(T_WC=np.eye(3)), "T_WC"),
    (dict(width=0), "width"),
    (dict(height=-3), "height"),
    (dict(width=12.0), "width"),
    (dict(tile=0), "tile"),
    (dict(max_per_tile=0), "max_per_tile"),
    (dict(capacity=2.5), "capacity"),
    (dict(sh_degree=1), "sh_degree"),
    (dict(background=np.zeros(4)), "background"),
    (dict(quats=np.zeros((5, 4))), "quats"),
    (dict(colors=np.zeros((12, 5, 3))), "colors"),
    (dict(opacities=np.zeros((12, 2))), "opacities"),
])
def test_bad_input_raises(scene, cam, change, match):
    T, K = cam
    kw = dict(means=scene.means, quats=scene.quats, scales=scene.scales,
              opacities=scene.opacities, colors=scene.colors, T_WC=T, K=K, width=W, height=H)
    kw.update(change)
    with pytest.raises(ValueError, match=match):
        render(**kw)


def test_render_gaussians_needs_colors(scene, cam):
    T, K = cam
    with pytest.raises(ValueError, match="colors"):
        render_gaussians(scene.replace(colors=None), T, K, W, H)
    with pytest.raises(ValueError, match="sh_degree"):
        render_gaussians(_scene(4, 1, sh_degree=1, T_WC=T, K=K), T, K, W, H, sh_degree=2)
