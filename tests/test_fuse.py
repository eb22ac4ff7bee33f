"""Fusion dedupe: known survivor sets, greedy-suppression semantics, brute == indexed path,
field preservation, automatic sizes with their fallbacks, and errors."""
import jax.numpy as jnp
import numpy as np
import pytest

from splatreg.core.types import Gaussians
from splatreg.pipelines.fuse import auto_knn_radius, auto_voxel_size, knn_dedupe, voxel_dedupe


def make(means, opacities, dtype=np.float64, log_scales=False, colors="sh", extras=True):
    n = len(means)
    rng = np.random.default_rng(n)
    q = rng.normal(size=(n, 4))
    sc = rng.uniform(0.01, 0.1, (n, 3))
    col = {"sh": rng.normal(size=(n, 4, 3)), "rgb": rng.uniform(size=(n, 3)), None: None}[colors]
    return Gaussians(
        jnp.asarray(means, dtype), jnp.asarray(q, dtype),
        jnp.asarray(np.log(sc) if log_scales else sc, dtype), jnp.asarray(opacities, dtype),
        None if col is None else jnp.asarray(col, dtype), log_scales,
        {"row": jnp.arange(n), "tag": np.arange(n) * 2.0} if extras else None,
    )


@pytest.fixture
def lattice_with_duplicates(rng):
    """A unit lattice plus offset copies of some sites; the expected survivors are known."""
    base = np.stack(np.meshgrid(*[np.arange(6.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
    dup_of = rng.choice(len(base), 90, replace=False)
    off = rng.uniform(-0.15, 0.15, (90, 3))
    means = np.r_[base, base[dup_of] + off]
    op = rng.normal(size=len(means)) * 3
    n = len(base)
    winners = set(range(n)) - set(dup_of.tolist())
    for j, i in enumerate(dup_of):
        winners.add(int(i) if op[i] >= op[n + j] else n + j)
    return means, op, sorted(winners)


def reference_voxel(means, op, voxel):
    """Dictionary transcription of 'highest opacity per voxel, ties to the lower index'."""
    cell = np.floor((means - means.min(0)) / voxel).astype(int)
    best = {}
    for i, c in enumerate(map(tuple, cell)):
        if c not in best or op[i] > op[best[c]]:
            best[c] = i
    return sorted(best.values())


def rows(g):
    return np.asarray(g.extras["row"]).tolist()


def test_knn_dedupe_known_survivors(lattice_with_duplicates):
    means, op, expected = lattice_with_duplicates
    g = make(means, op)
    assert rows(knn_dedupe(g, 0.5)) == expected


def test_voxel_dedupe_known_survivors(lattice_with_duplicates):
    means, op, expected = lattice_with_duplicates
    shifted = means + 0.5  # sites at voxel centres (the grid is anchored at the bbox minimum)
    shifted[0] = [0.0, 0.0, 0.0]  # pin the bbox minimum to the grid origin
    g = make(shifted, op)
    out = rows(voxel_dedupe(g, 1.0))
    assert out == reference_voxel(shifted, op, 1.0)
    assert out == expected


def test_voxel_dedupe_matches_reference_on_random_cloud(rng):
    means = rng.uniform(-2, 3, (3000, 3))
    op = np.round(rng.normal(size=3000), 1)  # many ties
    for voxel in (0.3, 0.77):
        assert rows(voxel_dedupe(make(means, op), voxel)) == reference_voxel(means, op, voxel)


def test_knn_greedy_suppression_semantics():
    # chain 0 -- 1 -- 2 (each link < r, 0 -- 2 > r): 1 is suppressed by 0, so 2 survives
    g = make(np.array([[0.0, 0, 0], [0.4, 0, 0], [0.8, 0, 0]]), np.array([3.0, 2.0, 1.0]))
    assert rows(knn_dedupe(g, 0.5)) == [0, 2]
    # the middle one highest: it suppresses both ends
    g = make(np.array([[0.0, 0, 0], [0.4, 0, 0], [0.8, 0, 0]]), np.array([1.0, 3.0, 2.0]))
    assert rows(knn_dedupe(g, 0.5)) == [1]
    # ties go to the lower index; logits and sigmoid(logits) rank the same
    g = make(np.array([[0.0, 0, 0], [0.1, 0, 0], [5.0, 0, 0], [5.1, 0, 0]]),
             np.array([0.5, 0.5, -2.0, 4.0]))
    assert rows(knn_dedupe(g, 0.5)) == [0, 3]
    assert rows(voxel_dedupe(g, 1.0)) == [0, 3]


def test_knn_brute_and_indexed_paths_give_identical_survivors(rng):
    pytest.importorskip("splatreg.search.index")
    a = rng.uniform(0, 1, (1500, 3))
    b = a + rng.normal(scale=0.01, size=a.shape)
    means = np.r_[a, b, a[:100]]  # jittered copies plus exact duplicates
    op = rng.normal(size=len(means))
    g = make(means, op)
    for radius in (0.01, 0.03):
        brute = rows(knn_dedupe(g, radius))
        assert rows(knn_dedupe(g, radius, use_index=True)) == brute
        assert len(a) // 3 < len(brute) < len(means)


def test_no_survivor_within_radius_of_a_higher_priority_one(rng):
    means = rng.uniform(0, 1, (800, 3))
    op = rng.normal(size=800)
    out = knn_dedupe(make(means, op), 0.08)
    kept = np.array(rows(out))
    d = np.linalg.norm(means[kept, None] - means[None, kept], axis=-1)
    np.fill_diagonal(d, np.inf)
    assert d.min() > 0.08
    dropped = np.setdiff1d(np.arange(800), kept)  # every dropped one has a stronger survivor near
    dd = np.linalg.norm(means[dropped, None] - means[None, kept], axis=-1)
    assert np.all(np.any((dd <= 0.08) & (op[kept][None] >= op[dropped][:, None]), axis=1))


@pytest.mark.parametrize("dtype, log_scales, colors", [
    (np.float32, True, "sh"), (np.float64, False, "rgb"), (np.float32, False, None),
])
def test_fields_dtype_and_flags_preserved(rng, dtype, log_scales, colors):
    means = rng.uniform(0, 1, (400, 3))
    means[200:] = means[:200] + 1e-3
    g = make(means, rng.normal(size=400), dtype, log_scales, colors)
    for out in (voxel_dedupe(g, 0.05), knn_dedupe(g, 0.01)):
        keep = rows(out)
        assert 150 < len(keep) < 400
        assert out.log_scales == log_scales
        for name in ("means", "quats", "scales", "opacities", "colors"):
            a, b = getattr(out, name), getattr(g, name)
            if b is None:
                assert a is None
                continue
            assert isinstance(a, type(b)) and a.dtype == b.dtype
            np.testing.assert_array_equal(a, np.asarray(b)[keep])
        np.testing.assert_array_equal(out.extras["tag"], np.arange(400)[keep] * 2.0)


def test_empty_and_single_input_returned_unchanged():
    for n in (0, 1):
        g = make(np.zeros((n, 3)), np.zeros(n))
        assert voxel_dedupe(g) is g and knn_dedupe(g) is g and knn_dedupe(g, use_index=True) is g


def test_auto_sizes_from_spacing_and_fallbacks():
    base = np.stack(np.meshgrid(*[np.arange(5.0)] * 3, indexing="ij"), -1).reshape(-1, 3) * 0.2
    g = make(base, np.zeros(len(base)))
    assert auto_voxel_size(g) == pytest.approx(1.5 * 0.2)
    assert auto_knn_radius(g) == pytest.approx(0.1)
    # coincident means: zero spacing -> median linear scale (log-scales are exponentiated)
    same = make(np.ones((6, 3)), np.zeros(6), log_scales=True)
    scale = float(np.median(np.exp(np.asarray(same.scales))))
    assert auto_knn_radius(same) == pytest.approx(0.5 * scale)
    one = make(np.ones((1, 3)), np.zeros(1))
    assert auto_voxel_size(one) == pytest.approx(1.5 * float(np.median(np.asarray(one.scales))))
    # zero scales too -> bounding-box fraction; nothing at all -> 1.0
    pts = np.r_[np.zeros((5, 3)), [[3.0, 4.0, 0.0]]]
    flat = make(pts, np.zeros(6)).replace(scales=jnp.zeros((6, 3)))
    assert auto_voxel_size(flat) == pytest.approx(1.5 * 5e-3)
    assert auto_knn_radius(flat.subset(np.arange(5))) == 1.0


@pytest.mark.parametrize("call, match", [
    (lambda g: voxel_dedupe(g, 0.0), "voxel"),
    (lambda g: voxel_dedupe(g, -1.0), "voxel"),
    (lambda g: voxel_dedupe(g, float("nan")), "voxel"),
    (lambda g: voxel_dedupe(g, 1e-300), "voxel"),
    (lambda g: knn_dedupe(g, 0.0), "radius"),
    (lambda g: knn_dedupe(g, "big"), "radius"),
    (lambda g: knn_dedupe(g.replace(means=g.means[:, :2])), "means"),
    (lambda g: voxel_dedupe(np.zeros((3, 3))), "Gaussians"),
])
def test_bad_inputs_raise(call, match):
    g = make(np.random.default_rng(0).uniform(size=(10, 3)), np.zeros(10))
    with pytest.raises(ValueError, match=match):
        call(g)
