"""Correspondences and batched RANSAC kernels: exactness, recovery, determinism, jit / vmap."""
import numpy as np
import pytest

import jax
import jax.numpy as jnp
from scipy.spatial.transform import Rotation

from splatreg.init.ransac import (
    distinct_best, edge_consistent, match_features, ransac_hypotheses, rotation_angle_cos,
    score_hypotheses,
)


def _brute_matches(fs, ft, ratio, sm, tm):
    d = np.linalg.norm(fs[:, None] - ft[None], axis=-1)
    d[:, ~tm] = np.inf
    order = np.argsort(d, 1)
    j = order[:, 0]
    d1, d2 = d[np.arange(len(fs)), j], d[np.arange(len(fs)), order[:, 1]]
    dr = d.copy()
    dr[~sm, :] = np.inf
    back = np.argmin(dr, 0)
    mutual = back[j] == np.arange(len(fs))
    return j, sm & tm[j] & mutual & (d1 / d2 < ratio)


@pytest.mark.parametrize("chunk", [7, 1024])
def test_match_features_equals_brute_force(chunk):
    rng = np.random.default_rng(0)
    ft = rng.normal(size=(90, 33))
    fs = np.concatenate([ft[:60] + 0.05 * rng.normal(size=(60, 33)), rng.normal(size=(20, 33))])
    sm = rng.random(80) > 0.1
    tm = rng.random(90) > 0.1
    j, valid, lowe = match_features(jnp.asarray(fs), jnp.asarray(ft), jnp.asarray(sm),
                                    jnp.asarray(tm), 0.8, chunk=chunk)
    jr, vr = _brute_matches(fs, ft, 0.8, sm, tm)
    np.testing.assert_array_equal(np.asarray(j)[sm], jr[sm])
    np.testing.assert_array_equal(np.asarray(valid), vr)
    assert np.asarray(valid)[:60].sum() > 40 and not np.asarray(valid)[~sm].any()
    assert np.all(tm[np.asarray(j)[np.asarray(valid)]])  # masked targets are never returned
    # ratio 1 keeps every mutual match, a stricter ratio keeps a subset
    _, v1, _ = match_features(jnp.asarray(fs), jnp.asarray(ft), jnp.asarray(sm), jnp.asarray(tm),
                              1.0 + 1e-9, chunk=chunk)
    assert np.all(np.asarray(v1) >= np.asarray(valid)) and np.asarray(v1).sum() > vr.sum()


@pytest.mark.parametrize("chunk", [5, 16, 1024])
def test_match_features_ties_go_to_the_lowest_index_across_blocks(chunk):
    """Duplicated descriptors on both sides (in different row blocks): every nearest-neighbour
    choice, both directions, takes the lowest index, as np.argmin does."""
    rng = np.random.default_rng(3)
    ft = rng.normal(size=(30, 33))
    ft[20] = ft[3]  # target twins: a source matching them picks 3 (and its ratio is 1)
    fs = np.concatenate([ft[:12] + 0.01 * rng.normal(size=(12, 33)), rng.normal(size=(9, 33))])
    fs[17] = fs[2]  # source twins in different blocks: target 2 points back at source 2
    sm, tm = np.ones(21, bool), np.ones(30, bool)
    sm[4] = False
    j, valid, lowe = (np.asarray(a) for a in match_features(
        jnp.asarray(fs), jnp.asarray(ft), jnp.asarray(sm), jnp.asarray(tm), 1.0 + 1e-9,
        chunk=chunk))
    jr, vr = _brute_matches(fs, ft, 1.0 + 1e-9, sm, tm)
    np.testing.assert_array_equal(j[sm], jr[sm])
    np.testing.assert_array_equal(valid, vr)
    assert valid[2] and not valid[17]  # the later twin loses the mutual check
    fs3 = fs.copy()
    fs3[0] = ft[3]
    j3, v3, l3 = (np.asarray(a) for a in match_features(jnp.asarray(fs3), jnp.asarray(ft),
                                                      chunk=chunk))
    assert j3[0] == 3 and l3[0] in (0.0, 1.0)  # equally near twins: the lowest index wins


def test_edge_consistency_prefilter():
    rng = np.random.default_rng(1)
    P = rng.normal(size=(3, 3))
    R = Rotation.from_rotvec([0.3, 1.0, -0.5]).as_matrix()
    Q = P @ R.T + 2.0
    kw = dict(edge_tol=0.1, min_edge=0.05)
    assert edge_consistent(P, Q, with_scale=False, **kw)
    assert not edge_consistent(P, 1.5 * Q, with_scale=False, **kw)
    assert edge_consistent(P, 1.5 * Q, with_scale=True, **kw)
    assert not edge_consistent(P, 1.5 * Q, with_scale=True, scale_range=(0.5, 1.2), **kw)
    bent = Q.copy()
    bent[2] += 0.5 * np.linalg.norm(Q[0] - Q[1])
    assert not edge_consistent(P, bent, with_scale=True, **kw)
    dup = P.copy()
    dup[1] = dup[0]  # a repeated correspondence has a zero edge
    assert not edge_consistent(dup, dup, with_scale=False, **kw)


