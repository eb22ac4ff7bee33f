"""SpatialIndex: every query equals brute force (and scipy's cKDTree) on random, surface-like,
clustered and degenerate clouds; the fallback tiers run and stay exact; the index is a pytree
whose shapes depend only on M; jit / vmap / while_loop == eager; bad input raises.

Compile budget: the knn tests share one shape (M=512 anchors, Q=200 queries, float32), so the
whole file compiles the query for k in {1, 5} plus a few small programs.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import cKDTree

import splatreg
from splatreg.core.types import Gaussians
from splatreg.functional import knn_query as f_knn_query
from splatreg.functional import nearest as f_nearest
from splatreg.search.index import (SpatialIndex, _knn_jit, build_index, knn_query, nearest,
                                   nearest_leaves)
from splatreg.search.exact import select_k

M, Q = 512, 200
F32 = np.float32


def torus(n, rng, noise=0.0):
    u, v = rng.uniform(0, 2 * np.pi, n), rng.uniform(0, 2 * np.pi, n)
    r = 1.0 + 0.35 * np.cos(v)
    p = np.stack([r * np.cos(u), r * np.sin(u), 0.35 * np.sin(v) + 0.05 * np.sin(5 * u)], 1)
    return p + noise * rng.standard_normal(p.shape)


def make_cloud(name):
    rng = np.random.default_rng(hash(name) % 2**32)
    if name == "random":
        a = rng.uniform(-1, 1, (M, 3))
    elif name == "surface":
        a = torus(M, rng)
    elif name == "clustered":  # four tight clusters and a few far outliers
        centres = rng.uniform(-1, 1, (4, 3))
        a = np.r_[(centres[:, None] + 0.003 * rng.standard_normal((4, 125, 3))).reshape(-1, 3),
                  rng.uniform(-3, 3, (12, 3))]
    elif name == "duplicates":  # 128 distinct sites, each four times
        a = np.repeat(rng.uniform(-1, 1, (128, 3)), 4, axis=0)
    elif name == "one_cell":  # every anchor inside one (user-chosen) cell
        a = rng.uniform(0, 0.01, (M, 3))
    elif name == "coincident":  # a single position
        a = np.tile([[0.3, -0.2, 0.7]], (M, 1))
    return a.astype(F32)


def make_queries(a, rng):
    lo, hi = a.min(0), a.max(0)
    ext = max(float((hi - lo).max()), 1e-3)
    pick = rng.integers(0, len(a), 100)
    near = a[pick] + 0.02 * ext * rng.standard_normal((100, 3))
    exact = a[rng.integers(0, len(a), 50)]
    box = rng.uniform(lo - 0.2 * ext, hi + 0.2 * ext, (40, 3))
    far = (lo + hi) / 2 + 10 * ext * rng.standard_normal((10, 3))
    return np.r_[near, exact, box, far].astype(F32)


CLOUDS = ["random", "surface", "clustered", "duplicates", "one_cell", "coincident"]
CELL = {"one_cell": 1.0}


def brute(a, q, valid=None):
    d = np.sqrt(((q.astype(np.float64)[:, None] - a.astype(np.float64)[None]) ** 2).sum(-1))
    if valid is not None:
        d[:, ~valid] = np.inf
    return d


def assert_knn_exact(a, q, idx, dist, k, valid=None):
    """Same sorted distances as brute force; every strictly closer anchor returned; the
    returned anchors are distinct, valid and at the returned distances (ties: any member)."""
    idx, dist = np.asarray(idx), np.asarray(dist, np.float64)
    assert idx.shape == dist.shape == (len(q), k) and idx.dtype == np.int32
    d = brute(a, q, valid)
    ref = np.sort(d, 1)[:, :k]
    fin = np.isfinite(ref)
    np.testing.assert_array_equal(np.isfinite(dist), fin)
    tol = 1e-5 * np.maximum(ref, 1.0)
    assert np.all(np.abs(np.where(fin, dist - ref, 0)) <= np.where(fin, tol, 0))
    got = np.take_along_axis(d, idx, 1)
    assert np.all(np.abs(np.where(fin, got - dist, 0)) <= np.where(fin, tol, 0))
    for i in range(len(q)):
        assert len(set(idx[i].tolist())) == k, f"row {i}: repeated anchors {idx[i]}"
        kth = ref[i, fin[i]][-1] if fin[i].any() else np.inf
        must = np.nonzero(d[i] < kth - 2e-5 * max(kth, 1.0))[0]
        assert set(must.tolist()) <= set(idx[i].tolist()), f"row {i}: missed a closer anchor"
    assert np.all(np.diff(dist, axis=1)[np.isfinite(np.diff(dist, axis=1))] >= -1e-6)


@pytest.fixture(scope="module")
def clouds():
    out = {}
    for name in CLOUDS:
        a = make_cloud(name)
        q = make_queries(a, np.random.default_rng(len(name)))
        out[name] = (a, q, build_index(jnp.asarray(a), cell=CELL.get(name)))
    return out


@pytest.mark.parametrize("k", [1, 5])
@pytest.mark.parametrize("name", CLOUDS)
def test_knn_matches_brute_force(clouds, name, k):
    a, q, index = clouds[name]
    idx, dist = index.knn(jnp.asarray(q), k)
    assert_knn_exact(a, q, idx, dist, k)
    bi, bd = index.knn_batch(jnp.asarray(q), k)
    np.testing.assert_array_equal(np.asarray(bi), np.asarray(idx))
    np.testing.assert_array_equal(np.asarray(bd), np.asarray(dist))


@pytest.mark.parametrize("name", ["random", "surface", "clustered"])
def test_knn_matches_ckdtree(clouds, name):
    """Indices and distances equal scipy's cKDTree (indices: on rows without float32 ties)."""
    a, q, index = clouds[name]
    idx, dist = knn_query(index, jnp.asarray(q), 5)
    ref_d, ref_i = cKDTree(a.astype(np.float64)).query(q.astype(np.float64), 6)
    # rows whose neighbours tie within float32 rounding may order them either way
    tied = np.any(np.diff(ref_d, axis=1) <= 1e-6 * ref_d[:, 1:], axis=1)
    assert tied.mean() < 0.05
    ref_d, ref_i = ref_d[:, :5], ref_i[:, :5]
    np.testing.assert_array_equal(np.asarray(idx)[~tied], ref_i[~tied])
    np.testing.assert_allclose(np.asarray(dist), ref_d, rtol=1e-5, atol=1e-6)
    i1, d1 = nearest(index, jnp.asarray(q))
    np.testing.assert_array_equal(np.asarray(i1)[~tied], ref_i[~tied, 0])
    np.testing.assert_allclose(np.asarray(d1), ref_d[:, 0], rtol=1e-5, atol=1e-6)


