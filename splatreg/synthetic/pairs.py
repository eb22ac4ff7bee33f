"""Registration pairs with known ground truth: transforms, degradations and pose error.

``T_gt`` always maps SOURCE points into the TARGET frame (``register(target, source).T``).
"""

from __future__ import annotations

import numpy as np

from splatreg.core import lie
from splatreg.core.types import Gaussians, validate_gaussians, validate_transform
from splatreg.synthetic.primitives import _rng, _streams, _unit, rotation_matrix
from splatreg.synthetic.shapes import (
    SH_C0, _check_count, _to_jnp, get_shape, splat_from_surface,
)

__all__ = [
    "make_transform_gt", "transform_gaussians", "add_noise", "add_outliers", "crop",
    "make_pair", "split_pair", "pose_error", "perturb_pose",
]

# --------------------------------------------------------------------------- pair helpers


def _np(a):
    return np.asarray(a, np.float64)


def _rebuild(g: Gaussians, means=None, quats=None, scales=None) -> Gaussians:
    dt = np.asarray(g.means).dtype
    ch = {k: _to_jnp(v, dt) for k, v in (("means", means), ("quats", quats), ("scales", scales))
          if v is not None}
    return g.replace(**ch)


def make_transform_gt(R, translation, scale: float = 1.0) -> np.ndarray:
    """``[[s R, t], [0, 1]]`` as a float64 ``(4, 4)`` numpy array."""
    T = np.eye(4)
    T[:3, :3] = float(scale) * _np(R)
    T[:3, 3] = _np(translation).reshape(3)
    return T


def transform_gaussians(g: Gaussians, T) -> Gaussians:
    """Apply an SE(3)/Sim(3) ``T`` to a splat: means (``s R p + t``, in float64), quats
    (``q_R * q``), scales (times ``s``, or plus ``log s`` for log-scales).

    Colours are unchanged, which is exact for RGB and for this module's SH (higher bands zero);
    for general SH use :func:`splatreg.geometry.transform.apply_transform`, which also rotates the bands.
    """
    g = validate_gaussians(g)
    T = _np(validate_transform(T))
    s = lie.host_scale(T)
    if not s > 0:
        raise ValueError(f"T: rotation block has non-positive determinant ({s**3:.3g})")
    R = T[:3, :3] / s
    w, x, y, z = _quat_of(R)
    left = np.array([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]])
    quats = _np(g.quats) @ left.T  # Hamilton product q_R * q, row-wise
    scales = _np(g.scales) + np.log(s) if g.log_scales else _np(g.scales) * s
    return _rebuild(g, _np(g.means) @ (s * R).T + T[:3, 3], quats, scales)


def _quat_of(R) -> np.ndarray:
    """wxyz quaternion (``w >= 0``) of one rotation: top eigenvector of Bar-Itzhack's K.

    Host-side numpy twin of :func:`splatreg.core.lie.rotmat_to_quat`: eager ``jax.numpy``
    recompiles for every new array shape, which would dominate a data generator's run time.
    """
    K = np.array([
        [R[0, 0] + R[1, 1] + R[2, 2], R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]],
        [R[2, 1] - R[1, 2], R[0, 0] - R[1, 1] - R[2, 2], R[0, 1] + R[1, 0], R[0, 2] + R[2, 0]],
        [R[0, 2] - R[2, 0], R[0, 1] + R[1, 0], R[1, 1] - R[0, 0] - R[2, 2], R[1, 2] + R[2, 1]],
        [R[1, 0] - R[0, 1], R[0, 2] + R[2, 0], R[1, 2] + R[2, 1], R[2, 2] - R[0, 0] - R[1, 1]],
    ]) / 3.0
    q = np.linalg.eigh(K)[1][:, -1]
    return q if q[0] >= 0 else -q


def _take(g: Gaussians, idx) -> Gaussians:
    """Rows ``idx`` of every field, gathered in numpy (no per-shape jax compile)."""

    def take(a):
        return None if a is None else _to_jnp(np.asarray(a)[idx], np.asarray(a).dtype)

    extras = None if g.extras is None else {k: take(v) for k, v in g.extras.items()}
    return Gaussians(take(g.means), take(g.quats), take(g.scales),
                     take(g.opacities), take(g.colors), g.log_scales, extras)


def _bbox_diag(g: Gaussians) -> float:
    m = _np(g.means)
    return float(np.linalg.norm(m.max(0) - m.min(0)))


def _check_frac(frac, name, hi_open=True) -> float:
    f = float(frac)
    if not (0.0 <= f < 1.0 if hi_open else 0.0 <= f <= 1.0):
        raise ValueError(f"{name}: expected a fraction in [0, 1), got {frac!r}")
    return f


