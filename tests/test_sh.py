"""splatreg.geometry.sh: basis vs an independent (scipy) construction, evaluation, Wigner-D rotation."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.special import sph_harm_y

from splatreg.geometry.sh import (
    render_sh_degree,
    SH_C0, eval_sh, rgb_to_sh, rotate_sh, sh_basis, sh_degree_of, sh_rotation_matrix, sh_to_rgb,
)


def scipy_real_sh(dirs: np.ndarray, degree: int) -> np.ndarray:
    """3DGS real SH from scipy's complex Y_l^m (which carries the Condon-Shortley phase).

    3DGS ordering m = -l..l; m > 0: sqrt2 Re Y_l^m, m < 0: sqrt2 Im Y_l^|m|, m = 0: Y_l^0.
    """
    d = dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)
    polar = np.arccos(np.clip(d[..., 2], -1, 1))
    azim = np.arctan2(d[..., 1], d[..., 0])
    cols = []
    for l in range(degree + 1):
        for m in range(-l, l + 1):
            y = sph_harm_y(l, abs(m), polar, azim)
            cols.append(y.real if m == 0 else np.sqrt(2) * (y.real if m > 0 else y.imag))
    return np.stack(cols, -1)


N = 16  # one row count everywhere, so compiled kernels are reused across tests


def random_dirs(rng, n=N):
    return rng.normal(size=(n, 3))


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_basis_matches_scipy(rng, degree):
    d = random_dirs(rng)
    np.testing.assert_allclose(np.asarray(sh_basis(d, degree)), scipy_real_sh(d, degree),
                               atol=1e-13, rtol=0)


def test_basis_convention_3dgs_degree1():
    d = np.array([[0.3, -0.5, 0.8]])
    d = d / np.linalg.norm(d)
    c1 = 0.4886025119029199
    b = np.asarray(sh_basis(d, 1))[0]
    np.testing.assert_allclose(b, [SH_C0, -c1 * d[0, 1], c1 * d[0, 2], -c1 * d[0, 0]], atol=1e-15)


def test_basis_normalises_and_keeps_dtype(rng):
    d = random_dirs(rng)
    np.testing.assert_allclose(np.asarray(sh_basis(5.0 * d, 3)), np.asarray(sh_basis(d, 3)),
                               atol=1e-14)
    assert sh_basis(d.astype(np.float32), 3).dtype == jnp.float32
    zero = np.asarray(sh_basis(np.zeros((N, 3)), 3))
    np.testing.assert_allclose(zero, np.eye(16)[np.zeros(N, int)] * SH_C0)  # only the constant


def test_eval_sh_is_basis_dot_coeffs(rng):
    c = rng.normal(size=(N, 16, 3))
    d = random_dirs(rng)
    ref = np.einsum("nk,nkc->nc", scipy_real_sh(d, 3), c)
    np.testing.assert_allclose(np.asarray(eval_sh(c, d)), ref, atol=1e-12)
    # broadcasting: one set of coefficients, many directions
    many = random_dirs(rng, 5)[:, None, :] * np.ones((1, N, 1))
    out = eval_sh(c, many)
    assert out.shape == (5, N, 3)
    ref = np.einsum("mnk,nkc->mnc", scipy_real_sh(many, 3), c)
    np.testing.assert_allclose(np.asarray(out), ref, atol=1e-12)


@pytest.mark.parametrize("k", [1, 4, 9, 16])
def test_rotate_sh_matches_rotated_evaluation(rng, k):
    """eval_sh(rotate_sh(c, R), R d) == eval_sh(c, d), at directions unrelated to the fit."""
    c = rng.normal(size=(N, k, 3))
    R = Rotation.random(random_state=k).as_matrix()
    d = random_dirs(rng)
    c_rot = rotate_sh(c, R)
    assert c_rot.shape == c.shape and c_rot.dtype == jnp.float64
    lhs = np.asarray(eval_sh(c_rot, d @ R.T))
    np.testing.assert_allclose(lhs, np.asarray(eval_sh(c, d)), atol=1e-12, rtol=0)
    np.testing.assert_array_equal(np.asarray(c_rot[:, 0]), c[:, 0])  # DC untouched


def test_rotate_sh_against_independent_scipy_fit(rng):
    """Coefficients fitted by least squares to f(R^T e) with scipy's basis (no splatreg code)."""
    c = rng.normal(size=(16, 3))
    R = Rotation.random(random_state=7).as_matrix()
    e = random_dirs(rng, 300)
    target = scipy_real_sh(e @ R, 3) @ c  # f(R^T e): rows e_i @ R = (R^T e_i)^T
    fit, *_ = np.linalg.lstsq(scipy_real_sh(e, 3), target, rcond=None)
    np.testing.assert_allclose(np.asarray(rotate_sh(c[None], R))[0], fit, atol=1e-12)


