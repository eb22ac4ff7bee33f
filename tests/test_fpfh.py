"""FPFH kernels: pair features, SPFH / FPFH histograms, radius tables, and Open3D agreement."""
import numpy as np
import pytest

import jax
import jax.numpy as jnp

from splatreg.geometry.fpfh import (
    FPFH_DIM, compute_fpfh, fpfh_features, pair_features, radius_neighbours, spfh_histograms,
)


def _cloud(n=600, seed=0):
    """Points on a bumpy closed surface with consistent (analytic-ish) outward normals."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = 1.0 + 0.2 * np.sin(3 * d[:, 0]) * np.cos(2 * d[:, 1])
    p = d * r[:, None] * np.array([1.0, 0.8, 0.6])
    return p


def _normals(p, k=12):
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(k))
    n = np.asarray(pc.normals)
    return np.where((np.sum(n * p, 1) < 0)[:, None], -n, n)


P600 = _cloud(600, seed=3)
R_NB = 0.3


@pytest.fixture(scope="module")
def cloud():
    """The shared test cloud, its normals and radius table (one compiled shape for most tests)."""
    n = _normals(P600)
    idx, mask = _table(P600, R_NB)
    return P600, n, idx, mask


def _table(p, r):
    from scipy.spatial import cKDTree

    lists = cKDTree(p).query_ball_point(p, r)
    k = max(len(x) for x in lists)
    idx = np.tile(np.arange(len(p))[:, None], (1, k))
    mask = np.zeros((len(p), k), bool)
    for i, x in enumerate(lists):
        idx[i, :len(x)], mask[i, :len(x)] = x, True
    return idx, mask


def _pair_ref(p1, n1, p2, n2):
    """Scalar reference of the module docstring's definition."""
    d = p2 - p1
    f4 = np.linalg.norm(d)
    if f4 == 0:
        return np.zeros(3)
    a1, a2 = n1 @ d / f4, n2 @ d / f4
    u, nt, dd, f3 = n1, n2, d, a1
    if np.arccos(min(abs(a1), 1.0)) > np.arccos(min(abs(a2), 1.0)):
        u, nt, dd, f3 = n2, n1, -d, -a2
    v = np.cross(dd, u)
    if np.linalg.norm(v) == 0:
        return np.zeros(3)
    v /= np.linalg.norm(v)
    w = np.cross(u, v)
    return np.array([np.arctan2(w @ nt, u @ nt), v @ nt, f3])


def test_pair_features_match_scalar_reference_and_are_symmetric():
    rng = np.random.default_rng(1)
    p1, p2 = rng.normal(size=(200, 3)), rng.normal(size=(200, 3))
    n1, n2 = (x / np.linalg.norm(x, axis=1, keepdims=True) for x in rng.normal(size=(2, 200, 3)))
    f = np.asarray(pair_features(*map(jnp.asarray, (p1, n1, p2, n2))))
    ref = np.stack([_pair_ref(*a) for a in zip(p1, n1, p2, n2)])
    np.testing.assert_allclose(f, ref, atol=1e-12)
    f_swapped = np.asarray(pair_features(*map(jnp.asarray, (p2, n2, p1, n1))))
    np.testing.assert_allclose(f_swapped, f, atol=1e-12)  # the source is chosen by angle


def test_pair_features_degenerate_cases_are_zero():
    p = jnp.zeros(3)
    n = jnp.array([0.0, 0.0, 1.0])
    assert np.all(np.asarray(pair_features(p, n, p, n)) == 0)  # coincident
    # the connecting line is parallel to the chosen source normal: no Darboux frame
    assert np.all(np.asarray(pair_features(p, n, jnp.array([0.0, 0.0, 2.0]), n)) == 0)


