"""Procedural splats with known ground truth: determinism, geometry, pairs, degradations."""
import jax
import numpy as np
import pytest
from scipy.spatial import cKDTree

from splatreg import synthetic as S
from splatreg.core import lie
from splatreg.core.types import Gaussians, validate_gaussians


def arrays(g):
    return [np.asarray(a) for a in (g.means, g.quats, g.scales, g.opacities, g.colors)]


def same(a, b):
    return all(np.array_equal(x, y) for x, y in zip(arrays(a), arrays(b)))


def world_to_target(T, pts):
    return np.asarray(pts, np.float64) @ T[:3, :3].T + T[:3, 3]


def spacing(g, name):
    return np.sqrt(S.get_shape(name).area / len(g))


# --------------------------------------------------------------------------- determinism


@pytest.mark.parametrize("make,name", [
    (lambda **k: S.asymmetric_object(3000, **k), "asymmetric"),
    (lambda **k: S.symmetric_object(3000, **k), "symmetric"),
    (lambda **k: S.room_scene(4000, **k), "room"),
])
def test_seeded_objects_are_deterministic(make, name):
    a, b, c = make(seed=5), make(seed=5), make(seed=6)
    assert same(a, b)
    assert not np.array_equal(np.asarray(a.means), np.asarray(c.means))
    validate_gaussians(a)
    assert np.abs(S.get_shape(name).sdf(np.asarray(a.means))).max() < 1e-5


def test_make_pair_deterministic_and_seed_sensitive():
    kw = dict(n_target=2000, noise=0.01, outliers=0.1, crop=0.2)
    t1, s1, T1 = S.make_pair(seed=3, **kw)
    t2, s2, T2 = S.make_pair(seed=3, **kw)
    t3, s3, T3 = S.make_pair(seed=4, **kw)
    assert same(t1, t2) and same(s1, s2) and np.array_equal(T1, T2)
    assert not np.allclose(T1, T3)
    assert not np.array_equal(np.asarray(t1.means), np.asarray(t3.means))


def test_jax_key_and_generator_seeds():
    k = jax.random.key(7)
    assert np.array_equal(S.random_rotation(k), S.random_rotation(jax.random.key(7)))
    assert not np.allclose(S.random_rotation(k), S.random_rotation(jax.random.key(8)))
    assert np.array_equal(S.random_rotation(jax.random.PRNGKey(7)), S.random_rotation(k))
    g1 = S.asymmetric_object(500, seed=np.random.default_rng(1))
    g2 = S.asymmetric_object(500, seed=np.random.default_rng(1))
    assert same(g1, g2)


# --------------------------------------------------------------------------- surfaces


@pytest.mark.parametrize("name", S.SHAPE_NAMES)
def test_samples_on_surface_with_outward_normals(name):
    shape = S.get_shape(name)
    smp = S.sample_surface(name, 3000, seed=1)
    assert smp.points.shape == smp.normals.shape == smp.colors.shape == (3000, 3)
    assert np.abs(shape.sdf(smp.points)).max() < 1e-9
    np.testing.assert_allclose(np.linalg.norm(smp.normals, axis=1), 1.0, atol=1e-12)
    eps = 1e-4 * np.sqrt(shape.area)
    out = shape.sdf(smp.points + eps * smp.normals)
    inside = shape.sdf(smp.points - eps * smp.normals)
    assert np.mean(np.abs(out - eps) < 0.05 * eps) > 0.97  # sdf grows at unit rate along n
    assert np.mean(inside < 0) > 0.97
    assert smp.colors.min() >= 0 and smp.colors.max() <= 1


