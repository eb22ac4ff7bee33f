"""Feature registrars: the fast seed, the partial-overlap registrar, robust / learned paths."""
import logging
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from splatreg.init.features import (
    FeaturesUnavailable, fast_init, feature_align, learned_feature_align, robust_feature_align,
    voxel_downsample,
)
from splatreg.core.types import Frame
from splatreg.synthetic import make_pair, pose_error, random_rotation

N = 3000  # points per synthetic cloud (~675 keypoints: one compiled bucket for every test)


def _err(T, T_gt):
    return pose_error(np.asarray(T), T_gt)


def test_fast_gate_20_uniform_rotations():
    """The issue's gate: register(init="fast") (the FPFH + RANSAC seed, then the LM under the
    default residuals) recovers >= 19 of 20 uniformly drawn SO(3) rotations within 1 degree."""
    from splatreg.pipelines.register import register

    Rs = Rotation.random(20, random_state=11).as_matrix()
    errs = []
    for i, R in enumerate(Rs):
        tgt, src, T_gt = make_pair("asymmetric", N, rotation_deg=R, seed=i)
        res = register(tgt, src, init="fast")
        errs.append(_err(res.T, T_gt)["rot_deg"])
        assert res.info["init"] == "fast", res.info["init"]  # the seed came from the features
    errs = np.array(errs)
    assert np.sum(errs < 1.0) >= 19, errs


@pytest.mark.slow  # two fresh programs (a room's fast init and its LM); the logic is gated below
def test_fast_on_partial_rooms_is_never_wrong_and_unflagged():
    """init="fast" + the default LM on a room cropped to 40-60 % overlap, noise and 5 %
    outliers: within 2 deg and 1 % of the diagonal, or converged=False. The 120 deg case is a
    near 180 deg symmetry of the cropped room: its seed's runner-up is polished too, and the
    tie is flagged."""
    from splatreg.pipelines.register import register

    for seed, crop, rot in ((8, 0.6, 120.0), (4, 0.5, 170.0)):
        tgt, src, T_gt = make_pair("room", 8000, rotation_deg=rot, noise=0.002, outliers=0.05,
                                   crop=crop, seed=seed)
        p = np.asarray(tgt.means)
        diag = float(np.linalg.norm(p.max(0) - p.min(0)))
        res = register(tgt, src, init="fast")
        e = _err(res.T, T_gt)
        ok = e["rot_deg"] < 2.0 and e["trans"] < 0.01 * diag
        assert ok or not res.converged, (seed, e, res.info.get("second_opinion"))
        if "second_opinion" in res.info and res.info["second_opinion"]["ambiguous"]:
            assert res.info["ambiguous"] and not res.converged


def test_second_opinion_keeps_the_better_fit_and_flags_a_tie():
    from splatreg.pipelines.steps import opinion_score, runner_up, second_opinion

    good = {"overlap_estimate": 0.8, "trimmed_rmse": 0.01, "converged": True}
    bad = {"overlap_estimate": 0.4, "trimmed_rmse": 0.03, "converged": True}
    assert opinion_score(good) < opinion_score(bad) and opinion_score({}) == float("inf")
    T, info = second_opinion(("A", bad), ("B", good))
    assert T == "B" and info["converged"] and info["second_opinion"]["took"] == "runner_up"
    T, info = second_opinion(("A", good), ("B", dict(good, trimmed_rmse=0.0105)))
    assert T == "A" and info["ambiguous"] and not info["converged"]
    flip = np.diag([-1.0, -1.0, 1.0, 1.0])  # 180 deg about z
    extra = {"init_info": {"confidence": 0.1, "hypotheses": np.stack([np.eye(4), flip]),
                           "hypothesis_scores": np.array([1.0, 1.1])}}
    np.testing.assert_allclose(runner_up(np.eye(4), extra), flip)
    extra["init_info"]["confidence"] = 0.5  # a clear margin: no second solve
    assert runner_up(np.eye(4), extra) is None


@pytest.mark.parametrize("scale", [0.8, 1.3])
def test_fast_recovers_sim3_scale(scale):
    tgt, src, T_gt = make_pair("asymmetric", N, rotation_deg=random_rotation(5), scale=scale,
                               transform="sim3", seed=3)
    T, info = fast_init(tgt, src, transform="sim3")
    e = _err(T, T_gt)
    assert e["rot_deg"] < 1.0 and e["scale_err"] < 0.01
    assert abs(info["feature"]["scale_prior"] / scale - 1.0) < 0.05
    assert abs(info["scale"] / scale - 1.0) < 0.01


