"""Camera localization in a splat: :func:`localize_camera` and :func:`coarse_localize_camera`.

:func:`localize_camera` refines a camera-to-world pose ``T_WC`` so the render of the splat from
it matches a query image: Adam on the 6-vector right-perturbation tangent ``T_WC @ Exp(delta)``
(tangent order ``[v, omega]``, :mod:`splatreg.core.lie`), through the differentiable JAX
rasteriser :func:`splatreg.render.render` (exact render gradient; the API reference's gsplat is
replaced by it, so nothing here needs an optional dependency). The whole loop -- render, loss,
gradient, Adam, refolding -- is one compiled ``lax.fori_loop`` whose iteration count and refold
period are traced (only the loss-history buffer size, a power-of-two bucket, is static), so
changing ``iters`` or ``refold_every`` does not recompile.

:func:`coarse_localize_camera` gives it a prior when there is none: a look-at sphere of
candidate poses scored by the IoU of the splat's projected occupancy and the query's
foreground silhouette on a coarse grid (pinhole projection of the means only, no rasteriser),
then a few local sweeps of halving step around the best candidate and a re-centring of the
silhouette, so the seed lands inside the refine's basin rather than a full grid step away.
"""

from __future__ import annotations

import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from splatreg.core import lie
from splatreg.core.types import Gaussians, RegisterResult
from splatreg.geometry.sh import render_sh_degree
from splatreg.render.cameras import orbit_pose
from splatreg.core.validation import check_int, check_option
from splatreg.core.torch_compat import torch_compat

from splatreg.pipelines.camera_checks import (
    check_splat, as_float_rgb, frame_hw, check_frame, check_pose, check_candidates, check_positive,
)

__all__ = ["localize_camera", "coarse_localize_camera"]

_GRAD_MODES = ("fwd", "rev")
_ADAM_B1, _ADAM_B2, _ADAM_EPS = 0.9, 0.999, 1e-8
_MAX_SWEEP_POINTS = 20000
_MIN_OPACITY = 0.1


# --------------------------------------------------------------------------- localize_camera


