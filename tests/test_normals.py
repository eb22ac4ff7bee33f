"""Anchor normals: PCA exactness, outward orientation on closed shapes (sphere, box, torus),
agreement with a trained splat's flat Gaussians, the index path and errors."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import SPLATS, require_data

from splatreg.core.types import Gaussians
from splatreg.geometry.normals import estimate_anchor_normals, orient_away_from, pca_normals


def sphere(m, rng, noise=0.002):
    v = rng.normal(size=(m, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return v + noise * rng.normal(size=v.shape), v


def box_surface(m, rng, half=(1.0, 0.6, 0.4)):
    half = np.asarray(half)
    areas = np.array([half[1] * half[2], half[0] * half[2], half[0] * half[1]]).repeat(2)
    face = rng.choice(6, size=m, p=areas / areas.sum())
    axis, side = face // 2, np.where(face % 2, 1.0, -1.0)
    p = rng.uniform(-1, 1, size=(m, 3)) * half
    p[np.arange(m), axis] = side * half[axis]
    n = np.zeros((m, 3))
    n[np.arange(m), axis] = side
    edge_dist = np.min(np.where(np.eye(3)[axis] > 0, np.inf, half - np.abs(p)), axis=1)
    return p, n, edge_dist


def torus(m, rng, big=1.0, small=0.35):
    u, v = rng.uniform(0, 2 * np.pi, (2, m))
    ring = np.stack([np.cos(u), np.sin(u), np.zeros(m)], 1)
    n = np.cos(v)[:, None] * ring + np.sin(v)[:, None] * np.array([0, 0, 1.0])
    return big * ring + small * n, n


def test_sphere_normals_are_unit_and_outward(rng):
    p, v = sphere(1500, rng)
    for orient in ("propagate", "centroid"):
        n = np.asarray(estimate_anchor_normals(p, 16, orient=orient))
        np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1, atol=1e-12)
        assert np.min(np.sum(n * v, 1)) > 0.95


def test_box_normals_match_outward_face_normals(rng):
    p, n_true, edge = box_surface(6000, rng)
    n = np.asarray(estimate_anchor_normals(p, 16))
    dots = np.sum(n * n_true, 1)
    interior = edge > 0.12
    assert interior.sum() > 2000
    assert np.min(dots[interior]) > 0.99
    assert np.mean(dots > 0) > 0.99  # near the edges too, the sign is outward


def test_torus_propagation_is_consistent_where_centroid_rule_fails(rng):
    p, n_true = torus(5000, rng)
    prop = np.sum(np.asarray(estimate_anchor_normals(p, 16)) * n_true, 1)
    cent = np.sum(np.asarray(estimate_anchor_normals(p, 16, orient="centroid")) * n_true, 1)
    assert np.mean(prop > 0.9) > 0.99
    assert np.mean(cent > 0) < 0.85  # the inner wall faces the centroid


def test_pca_kernel_recovers_plane_normal_and_keeps_dtype(rng):
    a = np.array([0.3, -0.4, 0.866])
    a /= np.linalg.norm(a)
    e1 = np.cross(a, [1.0, 0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    uv = rng.uniform(-1, 1, (200, 2))
    p = (uv[:, :1] * e1 + uv[:, 1:] * e2 + 2.0).astype(np.float32)
    idx = np.argsort(((p[:, None] - p[None]) ** 2).sum(-1), 1)[:, :10]
    n = pca_normals(jnp.asarray(p), jnp.asarray(idx))
    assert n.dtype == jnp.float32
    np.testing.assert_allclose(np.abs(np.asarray(n) @ a), 1, atol=1e-4)
    o = orient_away_from(jnp.asarray(p), n, jnp.asarray(np.float32(2.0) - a))
    assert np.all(np.asarray(o) @ a > 0)


def test_pca_over_row_blocks_equals_one_block(rng):
    """More rows than one block (two blocks, the second padded): the same normals as the
    whole array in one block (float64: the closed-form eigenvector of a nearly isotropic
    neighbourhood moves by 1e-5 in float32 with the fusion), and each a unit vector."""
    from splatreg.geometry.normals import _PCA_ROWS, _block_normals
    from splatreg.search.host import host_self_knn

    p, _ = sphere(_PCA_ROWS + 1000, rng)
    idx = host_self_knn(p, 8)[1]
    n = np.asarray(pca_normals(jnp.asarray(p), jnp.asarray(idx)))
    whole = np.asarray(jax.jit(_block_normals)(jnp.asarray(p), jnp.asarray(idx)))
    assert n.dtype == np.float64
    np.testing.assert_allclose(n, whole, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1, atol=1e-5)


def test_float32_and_gaussians_input(rng):
    p, v = sphere(500, rng)
    p32 = p.astype(np.float32)
    g = Gaussians(jnp.asarray(p32), jnp.tile(jnp.array([[1.0, 0, 0, 0]], jnp.float32), (500, 1)),
                  jnp.full((500, 3), 0.01, jnp.float32), jnp.zeros(500, jnp.float32))
    n = estimate_anchor_normals(g, 12)
    assert n.dtype == jnp.float32 and n.shape == (500, 3)
    assert np.min(np.sum(np.asarray(n) * v, 1)) > 0.9


def test_tiny_clouds_give_unit_normals():
    for m in (1, 2, 3):
        n = np.asarray(estimate_anchor_normals(np.eye(3)[:m] * 1.0, 16))
        assert n.shape == (m, 3)
        np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1, atol=1e-12)


def _rotmat_wxyz(q):
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], 1)


def test_trained_donut_normals_follow_flat_gaussians_and_point_out():
    from splatreg.io import load_ply

    g = load_ply(require_data(SPLATS["donut"]))
    p = np.asarray(g.means, np.float64)
    n = np.asarray(estimate_anchor_normals(g, 32), np.float64)
    # 1) unsigned: the PCA normal is the thin axis of well-formed flat, opaque Gaussians
    s = np.exp(np.asarray(g.scales, np.float64))
    op = 1 / (1 + np.exp(-np.asarray(g.opacities, np.float64)))
    flat = (s.min(1) < 0.1 * s.max(1)) & (op > 0.5)
    assert flat.sum() > 5000
    r = _rotmat_wxyz(np.asarray(g.quats, np.float64)[flat])
    thin = r[np.arange(flat.sum()), :, np.argmin(s[flat], 1)]
    # measured 0.85; random directions (or the transposed rotation convention) give ~0.5
    assert np.median(np.abs(np.sum(thin * n[flat], 1))) > 0.75
    # 2) signed: outward from the torus tube, including the centroid-facing inner wall
    x = p - p.mean(0)
    rho = np.hypot(x[:, 0], x[:, 1])
    ring = np.median(rho)
    tube = np.c_[x[:, :2] / rho[:, None] * ring, np.full(len(x), np.median(x[:, 2]))]
    out = np.sum(n * (x - tube), 1) > 0
    inner = rho < 0.6 * ring
    assert inner.sum() > 1000
    assert out.mean() > 0.85 and out[inner].mean() > 0.85  # centroid rule: 0.80 and 0.26


@pytest.mark.slow  # compiling the index's knn query dominates (~10 s); the branch is 2 lines
def test_index_path_equals_kdtree_path(rng):
    si = pytest.importorskip("splatreg.search.index")
    p, _ = sphere(800, rng)
    index = si.build_index(jnp.asarray(p))
    np.testing.assert_allclose(estimate_anchor_normals(p, 12, index=index),
                               estimate_anchor_normals(p, 12), atol=1e-12)


@pytest.mark.parametrize("points, kwargs, match", [
    (np.zeros((0, 3)), {}, "empty"),
    (np.zeros((5, 2)), {}, "points"),
    (np.full((5, 3), np.inf), {}, "points"),
    (np.random.default_rng(0).normal(size=(9, 3)), {"knn": 2}, "knn"),
    (np.random.default_rng(0).normal(size=(9, 3)), {"knn": 2.5}, "knn"),
    (np.random.default_rng(0).normal(size=(9, 3)), {"orient": "viewpoint"}, "orient"),
])
def test_bad_inputs_raise(points, kwargs, match):
    with pytest.raises(ValueError, match=match):
        estimate_anchor_normals(points, **kwargs)


@pytest.mark.parametrize("backend", ["default", "scipy"])
def test_host_self_knn_is_exact(backend, monkeypatch):
    """The host k-NN behind the normals and the warm-search lists: pykdtree when installed,
    scipy's cKDTree otherwise; both equal brute force."""
    import sys

    from splatreg.search.host import host_self_knn

    if backend == "scipy":
        monkeypatch.setitem(sys.modules, "pykdtree.kdtree", None)  # import fails -> cKDTree
    p = np.random.default_rng(3).normal(size=(500, 3)).astype(np.float32)
    d, i = host_self_knn(p, 12)
    full = np.linalg.norm(p[:, None].astype(np.float64) - p[None].astype(np.float64), axis=-1)
    want = np.sort(full, axis=1)[:, :12]
    assert i.dtype == np.int32 and i.shape == (500, 12) and d.shape == (500, 12)
    np.testing.assert_allclose(d, want, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(np.take_along_axis(full, i, 1), want, rtol=1e-6, atol=1e-7)
    assert (i[:, 0] == np.arange(500)).all()