def test_fallback_tiers_run_and_stay_exact(clouds):
    """Far queries, overflowing cells and margin misses reach the retry and leaf tiers, and an
    index with fewer valid anchors than k the brute-force one; results are exact there too
    (asserted per cloud above and in test_mask_rows_never_returned); here: every tier ran."""
    totals = np.zeros(3, int)
    for name in CLOUDS:
        a, q, index = clouds[name]
        for k in (1, 5):
            totals += np.asarray(_knn_jit(index, jnp.asarray(q), k)[2])
    assert totals[0] > 0 and totals[1] > 0 and totals[2] == 0, totals
    a, q, index = clouds["one_cell"]  # every row overflows the per-box candidate budget
    stats = np.asarray(_knn_jit(index, jnp.asarray(q), 1)[2])
    assert stats[1] == len(q) and stats[2] == 0
    few = np.zeros(M, bool)
    few[[7, 100, 300]] = True
    index = build_index(jnp.asarray(clouds["surface"][0]), mask=jnp.asarray(few))
    stats = np.asarray(_knn_jit(index, jnp.asarray(q), 5)[2])
    assert stats[2] == len(q)


def _rotate(p, deg, axis=(1.0, 2.0, 3.0)):
    """``p`` rotated by ``deg`` degrees about its centroid (Rodrigues)."""
    ax = np.asarray(axis) / np.linalg.norm(axis)
    kx = np.array([[0, -ax[2], ax[1]], [ax[2], 0, -ax[0]], [-ax[1], ax[0], 0]])
    t = np.deg2rad(deg)
    r = np.eye(3) + np.sin(t) * kx + (1 - np.cos(t)) * kx @ kx
    c = p.mean(0)
    return ((p - c) @ r.T + c).astype(F32)


