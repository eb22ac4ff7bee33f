"""splatreg.pipelines.object_pose: ADD / ADD-S / AUC against brute force, the object-pose gate on full and
40 % occluded views, symmetric and occluded-ambiguous cases, the tracker, and bad inputs.

Synthetic objects are scaled to ~20 cm (a YCB-sized object) so the YCB-Video AUC convention
(thresholds 0 to 10 cm, model units = metres) means what it means on real data.
"""

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from splatreg.core.types import Frame
from splatreg.pipelines.object_pose import (ObjectPose, ObjectPoseEstimator, add_auc, add_metric,
                                  adds_metric, estimate_object_pose, view_ambiguity)
from splatreg.synthetic import (add_noise, asymmetric_object, crop, pose_error, random_rotation,
                                symmetric_object, transform_gaussians)

SIZE = 0.2 / 1.7  # asymmetric_object spans ~1.7 units; YCB objects are ~0.2 m
N = 1000  # model and observation sizes share one register bucket with tests/test_bundle.py


def _scaled(g):
    return g.replace(means=g.means * SIZE, scales=g.scales * SIZE)


def _pose(seed, t=(0.0, 0.05, 0.6)):
    T = np.eye(4)
    T[:3, :3] = random_rotation(seed=seed)
    T[:3, 3] = t
    return T


def _observe(shape, T, seed, occlude=0.0, n=N, direction=None):
    """An independent noisy sampling of the object at pose ``T`` (n points after the crop)."""
    make = asymmetric_object if shape == "asym" else symmetric_object
    base = _scaled(make(int(round(n / (1.0 - occlude))), seed=seed))
    obs = transform_gaussians(add_noise(base, 0.0005, seed=seed), T)
    return crop(obs, occlude, seed=seed, direction=direction) if occlude else obs


def _icp():
    from splatreg.residuals import ICP

    return [ICP(point_to_plane=True, trim=0.4)]


@pytest.fixture(scope="module")
def model():
    return _scaled(asymmetric_object(N, seed=0))


# --------------------------------------------------------------------------- metrics


def test_add_matches_brute_force(model):
    p = np.asarray(model.means, np.float64)
    A, B = _pose(1), _pose(2, t=(0.1, 0.0, 0.5))
    moved = lambda T: p @ T[:3, :3].T + T[:3, 3]  # noqa: E731
    ref = np.mean(np.linalg.norm(moved(A) - moved(B), axis=1))
    assert add_metric(model, A, B) == pytest.approx(ref, rel=1e-6)
    assert add_metric(p, A, A) == 0.0
    D = A.copy()
    D[:3, 3] += [0.003, 0.004, 0.0]
    assert add_metric(model, D, A) == pytest.approx(0.005, rel=1e-5)


def test_adds_matches_kdtree_on_the_strided_points(model):
    p = np.asarray(model.means, np.float64)
    A, B = _pose(3), _pose(3) @ np.diag([1.0, 1.0, 1.0, 1.0])
    B[:3, :3] = Rotation.from_rotvec([0.0, 0.05, 0.0]).as_matrix() @ B[:3, :3]
    for max_pts in (4000, 300):
        q = p[:: int(np.ceil(len(p) / max_pts))]
        x, y = q @ A[:3, :3].T + A[:3, 3], q @ B[:3, :3].T + B[:3, 3]
        ref = cKDTree(y).query(x)[0].mean()
        got = adds_metric(model, A, B, max_pts=max_pts)
        assert got == pytest.approx(ref, rel=1e-6)
        assert got == adds_metric(model, A, B, max_pts=max_pts)  # deterministic
    assert adds_metric(model, A, B) <= add_metric(model, A, B)


def test_symmetric_object_small_adds_large_add():
    sym = _scaled(symmetric_object(2000, seed=0, colored=False))
    T_gt = _pose(4)
    turn = np.eye(4)
    turn[:3, :3] = Rotation.from_euler("z", 60, degrees=True).as_matrix()  # the bottle's axis
    T_pred = T_gt @ turn
    adds, add = adds_metric(sym, T_pred, T_gt), add_metric(sym, T_pred, T_gt)
    assert add > 0.02 and adds < 0.004 and add > 8 * adds, (add, adds)


def test_add_auc_values():
    assert add_auc([0.0, 0.0]) == pytest.approx(1.0)
    assert add_auc([0.2, np.inf]) == 0.0
    assert add_auc([0.05]) == pytest.approx(0.5, abs=2e-3)  # 1 - e / max for one pose
    assert add_auc([0.0, 0.05, np.inf]) == pytest.approx((1 + 0.5 + 0) / 3, abs=2e-3)
    assert add_auc([0.01], max_threshold=0.02, n_steps=3) == pytest.approx(0.75)
    for bad, msg in (([], "errors"), ([[0.1]], "errors"), ([np.nan], "NaN"), ([-1.0], ">= 0")):
        with pytest.raises(ValueError, match=msg):
            add_auc(bad)
    with pytest.raises(ValueError, match="max_threshold"):
        add_auc([0.1], max_threshold=0)
    with pytest.raises(ValueError, match="n_steps"):
        add_auc([0.1], n_steps=1)


# --------------------------------------------------------------------------- estimation


def _gate(model, init, cases, n=N):
    errs = []
    for seed, occlude in cases:
        T = _pose(100 + seed)
        obs = _observe("asym", T, seed=10 + seed, occlude=occlude, n=n)
        est = estimate_object_pose(model, obs, init=init, residuals=_icp())
        assert isinstance(est, ObjectPose) and est.T_SO.shape == (4, 4)
        errs.append(adds_metric(model, est.T_SO, T))
    return np.array(errs)


