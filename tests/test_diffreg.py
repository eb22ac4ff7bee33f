"""splatreg.functional.register: forward == closed-form optimum, implicit gradient == central FD."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from splatreg.pipelines.diffreg import register_fn


def _problem(seed=0, n_t=60, n_s=40, scale=1.0):
    rng = np.random.default_rng(seed)
    tp = rng.uniform(-1, 1, size=(n_t, 3)) * np.array([1.0, 0.8, 0.5])
    R = Rotation.from_rotvec([0.05, -0.03, 0.02]).as_matrix()
    t = np.array([0.02, 0.01, -0.03])
    sp = (tp[:n_s] - t) @ R / scale + 0.01 * rng.normal(size=(n_s, 3))
    return tp, sp, rng.normal(size=(4, 4))


def _umeyama_nn(tp, sp, T, with_scale=False):
    """Closed-form optimum for the nearest-neighbour assignment at ``T`` (the reference)."""
    idx = cKDTree(tp).query(sp @ T[:3, :3].T + T[:3, 3])[1]
    y = tp[idx]
    mp, my = sp.mean(0), y.mean(0)
    U, S, Vt = np.linalg.svd((y - my).T @ (sp - mp))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    s = np.trace(np.diag(S) @ D) / np.sum((sp - mp) ** 2) if with_scale else 1.0
    Rk = s * U @ D @ Vt
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = Rk, my - Rk @ mp
    return out, idx


@pytest.fixture(scope="module")
def se3_case():
    tp, sp, W = _problem()
    loss = lambda a, b, T0: jnp.sum(jnp.asarray(W) * register_fn(a, b, T0))  # noqa: E731
    f = jax.jit(lambda a, b: register_fn(a, b))
    g_t, g_s, g_T0 = jax.jit(jax.grad(loss, (0, 1, 2)))(jnp.asarray(tp), jnp.asarray(sp),
                                                          jnp.eye(4))
    return tp, sp, W, f, (g_t, g_s, g_T0)


def test_forward_is_the_nearest_neighbour_optimum(se3_case):
    tp, sp, _, f, _ = se3_case
    T = np.asarray(f(jnp.asarray(tp), jnp.asarray(sp)))
    ref, _ = _umeyama_nn(tp, sp, T)
    np.testing.assert_allclose(T, ref, atol=1e-12)


def test_implicit_gradient_matches_central_differences_float64(se3_case):
    tp, sp, W, f, (g_t, g_s, _) = se3_case
    T = np.asarray(f(jnp.asarray(tp), jnp.asarray(sp)))
    _, idx = _umeyama_nn(tp, sp, T)
    h = 1e-6
    used = sorted(set(idx.tolist()))
    checks = [(0, (used[0], 0)), (0, (used[len(used) // 2], 2)), (1, (3, 1)), (1, (25, 2))]
    unused = sorted(set(range(len(tp))) - set(used))
    if unused:  # a target point no source point is matched to has zero gradient
        checks.append((0, (unused[0], 1)))
    for which, k in checks:
        a, b = [tp.copy(), sp.copy()], [tp.copy(), sp.copy()]
        a[which][k] += h
        b[which][k] -= h
        lp = float(np.sum(W * np.asarray(f(*a))))
        lm = float(np.sum(W * np.asarray(f(*b))))
        fd = (lp - lm) / (2 * h)
        an = float((g_t, g_s)[which][k])
        assert abs(fd - an) <= 1e-5 * max(1.0, abs(fd)) + 1e-7, (which, k, fd, an)
    assert np.all(np.isfinite(np.asarray(g_t))) and np.all(np.isfinite(np.asarray(g_s)))


def test_gradient_with_respect_to_init_is_zero(se3_case):
    g_T0 = se3_case[4][2]
    assert g_T0.shape == (4, 4) and np.all(np.asarray(g_T0) == 0)


@pytest.mark.slow
def test_implicit_gradient_sim3_matches_central_differences():
    tp, sp, W = _problem(seed=2, scale=1.1)
    f = jax.jit(lambda a, b: register_fn(a, b, transform="sim3"))
    loss = lambda a, b: jnp.sum(jnp.asarray(W) * register_fn(a, b, transform="sim3"))  # noqa: E731
    g_t, g_s = jax.jit(jax.grad(loss, (0, 1)))(jnp.asarray(tp), jnp.asarray(sp))
    T = np.asarray(f(jnp.asarray(tp), jnp.asarray(sp)))
    ref, _ = _umeyama_nn(tp, sp, T, with_scale=True)
    np.testing.assert_allclose(T, ref, atol=1e-10)
    h = 1e-6
    for which, k in [(1, (3, 1)), (1, (10, 0))]:
        a, b = [tp.copy(), sp.copy()], [tp.copy(), sp.copy()]
        a[which][k] += h
        b[which][k] -= h
        fd = (float(np.sum(W * np.asarray(f(*a)))) - float(np.sum(W * np.asarray(f(*b))))) / (2 * h)
        an = float((g_t, g_s)[which][k])
        assert abs(fd - an) <= 1e-5 * max(1.0, abs(fd)) + 1e-7, (which, k, fd, an)