def test_spfh_histograms_sum_to_100_per_block_and_ignore_masked_slots(cloud):
    p, n, idx, mask = cloud
    h = np.asarray(spfh_histograms(jnp.asarray(p), jnp.asarray(n), jnp.asarray(idx),
                                   jnp.asarray(mask)))
    sums = h.reshape(-1, 3, 11).sum(-1)
    has = mask.sum(1) > 1
    np.testing.assert_allclose(sums[has], 100.0, rtol=1e-12)
    # garbage in masked slots changes nothing
    junk = np.where(mask, idx, np.random.default_rng(0).integers(0, len(p), idx.shape))
    h2 = np.asarray(spfh_histograms(jnp.asarray(p), jnp.asarray(n), jnp.asarray(junk),
                                    jnp.asarray(mask)))
    np.testing.assert_array_equal(h, h2)
    # a point without neighbours has a zero histogram
    lone = np.asarray(spfh_histograms(jnp.asarray(p), jnp.asarray(n), jnp.asarray(idx),
                                      jnp.zeros_like(jnp.asarray(mask))))
    assert np.all(lone == 0)


@pytest.mark.parametrize("search", ["radius", "hybrid"])
def test_fpfh_equals_open3d_in_float64(search, cloud):
    o3d = pytest.importorskip("open3d")
    p, n, _, _ = cloud
    r = R_NB
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    pc.normals = o3d.utility.Vector3dVector(n)
    if search == "radius":
        param, max_nn = o3d.geometry.KDTreeSearchParamRadius(r), None
    else:  # Open3D's max_nn counts the point itself; ours counts neighbours only
        param, max_nn = o3d.geometry.KDTreeSearchParamHybrid(radius=r, max_nn=30), 29
    ref = np.asarray(o3d.pipelines.registration.compute_fpfh_feature(pc, param).data).T
    ours = np.asarray(compute_fpfh(jnp.asarray(p), jnp.asarray(n), radius=r, max_nn=max_nn))
    assert ours.shape == (len(p), FPFH_DIM) and ours.dtype == np.float64
    np.testing.assert_allclose(ours, ref, atol=1e-9)
    np.testing.assert_allclose(ours.reshape(-1, 3, 11).sum(-1), 200.0, rtol=1e-9)


def test_fpfh_float32_agrees_with_open3d_up_to_bin_boundaries(cloud):
    o3d = pytest.importorskip("open3d")
    p, n, _, _ = cloud
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    pc.normals = o3d.utility.Vector3dVector(n)
    ref = np.asarray(o3d.pipelines.registration.compute_fpfh_feature(
        pc, o3d.geometry.KDTreeSearchParamRadius(R_NB)).data).T
    ours = compute_fpfh(jnp.asarray(p, jnp.float32), jnp.asarray(n, jnp.float32), radius=R_NB,
                        max_nn=None)
    assert ours.dtype == jnp.float32
    l1 = np.abs(np.asarray(ours, np.float64) - ref).sum(1)  # each row's mass is 600
    # float32 rounding may move a pair across a bin edge, which then also reaches the weighted
    # sums of that point's neighbours: most rows agree, the rest by a small fraction of mass
    # (one pair crossing an edge moves 2 x 100 / n_neighbours of a point's own mass)
    assert np.mean(l1 < 1e-3) > 0.8
    assert np.percentile(l1, 95) < 1.0 and l1.max() < 40.0


def test_coincident_neighbours_are_left_out_documented_difference(cloud):
    o3d = pytest.importorskip("open3d")
    p, n, idx0, mask0 = cloud
    dup = np.concatenate([p[:-1], p[:1]])  # the last row coincides with row 0 (same shapes)
    ndup = np.concatenate([n[:-1], n[:1]])
    idx, mask = _table(dup, R_NB)
    k = max(idx.shape[1], idx0.shape[1])
    pad = lambda a, v: np.pad(a, ((0, 0), (0, k - a.shape[1])), constant_values=v)  # noqa: E731
    h_dup = np.asarray(spfh_histograms(*map(jnp.asarray, (dup, ndup, pad(idx, 0),
                                                          pad(mask, False)))))
    keep = np.arange(len(p) - 1)  # the same cloud without the twin, padded back to 600 rows
    alone = np.concatenate([p[keep], [[50.0, 50.0, 50.0]]])
    nal = np.concatenate([n[keep], [[0.0, 0.0, 1.0]]])
    ia, ma = _table(alone, R_NB)
    h0 = np.asarray(spfh_histograms(*map(jnp.asarray, (alone, nal, pad(ia, 0), pad(ma, False)))))
    np.testing.assert_allclose(h_dup[0], h0[0], atol=1e-12)  # the twin does not count
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(dup))
    pc.normals = o3d.utility.Vector3dVector(ndup)
    ref = np.asarray(o3d.pipelines.registration.compute_fpfh_feature(
        pc, o3d.geometry.KDTreeSearchParamRadius(R_NB)).data).T
    ours = np.asarray(compute_fpfh(jnp.asarray(dup), jnp.asarray(ndup), radius=R_NB, max_nn=None))
    far = np.linalg.norm(dup - dup[0], axis=1) > 2 * R_NB + 1e-9  # untouched by the twin
    np.testing.assert_allclose(ours[far], ref[far], atol=1e-9)
    assert np.abs(ours[0] - ref[0]).max() > 1e-3  # Open3D bins the twin as a (0, 0, 0) pair


