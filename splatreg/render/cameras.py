"""Camera helpers shared by the photometric refine, camera localization and the previews.

Conventions are the renderer's (:mod:`splatreg.render.projection`): ``T_WC`` is the ``(4, 4)``
camera-to-world pose of an OpenCV camera (x right, y down, z forward), ``K`` the ``(3, 3)``
pinhole matrix with the principal point at ``(W / 2, H / 2)`` for a centred camera. Pose
builders are host-side numpy (float64); :func:`source_cameras` is a jit-able kernel.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from splatreg.core import lie

__all__ = ["look_at", "pinhole_intrinsics", "camera_ring", "look_at_sphere", "orbit_pose",
           "source_cameras"]

_MAX_ELEVATION_DEG = 50.0


def look_at(eye, center, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """``(4, 4)`` float64 camera-to-world pose at ``eye`` looking at ``center`` (OpenCV camera:
    x right, y down, z forward), with ``up`` pointing up in the image. When the view direction
    is (nearly) parallel to ``up``, another axis stands in for it."""
    eye, center = np.asarray(eye, np.float64), np.asarray(center, np.float64)
    f = center - eye
    n = np.linalg.norm(f)
    if not n > 0:
        raise ValueError("look_at: eye and center coincide")
    f = f / n
    for u in (np.asarray(up, np.float64), np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0])):
        r = np.cross(f, u)
        if np.linalg.norm(r) > 1e-6 * max(np.linalg.norm(u), 1e-300):
            break
    r = r / np.linalg.norm(r)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = r, np.cross(f, r), f, eye
    return T


def pinhole_intrinsics(width: int, height: int, fov_deg: float = 60.0) -> np.ndarray:
    """``(3, 3)`` float64 intrinsics with ``fov_deg`` across the larger image side, centred
    principal point (``cx = W / 2``, the renderer's pixel-centre convention)."""
    f = 0.5 * max(width, height) / np.tan(np.deg2rad(fov_deg) / 2)
    return np.array([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])


def camera_ring(center, radius: float, n_views: int, *, up=(0.0, 0.0, 1.0),
                max_elevation_deg: float = _MAX_ELEVATION_DEG) -> np.ndarray:
    """``(n_views, 4, 4)`` float64 look-at cameras around ``center`` at distance ``radius``.

    Azimuths step by the golden angle, elevations are spread evenly over
    ``[-max_elevation_deg, +max_elevation_deg]`` (a spiral band, so a few views already see the
    object from well-separated sides and from above and below).
    """
    center = np.asarray(center, np.float64)
    k = np.arange(n_views) + 0.5
    el = np.deg2rad(max_elevation_deg) * (1.0 - 2.0 * k / n_views)
    az = np.pi * (3.0 - np.sqrt(5.0)) * np.arange(n_views)
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1)
    return np.stack([look_at(center + radius * di, center, up) for di in d])


def source_cameras(T, cams):
    """Cameras that render the UNtransformed source as ``T`` (source) looks from ``cams``.

    ``T = [[s R, t], [0, 1]]`` maps source into target; ``cams (B, 4, 4)`` are target-frame
    camera-to-world poses. Returns ``(B, 4, 4)`` rigid poses ``[R^T R_WC, R^T (c - t) / s]``.
    Differentiable in ``T`` (jit / vmap safe).
    """
    s = lie.scale_of(T)
    R = T[:3, :3] / s
    t = T[:3, 3]
    Rc = jnp.einsum("ji,bjk->bik", R, cams[:, :3, :3])
    c = jnp.einsum("ji,bj->bi", R, cams[:, :3, 3] - t) / s
    top = jnp.concatenate([Rc, c[:, :, None]], -1)
    bottom = jnp.broadcast_to(jnp.asarray([0, 0, 0, 1], T.dtype), (cams.shape[0], 1, 4))
    return jnp.concatenate([top, bottom], -2)


def look_at_sphere(center, radius, n_az: int = 12, n_el: int = 5, *, up=(0.0, 0.0, 1.0),
                   max_elevation_deg: float = 60.0) -> np.ndarray:
    """``(n_az * n_el, 4, 4)`` float64 look-at ``T_WC`` on a sphere around ``center``:
    azimuths ``2 pi k / n_az``, elevations evenly over ``+-max_elevation_deg`` (0 when
    ``n_el == 1``), ``up`` up in the image."""
    az = 2 * np.pi * np.arange(n_az) / n_az
    el = (np.zeros(1) if n_el == 1 else
          np.deg2rad(np.linspace(-max_elevation_deg, max_elevation_deg, n_el)))
    return np.stack([orbit_pose(center, radius, a, e, up) for e in el for a in az])


def orbit_pose(center, dist, az, el, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Look-at ``T_WC`` at distance ``dist`` from ``center``, azimuth ``az`` and elevation ``el``
    (radians) about the ``up`` axis (azimuth 0 along ``up x e`` with ``e`` the first world axis
    not nearly parallel to ``up``)."""
    u = np.asarray(up, np.float64)
    u = u / np.linalg.norm(u)
    a = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(u, a)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    dirn = np.cos(el) * (np.cos(az) * e1 + np.sin(az) * e2) + np.sin(el) * u
    center = np.asarray(center, np.float64)
    return look_at(center + dist * dirn, center, u)
