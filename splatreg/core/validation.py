"""Input checks shared by the shell: option strings, point clouds as splats, degenerate geometry.

* :func:`check_option` raises :class:`ValueError` naming the parameter, the valid choices and
  the value given.
* :func:`points_as_gaussians` turns a plain ``(N, 3)`` point array into a splat of isotropic
  Gaussians sized from the point spacing (how ``register`` / ``merge`` accept point clouds).
* :func:`degenerate_reason` says why a registration result cannot be trusted (too few distinct
  points, collinear points, a rank-deficient normal matrix) or returns ``None``;
  :func:`flag_degenerate` applies it to a :class:`~splatreg.core.types.RegisterResult`
  (``converged`` and ``info["converged"]`` False, ``info["degenerate"]`` the reason).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from splatreg.core.device import to_device
from splatreg.core.types import (
    Frame, Gaussians, RegisterResult, validate_points, validate_transform,
)

__all__ = ["INIT_MODES", "check_option", "is_point_array", "points_as_gaussians", "point_spacing",
           "geometry_degeneracy", "degenerate_reason", "flag_degenerate", "check_int",
           "as_positive_int", "points_of", "host_points", "mask_of", "initial_pose",
           "check_max_iters"]

# The string forms of ``init`` that ``register`` accepts (the API reference's list).
INIT_MODES = ("fast", "global", "features", "robust", "learned")
# The second principal extent of a cloud below this fraction of the first: collinear points.
_COLLINEAR_RATIO = 1e-5


def check_option(value, name: str, choices) -> None:
    """Raise ``ValueError`` unless ``value`` is one of ``choices`` (compared with ``==``)."""
    choices = tuple(choices)
    if not any(_same(value, c) for c in choices):
        raise ValueError(f"{name}: expected one of {', '.join(map(repr, choices))}, "
                         f"got {value!r}")


def _same(value, choice) -> bool:
    if choice is None:
        return value is None
    if isinstance(choice, bool):
        return isinstance(value, (bool, np.bool_)) and bool(value) is choice
    return type(value) is type(choice) and value == choice


# --------------------------------------------------------------------------- point clouds


def is_point_array(x) -> bool:
    """Whether ``x`` is a plain ``(N, 3)`` array (NumPy / JAX), i.e. a point cloud."""
    if isinstance(x, (Gaussians, Frame)) or not hasattr(x, "shape") or not hasattr(x, "dtype"):
        return False
    return len(x.shape) == 2 and x.shape[-1] == 3


def point_spacing(p: np.ndarray, m: int = 1024) -> float:
    """Median nearest-neighbour distance of ``p`` from an evenly strided ``m``-point subsample
    (host brute force), scaled by ``sqrt(m / N)``: the spacing of a surface sampling shrinks
    like ``N^-1/2``. ``0.0`` for fewer than two points."""
    p = np.asarray(p, np.float64)
    q = p if len(p) <= m else p[np.linspace(0, len(p) - 1, m).round().astype(np.int64)]
    if len(q) < 2:
        return 0.0
    d2 = np.sum((q[:, None, :] - q[None, :, :]) ** 2, -1)
    np.fill_diagonal(d2, np.inf)
    d = np.sqrt(d2.min(1))
    return float(np.median(d) * np.sqrt(len(q) / len(p)))


def points_as_gaussians(points, name: str = "points", dtype=None) -> Gaussians:
    """A splat of isotropic Gaussians at ``points`` (``(N, 3)``, N >= 1): radius half the
    median point spacing (a thousandth of the extent, or 1e-3, when the spacing is 0), identity
    rotations, zero-logit opacities, no colours; in ``dtype`` (default: that of ``points``)."""
    pts = validate_points(points, name, allow_empty=False)
    host = np.asarray(pts)
    sp = point_spacing(host)
    extent = float(np.ptp(host, axis=0).max())
    s = 0.5 * sp if sp > 0 else (1e-3 * extent if extent > 0 else 1e-3)
    pts = jnp.asarray(pts) if dtype is None else jnp.asarray(pts, dtype)
    n, dt = host.shape[0], pts.dtype
    return Gaussians(pts, jnp.tile(jnp.asarray([1, 0, 0, 0], dt), (n, 1)),
                     jnp.full((n, 3), s, dt), jnp.zeros((n,), dt))


# --------------------------------------------------------------------------- degeneracy


def geometry_degeneracy(points, name: str) -> str | None:
    """Why ``points`` cannot fix a rigid pose, or ``None``: a single point, all points
    coincident (within round-off), or all collinear (rotation about the line is free)."""
    p = np.asarray(points, np.float64)
    n = p.shape[0]
    if n == 1:
        return f"{name} has a single point; a pose needs at least 3 non-collinear points"
    eps = np.finfo(np.asarray(points).dtype).eps if np.issubdtype(
        np.asarray(points).dtype, np.floating) else np.finfo(np.float64).eps
    floor = 16 * eps * max(float(np.abs(p).max(initial=0.0)), 1e-300)
    c = p - p.mean(0)
    ext = np.sqrt(np.clip(np.linalg.eigvalsh(c.T @ c / n)[::-1], 0.0, None))
    if ext[0] <= floor:
        return f"all {n} points of {name} coincide; a pose needs at least 3 distinct points"
    if ext[1] <= max(_COLLINEAR_RATIO * ext[0], floor):
        return (f"all {n} points of {name} are collinear; the rotation about their line is "
                "undetermined")
    return None


def _cloud(x):
    if isinstance(x, Gaussians):
        return x.means
    if isinstance(x, Frame):
        return x.point_cloud
    return None


def degenerate_reason(target, source, info: dict) -> str | None:
    """Why a registration of ``source`` onto ``target`` is not determined by the data, or
    ``None``. Checks each cloud's geometry (:func:`geometry_degeneracy`), then the solve's
    normal matrix: ``info["covariance"] is None`` next to an ``info["information"]`` means
    ``J^T W J`` was singular or ill-conditioned at the optimum."""
    for x, name in ((source, "source"), (target, "target")):
        pts = _cloud(x)
        if pts is not None and np.shape(pts)[0] > 0:
            why = geometry_degeneracy(pts, name)
            if why is not None:
                return why
    if "information" in info and info.get("covariance", 0) is None:
        return ("the normal matrix J^T W J is rank-deficient at the solution; the data does not "
                "constrain every degree of freedom of the pose")
    return None


def flag_degenerate(res: RegisterResult, target, source) -> RegisterResult:
    """``res`` with ``converged=False`` and ``info["degenerate"]`` (the reason) when
    :func:`degenerate_reason` finds one; ``res`` itself otherwise."""
    why = degenerate_reason(target, source, res.info)
    if why is None:
        return res
    info = dict(res.info, degenerate=why, converged=False)
    return dataclasses.replace(res, converged=False, info=info)


def check_int(v, name: str, lo: int) -> None:
    """``ValueError`` naming ``name`` unless ``v`` is an int (not a bool) ``>= lo``."""
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)) or v < lo:
        raise ValueError(f"{name}: expected an int >= {lo}, got {v!r}")


def as_positive_int(x, name: str) -> int:
    """A concrete positive Python int from ``x`` (an integral number; ``ValueError`` naming
    ``name`` otherwise)."""
    try:
        ok = not isinstance(x, (bool, np.bool_)) and int(x) == x and int(x) >= 1
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"{name}: expected a positive integer, got {x!r}")
    return int(x)


def points_of(x, name: str):
    """``(N, 3)`` points of a ``Gaussians`` (means), a ``Frame`` (point_cloud) or an array,
    validated (``ValueError`` naming ``name``) and on the device."""
    return jnp.asarray(host_points(x, f"{name} points"))


def host_points(x, name: str, min_points: int = 1):
    """The validated ``(N, 3)`` points (at least ``min_points``) of a ``Gaussians`` (means), a
    ``Frame`` (point_cloud), an array or a torch tensor, as they are (a torch tensor as host
    numpy)."""
    if isinstance(x, Gaussians):
        x = x.means
    elif isinstance(x, Frame):
        if x.point_cloud is None:
            raise ValueError(f"{name}: the Frame has no point_cloud (these points are needed)")
        x = x.point_cloud
    elif hasattr(x, "detach") and hasattr(x, "cpu"):
        x = x.detach().cpu().numpy()
    elif not hasattr(x, "shape"):
        x = np.asarray(x)
    pts = validate_points(x, name, allow_empty=False)
    if pts.shape[0] < min_points:
        raise ValueError(f"{name}: need at least {min_points} points, got {pts.shape[0]}")
    return pts


def mask_of(mask, n: int, name: str):
    """A boolean ``(n,)`` validity mask (all True for ``None``); ``ValueError`` on a bad shape."""
    if mask is None:
        return to_device(np.ones((n,), bool))
    if np.shape(mask) != (n,):
        raise ValueError(f"{name}: expected shape ({n},), got {tuple(np.shape(mask))}")
    return to_device(mask, bool)


def initial_pose(T0, dtype):
    """``T0`` (``None`` -> identity) validated as a finite ``(4, 4)`` and cast to ``dtype``."""
    if T0 is None:
        return jnp.eye(4, dtype=dtype)
    T0 = validate_transform(T0 if hasattr(T0, "shape") else np.asarray(T0), "T0")
    if tuple(T0.shape) != (4, 4):
        raise ValueError(f"T0: expected a single (4, 4) transform, got shape {tuple(T0.shape)}")
    return jnp.asarray(T0, dtype)


def check_max_iters(max_iters, default: int) -> int:
    """``max_iters`` as an int ``>= 0`` (``None`` -> ``default``); ``ValueError`` otherwise."""
    if max_iters is None:
        return default
    if isinstance(max_iters, bool) or not hasattr(max_iters, "__index__") or max_iters < 0:
        raise ValueError(f"max_iters: expected an int >= 0 or None, got {max_iters!r}")
    return int(max_iters)
