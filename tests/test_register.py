"""register / merge / Tracker / track: known-transform recovery, real scans, errors, buckets."""
import contextlib

import jax
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import splatreg
from splatreg import synthetic as syn
from splatreg.pipelines.register import Tracker, merge, register, track
from splatreg.core.types import Gaussians
from splatreg.residuals import ICP, SDF, Cauchy, Huber, Prior, Truncated

from conftest import BUNNY, bunny_scan, require_data

N = 4000


def _diag(g):
    m = np.asarray(g.means)
    return float(np.linalg.norm(m.max(0) - m.min(0)))


def _check(res, T_gt, target, rot=1.0, trans=0.005, scale=0.01):
    e = syn.pose_error(np.asarray(res.T), T_gt)
    assert e["rot_deg"] < rot, e
    assert e["trans"] < trans * _diag(target), e
    assert e["scale_err"] < scale, e
    return e


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("rot", [5.0, 30.0, 90.0])
@pytest.mark.parametrize("scale", [0.8, 1.0, 1.3])
def test_known_transform_grid_global_init(seed, rot, scale):
    target, source, T_gt = syn.make_pair("asymmetric", N, rotation_deg=rot, scale=scale,
                                         transform="sim3", noise=0.002, seed=seed)
    res = register(target, source, init="global", transform="sim3")
    _check(res, T_gt, target)
    assert abs(res.scale - scale) / scale < 0.01
    np.testing.assert_allclose(np.asarray(res.T)[3], [0, 0, 0, 1])


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("rot", [5.0, 30.0, 90.0])
@pytest.mark.parametrize("scale", [0.8, 1.0, 1.3])
def test_known_transform_grid_20k(seed, rot, scale):
    target, source, T_gt = syn.make_pair("asymmetric", 20000, rotation_deg=rot, scale=scale,
                                         transform="sim3", noise=0.002, seed=seed)
    _check(register(target, source, init="global", transform="sim3"), T_gt, target)


def test_se3_result_is_rigid_and_info_complete():
    target, source, T_gt = syn.make_pair("asymmetric", N, rotation_deg=10.0, seed=4)
    res = register(target, source)
    _check(res, T_gt, target)
    R = np.asarray(res.T)[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-5)
    assert res.scale == 1.0 and res.converged
    for key in ("cost", "cost_history", "n_iters", "rmse", "overlap", "timings", "residuals",
                "stop_reason", "quality", "covariance", "information", "overlap_estimate",
                "correspondence_distance", "start_cost", "worse_than_start"):
        assert key in res.info, key
    assert res.info["quality"] == "full" and len(res.info["residuals"]) == 1
    assert not res.info["worse_than_start"] and 0.9 < res.info["overlap_estimate"] <= 1
    assert res.info["start_cost"] > 10 * res.info["cost"]  # the start's cost, same scales
    assert res.info["rmse"] < 0.01 * _diag(target)


def test_large_offsets_and_units():
    target, source, T_gt = syn.make_pair("asymmetric", N, rotation_deg=10.0, seed=5)
    off = np.array([1e5, -2e5, 3e5])
    S = np.diag([1000.0, 1000.0, 1000.0, 1.0])
    S[:3, 3] = off

    def move(g):
        return splatreg.apply_transform(g, S)

    t64 = lambda g: g.replace(means=np.asarray(g.means, np.float64),  # noqa: E731
                              scales=np.asarray(g.scales, np.float64))
    res = register(move(t64(target)), move(t64(source)))
    T_big = S @ T_gt @ np.linalg.inv(S)
    e = syn.pose_error(np.asarray(res.T), T_big)
    # translation error measured on the cloud itself (not at the far-away origin)
    p = np.asarray(move(t64(source)).means)
    dev = np.abs(p @ (np.asarray(res.T) - T_big)[:3, :3].T + (np.asarray(res.T) - T_big)[:3, 3])
    assert e["rot_deg"] < 1.0 and dev.max() < 0.005 * 1000 * _diag(target), (e, dev.max())


