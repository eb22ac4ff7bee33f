"""Photometric splat-vs-splat refinement: :class:`Photometric` and :func:`refine_photometric`.

The opt-in second stage of ``register(..., refine="photometric")`` (PhotoReg-style, arXiv
2410.05044, adapted splat-vs-splat so no real images are needed). Both splats are rendered from
the same synthetic cameras around the target; the residual compares the renders and a short
Levenberg-Marquardt polishes the pose the geometric solve left.

* **Cameras** (:func:`camera_ring`): ``n_views`` look-at cameras spread over a band of the sphere
  (a golden-angle spiral, elevations within +-50 deg) around the target centroid at ``radius``
  (default ``radius_mult`` x the target's 95th-percentile radius), ``fov_deg`` field of view.
* **The pose enters through the cameras only.** Rendering ``T`` (source) from ``T_WC`` equals
  rendering the untouched source from the rigid camera ``[R^T R_WC, R^T (c - t) / s]`` for
  ``T = [[s R, t], [0, 1]]`` (a similarity applied to the whole scene about the camera leaves
  the image unchanged). No splat array is transformed per iteration, and SH colours are
  evaluated in the source frame, so they turn with the splat for free.
* **Residual rows** (dim 1): ``(1 - w) (a S + b A - T)`` for every pixel and channel of every view
  (``S`` / ``T`` the blurred source / target renders, ``w = dssim_weight``), then ``3 w D`` with
  ``D = (1 - SSIM) / 2`` (Gaussian window, sigma 1.5 px) per pixel. The solver applies a
  :class:`Charbonnier` kernel (smooth L1, scale 0.01) through IRLS, so the cost is
  ``~ 0.01 * 3 N [(1 - w) mean |S - T| + w mean D]``: L1 + D-SSIM as in 3DGS (``w = 0.2`` by
  default, 3DGS's weight).
* **Exposure** (``exposure=True``): a per-pair, per-channel affine ``c -> a c + b`` of the
  source splat's colours, i.e. ``S -> a S + b A`` on its render (``A`` its alpha, so empty
  pixels stay empty), fitted in closed form (:func:`~splatreg.residuals.image_ops.fit_exposure`,
  ridge 1e-4 towards ``(1, 0)``) over the pixels both renders cover, refitted at every
  evaluation and differentiated through (variable projection).
* **Coarse-to-fine ladder** (``ladder=(4, 2, 1)``): each factor ``f`` is an image-pyramid level
  realised as a Gaussian blur of ``sigma = f / 2`` px of both renders at the render resolution
  (none for ``f = 1``), so every level reuses one compiled program (a true resolution pyramid
  would compile once per level, which dominates a short refine on CPU). ``max_iters`` is split
  evenly over the levels.
* **Jacobian** (``jac_mode``): ``"fwd"`` (default) linearises the render once
  (``jax.linearize``) and pushes the 6 / 7 tangent basis vectors through it one after another
  (``lax.map``), which keeps the rasteriser's early-exit skips; ``"vmap"`` is ``jax.jacfwd``
  (all tangents batched; the skips become selects, usually slower on CPU). There is no
  reverse-mode option: a Gauss-Newton step needs the full ``(rows x dof)`` Jacobian, which
  reverse mode would build one row at a time.

The default renderer is :func:`splatreg.render.render` (pure JAX, always available), so the
``ImportError`` for a missing gsplat that the API reference describes cannot occur here;
``render_fn`` plugs in another one (see :func:`refine_photometric`).
"""

from __future__ import annotations

import inspect
import time
from typing import Any, Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from splatreg.core import lie
from splatreg.core.types import Gaussians, validate_gaussians, validate_transform
from splatreg.cameras import camera_ring, pinhole_intrinsics, source_cameras
from splatreg.residuals.base import PreparedResidual, RobustKernel, Rows, dof_of
from splatreg.residuals._photometric_lm import solve_ladder
from splatreg.residuals.image_ops import dssim_map, fit_exposure, gaussian_blur

__all__ = ["Photometric", "PhotometricState", "Charbonnier", "refine_photometric",
           "validate_refine_inputs", "ring_for"]

_JAC_MODES = ("fwd", "vmap")
_STEP_TOL = 1e-3  # "converged": the next proposed step is below 1e-3 (rad + unit-radius length)


# --------------------------------------------------------------------------- cameras