def off_surface_queries(a, rng, kind):
    """Q queries off the anchor surface: the cloud as the registration solver sees it."""
    diag = float(np.linalg.norm(a.max(0) - a.min(0)))
    q = torus(Q, rng).astype(F32)
    if kind == "offset":
        return (q + 0.05 * diag / np.sqrt(3)).astype(F32)
    if kind == "far":  # outside the bounding box by about 10 diagonals
        d = rng.standard_normal((Q, 3))
        return (a.mean(0) + 10 * diag * d / np.linalg.norm(d, axis=1, keepdims=True)).astype(F32)
    return _rotate(q, {"rot10": 10, "rot30": 30}[kind])


@pytest.mark.parametrize("kind", ["rot10", "rot30", "offset", "far"])
def test_off_surface_queries_match_ckdtree(clouds, kind):
    """Queries several cells off the surface (rotated, offset, far outside the box) reach the
    leaf tier and equal cKDTree exactly, k = 1 and 5."""
    a, _, index = clouds["surface"]
    q = off_surface_queries(a, np.random.default_rng(7), kind)
    tree = cKDTree(a.astype(np.float64))
    leaf_rows = 0
    for k in (1, 5):
        idx, dist, stats = _knn_jit(index, jnp.asarray(q), k)
        leaf_rows += int(stats[1])
        assert_knn_exact(a, q, idx, dist, k)
        ref_d, ref_i = tree.query(q.astype(np.float64), k + 1)
        np.testing.assert_allclose(np.asarray(dist), ref_d[:, :k], rtol=1e-5, atol=1e-6)
        # indices too, except on rows with neighbours tied within float32 rounding (far rows)
        tied = np.any(np.diff(ref_d, axis=1) <= 1e-6 * ref_d[:, 1:], axis=1)
        assert tied.mean() < 0.2
        np.testing.assert_array_equal(np.asarray(idx)[~tied], ref_i[~tied, :k])
    assert leaf_rows > 0


def test_off_surface_many_leaves_match_ckdtree():
    """4096 anchors (128 leaves, so the leaf tier prunes most of them), queries rotated 30 deg
    and offset: equal to cKDTree (one extra compiled shape, k = 5)."""
    rng = np.random.default_rng(9)
    a = torus(4096, rng).astype(F32)
    q = np.concatenate([_rotate(torus(256, rng).astype(F32), 30),
                        (torus(256, rng) + 0.08).astype(F32)])
    index = build_index(jnp.asarray(a))
    idx, dist, stats = _knn_jit(index, jnp.asarray(q), 5)
    assert int(stats[1]) > len(q) // 4
    ref_d, ref_i = cKDTree(a.astype(np.float64)).query(q.astype(np.float64), 5)
    np.testing.assert_array_equal(np.asarray(idx), ref_i)
    np.testing.assert_allclose(np.asarray(dist), ref_d, rtol=1e-5, atol=1e-6)


def test_off_surface_queries_with_mask(clouds):
    """Masked anchors (40%, plus whole masked regions) never come back off the surface."""
    a, _, _ = clouds["surface"]
    rng = np.random.default_rng(8)
    valid = (rng.uniform(size=M) < 0.6) & (a[:, 0] < 0.8)
    index = build_index(jnp.asarray(a), mask=jnp.asarray(valid))
    for kind in ("rot30", "far"):
        q = off_surface_queries(a, rng, kind)
        idx, dist = index.knn(jnp.asarray(q), 5)
        assert valid[np.asarray(idx)].all()
        assert_knn_exact(a, q, idx, dist, 5, valid)


def test_mask_rows_never_returned(clouds):
    a, q, _ = clouds["surface"]
    rng = np.random.default_rng(3)
    valid = rng.uniform(size=M) < 0.6
    index = build_index(jnp.asarray(a), mask=jnp.asarray(valid))
    idx, dist = index.knn(jnp.asarray(q), 5)
    assert valid[np.asarray(idx)].all()
    assert_knn_exact(a, q, idx, dist, 5, valid)
    assert int(index.n_valid) == valid.sum()
    # fewer valid anchors than k: the valid ones first, then distinct masked rows at inf
    few = np.zeros(M, bool)
    few[[7, 100, 300]] = True
    index = build_index(jnp.asarray(a), mask=jnp.asarray(few))
    idx, dist = (np.asarray(x) for x in index.knn(jnp.asarray(q), 5))
    assert np.all(np.isfinite(dist[:, :3])) and np.all(np.isinf(dist[:, 3:]))
    assert set(idx[:, :3].ravel().tolist()) <= {7, 100, 300}
    assert not few[idx[:, 3:]].any()
    assert all(len(set(r.tolist())) == 5 for r in idx)
    assert_knn_exact(a, q, idx[:, :3], dist[:, :3], 3, few)
    # padded rows are never returned by radius / region either
    qi, ai = index.radius(jnp.asarray(q), 0.5)
    assert len(ai) > 0 and few[np.asarray(ai)].all()
    assert few[np.asarray(index.region(a.min(0), a.max(0)))].all()


