"""localize_camera / coarse_localize_camera: recovery of a known camera on a synthetic room and
on a real trained splat, the coarse sweep's seed from an opposite-side prior, info contents,
and every documented error. Every localization in the default run shares one compiled program
(same splat size, SH degree, image size, capacity and iteration count)."""

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import SPLATS, require_data

import splatreg
from splatreg.render.cameras import look_at, orbit_pose, pinhole_intrinsics
from splatreg.core.types import Frame
from splatreg.render import render_gaussians
from splatreg.synthetic import asymmetric_object, pose_error, room_scene
from splatreg.synthetic.primitives import rotation_matrix

W, H, N, CAP = 32, 24, 2000, 32768
FAST = dict(iters=80, lr=0.02, capacity=CAP)  # reduced default-run budget


def _query(g, T_WC, fov=60.0, *, with_alpha=False):
    K = pinhole_intrinsics(W, H, fov)
    dt = jnp.asarray(g.means).dtype
    out = render_gaussians(g, jnp.asarray(T_WC, dt), jnp.asarray(K, dt), W, H, capacity=CAP)
    frame = Frame(rgb=np.asarray(out["rgb"]), K=K)
    return (frame, np.asarray(out["alpha"])) if with_alpha else frame


def _perturbed(T, d, seed):
    """``T`` moved by 5 deg about a random axis and 5 % of ``d`` in a random direction."""
    rng = np.random.default_rng(seed)
    ax, tv = rng.normal(size=3), rng.normal(size=3)
    P = np.eye(4)
    P[:3, :3] = rotation_matrix(ax / np.linalg.norm(ax), 5.0)
    P[:3, 3] = 0.05 * d * tv / np.linalg.norm(tv)
    return T @ P


def _median_error(g, T_true, seeds, **kw):
    frame = _query(g, T_true)
    d = np.linalg.norm(T_true[:3, 3] - np.asarray(g.means, np.float64).mean(0))
    errs, results = [], []
    for s in seeds:
        T0 = _perturbed(T_true, d, s)
        assert pose_error(T0, T_true)["rot_deg"] > 4.9
        res = splatreg.localize_camera(g, frame, T0, **kw)
        errs.append(pose_error(res.T, T_true))
        results.append(res)
    return float(np.median([e["rot_deg"] for e in errs])), errs, results, d


@pytest.fixture(scope="module")
def room():
    return room_scene(N, seed=0, sh_degree=3)


@pytest.fixture(scope="module")
def fruit():
    g = splatreg.load_ply(require_data(SPLATS["fruit"]))
    keep = np.sort(np.random.default_rng(0).choice(len(g), N, replace=False))
    return g.subset(keep)


def test_room_known_camera_recovered(room):
    T_true = look_at([0.3, -1.8, 1.5], [0.6, 1.2, 0.7])
    med, errs, results, d = _median_error(room, T_true, (0, 1, 2), **FAST)
    assert med < 0.5, errs
    assert np.median([e["trans"] for e in errs]) < 0.005 * d
    info = results[0].info
    assert info["mode"] == "camera_loc" and info["loss_history"].shape == (81,)
    assert info["loss"] <= info["loss_history"].min() + 1e-12
    assert info["loss"] < 0.01 * info["loss_history"][0]
    assert isinstance(results[0].T, np.ndarray) and results[0].T.shape == (4, 4)


def test_real_splat_known_camera_recovered(fruit):
    c = np.asarray(fruit.means, np.float64).mean(0)
    r = np.percentile(np.linalg.norm(np.asarray(fruit.means) - c, axis=1), 95)
    T_true = orbit_pose(c, 3.5 * r, np.deg2rad(70.0), np.deg2rad(20.0), (0, -1, 0))
    med, errs, _, _ = _median_error(fruit, T_true, (3, 4, 5), **FAST)
    assert med < 0.5, errs