@pytest.mark.slow  # own program; units are gated in test_conditioning, the kernel rescale in the next test
def test_fixed_robust_scale_is_in_world_units():
    # the same problem in metres and in millimetres, with the fixed kernel scale scaled along:
    # the shell's power-of-two normalisation must rescale the kernel, so the poses agree
    target, source, T_gt = syn.make_pair("asymmetric", 2000, rotation_deg=5.0, outliers=0.2,
                                         noise=0.002, seed=14)
    S = np.diag([1000.0, 1000.0, 1000.0, 1.0])
    s = 0.01 * _diag(target)
    a = register(target, source, residuals=[ICP(robust=Huber(s))])
    b = register(splatreg.apply_transform(target, S), splatreg.apply_transform(source, S),
                 residuals=[ICP(robust=Huber(1000.0 * s))])
    e = syn.pose_error(np.asarray(a.T), np.linalg.inv(S) @ np.asarray(b.T) @ S)
    assert e["rot_deg"] < 1e-3 and e["trans"] < 1e-5 * _diag(target), e
    _check(a, T_gt, target)  # the kernel acts: 20 % outliers pull plain ICP ~5 deg off


def test_rescaled_residuals_carry_robust_scales_into_the_normalised_frame():
    from splatreg.core import conditioning as cond
    from splatreg.residuals.rescale import rescale_residual

    norm = cond.Normalizer(np.zeros(3), np.zeros(3), 4.0)
    assert rescale_residual(ICP(robust=Cauchy(2.0)), norm).robust.scale == 0.5
    assert rescale_residual(ICP(robust=("huber", 2.0)), norm).robust.scale == 0.5
    sdf = rescale_residual(SDF(sigma=2.0, robust=Huber(1.0)), norm)
    assert (sdf.sigma, sdf.robust.scale) == (0.5, 0.25)
    assert rescale_residual(ICP(robust="huber"), norm).robust == "huber"  # adaptive
    prior = rescale_residual(Prior(robust=Huber(3.0)), norm)  # dimensionless rows
    assert prior.robust.scale == 3.0


def test_explicit_residuals_and_init_matrix():
    target, source, T_gt = syn.make_pair("asymmetric", N, rotation_deg=20.0, seed=6)
    # the default set's configuration, explicit (one compiled program with the default solves)
    res = register(target, source, residuals=[ICP(point_to_plane=True, robust=Truncated())],
                   init=np.eye(4))
    _check(res, T_gt, target)
    assert [r["type"] for r in res.info["residuals"]] == ["ICP"]
    pri = register(target, source, residuals=[ICP(), Prior(T0=T_gt, sigmas=1e-3)], max_iters=5)
    _check(pri, T_gt, target, rot=0.5)
    assert pri.info["n_iters"] <= 5


# Every scan pair of bun.conf within a nominal 45 deg turn, plus the ear / chin views that
# overlap them by half or more (at most 61 deg apart): overlaps 0.46-0.92 within 2 mm.
BUNNY_PAIRS = [("bun000", "bun045"), ("bun045", "bun090"), ("bun270", "bun315"),
               ("bun315", "bun000"), ("bun180", "ear_back"), ("bun090", "ear_back"),
               ("bun315", "chin"), ("bun000", "chin")]


def test_real_bunny_scans_with_the_defaults_land_within_1deg_2mm_or_are_flagged():
    """The default register on partial real scans, no distance passed: every pair above from
    three starts each lands within 1 deg / 2 mm or says converged=False; at most one start in
    20 is flagged, and none is wrong and unflagged."""
    require_data(BUNNY / "bun.conf")
    poses = _bunny_poses()
    outcome = []
    for k, (a, b) in enumerate(BUNNY_PAIRS):
        tgt, src = bunny_scan(a), bunny_scan(b)
        T_gt = np.linalg.inv(poses[a + ".ply"]) @ poses[b + ".ply"]
        for seed in range(3):
            res = register(tgt, src, init=syn.perturb_pose(T_gt, seed=10 * k + seed))
            e = syn.pose_error(np.asarray(res.T), T_gt)
            ok = e["rot_deg"] < 1.0 and e["trans"] < 0.002
            outcome.append((a, b, seed, round(e["rot_deg"], 3), ok, res.converged))
            assert 0.3 < res.info["overlap_estimate"] < 1.0, (a, b, res.info["overlap_estimate"])
    wrong = [o for o in outcome if not o[4] and o[5]]
    flagged = [o for o in outcome if not o[5]]
    assert not wrong and len(flagged) <= len(outcome) // 20, (wrong, flagged)