@pytest.fixture(scope="module")
def crops():
    out = {}
    for crop in (0.3, 0.5, 0.7):
        for seed in (0, 1):
            tgt, src, T_gt = make_pair("asymmetric", N, rotation_deg=random_rotation(seed + 40),
                                       crop=crop, seed=seed)
            T, info = feature_align(tgt, src, mode="features", seed=0)
            out[crop, seed] = (tgt, src, T_gt, T, info)
    return out


def test_features_partial_overlap_gate(crops):
    """Crop 30 / 50 / 70 % of the source: within 2 degrees, or flagged ambiguous; never wrong
    and unflagged."""
    wrong_unflagged, good = [], 0
    for key, (_, _, T_gt, T, info) in crops.items():
        e = _err(T, T_gt)["rot_deg"]
        good += e < 2.0
        if e >= 2.0 and not info["ambiguous"]:
            wrong_unflagged.append((key, e))
        assert 0.0 <= info["confidence"] <= 1.0
        assert {"n_keypoints", "n_correspondences", "inliers", "fitness"} <= set(info["feature"])
    assert not wrong_unflagged
    assert good >= 4  # the registrar does register, not just flag


def test_features_same_input_and_seed_is_bit_identical(crops):
    tgt, src, _, T, info = crops[0.5, 0]
    T2, info2 = feature_align(tgt, src, mode="features", seed=0)
    np.testing.assert_array_equal(T, T2)
    assert info["score"] == info2["score"] and info["ambiguous"] == info2["ambiguous"]


def test_symmetric_object_is_flagged_ambiguous():
    tgt, src, T_gt = make_pair("symmetric_plain", N, rotation_deg=random_rotation(7), seed=2)
    T, info = feature_align(tgt, src, mode="features", seed=0)
    assert isinstance(T, np.ndarray) and T.shape == (4, 4) and T.dtype == np.float64  # as global_align
    assert info["ambiguous"] is True
    assert info["confidence"] < 0.2
    assert "sweep" in info["path"]  # the geometric sweep joined to probe the other basins


def test_fast_raises_features_unavailable_on_a_tiny_cloud():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(10, 3)).astype(np.float32)
    with pytest.raises(FeaturesUnavailable, match="keypoints"):
        feature_align(pts, pts, mode="fast")
    assert issubclass(FeaturesUnavailable, RuntimeError)


@pytest.mark.parametrize("kwargs, match", [
    (dict(mode="slow"), "mode"),
    (dict(transform="affine"), "transform"),
    (dict(voxel=-1.0), "voxel"),
    (dict(sweep="sometimes"), "sweep"),
    (dict(ambiguity_ratio=0.5), "ambiguity_ratio"),
    (dict(n_keypoints=3), "n_keypoints"),
])
def test_bad_options_raise_value_error(kwargs, match):
    pts = np.random.default_rng(0).normal(size=(500, 3)).astype(np.float32)
    with pytest.raises(ValueError, match=match):
        feature_align(pts, pts, **kwargs)


def test_bad_points_raise_value_error():
    good = np.zeros((100, 3), np.float32)
    with pytest.raises(ValueError, match="target"):
        feature_align(np.full((100, 3), np.nan, np.float32), good)
    with pytest.raises(ValueError, match="source"):
        feature_align(good, np.zeros((100, 2), np.float32))
    with pytest.raises(ValueError, match="point_cloud"):
        feature_align(good, Frame())


def test_voxel_downsample_is_the_per_voxel_centroid():
    rng = np.random.default_rng(1)
    p = rng.uniform(-1, 1, size=(2000, 3))
    out = voxel_downsample(p, 0.25)
    keys = np.floor(p / 0.25).astype(int)
    uniq = {tuple(k) for k in keys}
    assert len(out) == len(uniq)
    k0 = keys[0]
    sel = np.all(keys == k0, axis=1)
    assert np.min(np.linalg.norm(out - p[sel].mean(0), axis=1)) < 1e-12


