"""Gaussian-SDF field: value vs a NumPy reference, exact gradient vs central differences and
autodiff, truncation, chunking, masking, fallbacks, jit, dtypes, the index path and errors."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from splatreg.core.types import Gaussians
from splatreg.geometry.gaussian_sdf import (
    gaussian_sdf,
    gaussian_sdf_grad,
    sdf_field,
    sdf_field_trunc,
)

SIGMA = 0.15


def fib_sphere(m, radius=1.0):
    i = np.arange(m) + 0.5
    phi = np.arccos(1 - 2 * i / m)
    th = np.pi * (1 + 5**0.5) * i
    v = np.stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)], 1)
    return radius * v, v


def splat(means, opacities=None):
    m = len(means)
    op = np.zeros(m) if opacities is None else opacities
    return Gaussians(jnp.asarray(means), jnp.tile(jnp.array([[1.0, 0, 0, 0]]), (m, 1)),
                     jnp.full((m, 3), 0.01), jnp.asarray(op))


@pytest.fixture(scope="module")
def cloud():
    rng = np.random.default_rng(1)
    q, v = fib_sphere(300)
    q = q + 0.01 * rng.normal(size=q.shape)
    n = v + 0.1 * rng.normal(size=v.shape)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    w = rng.uniform(0.2, 1.0, len(q))
    d = rng.normal(size=(60, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    p = d * rng.uniform(0.75, 1.25, (60, 1))
    return q, n, w, p


def ref_field(q, n, w, p, sigma, k=None, radius=None):
    """Straight NumPy transcription of the proxy definition (value and n~)."""
    ds, ns = [], []
    for x in p:
        d2 = np.sum((x - q) ** 2, 1)
        sel = np.argsort(d2)[: len(q) if k is None else k]
        if radius is not None:
            sel = sel[d2[sel] <= radius**2]
        wi = w[sel] * np.exp(-d2[sel] / (2 * sigma**2))
        qt = (wi[:, None] * q[sel]).sum(0) / wi.sum()
        s = (wi[:, None] * n[sel]).sum(0)
        nt = s / np.linalg.norm(s)
        ds.append((x - qt) @ nt)
        ns.append(nt)
    return np.array(ds), np.array(ns)


def central_diff(fn, p, h=1e-5):
    g = np.zeros_like(p)
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        g[:, j] = (np.asarray(fn(p + e)) - np.asarray(fn(p - e))) / (2 * h)
    return g


def test_value_and_normal_match_numpy_reference(cloud):
    q, n, w, p = cloud
    d, g, nt = sdf_field(q, n, w, p, SIGMA, with_normal=True)
    rd, rn = ref_field(q, n, w, p, SIGMA)
    np.testing.assert_allclose(d, rd, atol=1e-12)
    np.testing.assert_allclose(nt, rn, atol=1e-12)
    d2, _, nt2 = sdf_field_trunc(q, n, w, p, SIGMA, k=30, trunc_sigmas=2.0, with_normal=True)
    rd2, rn2 = ref_field(q, n, w, p, SIGMA, k=30, radius=2.0 * SIGMA)
    np.testing.assert_allclose(d2, rd2, atol=1e-12)
    np.testing.assert_allclose(nt2, rn2, atol=1e-12)
    assert np.abs(rd2 - rd).max() > 1e-4  # the truncation really changes the field here


@pytest.mark.parametrize("trunc", [None, 2.0, 3.0])
def test_gradient_matches_central_differences(cloud, trunc):
    q, n, w, p = cloud
    if trunc is None:
        def fn(x):
            return sdf_field(q, n, w, x, SIGMA)
    else:
        def fn(x):
            return sdf_field_trunc(q, n, w, x, SIGMA, k=30, trunc_sigmas=trunc)
    d, g = fn(p)
    fd = central_diff(lambda x: fn(x)[0], p)
    assert np.abs(np.asarray(g)).max() > 0.5
    np.testing.assert_allclose(g, fd, atol=1e-8)
    # the exact gradient is not the normal proxy: it carries the Cov / normal-derivative terms
    _, _, nt = (sdf_field(q, n, w, p, SIGMA, with_normal=True) if trunc is None else
                sdf_field_trunc(q, n, w, p, SIGMA, k=30, trunc_sigmas=trunc, with_normal=True))
    assert np.abs(np.asarray(g) - np.asarray(nt)).max() > 1e-2


def test_closed_form_equals_autodiff(cloud):
    q, n, w, p = cloud
    _, g = sdf_field(q, n, w, p, SIGMA)
    ad = jax.vmap(jax.grad(lambda x: sdf_field(q, n, w, x[None], SIGMA)[0][0]))(jnp.asarray(p))
    np.testing.assert_allclose(g, ad, atol=1e-11)


def test_truncated_equals_full_when_radius_covers_everything(cloud):
    q, n, w, p = cloud
    d, g = sdf_field(q, n, w, p, SIGMA)
    dt, gt = sdf_field_trunc(q, n, w, p, SIGMA, k=len(q), trunc_sigmas=100.0)
    np.testing.assert_allclose(dt, d, atol=1e-13)
    np.testing.assert_allclose(gt, g, atol=1e-12)


def test_chunk_size_invariance(cloud):
    q, n, w, p = cloud
    for fn in (lambda c: sdf_field(q, n, w, p, SIGMA, chunk_size=c),
               lambda c: sdf_field_trunc(q, n, w, p, SIGMA, k=30, trunc_sigmas=3.0, chunk_size=c)):
        d0, g0 = fn(4096)
        for c in (7,):
            d1, g1 = fn(c)
            np.testing.assert_allclose(d1, d0, atol=1e-14)
            np.testing.assert_allclose(g1, g0, atol=1e-13)


def test_anchor_mask_equals_dropping_anchors(cloud):
    q, n, w, p = cloud
    rng = np.random.default_rng(3)
    junk = rng.normal(size=(25, 3)) * 0.3  # near the queries: would matter if not masked
    qp, npd = np.concatenate([q, junk]), np.concatenate([n, -np.ones((25, 3)) / 3**0.5])
    wp, mask = np.concatenate([w, np.ones(25)]), np.arange(len(qp)) < len(q)
    tr = dict(k=30, trunc_sigmas=3.0)
    for a, b in [(sdf_field(q, n, w, p, SIGMA), sdf_field(qp, npd, wp, p, SIGMA, anchor_mask=mask)),
                 (sdf_field_trunc(q, n, w, p, SIGMA, **tr),
                  sdf_field_trunc(qp, npd, wp, p, SIGMA, anchor_mask=mask, **tr))]:
        np.testing.assert_allclose(b[0], a[0], atol=1e-12)
        np.testing.assert_allclose(b[1], a[1], atol=1e-11)


def test_sign_on_sphere_and_distance():
    q, v = fib_sphere(2000)
    r = np.linspace(0.8, 1.2, 41)
    p = r[:, None] * np.array([[0.36, 0.48, 0.8]])
    d, nt = gaussian_sdf(splat(q), p, sigma=0.08, normals=v)
    d = np.asarray(d)
    assert np.all(d[r < 0.99] < 0) and np.all(d[r > 1.01] > 0)
    np.testing.assert_allclose(d, r - 1, atol=0.01)
    np.testing.assert_allclose(np.linalg.norm(nt, axis=1), 1, atol=1e-12)
    # estimated normals (normals=None) are outward, so the sign convention holds too
    d_est, _ = gaussian_sdf(splat(q), p, sigma=0.08, knn=16)
    np.testing.assert_allclose(d_est, d, atol=0.01)


def test_use_opacity_weights_by_sigmoid_of_logits():
    g = np.stack(np.meshgrid(np.linspace(-1, 1, 21), np.linspace(-1, 1, 21)), -1).reshape(-1, 2)
    a = np.c_[g, np.zeros(len(g))]
    b = np.c_[g, np.full(len(g), 0.1)]
    means, normals = np.r_[a, b], np.tile([0.0, 0, 1], (2 * len(g), 1))
    logits = np.r_[np.full(len(g), 6.0), np.full(len(g), -6.0)]
    p = np.array([[0.0, 0.0, 0.05], [0.1, -0.2, 0.05]])
    d_plain, _ = gaussian_sdf(splat(means, logits), p, sigma=0.1, normals=normals)
    d_op, _ = gaussian_sdf(splat(means, logits), p, sigma=0.1, normals=normals, use_opacity=True)
    np.testing.assert_allclose(d_plain, 0.0, atol=1e-9)  # midway between equal sheets
    assert np.all(np.asarray(d_op) > 0.045)  # the opaque sheet at z=0 dominates
    ref, _ = sdf_field(means, normals, jax.nn.sigmoid(jnp.asarray(logits)), p, 0.1)
    np.testing.assert_allclose(d_op, ref, atol=1e-14)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_far_query_fallback_is_finite_unit_normal(cloud, dtype):
    q, n, w, _ = cloud
    far = np.array([[40.0, 0, 0], [0, -300.0, 5.0], [1e4, 1e4, 0]], dtype)
    for d, g, nt in (sdf_field(q.astype(dtype), n, w, far, SIGMA, with_normal=True),
                     sdf_field_trunc(q, n, w, far, SIGMA, k=30, trunc_sigmas=3.0,
                                     with_normal=True)):
        assert d.dtype == dtype and np.all(np.isfinite(d)) and np.all(np.isfinite(g))
        np.testing.assert_allclose(np.linalg.norm(g, axis=1), 1, atol=1e-5)
        np.testing.assert_array_equal(g, nt)
    # truncated with no anchor in range: nearest-anchor signed distance along its normal
    d, g, nt = sdf_field_trunc(q, n, w, far, SIGMA, k=30, trunc_sigmas=3.0, with_normal=True)
    i = np.argmin(((far[:, None].astype(np.float64) - q[None]) ** 2).sum(-1), 1)
    np.testing.assert_allclose(nt, n[i].astype(dtype), rtol=1e-6)
    np.testing.assert_allclose(d, np.sum((far - q[i]) * n[i], 1), rtol=1e-5)


def test_float32_follows_input_and_tracks_float64(cloud):
    q, n, w, p = cloud
    d64, g64 = sdf_field(q, n, w, p, SIGMA)
    f = np.float32
    for d32, g32 in (sdf_field(q.astype(f), n.astype(f), w.astype(f), p.astype(f), SIGMA),
                     sdf_field_trunc(q.astype(f), n, w, p.astype(f), SIGMA, k=300,
                                     trunc_sigmas=50.0)):
        assert d32.dtype == jnp.float32 and g32.dtype == jnp.float32
        np.testing.assert_allclose(d32, d64, atol=2e-5)
        np.testing.assert_allclose(g32, g64, atol=5e-4)


def test_jit_with_traced_sigma_equals_eager(cloud):
    q, n, w, p = cloud
    eager = sdf_field_trunc(q, n, w, p, SIGMA, k=30, trunc_sigmas=3.0)
    jitted = jax.jit(lambda s, t: sdf_field_trunc(q, n, w, p, s, k=30, trunc_sigmas=t))(
        SIGMA, 3.0)
    np.testing.assert_allclose(jitted[0], eager[0], atol=1e-14)
    np.testing.assert_allclose(jitted[1], eager[1], atol=1e-13)

    def body(i, acc):  # the way a solver calls it: inside a compiled loop
        return acc + sdf_field_trunc(q, n, w, p, SIGMA * (1 + i), k=30, trunc_sigmas=3.0)[0]

    looped = jax.jit(lambda: jax.lax.fori_loop(0, 2, body, jnp.zeros(len(p))))()
    ref = eager[0] + sdf_field_trunc(q, n, w, p, 2 * SIGMA, k=30, trunc_sigmas=3.0)[0]
    np.testing.assert_allclose(looped, ref, atol=1e-13)


def test_vmap_over_query_sets_equals_loop(cloud):
    q, n, w, p = cloud
    batch = jnp.stack([jnp.asarray(p), jnp.asarray(p[::-1] * 1.05)])
    sig = jnp.array([SIGMA, 1.3 * SIGMA])
    d, g = jax.vmap(lambda x, s: sdf_field_trunc(q, n, w, x, s, k=30, trunc_sigmas=3.0))(batch, sig)
    for b in range(2):
        db, gb = sdf_field_trunc(q, n, w, batch[b], sig[b], k=30, trunc_sigmas=3.0)
        np.testing.assert_allclose(d[b], db, atol=1e-14)
        np.testing.assert_allclose(g[b], gb, atol=1e-13)


def test_shell_outputs_normal_vs_gradient(cloud):
    q, n, w, p = cloud
    g = splat(q)
    d1, nt = gaussian_sdf(g, p, sigma=SIGMA, normals=n)
    d2, grad = gaussian_sdf_grad(g, p, sigma=SIGMA, normals=n)
    rd, rn = sdf_field(q, n, None, p, SIGMA)
    np.testing.assert_allclose(d1, d2, atol=0)
    np.testing.assert_allclose(grad, rn, atol=0)
    np.testing.assert_allclose(np.linalg.norm(nt, axis=1), 1, atol=1e-12)
    d3, g3 = gaussian_sdf_grad(g, p, sigma=SIGMA, normals=n, trunc_sigmas=2.0, knn=30)
    r3 = sdf_field_trunc(q, n, None, p, SIGMA, k=30, trunc_sigmas=2.0)
    np.testing.assert_allclose(g3, r3[1], atol=0)
    e_d, e_g = gaussian_sdf_grad(g, np.zeros((0, 3)), sigma=SIGMA, normals=n)
    assert e_d.shape == (0,) and e_g.shape == (0, 3)


def test_index_path_equals_brute_path(cloud):
    si = pytest.importorskip("splatreg.search.index")
    q, n, w, p = cloud
    index = si.build_index(jnp.asarray(q))
    brute = gaussian_sdf_grad(splat(q), p, sigma=SIGMA, normals=n, trunc_sigmas=3.0, knn=30)
    idx = gaussian_sdf_grad(splat(q), p, sigma=SIGMA, normals=n, trunc_sigmas=3.0, knn=30,
                            index=index)
    np.testing.assert_allclose(idx[0], brute[0], atol=1e-15)
    np.testing.assert_allclose(idx[1], brute[1], atol=1e-14)
    dn, nn = gaussian_sdf(splat(q), p, sigma=SIGMA, normals=n, trunc_sigmas=3.0, knn=30,
                          index=index)
    np.testing.assert_allclose(dn, brute[0], atol=1e-15)
    assert np.abs(np.asarray(nn) - np.asarray(idx[1])).max() > 1e-3  # n~ vs grad d


@pytest.mark.parametrize("kwargs, match", [
    (dict(sigma=0.0), "sigma"),
    (dict(sigma=-1.0), "sigma"),
    (dict(sigma=float("nan")), "sigma"),
    (dict(sigma=[0.1, 0.2]), "sigma"),
    (dict(sigma=0.1, trunc_sigmas=0.0), "trunc_sigmas"),
    (dict(sigma=0.1, knn=0), "knn"),
    (dict(sigma=0.1, chunk_size=0), "chunk_size"),
    (dict(sigma=0.1, normals=np.ones((5, 3))), "normals"),
    (dict(sigma=0.1, normals=np.ones((10, 2))), "normals"),
])
def test_bad_arguments_raise_naming_the_field(kwargs, match):
    q, v = fib_sphere(10)
    kw = dict(normals=v) | kwargs
    for fn in (gaussian_sdf, gaussian_sdf_grad):
        with pytest.raises(ValueError, match=match):
            fn(splat(q), np.zeros((2, 3)), **kw)


@pytest.mark.parametrize("points, match", [
    (np.zeros((4, 2)), "points"),
    (np.zeros(3), "points"),
    (np.array([[0.0, np.nan, 0.0]]), "points"),
    (np.zeros((2, 3), np.int32), "points"),
])
def test_malformed_points_raise(points, match):
    q, v = fib_sphere(10)
    with pytest.raises(ValueError, match=match):
        gaussian_sdf(splat(q), points, sigma=0.1, normals=v)


def test_empty_splat_raises():
    with pytest.raises(ValueError, match="empty"):
        gaussian_sdf_grad(splat(np.zeros((0, 3))), np.zeros((2, 3)), sigma=0.1)
    with pytest.raises(ValueError, match="gaussians"):
        gaussian_sdf(np.zeros((4, 3)), np.zeros((2, 3)), sigma=0.1)