def test_union_area_and_uniform_density_against_analytic():
    # two unit spheres 1 apart: each loses a cap of height 1/2 (area pi) -> union area 6 pi
    balls = S.Shape("balls", (S.Ellipsoid((0, 0, 0)), S.Ellipsoid((1.0, 0, 0))),
                    lambda p, part: np.full((len(p), 3), 0.5))
    assert balls.area == pytest.approx(6 * np.pi, rel=0.015)
    smp = balls.sample(20000, seed=0)
    assert np.mean(smp.part == 0) == pytest.approx(0.5, abs=0.015)
    # no point of one sphere lies inside the other
    assert np.all(np.linalg.norm(smp.points - [1.0, 0, 0], axis=1)[smp.part == 0] >= 1 - 1e-12)
    # area-uniform on an ellipsoid: the fraction with |z| < c/2 matches the quadrature area
    ell = S.Ellipsoid(radii=(1.0, 2.0, 3.0))
    assert ell.area == pytest.approx(48.88214630, rel=1e-6)  # known surface area
    p, _ = ell.sample(40000, np.random.default_rng(0))
    band = S.Shape("e", (ell,), lambda p, q: p).sample(40000, 2)
    assert np.mean(np.abs(band.points[:, 2]) < 1.5) == pytest.approx(
        np.mean(np.abs(p[:, 2]) < 1.5), abs=0.01)
    # ... and matches an independent fine-grid numerical integral of the band's area
    z = np.linspace(-1.5, 1.5, 1201)
    u = np.linspace(0, 2 * np.pi, 361)
    Z, U = np.meshgrid(z, u, indexing="ij")
    k = np.sqrt(1 - (Z / 3) ** 2)
    X, Y = k * np.cos(U), 2 * k * np.sin(U)
    pts = np.stack([X, Y, Z], -1)
    dz = np.gradient(pts, z, axis=0)
    du = np.gradient(pts, u, axis=1)
    band_area = np.trapezoid(np.trapezoid(np.linalg.norm(np.cross(dz, du), axis=-1), u, axis=1), z)
    assert np.mean(np.abs(p[:, 2]) < 1.5) == pytest.approx(band_area / ell.area, abs=0.01)


def test_splat_conventions_disc_gaussians():
    smp = S.sample_surface("asymmetric", 2000, seed=0)
    g = S.splat_from_surface(smp, seed=0)
    assert g.means.dtype == np.float32 and g.log_scales is False and g.colors.shape == (2000, 3)
    R = np.asarray(lie.quat_to_rotmat(np.asarray(g.quats, np.float64)))
    np.testing.assert_allclose(np.linalg.norm(np.asarray(g.quats), axis=1), 1.0, atol=1e-6)
    np.testing.assert_allclose(R[:, :, 2], smp.normals, atol=1e-5)  # local z = outward normal
    sc = np.asarray(g.scales)
    assert np.all(sc[:, 2] < sc[:, :2].min(1))  # flattest along the normal
    med = np.median(sc[:, :2])
    assert 0.3 < med / np.sqrt(smp.area / 2000) < 0.8  # about the local spacing
    alpha = 1 / (1 + np.exp(-np.asarray(g.opacities, np.float64)))
    assert alpha.min() > 0.5 - 1e-6 and alpha.max() < 0.98 + 1e-6  # logits, like a 3DGS PLY
    np.testing.assert_allclose(np.asarray(g.colors), smp.colors, atol=1e-6)


def test_sh_colors_and_float64():
    g = S.asymmetric_object(500, seed=2, sh_degree=3, dtype=np.float64)
    rgb = S.asymmetric_object(500, seed=2)
    assert g.colors.shape == (500, 16, 3) and g.sh_degree == 3 and g.means.dtype == np.float64
    c = np.asarray(g.colors)
    np.testing.assert_allclose(0.5 + S.SH_C0 * c[:, 0], np.asarray(rgb.colors), atol=1e-6)
    assert not np.any(c[:, 1:])
    assert S.room_scene(300, sh_degree=0).colors.shape == (300, 1, 3)


# --------------------------------------------------------------------------- symmetry


def _self_misfit(pts, R, c, h):
    """Fraction of the cloud, rotated by R about c, farther than 3 spacings from the original."""
    moved = (pts - c) @ R.T + c
    return np.mean(cKDTree(pts).query(moved)[0] > 3 * h)