def test_bun045_bun090_with_the_defaults_from_15deg_1cm():
    require_data(BUNNY / "bun045.ply")
    poses = _bunny_poses()
    tgt, src = bunny_scan("bun045"), bunny_scan("bun090")
    T_gt = np.linalg.inv(poses["bun045.ply"]) @ poses["bun090.ply"]
    for axis in ([0.6, 0.8, 0.0], [0.0, 0.6, -0.8]):
        delta = np.eye(4)
        delta[:3, :3] = Rotation.from_rotvec(np.deg2rad(15.0) * np.array(axis)).as_matrix()
        delta[:3, 3] = [0.01, 0.0, 0.0]
        res = register(tgt, src, init=delta @ T_gt)
        e = syn.pose_error(np.asarray(res.T), T_gt)
        assert res.converged and e["rot_deg"] < 1.0 and e["trans"] < 0.002, e


def _bunny_poses():
    poses = {}
    for line in (BUNNY / "bun.conf").read_text().splitlines():
        parts = line.split()
        if parts[:1] != ["bmesh"]:
            continue
        t = np.array(parts[2:5], float)
        q = np.array(parts[5:9], float)
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat(q).as_matrix().T
        T[:3, 3] = t
        poses[parts[1]] = T
    return poses


@contextlib.contextmanager
def _counting_compiles():
    """Collects every XLA compile in the block: a backend compile, or a program served by the
    persistent compilation cache the test session enables (a recompile all the same)."""
    compiles = []

    def on_duration(event, duration, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles.append(event)

    def on_event(event, **kw):
        if event == "/jax/compilation_cache/cache_hits":
            compiles.append(event)

    jax.monitoring.register_event_duration_secs_listener(on_duration)
    jax.monitoring.register_event_listener(on_event)
    try:
        yield compiles
    finally:
        jax.monitoring.unregister_event_duration_listener(on_duration)
        jax.monitoring.unregister_event_listener(on_event)


def test_similar_sizes_share_one_compiled_solve():
    a_t, a_s, _ = syn.make_pair("asymmetric", 3900, rotation_deg=10.0, seed=7)
    b_t, b_s, _ = syn.make_pair("asymmetric", 4050, rotation_deg=10.0, seed=8)
    register(a_t, a_s)  # warm: compiles once for this bucket
    with _counting_compiles() as compiles:
        register(b_t, b_s)
    assert compiles == [], f"{len(compiles)} recompilations for a similar size"


def test_a_new_correspondence_cap_does_not_recompile():
    """``ICP.max_correspondence_distance`` is an array leaf: a feature-init voxel per call (or a
    user sweep over caps) reuses one compiled solve."""
    t, s, _ = syn.make_pair("asymmetric", 3000, rotation_deg=10.0, seed=9)
    first = register(t, s, residuals=[ICP(point_to_plane=True, max_correspondence_distance=0.05)])
    with _counting_compiles() as compiles:
        tight = register(t, s, residuals=[ICP(point_to_plane=True,
                                              max_correspondence_distance=0.004)])
    assert compiles == [], f"{len(compiles)} recompilations for a new cap"
    # and the new value is honoured (a tighter cap rejects more pairs)
    assert tight.info["residuals"][0]["n_valid"] < first.info["residuals"][0]["n_valid"]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(transform="affine"), "transform"),
        (dict(init="sideways"), "init"),
        (dict(init=np.eye(3)), "init"),
        (dict(quality="ultra"), "quality"),
        (dict(backend="pypose"), "builtin"),
        (dict(max_iters=-1), "max_iters"),
        (dict(refine="magic"), "refine"),
    ],
)
def test_bad_arguments_raise_value_error(kwargs, match):
    target, source, _ = syn.make_pair("asymmetric", 500, seed=9)
    with pytest.raises((ValueError, ImportError), match=match):
        register(target, source, **kwargs)