def ring_for(target, n_views, width, height, radius=None, radius_mult=2.5, fov_deg=60.0):
    """``(cams (n_views, 4, 4), K (3, 3), near)`` (float64) of :func:`camera_ring` around a
    splat's centroid at ``radius`` (``None``: ``radius_mult`` x its 95th-percentile radius)."""
    c, r95 = _center_radius(target)
    dist = float(radius) if radius is not None else float(radius_mult) * r95
    return (camera_ring(c, dist, n_views), pinhole_intrinsics(width, height, fov_deg),
            1e-3 * dist)


# --------------------------------------------------------------------------- robust kernel


class Charbonnier(RobustKernel):
    """Smooth L1: ``s^2 (sqrt(1 + (e / s)^2) - 1)`` (``~ e^2 / 2`` below ``s``, ``~ s |e|``
    above). Pass a fixed ``scale`` (the adaptive MAD scale is meant for outlier kernels)."""

    tuning = 1.0

    def rho(self, e, s):
        return s * s * (jnp.sqrt(1.0 + (e / s) ** 2) - 1.0)

    def irls_weight(self, e, s):
        return 1.0 / jnp.sqrt(1.0 + (e / s) ** 2)


# --------------------------------------------------------------------------- residual


class PhotometricState(eqx.Module):
    """Prepared photometric residual: target renders, cameras and the source arrays.

    ``sigma`` is the blur of the current ladder level (traced: changing it never recompiles).
    """

    cams: Any  # (B, 4, 4) target-frame camera-to-world
    K: Any  # (3, 3)
    target_rgb: Any  # (B, H, W, 3)
    target_alpha: Any  # (B, H, W)
    source: tuple  # (means, quats, scales, opacities, colors)
    sigma: Any  # scalar blur in pixels
    near: Any  # scalar near plane
    log_scales: bool = eqx.field(static=True)
    capacity: Any = eqx.field(static=True)