def test_one_point_float64_and_k_clamp():
    a = np.array([[0.5, -1.0, 2.0]])
    index = build_index(jnp.asarray(a))  # x64 is on in the test session: float64
    assert index.points.dtype == jnp.float64
    q = np.array([[0.5, -1.0, 2.0], [1.5, 0.0, 2.0], [-3.0, 4.0, 5.0]])
    idx, dist = index.knn(jnp.asarray(q), 3)  # clamped to the anchor count
    assert idx.shape == (3, 1) and dist.dtype == jnp.float64
    np.testing.assert_array_equal(np.asarray(idx), 0)
    np.testing.assert_allclose(np.asarray(dist)[:, 0], np.linalg.norm(q - a, axis=1), rtol=1e-12)
    assert float(index.spacing) == 0.0 and float(index.cell) > 0


def test_empty_query(clouds):
    _, _, index = clouds["random"]
    idx, dist = index.knn(jnp.zeros((0, 3), F32), 4)
    assert idx.shape == (0, 4) and dist.shape == (0, 4)
    qi, ai = index.radius(jnp.zeros((0, 3), F32), 0.1)
    assert qi.shape == ai.shape == (0,)


def test_pytree_shapes_depend_only_on_m(clouds):
    """Two different clouds of the same size flatten to the same structure and leaf shapes,
    and reuse the one compiled query."""
    ia, ib = clouds["random"][2], clouds["surface"][2]
    la, ta = jax.tree_util.tree_flatten(ia)
    lb, tb = jax.tree_util.tree_flatten(ib)
    assert ta == tb
    assert [(x.shape, x.dtype) for x in la] == [(x.shape, x.dtype) for x in lb]
    back = jax.tree_util.tree_unflatten(ta, la)
    assert isinstance(back, SpatialIndex) and back.n == M
    q = jnp.asarray(clouds["random"][1])
    knn_query(ia, q, 1)
    before = _knn_jit._cache_size()
    knn_query(ib, q, 1)
    knn_query(clouds["clustered"][2], q, 1)
    assert _knn_jit._cache_size() == before


def test_jit_vmap_while_loop_equal_eager(clouds):
    """nearest inside jit, over a vmapped batch of indices (one of them built inside the
    jitted function), in a loop moving the queries, equals the eager per-index calls."""
    names = ["surface", "clustered"]
    q0 = jnp.stack([jnp.asarray(clouds[n][1]) for n in names])
    shift = jnp.asarray([0.01, -0.02, 0.005], F32)

    @jax.jit
    def run(points, q):
        built = [build_index(points[0]), clouds[names[1]][2]]
        indices = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *built)

        def body(i, carry):
            q, acc, _, _ = carry
            idx, dist = jax.vmap(f_nearest)(indices, q)
            return q + shift, acc + dist.sum(), idx, dist

        zi, zd = jnp.zeros(q.shape[:2], jnp.int32), jnp.zeros(q.shape[:2], F32)
        _, acc, idx, dist = jax.lax.fori_loop(0, 3, body, (q, jnp.zeros((), F32), zi, zd))
        return idx, dist, acc

    idx, dist, acc = run(jnp.stack([jnp.asarray(clouds[n][0]) for n in names]), q0)
    want = 0.0
    for b, n in enumerate(names):
        index = clouds[n][2]
        q1 = q0[b] + shift
        q2 = q1 + shift
        want += float(nearest(index, q0[b])[1].sum()) + float(nearest(index, q1)[1].sum())
        ei, ed = nearest(index, q2)
        want += float(ed.sum())
        np.testing.assert_array_equal(np.asarray(idx[b]), np.asarray(ei))
        np.testing.assert_allclose(np.asarray(dist[b]), np.asarray(ed), rtol=1e-6)
    np.testing.assert_allclose(float(acc), want, rtol=1e-5)


