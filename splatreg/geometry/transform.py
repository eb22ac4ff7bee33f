"""Bake an SE(3) / Sim(3) transform into a splat: :func:`apply_transform`.

For ``T = [[s_T R, t], [0, 1]]`` and an extra uniform factor ``scale``, with ``s = s_T * scale``:

* means      ``p -> s R p + t``
* quats      ``q -> q_R * q`` (wxyz Hamilton product, normalised), so each Gaussian's covariance
  ``R_q S S^T R_q^T`` becomes ``s^2 R (R_q S S^T R_q^T) R^T``
* scales     ``* s`` (``+ log s`` when ``log_scales``)
* colours    SH bands of degree >= 1 rotated by ``R`` (:func:`splatreg.geometry.sh.rotate_sh`), so the
  view-dependent colour turns with the splat; RGB and the DC band are unchanged
* opacities and ``extras`` pass through untouched.

:func:`transform_arrays` is the pure, jit / vmap / grad-able kernel on arrays;
:func:`apply_transform` is the shell that validates and works on a :class:`Gaussians` (it also
runs under ``jax.jit``, where value checks on traced inputs are skipped).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from splatreg.core import lie
from splatreg.core.types import Gaussians, validate_gaussians, validate_transform
from splatreg.geometry.sh import rotate_sh

__all__ = ["apply_transform", "transform_arrays"]


def transform_arrays(means, quats, scales, colors, T, scale=1.0, *, log_scales: bool = False):
    """Kernel of :func:`apply_transform` on raw arrays; returns ``(means, quats, scales, colors)``.

    ``T`` is a ``(4, 4)`` SE(3) / Sim(3) matrix (its scale is ``cbrt(det)`` of the top-left
    block), ``scale`` an extra uniform factor; ``colors`` may be None, ``(N, 3)`` RGB or
    ``(N, K, 3)`` SH. Everything is computed in ``means.dtype``. Pure and jit-able
    (``log_scales`` is static).
    """
    dt = jnp.asarray(means).dtype
    T = jnp.asarray(T, dt)
    s_T = lie.scale_of(T)
    R = T[:3, :3] / s_T
    s = s_T * jnp.asarray(scale, dt)
    new_means = s * (jnp.asarray(means) @ R.T) + T[:3, 3]
    q = lie.quat_multiply(lie.rotmat_to_quat(R), jnp.asarray(quats, dt))
    new_quats = lie.quat_normalize(q)
    sc = jnp.asarray(scales)
    new_scales = sc + jnp.log(s).astype(sc.dtype) if log_scales else sc * s.astype(sc.dtype)
    new_colors = colors
    if colors is not None and jnp.ndim(colors) == 3:
        new_colors = rotate_sh(colors, R.astype(jnp.asarray(colors).dtype))
    return new_means, new_quats, new_scales, new_colors


@functools.partial(jax.jit, static_argnames=("log_scales",))
def _transform_jit(means, quats, scales, colors, T, scale, log_scales):
    return transform_arrays(means, quats, scales, colors, T, scale, log_scales=log_scales)


def _check_rigid(T, name: str = "T") -> None:
    """Value checks for a concrete T: finite (done), bottom row, positive scale, orthonormal R."""
    M = np.asarray(T, dtype=np.float64)
    tol = 1e-4 if np.asarray(T).dtype.itemsize <= 4 else 1e-8
    if not np.allclose(M[3], [0, 0, 0, 1], atol=tol, rtol=0):
        raise ValueError(f"{name}: bottom row must be [0, 0, 0, 1], got {M[3].tolist()}")
    A = M[:3, :3]
    det = np.linalg.det(A)
    if not det > 0:
        raise ValueError(f"{name}: rotation block has det {det:.3g}; a proper SE(3)/Sim(3) "
                         f"transform needs det > 0 (reflections are not supported)")
    R = A / np.cbrt(det)
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > tol * 10:
        raise ValueError(f"{name}: top-left block is not a scaled rotation "
                         f"(|R^T R - I| = {err:.2g}); shear or anisotropic scale is not allowed")


def _check_scale(scale):
    if isinstance(scale, jax.core.Tracer):
        return scale
    arr = np.asarray(scale)
    if arr.shape != () or not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"scale: expected a positive scalar, got {scale!r}")
    if not (np.isfinite(arr) and arr > 0):
        raise ValueError(f"scale: expected a positive finite scalar, got {float(arr)}")
    return scale


def apply_transform(g: Gaussians, T, scale=1.0) -> Gaussians:
    """Bake the SE(3) / Sim(3) transform ``T`` (times an extra uniform ``scale``) into ``g``.

    Args:
        g: the splat (validated).
        T: ``(4, 4)`` transform ``[[s_T R, t], [0, 1]]``, e.g. ``RegisterResult.T``. Its own
            scale ``s_T`` is read from the matrix (``cbrt(det)``), so a Sim(3) result is applied
            in full with the default ``scale=1.0``.
        scale: an extra uniform factor multiplied into ``s_T`` (positive scalar).

    Returns:
        A new :class:`Gaussians`: means ``s R p + t``, quats ``q_R * q`` (unit), scales ``* s``
        (``+ log s`` when ``log_scales``), SH bands >= 1 rotated by ``R``; opacities, RGB / DC
        colour, ``log_scales`` and ``extras`` unchanged. dtype follows ``g.means``.

    Raises:
        ValueError: for an invalid splat, a ``T`` that is not a finite ``(4, 4)`` SE(3)/Sim(3)
            matrix (bad bottom row, reflection, shear), or a non-positive ``scale``.
    """
    g = validate_gaussians(g, "apply_transform: g", require_nonempty=False)
    T = validate_transform(T, "apply_transform: T")
    if T.shape != (4, 4):
        raise ValueError(f"apply_transform: T: expected one (4, 4) transform, got {tuple(T.shape)}")
    if not isinstance(T, jax.core.Tracer):
        _check_rigid(T, "apply_transform: T")
    _check_scale(scale)
    means, quats, scales, colors = _transform_jit(
        g.means, g.quats, g.scales, g.colors, T, scale, g.log_scales
    )
    return g.replace(means=means, quats=quats, scales=scales, colors=colors)
