"""EWA projection of 3D Gaussians into a pinhole camera, and view-dependent splat colours.

Camera convention (shared by every function of :mod:`splatreg.render`):

* ``T_WC`` is the ``(4, 4)`` **camera-to-world** rigid transform (``x_world = R x_cam + t``);
  the camera frame is OpenCV's: ``x`` right, ``y`` down, ``z`` forward (into the scene).
* ``K`` is the ``(3, 3)`` pinhole matrix ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]``; a camera
  point ``p`` lands at ``u = fx x/z + s y/z + cx``, ``v = fy y/z + cy``.
* Pixel ``(row i, column j)`` has its centre at ``(u, v) = (j + 0.5, i + 0.5)`` (the gsplat /
  continuous-image convention: a centred principal point is ``cx = W / 2``).

The projection is the usual EWA splatting approximation (Zwicker et al. 2002, as used by 3DGS):
``cov2d = J R_CW Sigma R_CW^T J^T + eps2d I`` with ``J`` the Jacobian of the pinhole map at the
Gaussian centre and ``Sigma = R diag(s^2) R^T``. For numerical stability the centre's ``x/z`` and
``y/z`` entering ``J`` are clamped to the view frustum widened by 15% of the image size on every
side, so Gaussians far outside the image do not get exploding footprints.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from splatreg.core.lie import quat_to_rotmat
from splatreg.geometry.sh import eval_sh

__all__ = ["Projected", "world_to_camera", "project_gaussians", "splat_colors"]

_FRUSTUM_MARGIN = 0.15


class Projected(NamedTuple):
    """Screen-space Gaussians, one row per input Gaussian.

    ``means2d (N,2)`` pixel coordinates, ``conics (N,3)`` the inverse 2D covariance as
    ``(A, B, C)`` of ``[[A, B], [B, C]]``, ``depths (N,)`` camera ``z`` of the centre,
    ``opacities (N,)`` activated opacity in ``[0, 1]``, ``extents (N,2)`` half-widths in pixels of
    the box outside which the Gaussian's alpha is below ``alpha_min``, ``valid (N,)`` bool
    (in front of ``near``, non-degenerate, opacity above ``alpha_min``).
    """

    means2d: jnp.ndarray
    conics: jnp.ndarray
    depths: jnp.ndarray
    opacities: jnp.ndarray
    extents: jnp.ndarray
    valid: jnp.ndarray


def world_to_camera(T_WC):
    """``(R_CW, t_CW)`` of the inverse of a rigid camera-to-world ``T_WC`` (``R^T``, ``-R^T t``)."""
    R = T_WC[:3, :3]
    Rt = R.T
    return Rt, -Rt @ T_WC[:3, 3]


def _covariances(quats, scales):
    """``Sigma = R diag(s^2) R^T`` per Gaussian, ``(N, 3, 3)``."""
    M = quat_to_rotmat(quats) * scales[:, None, :]
    return M @ jnp.swapaxes(M, -1, -2)


def _pinhole_jacobian(p_cam, K, width, height):
    """``(N, 2, 3)`` Jacobian of the pinhole map at the (frustum-clamped) camera points."""
    x, y, z = p_cam[:, 0], p_cam[:, 1], p_cam[:, 2]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    mx, my = _FRUSTUM_MARGIN * width / fx, _FRUSTUM_MARGIN * height / fy
    xz = jnp.clip(x / z, -cx / fx - mx, (width - cx) / fx + mx)
    yz = jnp.clip(y / z, -cy / fy - my, (height - cy) / fy + my)
    zero = jnp.zeros_like(z)
    inv_z = 1.0 / z
    # d(x/z, y/z)/d(x, y, z) at the clamped point, then the 2x2 intrinsic block (with skew)
    dn = jnp.stack(
        [jnp.stack([inv_z, zero, -xz * inv_z], -1), jnp.stack([zero, inv_z, -yz * inv_z], -1)], -2
    )
    return K[:2, :2] @ dn


def project_gaussians(means, quats, scales, opacities, T_WC, K, width, height, *,
                      near=0.01, eps2d=0.3, alpha_min=1.0 / 255.0):
    """Project Gaussians into the camera ``(T_WC, K)``; returns :class:`Projected`.

    ``scales`` are linear and ``opacities`` activated (``[0, 1]``) here; :func:`render` handles
    log-scales and logits. Invalid rows (behind ``near``, degenerate, too transparent) keep finite
    values and finite gradients (their depth is replaced by 1 before any division) and are flagged
    ``valid = False``. ``extents`` is the exact bounding box of the ellipse on which
    ``opacity * exp(-d^2 / 2) = alpha_min``, i.e. ``kappa * sqrt(cov2d_xx)``, ``kappa *
    sqrt(cov2d_yy)`` with ``kappa^2 = 2 ln(opacity / alpha_min)``.
    """
    R_CW, t_CW = world_to_camera(T_WC)
    p_cam = means @ R_CW.T + t_CW
    z = p_cam[:, 2]
    in_front = z > near
    p_safe = jnp.where(in_front[:, None], p_cam, jnp.asarray([0.0, 0.0, 1.0], p_cam.dtype))
    zs = p_safe[:, 2]
    uv = (p_safe[:, :2] / zs[:, None]) @ K[:2, :2].T + K[:2, 2]

    J = _pinhole_jacobian(p_safe, K, width, height)
    JW = J @ R_CW
    cov2d = JW @ _covariances(quats, scales) @ jnp.swapaxes(JW, -1, -2)
    a = cov2d[:, 0, 0] + eps2d
    b = cov2d[:, 0, 1]
    c = cov2d[:, 1, 1] + eps2d
    det = a * c - b * b
    ok_det = det > 0
    det_s = jnp.where(ok_det, det, 1.0)
    conics = jnp.stack([c / det_s, -b / det_s, a / det_s], -1)

    ratio = opacities / alpha_min
    visible = ratio > 1.0
    kappa = jnp.sqrt(2.0 * jnp.log(jnp.where(visible, ratio, 2.0)))
    extents = kappa[:, None] * jnp.sqrt(jnp.stack([jnp.maximum(a, 0.0), jnp.maximum(c, 0.0)], -1))
    valid = in_front & ok_det & visible
    return Projected(uv, conics, z, opacities, extents, valid)


def splat_colors(colors, means, T_WC, sh_degree=None):
    """Per-Gaussian RGB seen from the camera ``T_WC``.

    ``colors (N, 3)`` is returned as is (RGB used directly). ``colors (N, K, 3)`` are SH
    coefficients, evaluated with :func:`splatreg.geometry.sh.eval_sh` at the unit view direction
    ``(mean - camera_centre)`` in world coordinates, using the first ``(sh_degree + 1)^2``
    coefficients (all of them when ``sh_degree`` is None), then ``+ 0.5`` and clamped at 0 (the
    3DGS convention).
    """
    if colors.ndim == 2:
        return colors
    k = colors.shape[1] if sh_degree is None else (sh_degree + 1) ** 2
    d = means - T_WC[:3, 3]
    n2 = jnp.sum(d * d, -1, keepdims=True)
    tiny = jnp.finfo(d.dtype).tiny
    safe = n2 > tiny
    dirs = jnp.where(safe, d, jnp.asarray([0.0, 0.0, 1.0], d.dtype))
    dirs = dirs / jnp.sqrt(jnp.where(safe, n2, 1.0))
    return jnp.maximum(eval_sh(colors[:, :k, :], dirs) + 0.5, 0.0)
