"""apply_transform: means, covariances, Sim(3) scales, SH turning with the splat, jit, errors."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from splatreg.core import lie
from splatreg.core.types import Gaussians
from splatreg.geometry.sh import eval_sh
from splatreg.geometry.transform import apply_transform

N = 16


def make_splat(rng, k=16, log_scales=True, dtype=np.float64):
    q = rng.normal(size=(N, 4))  # deliberately not unit norm
    s = rng.normal(size=(N, 3)) * 0.3 - 2 if log_scales else rng.uniform(0.01, 0.2, (N, 3))
    colors = rng.normal(size=(N, k, 3)) if k else rng.uniform(size=(N, 3))
    arrs = [rng.normal(size=(N, 3)), q, s, rng.normal(size=N), colors]
    return Gaussians(*(jnp.asarray(a, dtype) for a in arrs), log_scales=log_scales,
                     extras={"label": np.arange(N)})


def make_T(seed=0, s=1.0):
    R = Rotation.random(random_state=seed).as_matrix()
    return np.asarray(lie.make_transform(jnp.asarray(R), jnp.asarray([0.4, -1.2, 2.0]), s)), R


def covariances(g):
    R = np.asarray(lie.quat_to_rotmat(g.quats))
    S = np.asarray(g.linear_scales)
    return np.einsum("nij,nj,nkj->nik", R, S**2, R)


@pytest.mark.parametrize("log_scales", [True, False])
def test_se3_means_covariances_and_passthrough(rng, log_scales):
    g = make_splat(rng, log_scales=log_scales)
    T, R = make_T(1)
    out = apply_transform(g, T)
    np.testing.assert_allclose(np.asarray(out.means), np.asarray(g.means) @ R.T + T[:3, 3],
                               atol=1e-12)
    np.testing.assert_allclose(covariances(out), R @ covariances(g) @ R.T, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(out.quats), axis=1), 1, atol=1e-14)
    np.testing.assert_allclose(np.asarray(out.scales), np.asarray(g.scales), atol=1e-14)
    np.testing.assert_array_equal(np.asarray(out.opacities), np.asarray(g.opacities))
    np.testing.assert_array_equal(np.asarray(out.colors[:, 0]), np.asarray(g.colors[:, 0]))
    assert out.log_scales == log_scales and out.extras is g.extras


@pytest.mark.parametrize("log_scales", [True, False])
def test_sim3_scales_from_T_and_extra_factor(rng, log_scales):
    g = make_splat(rng, log_scales=log_scales)
    T, R = make_T(2, s=1.7)
    out = apply_transform(g, T, scale=0.5)
    s = 1.7 * 0.5
    np.testing.assert_allclose(np.asarray(out.means), s * np.asarray(g.means) @ R.T + T[:3, 3],
                               atol=1e-12)
    np.testing.assert_allclose(np.asarray(out.linear_scales), s * np.asarray(g.linear_scales),
                               rtol=1e-12)
    np.testing.assert_allclose(covariances(out), s**2 * R @ covariances(g) @ R.T, atol=1e-12)


def test_sh_colour_turns_with_the_splat(rng):
    g = make_splat(rng)
    T, R = make_T(3)
    out = apply_transform(g, T)
    d = rng.normal(size=(N, 3))
    np.testing.assert_allclose(np.asarray(eval_sh(out.colors, d @ R.T)),
                               np.asarray(eval_sh(g.colors, d)), atol=1e-12)
    # without rotating the bands the colour would be wrong: the test can fail
    assert np.abs(np.asarray(eval_sh(g.colors, d @ R.T) - eval_sh(g.colors, d))).max() > 1e-2


def test_rgb_and_none_colours_unchanged(rng):
    g = make_splat(rng, k=0)
    T, _ = make_T(4)
    np.testing.assert_array_equal(np.asarray(apply_transform(g, T).colors), np.asarray(g.colors))
    assert apply_transform(g.replace(colors=None), T).colors is None


def test_identity_and_composition(rng):
    g = make_splat(rng)
    same = apply_transform(g, np.eye(4))
    np.testing.assert_allclose(np.asarray(same.means), np.asarray(g.means), atol=1e-14)
    np.testing.assert_allclose(np.asarray(same.colors), np.asarray(g.colors), atol=1e-13)
    A, _ = make_T(5, 1.3)
    B, _ = make_T(6, 0.8)
    two = apply_transform(apply_transform(g, A), B)
    one = apply_transform(g, B @ A)
    for f in ("means", "scales", "colors"):
        np.testing.assert_allclose(np.asarray(getattr(two, f)), np.asarray(getattr(one, f)),
                                   atol=1e-12)
    np.testing.assert_allclose(covariances(two), covariances(one), atol=1e-12)


def test_jit_equals_eager_and_float32(rng):
    g = make_splat(rng)
    T, _ = make_T(7, 1.2)
    eager = apply_transform(g, T, 2.0)
    jitted = jax.jit(apply_transform)(g, jnp.asarray(T), 2.0)
    for f in ("means", "quats", "scales", "colors"):
        np.testing.assert_allclose(np.asarray(getattr(jitted, f)), np.asarray(getattr(eager, f)),
                                   atol=1e-13)
    g32 = make_splat(rng, dtype=np.float32)
    out32 = apply_transform(g32, T.astype(np.float32))
    for f in ("means", "quats", "scales", "colors"):
        assert getattr(out32, f).dtype == jnp.float32, f
    ref = apply_transform(jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), g32), T)
    np.testing.assert_allclose(np.asarray(out32.means), np.asarray(ref.means), atol=1e-5)


def test_bad_inputs_raise(rng):
    g = make_splat(rng)
    T, _ = make_T(8)
    with pytest.raises(ValueError, match=r"apply_transform: T: expected a \(4, 4\)"):
        apply_transform(g, np.eye(3))
    with pytest.raises(ValueError, match="one \\(4, 4\\) transform"):
        apply_transform(g, np.stack([T, T]))
    shear = T.copy()
    shear[0, 1] += 0.3
    with pytest.raises(ValueError, match="not a scaled rotation"):
        apply_transform(g, shear)
    with pytest.raises(ValueError, match="reflections"):
        apply_transform(g, np.diag([1.0, 1.0, -1.0, 1.0]))
    bottom = T.copy()
    bottom[3, 0] = 1.0
    with pytest.raises(ValueError, match="bottom row"):
        apply_transform(g, bottom)
    nan = T.copy()
    nan[0, 3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        apply_transform(g, nan)
    for bad in (0.0, -1.0, np.inf, [1.0, 2.0]):
        with pytest.raises(ValueError, match="scale"):
            apply_transform(g, T, scale=bad)
    with pytest.raises(ValueError, match="quats"):
        apply_transform(g.replace(quats=jnp.zeros((N, 4))), T)
    with pytest.raises(ValueError, match="Gaussians"):
        apply_transform({"means": np.zeros((N, 3))}, T)