@pytest.mark.parametrize("k", [3, 40])
def test_select_k_paths(k):
    """The selection kernel (unrolled + group-pruned, top_k) equals a sort, with ties and
    infinities, and returns distinct slots (k = 1 and the looped path run in every knn test)."""
    rng = np.random.default_rng(k)
    d = rng.integers(0, 20, (30, 200)).astype(F32)  # many exact ties
    d[:5] = np.inf
    d[5:10, 3:] = np.inf  # rows with fewer finite values than k
    vals, slots = select_k(jnp.asarray(d), k)
    vals, slots = np.asarray(vals), np.asarray(slots)
    np.testing.assert_array_equal(vals, np.sort(d, 1)[:, :k])
    np.testing.assert_array_equal(np.take_along_axis(d, slots, 1), vals)
    assert all(len(set(r.tolist())) == k for r in slots)


def test_auto_cell_from_spacing(clouds):
    a, _, index = clouds["surface"]
    true = np.median(cKDTree(a).query(a, 2)[0][:, 1])
    assert abs(float(index.spacing) / true - 1) < 0.2
    assert 2.5 < float(index.cell) / float(index.spacing) < 6.0  # ~4 spacings on a surface
    fixed = build_index(jnp.asarray(a), cell=0.25)
    assert float(fixed.cell) == pytest.approx(0.25)
    g = Gaussians(jnp.asarray(a), jnp.zeros((M, 4), F32).at[:, 0].set(1), jnp.ones((M, 3), F32),
                  jnp.zeros((M,), F32))
    from_g = build_index(g)
    assert float(from_g.cell) == float(index.cell)
    q = np.r_[a[:9], clouds["surface"][1][9:]]
    np.testing.assert_array_equal(np.asarray(from_g.knn(jnp.asarray(q), 1)[0])[:9, 0],
                                  np.arange(9))
    # a tiny user cell is slow but still exact
    tiny = build_index(jnp.asarray(a), cell=float(index.spacing) / 10)
    q = clouds["surface"][1]
    assert_knn_exact(a, q, *tiny.knn(jnp.asarray(q), 5), 5)


@pytest.mark.parametrize("name", ["surface", "duplicates", "clustered"])
def test_radius_matches_brute_force(clouds, name):
    a, q, index = clouds[name]
    d = brute(a, q).astype(F32)
    s = max(float(index.spacing), 1e-3)
    for r in [0.0, 0.5 * s, 2.0 * s, 3.0 * float(index.cell), 1e3]:
        qi, ai = index.radius(jnp.asarray(q), r)
        want_q, want_a = np.nonzero(d <= F32(r))
        np.testing.assert_array_equal(np.asarray(qi), want_q)
        np.testing.assert_array_equal(np.asarray(ai), want_a)
        bq, ba = index.radius_batch(jnp.asarray(q), r)
        np.testing.assert_array_equal(np.asarray(bq), want_q)
        np.testing.assert_array_equal(np.asarray(ba), want_a)


def test_radius_on_anchors_finds_duplicates(clouds):
    a, _, index = clouds["duplicates"]
    qi, ai = index.radius(jnp.asarray(a), 0.0)
    assert len(qi) == 4 * M  # each anchor meets its 4 copies (itself included)
    assert np.all(a[np.asarray(qi)] == a[np.asarray(ai)])


def test_radius_masked_duplicates_small_query_box():
    """Regression: queries inside a few cells, anchors duplicated with some copies masked, radii
    served by the grid path (boxes up to 8 cells): exactly the brute-force pairs."""
    rng = np.random.default_rng(21)
    base = rng.uniform(0, 1, (64, 3))
    a = np.concatenate([base, base, base[:32], rng.uniform(0, 1, (M - 160, 3))]).astype(F32)
    valid = rng.uniform(size=M) < 0.6
    valid[:64] = False  # the first copy of every duplicated site masked
    index = build_index(jnp.asarray(a), mask=jnp.asarray(valid))
    c = float(index.cell)
    q = (base[:4] + rng.uniform(-0.5, 0.5, (4, 3)) * c).astype(F32)  # within ~2 cells
    q = np.concatenate([q, a[:4], a[64:68]])
    q = q[np.arange(Q) % len(q)]  # the other tests' query count (shared compiled shapes)
    d = brute(a, q, valid).astype(F32)
    for r in [0.4 * c, 1.7 * c, 2.4 * c]:  # boxes of 3, 5 and 8 cells
        qi, ai = index.radius(jnp.asarray(q), r)
        want_q, want_a = np.nonzero(d <= F32(r))
        np.testing.assert_array_equal(np.asarray(qi), want_q)
        np.testing.assert_array_equal(np.asarray(ai), want_a)


