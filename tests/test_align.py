"""splatreg.init.global_sweep: super-Fibonacci sampling, Kabsch/Umeyama, and the global init sweep."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from splatreg.init import global_sweep as align
from splatreg.init.global_sweep import global_align, kabsch_umeyama, super_fibonacci_quaternions
from splatreg.synthetic import Ellipsoid, Shape, make_pair, pose_error

PROBES = Rotation.random(5000, random_state=0).as_quat(scalar_first=True)


def _covering_deg(q):
    """Largest angle from a random probe rotation to its nearest sample (covering radius)."""
    c = np.abs(PROBES @ np.asarray(q, np.float64).T).max(1)
    return float(np.degrees(2 * np.arccos(np.clip(c, -1, 1))).max())


def _random_sim3(rng, scale=1.0):
    R = Rotation.random(random_state=rng).as_matrix()
    return R, rng.normal(size=3), scale


# --------------------------------------------------------------------------- super-Fibonacci


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_super_fibonacci_unit_canonical_quaternions(dtype):
    q = super_fibonacci_quaternions(300, dtype)
    assert q.shape == (300, 4) and q.dtype == dtype
    np.testing.assert_allclose(np.linalg.norm(np.asarray(q, np.float64), axis=1), 1.0,
                               atol=1e-6 if dtype == jnp.float32 else 1e-12)
    assert np.all(np.asarray(q)[:, 0] >= 0)


def test_super_fibonacci_covers_so3_uniformly_and_better_than_random():
    covers = []
    for n in (64, 256, 1024):
        q = np.asarray(super_fibonacci_quaternions(n, jnp.float64))
        cover = _covering_deg(q)
        covers.append(cover)
        # covering radius shrinks like n^(-1/3) (volume of SO(3)): bounded constant
        assert cover * n ** (1 / 3) < 240.0, (n, cover)
        iid = Rotation.random(n, random_state=1).as_quat(scalar_first=True)
        assert cover < (0.8 if n >= 256 else 1.0) * _covering_deg(iid), (n, cover)
        # no two samples are (nearly) the same rotation
        G = np.abs(q @ q.T)
        np.fill_diagonal(G, 0)
        assert np.degrees(2 * np.arccos(G.max())) > 0.3 * cover
        # first moment of a uniform SO(3) distribution is zero
        mean_R = Rotation.from_quat(q, scalar_first=True).as_matrix().mean(0)
        assert np.abs(mean_R).max() < 0.5 / np.sqrt(n)
    assert covers[0] > covers[1] > covers[2]


def test_super_fibonacci_bad_count():
    with pytest.raises(ValueError, match="n: need at least 1"):
        super_fibonacci_quaternions(0)


# --------------------------------------------------------------------------- Kabsch / Umeyama


@pytest.mark.parametrize("with_scale,scale", [(False, 1.0), (True, 0.37), (True, 2.5)])
def test_kabsch_umeyama_exact_on_noise_free_data(rng, with_scale, scale):
    R, t, _ = _random_sim3(rng)
    P = rng.normal(size=(50, 3))
    Q = scale * P @ R.T + t
    Re, te, se = kabsch_umeyama(P, Q, with_scale=with_scale)
    np.testing.assert_allclose(Re, R, atol=1e-10)
    np.testing.assert_allclose(te, t, atol=1e-10)
    np.testing.assert_allclose(se, scale, atol=1e-10)
    assert Re.dtype == jnp.float64


def test_kabsch_umeyama_weights_and_masks(rng):
    R, t, _ = _random_sim3(rng)
    P = rng.normal(size=(40, 3))
    Q = 1.7 * P @ R.T + t
    Q_bad = Q.copy()
    Q_bad[:10] += rng.normal(size=(10, 3)) * 5.0  # corrupted rows, masked out
    mask = np.arange(40) >= 10
    for w in (mask, mask.astype(np.float64) * 3.0):
        Re, te, se = kabsch_umeyama(P, Q_bad, w, with_scale=True)
        np.testing.assert_allclose(Re, R, atol=1e-10)
        np.testing.assert_allclose(te, t, atol=1e-9)
        np.testing.assert_allclose(se, 1.7, atol=1e-10)
    # integer weights == repeated rows, on noisy data
    Qn = Q + rng.normal(size=Q.shape) * 0.1
    k = rng.integers(1, 4, size=40)
    a = kabsch_umeyama(P, Qn, k.astype(np.float64), with_scale=True)
    b = kabsch_umeyama(np.repeat(P, k, 0), np.repeat(Qn, k, 0), with_scale=True)
    for x, y in zip(a, b):
        np.testing.assert_allclose(x, y, atol=1e-10)


def test_kabsch_matches_scipy_align_vectors_on_noisy_weighted_data(rng):
    R, t, _ = _random_sim3(rng)
    P = rng.normal(size=(60, 3))
    Q = P @ R.T + t + rng.normal(size=(60, 3)) * 0.2
    w = rng.uniform(0.1, 2.0, size=60)
    Re, te, _ = kabsch_umeyama(P, Q, w)
    wn = w / w.sum()
    mp, mq = wn @ P, wn @ Q
    ref, _ = Rotation.align_vectors(Q - mq, P - mp, weights=w)
    np.testing.assert_allclose(Re, ref.as_matrix(), atol=1e-9)
    np.testing.assert_allclose(te, mq - ref.as_matrix() @ mp, atol=1e-9)


def test_kabsch_returns_a_proper_rotation_for_mirrored_data(rng):
    P = rng.normal(size=(30, 3))
    Q = P * np.array([1.0, 1.0, -1.0])  # best orthogonal fit is a reflection
    Re, _, _ = kabsch_umeyama(P, Q)
    np.testing.assert_allclose(np.linalg.det(Re), 1.0, atol=1e-10)
    np.testing.assert_allclose(Re @ Re.T, np.eye(3), atol=1e-10)


def test_kabsch_degenerate_inputs_are_finite(rng):
    P = rng.normal(size=(10, 3))
    R, t, s = kabsch_umeyama(P, P + 1.0, np.zeros(10), with_scale=True)  # zero total weight
    np.testing.assert_allclose(R, np.eye(3))
    assert float(s) == 1.0 and np.all(np.isfinite(t))
    same = np.ones((10, 3))  # zero spread: scale undetermined -> 1
    _, _, s = kabsch_umeyama(same, same * 2.0, with_scale=True)
    assert float(s) == 1.0


def test_kabsch_jit_vmap_batch_and_float32(rng):
    P = rng.normal(size=(4, 25, 3))
    Rs = Rotation.random(4, random_state=2).as_matrix()
    Q = np.einsum("bij,bnj->bni", Rs, P) * 1.3 + rng.normal(size=(4, 1, 3))
    w = rng.uniform(0.5, 1.0, size=(4, 25))
    fn = lambda a, b, c: kabsch_umeyama(a, b, c, with_scale=True)  # noqa: E731
    loop = [fn(P[i], Q[i], w[i]) for i in range(4)]
    for out in (jax.jit(jax.vmap(fn))(P, Q, w), jax.jit(fn)(P, Q, w)):
        for k in range(3):
            np.testing.assert_allclose(out[k], np.stack([o[k] for o in loop]), atol=1e-10)
    np.testing.assert_allclose(loop[0][0], Rs[0], atol=1e-10)
    R32, t32, s32 = jax.jit(fn)(P[0].astype(np.float32), Q[0].astype(np.float32),
                                w[0].astype(np.float32))
    assert R32.dtype == t32.dtype == s32.dtype == jnp.float32
    np.testing.assert_allclose(R32, Rs[0], atol=1e-4)


def test_lookup_table_is_a_close_approximate_nearest_neighbour(rng):
    from scipy.spatial import cKDTree

    pts = rng.normal(size=(1024, 3))
    pts = (pts / np.linalg.norm(pts, axis=1, keepdims=True)).astype(np.float32)  # a surface
    q = (pts[:500] + rng.normal(size=(500, 3)) * 0.05).astype(np.float32)
    table = jax.jit(align._build_table, static_argnums=(1, 2))(jnp.asarray(pts), 32, 4)
    d2, idx = jax.jit(align._lookup)(table, jnp.asarray(q))
    exact, exact_idx = cKDTree(pts).query(q)
    np.testing.assert_allclose(d2, np.sum((pts[np.asarray(idx)] - q) ** 2, -1), rtol=1e-4)
    assert np.all(np.sqrt(np.asarray(d2)) >= exact - 1e-6)  # never better than exact
    assert np.mean(np.asarray(idx) == exact_idx) > 0.9
    assert np.max(np.sqrt(np.asarray(d2)) - exact) < 0.05  # a fraction of the sample spacing


def test_trim_weights_keep_the_requested_fraction(rng):
    d2 = rng.uniform(size=(3, 1000)) ** 2
    w = np.asarray(jax.jit(align._trim_weights)(jnp.asarray(d2), 0.8))
    np.testing.assert_array_equal(w.sum(1), [800, 800, 800])
    thr = np.sort(d2, 1)[:, 799]
    np.testing.assert_array_equal(w, (d2 <= thr[:, None]).astype(float))


# --------------------------------------------------------------------------- global_align


def _pair(rotation_deg, seed, scale=1.0, n=5000, shape="asymmetric", **kw):
    kw.setdefault("noise", 0.003)
    kw.setdefault("outliers", 0.05)
    return make_pair(shape, n, rotation_deg=rotation_deg, scale=scale, seed=seed,
                     transform="sim3" if scale != 1.0 else "se3", **kw)


@pytest.mark.parametrize("rotation_deg,seed", [(90.0, 0), (180.0, 1), (None, 2)])
def test_global_align_recovers_large_rotations_with_noise_and_outliers(rotation_deg, seed):
    if rotation_deg is None:  # a uniformly random rotation
        rotation_deg = Rotation.random(random_state=seed).as_matrix()
    target, source, T_gt = _pair(rotation_deg, seed)
    T, info = global_align(target, source)
    err = pose_error(np.asarray(T), T_gt)
    diag = float(np.linalg.norm(np.ptp(np.asarray(target.means), axis=0)))
    assert err["rot_deg"] < 3.0, err
    assert err["trans"] < 0.01 * diag, err
    # the type every init registrar returns (feature_align's: test_align_features)
    assert isinstance(T, np.ndarray) and T.shape == (4, 4) and T.dtype == np.float64
    assert not info["ambiguous"] and info["confidence"] > 0.2, info
    assert info["hypotheses"].shape == (8, 4, 4)
    np.testing.assert_allclose(np.asarray(T), info["hypotheses"][np.argmin(
        info["hypothesis_scores"])], rtol=1e-5, atol=1e-6)
    assert info["score"] == pytest.approx(float(np.min(info["hypothesis_scores"])))


@pytest.mark.parametrize("scale,rotation_deg,seed", [(0.8, 120.0, 3), (1.3, 30.0, 4)])
def test_global_align_sim3_recovers_scale(scale, rotation_deg, seed):
    target, source, T_gt = _pair(rotation_deg, seed, scale=scale)
    T, info = global_align(target, source, transform="sim3")
    err = pose_error(np.asarray(T), T_gt)
    assert err["rot_deg"] < 3.0 and err["scale_err"] < 0.02, err
    assert info["scale"] == pytest.approx(scale, rel=0.02)
    assert info["initial_scale"] == pytest.approx(scale, rel=0.05)
    # the SE(3) sweep cannot absorb the scale: its fit is clearly worse
    _, info_se3 = global_align(target, source)
    assert info_se3["rmse"] > 2.0 * info["rmse"]


def test_global_align_deterministic_and_shape_stable():
    target, source, T_gt = _pair(150.0, 5)
    T1, _ = global_align(target, source)
    n_programs = align._sweep._cache_size()
    T2, _ = global_align(target, source)
    np.testing.assert_array_equal(np.asarray(T1), np.asarray(T2))
    # other cloud sizes, arrays instead of Gaussians, another seed: same compiled program
    tm, sm = np.asarray(target.means)[:3000], np.asarray(source.means)[:4000]
    T3, _ = global_align(tm, sm, seed=7)
    assert align._sweep._cache_size() == n_programs
    assert pose_error(np.asarray(T3), T_gt)["rot_deg"] < 3.0
    assert not np.array_equal(np.asarray(T3), np.asarray(T1))


def test_global_align_far_from_origin():
    target, source, T_gt = _pair(100.0, 6)
    off = np.array([1500.0, -800.0, 300.0])
    tm = np.asarray(target.means, np.float64) + off
    T, _ = global_align(tm.astype(np.float32), np.asarray(source.means))
    T_off = T_gt.copy()
    T_off[:3, 3] += off
    err = pose_error(np.asarray(T, np.float64), T_off)
    assert err["rot_deg"] < 3.0 and err["trans"] < 0.02, err


def test_global_align_flags_a_rotationally_symmetric_object():
    target, source, _ = _pair(60.0, 7, shape="symmetric", outliers=0.0)
    _, info = global_align(target, source)
    assert info["ambiguous"] and info["confidence"] < 0.05, info
    assert info["rotation_gap_deg"] > 25.0


@pytest.mark.slow
def test_global_align_near_symmetric_object_resolved_by_a_small_bump():
    body = Ellipsoid((0, 0, 0), np.eye(3), (0.5, 0.35, 0.25))
    bump = Ellipsoid((0.25, 0.2, 0.15), np.eye(3), (0.08, 0.08, 0.08))
    shape = Shape("near_symmetric", (body, bump), lambda p, k: np.full((len(p), 3), 0.5))
    for seed, deg in enumerate([90.0, 180.0, 120.0, 170.0]):
        target, source, T_gt = _pair(deg, seed, shape=shape, n=20000)
        T, info = global_align(target, source)
        assert pose_error(np.asarray(T), T_gt)["rot_deg"] < 3.0, (seed, info)
        assert info["rotation_gap_deg"] > 150.0  # the 180-degree flip is the runner-up


@pytest.mark.slow
@pytest.mark.parametrize("transform", ["se3", "sim3"])
def test_global_align_gate_grid(transform):
    """The register gate's grid (3 seeds x {5, 30, 90, 120, 180} deg x scales), 20k points."""
    scales = (0.8, 1.0, 1.3) if transform == "sim3" else (1.0,)
    for seed in range(3):
        for deg in (5.0, 30.0, 90.0, 120.0, 180.0):
            for scale in scales:
                target, source, T_gt = _pair(deg, seed, scale=scale, n=20000, outliers=0.0)
                T, _ = global_align(target, source, transform=transform)
                err = pose_error(np.asarray(T), T_gt)
                assert err["rot_deg"] < 3.0 and err["scale_err"] < 0.02, (seed, deg, scale, err)