class Photometric(PreparedResidual):
    """``Photometric(n_views=6, width=64, height=64, ...)``: render-and-compare residual.

    Renders the target once (in :meth:`prepare`) and the source under the pose at every
    evaluation from :func:`camera_ring` cameras; rows as in the module docstring. Usable on its
    own in ``register(residuals=[...])`` (both splats must carry colours);
    :func:`refine_photometric` is the documented entry point. Every field is static configuration except ``weight``.

    Args:
        n_views, width, height: cameras and render size (pixels).
        radius: camera distance from the target centroid (target units); ``None`` uses
            ``radius_mult`` x the target's 95th-percentile radius about its centroid.
        radius_mult, fov_deg: see ``radius``; field of view across the larger image side.
        dssim_weight: ``w`` in ``(1 - w) L1 + w D-SSIM``, in ``[0, 1]``.
        exposure: fit the per-pair, per-channel affine exposure at each evaluation.
        jac_mode: ``"fwd"`` or ``"vmap"`` (module docstring).
        sh_degree: SH degree used for SH colours (``None``: their full degree).
        render_fn: ``None`` (:func:`splatreg.render.render`) or a replacement renderer
            (contract in :func:`refine_photometric`).
        capacity: overlap capacity for the default renderer (``None``: counted in
            :meth:`prepare` with a 2x margin).
        charbonnier: scale of the smooth-L1 kernel (colour units).
    """

    n_views: int = 6
    width: int = 64
    height: int = 64
    radius: float | None = None
    radius_mult: float = 2.5
    fov_deg: float = 60.0
    dssim_weight: float = 0.2
    exposure: bool = True
    jac_mode: str = "fwd"
    sh_degree: int | None = None
    render_fn: Callable | None = None
    capacity: int | None = None
    charbonnier: float = 0.01

    def __init__(self, n_views=6, width=64, height=64, radius=None, radius_mult=2.5,
                 fov_deg=60.0, dssim_weight=0.2, exposure=True, jac_mode="fwd", sh_degree=None,
                 render_fn=None, capacity=None, charbonnier=0.01, weight=1.0):
        _check_config(n_views=n_views, width=width, height=height, radius=radius,
                      radius_mult=radius_mult, fov_deg=fov_deg, dssim_weight=dssim_weight,
                      jac_mode=jac_mode, sh_degree=sh_degree, render_fn=render_fn)
        if capacity is not None:
            _check_int(capacity, "capacity", 1)
        _check_pos(charbonnier, "charbonnier")
        self.n_views, self.width, self.height = int(n_views), int(width), int(height)
        self.radius = None if radius is None else float(radius)
        self.radius_mult, self.fov_deg = float(radius_mult), float(fov_deg)
        self.dssim_weight, self.exposure = float(dssim_weight), bool(exposure)
        self.jac_mode, self.sh_degree, self.render_fn = jac_mode, sh_degree, render_fn
        self.capacity = None if capacity is None else int(capacity)
        self.charbonnier = float(charbonnier)
        self.weight = weight
        self.robust = Charbonnier(self.charbonnier)

    def dim(self) -> int:
        return 1

    def requires(self) -> frozenset:
        return frozenset({"target_gaussians", "source_gaussians"})

    def prepare(self, target, source, *, quality=None, transform="se3", source_mask=None):
        """Cameras around the target, the target renders, the source arrays (once per solve).

        ``target`` is the solve's :class:`~splatreg.residuals.target.PreparedTarget` (its
        ``target`` the target splat). Rows masked out (``False`` in its ``mask`` /
        ``source_mask``, e.g. bucket padding) are made invisible (opacity logit -40) rather than
        rendered."""
        target, target_mask = target.target, target.mask
        _require_colors(target, source)
        target, source = _hide(target, target_mask), _hide(source, source_mask)
        cams, K, near = self._cameras(target)
        dtype = jnp.asarray(source.means).dtype
        cast = lambda x: jnp.asarray(x, dtype)  # noqa: E731
        src = tuple(cast(a) for a in (source.means, source.quats, source.scales,
                                      jnp.reshape(source.opacities, (-1,)), source.colors))
        cams, K, near = cast(cams), cast(K), cast(near)
        cap = self.capacity
        if cap is None and self.render_fn is None:
            cap = _capacity(target, cams, K, self.width, self.height, near)
            cap = max(cap, _capacity(source, cams, K, self.width, self.height, near, center=True,
                                     target=target))
        out = self._render(target, cams, K, near, cap, dtype)
        return PhotometricState(cams, K, out["rgb"], out["alpha"], src,
                                jnp.zeros((), dtype), near, bool(source.log_scales), cap)

    def _cameras(self, target):
        return ring_for(target, self.n_views, self.width, self.height, self.radius,
                        self.radius_mult, self.fov_deg)

    def _render(self, g, cams, K, near, capacity, dtype):
        arrays = tuple(jnp.asarray(a, dtype) for a in (g.means, g.quats, g.scales,
                                                       jnp.reshape(g.opacities, (-1,)), g.colors))
        return self._call_renderer(arrays, bool(g.log_scales), cams, K, near, capacity)

    def _call_renderer(self, arrays, log_scales, cams, K, near, capacity):
        sh = _sh_degree(self.sh_degree, arrays[4])
        if self.render_fn is not None:
            return self.render_fn(*arrays, cams, K, self.width, self.height, sh_degree=sh,
                                  log_scales=log_scales)
        from splatreg.render import render

        return render(*arrays, cams, K, self.width, self.height, sh_degree=sh, near=near,
                      log_scales=log_scales, capacity=capacity)

    def rows(self, T, state: PhotometricState) -> Rows:
        r, mask, stats = self._rows_parts(T, state)
        return Rows(r[:, None], mask, stats)

    def _rows_parts(self, T, state: PhotometricState):
        cams = source_cameras(T, state.cams)
        out = self._call_renderer(state.source, state.log_scales, cams, state.K, state.near,
                                  state.capacity)
        src = jnp.concatenate([out["rgb"], out["alpha"][..., None]], -1)
        tgt = jnp.concatenate([state.target_rgb, state.target_alpha[..., None]], -1)
        src, tgt = gaussian_blur(src, state.sigma), gaussian_blur(tgt, state.sigma)
        S, Tg = src[..., :3], tgt[..., :3]
        cover = src[..., 3] * tgt[..., 3]
        if self.exposure:
            a, b = fit_exposure(S, Tg, cover, offset=src[..., 3])
        else:
            a, b = jnp.ones((3,), S.dtype), jnp.zeros((3,), S.dtype)
        S = a * S + b * src[..., 3:]
        e = S - Tg
        w = float(self.dssim_weight)
        parts = [(1.0 - w) * jnp.reshape(e, (-1,))]
        stats = {"l1": jnp.mean(jnp.abs(e)), "coverage": jnp.mean(out["alpha"])}
        if w > 0:
            D = dssim_map(S, Tg)
            parts.append(3.0 * w * jnp.reshape(D, (-1,)))
            stats["dssim"] = jnp.mean(D)
        for i, ch in enumerate("rgb"):
            stats[f"gain_{ch}"], stats[f"bias_{ch}"] = a[i], b[i]
        r = jnp.concatenate(parts)
        return r, jnp.ones(r.shape, bool), stats

    def linearize(self, T, state, transform: str):
        """Rows and the ``(n, 1, dof)`` Jacobian over the right-perturbation tangent."""
        dof = dof_of(transform)

        def f(delta):
            r, mask, stats = self._rows_parts(lie.retract(T, delta), state)
            return r, (mask, stats)

        zero = jnp.zeros((dof,), T.dtype)
        if self.jac_mode == "vmap":
            J, (mask, stats) = jax.jacfwd(f, has_aux=True)(zero)
            r = f(zero)[0]
        else:
            r, lin, (mask, stats) = jax.linearize(f, zero, has_aux=True)
            J = jax.lax.map(lin, jnp.eye(dof, dtype=T.dtype)).T
        return Rows(r[:, None], mask, stats), J[:, None, :]