def test_gtsam_not_implemented_and_bad_inputs():
    target, source, _ = syn.make_pair("asymmetric", 500, seed=9)
    with pytest.raises(NotImplementedError, match="gtsam"):
        register(target, source, backend="gtsam")
    with pytest.raises(ValueError, match="target"):
        register(target.subset(np.zeros(0, int)), source)
    with pytest.raises(ValueError, match="source.means"):
        register(target, source.replace(means=np.full((len(source), 3), np.nan, np.float32)))


@pytest.mark.parametrize("backend", [  # both through one adapter: the second only in the slow run
    "optimistix", pytest.param("jaxopt", marks=pytest.mark.slow)])
def test_backends_match_builtin(backend):
    target, source, T_gt = syn.make_pair("asymmetric", N, rotation_deg=10.0, seed=10)
    res = [ICP(point_to_plane=True)]
    a = register(target, source, residuals=res)
    b = register(target, source, residuals=res, backend=backend)
    assert syn.pose_error(np.asarray(a.T), np.asarray(b.T))["rot_deg"] < 0.05


def test_merge_registers_fuses_and_dedupes():
    target, source, T_gt = syn.make_pair("asymmetric", N, rotation_deg=60.0, seed=11,
                                         resample=False, noise=0.0)
    fused = merge([target, source], transform="se3")
    raw = merge([target, source], transform="se3", dedupe=False)
    assert len(raw) == len(target) + len(source)
    # the doubled seam collapses: one survivor per occupied voxel of the (aligned) overlap
    assert 0.3 * len(raw) < len(fused) < 0.6 * len(raw)
    knn = merge([target, source], transform="se3", dedupe_method="knn")
    assert len(knn) < len(raw)
    with pytest.raises(ValueError, match="empty"):
        merge([])
    with pytest.raises(ValueError, match="ref"):
        merge([target, source], ref=5)


def test_tracker_warm_starts_and_resets(monkeypatch):
    from splatreg.search import index as si_mod
    from splatreg.residuals import target as target_mod

    calls = {"index": 0, "normals": 0}

    def counting(name, fn):
        def wrapped(*a, **kw):
            calls[name] += 1
            return fn(*a, **kw)
        return wrapped

    # the prepared target builds its index through either constructor (residuals.target)
    for ctor in ("build_index", "index_with_spacing"):
        monkeypatch.setattr(si_mod, ctor, counting("index", getattr(si_mod, ctor)))
    monkeypatch.setattr(target_mod, "anchor_normals",
                        counting("normals", target_mod.anchor_normals))
    target = syn.asymmetric_object(N, seed=12)
    tr = Tracker(target, [ICP(point_to_plane=True)], max_iters=20)
    assert tr.pose is None
    T = np.eye(4)
    for k in range(3):
        step = np.eye(4)
        step[:3, :3] = Rotation.from_rotvec([0.0, 0.0, np.deg2rad(3.0)]).as_matrix()
        step[:3, 3] = [0.01, 0.0, 0.0]
        T = step @ T
        src = syn.transform_gaussians(syn.asymmetric_object(N, seed=20 + k), np.linalg.inv(T))
        prev = tr.pose
        res = tr.track(src)
        assert syn.pose_error(np.asarray(res.T), T)["rot_deg"] < 0.5
        if k == 0:
            prepared = tr.prepared_target
        assert tr.prepared_target is prepared  # built once, handed to every frame's solve
    # the target's index and normals were built on the first frame only, and reusing them
    # changes nothing: the last frame equals a fresh register from the same start
    assert calls == {"index": 1, "normals": 1}, calls
    assert prepared.index is not None and (16, "centroid") in prepared.normals
    fresh = register(target, src, residuals=[ICP(point_to_plane=True)], init=prev, max_iters=20)
    assert calls == {"index": 2, "normals": 2}
    np.testing.assert_allclose(np.asarray(res.T), np.asarray(fresh.T), atol=1e-6)
    np.testing.assert_allclose(tr.pose, res.T)
    tr.reset()
    assert tr.pose is None