def test_robust_registers_and_diagnoses():
    pytest.importorskip("open3d")
    tgt, src, T_gt = make_pair("asymmetric", N, rotation_deg=random_rotation(9), crop=0.3,
                               seed=4)
    T, info = robust_feature_align(tgt, src)
    assert isinstance(T, np.ndarray) and T.shape == (4, 4) and T.dtype == np.float64
    assert _err(T, T_gt)["rot_deg"] < 2.0 or info["ambiguous"]
    assert info["path"].startswith("robust") and "open3d_fitness" in info["feature"]


@pytest.mark.parametrize("crop, seed, rotation", [
    (0.5, 6, lambda: Rotation.random(random_state=206).as_matrix()),
    (0.5, 5, lambda: random_rotation(45)),
    (0.7, 3, lambda: Rotation.random(random_state=203).as_matrix()),
])
def test_robust_partial_overlap_is_never_wrong_and_unflagged(crop, seed, rotation):
    """Issue 5: on these crops Open3D's RANSAC lands in a flipped basin (the Open3D-only robust
    path returned it 175-180 degrees off and unflagged). Tested against our own distinct RANSAC
    hypotheses, that pose now loses or is flagged; either way a distinct runner-up was read."""
    pytest.importorskip("open3d")
    tgt, src, T_gt = make_pair("asymmetric", N, rotation_deg=rotation(), crop=crop, seed=seed)
    T, info = robust_feature_align(tgt, src)
    e = _err(T, T_gt)["rot_deg"]
    assert e < 2.0 or info["ambiguous"], (e, info["score"], info["runner_up_score"])
    assert np.isfinite(info["runner_up_score"]) and info["n_candidates"] >= 8
    assert {"n_correspondences", "inliers", "open3d_correspondences"} <= set(info["feature"])


@pytest.mark.parametrize("transform, scale", [("se3", 1.0), ("sim3", 1.3)])
def test_robust_full_overlap_succeeds_unflagged(transform, scale):
    """The extra hypotheses must not flag clearly-correct cells."""
    pytest.importorskip("open3d")
    tgt, src, T_gt = make_pair("asymmetric", N, rotation_deg=random_rotation(21), scale=scale,
                               transform=transform, seed=8)
    T, info = robust_feature_align(tgt, src, transform=transform)
    e = _err(T, T_gt)
    assert e["rot_deg"] < 1.0 and e["scale_err"] < 0.01 and not info["ambiguous"], e
    assert info["path"] == "robust" and info["confidence"] > 0.3


def test_robust_single_hypothesis_brings_in_the_sweep():
    """With ``n_seeds=1`` only the Open3D pose is left: nothing to test it against, so the
    basin sweep joins under ``sweep="auto"`` (and not with ``sweep=False``)."""
    pytest.importorskip("open3d")
    tgt, src, T_gt = make_pair("asymmetric", N, rotation_deg=random_rotation(22), seed=9)
    T, info = robust_feature_align(tgt, src, n_seeds=1)
    assert info["path"] == "robust+sweep" and info["n_candidates"] > 1
    assert _err(T, T_gt)["rot_deg"] < 2.0 or info["ambiguous"]
    _, info = robust_feature_align(tgt, src, n_seeds=1, sweep=False)
    assert info["path"] == "robust" and info["n_candidates"] == 1


def test_robust_without_open3d_raises_import_error_naming_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "open3d", None)
    pts = np.zeros((100, 3), np.float32)
    with pytest.raises(ImportError, match=r"splatreg\[open3d\]"):
        robust_feature_align(pts, pts)


def test_learned_falls_back_to_robust_then_identity(monkeypatch, caplog):
    tgt, src, T_gt = make_pair("asymmetric", N, rotation_deg=random_rotation(12), seed=5)
    monkeypatch.setitem(sys.modules, "open3d", None)
    with caplog.at_level(logging.INFO, logger="splatreg"):
        T, info = learned_feature_align(tgt, src)
    assert info["path"] == "identity" and info["ambiguous"] and info["confidence"] == 0.0
    np.testing.assert_array_equal(T, np.eye(4))
    assert "GeoTransformer" in info["learned_note"] and "open3d" in info["learned_note"]
    assert any("falling back" in r.getMessage() for r in caplog.records)