# --------------------------------------------------------------------------- helpers


def _require_colors(target, source) -> None:
    for name, g in (("target", target), ("source", source)):
        if not isinstance(g, Gaussians):
            raise ValueError(f"refine='photometric': {name} must be a Gaussians, "
                             f"got {type(g).__name__}")
        if g.colors is None:
            raise ValueError(
                f"refine='photometric': the {name} splat has no colours ({name}.colors is None); "
                f"the photometric stage renders both splats and needs (N, 3) RGB or (N, K, 3) SH")


def _hide(g, mask):
    """``g`` with the opacity logits of the rows outside ``mask`` set to -40 (invisible to the
    renderer, and left out of :func:`_center_radius`)."""
    if mask is None:
        return g
    m = jnp.asarray(mask, bool).reshape(-1)
    op = jnp.reshape(g.opacities, (-1,))
    return g.replace(opacities=jnp.where(m, op, jnp.asarray(-40.0, op.dtype)))


def _sh_degree(sh_degree, colors):
    if np.ndim(colors) == 2:
        return None if sh_degree in (None, 0) else sh_degree
    return sh_degree


def _center_radius(g):
    """Centroid and 95th-percentile radius of the visible rows (see :func:`_hide`)."""
    m = np.asarray(g.means, np.float64)
    vis = np.asarray(g.opacities, np.float64).reshape(-1) > -39.0
    m = m[vis] if vis.any() else m
    c = m.mean(0)
    r = float(np.percentile(np.linalg.norm(m - c, axis=1), 95)) if len(m) > 1 else 0.0
    return c, (r if r > 0 else 1.0)


def _capacity(g, cams, K, width, height, near, *, center=False, target=None) -> int:
    """Overlap capacity (2x the most overlaps over the cameras) for rendering ``g``; with
    ``center`` ``g`` is first moved onto the target's centroid (the source before the solve)."""
    from splatreg.render import capacity_bucket, count_overlaps

    means = jnp.asarray(g.means)
    if center:
        shift = _center_radius(target)[0] - _center_radius(g)[0]
        means = means + jnp.asarray(shift, means.dtype)
    n = count_overlaps(means, g.quats, g.scales, jnp.reshape(g.opacities, (-1,)), cams, K,
                       width, height, near=near, log_scales=bool(g.log_scales))
    return capacity_bucket(2 * int(n))


def _check_int(v, name, lo):
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
        raise ValueError(f"refine_kwargs['{name}']: expected an int >= {lo}, got {v!r}")


def _check_pos(v, name, allow_none=False):
    if v is None and allow_none:
        return
    try:
        ok = np.isfinite(float(v)) and float(v) > 0
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"refine_kwargs['{name}']: expected a positive number, got {v!r}")