@pytest.mark.slow
def test_global_align_runs_on_float64_inputs():
    target, source, T_gt = _pair(45.0, 8)
    T, _ = global_align(np.asarray(target.means, np.float64), np.asarray(source.means, np.float64))
    assert T.dtype == np.float64
    assert pose_error(np.asarray(T), T_gt)["rot_deg"] < 3.0


@pytest.mark.parametrize("bad,match", [
    (np.zeros((0, 3), np.float32), "source_points: empty"),
    (np.zeros((10, 2), np.float32), r"source_points: expected \(N, 3\)"),
    (np.full((10, 3), np.nan, np.float32), "source_points: contains 30 non-finite"),
    (np.ones((10, 3), np.int32), "source_points: expected a floating dtype"),
    (np.eye(3, dtype=np.float32)[:2], "source_points: need at least 3 points"),
    (np.ones((10, 3), np.float32), "source_points: degenerate cloud"),
])
def test_global_align_bad_points(bad, match):
    good = np.random.default_rng(0).normal(size=(100, 3)).astype(np.float32)
    with pytest.raises(ValueError, match=match):
        global_align(good, bad)


@pytest.mark.parametrize("kw,match", [
    (dict(transform="affine"), "transform: expected one of"),
    (dict(n_rotations=0), "n_rotations: need at least 1"),
    (dict(n_samples=2048), "n_samples: need 3 <= n_samples <= refine_samples"),
    (dict(trim=0.0), r"trim: expected a fraction in \(0, 1\]"),
    (dict(trim=1.5), r"trim: expected a fraction in \(0, 1\]"),
    (dict(n_rotations=4, n_refine=8), "n_refine: need 1 <= n_refine <= n_rotations"),
])
def test_global_align_bad_options(kw, match):
    pts = np.random.default_rng(0).normal(size=(100, 3)).astype(np.float32)
    with pytest.raises(ValueError, match=match):
        global_align(pts, pts, **kw)


def test_global_align_rejects_a_non_gaussians_object():
    from splatreg.core.types import Gaussians

    pts = np.random.default_rng(0).normal(size=(100, 3)).astype(np.float32)
    bad = Gaussians(pts, np.zeros((100, 4), np.float32), np.ones((100, 3), np.float32),
                    np.zeros(100, np.float32))
    with pytest.raises(ValueError, match="target_points.quats: 100 zero-norm"):
        global_align(bad, pts)