@pytest.mark.parametrize("name", ["surface", "clustered"])
def test_region_matches_brute_force(clouds, name):
    a, _, index = clouds[name]
    rng = np.random.default_rng(5)
    c = float(index.cell)
    boxes = [(a[0] - 0.7 * c, a[0] + 1.3 * c), (a.min(0), a.max(0)), (a[3], a[3]),
             (a.min(0) - 10, a.min(0) - 9), (a[5] + 1, a[5] - 1)]
    boxes += [tuple(np.sort(rng.uniform(a.min(0), a.max(0), (2, 3)), 0)) for _ in range(3)]
    for lo, hi in boxes:
        lo, hi = np.asarray(lo, F32), np.asarray(hi, F32)
        got = np.asarray(index.region(lo, hi))
        want = np.nonzero(((a >= lo) & (a <= hi)).all(-1))[0]
        np.testing.assert_array_equal(got, want)
        assert got.dtype == np.int32


def test_errors_name_the_problem(clouds):
    _, q, index = clouds["random"]
    good = jnp.asarray(q)
    with pytest.raises(ValueError, match="points"):
        SpatialIndex(np.zeros((0, 3), F32))
    with pytest.raises(ValueError, match="points"):
        build_index(np.zeros((5, 2), F32))
    with pytest.raises(ValueError, match="non-finite"):
        build_index(np.array([[0, 0, np.nan]], F32))
    with pytest.raises(ValueError, match="floating"):
        build_index(np.zeros((5, 3), np.int32))
    for bad in (0.0, -1.0, float("nan"), float("inf"), True, "a"):
        with pytest.raises(ValueError, match="cell"):
            build_index(jnp.asarray(q), cell=bad)
    with pytest.raises(ValueError, match="mask"):
        build_index(jnp.asarray(q), mask=np.ones(3, bool))
    for bad_k in (0, -2, 1.5, True, None):
        with pytest.raises(ValueError, match="k"):
            index.knn(good, bad_k)
        with pytest.raises(ValueError, match="k"):
            knn_query(index, good, bad_k)
    with pytest.raises(ValueError, match="queries"):
        index.knn(np.zeros((4, 2), F32), 1)
    with pytest.raises(ValueError, match="queries"):
        knn_query(index, jnp.zeros((4,), F32), 1)
    with pytest.raises(ValueError, match="non-finite"):
        index.knn(np.array([[np.inf, 0, 0]], F32), 1)
    with pytest.raises(ValueError, match="index"):
        knn_query(np.zeros((4, 3)), good, 1)
    for bad_r in (-0.1, float("nan"), "x"):
        with pytest.raises(ValueError, match="r:"):
            index.radius(good, bad_r)
    with pytest.raises(ValueError, match="lo"):
        index.region([0, 0], [1, 1, 1])
    with pytest.raises(ValueError, match="hi"):
        index.region([0, 0, 0], [1, np.nan, 1])


def test_public_exports():
    assert splatreg.SpatialIndex is SpatialIndex
    assert splatreg.search.index.knn_query is knn_query
    assert f_knn_query is knn_query and f_nearest is nearest