def test_rotation_matrix_group_properties(rng):
    R1 = Rotation.random(random_state=1).as_matrix()
    R2 = Rotation.random(random_state=2).as_matrix()
    D1, D2 = (np.asarray(sh_rotation_matrix(R, 3)) for R in (R1, R2))
    np.testing.assert_allclose(D1 @ D1.T, np.eye(16), atol=1e-13)  # orthogonal
    np.testing.assert_allclose(np.asarray(sh_rotation_matrix(R2 @ R1, 3)), D2 @ D1, atol=1e-13)
    np.testing.assert_allclose(np.asarray(sh_rotation_matrix(np.eye(3), 3)), np.eye(16),
                               atol=1e-13)
    np.testing.assert_allclose(np.asarray(sh_rotation_matrix(R1.T, 3)), D1.T, atol=1e-13)
    # a rotation by pi about z flips the sign of the m = +-1 and +-3 terms, keeps the rest
    Rz = Rotation.from_rotvec([0, 0, np.pi]).as_matrix()
    signs = [1, -1, 1, -1, 1, -1, 1, -1, 1, -1, 1, -1, 1, -1, 1, -1]
    np.testing.assert_allclose(np.diag(np.asarray(sh_rotation_matrix(Rz, 3))), signs, atol=1e-13)


def test_rotate_sh_jit_vmap_grad(rng):
    c = rng.normal(size=(N, 16, 3))
    R = Rotation.random(random_state=3).as_matrix()
    eager = np.asarray(rotate_sh(c, R))
    np.testing.assert_allclose(np.asarray(jax.jit(rotate_sh)(c, R)), eager, atol=1e-14)
    Rs = Rotation.random(3, random_state=4).as_matrix()
    batched = jax.vmap(rotate_sh, in_axes=(None, 0))(c, Rs)
    for i in range(3):
        np.testing.assert_allclose(np.asarray(batched[i]), np.asarray(rotate_sh(c, Rs[i])),
                                   atol=1e-14)
    # the rotated field's energy is invariant: gradient of |c'|^2 wrt c is 2c
    g = jax.grad(lambda x: jnp.sum(rotate_sh(x, R) ** 2))(c)
    np.testing.assert_allclose(np.asarray(g), 2 * c, atol=1e-12)


def test_rotate_sh_float32(rng):
    c = rng.normal(size=(N, 16, 3)).astype(np.float32)
    R = Rotation.random(random_state=5).as_matrix().astype(np.float32)
    d = random_dirs(rng).astype(np.float32)
    out = rotate_sh(c, R)
    assert out.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(eval_sh(out, d @ R.T)), np.asarray(eval_sh(c, d)),
                               atol=2e-5)


def test_rgb_sh_inverse(rng):
    rgb = rng.uniform(size=(10, 3))
    np.testing.assert_allclose(np.asarray(sh_to_rgb(rgb_to_sh(rgb))), rgb, atol=1e-15)
    np.testing.assert_allclose(np.asarray(sh_to_rgb(np.zeros(3))), 0.5)
    np.testing.assert_allclose(float(rgb_to_sh(0.5 + SH_C0)), 1.0)


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="K=5"):
        rotate_sh(np.zeros((2, 5, 3)), np.eye(3))
    with pytest.raises(ValueError, match="degree 4"):
        eval_sh(np.zeros((2, 25, 3)), np.ones((2, 3)))
    with pytest.raises(ValueError, match=r"R: expected a \(3, 3\)"):
        rotate_sh(np.zeros((2, 4, 3)), np.eye(4))
    with pytest.raises(ValueError, match=r"\(\.\.\., K, 3\)"):
        rotate_sh(np.zeros((2, 4)), np.eye(3))
    with pytest.raises(ValueError, match="floating"):
        eval_sh(np.zeros((2, 4, 3), np.int32), np.ones((2, 3)))
    with pytest.raises(ValueError, match="degree"):
        sh_basis(np.ones((2, 3)), 4)
    with pytest.raises(ValueError, match=r"dirs: expected \(\.\.\., 3\)"):
        sh_basis(np.ones((2, 2)), 1)
    with pytest.raises(ValueError, match="not a square"):
        sh_degree_of(8)


def test_render_sh_degree_resolves_and_refuses_impossible_degrees():
    rgb, sh3 = np.zeros((5, 3)), np.zeros((5, 16, 3))
    assert render_sh_degree(None, rgb) is None and render_sh_degree(0, rgb) is None
    assert render_sh_degree(None, sh3) is None and render_sh_degree(2, sh3) == 2
    with pytest.raises(ValueError, match="RGB"):
        render_sh_degree(2, rgb)
    with pytest.raises(ValueError, match="exceeds the colours' SH degree 1"):
        render_sh_degree(2, np.zeros((5, 4, 3)))
    for bad in (4, -1, True, 1.5):
        with pytest.raises(ValueError, match="sh_degree: expected None or 0..3"):
            render_sh_degree(bad, sh3)