def test_asymmetric_object_has_no_rotational_symmetry():
    g = S.asymmetric_object(6000, seed=0)
    p = np.asarray(g.means, np.float64)
    c = p.mean(0)
    ev, V = np.linalg.eigh(np.cov((p - c).T))
    assert np.min(np.diff(ev) / ev[1:]) > 0.1  # distinct principal moments
    h = spacing(g, "asymmetric")
    axes = list(V.T) + list(np.eye(3))
    for ax in axes:
        for deg in (90, 180, 270):
            assert _self_misfit(p, S.rotation_matrix(ax, deg), c, h) > 0.2, (ax, deg)
    assert _self_misfit(p, np.eye(3), c, h) == 0.0


def test_symmetric_object_geometry_symmetric_colour_not():
    g = S.symmetric_object(6000, seed=0)
    plain = S.symmetric_object(6000, seed=0, colored=False)
    p = np.asarray(g.means, np.float64)
    h = spacing(g, "symmetric")
    R = S.rotation_matrix([0, 0, 1], 77.0)
    tree = cKDTree(p)
    d, idx = tree.query(p @ R.T)
    assert d.mean() < 0.7 * h  # geometry maps onto itself
    col, col_plain = np.asarray(g.colors), np.asarray(plain.colors)
    assert np.abs(col[idx] - col).mean() > 0.1  # the colour pattern does not
    assert np.abs(col_plain[idx] - col_plain).mean() < 0.02
    # the bottle is not mirror-symmetric in z (a 180 deg flip about x is distinguishable)
    assert _self_misfit(p, R, np.zeros(3), h) == 0.0
    assert _self_misfit(p, S.rotation_matrix([1, 0, 0], 180), p.mean(0), h) > 0.1


def test_room_scene_layout():
    g = S.room_scene(5000, seed=0)
    p = np.asarray(g.means)
    np.testing.assert_allclose(p.min(0), [-3.0, -2.5, 0.0], atol=0.03)
    np.testing.assert_allclose(p.max(0)[:2], [3.0, 2.5], atol=0.03)
    assert p[:, 2].max() == pytest.approx(2.8, abs=0.03)
    assert np.mean(np.abs(p[:, 2]) < 1e-9) > 0.2  # a floor
    assert np.std(np.asarray(g.colors), axis=0).min() > 0.05


# --------------------------------------------------------------------------- pairs


@pytest.mark.parametrize("transform,scale", [("se3", 1.0), ("sim3", 1.7)])
def test_T_gt_maps_resampled_source_onto_target_surface(transform, scale):
    tgt, src, T = S.make_pair(n_target=3000, transform=transform, scale=scale, seed=1)
    assert T.shape == (4, 4) and T.dtype == np.float64
    assert np.cbrt(np.linalg.det(T[:3, :3])) == pytest.approx(scale)
    back = world_to_target(T, src.means)
    shape = S.get_shape("asymmetric")
    assert np.abs(shape.sdf(back)).max() < 1e-5  # on the target surface
    assert np.abs(shape.sdf(np.asarray(src.means))).mean() > 1e-2  # but not before T_gt
    d = cKDTree(np.asarray(tgt.means, np.float64)).query(back)[0]
    assert d.min() > 1e-6 and np.median(d) > 0.1 * spacing(tgt, "asymmetric")  # independent
    # source Gaussians were scaled by 1/s
    ratio = np.median(np.asarray(tgt.scales)) / np.median(np.asarray(src.scales))
    assert ratio == pytest.approx(scale, rel=0.05)