def add_noise(g: Gaussians, sigma: float, seed=0) -> Gaussians:
    """Isotropic Gaussian position noise of standard deviation ``sigma`` (splat units)."""
    g = validate_gaussians(g)
    if not float(sigma) >= 0:
        raise ValueError(f"sigma: expected >= 0, got {sigma!r}")
    m = _np(g.means)
    return _rebuild(g, means=m + float(sigma) * _rng(seed).normal(size=m.shape))


def add_outliers(g: Gaussians, frac: float, seed=0, *, return_mask=False):
    """Add uniform outliers in the bbox (grown 10 %) so they make ``frac`` of the result.

    ``k = round(frac * N / (1 - frac))`` Gaussians with random orientation, the median scale,
    median opacity and random colours are inserted at random rows; ``extras`` are dropped. With
    ``return_mask`` also returns the boolean ``(N + k,)`` outlier mask.
    """
    g = validate_gaussians(g)
    frac = _check_frac(frac, "frac")
    rng, n = _rng(seed), len(g)
    k = int(round(frac * n / (1.0 - frac)))
    m = _np(g.means)
    lo, hi = m.min(0), m.max(0)
    pad = 0.05 * (hi - lo)
    out_c = None if g.colors is None else _outlier_colors(_np(g.colors), k, rng)
    out = Gaussians(
        means=rng.uniform(lo - pad, hi + pad, size=(k, 3)), quats=_unit(rng.normal(size=(k, 4))),
        scales=np.broadcast_to(np.median(_np(g.scales), 0), (k, 3)),
        opacities=np.full(k, np.median(_np(g.opacities))), colors=out_c, log_scales=g.log_scales,
    )
    perm = rng.permutation(n + k)
    mask = perm >= n
    dt = np.asarray(g.means).dtype

    def cat(a, b):
        return None if a is None else _to_jnp(np.concatenate([_np(a), _np(b)])[perm], dt)

    res = Gaussians(cat(g.means, out.means), cat(g.quats, out.quats), cat(g.scales, out.scales),
                    cat(np.reshape(_np(g.opacities), -1), out.opacities), cat(g.colors, out.colors),
                    g.log_scales, None)
    return (res, mask) if return_mask else res


def _outlier_colors(c, k, rng):
    rgb = rng.random((k, 3))
    if c.ndim == 2:
        return rgb
    sh = np.zeros((k,) + c.shape[1:])
    sh[:, 0] = (rgb - 0.5) / SH_C0
    return sh


def crop(g: Gaussians, frac: float, seed=0, *, direction=None, return_mask=False):
    """Remove ``floor(frac * N)`` Gaussians by a plane cut: those furthest along ``direction``
    (a unit 3-vector; a seeded uniform random one when ``None``). With ``return_mask`` also
    returns the boolean ``(N,)`` keep mask."""
    g = validate_gaussians(g)
    frac = _check_frac(frac, "frac")
    d = _unit(_rng(seed).normal(size=3)) if direction is None else _np(direction).reshape(-1)
    if d.shape != (3,) or not np.linalg.norm(d) > 0:
        raise ValueError(f"direction: expected a non-zero 3-vector, got {np.asarray(direction)}")
    proj = _np(g.means) @ _unit(d)
    n_cut = int(np.floor(frac * len(g)))
    keep = np.ones(len(g), bool)
    keep[np.argsort(proj, kind="stable")[len(g) - n_cut:]] = False
    res = _take(g, np.flatnonzero(keep))
    return (res, keep) if return_mask else res


_crop = crop  # make_pair's ``crop`` argument shadows the function


def _check_transform_args(transform, scale):
    if transform not in ("se3", "sim3"):
        raise ValueError(f"transform: expected 'se3' or 'sim3', got {transform!r}")
    if not float(scale) > 0:
        raise ValueError(f"scale: expected > 0, got {scale!r}")
    if transform == "se3" and float(scale) != 1.0:
        raise ValueError(f"scale: {scale!r} needs transform='sim3' (se3 has no scale)")


def _check_rotation(R, name):
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or not np.linalg.det(R) > 0:
        raise ValueError(f"{name}: not a rotation (R R^T != I or det(R) <= 0)")
    return R


