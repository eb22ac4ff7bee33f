"""A torch user's script, written as the API reference's examples read.

Splats are built from torch tensors (``Gaussians(means=torch_tensor, ...)``), every documented
function is called at its module path and on the flat surface, and the results are used with
torch operators (``res.T[:3, :3] @ R``). Each test also checks the values against the JAX path
or an independent torch computation. One small pair (300 Gaussians, se3, 30 LM iterations)
is shared so the compiled solve programs are too.
"""
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import splatreg  # noqa: E402
from splatreg import synthetic  # noqa: E402
from splatreg.core.types import Gaussians  # noqa: E402

N = 300
ITERS = 30


def _rot_z(deg: float) -> torch.Tensor:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _pose(R: torch.Tensor, t) -> torch.Tensor:
    T = torch.eye(4)
    T[:3, :3] = R
    T[:3, 3] = torch.as_tensor(t, dtype=torch.float32)
    return T


def _torch_splat(seed: int) -> Gaussians:
    """A splat built the way a torch user builds one: from torch tensors."""
    g = synthetic.asymmetric_object(N, seed=seed)
    t = {f: torch.tensor(np.asarray(getattr(g, f))) for f in ("means", "quats", "scales",
                                                            "opacities", "colors")}
    return Gaussians(means=t["means"], quats=t["quats"], scales=t["scales"],
                     opacities=t["opacities"], colors=t["colors"])


def _moved(g: Gaussians, T: torch.Tensor) -> Gaussians:
    """``g`` with its means moved by ``T`` (plain torch arithmetic; quats and scales kept)."""
    return Gaussians(means=g.means @ T[:3, :3].T + T[:3, 3], quats=g.quats, scales=g.scales,
                     opacities=g.opacities, colors=g.colors)


@pytest.fixture(scope="module")
def pair():
    """``(target, source, T_gt)``: ``T_gt`` takes source points into the target frame."""
    target = _torch_splat(1)
    T_gt = _pose(_rot_z(6.0), [0.03, -0.02, 0.01])
    source = _moved(_torch_splat(1), torch.linalg.inv(T_gt))  # the same sampling, moved
    return target, source, T_gt


def _assert_pose_close(T, T_gt, rot_deg=1.5, trans=0.02):
    assert isinstance(T, torch.Tensor) and T.shape == (4, 4)
    dR = T[:3, :3] @ T_gt[:3, :3].T
    angle = torch.rad2deg(torch.arccos(torch.clamp((torch.trace(dR) - 1) / 2, -1.0, 1.0)))
    assert float(angle) < rot_deg
    assert float(torch.linalg.norm(T[:3, 3] - T_gt[:3, 3])) < trans


def _array_leaves(x):
    if isinstance(x, dict):
        return [a for v in x.values() for a in _array_leaves(v)]
    if isinstance(x, (list, tuple)):
        return [a for v in x for a in _array_leaves(v)]
    return [x] if isinstance(x, np.ndarray) or type(x).__module__.startswith("jax") else []


# --------------------------------------------------------------------------- I/O


def test_save_and_load_a_splat_built_from_tensors(tmp_path, pair):
    from splatreg.io import load_ply, save_ply

    target, _, _ = pair
    path = tmp_path / "scene.ply"
    save_ply(target, path)  # a Gaussians whose fields are torch tensors
    g = load_ply(path, device="cpu", dtype=torch.float32)
    assert isinstance(g.means, torch.Tensor) and g.means.dtype == torch.float32
    assert g.log_scales and isinstance(g.colors, torch.Tensor)
    torch.testing.assert_close(g.means, target.means)
    torch.testing.assert_close(torch.exp(g.scales), target.scales, rtol=1e-5, atol=1e-7)
    flat = splatreg.load_ply(path, dtype=torch.float64)  # the flat name is the same function
    assert splatreg.load_ply is load_ply and flat.means.dtype == torch.float64
    torch.testing.assert_close(flat.means, target.means.double())


def test_from_and_to_gsplat_with_tensors(pair):
    from splatreg.io import from_gsplat, to_gsplat

    target, _, _ = pair
    g = from_gsplat(target.means, target.quats, target.scales, target.opacities[:, None])
    assert isinstance(g.opacities, torch.Tensor) and g.opacities.shape == (N,)
    kw = to_gsplat(g)
    assert all(isinstance(v, torch.Tensor) for v in kw.values())
    torch.testing.assert_close(kw["scales"], target.scales)