@torch_compat
def localize_camera(splat, frame, init_T_WC, *, iters=150, lr=0.01, refold_every=40,
                    mask_to_rendered=True, huber_k=None, sh_degree=None, coarse_kwargs=None,
                    grad_mode="rev", capacity=None):
    """Localize a query camera in a splat by differentiable-render pose optimization.

    Adam (``b1 = 0.9, b2 = 0.999``) on the 6-vector tangent ``u = [v / d, omega]`` of a right
    perturbation taken at a pivot: ``T_WC = T_ref P Exp([d u_v, u_omega]) P^-1`` with ``P``
    the translation to the point at depth ``d`` on the camera's optical axis, ``d`` the median
    depth of the splat in the initial view. Rotations then turn the camera about (roughly) the
    scene point it looks at, not about its own centre, which decouples the orbit direction
    from the pan direction: from a 6.4 deg coarse seed on the asymmetric-object gate
    (32 x 24 px, defaults) the camera-centred perturbation ``T_ref Exp(delta)`` ended at 1.6
    deg after 150 steps, the pivoted one at 0.003 deg. ``lr`` is then a relative step for both
    halves: ``0.01`` is ~1 % of the depth and ~0.57 deg per step at most.

    Args:
        splat: the world-fixed :class:`~splatreg.core.types.Gaussians` (must carry
            ``colors``; opacities are logits, the :func:`splatreg.io.load_ply` convention).
        frame: a :class:`~splatreg.core.types.Frame` with ``rgb (H, W, 3)`` (floats in [0, 1],
            or integers read as ``/ 255``) and ``K (3, 3)``; optional ``mask (H, W)`` of the
            pixels to use.
        init_T_WC: ``(4, 4)`` camera-to-world prior (OpenCV camera), or ``"coarse"`` to seed
            from :func:`coarse_localize_camera` (``coarse_kwargs`` forwarded to it).
        iters: Adam steps. lr: Adam learning rate on the (distance-scaled) tangent.
        refold_every: every this many steps, fold the tangent into ``T_ref`` and reset it to
            zero (Adam's moments are kept; the pivot stays at depth ``d`` of the new pose).
        mask_to_rendered: use only pixels the splat renders (rendered depth > 0).
        huber_k: Huber threshold on each per-pixel, per-channel RGB residual; ``None``: L2.
        sh_degree: SH degree to evaluate when ``splat.colors`` are SH ``(N, K, 3)``; ``None``
            uses their full degree (the reference's "None treats them as RGB" cannot apply to
            SH-shaped colours, which :func:`splatreg.io.load_ply` returns); RGB ``(N, 3)``
            colours are used directly.
        coarse_kwargs: keywords for :func:`coarse_localize_camera` when ``init_T_WC="coarse"``.
        grad_mode: ``"rev"`` (default, ``jax.value_and_grad``: cheaper per step than
            ``"fwd"`` on CPU) or ``"fwd"`` (linearise the render once and push the 6 tangent
            basis vectors through it: no reverse pass to store).
        capacity: overlap capacity for the renderer (``None``: 2x the overlaps counted at the
            initial pose, rounded up to a :func:`~splatreg.render.capacity_bucket`).

    Returns:
        :class:`~splatreg.core.types.RegisterResult`: ``T`` the refined ``T_WC`` (float64
        numpy), the lowest-loss pose visited (normally the last); ``scale`` 1.0;
        ``converged`` when the last ``min(10, iters)`` Adam steps were each below ``1e-4``
        (radians / fractions of ``d``); ``info`` with ``mode = "camera_loc"``,
        ``loss`` (at ``T``), ``loss_history`` (numpy ``(iters + 1,)``: the loss at every
        pose visited, the initial one first), ``init_T_WC``, ``depth`` (``d``), ``iters``,
        ``capacity``, ``coarse`` (seed and score, when used) and ``timings``.

    Raises:
        ValueError: a splat without colours, a frame without ``rgb`` / ``K`` or with
            mismatched shapes, a bad ``init_T_WC`` / ``iters`` / ``lr`` / ``refold_every`` /
            ``huber_k`` / ``grad_mode``.
    """
    t0 = time.perf_counter()
    check_splat(splat, needs_colors=True)
    rgb, K, mask = check_frame(frame, needs_rgb=True)
    check_int(iters, "iters", 0)
    check_int(refold_every, "refold_every", 1)
    check_positive(lr, "lr")
    if huber_k is not None:
        check_positive(huber_k, "huber_k")
    if grad_mode not in _GRAD_MODES:
        raise ValueError(f"grad_mode: expected one of {_GRAD_MODES}, got {grad_mode!r}")
    check_option(mask_to_rendered, "mask_to_rendered", (True, False))
    coarse = None
    if isinstance(init_T_WC, str):
        if init_T_WC != "coarse":
            raise ValueError(f"init_T_WC: expected a (4, 4) pose or 'coarse', got {init_T_WC!r}")
        seed, score = coarse_localize_camera(splat, frame, return_score=True,
                                             **(coarse_kwargs or {}))
        coarse = {"T_WC": seed, "score": score}
        T0 = seed
    else:
        if coarse_kwargs:
            raise ValueError("coarse_kwargs: only used with init_T_WC='coarse'")
        T0 = check_pose(init_T_WC, "init_T_WC")
    dt = jnp.asarray(splat.means).dtype
    arrays = _render_arrays(splat, dt)
    height, width = rgb.shape[:2]
    d = _view_depth(splat, T0, K, width, height)
    if capacity is None:
        from splatreg.render import overlap_capacity

        view = (*arrays[:4], jnp.asarray(T0, dt), splat.log_scales)
        capacity = overlap_capacity([view], jnp.asarray(K, dt), width, height, near=1e-3 * d)
    cap = capacity
    sh = render_sh_degree(sh_degree, arrays[4])
    hist, steps, T_best, loss_best = _adam_kernel(
        arrays, jnp.asarray(T0, dt), jnp.asarray(rgb, dt), jnp.asarray(mask, dt),
        jnp.asarray(K, dt), jnp.asarray(d, dt), jnp.asarray(lr, dt),
        jnp.asarray(huber_k if huber_k is not None else 0.0, dt),
        jnp.asarray(1e-3 * d, dt), jnp.asarray(iters, jnp.int32),
        jnp.asarray(refold_every, jnp.int32), jnp.asarray(bool(mask_to_rendered)),
        size=_history_size(int(iters)), width=width, height=height, sh_degree=sh,
        log_scales=bool(splat.log_scales), capacity=int(cap), grad_mode=grad_mode)
    hist, steps, T_best, loss_best = jax.device_get((hist, steps, T_best, loss_best))
    hist, steps = hist[: iters + 1], steps[:iters]
    tail = steps[-min(10, len(steps)):] if len(steps) else np.zeros(0)
    info = {"mode": "camera_loc", "loss": float(loss_best), "loss_history": np.asarray(hist),
            "init_T_WC": np.asarray(T0), "depth": d, "iters": int(iters), "lr": float(lr),
            "capacity": int(cap), "grad_mode": grad_mode, "coarse": coarse,
            "timings": {"total_s": time.perf_counter() - t0}}
    converged = bool(len(tail) > 0 and np.all(tail < 1e-4))
    return RegisterResult(T=np.asarray(T_best, np.float64), scale=1.0, converged=converged,
                          info=info)