def test_object_pose_gate_full_and_occluded_reduced(model):
    errs = _gate(model, "global", [(0, 0.0), (1, 0.4)])
    assert add_auc(errs) >= 0.95, errs


@pytest.mark.slow
@pytest.mark.parametrize("init", ["fast", "global"])
def test_object_pose_gate_several_poses_full_and_occluded(init):
    model = _scaled(asymmetric_object(2000, seed=0))
    errs = _gate(model, init, [(k, occ) for k in range(4) for occ in (0.0, 0.4)], n=2000)
    assert add_auc(errs) >= 0.95, errs


@pytest.mark.slow
def test_default_init_fast_recovers_an_arbitrary_rotation():
    # the FPFH keypoints need ~2000 points on a 20 cm object (1000 leave RANSAC no consensus)
    model = _scaled(asymmetric_object(2000, seed=0))
    T = _pose(7)
    est = estimate_object_pose(model, _observe("asym", T, seed=21, n=2000), residuals=_icp())
    assert est.info.get("init") == "fast"
    e = pose_error(est.T_SO, T)
    assert e["rot_deg"] < 2.0 and e["trans"] < 0.003, e
    assert not est.ambiguous


def test_occluded_ambiguous_view_is_flagged_and_clear_views_are_not(model):
    T = _pose(5)
    near = T.copy()
    near[:3, :3] = Rotation.from_rotvec([0.02, -0.01, 0.0]).as_matrix() @ T[:3, :3]
    full = estimate_object_pose(model, _observe("asym", T, seed=31), init=near, residuals=_icp())
    # cut 85 % from the +x side of the object frame: only the arm (a capsule) remains visible
    arm_dir = -T[:3, :3] @ np.array([1.0, 0.0, 0.0])
    arm = _observe("asym", T, seed=32, occlude=0.85, direction=arm_dir)
    occl = estimate_object_pose(model, arm, init=near, residuals=_icp())
    assert not full.ambiguous and full.info["ambiguity"]["confidence"] > 0.3
    assert occl.ambiguous, occl.info["ambiguity"]
    # a body of revolution is ambiguous even in full view, yet ADD-S stays small. Where it
    # slides about its axis is noise-driven, so four draws: over 8 poses x 1 draw the default
    # (16-NN) normals gave 0.17-1.23 mm (mean 0.54), 30-NN normals 0.19-2.30 mm (mean 0.86)
    sym = _scaled(symmetric_object(N, seed=0, colored=False))
    adds = []
    for s in (3, 4, 5, 6):
        obs = transform_gaussians(add_noise(_scaled(symmetric_object(N, seed=s, colored=False)),
                                            0.0005, seed=s), T)
        est = estimate_object_pose(sym, obs, init=near, residuals=_icp())
        assert est.ambiguous
        adds.append(adds_metric(sym, est.T_SO, T))
    assert np.mean(adds) < 0.0015 and max(adds) < 0.003, adds  # the object is 0.2 m across


def test_view_ambiguity_reports_scores(model):
    T = _pose(6)
    info = view_ambiguity(model, _observe("asym", T, seed=41), T)
    assert info["estimate_is_best"] and not info["ambiguous"]
    assert info["runner_up_score"] > 1.25 * info["best_score"] > 0
    assert 0.0 < info["confidence"] <= 1.0


def test_estimator_cold_then_tracked_frames_and_frame_input(model):
    T0 = _pose(8)
    prior = T0.copy()  # a rough prior as the first-frame init (the blind inits are tested above)
    prior[:3, :3] = Rotation.from_rotvec([0.05, 0.0, -0.04]).as_matrix() @ T0[:3, :3]
    prior[:3, 3] += [0.004, -0.003, 0.0]
    est = ObjectPoseEstimator(model, init=prior, track_iters=8, residuals=_icp())
    assert est.pose is None
    first = est.estimate(_observe("asym", T0, seed=51))
    assert first.info["mode"] == "cold" and pose_error(first.T_SO, T0)["rot_deg"] < 2.0
    T = T0.copy()
    step = np.eye(4)  # small inter-frame motion (~1 deg, ~2 mm), warm-started
    step[:3, :3] = Rotation.from_rotvec([0.0, 0.015, 0.01]).as_matrix()
    step[:3, 3] = [0.0015, 0.0, -0.001]
    T = step @ T
    # the tracked frame arrives as a Frame carrying a point cloud
    out = est.estimate(Frame(point_cloud=_observe("asym", T, seed=60).means))
    assert out.info["mode"] == "track" and np.allclose(est.pose, out.T_SO)
    e = pose_error(out.T_SO, T)
    assert e["rot_deg"] < 1.0 and e["trans"] < 0.002, e
    est.reset()
    assert est.pose is None


def test_bad_inputs_raise_naming_the_problem(model):
    with pytest.raises(ValueError, match="model"):
        estimate_object_pose("not a splat", model)
    with pytest.raises(ValueError, match="point_cloud"):
        estimate_object_pose(model, Frame())
    with pytest.raises(ValueError, match="observation"):
        estimate_object_pose(model, np.zeros((5, 3)))
    with pytest.raises(ValueError, match="transform"):
        ObjectPoseEstimator(model, transform="affine")
    with pytest.raises(ValueError, match="track_iters"):
        ObjectPoseEstimator(model, track_iters=0)
    with pytest.raises(ValueError, match="T_pred"):
        add_metric(model, np.eye(3), np.eye(4))
    with pytest.raises(ValueError, match="max_pts"):
        adds_metric(model, np.eye(4), np.eye(4), max_pts=0)
    with pytest.raises(ValueError, match="model"):
        add_metric(jnp.zeros((4, 2)), np.eye(4), np.eye(4))