# --------------------------------------------------------------------------- registration


def test_register_returns_torch_and_recovers_the_pose(pair):
    from splatreg.pipelines.register import register

    target, source, T_gt = pair
    res = register(target, source, max_iters=ITERS)
    assert res.T.dtype == torch.float32
    _assert_pose_close(res.T, T_gt)
    # the user's next line: compose with their own torch rotation
    err = res.T[:3, :3] @ T_gt[:3, :3].T
    torch.testing.assert_close(err, torch.eye(3), atol=0.03, rtol=0)
    moved = source.means @ res.T[:3, :3].T + res.T[:3, 3]
    assert float((moved - target.means).norm(dim=1).median()) < 0.05
    assert res.converged is True and "degenerate" not in res.info
    assert _array_leaves(res.info) == []  # every array entry of info is a torch tensor
    assert isinstance(res.info["cost_history"], torch.Tensor)
    assert splatreg.register is register


def test_merge_and_save_the_fused_splat(tmp_path, pair):
    from splatreg.pipelines.register import merge
    from splatreg.io import load_ply, save_ply
    from splatreg.core.torch_compat import to_jax

    target, source, _ = pair
    fused = merge([target, source], transform="se3", init=None, max_iters=ITERS)
    assert isinstance(fused.means, torch.Tensor) and fused.means.dtype == torch.float32
    assert len(fused) < 2 * N  # the overlap was deduped
    ref = merge([to_jax(target), to_jax(source)], transform="se3", init=None, max_iters=ITERS)
    np.testing.assert_allclose(fused.means.numpy(), np.asarray(ref.means), atol=1e-6)
    out = tmp_path / "fused.ply"
    save_ply(fused, out)
    torch.testing.assert_close(load_ply(out, dtype=torch.float32).means, fused.means)


def test_tracker_with_torch_frames(pair):
    from splatreg.pipelines.register import Tracker
    from splatreg.residuals import ICP

    target, source, T_gt = pair
    tracker = Tracker(target, [ICP(weight=1.0)], max_iters=ITERS)
    res = tracker.track(source)
    _assert_pose_close(res.T, T_gt)
    assert isinstance(tracker.pose, torch.Tensor)  # the kept pose, in the caller's framework
    torch.testing.assert_close(tracker.pose, res.T)
    res2 = tracker.track(source)  # warm-started from the first pose
    _assert_pose_close(res2.T, T_gt)
    assert isinstance(res2.info["cost_history"], torch.Tensor)
    assert (tracker.pose[:3, :3] @ torch.eye(3, dtype=tracker.pose.dtype)).shape == (3, 3)


# --------------------------------------------------------------------------- object pose


def test_estimate_object_pose_and_the_metrics(pair):
    from splatreg.pipelines.object_pose import add_auc, add_metric, adds_metric, estimate_object_pose

    observation, model, T_gt = pair  # the model (object frame) seen in the scene
    op = estimate_object_pose(model, observation, init=torch.eye(4), max_iters=ITERS,
                              check_ambiguity=False)
    assert isinstance(op.T_SO, torch.Tensor) and op.T is op.T_SO
    _assert_pose_close(op.T, T_gt)
    R_torch = T_gt[:3, :3]
    torch.testing.assert_close(op.T[:3, :3] @ R_torch.T, torch.eye(3), atol=0.03, rtol=0)
    add = add_metric(model, op.T, T_gt)
    pts = model.means
    want = ((pts @ op.T[:3, :3].T + op.T[:3, 3]) - (pts @ T_gt[:3, :3].T + T_gt[:3, 3]))
    assert isinstance(add, float) and add == pytest.approx(float(want.norm(dim=1).mean()),
                                                          rel=1e-4)
    assert 0.0 <= adds_metric(model, op.T, T_gt) <= add + 1e-6
    auc = add_auc(torch.tensor([add, 0.2, float("inf")]))
    assert auc == pytest.approx(add_auc(np.array([add, 0.2, np.inf])))


@pytest.mark.slow  # the cold frame's ambiguity check and the tracked frame compile their own
def test_object_pose_estimator_tracks_torch_observations(pair):
    from splatreg.pipelines.object_pose import ObjectPoseEstimator

    observation, model, T_gt = pair
    est = ObjectPoseEstimator(model, init=torch.eye(4))
    first = est.estimate(observation)
    _assert_pose_close(first.T_SO, T_gt)
    assert isinstance(est.pose, torch.Tensor)  # the warm start is the returned pose
    second = est.estimate(observation)
    assert second.info["mode"] == "track"
    _assert_pose_close(second.T_SO, T_gt)