def _check_config(*, n_views, width, height, radius, radius_mult, fov_deg, dssim_weight,
                  jac_mode, sh_degree, render_fn) -> None:
    _check_int(n_views, "n_views", 1)
    _check_int(width, "width", 8)
    _check_int(height, "height", 8)
    _check_pos(radius, "radius", allow_none=True)
    _check_pos(radius_mult, "radius_mult")
    _check_pos(fov_deg, "fov_deg")
    if not 0 < float(fov_deg) < 170:
        raise ValueError(f"refine_kwargs['fov_deg']: expected (0, 170) degrees, got {fov_deg!r}")
    try:
        w_ok = 0.0 <= float(dssim_weight) <= 1.0
    except (TypeError, ValueError):
        w_ok = False
    if not w_ok:
        raise ValueError(f"refine_kwargs['dssim_weight']: expected a number in [0, 1], "
                         f"got {dssim_weight!r}")
    if jac_mode not in _JAC_MODES:
        raise ValueError(f"refine_kwargs['jac_mode']: expected one of {_JAC_MODES}, "
                         f"got {jac_mode!r}")
    if sh_degree is not None and (isinstance(sh_degree, bool) or sh_degree not in (0, 1, 2, 3)):
        raise ValueError(f"refine_kwargs['sh_degree']: expected None or 0..3, got {sh_degree!r}")
    if render_fn is not None and not callable(render_fn):
        raise ValueError(f"refine_kwargs['render_fn']: expected a callable, got {render_fn!r}")


def _check_ladder(ladder) -> tuple:
    try:
        lad = tuple(float(f) for f in ladder)
    except TypeError:
        lad = ()
    if not lad or any(not (np.isfinite(f) and f >= 1) for f in lad):
        raise ValueError(f"refine_kwargs['ladder']: expected a non-empty sequence of factors "
                         f">= 1 (coarsest first), got {ladder!r}")
    return lad


# --------------------------------------------------------------------------- shell

_REFINE_KEYS = ("transform", "n_views", "width", "height", "radius", "radius_mult", "fov_deg",
                "dssim_weight", "jac_mode", "max_iters", "render_fn", "sh_degree", "exposure",
                "ladder")


def validate_refine_inputs(target, source, refine_kwargs=None) -> None:
    """The checks :func:`refine_photometric` makes before rendering, for ``register`` /
    ``merge`` to run BEFORE their geometric solve: both splats carry colours, and every
    ``refine_kwargs`` key is known (``transform`` is not one: it comes from ``register``) and
    valid. Raises the same ``ValueError`` s as :func:`refine_photometric`."""
    _require_colors(target, source)
    kw = dict(refine_kwargs or {})
    if "transform" in kw:
        raise ValueError("refine_kwargs['transform']: not a refine keyword here; pass "
                         "transform= to register / merge (the stage uses the same one)")
    unknown = sorted(set(kw) - set(_REFINE_KEYS))
    if unknown:
        raise ValueError(f"refine_kwargs: unknown key(s) {unknown}; valid keys are "
                         f"{', '.join(k for k in _REFINE_KEYS if k != 'transform')}")
    full = dict(_DEFAULTS, **kw)  # the documented defaults (below refine_photometric)
    _check_int(full["max_iters"], "max_iters", 0)
    _check_ladder(full["ladder"])
    _check_config(**{k: full[k] for k in ("n_views", "width", "height", "radius", "radius_mult",
                                          "fov_deg", "dssim_weight", "jac_mode", "sh_degree",
                                          "render_fn")})