def _resolve_T(rotation_deg, translation, scale, transform, rng_axis, rng_t, diag):
    """``T_gt`` from make_pair's rotation / translation / scale arguments."""
    _check_transform_args(transform, scale)
    r = _np(rotation_deg)
    if r.shape == (4, 4):
        if translation is not None or float(scale) != 1.0:
            raise ValueError("rotation_deg: a 4x4 transform already fixes translation and scale")
        s = lie.host_scale(r)
        if transform == "se3" and not abs(s - 1.0) < 1e-6:
            raise ValueError(f"rotation_deg: the 4x4 has scale {s:.6g}; use transform='sim3'")
        if not s > 0 or not np.allclose(r[3], [0, 0, 0, 1]):
            raise ValueError("rotation_deg: the 4x4 is not an SE(3)/Sim(3) matrix")
        _check_rotation(r[:3, :3] / s, "rotation_deg")
        return r.copy()
    if r.shape == ():
        R = rotation_matrix(_unit(rng_axis.normal(size=3)), float(r))
    elif r.shape == (3,):
        R = np.eye(3) if not np.any(r) else rotation_matrix(r, np.linalg.norm(r))
    elif r.shape == (3, 3):
        R = _check_rotation(r, "rotation_deg")
    else:
        raise ValueError(f"rotation_deg: expected a scalar, (3,), (3, 3) or (4, 4), got {r.shape}")
    t = 0.1 * diag * _unit(rng_t.normal(size=3)) if translation is None else translation
    if np.shape(t) != (3,):
        raise ValueError(f"translation: expected a 3-vector, got shape {np.shape(t)}")
    return make_transform_gt(R, t, scale)


def _source_base(shape, target, n_source, resample, rng_sample, rng_splat, sh_degree, dtype):
    """The source before transform: a fresh surface sampling, or rows of ``target``."""
    if resample:
        n = len(target) if n_source is None else _check_count(n_source, "n_source")
        return splat_from_surface(shape.sample(n, rng_sample), seed=rng_splat,
                                  sh_degree=sh_degree, dtype=dtype)
    if n_source is None:
        return target
    n = _check_count(n_source, "n_source")
    if n > len(target):
        raise ValueError(f"n_source: {n} exceeds the target's {len(target)} Gaussians "
                         f"(resample=False takes a subset of the target)")
    return _take(target, np.sort(rng_sample.choice(len(target), n, replace=False)))


def make_pair(shape="asymmetric", n_target: int = 20000, n_source=None, *, rotation_deg=30.0,
              translation=None, scale: float = 1.0, noise: float = 0.0, outliers: float = 0.0,
              crop: float = 0.0, resample=None, transform: str = "se3", seed=0,
              sh_degree=None, dtype=np.float32):
    """A registration pair with known ground truth: ``(target, source, T_gt)``.

    ``T_gt`` (float64 numpy ``(4, 4)``, ``[[s R, t], [0, 1]]``) maps SOURCE points into the TARGET
    frame, i.e. what ``register(target, source).T`` should return: the source is ``T_gt^-1``
    applied to a degraded copy of the target surface.

    Args:
        shape: a name in :data:`SHAPE_NAMES`, a :class:`Shape`, or a ``Gaussians`` (a real splat:
            it becomes the target as is, and the source is built from its rows).
        n_target: target Gaussians (ignored for a ``Gaussians`` shape).
        n_source: source Gaussians before crop/outliers (default: as many as the target).
        rotation_deg: angle in degrees about a seeded random axis; or a ``(3,)`` axis scaled by
            the angle in degrees; or a ``(3, 3)`` rotation; or a full ``(4, 4)`` ``T_gt``.
        translation: ``t`` of ``T_gt``; ``None`` draws a random direction of length 0.1 x the
            target's bbox diagonal.
        scale: ``s`` of ``T_gt``; anything but 1 needs ``transform="sim3"``.
        noise: position noise std as a fraction of the target's bbox diagonal.
        outliers: fraction of the final source that are uniform outliers (:func:`add_outliers`).
        crop: fraction of the source removed by a random plane cut (:func:`crop`).
        resample: ``True`` (default for shapes) draws an independent surface sampling for the
            source; ``False`` (the only choice, and default, for a ``Gaussians``) reuses the
            target's Gaussians (a random subset of ``n_source`` when given).
        transform: ``"se3"`` or ``"sim3"``.
        seed: int / Generator / JAX key; each step uses its own derived stream.
        sh_degree, dtype: as in :func:`splat_from_surface`.
    """
    streams = _streams(seed, 9)
    if isinstance(shape, Gaussians):
        if resample:
            raise ValueError("resample: a Gaussians cannot be resampled; pass resample=False "
                             "or a procedural shape name")
        target, shp, resample = validate_gaussians(shape, "shape"), None, False
    else:
        shp, resample = get_shape(shape), True if resample is None else bool(resample)
        target = splat_from_surface(shp.sample(_check_count(n_target, "n_target"), streams[0]),
                                    seed=streams[1], sh_degree=sh_degree, dtype=dtype)
    diag = _bbox_diag(target)
    T_gt = _resolve_T(rotation_deg, translation, scale, transform, streams[2], streams[3], diag)
    src = _source_base(shp, target, n_source, resample, streams[4], streams[5], sh_degree, dtype)
    if crop:
        src = _crop(src, crop, streams[6])
    if noise:
        src = add_noise(src, float(noise) * diag, streams[7])
    if outliers:
        src = add_outliers(src, outliers, streams[8])
    return target, transform_gaussians(src, np.linalg.inv(T_gt)), T_gt