def test_fpfh_is_rotation_invariant(cloud):
    p, n, _, _ = cloud
    from scipy.spatial.transform import Rotation

    R = Rotation.from_rotvec([0.4, -1.1, 2.0]).as_matrix()
    a = np.asarray(compute_fpfh(jnp.asarray(p), jnp.asarray(n), radius=R_NB, max_nn=None))
    b = np.asarray(compute_fpfh(jnp.asarray(p @ R.T + 5.0), jnp.asarray(n @ R.T), radius=R_NB,
                                max_nn=None))
    same = np.abs(a - b).max(1) < 1e-6
    assert same.mean() > 0.99  # only bin-edge ties may differ


def test_fpfh_jit_equals_eager_and_vmap_equals_loop(cloud):
    p, n, idx, mask = cloud
    args = tuple(map(jnp.asarray, (p, n, idx, mask)))
    eager = np.asarray(fpfh_features.__wrapped__(*args))  # op by op, outside the jit
    np.testing.assert_allclose(np.asarray(fpfh_features(*args)), eager, atol=1e-10)
    p2 = p * 1.3
    idx2, mask2 = _table(p2, R_NB)
    k = max(idx.shape[1], idx2.shape[1])
    pad = lambda a, v: np.pad(a, ((0, 0), (0, k - a.shape[1])), constant_values=v)  # noqa: E731
    stack = (np.stack([p, p2]), np.stack([n, n]),
             np.stack([pad(idx, 0), pad(idx2, 0)]), np.stack([pad(mask, False), pad(mask2, False)]))
    batched = np.asarray(jax.vmap(fpfh_features)(*map(jnp.asarray, stack)))
    for i in range(2):
        loop = np.asarray(fpfh_features(*(jnp.asarray(a[i]) for a in stack)))
        np.testing.assert_allclose(batched[i], loop, atol=1e-10)


def test_radius_neighbours_is_exact_and_caps_to_nearest():
    from scipy.spatial import cKDTree

    p = P600
    tree = cKDTree(p)
    idx, mask = radius_neighbours(p, 0.25)
    lists = tree.query_ball_point(p, 0.25)
    assert idx.shape[1] % 8 == 0
    for i in range(len(p)):
        assert set(idx[i][mask[i]].tolist()) == set(lists[i]) - {i}
    idx5, mask5 = radius_neighbours(p, 0.25, max_nn=5)
    for i in range(0, len(p), 37):
        got = idx5[i][mask5[i]]
        d = np.linalg.norm(p[got] - p[i], axis=1)
        cand = np.array(sorted(set(lists[i]) - {i}))
        expect = np.sort(np.linalg.norm(p[cand] - p[i], axis=1))[:5]
        np.testing.assert_allclose(d, expect, atol=1e-12)  # the nearest, nearest first


@pytest.mark.parametrize("bad, match", [
    (dict(normals=np.zeros((5, 3))), "normals: expected 10 rows"),
    (dict(radius=0.0), "radius"),
    (dict(points=np.full((10, 3), np.nan)), "non-finite"),
    (dict(points=np.zeros((10, 2))), "points"),
    (dict(max_nn=0), "max_nn"),
])
def test_compute_fpfh_bad_input_raises(bad, match):
    kw = dict(points=np.random.default_rng(0).normal(size=(10, 3)),
              normals=np.tile([0.0, 0.0, 1.0], (10, 1)), radius=0.5)
    kw.update(bad)
    with pytest.raises(ValueError, match=match):
        compute_fpfh(kw.pop("points"), kw.pop("normals"), **kw)