@pytest.mark.slow
@pytest.mark.parametrize("name", ["fruit", "kacytran"])  # not the donut: rotation-symmetric,
def test_real_splats_documented_defaults(name):        # its orbit about the axis is unobservable
    g = splatreg.load_ply(require_data(SPLATS[name]))
    c = np.asarray(g.means, np.float64).mean(0)
    r = np.percentile(np.linalg.norm(np.asarray(g.means) - c, axis=1), 95)
    T_true = orbit_pose(c, 2.2 * r, np.deg2rad(40.0), np.deg2rad(25.0), (0, -1, 0))
    med, errs, _, _ = _median_error(g, T_true, range(5))
    assert med < 0.5, errs


def test_coarse_seed_from_opposite_side_then_refine_converges():
    g = asymmetric_object(N, seed=0, sh_degree=3)
    c = np.asarray(g.means, np.float64).mean(0)
    r = np.percentile(np.linalg.norm(np.asarray(g.means) - c, axis=1), 95)
    T_true = orbit_pose(c + [0.03, -0.02, 0.01], 2.75 * r, np.deg2rad(150.0), np.deg2rad(25.0))
    frame = _query(g, T_true)
    opposite = orbit_pose(c, 2.5 * r, np.deg2rad(330.0), np.deg2rad(-25.0))
    assert pose_error(opposite, T_true)["rot_deg"] > 90
    seed, score = splatreg.coarse_localize_camera(g, frame, return_score=True)
    assert pose_error(seed, T_true)["rot_deg"] < 12.0 and 0.5 < score <= 1.0
    res = splatreg.localize_camera(g, frame, "coarse", **dict(FAST, iters=120))  # same program
    assert pose_error(res.T, T_true)["rot_deg"] < 0.5
    assert res.info["coarse"]["score"] == pytest.approx(score)
    np.testing.assert_array_equal(res.info["init_T_WC"], seed)


def test_loss_is_the_documented_one_and_huber_resists_an_occluder(room):
    """info['loss'] at the returned pose equals the documented loss recomputed by hand: Huber
    (huber_k) or L2 per channel, over frame.mask and (mask_to_rendered) the rendered pixels;
    with Huber an occluder in the query does not stop the recovery (refold_every=7 here)."""
    T_true = look_at([0.3, -1.8, 1.5], [0.6, 1.2, 0.7])
    clean = _query(room, T_true)
    rgb = clean.rgb.copy()
    rgb[2:8, 3:11] = [1.0, 0.0, 1.0]  # an occluder the splat does not explain
    mask = np.ones((H, W))
    mask[:, 27:] = 0.0
    frame = Frame(rgb=rgb, K=clean.K, mask=mask)
    d = np.linalg.norm(T_true[:3, 3] - np.asarray(room.means, np.float64).mean(0))
    T0 = _perturbed(T_true, d, 7)
    res = splatreg.localize_camera(room, frame, T0, huber_k=0.05, refold_every=7, **FAST)
    assert pose_error(res.T, T_true)["rot_deg"] < 0.5
    res_l2 = splatreg.localize_camera(room, frame, T0, mask_to_rendered=False, iters=100,
                                      lr=0.02, capacity=CAP)
    assert res_l2.info["loss_history"].shape == (101,)
    for r, k, to_rendered in ((res, 0.05, True), (res_l2, None, False)):
        dt = jnp.asarray(room.means).dtype
        out = render_gaussians(room, jnp.asarray(r.T, dt), jnp.asarray(clean.K, dt), W, H,
                               capacity=CAP, near=1e-3 * r.info["depth"])
        e = np.asarray(out["rgb"], np.float64) - rgb
        a = np.abs(e)
        rho = (np.where(a <= k, 0.5 * e * e, k * (a - 0.5 * k)) if k else 0.5 * e * e).sum(-1)
        m = mask * (np.asarray(out["depth"]) > 0) if to_rendered else mask
        np.testing.assert_allclose(r.info["loss"], (m * rho).sum() / m.sum(), rtol=1e-4)