def test_T_gt_exact_without_resampling():
    tgt, src, T = S.make_pair(n_target=1500, resample=False, transform="sim3", scale=0.6, seed=2)
    back = S.transform_gaussians(src, T)
    np.testing.assert_allclose(np.asarray(back.means), np.asarray(tgt.means), atol=1e-5)
    np.testing.assert_allclose(np.asarray(back.scales), np.asarray(tgt.scales), rtol=1e-5)
    qa, qb = np.asarray(back.quats, np.float64), np.asarray(tgt.quats, np.float64)
    np.testing.assert_allclose(np.abs(np.sum(qa * qb, 1)), 1.0, atol=1e-5)  # same up to sign


def test_rotation_and_translation_arguments():
    tgt, _, T = S.make_pair(n_target=1000, rotation_deg=42.0, seed=3)
    err = S.pose_error(np.eye(4), T)
    diag = np.linalg.norm(np.ptp(np.asarray(tgt.means, np.float64), 0))
    assert err["rot_deg"] == pytest.approx(42.0) and err["trans"] == pytest.approx(0.1 * diag)
    _, _, T2 = S.make_pair(n_target=500, rotation_deg=[0, 0, 90.0], translation=[1, 2, 3])
    np.testing.assert_allclose(T2[:3, :3], S.rotation_matrix([0, 0, 1], 90), atol=1e-12)
    np.testing.assert_allclose(T2[:3, 3], [1, 2, 3])
    Tin = S.make_transform_gt(S.random_rotation(9), [0.1, 0.2, 0.3], 1.3)
    _, _, T3 = S.make_pair(n_target=500, rotation_deg=Tin, transform="sim3")
    np.testing.assert_array_equal(T3, Tin)


def test_pair_from_a_given_splat():
    g = S.asymmetric_object(1000, seed=4)
    tgt, src, T = S.make_pair(g, n_source=400, seed=1)
    assert tgt is g and len(src) == 400
    back = world_to_target(T, src.means)
    d = cKDTree(np.asarray(g.means, np.float64)).query(back)[0]
    assert d.max() < 1e-5
    with pytest.raises(ValueError, match="resample"):
        S.make_pair(g, resample=True)
    with pytest.raises(ValueError, match="n_source"):
        S.make_pair(g, n_source=2000)


def test_pair_counts_with_crop_and_outliers():
    _, src, _ = S.make_pair(n_target=1000, n_source=800, crop=0.25, outliers=0.2, seed=0)
    kept = 800 - int(np.floor(0.25 * 800))
    assert len(src) == kept + round(0.2 * kept / 0.8)


def test_noise_level():
    tgt, src, T = S.make_pair(n_target=4000, resample=False, noise=0.01, seed=5)
    diag = np.linalg.norm(np.ptp(np.asarray(tgt.means, np.float64), 0))
    res = world_to_target(T, src.means) - np.asarray(tgt.means, np.float64)
    assert np.std(res) == pytest.approx(0.01 * diag, rel=0.05)


# --------------------------------------------------------------------------- building blocks


def test_crop_is_a_plane_cut_of_the_right_fraction():
    g = S.asymmetric_object(2000, seed=0)
    d = np.array([0.3, -0.5, 0.8])
    out, keep = S.crop(g, 0.3, direction=d, return_mask=True)
    assert len(out) == 2000 - 600 and keep.sum() == 1400
    proj = np.asarray(g.means, np.float64) @ (d / np.linalg.norm(d))
    assert proj[keep].max() <= proj[~keep].min()
    np.testing.assert_array_equal(np.asarray(out.means), np.asarray(g.means)[keep])
    assert len(S.crop(g, 0.0)) == 2000
    assert not np.array_equal(S.crop(g, 0.3, seed=1, return_mask=True)[1], keep)


