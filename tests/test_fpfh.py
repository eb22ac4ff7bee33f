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


def _fpfh_ref(p, n, idx, mask):
    """Straightforward NumPy float64 SPFH / FPFH of the module docstring (the dense (M, K, 3)
    formulation: scalar-style pair features, arccos source choice, bin increments)."""
    p, n = np.asarray(p, np.float64), np.asarray(n, np.float64)
    rows = np.arange(len(p))[:, None]
    d = p[idx] - p[:, None]
    d2 = np.sum(d * d, -1)
    valid = mask & (idx != rows) & (d2 > 0)
    dist = np.sqrt(d2)
    safe = np.where(dist > 0, dist, 1.0)
    n1, n2 = np.broadcast_to(n[:, None], d.shape), n[idx]
    a1, a2 = np.sum(n1 * d, -1) / safe, np.sum(n2 * d, -1) / safe
    swap = (np.arccos(np.minimum(np.abs(a1), 1)) > np.arccos(np.minimum(np.abs(a2), 1)))[..., None]
    u, nt = np.where(swap, n2, n1), np.where(swap, n1, n2)
    dn = np.where(swap, -d, d) / safe[..., None]
    f3 = np.where(swap[..., 0], -a2, a1)
    v = np.cross(dn, u)
    vn = np.linalg.norm(v, axis=-1)
    v = v / np.where(vn > 0, vn, 1.0)[..., None]
    w = np.cross(u, v)
    f = np.stack([np.arctan2(np.sum(w * nt, -1), np.sum(u * nt, -1)), np.sum(v * nt, -1), f3], -1)
    f = np.where(((vn > 0) & (dist > 0))[..., None], f, 0.0)
    lo, width = np.array([-np.pi, -1.0, -1.0]), np.array([2 * np.pi, 2.0, 2.0])
    b = np.clip(np.floor(11 * (f - lo) / width).astype(int), 0, 10) + np.array([0, 11, 22])
    count = valid.sum(1)
    spfh = np.zeros((len(p), 33))
    for j in range(3):
        np.add.at(spfh, (np.broadcast_to(rows, b.shape[:2])[valid], b[..., j][valid]),
                  (100.0 / np.maximum(count, 1))[:, None].repeat(idx.shape[1], 1)[valid])
    wgt = np.where(valid, 1.0 / np.where(valid, d2, 1.0), 0.0)
    acc = np.einsum("mk,mkj->mj", wgt, spfh[idx]).reshape(-1, 3, 11)
    tot = acc.sum(-1, keepdims=True)
    acc = acc * np.where(tot > 0, 100.0 / np.where(tot > 0, tot, 1.0), 0.0)
    return spfh, spfh + acc.reshape(-1, 33)


def test_spfh_and_fpfh_equal_the_dense_numpy_reference(cloud):
    p, n, idx, mask = cloud
    junk = np.where(mask, idx, np.random.default_rng(1).integers(0, len(p), idx.shape))
    args = tuple(map(jnp.asarray, (p, n, junk, mask)))
    spfh_ref, fpfh_ref = _fpfh_ref(p, n, junk, mask)
    np.testing.assert_allclose(np.asarray(spfh_histograms(*args)), spfh_ref, atol=1e-9)
    np.testing.assert_allclose(np.asarray(fpfh_features(*args)), fpfh_ref, atol=1e-9)


def test_fpfh_dense_and_chunked_neighbour_sums_agree(cloud, monkeypatch):
    """Up to ``_DENSE_MAX`` points the neighbour sum is one (M, M) product, beyond it chunked
    gathers: the two paths give the same descriptors (to summation order)."""
    from splatreg.geometry import fpfh as F

    args = tuple(map(jnp.asarray, cloud))
    dense = np.asarray(fpfh_features(*args))
    monkeypatch.setattr(F, "_DENSE_MAX", 0)
    chunked = np.asarray(jax.jit(F.fpfh_features.__wrapped__)(*args))
    np.testing.assert_allclose(dense, chunked, rtol=1e-10, atol=1e-9)
    assert np.abs(dense).sum() > 0


def _keypoint_cloud(seed=5):
    """An f32 voxel-keypoint cloud with PCA normals, padded like the feature pipeline's (rows
    past ``m`` masked), and its <= 100-neighbour radius table from the pipeline."""
    from splatreg.init.keypoints import _radius_table, voxel_downsample
    from splatreg.geometry.normals import estimate_anchor_normals

    kp = voxel_downsample(_cloud(20000, seed=seed), 0.13)
    m, b = len(kp), 768
    assert 500 < m < b
    pts = np.concatenate([kp, np.repeat(kp[:1], b - m, 0)]).astype(np.float32)
    nrm = np.asarray(estimate_anchor_normals(pts, knn=12), np.float32)
    idx, mask = _radius_table(jnp.asarray(pts), jnp.arange(b) < m, jnp.float32(0.65))
    return pts, nrm, np.asarray(idx), np.asarray(mask)


def test_fpfh_float32_keypoint_table_equals_the_reference_up_to_bin_edges():
    """The pipeline's setting (f32, padded rows, capped tables, near-parallel normals): every
    row equals the float64 reference but for the rare pair that float32 moves across a bin
    edge or a near tie of the source choice (each moves 2 x 100 / n of one point's mass)."""
    pts, nrm, idx, mask = _keypoint_cloud()
    assert mask.sum(1).max() == 100  # the cap is exercised
    ours = np.asarray(fpfh_features(*map(jnp.asarray, (pts, nrm, idx, mask))), np.float64)
    _, ref = _fpfh_ref(pts, nrm, idx, mask)
    err = np.abs(ours - ref).max(1)
    assert np.mean(err < 1e-3) > 0.97 and err.max() < 10.0
    assert not ours[~mask.any(1)].any()


def test_swap_rows_equals_the_arccos_rule_on_near_ties_and_in_its_fallback():
    from splatreg.geometry.fpfh import _NEAR_SLOTS, _swap_acos, _swap_rows

    rng = np.random.default_rng(2)
    for dtype in (np.float32, np.float64):
        eps = np.finfo(dtype).eps
        a1 = rng.uniform(-1.2, 1.2, (64, 40)).astype(dtype)
        a2 = rng.uniform(-1.2, 1.2, (64, 40)).astype(dtype)
        tie = rng.random((64, 40)) < 0.05  # a few near-ties a row: the sparse path
        a2 = np.where(tie, -a1 + rng.integers(-300, 300, a1.shape) * eps * np.abs(a1),
                      a2).astype(dtype)
        a2[:, 0] = a1[:, 0]  # exact ties (and the padding slots' 0 == 0)
        a2[0, :3] = a1[0, :3] = 0.0
        for case in ("sparse", "dense"):
            if case == "dense":  # one row with more near-ties than slots: every entry exact
                a2[5, :2 * _NEAR_SLOTS] = np.nextafter(a1[5, :2 * _NEAR_SLOTS], 9).astype(dtype)
            got = np.asarray(jax.jit(_swap_rows)(jnp.asarray(a1), jnp.asarray(a2)))
            want = np.asarray(jax.jit(_swap_acos)(jnp.asarray(a1), jnp.asarray(a2)))
            np.testing.assert_array_equal(got, want)
            assert got.any() and not got.all()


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
