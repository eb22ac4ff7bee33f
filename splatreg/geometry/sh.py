"""Real spherical harmonics in the 3DGS convention: basis, evaluation, rotation (Wigner-D).

Ordering and signs are those of INRIA 3DGS / gsplat colour evaluation: coefficient ``k`` of band
``l`` is ``k = l*l + (m + l)`` for ``m = -l..l``, and the basis carries the Condon-Shortley phase,
so degree 1 is ``(-C1 y, C1 z, -C1 x)``. Colours are ``(..., K, 3)`` with ``K = (deg+1)^2 <= 16``;
the colour of a Gaussian seen along unit direction ``d`` is ``0.5 + eval_sh(coeffs, d)``.

Rotation. Each band ``l`` is closed under rotation: ``Y_l(R^T e) = M_l(R) Y_l(e)``. The rotated
coefficients ``c' = M_l(R)^T c`` satisfy ``eval_sh(c', R d) == eval_sh(c, d)``: the colour turns
with the splat. ``M_l(R)^T`` is recovered exactly (to float roundoff) by least squares from basis
evaluations at a fixed, well-spread set of directions ``E``: ``M_l^T = pinv(Y_l(E)) Y_l(R^T E)``
(``pinv`` is precomputed once in float64), so the whole rotation is one jit-able JAX expression.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "SH_C0", "sh_basis", "eval_sh", "rotate_sh", "sh_rotation_matrix",
    "sh_to_rgb", "rgb_to_sh", "num_sh_coeffs", "sh_degree_of", "render_sh_degree",
]

SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005,
         -1.0925484305920792, 0.5462742152960396)
SH_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
         -0.4570457994644658, 1.445305721320277, -0.5900435899266435)
MAX_DEGREE = 3


def num_sh_coeffs(degree: int) -> int:
    """Number of coefficients ``(degree + 1)^2`` of an SH expansion up to ``degree``."""
    return (int(degree) + 1) ** 2


def sh_degree_of(k: int) -> int:
    """SH degree for ``k`` coefficients; ``ValueError`` unless ``k`` is 1, 4, 9 or 16."""
    deg = int(round(np.sqrt(k))) - 1
    if k < 1 or (deg + 1) ** 2 != k:
        raise ValueError(f"SH coefficient count K={k} is not a square (1, 4, 9 or 16)")
    if deg > MAX_DEGREE:
        raise ValueError(f"SH degree {deg} (K={k}) not supported; degrees 0..{MAX_DEGREE}")
    return deg


def render_sh_degree(sh_degree, colors):
    """The SH degree a render of ``colors`` uses: ``None`` for ``(N, 3)`` RGB (with
    ``sh_degree`` ``None`` or 0) and for SH colours at their full degree (``sh_degree=None``),
    else ``sh_degree``. ``ValueError`` for a degree outside 0..3, a degree above 0 for RGB
    colours, or one above the colours' own degree."""
    if sh_degree is not None and (isinstance(sh_degree, bool)
                                  or sh_degree not in range(MAX_DEGREE + 1)):
        raise ValueError(f"sh_degree: expected None or 0..{MAX_DEGREE}, got {sh_degree!r}")
    if np.ndim(colors) == 2:
        if sh_degree not in (None, 0):
            raise ValueError(f"sh_degree={sh_degree} given but the colours are (N, 3) RGB")
        return None
    have = int(round(np.sqrt(np.shape(colors)[1]))) - 1
    if sh_degree is not None and sh_degree > have:
        raise ValueError(f"sh_degree: {sh_degree} exceeds the colours' SH degree {have}")
    return sh_degree


def _check_degree(degree) -> int:
    if not isinstance(degree, (int, np.integer)) or not 0 <= int(degree) <= MAX_DEGREE:
        raise ValueError(f"degree: expected an int in 0..{MAX_DEGREE}, got {degree!r}")
    return int(degree)


def _normalize(d):
    n = jnp.sqrt(jnp.sum(d * d, -1, keepdims=True))
    return d / jnp.maximum(n, jnp.finfo(d.dtype).tiny)


def sh_basis(dirs, degree: int):
    """Real SH basis ``(..., 3) -> (..., (degree+1)^2)`` at directions ``dirs``.

    ``dirs`` are normalised here (a zero vector gives the basis at the origin, i.e. only the
    constant term). Ordering and signs follow 3DGS (see the module docstring). dtype follows
    ``dirs`` (float32 default); integer input is promoted to float32.
    """
    degree = _check_degree(degree)
    d = jnp.asarray(dirs)
    if not jnp.issubdtype(d.dtype, jnp.floating):
        d = d.astype(jnp.float32)
    if d.ndim < 1 or d.shape[-1] != 3:
        raise ValueError(f"dirs: expected (..., 3), got shape {tuple(d.shape)}")
    return _basis(d, degree)


@functools.partial(jax.jit, static_argnums=1)
def _basis(d, degree: int):
    d = _normalize(d)
    return jnp.stack(_terms(d[..., 0], d[..., 1], d[..., 2], degree), -1)


def _terms(x, y, z, degree: int) -> list:
    """Basis polynomials up to ``degree``; pure arithmetic, so numpy and JAX inputs both work."""
    out = [x * 0 + SH_C0]
    if degree >= 1:
        out += [-SH_C1 * y, SH_C1 * z, -SH_C1 * x]
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        out += [SH_C2[0] * x * y, SH_C2[1] * y * z, SH_C2[2] * (2 * zz - xx - yy),
                SH_C2[3] * x * z, SH_C2[4] * (xx - yy)]
    if degree >= 3:
        out += [SH_C3[0] * y * (3 * xx - yy), SH_C3[1] * x * y * z,
                SH_C3[2] * y * (4 * zz - xx - yy), SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy),
                SH_C3[4] * x * (4 * zz - xx - yy), SH_C3[5] * z * (xx - yy),
                SH_C3[6] * x * (xx - 3 * yy)]
    return out