def test_documented_defaults():
    import inspect

    sig = inspect.signature(splatreg.localize_camera).parameters
    assert {k: sig[k].default for k in ("iters", "lr", "refold_every", "mask_to_rendered",
                                        "huber_k", "sh_degree", "coarse_kwargs")} == dict(
        iters=150, lr=0.01, refold_every=40, mask_to_rendered=True, huber_k=None,
        sh_degree=None, coarse_kwargs=None)
    sig = inspect.signature(splatreg.coarse_localize_camera).parameters
    assert {k: sig[k].default for k in ("candidates", "n_az", "n_el", "radius", "grid",
                                        "dilate", "return_score")} == dict(
        candidates=None, n_az=12, n_el=5, radius=None, grid=24, dilate=2, return_score=False)


@pytest.mark.slow
def test_opposite_side_prior_alone_stays_out_of_the_basin():
    g = asymmetric_object(N, seed=0, sh_degree=3)
    c = np.asarray(g.means, np.float64).mean(0)
    r = np.percentile(np.linalg.norm(np.asarray(g.means) - c, axis=1), 95)
    T_true = orbit_pose(c, 2.75 * r, np.deg2rad(150.0), np.deg2rad(25.0))
    opposite = orbit_pose(c, 2.5 * r, np.deg2rad(330.0), np.deg2rad(-25.0))
    res = splatreg.localize_camera(g, _query(g, T_true), opposite, **FAST)
    assert pose_error(res.T, T_true)["rot_deg"] > 20.0


def test_coarse_explicit_candidates_and_mask():
    g = asymmetric_object(N, seed=1, sh_degree=3)
    c = np.asarray(g.means, np.float64).mean(0)
    poses = [orbit_pose(c, 2.5, np.deg2rad(a), np.deg2rad(10.0)) for a in (0, 90, 180, 270)]
    frame, alpha = _query(g, poses[2], with_alpha=True)
    for fr in (frame, Frame(K=frame.K, mask=alpha > 0.5)):
        T, s = splatreg.coarse_localize_camera(g, fr, candidates=poses, return_score=True)
        np.testing.assert_array_equal(T, poses[2])
        assert s > 0.7
    assert splatreg.coarse_localize_camera(g, frame, candidates=poses[2]).shape == (4, 4)


def test_coarse_sweep_uses_n_az_n_el_radius():
    """Without local rounds the seed sits on the n_az x n_el look-at sphere of the given radius
    (the final re-centring only turns the camera)."""
    from splatreg.render.cameras import look_at_sphere

    g = asymmetric_object(N, seed=0, sh_degree=3)
    c = np.asarray(g.means, np.float64).mean(0)
    frame = _query(g, orbit_pose(c, 2.6, np.deg2rad(100.0), np.deg2rad(20.0)))
    T = splatreg.coarse_localize_camera(g, frame, n_az=8, n_el=3, radius=2.0, refine_rounds=0)
    centres = look_at_sphere(c, 2.0, 8, 3)[:, :3, 3]
    assert np.min(np.linalg.norm(centres - T[:3, 3], axis=1)) < 1e-9
    assert np.isclose(np.linalg.det(T[:3, :3]), 1.0)