# --------------------------------------------------------------------------- slow


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["surface", "random", "clustered"])
@pytest.mark.parametrize("k", [1, 16])
def test_large_clouds_match_ckdtree(kind, k):
    rng = np.random.default_rng(11)
    n = 20000
    if kind == "surface":
        a, q = torus(n, rng), torus(n, rng, noise=0.002)
    elif kind == "random":
        a, q = rng.uniform(-1, 1, (n, 3)), rng.uniform(-1.2, 1.2, (n, 3))
    else:
        c = rng.uniform(-1, 1, (20, 3))
        a = (c[:, None] + 0.01 * rng.standard_normal((20, n // 20, 3))).reshape(-1, 3)
        q = rng.uniform(-1.5, 1.5, (n, 3))
    a, q = a.astype(F32), q.astype(F32)
    idx, dist = build_index(jnp.asarray(a)).knn(jnp.asarray(q), k)
    ref_d, ref_i = cKDTree(a.astype(np.float64)).query(q.astype(np.float64), k)
    ref_d, ref_i = ref_d.reshape(n, k), ref_i.reshape(n, k)
    np.testing.assert_allclose(np.asarray(dist), ref_d, rtol=1e-5, atol=1e-6)
    assert (np.asarray(idx) == ref_i).mean() > 0.9999  # the rest: float ties within 1e-6


@pytest.mark.slow
@pytest.mark.parametrize("splat", ["donut", "kacytran"])
def test_trained_splat_means_match_ckdtree(splat):
    """Real 3DGS means: dense cores, sparse floaters (every tier of the search is exercised)."""
    from conftest import SPLATS, require_data
    from splatreg.io import load_ply

    a = np.asarray(load_ply(require_data(SPLATS[splat])).means, F32)
    rng = np.random.default_rng(2)
    q = a[rng.integers(0, len(a), 5000)] + 0.01 * a.std(0) * rng.standard_normal((5000, 3))
    q = q.astype(F32)
    index = build_index(jnp.asarray(a))
    tree = cKDTree(a.astype(np.float64))
    for k in (1, 16):
        idx, dist = index.knn(jnp.asarray(q), k)
        ref_d, ref_i = tree.query(q.astype(np.float64), k)
        np.testing.assert_allclose(np.asarray(dist), ref_d.reshape(len(q), k), rtol=1e-5, atol=1e-6)
        # trained splats hold exact duplicate means: compare indices up to ties
        got = np.linalg.norm(a[np.asarray(idx)].astype(np.float64) - q[:, None], axis=-1)
        np.testing.assert_allclose(got, ref_d.reshape(len(q), k), rtol=1e-5, atol=1e-6)
        assert all(len(set(r.tolist())) == k for r in np.asarray(idx))


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["rot10", "rot30", "offset"])
def test_large_off_surface_match_ckdtree(kind):
    """20k anchors, 20k queries off the surface (the solver's first iterations)."""
    rng = np.random.default_rng(12)
    n = 20000
    a = torus(n, rng).astype(F32)
    q = torus(n, rng).astype(F32)
    diag = float(np.linalg.norm(a.max(0) - a.min(0)))
    q = (q + 0.05 * diag / np.sqrt(3)).astype(F32) if kind == "offset" else _rotate(
        q, {"rot10": 10, "rot30": 30}[kind])
    index = build_index(jnp.asarray(a))
    tree = cKDTree(a.astype(np.float64))
    for k in (1, 16):
        idx, dist = index.knn(jnp.asarray(q), k)
        ref_d, ref_i = tree.query(q.astype(np.float64), k)
        ref_d, ref_i = ref_d.reshape(n, k), ref_i.reshape(n, k)
        np.testing.assert_allclose(np.asarray(dist), ref_d, rtol=1e-5, atol=1e-6)
        assert (np.asarray(idx) == ref_i).mean() > 0.9999  # the rest: float ties within 1e-6


def test_host_sorted_build_equals_the_traced_build(clouds):
    """Concrete points sort on the host (one NumPy sort of ``key << 32 | index``), traced ones
    with the in-graph radix sort: the same stable permutations, so the same index."""
    from splatreg.search import grid as _grid
    from splatreg.search.index import _build, _build_traced

    rng = np.random.default_rng(4)
    keys = jnp.asarray(rng.integers(0, 50, 3000), jnp.int32)  # many ties
    np.testing.assert_array_equal(_grid.host_sort_perm(keys),
                                  np.asarray(jax.jit(_grid.sort_perm, static_argnums=1)(keys, 6)))
    for name in ("surface", "clustered"):
        pts = jnp.asarray(clouds[name][0])
        valid = jnp.asarray(np.arange(M) % 5 != 0)
        n_sb, cell = _grid.n_superblocks(M), jnp.asarray(jnp.nan, pts.dtype)
        host, traced = _build(pts, valid, cell, n_sb), _build_traced(pts, valid, cell, n_sb)
        for a, b in zip(jax.tree_util.tree_leaves(host), jax.tree_util.tree_leaves(traced)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_index_with_measured_spacing_is_exact(clouds):
    """An index whose cell / spacing come from the caller (the residuals measure them on the
    target's k-NN lists) answers exactly, keeps the given spacing, and rejects a bad cell."""
    from splatreg.search.index import index_with_spacing

    pts = clouds["surface"][0]
    q = clouds["surface"][1]
    auto = build_index(pts)
    for cell in (float(auto.cell), 0.5 * float(auto.cell), 3.0 * float(auto.cell)):
        idx = index_with_spacing(pts, cell, 0.01, mask=np.arange(M) % 3 != 0)
        assert float(idx.spacing) == pytest.approx(0.01) and float(idx.cell) == pytest.approx(cell)
        ids, d = knn_query(idx, jnp.asarray(q), 5)
        assert_knn_exact(pts, q, ids, d, 5, valid=np.arange(M) % 3 != 0)
    with pytest.raises(ValueError, match="cell"):
        index_with_spacing(pts, None, 0.01)
    with pytest.raises(ValueError, match="cell"):
        index_with_spacing(pts, -1.0, 0.01)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_capped_nearest_is_exact_within_the_cap_and_beyond_it_otherwise(clouds, dtype):
    """``nearest(index, q, cap)``: rows whose nearest anchor lies within ``cap`` get the
    uncapped answer exactly; the others get an anchor beyond the cap, at its true distance."""
    a, _, _ = clouds["surface"]
    a = a.astype(dtype)
    index = build_index(jnp.asarray(a))
    rng = np.random.default_rng(11)
    q = np.concatenate([off_surface_queries(a, rng, kind).astype(dtype)
                        for kind in ("rot10", "offset", "far")])
    q = np.concatenate([q, a[:200] + rng.normal(0, 0.002, (200, 3)).astype(dtype)])
    ref_d = cKDTree(a.astype(np.float64)).query(q.astype(np.float64))[0]
    cap = float(np.quantile(ref_d, 0.5))
    idx, dist = jax.jit(nearest)(index, jnp.asarray(q), jnp.asarray(cap, dtype))
    full_i, full_d = nearest(index, jnp.asarray(q))
    within = np.asarray(full_d) <= cap
    assert 0.3 < within.mean() < 0.7
    np.testing.assert_array_equal(np.asarray(dist)[within], np.asarray(full_d)[within])
    np.testing.assert_array_equal(np.asarray(idx)[within], np.asarray(full_i)[within])
    assert (np.asarray(dist)[~within] > cap).all()
    got = np.linalg.norm(a[np.asarray(idx)].astype(np.float64) - q, axis=1)
    np.testing.assert_allclose(got, np.asarray(dist), rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_nearest_leaves_equals_nearest_with_and_without_a_cap(clouds, dtype):
    """``nearest_leaves`` (the leaf tier alone, queries in their own order) gives
    :func:`nearest`'s answers: on and off the surface, in shuffled order, with masked anchors,
    and with a cap (exact within it, an anchor beyond it otherwise)."""
    a, _, _ = clouds["surface"]
    a = a.astype(dtype)
    rng = np.random.default_rng(12)
    valid = rng.uniform(size=M) < 0.7
    q = np.concatenate([off_surface_queries(a, rng, kind).astype(dtype)
                        for kind in ("rot10", "offset", "far")])
    q = np.concatenate([q, a[:200] + rng.normal(0, 0.002, (200, 3)).astype(dtype)])
    q = q[rng.permutation(len(q))]  # no spatial order: slower, still exact
    for mask in (None, valid):
        index = build_index(jnp.asarray(a), mask=None if mask is None else jnp.asarray(mask))
        idx, dist = nearest_leaves(index, jnp.asarray(q))
        assert_knn_exact(a, q, np.asarray(idx)[:, None], np.asarray(dist)[:, None], 1, mask)
    ref_i, ref_d = nearest(index, jnp.asarray(q))
    cap = float(np.quantile(np.asarray(ref_d), 0.5))
    idx, dist = jax.jit(nearest_leaves)(index, jnp.asarray(q), jnp.asarray(cap, dtype))
    within = np.asarray(ref_d) <= cap
    np.testing.assert_array_equal(np.asarray(dist)[within], np.asarray(ref_d)[within])
    assert (np.asarray(dist)[~within] > cap).all() and valid[np.asarray(idx)].all()
    got = np.linalg.norm(a[np.asarray(idx)].astype(np.float64) - q, axis=1)
    np.testing.assert_allclose(got, np.asarray(dist), rtol=1e-5, atol=1e-7)
    empty_i, empty_d = nearest_leaves(index, jnp.zeros((0, 3), dtype))
    assert empty_i.shape == empty_d.shape == (0,)
    with pytest.raises(ValueError, match="SpatialIndex"):
        nearest_leaves(jnp.asarray(a), jnp.asarray(q))
