"""Pytree data model and the single validation entry."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from splatreg.core.types import (
    Frame, Gaussians, RegisterResult, concat_gaussians, validate_gaussians, validate_points,
    validate_transform,
)


def make(n=5, colors="rgb", dtype=np.float32, log_scales=False, seed=0):
    r = np.random.default_rng(seed)
    q = r.normal(size=(n, 4)).astype(dtype)
    c = {"rgb": r.random((n, 3)), "sh": r.normal(size=(n, 16, 3)), None: None}[colors]
    return Gaussians(
        means=r.normal(size=(n, 3)).astype(dtype), quats=q,
        scales=(r.normal(size=(n, 3)) if log_scales else r.random((n, 3))).astype(dtype),
        opacities=r.normal(size=n).astype(dtype),
        colors=None if c is None else c.astype(dtype), log_scales=log_scales,
    )


def test_pytree_roundtrip_and_static_flag():
    g = make(log_scales=True)
    leaves, tree = jax.tree_util.tree_flatten(g)
    assert len(leaves) == 5  # colors present, extras None
    g2 = jax.tree_util.tree_unflatten(tree, leaves)
    assert g2.log_scales is True and np.array_equal(g2.means, g.means)


def test_jit_and_vmap_over_gaussians():
    g = make(colors="sh")
    shift = jax.jit(lambda g: g.replace(means=g.means + 1.0))(g)
    assert shift.log_scales == g.log_scales
    np.testing.assert_allclose(shift.means, g.means + 1.0)
    stacked = jax.tree_util.tree_map(lambda *x: jnp.stack(x), g, g)
    out = jax.vmap(lambda g: jnp.sum(g.means, 0))(stacked)
    assert out.shape == (2, 3)
    res = jax.jit(lambda T: RegisterResult(T=T, scale=1.0, converged=True, info={"c": T.sum()}))(jnp.eye(4))
    assert res.T.shape == (4, 4) and float(res.info["c"]) == 4.0
    fr = jax.jit(lambda f: f.rgb * 2)(Frame(rgb=jnp.ones((2, 2, 3))))
    assert fr.shape == (2, 2, 3)


def test_properties_and_subset():
    g = make(n=7, colors="sh")
    assert len(g) == 7 and g.n == 7 and g.sh_degree == 3
    assert make(colors="rgb").sh_degree == 0 and make(colors=None).sh_degree is None
    s = g.subset(np.array([0, 3]))
    assert len(s) == 2 and s.colors.shape == (2, 16, 3)
    gl = make(log_scales=True)
    np.testing.assert_allclose(gl.linear_scales, np.exp(gl.scales), rtol=1e-6)


@pytest.mark.parametrize(
    "change, field",
    [
        (dict(means=np.zeros((5, 2), np.float32)), "means"),
        (dict(quats=np.ones((4, 4), np.float32)), "quats"),
        (dict(scales=np.ones((5, 3), np.int32)), "scales"),
        (dict(opacities=np.ones(6, np.float32)), "opacities"),
        (dict(colors=np.ones((5, 5, 3), np.float32)), "colors"),
        (dict(colors=np.ones((4, 3), np.float32)), "colors"),
        (dict(means=np.full((5, 3), np.nan, np.float32)), "non-finite"),
        (dict(quats=np.zeros((5, 4), np.float32)), "zero-norm"),
        (dict(scales=-np.ones((5, 3), np.float32)), "negative"),
        (dict(extras={"x": np.ones(3)}), "extras"),
    ],
)
def test_validation_names_field_and_problem(change, field):
    g = make().replace(**change)
    with pytest.raises(ValueError, match=field):
        validate_gaussians(g, "target")


def test_validation_ok_cases_and_empty():
    g = make(log_scales=True)
    g = g.replace(scales=-np.abs(np.asarray(g.scales)))  # negative log-scales are fine
    assert validate_gaussians(g) is g
    empty = make().subset(np.zeros(0, int))
    with pytest.raises(ValueError, match="empty"):
        validate_gaussians(empty)
    assert validate_gaussians(empty, require_nonempty=False) is empty
    with pytest.raises(ValueError, match="Gaussians"):
        validate_gaussians(np.zeros((3, 3)))


def test_validation_under_jit_checks_shapes_only():
    g = make()
    jax.jit(lambda g: validate_gaussians(g).means.sum())(g)
    with pytest.raises(ValueError, match="quats"):
        jax.jit(lambda g: validate_gaussians(g.replace(quats=g.quats[:, :3])).means.sum())(g)


def test_validate_points_and_transform():
    with pytest.raises(ValueError, match="src"):
        validate_points(np.zeros((3, 4)), "src")
    with pytest.raises(ValueError, match="empty"):
        validate_points(np.zeros((0, 3)), allow_empty=False)
    with pytest.raises(ValueError, match="floating"):
        validate_points(np.zeros((3, 3), int))
    with pytest.raises(ValueError, match=r"\(4, 4\)"):
        validate_transform(np.eye(3))
    validate_transform(np.eye(4))


def test_concat_pads_sh_and_keeps_common_extras():
    a = make(n=3, colors="sh").replace(extras={"k": np.ones(3), "only_a": np.ones(3)})
    b = make(n=2, colors="sh").replace(colors=np.zeros((2, 4, 3), np.float32), extras={"k": np.zeros(2)})
    c = concat_gaussians([a, b])
    assert len(c) == 5 and c.colors.shape == (5, 16, 3) and set(c.extras) == {"k"}
    np.testing.assert_array_equal(c.colors[3:, 4:], 0)
    with pytest.raises(ValueError, match="RGB"):
        concat_gaussians([make(colors="rgb"), make(colors="sh")])
    mixed = concat_gaussians([make(n=2), make(n=2, log_scales=True)])
    assert mixed.log_scales
    np.testing.assert_allclose(np.exp(mixed.scales[:2]), make(n=2).scales, rtol=1e-6)