def refine_photometric(target, source, T, *, transform="se3", n_views=6, width=64, height=64,
                       radius=None, radius_mult=2.5, fov_deg=60.0, dssim_weight=0.2,
                       jac_mode="fwd", max_iters=30, render_fn=None, sh_degree=None,
                       exposure=True, ladder=(4, 2, 1), **unknown):
    """Polish ``T`` (source -> target) by render-and-compare LM; returns ``(T, info)``.

    The stage ``register(..., refine="photometric")`` runs after its geometric solve, with
    ``refine_kwargs`` passed here as keywords. Both splats are re-centred and scaled to unit
    target radius first (so the tangent is well conditioned). The solve is Levenberg-Marquardt
    on one :class:`Photometric` residual, assembled by the builtin solvers' path
    (:func:`splatreg.solvers.base.evaluate`: IRLS weights applied once) and run as ONE compiled
    ``lax.scan`` over all ladder levels with a single render linearisation per iteration
    (:func:`splatreg.solvers.lm.lm_solve` would hold a second copy of that code for its start
    pose, doubling an already long compile). Cameras, residual, exposure, ladder and Jacobian:
    module docstring.

    Args:
        target, source: colour-carrying :class:`~splatreg.core.types.Gaussians` (opacities
            as logits, the :func:`splatreg.io.load_ply` convention).
        T: ``(4, 4)`` initial transform ``[[s R, t], [0, 1]]`` taking source into target.
        transform: ``"se3"`` (6 dof, the scale of ``T`` stays fixed) or ``"sim3"`` (7 dof).
        n_views, width, height: synthetic cameras and render size in pixels.
        radius: camera distance from the target centroid in target units; ``None`` uses
            ``radius_mult`` x the target's 95th-percentile radius. fov_deg: field of view.
        dssim_weight: ``w`` of ``(1 - w) L1 + w D-SSIM`` in ``[0, 1]``; the default 0.2 is
            3DGS's training weight. Two samplings of one object differ in fine structure,
            which the SSIM term sees; lower ``w`` when the captures share their lighting (the
            README's photometric results compare weights).
        jac_mode: ``"fwd"`` (linearise once, tangents one by one) or ``"vmap"`` (``jacfwd``).
        max_iters: total LM iterations, split evenly over the ladder levels (at least one
            each; every level also evaluates its starting pose once, since costs at different
            blurs are not comparable); ``0`` returns ``T`` unchanged.
        render_fn: ``None`` for :func:`splatreg.render.render`, or a JAX-traceable,
            forward-differentiable renderer called as ``render_fn(means, quats, scales,
            opacities, colors, T_WC, K, width, height, sh_degree=..., log_scales=...)`` with
            ``T_WC (B, 4, 4)`` camera-to-world (OpenCV) poses and ``K (3, 3)``, returning a dict
            with ``"rgb" (B, H, W, 3)`` and ``"alpha" (B, H, W)`` (e.g. a gsplat wrapper).
        sh_degree: SH degree for SH colours (``None``: the colours' full degree).
        exposure: fit the per-pair affine exposure (``False``: compare raw colours).
        ladder: coarse-to-fine pyramid factors, coarsest first (``(1,)``: no ladder).

    Returns:
        ``(T, info)``: ``T`` a float64 numpy ``(4, 4)``; ``info`` with ``T_initial`` (the
        ``T`` passed in, float64), ``cost_initial`` / ``cost`` (first / last level), ``l1``
        and ``dssim`` (at ``T``, finest level; ``dssim`` None when ``dssim_weight == 0``),
        ``exposure`` (``gain``, ``bias`` per channel), ``levels`` (per level: ``factor``,
        ``sigma``, ``n_iters``, ``n_accepted``, ``cost_initial``, ``cost``), ``n_iters``,
        ``n_accepted``, ``step_norm`` and ``converged`` (the step LM would take next is below
        1e-3: radians plus target-radius units), ``radius`` (target units), ``capacity``,
        ``renderer``, the settings used and ``timings``.

    Raises:
        ValueError: a splat that is not a ``Gaussians`` or has no colours (the message names
            which), a bad ``T`` / ``transform`` / keyword value, or an unknown keyword. (No
            ``ImportError``: the JAX renderer is always available.)
    """
    t0 = time.perf_counter()
    if unknown:
        raise ValueError(f"refine_kwargs: unknown key(s) {sorted(unknown)}; valid keys are "
                         f"{', '.join(_REFINE_KEYS)}")
    dof_of(transform)
    _require_colors(target, source)
    validate_gaussians(target, "target")
    validate_gaussians(source, "source")
    T = _check_T(T, transform)
    _check_int(max_iters, "max_iters", 0)
    lad = _check_ladder(ladder)
    _check_config(n_views=n_views, width=width, height=height, radius=radius,
                  radius_mult=radius_mult, fov_deg=fov_deg, dssim_weight=dssim_weight,
                  jac_mode=jac_mode, sh_degree=sh_degree, render_fn=render_fn)
    settings = dict(transform=transform, n_views=n_views, width=width, height=height,
                    radius_mult=radius_mult, fov_deg=fov_deg, dssim_weight=dssim_weight,
                    jac_mode=jac_mode, sh_degree=sh_degree, exposure=bool(exposure),
                    ladder=lad, max_iters=max_iters,
                    renderer="splatreg.render" if render_fn is None else repr(render_fn))
    if max_iters == 0:
        return T.copy(), dict(settings, T_initial=T.copy(), n_iters=0, levels=[],
                              converged=False, timings={"total_s": time.perf_counter() - t0})
    tn, sn, Nt, Ns, R = _normalize(target, source)
    Tn = Nt @ T @ np.linalg.inv(Ns)
    radius_n = None if radius is None else float(radius) / R
    cap = None
    if render_fn is None:
        cams, K, near = ring_for(tn, n_views, width, height, radius_n, radius_mult, fov_deg)
        cap = _capacity_for(tn, sn, Tn, cams, K, near, width, height)
    res = Photometric(n_views, width, height, radius_n, radius_mult, fov_deg, dssim_weight,
                      exposure, jac_mode, sh_degree, render_fn, capacity=cap)
    levels, Tn, stats, t1 = solve_ladder(res, tn, sn, Tn, transform, max_iters, lad)
    T_out = np.linalg.inv(Nt) @ Tn @ Ns
    info = dict(settings, T_initial=T.copy(), **_level_summary(levels, stats),
                capacity=res.capacity,
                radius=float(radius) if radius is not None else float(radius_mult) * R)
    t2 = time.perf_counter()
    info["timings"] = {"prepare_s": t1 - t0, "solve_s": t2 - t1, "total_s": t2 - t0}
    return T_out, info