def test_outliers_fraction_and_placement():
    g = S.asymmetric_object(2000, seed=0, sh_degree=1)
    out, mask = S.add_outliers(g, 0.2, seed=1, return_mask=True)
    assert len(out) == 2500 and mask.sum() == 500 and mask.mean() == pytest.approx(0.2)
    validate_gaussians(out)
    m = np.asarray(out.means, np.float64)
    inl = np.sort(m[~mask][:, 0])
    np.testing.assert_array_equal(inl, np.sort(np.asarray(g.means, np.float64)[:, 0]))
    sdf = S.get_shape("asymmetric").sdf(m[mask])
    assert np.mean(np.abs(sdf) > 0.02) > 0.8  # mostly off the surface
    lo, hi = np.asarray(g.means).min(0), np.asarray(g.means).max(0)
    assert np.all(m[mask] >= lo - 0.051 * (hi - lo)) and np.all(m[mask] <= hi + 0.051 * (hi - lo))
    assert out.colors.shape == (2500, 4, 3)
    assert len(S.add_outliers(g, 0.0)) == 2000


def test_add_noise_statistics_and_determinism():
    g = S.asymmetric_object(3000, seed=0, dtype=np.float64)
    a, b = S.add_noise(g, 0.02, seed=1), S.add_noise(g, 0.02, seed=1)
    assert same(a, b)
    d = np.asarray(a.means) - np.asarray(g.means)
    assert np.std(d) == pytest.approx(0.02, rel=0.05) and abs(np.mean(d)) < 0.002
    np.testing.assert_array_equal(np.asarray(a.quats), np.asarray(g.quats))


def test_transform_gaussians_matches_lie_and_inverts():
    g = S.asymmetric_object(300, seed=1, dtype=np.float64)
    R = S.random_rotation(4)
    T = S.make_transform_gt(R, [0.5, -1.0, 2.0], 2.5)
    out = S.transform_gaussians(g, T)
    q_ref = lie.quat_multiply(lie.rotmat_to_quat(R), np.asarray(g.quats))
    np.testing.assert_allclose(np.asarray(out.quats), np.asarray(q_ref), atol=1e-12)
    np.testing.assert_allclose(np.asarray(out.means),
                               np.asarray(lie.act(T, np.asarray(g.means))), atol=1e-12)
    np.testing.assert_allclose(np.asarray(out.scales), 2.5 * np.asarray(g.scales), rtol=1e-12)
    back = S.transform_gaussians(out, np.linalg.inv(T))
    np.testing.assert_allclose(np.asarray(back.means), np.asarray(g.means), atol=1e-12)
    logg = g.replace(scales=np.log(np.asarray(g.scales)), log_scales=True)
    np.testing.assert_allclose(np.asarray(S.transform_gaussians(logg, T).scales),
                               np.log(2.5 * np.asarray(g.scales)), atol=1e-12)


def test_random_rotation_is_a_rotation():
    Rs = np.stack([S.random_rotation(i) for i in range(200)])
    np.testing.assert_allclose(Rs @ np.swapaxes(Rs, 1, 2), np.broadcast_to(np.eye(3), Rs.shape),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(Rs), 1.0, atol=1e-12)
    assert abs(Rs.mean(0)).max() < 0.15  # Haar: E[R] = 0