def _check_coeffs(coeffs, name: str = "coeffs"):
    c = jnp.asarray(coeffs)
    if c.ndim < 2 or c.shape[-1] != 3:
        raise ValueError(
            f"{name}: expected (..., K, 3) SH coefficients, got shape {tuple(c.shape)}")
    if not jnp.issubdtype(c.dtype, jnp.floating):
        raise ValueError(f"{name}: expected a floating dtype, got {c.dtype}")
    try:
        deg = sh_degree_of(c.shape[-2])
    except ValueError as e:
        raise ValueError(f"{name}: {e}") from None
    return c, deg


def eval_sh(coeffs, dirs):
    """Raw SH sum ``(..., K, 3), (..., 3) -> (..., 3)`` (no +0.5 offset; dirs normalised here).

    Leading axes broadcast. ``0.5 + eval_sh(coeffs, d)`` is the 3DGS colour seen along ``d``.
    """
    c, deg = _check_coeffs(coeffs)
    d = jnp.asarray(dirs, c.dtype)
    if d.ndim < 1 or d.shape[-1] != 3:
        raise ValueError(f"dirs: expected (..., 3), got shape {tuple(d.shape)}")
    return _eval(c, d, deg)


@functools.partial(jax.jit, static_argnums=2)
def _eval(c, d, degree: int):
    return jnp.sum(_basis(d, degree)[..., :, None] * c, axis=-2)


@functools.lru_cache(maxsize=1)
def _fit_directions() -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
    """Fixed Fibonacci directions ``E (64, 3)`` and float64 ``pinv(Y_l(E))`` for bands 1..3."""
    m = 64
    i = np.arange(m) + 0.5
    z = 1.0 - 2.0 * i / m
    r = np.sqrt(1.0 - z * z)
    phi = np.pi * (1.0 + np.sqrt(5.0)) * i
    E = np.stack([r * np.cos(phi), r * np.sin(phi), z], -1)
    Y = np.stack(_terms(E[:, 0], E[:, 1], E[:, 2], MAX_DEGREE), -1)  # float64, host
    pinvs = tuple(np.linalg.pinv(Y[:, l * l:(l + 1) ** 2]) for l in range(1, MAX_DEGREE + 1))
    return E, pinvs


def sh_rotation_matrix(R, degree: int):
    """Block-diagonal ``(K, K)`` matrix ``D`` with ``rotate_sh(c, R) == D @ c`` (per channel).

    Band 0 is the identity; band ``l`` is ``M_l(R)^T`` (see the module docstring), which is
    orthogonal for a rotation ``R``. dtype follows ``R``; jit / vmap / grad safe.
    """
    degree = _check_degree(degree)
    R = jnp.asarray(R)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R: expected a (3, 3) rotation, got shape {tuple(R.shape)}")
    if not jnp.issubdtype(R.dtype, jnp.floating):
        R = R.astype(jnp.float32)
    return _rotation_matrix(R, degree)


@functools.partial(jax.jit, static_argnums=1)
def _rotation_matrix(R, degree: int):
    E, pinvs = _fit_directions()
    Et = jnp.asarray(E, R.dtype)
    # rows R^T e_i, i.e. e_i @ R, batched over leading axes of R
    rot_dirs = jnp.einsum("mi,...ij->...mj", Et, R)
    Yr = _basis(rot_dirs, degree)
    k = num_sh_coeffs(degree)
    D = jnp.zeros(R.shape[:-2] + (k, k), R.dtype).at[..., 0, 0].set(1.0)
    for l in range(1, degree + 1):
        sl = slice(l * l, (l + 1) ** 2)
        block = jnp.einsum("am,...mb->...ab", jnp.asarray(pinvs[l - 1], R.dtype), Yr[..., :, sl])
        D = D.at[..., sl, sl].set(block)
    return D


def rotate_sh(coeffs, R):
    """Rotate SH coefficients ``(N, K, 3)`` by a rotation ``R (3, 3)`` (real-basis Wigner-D).

    Returns ``c'`` with ``eval_sh(c', R @ d) == eval_sh(c, d)`` for every direction ``d``: the
    view-dependent colour turns with the splat. Band 0 (DC) is unchanged. Any leading axes are
    accepted in place of ``N``. Pure and jit / vmap / grad safe; dtype follows ``coeffs``.
    Raises ``ValueError`` for a K that is not 1, 4, 9 or 16, or an R that is not ``(3, 3)``.
    """
    c, deg = _check_coeffs(coeffs)
    R = jnp.asarray(R)
    if R.shape != (3, 3):
        raise ValueError(f"R: expected a (3, 3) rotation, got shape {tuple(R.shape)}")
    if deg == 0:
        return c
    return _rotate(c, R.astype(c.dtype), deg)


@functools.partial(jax.jit, static_argnums=2)
def _rotate(c, R, degree: int):
    return jnp.einsum("ab,...bc->...ac", _rotation_matrix(R, degree), c)


def sh_to_rgb(dc):
    """DC coefficient -> RGB: ``0.5 + SH_C0 * dc``."""
    return 0.5 + SH_C0 * jnp.asarray(dc)


def rgb_to_sh(rgb):
    """RGB -> DC coefficient: ``(rgb - 0.5) / SH_C0`` (inverse of :func:`sh_to_rgb`)."""
    return (jnp.asarray(rgb) - 0.5) / SH_C0