_DEFAULTS = {k: p.default for k, p in inspect.signature(refine_photometric).parameters.items()
             if p.kind is p.KEYWORD_ONLY and k in _REFINE_KEYS}


def _level_summary(levels, stats) -> dict:
    return {"levels": levels, "n_iters": sum(lv["n_iters"] for lv in levels),
            "n_accepted": sum(lv["n_accepted"] for lv in levels),
            "cost_initial": levels[0]["cost_initial"], "cost": levels[-1]["cost"],
            "step_norm": stats["step_norm"], "converged": stats["step_norm"] < _STEP_TOL,
            "l1": stats.get("l1"), "dssim": stats.get("dssim"),
            "exposure": {"gain": [stats[f"gain_{c}"] for c in "rgb"],
                         "bias": [stats[f"bias_{c}"] for c in "rgb"]}}


def _check_T(T, transform):
    T = validate_transform(T if hasattr(T, "shape") else np.asarray(T), "T")
    if tuple(T.shape) != (4, 4):
        raise ValueError(f"T: expected one (4, 4) transform, got shape {tuple(T.shape)}")
    M = np.asarray(T, np.float64)
    if not np.allclose(M[3], [0, 0, 0, 1], atol=1e-6):
        raise ValueError(f"T: bottom row must be [0, 0, 0, 1], got {M[3].tolist()}")
    det = np.linalg.det(M[:3, :3])
    if not det > 0:
        raise ValueError(f"T: rotation block has det {det:.3g} (must be > 0)")
    s = np.cbrt(det)
    if transform == "se3" and abs(s - 1.0) > 1e-3:
        raise ValueError(f"T: has scale {s:.6g} but transform='se3'; use transform='sim3'")
    return M


def _normalize(target, source):
    """Splats re-centred on their centroids and scaled by the target's 95th-percentile radius
    ``R``; returns ``(target_n, source_n, N_t, N_s, R)`` with ``x_n = N x`` (float64 4x4)."""
    c_t, R = _center_radius(target)
    c_s = np.asarray(source.means, np.float64).mean(0)

    def norm(g, c):
        dt = jnp.asarray(g.means).dtype
        means = jnp.asarray((np.asarray(g.means, np.float64) - c) / R, dt)
        sc = jnp.asarray(g.scales)
        scales = sc - jnp.asarray(np.log(R), sc.dtype) if g.log_scales else sc / R
        N = np.eye(4) / R
        N[3, 3] = 1.0
        N[:3, 3] = -c / R
        return g.replace(means=means, scales=scales), N

    (tn, Nt), (sn, Ns) = norm(target, c_t), norm(source, c_s)
    return tn, sn, Nt, Ns, R


def _capacity_for(tn, sn, Tn, cams, K, near, width, height) -> int:
    """Overlap capacity (2x the most overlaps) for the target and for the source at ``Tn``."""
    from splatreg.render import capacity_bucket, count_overlaps

    dt = jnp.asarray(sn.means).dtype
    src_cams = np.asarray(source_cameras(jnp.asarray(Tn), jnp.asarray(cams)))
    counts = [count_overlaps(g.means, g.quats, g.scales, jnp.reshape(g.opacities, (-1,)),
                             jnp.asarray(C, dt), jnp.asarray(K, dt), width, height, near=near,
                             log_scales=bool(g.log_scales))
              for g, C in ((tn, cams), (sn, src_cams))]
    return capacity_bucket(2 * max(counts))