def split_pair(g: Gaussians, keep: float = 0.7, *, rotation_deg=None, translation=None,
               noise: float = 0.0, outliers: float = 0.0, seed=0):
    """Two partial captures of one splat with known ground truth: ``(target, source, T_gt)``.

    The splat's rows are split at random into two disjoint halves (so no Gaussian is in both,
    as in two captures of one scene); along a seeded random direction the target half keeps its
    rows below the ``keep`` quantile and the source half those above the ``1 - keep`` quantile,
    so the two overlap on the middle ``2 keep - 1`` of the object (``(2 keep - 1) / keep`` of
    each crop: 0.57 at the default 0.7). ``noise`` (a fraction of the bbox diagonal) and
    ``outliers`` degrade the source as in :func:`make_pair`; ``rotation_deg`` is as there, with
    ``None`` drawing a uniform random rotation; ``T_gt`` maps source points into the target.
    """
    g = validate_gaussians(g, "g")
    keep = _check_frac(keep, "keep")
    if not keep > 0.5:
        raise ValueError(f"keep: expected in (0.5, 1) so the crops overlap, got {keep!r}")
    st = _streams(seed, 7)
    d = _unit(st[0].normal(size=3))
    order = st[1].permutation(len(g))
    halves = np.sort(order[: len(g) // 2]), np.sort(order[len(g) // 2:])
    proj = _np(g.means) @ d
    lo, hi = np.quantile(proj, [1.0 - keep, keep])
    tgt = _take(g, halves[0][proj[halves[0]] <= hi])
    src = _take(g, halves[1][proj[halves[1]] >= lo])
    diag = _bbox_diag(g)
    if rotation_deg is None:
        rotation_deg = np.asarray(lie.quat_to_rotmat(_unit(st[2].normal(size=4))), np.float64)
    T_gt = _resolve_T(rotation_deg, translation, 1.0, "se3", st[3], st[4], diag)
    if noise:
        src = add_noise(src, float(noise) * diag, st[5])
    if outliers:
        src = add_outliers(src, outliers, st[6])
    return tgt, transform_gaussians(src, np.linalg.inv(T_gt)), T_gt


def perturb_pose(T, rotation_deg=(5.0, 15.0), translation=(0.005, 0.01), seed=0) -> np.ndarray:
    """``Delta @ T``: a start off the truth ``T`` by an angle drawn uniformly from
    ``rotation_deg`` about a random axis and a distance drawn from ``translation`` (the
    caller's units) in a random direction, float64 ``(4, 4)`` (seeded; ``np.random``)."""
    rng = np.random.default_rng(seed)
    axis, direction = rng.normal(size=3), rng.normal(size=3)
    delta = np.eye(4)
    delta[:3, :3] = rotation_matrix(axis, rng.uniform(*rotation_deg))
    delta[:3, 3] = rng.uniform(*translation) * direction / np.linalg.norm(direction)
    return delta @ np.asarray(T, np.float64)


def pose_error(T_est, T_gt) -> dict:
    """Error of an estimated SE(3)/Sim(3) against the truth, both ``[[s R, t], [0, 1]]``.

    Returns ``{"rot_deg": angle of R_est R_gt^T in degrees, "trans": ||t_est - t_gt|| (target
    units), "scale_err": |s_est / s_gt - 1|}`` as Python floats.
    """
    A, B = _np(validate_transform(np.asarray(T_est), "T_est")), _np(validate_transform(
        np.asarray(T_gt), "T_gt"))
    sa, sb = lie.host_scale(A), lie.host_scale(B)
    dR = (A[:3, :3] / sa) @ (B[:3, :3] / sb).T
    sin = 0.5 * np.linalg.norm([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]])
    return {"rot_deg": float(np.degrees(np.arctan2(sin, (np.trace(dR) - 1.0) / 2.0))),
            "trans": float(np.linalg.norm(A[:3, 3] - B[:3, 3])),
            "scale_err": float(abs(sa / sb - 1.0))}