# --------------------------------------------------------------------------- bundle


def test_bundle_register_returns_torch_poses(pair):
    from splatreg.pipelines.bundle import BundleResult, bundle_register

    target, source, T_gt = pair
    poses, info = bundle_register([target, source], init=None, return_info=True,
                                  register_kwargs=dict(max_iters=ITERS))
    assert isinstance(poses, list) and all(isinstance(p, torch.Tensor) for p in poses)
    torch.testing.assert_close(poses[0], torch.eye(4))
    _assert_pose_close(poses[1], T_gt)  # splat 1 into the reference frame
    assert isinstance(info, BundleResult) and isinstance(info.poses, torch.Tensor)
    assert all(isinstance(v, torch.Tensor) for v in info.rel.values())
    torch.testing.assert_close(info.poses[1], poses[1])


# --------------------------------------------------------------------------- spatial index


def test_spatial_index_queries_match_torch_brute_force(pair):
    from splatreg.search.index import SpatialIndex, build_index

    target, source, _ = pair
    pts, q = target.means, source.means[:40]
    index = SpatialIndex(pts)
    idx, dist = index.knn(q, 5)
    want_d, want_i = torch.cdist(q, pts).topk(5, largest=False)
    assert isinstance(idx, torch.Tensor) and isinstance(dist, torch.Tensor)
    torch.testing.assert_close(dist, want_d, atol=1e-5, rtol=1e-5)
    assert torch.equal(idx.long().sort(1).values, want_i.sort(1).values)
    r = 0.1
    qi, ai = index.radius(q, r)
    got = set(zip(qi.tolist(), ai.tolist()))
    assert got == set(map(tuple, (torch.cdist(q, pts) <= r).nonzero().tolist()))
    lo, hi = torch.tensor([-0.2, -0.2, -0.2]), torch.tensor([0.3, 0.3, 0.3])
    box = index.region(lo, hi)
    assert box.tolist() == ((pts >= lo) & (pts <= hi)).all(1).nonzero().flatten().tolist()
    from_splat = build_index(target)  # built from a torch-backed Gaussians
    i2, d2 = from_splat.knn(q, 5)
    assert isinstance(d2, torch.Tensor)
    torch.testing.assert_close(d2, dist)


# --------------------------------------------------------------------------- SDF field


def test_gaussian_sdf_with_tensors_matches_the_jax_path(pair):
    import jax.numpy as jnp

    from splatreg.geometry.gaussian_sdf import gaussian_sdf, gaussian_sdf_grad
    from splatreg.core.torch_compat import to_jax

    target, source, _ = pair
    q = source.means[:64]
    sdf, grad = gaussian_sdf(target, q, sigma=0.05)
    assert isinstance(sdf, torch.Tensor) and sdf.shape == (64,) and grad.shape == (64, 3)
    ref, _ = gaussian_sdf(to_jax(target), jnp.asarray(q.numpy()), sigma=0.05)
    np.testing.assert_allclose(sdf.numpy(), np.asarray(ref), rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(grad.norm(dim=1), torch.ones(64), atol=1e-4, rtol=0)
    d2, g2 = gaussian_sdf_grad(target, q, sigma=0.05)
    assert isinstance(g2, torch.Tensor)
    torch.testing.assert_close(d2, sdf, atol=1e-5, rtol=1e-5)


# --------------------------------------------------------------------------- CLI


def test_cli_align_on_plys_written_from_torch(tmp_path, capsys, pair):
    import json

    from splatreg.cli import main
    from splatreg.io import load_ply, save_ply

    target, source, T_gt = pair
    save_ply(target, tmp_path / "target.ply")
    save_ply(source, tmp_path / "source.ply")
    out = tmp_path / "aligned.ply"
    rc = main(["align", str(tmp_path / "target.ply"), str(tmp_path / "source.ply"), "-o",
               str(out), "--init", "identity", "--max-iters", str(ITERS), "--json"])
    stdout, stderr = capsys.readouterr()
    assert rc == 0, stderr
    T = torch.tensor(json.loads(stdout)["T"], dtype=torch.float32)
    _assert_pose_close(T, T_gt)
    aligned = load_ply(out, dtype=torch.float32)
    torch.testing.assert_close(aligned.means, source.means @ T[:3, :3].T + T[:3, 3],
                               atol=1e-5, rtol=1e-5)