@pytest.mark.parametrize("dilate", [0, 1])
def test_coarse_score_is_the_dilated_silhouette_iou(dilate):
    """The returned score equals an independent numpy IoU of the grid occupancies."""
    g = asymmetric_object(N, seed=3, sh_degree=3)
    c = np.asarray(g.means, np.float64).mean(0)
    T_q, T_c = (orbit_pose(c, 2.5, np.deg2rad(a), np.deg2rad(15.0)) for a in (40.0, 55.0))
    _, alpha = _query(g, T_q, with_alpha=True)
    K = pinhole_intrinsics(W, H)
    fr = Frame(K=K, mask=alpha > 0.5)
    _, score = splatreg.coarse_localize_camera(g, fr, candidates=[T_c], grid=16, dilate=dilate,
                                               return_score=True)
    gx, gy = 16, 12
    m = np.asarray(g.means, np.float64)
    m = m[1 / (1 + np.exp(-np.asarray(g.opacities, np.float64).reshape(-1))) >= 0.1]
    p = (m - T_c[:3, 3]) @ T_c[:3, :3]
    p = p[p[:, 2] > 0]
    cx = np.floor((K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2]) * gx / W).astype(int)
    cy = np.floor((K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]) * gy / H).astype(int)
    ok = (cx >= 0) & (cx < gx) & (cy >= 0) & (cy < gy)
    occ = np.zeros((gy, gx), bool)
    occ[cy[ok], cx[ok]] = True
    frac = np.zeros((gy, gx))
    for i in range(H):
        for j in range(W):
            frac[i * gy // H, j * gx // W] += (alpha[i, j] > 0.5) / ((H // gy) * (W // gx))
    query = frac >= 0.3

    def dil(a):
        out = a.copy()
        for dy in range(-dilate, dilate + 1):
            for dx in range(-dilate, dilate + 1):
                if dy * dy + dx * dx <= dilate * dilate:
                    sh = np.zeros_like(a)
                    sh[max(dy, 0):gy + min(dy, 0), max(dx, 0):gx + min(dx, 0)] = \
                        a[max(-dy, 0):gy + min(-dy, 0), max(-dx, 0):gx + min(-dx, 0)]
                    out |= sh
        return out

    A, B = dil(occ), dil(query)
    assert 0.2 < score < 1.0
    assert score == pytest.approx((A & B).sum() / (A | B).sum(), abs=1e-12)


# --------------------------------------------------------------------------- errors


def test_errors_name_the_problem():
    g = asymmetric_object(200, seed=2)
    T = look_at([0, -3.0, 0.5], [0, 0, 0])
    frame = Frame(rgb=np.zeros((H, W, 3)), K=pinhole_intrinsics(W, H))
    loc, coarse = splatreg.localize_camera, splatreg.coarse_localize_camera
    with pytest.raises(ValueError, match="splat.colors"):
        loc(g.replace(colors=None), frame, T)
    with pytest.raises(ValueError, match="frame.rgb"):
        loc(g, Frame(K=frame.K), T)
    with pytest.raises(ValueError, match="frame.K"):
        loc(g, Frame(rgb=frame.rgb), T)
    with pytest.raises(ValueError, match="frame.mask"):
        loc(g, Frame(rgb=frame.rgb, K=frame.K, mask=np.ones((3, 3))), T)
    with pytest.raises(ValueError, match="expected a Frame|splatreg Frame"):
        loc(g, frame.rgb, T)
    with pytest.raises(ValueError, match="init_T_WC"):
        loc(g, frame, "global")
    with pytest.raises(ValueError, match="init_T_WC"):
        loc(g, frame, np.diag([1.0, 1.0, -1.0, 1.0]))
    for kw, match in (({"iters": -1}, "iters"), ({"lr": 0.0}, "lr"),
                      ({"refold_every": 0}, "refold_every"), ({"huber_k": -1.0}, "huber_k"),
                      ({"grad_mode": "fd"}, "grad_mode"), ({"sh_degree": 2}, "sh_degree"),
                      ({"coarse_kwargs": {"n_az": 4}}, "coarse_kwargs")):
        with pytest.raises(ValueError, match=match):
            loc(g, frame, T, **kw)
    with pytest.raises(ValueError, match="silhouette"):
        coarse(g, frame)  # an all-black image has no foreground
    blob = np.zeros((H, W, 3))
    blob[8:16, 10:20] = 0.8
    with pytest.raises(ValueError, match="candidates"):
        coarse(g, Frame(rgb=blob, K=frame.K), candidates=np.eye(3))
    with pytest.raises(ValueError, match="n_az"):
        coarse(g, frame, n_az=0)