def _view_depth(splat, T_WC, K, width, height) -> float:
    """Median camera depth of the means that project into the image (the distance to the
    splat centroid when none does)."""
    m = np.asarray(splat.means, np.float64)
    p = (m - T_WC[:3, 3]) @ T_WC[:3, :3]
    z = p[:, 2]
    front = z > 0
    u = K[0, 0] * p[front, 0] / z[front] + K[0, 2]
    v = K[1, 1] * p[front, 1] / z[front] + K[1, 2]
    inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    if inside.sum() >= 10:
        return float(np.median(z[front][inside]))
    return max(float(np.linalg.norm(T_WC[:3, 3] - m.mean(0))), 1e-12)


def _render_arrays(g: Gaussians, dt):
    return tuple(jnp.asarray(a, dt) for a in (g.means, g.quats, g.scales,
                                              jnp.reshape(g.opacities, (-1,)), g.colors))


def _pixel_loss(r, k):
    """Per-pixel ``sum_c rho(r_c)``: Huber with threshold ``k``, plain ``r^2 / 2`` when
    ``k <= 0`` (``k`` traced, so both share one program)."""
    a = jnp.abs(r)
    huber = jnp.where(a <= k, 0.5 * r * r, k * (a - 0.5 * k))
    return jnp.sum(jnp.where(k > 0, huber, 0.5 * r * r), -1)


def _history_size(iters: int) -> int:
    """Static history length: the smallest 64 * 2^k holding ``iters + 1`` entries, so any
    ``iters`` up to it reuses one compiled loop (``iters`` itself is traced)."""
    n = 64
    while n < iters + 1:
        n *= 2
    return n


@partial(jax.jit, static_argnames=("size", "width", "height", "sh_degree", "log_scales",
                                   "capacity", "grad_mode"))
def _adam_kernel(arrays, T0, rgb, mask, K, d, lr, huber_k, near, iters, refold, to_rendered, *,
                 size, width, height, sh_degree, log_scales, capacity, grad_mode):
    """The compiled Adam loop (``iters``, ``refold``, ``huber_k`` (0: L2) and ``to_rendered``
    traced): ``(loss_history (size,), step sizes (size,), T_best, loss_best)``; entries past
    ``iters`` (``iters - 1`` for the steps) are NaN."""
    from splatreg.render import render

    dt = T0.dtype
    scale = jnp.concatenate([jnp.full((3,), d, dt), jnp.ones((3,), dt)])

    Tp = jnp.eye(4, dtype=dt).at[2, 3].set(d)  # the pivot, depth d on the optical axis
    Tpi = jnp.eye(4, dtype=dt).at[2, 3].set(-d)

    def pose(T_ref, u):
        return T_ref @ Tp @ lie.se3_exp(u * scale) @ Tpi

    def loss(u, T_ref):
        out = render(*arrays, pose(T_ref, u), K, width, height, sh_degree=sh_degree,
                     log_scales=log_scales, capacity=capacity, near=near)
        rendered = jax.lax.stop_gradient((out["depth"] > 0).astype(dt))
        m = mask * jnp.where(to_rendered, rendered, 1.0)
        rho = _pixel_loss(out["rgb"] - rgb, huber_k)
        return jnp.sum(m * rho) / jnp.maximum(jnp.sum(m), 1.0)

    def value_and_grad(u, T_ref):
        if grad_mode == "rev":
            return jax.value_and_grad(loss)(u, T_ref)
        val, lin = jax.linearize(lambda x: loss(x, T_ref), u)
        return val, jax.lax.map(lin, jnp.eye(6, dtype=dt))

    def step(i, c):
        T_ref, u, m, v, T_best, l_best, hist, steps = c
        val, g = value_and_grad(u, T_ref)
        better = val < l_best
        T_best = jnp.where(better, pose(T_ref, u), T_best)
        l_best = jnp.where(better, val, l_best)
        g = jnp.where(jnp.isfinite(g), g, 0.0)
        t = (i + 1).astype(dt)
        m = _ADAM_B1 * m + (1 - _ADAM_B1) * g
        v = _ADAM_B2 * v + (1 - _ADAM_B2) * g * g
        upd = lr * (m / (1 - _ADAM_B1**t)) / (jnp.sqrt(v / (1 - _ADAM_B2**t)) + _ADAM_EPS)
        upd = jnp.where(i < iters, upd, 0.0)  # the extra last pass only evaluates
        u = u - upd
        fold = (i + 1) % refold == 0
        T_ref = jnp.where(fold, pose(T_ref, u), T_ref)
        u = jnp.where(fold, jnp.zeros_like(u), u)
        hist = hist.at[i].set(val)
        steps = steps.at[i].set(jnp.where(i < iters, jnp.max(jnp.abs(upd)), jnp.nan))
        return T_ref, u, m, v, T_best, l_best, hist, steps

    z = jnp.zeros((6,), dt)
    nan = jnp.full((size,), jnp.nan, dt)
    c0 = (T0, z, z, z, T0, jnp.asarray(jnp.inf, dt), nan, nan)
    c = jax.lax.fori_loop(0, iters + 1, step, c0)
    return c[6], c[7], c[4], c[5]


