"""Image-space kernels of the photometric residual: Gaussian blur (the coarse-to-fine ladder),
D-SSIM, and the closed-form affine exposure fit. Pure jnp, jit / vmap / jvp-able; images are
``(..., H, W, C)``."""

from __future__ import annotations

import jax.numpy as jnp

__all__ = ["gaussian_blur", "dssim_map", "fit_exposure"]

_SSIM_SIGMA = 1.5
_EXPOSURE_RIDGE = 1e-4


def _blur_matrix(n: int, sigma, dtype):
    """``(n, n)`` row-normalised Gaussian weights (renormalised at the borders); identity for
    ``sigma <= 0.05``."""
    i = jnp.arange(n, dtype=dtype)
    d = i[:, None] - i[None, :]
    on = sigma > 0.05
    s = jnp.where(on, sigma, 1.0)
    w = jnp.where(on, jnp.exp(-0.5 * (d / s) ** 2), (d == 0).astype(dtype))
    return w / jnp.sum(w, 1, keepdims=True)


def gaussian_blur(x, sigma):
    """Separable Gaussian blur of ``x (..., H, W, C)`` with a (traced) ``sigma`` in pixels, as
    two small matrix products (border weights renormalised); ``sigma <= 0.05`` is the identity.
    """
    sigma = jnp.asarray(sigma, x.dtype)
    Gh = _blur_matrix(x.shape[-3], sigma, x.dtype)
    Gw = _blur_matrix(x.shape[-2], sigma, x.dtype)
    x = jnp.einsum("hk,...kwc->...hwc", Gh, x)
    return jnp.einsum("wk,...hkc->...hwc", Gw, x)


def dssim_map(x, y):
    """``(1 - SSIM) / 2`` per pixel, averaged over channels: ``x, y (..., H, W, C)`` in [0, 1]
    (Gaussian window sigma 1.5 px, ``C1 = 0.01^2``, ``C2 = 0.03^2``); returns ``(..., H, W)``."""
    c = x.shape[-1]
    m = gaussian_blur(jnp.concatenate([x, y, x * x, y * y, x * y], -1), _SSIM_SIGMA)
    mx, my, xx, yy, xy = (m[..., k * c:(k + 1) * c] for k in range(5))
    vx, vy, cxy = xx - mx * mx, yy - my * my, xy - mx * my
    c1, c2 = 0.01**2, 0.03**2
    ssim = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2))
    return jnp.mean((1.0 - ssim) / 2.0, -1)


def fit_exposure(src, tgt, weight, ridge=_EXPOSURE_RIDGE, offset=None):
    """Closed-form per-channel affine ``(a, b)`` (each ``(C,)``) minimising
    ``sum w (a src + b o - tgt)^2 / sum w + ridge ((a - 1)^2 + b^2)`` over ``src, tgt (..., C)``
    with pixel weights ``weight (...)`` and bias basis ``o = offset (...)`` (``None``: ones).
    Pass the source's alpha as ``offset`` when ``src`` is a render over a black background:
    an affine change of the splat's colours ``c -> a c + b`` changes its render by
    ``a rgb + b alpha``, and empty pixels stay empty. ``(1, 0)`` when nothing is covered."""
    w = weight[..., None]
    o = jnp.ones_like(src) if offset is None else jnp.broadcast_to(offset[..., None], src.shape)
    W = jnp.maximum(jnp.sum(w), jnp.finfo(src.dtype).tiny)
    axes = tuple(range(src.ndim - 1))
    mean = lambda x: jnp.sum(w * x, axes) / W  # noqa: E731
    a11, a12, a22 = mean(src * src) + ridge, mean(src * o), mean(o * o) + ridge
    b1, b2 = mean(src * tgt) + ridge, mean(o * tgt)
    det = a11 * a22 - a12 * a12
    return (b1 * a22 - a12 * b2) / det, (a11 * b2 - a12 * b1) / det