def test_track_fast_path():
    target, source, T_gt = syn.make_pair("asymmetric", N, rotation_deg=4.0, seed=13)
    res = track(target, source, np.eye(4), max_iters=10)
    _check(res, T_gt, target)
    with pytest.raises(ValueError, match="init"):
        track(target, source, None)


def test_string_init_prepares_the_target_ahead_without_changing_the_result(monkeypatch):
    """After a string init the solve's target preparation (k-NN lists, index, normals) runs in
    a thread during the init and is handed to the solve, and the pose is the one a solve
    preparing the target itself returns (bit for bit)."""
    from splatreg.pipelines import register as api
    from splatreg.residuals import target as base

    target, source, _ = syn.make_pair("asymmetric", N, rotation_deg=40.0, noise=0.001, seed=8)
    calls = []
    real = base.anchor_knn
    monkeypatch.setattr(base, "anchor_knn", lambda *a, **k: calls.append(1) or real(*a, **k))
    kw = dict(init="fast", residuals=[ICP(point_to_plane=True)])
    ahead = register(target, source, **kw)
    assert len(calls) == 1  # once, in the prefetch thread; the solve was handed its result
    monkeypatch.setattr(api._Prefetch, "_run", lambda self, *a: None)  # no prefetch
    itself = register(target, source, **kw)
    assert len(calls) == 2  # the solve prepared the target itself
    np.testing.assert_array_equal(ahead.T, itself.T)
    assert ahead.info["n_iters"] == itself.info["n_iters"]
    monkeypatch.undo()
    # a failing prefetch is dropped: the solve prepares (and reports) the target itself
    first = []
    real_ahead = api._TargetState.prepare

    def fails_once(self, *a, **k):
        if not first:
            first.append(1)
            raise RuntimeError("prefetch failure")
        return real_ahead(self, *a, **k)

    monkeypatch.setattr(api._TargetState, "prepare", fails_once)
    np.testing.assert_array_equal(register(target, source, **kw).T, itself.T)
    assert first == [1]


@pytest.mark.slow  # a schedule choice; recovery from feature seeds is gated in test_align_features
def test_feature_seeds_skip_the_coarse_stage_and_fallbacks_keep_it(monkeypatch):
    """After a feature seed (within a fraction of a keypoint voxel) the solve runs at full
    size from the start; a seed from a fallback (features unavailable -> "global") keeps the
    coarse stage of a cold start. Sources under 24k rows take the RANSAC seed unpolished."""
    from splatreg.init import features as af
    from splatreg.pipelines import register as api

    from splatreg.init import global_sweep as align

    target, source, T = syn.make_pair("asymmetric", 20000, rotation_deg=10.0, noise=0.001,
                                      seed=2)
    seen = {}
    real_fast = af.fast_init
    monkeypatch.setattr(af, "fast_init", lambda *a, **k: seen.update(k) or real_fast(*a, **k))
    res = register(target, source, init="fast")
    assert seen["polish_iters"] == 0
    assert "coarse_iters" not in res.info
    assert syn.pose_error(np.asarray(res.T), T)["rot_deg"] < 0.5

    def unavailable(*a, **k):
        raise af.FeaturesUnavailable("test: no descriptors")

    monkeypatch.setattr(af, "fast_init", unavailable)
    monkeypatch.setattr(align, "global_align", lambda *a, **k: (np.eye(4), {}))  # a rough seed
    fell_back = register(target, source, init="fast")
    assert fell_back.info["init_info"]["fallback"] == "global"
    assert fell_back.info["coarse_iters"] > 0
    assert not api._feature_seed({"init": "robust", "init_info": {"path": "identity"}})