# --------------------------------------------------------------------------- coarse sweep


@torch_compat
def coarse_localize_camera(splat, frame, *, candidates=None, n_az=12, n_el=5, radius=None,
                           grid=24, dilate=2, return_score=False, up=(0.0, 0.0, 1.0),
                           refine_rounds=3, fg_threshold=0.05):
    """Coarse, prior-free camera-pose seed by a project-and-compare viewpoint sweep.

    Scores candidate camera-to-world poses by the IoU of the splat's projected occupancy (its
    means with activated opacity >= 0.1, at most 20,000 of them, pinhole-projected with
    ``frame.K``) and the query's foreground silhouette, both on a ``grid``-cell-wide bitmap
    (height in proportion) and dilated by ``dilate`` cells. Without ``candidates`` the sweep is
    a look-at sphere (:func:`look_at_sphere`: ``n_az`` azimuths x ``n_el`` elevations within
    +-60 deg about ``up``) at ``radius`` around the centroid, followed by ``refine_rounds``
    local sweeps (azimuth, elevation and distance, each step halving) around the best pose and
    a re-centring that turns the camera so the two silhouettes' centroids coincide (kept only
    when it raises the IoU). With explicit ``candidates`` exactly those are scored.

    Args:
        splat: the world-fixed splat (only ``means`` and ``opacities`` are used).
        frame: needs ``K``, and ``mask`` (preferred) or ``rgb``: without a mask the
            foreground is every pixel whose colour differs from the median colour of the image
            border by more than ``fg_threshold`` (max over channels).
        candidates: ``(C, 4, 4)`` (or a list of ``(4, 4)``) poses to score instead of a sweep.
        n_az, n_el: sphere resolution. radius: sphere radius; ``None``: 2.5 x the splat's
            95th-percentile radius about its centroid (a typical object-framing distance).
        grid: bitmap width in cells (coarse on purpose). dilate: dilation radius in cells
            (0 disables it). up: world up direction of the sphere's cameras.
        refine_rounds: local sweeps after the sphere (0: return the best sphere pose).
        return_score: also return the best IoU.

    Returns:
        The best ``(4, 4)`` float64 ``T_WC``; with ``return_score`` a ``(T_WC, score)`` tuple.

    Raises:
        ValueError: a bad splat, a frame without ``K`` or without ``mask`` / ``rgb``, an empty
            silhouette, bad ``candidates`` or a non-positive count / radius.
    """
    check_splat(splat, needs_colors=False)
    _, K, _ = check_frame(frame, needs_rgb=False)
    for name, v, lo in (("n_az", n_az, 1), ("n_el", n_el, 1), ("grid", grid, 4),
                        ("dilate", dilate, 0), ("refine_rounds", refine_rounds, 0)):
        check_int(v, name, lo)
    check_option(return_score, "return_score", (True, False))
    height, width = frame_hw(frame)
    gx, gy = int(grid), max(1, int(round(grid * height / width)))
    query = _dilate_np(_query_occupancy(frame, gx, gy, fg_threshold), dilate)
    if not query.any():
        raise ValueError("frame: empty foreground silhouette (mask all False, or rgb has no "
                         "pixel away from the border colour)")
    pts = _sweep_points(splat)
    score = partial(_score_poses, pts, K, width, height, gx, gy, int(dilate), query)
    if candidates is not None:
        C = check_candidates(candidates)
        s = score(C)
        k = int(np.argmax(s))
        return (C[k], float(s[k])) if return_score else C[k]
    center = np.asarray(splat.means, np.float64).mean(0)
    if radius is None:
        radius = 2.5 * float(np.percentile(np.linalg.norm(pts - center, axis=1), 95))
    check_positive(radius, "radius")
    best = _sweep(score, center, float(radius), int(n_az), int(n_el), up, int(refine_rounds))
    T, s = _recenter(score, best, K, gx, gy, width, height, query)
    return (T, s) if return_score else T


