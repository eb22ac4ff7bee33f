"""Input checks of :func:`splatreg.pipelines.camera_loc.localize_camera` and
:func:`~splatreg.pipelines.camera_loc.coarse_localize_camera`: the splat, the frame, poses and
candidate poses, positive numbers."""

from __future__ import annotations

import numpy as np

from splatreg.core.types import Frame, validate_gaussians

__all__ = ["check_splat", "as_float_rgb", "frame_hw", "check_frame", "check_pose",
           "check_candidates", "check_positive"]


def check_splat(splat, *, needs_colors: bool):
    validate_gaussians(splat, "splat")
    if needs_colors and splat.colors is None:
        raise ValueError("splat.colors: missing (None); localize_camera renders the splat and "
                         "needs (N, 3) RGB or (N, K, 3) SH colours")


def as_float_rgb(rgb):
    a = np.asarray(rgb)
    if np.issubdtype(a.dtype, np.integer):
        return a.astype(np.float64) / 255.0
    return a.astype(np.float64)


def frame_hw(frame):
    if frame.rgb is not None:
        return tuple(np.shape(frame.rgb)[:2])
    return tuple(np.shape(frame.mask)[:2])


def check_frame(frame, *, needs_rgb: bool):
    """``(rgb float (H, W, 3) or None, K (3, 3) float64, mask float (H, W))``."""
    if not isinstance(frame, Frame):
        raise ValueError(f"frame: expected a splatreg Frame, got {type(frame).__name__}")
    if frame.K is None:
        raise ValueError("frame.K: missing (None); (3, 3) pinhole intrinsics are required")
    K = np.asarray(frame.K, np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or not (K[0, 0] > 0 and K[1, 1] > 0):
        raise ValueError(f"frame.K: expected finite (3, 3) intrinsics with fx, fy > 0, "
                         f"got shape {K.shape}")
    if frame.rgb is None and (needs_rgb or frame.mask is None):
        raise ValueError("frame.rgb: missing (None); an (H, W, 3) query image is required"
                         + ("" if needs_rgb else " when frame.mask is not given"))
    rgb = None
    if frame.rgb is not None:
        rgb = as_float_rgb(frame.rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or min(rgb.shape[:2]) < 1:
            raise ValueError(f"frame.rgb: expected (H, W, 3), got shape {rgb.shape}")
        if not np.all(np.isfinite(rgb)):
            raise ValueError("frame.rgb: contains non-finite values")
    hw = frame_hw(frame)
    if frame.mask is None:
        mask = np.ones(hw)
    else:
        mask = np.asarray(frame.mask, np.float64)
        if mask.shape != hw:
            raise ValueError(f"frame.mask: expected shape {hw} (the image's), got {mask.shape}")
    return rgb, K, mask


def check_pose(T, name):
    M = np.asarray(T, np.float64) if not isinstance(T, str) else None
    if M is None or M.shape != (4, 4) or not np.all(np.isfinite(M)):
        raise ValueError(f"{name}: expected a finite (4, 4) camera-to-world pose, got "
                         f"{np.shape(T) if M is not None else T!r}")
    R = M[:3, :3]
    if (not np.allclose(M[3], [0, 0, 0, 1], atol=1e-6)
            or not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) <= 0):
        raise ValueError(f"{name}: not a rigid transform (rotation block must be orthonormal "
                         f"with det +1, bottom row [0, 0, 0, 1])")
    return M


def check_candidates(candidates):
    try:
        C = np.asarray(candidates, np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"candidates: not an array of (4, 4) poses ({e})") from e
    if C.ndim == 2:
        C = C[None]
    if C.ndim != 3 or C.shape[1:] != (4, 4) or len(C) == 0:
        raise ValueError(f"candidates: expected (C, 4, 4) poses, got shape {C.shape}")
    for i in range(len(C)):
        check_pose(C[i], f"candidates[{i}]")
    return C


def check_positive(v, name):
    try:
        ok = bool(np.isfinite(float(v)) and float(v) > 0)
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"{name}: expected a positive number, got {v!r}")