def test_learned_uses_a_plugged_correspondence_model():
    tgt, src, T_gt = make_pair("asymmetric", N, rotation_deg=random_rotation(13), seed=6)
    calls = []

    def oracle(target_points, source_points):
        """A 'learned' model that happens to know the truth (in the normalised frames it sees,
        the true map is a rotation plus a shift, so nearest neighbours under it are matches)."""
        from scipy.spatial import cKDTree

        calls.append((target_points.shape, source_points.shape))
        R = T_gt[:3, :3]
        moved = (source_points - source_points.mean(0)) @ R.T + target_points.mean(0)
        d, j = cKDTree(target_points).query(moved)
        keep = np.flatnonzero(d < np.quantile(d, 0.5))
        return keep, j[keep], np.ones(keep.size)

    T, info = learned_feature_align(tgt, src, model=oracle)
    assert calls and info["path"].startswith("learned")
    assert _err(T, T_gt)["rot_deg"] < 1.0


def test_learned_rejects_malformed_model_output():
    tgt, src, _ = make_pair("asymmetric", N, rotation_deg=30.0, seed=7)
    with pytest.raises(ValueError, match="tgt_idx"):
        learned_feature_align(tgt, src, model=lambda t, s: (np.arange(5), np.arange(5) + 10**7,
                                                            np.ones(5)))
    with pytest.raises(ValueError, match="weights"):
        learned_feature_align(tgt, src, model=lambda t, s: (np.arange(5), np.arange(5),
                                                            -np.ones(5)))


@pytest.mark.slow
def test_fast_gate_through_register_lm():
    """The gate as the issue states it: register(init="fast") + the LM, 19 of 20 within 1 deg."""
    from splatreg.pipelines.register import register

    Rs = Rotation.random(20, random_state=11).as_matrix()
    ok = 0
    for i, R in enumerate(Rs):
        tgt, src, T_gt = make_pair("asymmetric", 20000, rotation_deg=R, seed=i)
        res = register(tgt, src, init="fast")
        ok += _err(res.T, T_gt)["rot_deg"] < 1.0
    assert ok >= 19


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_keypoint_radius_table_host_equals_device(dtype):
    """Concrete keypoints take the host k-d tree table, traced ones the device brute force:
    the same table, exact duplicates (tied distances) and padding rows included."""
    import jax.numpy as jnp

    from splatreg.init.keypoints import _radius_table, _radius_table_device

    rng = np.random.default_rng(7)
    b, n_valid = 512, 420
    pts = rng.uniform(-1, 1, (b, 3))
    pts[100:140] = pts[:40]  # exact duplicates: tied distances
    pts[200:205] = pts[0]  # one point five more times
    pts[n_valid:] = pts[3]
    pts = pts.astype(dtype)
    args = (jnp.asarray(pts), jnp.arange(b) < n_valid, jnp.asarray(0.9, dtype))
    host, dev = _radius_table(*args), _radius_table_device(*args)
    assert int(np.asarray(host[1]).sum(1).max()) == 100  # the cap is exercised
    for a, d in zip(host, dev):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(d))


@pytest.mark.parametrize("n_valid", [300, 512])
def test_keypoint_radius_table_matches_the_radius_search(n_valid):
    """The on-device FPFH neighbour table (nearest <= 100 within the radius, padding rows and
    columns masked) equals geometry.fpfh.radius_neighbours on the real keypoints."""
    import jax.numpy as jnp

    from splatreg.init.keypoints import _FPFH_MAX_NN, _radius_table
    from splatreg.geometry.fpfh import radius_neighbours

    rng = np.random.default_rng(n_valid)
    b, r = 512, 1.0
    pts = rng.uniform(-1, 1, (b, 3))
    pts[n_valid:] = pts[0]  # padding rows sit on a real keypoint and must stay invisible
    idx, mask = (np.asarray(a) for a in _radius_table(jnp.asarray(pts), jnp.arange(b) < n_valid,
                                                       jnp.asarray(r)))
    ref_idx, ref_mask = radius_neighbours(pts[:n_valid], r, max_nn=_FPFH_MAX_NN)
    assert idx.shape == (b, _FPFH_MAX_NN) and not mask[n_valid:].any()
    assert mask.sum(1).max() == _FPFH_MAX_NN  # dense enough that the cap is exercised
    for i in range(n_valid):
        assert list(idx[i][mask[i]]) == list(ref_idx[i][ref_mask[i]]), i
    assert np.all(idx[~mask] == np.broadcast_to(np.arange(b)[:, None], idx.shape)[~mask])