def _sweep(score, center, radius, n_az, n_el, up, rounds):
    """Sphere sweep, then ``rounds`` local (az, el, log-distance) sweeps of halving step."""
    el_step = np.deg2rad(120.0 / max(n_el - 1, 1)) if n_el > 1 else np.deg2rad(30.0)
    az_step = 2 * np.pi / n_az
    az = 2 * np.pi * np.arange(n_az) / n_az
    el = np.zeros(1) if n_el == 1 else np.deg2rad(np.linspace(-60.0, 60.0, n_el))
    params = np.array([(a, e, np.log(radius)) for e in el for a in az])
    s = score(np.stack([orbit_pose(center, np.exp(p[2]), p[0], p[1], up) for p in params]))
    best, best_s = params[int(np.argmax(s))], float(np.max(s))
    steps = np.array([az_step / 2, el_step / 2, np.log(1.25)])
    for _ in range(rounds):
        offs = np.stack(np.meshgrid(*[np.array([-1.0, 0.0, 1.0])] * 3, indexing="ij"), -1)
        cand = best + offs.reshape(-1, 3) * steps
        cand[:, 1] = np.clip(cand[:, 1], -np.pi / 2 + 1e-3, np.pi / 2 - 1e-3)
        s = score(np.stack([orbit_pose(center, np.exp(p[2]), p[0], p[1], up) for p in cand]))
        if float(np.max(s)) >= best_s:
            best, best_s = cand[int(np.argmax(s))], float(np.max(s))
        steps = steps / 2
    return orbit_pose(center, np.exp(best[2]), best[0], best[1], up), best_s


def _recenter(score, best, K, gx, gy, width, height, query):
    """Turn the camera so the projected silhouette's centroid lands on the query's."""
    T, s = best
    for _ in range(2):
        occ = score(T[None], with_occupancy=True)[1][0]
        if not occ.any():
            break
        dq = _centroid(query) - _centroid(occ)  # cells (x, y)
        du, dv = dq[0] * width / gx, dq[1] * height / gy
        yaw = -np.arctan2(du, K[0, 0])  # turning right moves the image content left
        pitch = np.arctan2(dv, K[1, 1])
        R = np.asarray(lie.so3_exp(jnp.asarray([pitch, yaw, 0.0])), np.float64)
        T_new = T.copy()
        T_new[:3, :3] = T[:3, :3] @ R
        s_new = float(score(T_new[None])[0])
        if s_new < s:
            break
        T, s = T_new, s_new
    return T, s


def _centroid(occ):
    ys, xs = np.nonzero(occ)
    return np.array([xs.mean() + 0.5, ys.mean() + 0.5])


_BATCH = 64  # candidate poses are scored in padded batches of this size (one compile)


def _score_poses(pts, K, width, height, gx, gy, dilate, query, C, *, with_occupancy=False):
    """IoU of each pose's dilated projected occupancy with the (dilated) query, ``(C,)``; with
    ``with_occupancy`` also the undilated ``(C, gy, gx)`` occupancies."""
    C = np.asarray(C, np.float64)
    n = len(C)
    pad = -n % _BATCH
    Cp = np.concatenate([C, np.broadcast_to(C[:1], (pad, 4, 4))], 0) if pad else C
    ious, occs = [], []
    for k in range(0, len(Cp), _BATCH):
        iou, occ = _iou_kernel(jnp.asarray(pts), jnp.asarray(Cp[k:k + _BATCH]), jnp.asarray(K),
                               jnp.asarray(query), width=width, height=height, gx=gx, gy=gy,
                               dilate=dilate)
        ious.append(np.asarray(iou))
        occs.append(np.asarray(occ) if with_occupancy else None)
    iou = np.concatenate(ious)[:n]
    return (iou, np.concatenate(occs)[:n]) if with_occupancy else iou


