"""Warm-started nearest neighbour (splatreg.search.warm): always the exact answer, every tier."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from splatreg.search import warm as wn
from splatreg.core import lie
from splatreg.residuals.base import warm_match
from splatreg.residuals.target import anchor_knn
from splatreg.search.index import build_index, nearest
from splatreg.synthetic import make_pair


def _brute(points, mask, q):
    """Exact nearest distance of each query to the valid anchors, in float64 (scipy's k-d
    tree: the same answer as a full scan, without a (Q, M) matrix)."""
    from scipy.spatial import cKDTree

    p = np.asarray(points, np.float64)[np.asarray(mask)]
    return cKDTree(p).query(np.asarray(q, np.float64))[0]


def _setup(n=3000, dtype=jnp.float32, mask_every=None, seed=0):
    target, source, T = make_pair("asymmetric", n, rotation_deg=10.0, noise=0.002, seed=seed)
    tp = jnp.asarray(target.means, dtype)
    mask = np.ones(n, bool)
    if mask_every:
        mask[::mask_every] = False
    mask = jnp.asarray(mask)
    index = build_index(tp, mask=mask)
    ids, dist = anchor_knn(tp, mask, 30)
    g = wn.hop_graph(tp, mask, ids, dist)
    sp = jnp.asarray(source.means, dtype)
    return tp, mask, index, g, sp, jnp.asarray(T, dtype)


def _search(index):
    return lambda q: nearest(index, q)


def _check(tp, mask, q, idx, dist):
    want = _brute(tp, mask, q)
    got_pts = np.asarray(tp, np.float64)[np.asarray(idx)]
    np.testing.assert_allclose(np.asarray(dist, np.float64), want, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(got_pts - np.asarray(q, np.float64), axis=1), want,
                               rtol=1e-5, atol=1e-7)
    assert np.asarray(mask)[np.asarray(idx)].all()


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_small_step_is_exact_and_identical_to_the_index(dtype):
    tp, mask, index, g, sp, T = _setup(dtype=dtype)
    q0 = lie.act(T, sp)
    prev, _ = nearest(index, q0)
    T1 = lie.retract(T, jnp.asarray([2e-3, 0, -1e-3, 1e-3, 2e-3, 0], dtype))
    q1 = lie.act(T1, sp)
    idx, dist = jax.jit(lambda q, p: wn.warm_nearest(_search(index), g, q, p))(q1, prev)
    ref_i, ref_d = nearest(index, q1)
    np.testing.assert_array_equal(np.asarray(dist), np.asarray(ref_d))  # same expression
    _check(tp, mask, q1, idx, dist)
    # almost every row is served by the hop tier (the point of the module)
    _, _, ok = wn._hop(g, g.near, g.r_near, q1, prev)
    assert float(jnp.mean(ok)) > 0.9


@pytest.mark.parametrize("start", ["random", "none", "far"])
def test_any_start_gives_the_exact_answer(start):
    tp, mask, index, g, sp, T = _setup(mask_every=7)
    q = lie.act(T, sp)
    n = q.shape[0]
    rng = np.random.default_rng(1)
    if start == "random":  # bad starts: tier 1 fails for most rows -> the exact search
        prev = jnp.asarray(rng.integers(0, tp.shape[0], n), jnp.int32)
    elif start == "none":
        prev = jnp.full((n,), -1, jnp.int32)
    else:  # good starts but queries pushed far off the surface: the brute-force tier
        prev, _ = nearest(index, q)
        q = q.at[:5].add(0.3)
    idx, dist = wn.warm_nearest(_search(index), g, q, prev, hops=2)
    _check(tp, mask, q, idx, dist)


def test_each_tier_runs_and_is_exact():
    """Tier 2 (the whole k-NN list) and tier 3 (brute force) on rows forced into them."""
    tp, mask, index, g, sp, T = _setup()
    q = lie.act(T, sp)
    prev, _ = nearest(index, q)
    n = q.shape[0]
    # 100 rows start a few anchors away: tier 1 fails for some of them, tier 2 takes those
    shifted = prev.at[:100].set(g.ids[prev[:100], 8])
    _, _, ok1 = wn._hop(g, g.near, g.r_near, q, shifted)
    assert 0 < int(jnp.sum(~ok1)) <= n // wn._CAP_B
    idx, dist = wn.warm_nearest(_search(index), g, q, shifted)
    _check(tp, mask, q, idx, dist)
    # a few rows far from every anchor: uncertifiable by the lists, answered by brute force
    far = q.at[:3].set(q[:3] * 4.0)
    idx, dist = wn.warm_nearest(_search(index), g, far, prev)
    _check(tp, mask, far, idx, dist)


def test_hop_graph_radius_is_infinite_when_a_list_holds_every_valid_anchor():
    pts = jnp.asarray(np.random.default_rng(0).normal(size=(40, 3)), jnp.float32)
    mask = jnp.asarray(np.arange(40) < 10)  # 10 valid anchors < 16 list entries
    ids, dist = anchor_knn(pts, mask, 30)
    g = wn.hop_graph(pts, mask, ids, dist)
    assert bool(jnp.all(jnp.isinf(g.r_near[:10]))) and bool(jnp.all(jnp.isinf(g.r_ids[:10])))
    index = build_index(pts, mask=mask)
    q = jnp.asarray(np.random.default_rng(1).normal(size=(25, 3)), jnp.float32)
    idx, dist = wn.warm_nearest(_search(index), g, q, jnp.zeros((25,), jnp.int32))
    _check(pts, mask, q, idx, dist)


def test_register_warm_search_matches_the_exact_search(monkeypatch):
    """The warm search changes the cost of a solve, not its answer."""
    from splatreg import register
    from splatreg.residuals import ICP, SDF

    target, source, _ = make_pair("asymmetric", 3000, rotation_deg=10.0, noise=0.001, seed=3)
    warm = register(target, source, residuals=[ICP(point_to_plane=True)])
    monkeypatch.setattr(ICP, "has_search", lambda self, st: False)
    monkeypatch.setattr(SDF, "has_search", lambda self, st: False)
    exact = register(target, source, residuals=[ICP(point_to_plane=True)])
    # rows are summed in another order (spatially sorted only on the warm path)
    np.testing.assert_allclose(np.asarray(warm.T), np.asarray(exact.T), atol=2e-5)


def test_beyond_is_exact_within_the_cap_and_certified_beyond_it():
    tp, mask, index, g, sp, T = _setup()
    q = lie.act(T, sp)
    prev, _ = nearest(index, q)
    q = q.at[::3].add(jnp.asarray([0.0, 0.0, 0.05], q.dtype))  # a third pushed off the surface
    cap = jnp.asarray(0.02, q.dtype)
    idx, dist = wn.warm_nearest(_search(index), g, q, prev, beyond=cap)
    want = _brute(tp, mask, q)
    inside = want <= 0.02
    assert 0 < inside.sum() < len(want)
    np.testing.assert_allclose(np.asarray(dist)[inside], want[inside], rtol=1e-6, atol=1e-9)
    assert (np.asarray(dist)[~inside] > 0.02).all()  # beyond the cap stays beyond it
    got = np.linalg.norm(np.asarray(tp)[np.asarray(idx)] - np.asarray(q), axis=1)
    np.testing.assert_allclose(got, np.asarray(dist), rtol=1e-5, atol=1e-7)


def test_capped_register_matches_the_exact_search(monkeypatch):
    """With a cap and a crop the truncated cost is so flat that the row summation order alone
    moves the LM's stopping point by ~1e-4: compare with the exact search over the SAME
    (spatially sorted) rows, which must give the identical solve."""
    from splatreg import register
    from splatreg.residuals import ICP

    target, source, _ = make_pair("asymmetric", 3000, rotation_deg=10.0, noise=0.001, crop=0.4,
                                  seed=4)
    res = [ICP(point_to_plane=True, max_correspondence_distance=0.03)]
    warm = register(target, source, residuals=res)
    monkeypatch.setattr(ICP, "match", lambda self, T, st, prev, hops=1, beyond=None: warm_match(
        lambda q: self._search(st.index, q), T, st.source_points, st.hop, None))
    exact = register(target, source, residuals=res)
    np.testing.assert_array_equal(np.asarray(warm.T), np.asarray(exact.T))
    assert warm.info["n_iters"] == exact.info["n_iters"] > 5
    assert warm.info["rmse"] == exact.info["rmse"]


@pytest.mark.parametrize("start", ["entry", "prev"])
def test_greedy_search_is_consistent_and_mostly_exact(start):
    """The coarse stage's approximate search: every answer is a valid anchor at the returned
    distance, never nearer than the true nearest, never farther than its start, and it finds
    the exact answer for nearly every on-surface query (from a strided-anchor entry or from the
    previous pose's answers)."""
    tp, mask, index, g, sp, T = _setup(mask_every=7)
    q = lie.act(T, sp)
    prev = None
    if start == "prev":
        prev, _ = nearest(index, lie.act(lie.retract(T, jnp.asarray([0.01, 0, 0, 0, 0.02, 0],
                                                                   T.dtype)), sp))
    idx, dist = jax.jit(lambda q, p: wn.greedy_nearest(g, q, p, hops=8))(q, prev)
    idx, dist = np.asarray(idx), np.asarray(dist, np.float64)
    want = _brute(tp, mask, q)
    assert np.asarray(mask)[idx].all()
    got = np.linalg.norm(np.asarray(tp, np.float64)[idx] - np.asarray(q, np.float64), axis=1)
    np.testing.assert_allclose(got, dist, rtol=1e-5, atol=1e-7)
    assert (dist >= want * (1 - 1e-6)).all()
    assert np.mean(np.isclose(dist, want, rtol=1e-6)) > 0.95
    if prev is not None:
        d_start = np.linalg.norm(np.asarray(tp)[np.asarray(prev)] - np.asarray(q), axis=1)
        assert (dist <= d_start * (1 + 1e-6)).all()


def test_greedy_coarse_stage_reaches_the_exact_coarse_pose(monkeypatch):
    """The coarse stage runs the greedy search; its pose only seeds the exact full stage, so the
    solve ends where the exact-coarse solve does."""
    from splatreg.residuals import ICP
    from splatreg.solvers.lm import run_lm

    target, source, T_gt = make_pair("asymmetric", 4000, rotation_deg=10.0, noise=0.001, seed=5)
    res = [ICP(point_to_plane=True)]
    T_g, info_g = run_lm(res, target, source, coarse=8)
    monkeypatch.setattr(ICP, "approx_match", lambda self, T, st, prev, hops=4: self.match(
        T, st, prev, 1))
    T_e, info_e = run_lm(res, target, source, coarse=8)
    assert info_g["coarse_iters"] > 0 and info_e["coarse_iters"] > 0
    np.testing.assert_allclose(np.asarray(T_g), np.asarray(T_e), atol=5e-5)
    err = np.linalg.norm(np.asarray(T_g, np.float64) - np.asarray(T_gt, np.float64))
    assert err < 5e-3


@pytest.mark.parametrize("n_far", [3, 40, 100, 180])
def test_every_brute_chunk_count_is_exact(n_far):
    """The brute-force tier takes its rows 16 at a time: one chunk or several, each answers
    exactly."""
    tp, mask, index, g, sp, T = _setup()
    q = lie.act(T, sp)
    prev, _ = nearest(index, q)
    far = q.at[:n_far].set(q[:n_far] * 4.0)  # uncertifiable by any list: brute force
    _, _, ok = wn._hop(g, g.ids, g.r_ids, far, prev)
    assert int(jnp.sum(~ok)) >= n_far and int(jnp.sum(~ok)) <= q.shape[0] // wn._CAP_B
    idx, dist = jax.jit(lambda q, p: wn.warm_nearest(_search(index), g, q, p))(far, prev)
    _check(tp, mask, far, idx, dist)


def test_anchor_knn_layout_with_scattered_padding():
    """Valid rows list their exact nearest valid rows (self first); padded rows list only
    themselves at distance 0; with fewer valid rows than columns the rest name a padded row at
    distance inf. Distances are host arrays."""
    rng = np.random.default_rng(2)
    pts = rng.normal(size=(300, 3)).astype(np.float32)
    m = rng.random(300) > 0.3
    ids, dist = anchor_knn(jnp.asarray(pts), jnp.asarray(m), 12)
    ids = np.asarray(ids)
    assert isinstance(dist, np.ndarray) and dist.dtype == np.float32 and ids.dtype == np.int32
    v = np.flatnonzero(m)
    full = np.linalg.norm(pts[v][:, None].astype(np.float64) - pts[v][None], axis=-1)
    np.testing.assert_allclose(dist[v], np.sort(full, 1)[:, :12], rtol=1e-6, atol=1e-7)
    assert m[ids[v]].all() and (ids[v, 0] == v).all()
    pad = np.flatnonzero(~m)
    assert (ids[pad] == pad[:, None]).all() and (dist[pad] == 0).all()
    few = np.zeros(300, bool)
    few[[5, 50, 70]] = True  # 3 valid rows, 12 columns
    ids, dist = anchor_knn(jnp.asarray(pts), jnp.asarray(few), 12)
    ids = np.asarray(ids)
    assert set(ids[5, :3].tolist()) == {5, 50, 70} and not few[ids[5, 3:]].any()
    assert np.isinf(dist[few][:, 3:]).all()


def test_knn_cell_matches_the_index_estimate():
    """The cell / spacing read off the k-NN lists estimate what the index's own strided-sample
    estimate does (same definitions), and degenerate lists give ``None``."""
    from splatreg.search import grid as _grid
    from splatreg.residuals.target import knn_cell

    tp, mask, index, g, sp, T = _setup()
    _, dist = anchor_knn(tp, mask, 30)
    s, cell = knn_cell(dist, np.asarray(mask))
    s_est, cell_est = (float(x) for x in _grid.estimate_spacing(tp, mask))
    assert s == pytest.approx(s_est, rel=0.15) and cell == pytest.approx(cell_est, rel=0.15)
    assert s <= cell <= 8 * s
    assert knn_cell(dist[:, :8], np.asarray(mask)) is None  # lists too short for the cell
    assert knn_cell(np.zeros((10, 30), np.float32), np.ones(10, bool)) is None  # coincident
    dup = dist.copy()
    dup[:, 1] = 0.0  # every row has an exact duplicate: the next positive distance counts
    assert knn_cell(dup, np.asarray(mask))[0] == pytest.approx(float(np.median(dist[:, 2])),
                                                               rel=1e-6)


def test_spatial_order_host_sort_equals_the_traced_sort():
    from splatreg.residuals.base import spatial_order

    tp, mask, index, g, sp, T = _setup(mask_every=5)
    np.testing.assert_array_equal(np.asarray(spatial_order(tp, mask)),
                                  np.asarray(jax.jit(spatial_order)(tp, mask)))


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_nearest_within_certified_rows_are_exact(dtype):
    """The single-box search behind the box tier: a certified row is the exact nearest anchor
    (same distance expression as the index), whatever its bound; with a bound above the true
    distance near the surface almost every row certifies; far-off queries and bounds wider
    than the box do not (never a wrong answer)."""
    from splatreg.search.index import nearest_within

    tp, mask, index, g, sp, T = _setup(mask_every=5, dtype=dtype)
    q = lie.act(T, sp)
    q = q.at[:4].multiply(4.0)  # far off the anchors: the box (<= 4 cells) cannot reach them
    ref_i, ref_d = nearest(index, q)
    within = jax.jit(lambda a, b: nearest_within(index, a, b))  # one program for every call
    rng = np.random.default_rng(2)
    for scale in (1.5, rng.uniform(0.2, 3.0, q.shape[0])):
        idx, dist, ok = within(q, ref_d * jnp.asarray(scale, dtype))
        ok = np.asarray(ok)
        np.testing.assert_array_equal(np.asarray(dist)[ok], np.asarray(ref_d)[ok])
        _check(tp, mask, q[ok], np.asarray(idx)[ok], np.asarray(dist)[ok])
        assert not ok[:4].any()
        if np.ndim(scale) == 0:  # a bound above the true distance: almost every row certifies
            assert ok[4:].mean() > 0.99
    assert ok.mean() > 0.5  # random bounds: the ones >= the true distance mostly certify


@pytest.fixture(scope="module")
def box_case():
    """A 12k-anchor target with 16-anchor lists (no tier 2) and the warm search with the box
    tier, compiled once for every chunk count's case."""
    from splatreg.search.index import nearest_within

    target, _, _ = make_pair("asymmetric", 12000, rotation_deg=10.0, noise=0.002, seed=3)
    tp, mask = jnp.asarray(target.means), jnp.ones(12000, bool)
    index = build_index(tp, mask=mask)
    g = wn.hop_graph(tp, mask, *anchor_knn(tp, mask, 16))

    @jax.jit
    def search(index, g, q, prev):
        return wn.warm_nearest(_search(index), g, q, prev,
                               box=lambda a, u: nearest_within(index, a, u))

    return tp, mask, index, g, search, jax.jit(nearest_within)


@pytest.mark.parametrize("n_bad", [20, 150, 400, 700])
def test_every_box_chunk_count_is_exact(box_case, n_bad):
    """Tier 3 (the box search), 64 rows at a time (one chunk to eleven), with 16-anchor lists (no tier 2): rows started a few anchors away fail tier 1 and
    are answered by the box search, exactly; far rows among them go on to the brute force."""
    tp, mask, index, g, search, within = box_case
    rng = np.random.default_rng(n_bad)
    # queries a fifth of a spacing off the anchors: tier 1 certifies them from their nearest
    q = tp + jnp.asarray(rng.normal(scale=0.2 * float(index.spacing), size=tp.shape), tp.dtype)
    prev, _ = nearest(index, q)
    rows = rng.choice(q.shape[0], 4 * n_bad, replace=False)
    start = prev.at[rows].set(g.ids[g.ids[prev[rows], 15], 15])  # two list-ends away
    _, _, ok = wn._hop(g, g.near, g.r_near, q, start)
    bad = np.intersect1d(np.flatnonzero(~np.asarray(ok)), rows)[:n_bad]
    start = prev.at[bad].set(start[bad])
    q = q.at[bad[:2]].multiply(4.0)  # two of them far off: past the box, to the brute force
    _, d2, ok = wn._hop(g, g.near, g.r_near, q, start)
    assert n_bad - 2 <= int(jnp.sum(~ok)) <= n_bad + 20 <= q.shape[0] // wn._CAP_B
    # the box search certifies the near ones from their tier-1 bound
    assert float(jnp.mean(within(index, q, jnp.sqrt(d2))[2][bad[2:]])) > 0.95
    idx, dist = search(index, g, q, start)
    _check(tp, mask, q, idx, dist)
    np.testing.assert_array_equal(np.asarray(dist), np.asarray(nearest(index, q)[1]))


def test_cell_anchor_starts_near_the_query_and_never_at_padding():
    """The first search's starts: a valid anchor a cell or so from a query near the surface
    (the nearest of eight bucket heads, so hash collisions with far cells lose); ``-1`` where
    the eight buckets around the query are empty."""
    from splatreg.search.index import cell_anchor

    tp, mask, index, g, sp, T = _setup(mask_every=4)
    q = lie.act(T, sp)
    start = np.asarray(jax.jit(lambda a: cell_anchor(index, a))(q))
    assert (start >= 0).all() and np.asarray(mask)[start].all()
    gap = np.linalg.norm(np.asarray(tp)[start] - np.asarray(q), axis=1)
    assert np.quantile(gap, 0.99) < 2 * float(index.cell)
    # nothing around: no start, or the head of a far cell hashed to the same bucket
    far = np.asarray(cell_anchor(index, q[:64] + 100.0))
    assert (far == -1).any() and np.asarray(mask)[far[far >= 0]].all()


@pytest.mark.parametrize("where", ["near", "far"])
def test_first_search_from_cell_starts_is_exact(where):
    """``warm_match`` without a previous answer (the first evaluation of a solve without a
    coarse stage) starts from ``cell_anchor`` and certifies: the exact search's distances, near
    the surface (most rows certify) and far from it (the buffers overflow into the search)."""
    from splatreg.residuals.base import index_tiers

    tp, mask, index, g, sp, T = _setup(mask_every=7)
    if where == "far":
        T = T.at[:3, 3].add(0.5)
    idx, dist = jax.jit(lambda t, p: warm_match(_search(index), t, p, g, None, 1,
                                                **index_tiers(index)))(T, sp)
    q = lie.act(T, sp)
    np.testing.assert_array_equal(np.asarray(dist), np.asarray(nearest(index, q)[1]))
    _check(tp, mask, q, idx, dist)


@pytest.mark.parametrize("frac", [0.15, 0.4, 0.9])
def test_many_uncertified_rows_take_the_exact_search_on_those_rows(frac):
    """More uncertified rows than the tier-2 buffer holds: the exact search runs on a Q / 4
    or Q / 2 buffer of those rows (or, past half, on every row); the answer is the same."""
    tp, mask, index, g, sp, T = _setup(mask_every=7)
    q = lie.act(T, sp)
    prev, _ = nearest(index, q)
    n = q.shape[0]
    bad = np.random.default_rng(2).random(n) < frac
    far_start = jnp.asarray(np.random.default_rng(3).integers(0, tp.shape[0], n), jnp.int32)
    start = jnp.where(jnp.asarray(bad), far_start, prev)
    _, _, ok = wn._hop(g, g.near, g.r_near, q, start)
    assert int(jnp.sum(~ok)) > n // wn._CAP_B
    idx, dist = jax.jit(lambda q, p: wn.warm_nearest(_search(index), g, q, p))(q, start)
    _check(tp, mask, q, idx, dist)


def _capped_case():
    """Queries of which a third sits 0.05 off the surface, a 0.02 cap, exact first answers."""
    tp, mask, index, g, sp, T = _setup(mask_every=7)
    sp = sp.at[::3].add(jnp.asarray([0.0, 0.0, 0.05], sp.dtype))
    cap = jnp.asarray(0.02, sp.dtype)
    return tp, mask, index, g, sp, T, cap


def _check_capped(tp, mask, q, idx, dist, cap):
    want = _brute(tp, mask, q)
    inside = want <= float(cap)
    assert 0 < inside.sum() < len(want)
    np.testing.assert_allclose(np.asarray(dist)[inside], want[inside], rtol=1e-6, atol=1e-9)
    assert (np.asarray(dist)[~inside] > float(cap)).all()
    got = np.linalg.norm(np.asarray(tp, np.float64)[np.asarray(idx)] - np.asarray(q), axis=1)
    np.testing.assert_allclose(got, np.asarray(dist), rtol=1e-5, atol=1e-7)
    return want


@pytest.mark.parametrize("frac", [0.02, 0.3])
def test_capped_search_inside_the_warm_search(frac):
    """A capped term's warm search over a capped exact search (what ICP with a
    ``max_correspondence_distance`` runs): exact within the cap, beyond it otherwise, whether
    the uncertified rows fit the tier-2 buffer (its overflow: the search on that buffer) or
    take the search on their own rows."""
    tp, mask, index, g, sp, T, cap = _capped_case()
    q = lie.act(T, sp)
    prev, _ = nearest(index, q)
    n = q.shape[0]
    bad = np.random.default_rng(4).random(n) < frac
    start = jnp.where(jnp.asarray(bad), jnp.asarray(
        np.random.default_rng(5).integers(0, tp.shape[0], n), jnp.int32), prev)
    search = lambda x: nearest(index, x, cap)  # noqa: E731
    idx, dist = jax.jit(lambda q, p: wn.warm_nearest(search, g, q, p, beyond=cap))(q, start)
    _check_capped(tp, mask, q, idx, dist, cap)


def test_rows_known_beyond_a_bound_keep_their_start_and_a_lower_bound():
    """warm_match(bound=...): a row whose previous distance, less how far it moved, exceeds the
    bound keeps its previous anchor with that lower bound as its distance; every other row
    gets its exact nearest anchor."""
    from splatreg.residuals.base import SearchBound

    tp, mask, index, g, sp, T = _setup()
    sp = sp.at[::3].add(jnp.asarray([0.0, 0.0, 0.05], sp.dtype))  # a third off the surface
    prev, d0 = nearest(index, lie.act(T, sp))
    T1 = lie.retract(T, jnp.asarray([2e-3, 0, -1e-3, 1e-3, 2e-3, 0], sp.dtype))
    bound = SearchBound(jnp.asarray(0.02, sp.dtype), T, d0)
    idx, dist = jax.jit(lambda T1, prev, b: warm_match(_search(index), T1, sp, g, prev, bound=b))(
        T1, prev, bound)
    q1 = lie.act(T1, sp)
    want = _brute(tp, mask, q1)
    dist = np.asarray(dist, np.float64)
    skipped = dist < want * (1 - 1e-6)
    assert 0 < skipped.sum() and (want[skipped] > 0.02).all()
    np.testing.assert_array_equal(np.asarray(idx)[skipped], np.asarray(prev)[skipped])
    assert (dist[skipped] > 0.02).all()  # still certified beyond the bound
    _check(tp, mask, q1[~skipped], np.asarray(idx)[~skipped], dist[~skipped])


def test_left_over_rows_take_the_leaf_tier_on_small_targets_only(monkeypatch):
    """``index_tiers``: over at most ``LEAF_REST_MAX`` anchors the rows the warm tiers leave go
    to ``nearest_leaves`` (with the cap), over more to the caller's ``search``; both answer as
    the exact search does (the far case: most rows overflow into that search)."""
    import splatreg.residuals.base as rb

    tp, mask, index, g, sp, T = _setup(mask_every=7)
    T = T.at[:3, 3].add(0.5)
    q = lie.act(T, sp)
    assert "rest" in rb.index_tiers(index, 0.1)
    rest = rb.index_tiers(index, None)["rest"]
    np.testing.assert_array_equal(np.asarray(rest(q)[1]), np.asarray(nearest(index, q)[1]))
    monkeypatch.setattr(rb, "LEAF_REST_MAX", tp.shape[0] - 1)
    assert "rest" not in rb.index_tiers(index) and {"box", "entry"} <= set(rb.index_tiers(index))