def _hyps(n, seed=2, dtype=np.float64):
    rng = np.random.default_rng(seed)
    R = Rotation.random(n, random_state=seed).as_matrix().astype(dtype)
    t = rng.normal(size=(n, 3)).astype(dtype)
    s = rng.uniform(0.7, 1.4, n).astype(dtype)
    return R, t, s


@pytest.mark.parametrize("dtype, tol", [(np.float64, 1e-9), (np.float32, 2e-3)])
def test_score_hypotheses_equals_direct_computation(dtype, tol):
    rng = np.random.default_rng(3)
    R, t, s = _hyps(300, dtype=dtype)
    P = rng.normal(size=(150, 3)).astype(dtype)
    Q = (s[7] * P @ R[7].T + t[7] + 0.05 * rng.normal(size=(150, 3))).astype(dtype)
    w = (rng.random(150) > 0.2).astype(dtype)
    eps = 0.1
    score, inl = score_hypotheses(*map(jnp.asarray, (R, t, s, P, Q, w)), eps, block=64)
    d2 = np.sum((s[:, None, None] * np.einsum("hij,cj->hci", R, P) + t[:, None] - Q) ** 2, -1)
    ref = np.sum(w * np.maximum(0.0, 1.0 - d2 / eps**2), -1)
    np.testing.assert_allclose(np.asarray(score), ref, atol=tol * 150)
    ref_inl = np.sum(w * (d2 < eps**2), -1)
    assert np.abs(np.asarray(inl) - ref_inl).max() <= (0 if dtype == np.float64 else 1)
    assert int(np.argmax(np.asarray(score))) == 7


KW = dict(n_draw=2048, n_hypotheses=512)  # one compiled configuration for most tests


def _correspondences(n=400, inlier_frac=0.3, scale=1.0, seed=4, noise=0.0):
    rng = np.random.default_rng(seed)
    R = Rotation.random(random_state=seed).as_matrix()
    t = rng.normal(size=3)
    P = rng.uniform(-1, 1, size=(n, 3))
    Q = scale * P @ R.T + t + noise * rng.normal(size=(n, 3))
    out = rng.random(n) > inlier_frac
    Q[out] = rng.uniform(-2, 2, size=(out.sum(), 3)) * scale + t
    valid = np.ones(n, bool)
    return P, Q, valid, ~out, R, t


@pytest.mark.parametrize("with_scale, scale", [(False, 1.0), (True, 0.8), (True, 1.3)])
def test_ransac_recovers_known_transform_with_70_percent_outliers(with_scale, scale):
    P, Q, valid, inl, R, t = _correspondences(scale=scale)
    out = ransac_hypotheses(jax.random.key(0), *map(jnp.asarray, (P, Q, valid)), 0.02, 0.1, 0.1,
                            (0.3, 3.0), with_scale=with_scale, **KW)
    np.testing.assert_allclose(np.asarray(out["R_best"]), R, atol=1e-8)
    np.testing.assert_allclose(np.asarray(out["t_best"]), t, atol=1e-8)
    np.testing.assert_allclose(float(out["s_best"]), scale, atol=1e-8)
    assert int(out["inliers_best"]) >= inl.sum()  # every true inlier (and maybe a lucky outlier)
    assert int(out["inliers_best"]) <= inl.sum() + 3
    assert 0 < int(out["n_pass"]) <= KW["n_draw"]


def test_ransac_is_deterministic_and_honours_validity():
    P, Q, valid, inl, R, t = _correspondences(noise=0.003, seed=5)
    args = (jnp.asarray(P), jnp.asarray(Q), jnp.asarray(valid), 0.02, 0.1, 0.1, (0.3, 3.0))
    kw = KW
    a = ransac_hypotheses(jax.random.key(7), *args, **kw)
    b = ransac_hypotheses(jax.random.key(7), *args, **kw)
    for k in a:
        np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]))
    c = ransac_hypotheses(jax.random.key(8), *args, **kw)
    assert not np.array_equal(np.asarray(a["R"]), np.asarray(c["R"]))  # the key drives samples
    ang = np.degrees(np.arccos(np.clip(float(rotation_angle_cos(c["R_best"], R)), -1, 1)))
    assert ang < 0.5
    # no valid rows: nothing passes, nothing scores
    none = ransac_hypotheses(jax.random.key(7), args[0], args[1], jnp.zeros(len(P), bool),
                             *args[3:], **kw)
    assert int(none["n_pass"]) == 0 and np.all(np.isneginf(np.asarray(none["score"])))
    # invalid rows are never sampled: all-outlier rows masked -> every hypothesis is good
    only = ransac_hypotheses(jax.random.key(7), args[0], args[1], jnp.asarray(inl), *args[3:],
                             **kw)
    cos = np.asarray(rotation_angle_cos(only["R"], jnp.asarray(R)))
    ang = np.degrees(np.arccos(np.clip(cos[np.isfinite(np.asarray(only["score"]))], -1, 1)))
    assert np.median(ang) < 1.0 and np.mean(ang < 5.0) > 0.95  # noisy minimal samples only
    all_ang = np.degrees(np.arccos(np.clip(np.asarray(rotation_angle_cos(a["R"], R)), -1, 1)))
    assert np.mean(all_ang < 5.0) < 0.5  # ... whereas with the outliers most are wrong