@partial(jax.jit, static_argnames=("width", "height", "gx", "gy"))
def _occupancy(pts, C, K, width, height, gx, gy):
    """``(C, gy, gx)`` bool: cells hit by at least one point in front of each camera."""
    pts = pts.astype(C.dtype)
    K = K.astype(C.dtype)

    def one(T):
        p = (pts - T[:3, 3]) @ T[:3, :3]
        z = p[:, 2]
        ok = z > 1e-9
        zs = jnp.where(ok, z, 1.0)
        u = K[0, 0] * p[:, 0] / zs + K[0, 1] * p[:, 1] / zs + K[0, 2]
        v = K[1, 1] * p[:, 1] / zs + K[1, 2]
        cx = jnp.floor(u * gx / width).astype(jnp.int32)
        cy = jnp.floor(v * gy / height).astype(jnp.int32)
        ok = ok & (cx >= 0) & (cx < gx) & (cy >= 0) & (cy < gy)
        idx = jnp.where(ok, cy * gx + cx, gx * gy)
        return jnp.zeros((gx * gy + 1,), jnp.int32).at[idx].add(1)[:-1].reshape(gy, gx) > 0

    return jax.vmap(one)(C)


def _dilate(occ, r: int):
    if r == 0:
        return occ
    pad = jnp.pad(occ, [(0, 0)] * (occ.ndim - 2) + [(r, r), (r, r)])
    h, w = occ.shape[-2:]
    out = jnp.zeros_like(occ)
    for dy in range(2 * r + 1):
        for dx in range(2 * r + 1):
            if (dy - r) ** 2 + (dx - r) ** 2 <= r * r:
                out = out | pad[..., dy:dy + h, dx:dx + w]
    return out


def _dilate_np(occ, r: int):
    return np.asarray(_dilate(jnp.asarray(occ), int(r)))


@partial(jax.jit, static_argnames=("width", "height", "gx", "gy", "dilate"))
def _iou_kernel(pts, C, K, query, *, width, height, gx, gy, dilate):
    raw = _occupancy(pts, C, K, width, height, gx, gy)
    occ = _dilate(raw, dilate)
    inter = jnp.sum(occ & query, (-2, -1))
    union = jnp.sum(occ | query, (-2, -1))
    return inter / jnp.maximum(union, 1), raw


def _query_occupancy(frame, gx, gy, thr):
    """``(gy, gx)`` bool: cells at least 30 % foreground (mask, else off-border-colour rgb)."""
    if frame.mask is not None:
        fg = np.asarray(frame.mask) > 0.5
    else:
        rgb = as_float_rgb(frame.rgb)
        border = np.concatenate([rgb[0], rgb[-1], rgb[:, 0], rgb[:, -1]], 0)
        bg = np.median(border, 0)
        fg = np.max(np.abs(rgb - bg), -1) > thr
    h, w = fg.shape
    iy = np.minimum((np.arange(h) * gy) // h, gy - 1)
    ix = np.minimum((np.arange(w) * gx) // w, gx - 1)
    cnt = np.zeros((gy, gx))
    tot = np.zeros((gy, gx))
    np.add.at(cnt, (iy[:, None], ix[None, :]), fg.astype(float))
    np.add.at(tot, (iy[:, None], ix[None, :]), 1.0)
    return cnt / np.maximum(tot, 1) >= 0.3


def _sweep_points(splat):
    """The means of the Gaussians with activated opacity >= 0.1 (all of them when fewer than
    10 are), at most 20,000 (a fixed-seed random subset)."""
    m = np.asarray(splat.means, np.float64)
    op = 1.0 / (1.0 + np.exp(-np.asarray(splat.opacities, np.float64).reshape(-1)))
    keep = op >= _MIN_OPACITY
    pts = m[keep] if keep.sum() >= 10 else m
    if len(pts) > _MAX_SWEEP_POINTS:
        idx = np.random.default_rng(0).choice(len(pts), _MAX_SWEEP_POINTS, replace=False)
        pts = pts[np.sort(idx)]
    return pts
