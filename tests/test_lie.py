"""SO(3) / SE(3) / Sim(3): group axioms, exp/log round trips (incl. near pi), Jacobians, scipy."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from splatreg.core import lie

GROUPS = {"se3": (6, lie.se3_exp, lie.se3_log), "sim3": (7, lie.sim3_exp, lie.sim3_log)}


def _tangent(rng, dof, batch=(), rot_scale=1.0):
    xi = rng.normal(size=batch + (dof,))
    xi[..., 3:6] *= rot_scale
    if dof == 7:
        xi[..., 6] *= 0.3
    return xi


@pytest.mark.parametrize("group", ["se3", "sim3"])
def test_group_axioms(group, rng):
    dof, exp, _ = GROUPS[group]
    A, B, C = (exp(_tangent(rng, dof)) for _ in range(3))
    eye = np.eye(4)
    np.testing.assert_allclose(lie.compose(A, lie.inverse(A)), eye, atol=1e-12)
    np.testing.assert_allclose(lie.compose(lie.inverse(A), A), eye, atol=1e-12)
    np.testing.assert_allclose(lie.compose(A, eye), A, atol=1e-15)
    np.testing.assert_allclose(lie.compose(lie.compose(A, B), C), lie.compose(A, lie.compose(B, C)), atol=1e-12)
    AB = np.asarray(lie.compose(A, B))
    R = AB[:3, :3] / lie.scale_of(AB)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)  # closure
    np.testing.assert_allclose(AB[3], [0, 0, 0, 1], atol=0)


@pytest.mark.parametrize("group", ["se3", "sim3"])
@pytest.mark.parametrize("batch", [(), (1,), (3, 1, 2, 1)])
def test_exp_log_round_trip_batched(group, batch, rng):
    dof, exp, log = GROUPS[group]
    xi = _tangent(rng, dof, batch, rot_scale=0.8)
    T = exp(xi)
    assert T.shape == batch + (4, 4)
    np.testing.assert_allclose(log(T), xi, atol=1e-10)
    np.testing.assert_allclose(exp(log(T)), T, atol=1e-10)


@pytest.mark.parametrize("theta", [0.0, 1e-9, 1e-5, 1e-3, 1.0, np.pi - 1e-3, np.pi - 1e-6, np.pi])
def test_so3_log_near_zero_and_pi(theta, rng):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    w = axis * theta
    R = lie.so3_exp(w)
    np.testing.assert_allclose(R, Rotation.from_rotvec(w).as_matrix(), atol=1e-12)
    w2 = np.asarray(lie.so3_log(R))
    # at theta == pi, +-axis are the same rotation
    np.testing.assert_allclose(lie.so3_exp(w2), R, atol=1e-10)
    assert abs(np.linalg.norm(w2) - theta) < 1e-7


def test_agreement_with_scipy(rng):
    rv = Rotation.random(50, random_state=1)
    R = rv.as_matrix()
    np.testing.assert_allclose(lie.so3_log(R), rv.as_rotvec(), atol=1e-10)
    q = lie.rotmat_to_quat(R)  # wxyz
    np.testing.assert_allclose(np.abs(np.sum(np.asarray(q)[:, [1, 2, 3, 0]] * rv.as_quat(), -1)), 1.0, atol=1e-12)
    np.testing.assert_allclose(lie.quat_to_rotmat(q), R, atol=1e-12)
    a, b = Rotation.random(2, random_state=2)
    qa, qb = (lie.rotmat_to_quat(r.as_matrix()) for r in (a, b))
    np.testing.assert_allclose(lie.quat_to_rotmat(lie.quat_multiply(qa, qb)), (a * b).as_matrix(), atol=1e-12)


@pytest.mark.parametrize("group", ["se3", "sim3"])
def test_adjoint(group, rng):
    dof, exp, _ = GROUPS[group]
    T = exp(_tangent(rng, dof))
    d = 0.1 * _tangent(rng, dof)
    lhs = lie.compose(lie.compose(T, exp(d)), lie.inverse(T))
    np.testing.assert_allclose(lhs, exp(lie.adjoint(T, group) @ d), atol=1e-12)


@pytest.mark.parametrize("group", ["se3", "sim3"])
@pytest.mark.parametrize("near", ["identity", "random", "pi"])
def test_jacobians_fwd_rev_fd(group, near, rng):
    dof, exp, log = GROUPS[group]
    if near == "identity":
        x0 = 1e-9 * _tangent(rng, dof)
    elif near == "pi":
        x0 = _tangent(rng, dof)
        x0[3:6] *= (np.pi - 1e-4) / np.linalg.norm(x0[3:6])
    else:
        x0 = _tangent(rng, dof)
    p = jnp.asarray(rng.normal(size=(5, 3)))
    f = lambda xi: lie.act(exp(xi), p).ravel()  # noqa: E731
    # each derivative as one compiled program (eager dispatch compiles every primitive apart)
    jf, jr = jax.jit(jax.jacfwd(f))(x0), jax.jit(jax.jacrev(f))(x0)
    eps = 1e-6
    fj = jax.jit(f)
    fd = np.stack([(fj(x0 + eps * e) - fj(x0 - eps * e)) / (2 * eps) for e in np.eye(dof)], -1)
    np.testing.assert_allclose(jf, jr, atol=1e-10)
    np.testing.assert_allclose(jf, fd, atol=1e-6)
    # log is differentiable too (away from the cut at exactly pi)
    T0 = exp(x0)
    g = jax.jit(jax.jacfwd(lambda d: log(lie.retract(T0, d))))(jnp.zeros(dof))
    assert np.all(np.isfinite(g))


@pytest.mark.parametrize("theta", [0.0, np.pi])
def test_gradients_finite_at_zero_and_pi_float32(theta):
    w = jnp.asarray([0.0, 0.0, theta], jnp.float32)
    for fn in (lambda w: lie.so3_log(lie.so3_exp(w)).sum(), lambda w: lie.so3_exp(w).sum()):
        g = jax.jit(jax.grad(fn))(w)
        assert g.dtype == jnp.float32 and np.all(np.isfinite(g))
    xi = jnp.zeros(6, jnp.float32).at[5].set(theta)
    assert np.all(np.isfinite(jax.jit(jax.jacfwd(lambda x: lie.se3_log(lie.se3_exp(x))))(xi)))
    x7 = jnp.zeros(7, jnp.float32).at[5].set(theta)
    assert np.all(np.isfinite(jax.jit(jax.jacfwd(lambda x: lie.sim3_log(lie.sim3_exp(x))))(x7)))


@pytest.mark.parametrize("group", ["se3", "sim3"])
def test_float32_follows_dtype(group, rng):
    dof, exp, log = GROUPS[group]
    xi = jnp.asarray(_tangent(rng, dof), jnp.float32)
    T = exp(xi)
    assert T.dtype == jnp.float32
    np.testing.assert_allclose(log(T), xi, atol=2e-4)


def test_jit_vmap_match_eager(rng):
    xi = jnp.asarray(_tangent(rng, 7, (8,)))
    eager = lie.sim3_exp(xi)
    np.testing.assert_allclose(jax.jit(lie.sim3_exp)(xi), eager, atol=1e-13)
    np.testing.assert_allclose(jax.vmap(lie.sim3_exp)(xi), eager, atol=1e-13)
    T = lie.se3_exp(xi[:, :6])
    np.testing.assert_allclose(jax.vmap(lie.se3_log)(T), lie.se3_log(T), atol=1e-13)


def test_retract_is_right_perturbation(rng):
    T = lie.se3_exp(_tangent(rng, 6))
    d = 0.2 * _tangent(rng, 6)
    np.testing.assert_allclose(lie.retract(T, d), np.asarray(T) @ np.asarray(lie.se3_exp(d)), atol=1e-14)
    S = lie.sim3_exp(_tangent(rng, 7))
    np.testing.assert_allclose(lie.scale_of(lie.retract(S, np.r_[np.zeros(6), 0.1])), lie.scale_of(S) * np.exp(0.1), rtol=1e-12)


def test_project_to_so3(rng):
    R = Rotation.random(random_state=3).as_matrix()
    Rn = lie.project_to_so3(R + 1e-3 * rng.normal(size=(3, 3)))
    np.testing.assert_allclose(np.asarray(Rn) @ np.asarray(Rn).T, np.eye(3), atol=1e-12)
    assert np.linalg.det(Rn) > 0 and np.abs(np.asarray(Rn) - R).max() < 1e-2