def test_pose_error_values():
    T = S.make_transform_gt(S.rotation_matrix([1, 0, 0], 10), [0.3, 0, 0], 1.1)
    err = S.pose_error(T, np.eye(4))
    assert err["rot_deg"] == pytest.approx(10.0) and err["trans"] == pytest.approx(0.3)
    assert err["scale_err"] == pytest.approx(0.1)
    assert S.pose_error(T, T) == {"rot_deg": 0.0, "trans": 0.0, "scale_err": 0.0}
    near_pi = S.make_transform_gt(S.rotation_matrix([1, 2, 3], 179.9), np.zeros(3))
    assert S.pose_error(near_pi, np.eye(4))["rot_deg"] == pytest.approx(179.9, abs=1e-9)
    small = S.make_transform_gt(S.rotation_matrix([0, 1, 0], 1e-6), np.zeros(3))
    assert S.pose_error(small, np.eye(4))["rot_deg"] == pytest.approx(1e-6, rel=1e-6)


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("call,match", [
    (lambda: S.asymmetric_object(0), "n: expected a positive integer"),
    (lambda: S.asymmetric_object(10.5), "n: expected a positive integer"),
    (lambda: S.asymmetric_object(10, sh_degree=4), "sh_degree"),
    (lambda: S.asymmetric_object(10, seed=None), "seed"),
    (lambda: S.get_shape("teapot"), "unknown name 'teapot'; choose from asymmetric"),
    (lambda: S.make_pair(n_target=100, scale=2.0), "needs transform='sim3'"),
    (lambda: S.make_pair(n_target=100, transform="affine"), "transform: expected"),
    (lambda: S.make_pair(n_target=100, rotation_deg=np.ones((3, 3))), "not a rotation"),
    (lambda: S.make_pair(n_target=100, rotation_deg=[1.0, 2.0]), "rotation_deg: expected"),
    (lambda: S.make_pair(n_target=100, rotation_deg=np.eye(4), translation=[1, 0, 0]),
     "already fixes"),
    (lambda: S.make_pair(n_target=100, rotation_deg=2 * np.eye(4) + np.diag([0, 0, 0, -1.0])),
     "use transform='sim3'"),
    (lambda: S.make_pair(n_target=100, translation=[1, 2]), "translation"),
    (lambda: S.make_pair(n_target=100, n_source=0), "n_source"),
    (lambda: S.crop(S.asymmetric_object(50), 1.0), "frac: expected a fraction"),
    (lambda: S.crop(S.asymmetric_object(50), 0.5, direction=[0, 0, 0]), "direction"),
    (lambda: S.add_outliers(S.asymmetric_object(50), -0.1), "frac"),
    (lambda: S.add_noise(S.asymmetric_object(50), -1.0), "sigma"),
    (lambda: S.transform_gaussians(S.asymmetric_object(50), np.diag([1.0, 1, -1, 1])),
     "determinant"),
    (lambda: S.pose_error(np.eye(3), np.eye(4)), "T_est"),
    (lambda: S.add_noise("not a splat", 0.1), "expected a splatreg Gaussians"),
])
def test_bad_input_raises_value_error_naming_the_problem(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_outputs_are_gaussians():
    g = S.room_scene(200, seed=0)
    assert isinstance(g, Gaussians) and len(g) == 200 and g.extras is None


def test_perturb_pose_draws_within_its_ranges():
    from splatreg.synthetic import perturb_pose, pose_error

    T = np.eye(4)
    T[:3, 3] = [1.0, -2.0, 0.5]
    for seed in range(20):
        e = pose_error(perturb_pose(T, (5.0, 15.0), (0.005, 0.01), seed=seed), T)
        assert 5.0 - 1e-9 <= e["rot_deg"] <= 15.0 + 1e-9
    P = perturb_pose(np.eye(4), (0.0, 0.0), (0.005, 0.01), seed=3)
    assert 0.005 <= np.linalg.norm(P[:3, 3]) <= 0.01
    np.testing.assert_allclose(perturb_pose(T, seed=1), perturb_pose(T, seed=1))


def test_split_pair_gives_disjoint_overlapping_crops_with_their_truth():
    from splatreg.synthetic import split_pair

    g = S.asymmetric_object(4000, seed=5)
    tgt, src, T = split_pair(g, 0.7, seed=2)
    p = np.asarray(g.means, np.float64)
    back = np.asarray(src.means, np.float64) @ T[:3, :3].T + T[:3, 3]  # source in g's frame
    tree = cKDTree(p)
    (ds, js), (dt, jt) = tree.query(back), tree.query(np.asarray(tgt.means, np.float64))
    assert ds.max() < 1e-5 and dt.max() < 1e-5  # rows of g, the source moved by T_gt^-1
    assert not set(js) & set(jt)  # no Gaussian in both
    assert abs(len(tgt) - 0.35 * len(g)) < 0.02 * len(g)  # half the rows, 70 % of those
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
    with pytest.raises(ValueError, match="keep"):
        split_pair(g, 0.4)