def test_ransac_max_corr_compaction_matches_full_and_vmap_matches_loop():
    P, Q, valid, inl, R, t = _correspondences(seed=6)
    valid = np.zeros(len(P), bool)
    valid[::2] = True
    args = (jnp.asarray(P), jnp.asarray(Q), jnp.asarray(valid), 0.02, 0.1, 0.1, (0.3, 3.0))
    kw = KW
    full = ransac_hypotheses(jax.random.key(1), *args, **kw)
    comp = ransac_hypotheses(jax.random.key(1), *args, max_corr=256, **kw)
    np.testing.assert_allclose(np.asarray(comp["score"]), np.asarray(full["score"]), atol=1e-9)
    keys = jax.random.split(jax.random.key(2), 3)
    run = lambda k: ransac_hypotheses(k, *args, **kw)["R_best"]  # noqa: E731
    batched = np.asarray(jax.vmap(run)(keys))
    for i in range(3):
        np.testing.assert_allclose(batched[i], np.asarray(run(keys[i])), atol=1e-9)


def test_distinct_best_picks_are_pairwise_apart():
    R, t, _ = _hyps(200, seed=9)
    score = np.random.default_rng(9).random(200)
    idx, ok = distinct_best(jnp.asarray(R), jnp.asarray(t), jnp.asarray(score), 8,
                            np.cos(np.radians(60.0)))
    idx, ok = np.asarray(idx), np.asarray(ok)
    assert idx[0] == np.argmax(score) and ok.all()
    picked = R[idx]
    cos = (np.einsum("aij,bij->ab", picked, picked) - 1) / 2
    off = ~np.eye(8, dtype=bool)
    assert np.all(cos[off] <= np.cos(np.radians(60.0)) + 1e-12)
    # with only two distinct rotations, the remaining picks repeat the best and say so
    R2 = np.stack([np.eye(3)] * 5 + [Rotation.from_rotvec([0, 0, 2.0]).as_matrix()] * 5)
    idx2, ok2 = distinct_best(jnp.asarray(R2), jnp.zeros((10, 3)), jnp.arange(10.0), 4, 0.9)
    assert list(np.asarray(ok2)) == [True, True, False, False]
    assert np.asarray(idx2)[0] == 9 and np.asarray(idx2)[1] == 4


@pytest.mark.parametrize("with_scale", [False, True])
def test_kabsch3_equals_the_svd_solution(with_scale):
    """The closed-form 3-point Kabsch / Umeyama of RANSAC's hypotheses: the SVD solution
    (``kabsch_umeyama``) to rounding in float64, on noisy, scaled and mirror-image samples
    (the flipped-plane branch); collinear samples still give a proper rotation."""
    from scipy.spatial.transform import Rotation

    from splatreg.init.global_sweep import kabsch_umeyama
    from splatreg.init.ransac import kabsch3

    rng = np.random.default_rng(0)
    n = 600
    P = rng.normal(size=(n, 3, 3))
    R = Rotation.random(n, random_state=1).as_matrix()
    s = rng.uniform(0.5, 2.0, n) if with_scale else np.ones(n)
    Q = s[:, None, None] * np.einsum("nij,nkj->nki", R, P) + rng.normal(size=(n, 1, 3))
    Q = Q + 0.2 * rng.normal(size=Q.shape)
    Q[:200] = Q[:200, ::-1] * np.array([1.0, 1.0, -1.0])  # mirror images
    got = kabsch3(jnp.asarray(P), jnp.asarray(Q), with_scale=with_scale)
    want = kabsch_umeyama(jnp.asarray(P), jnp.asarray(Q), with_scale=with_scale)
    for g, w in zip(got, want):
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), atol=1e-10)
    line = np.stack([np.zeros(3), np.ones(3), 2 * np.ones(3)])[None]
    Rl, tl, sl = kabsch3(jnp.asarray(line), jnp.asarray(line + 1.0), with_scale=with_scale)
    Rl = np.asarray(Rl[0])
    np.testing.assert_allclose(Rl @ Rl.T, np.eye(3), atol=1e-12)
    assert abs(np.linalg.det(Rl) - 1) < 1e-12 and np.isfinite(np.asarray(tl)).all()
