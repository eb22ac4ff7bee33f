"""The photometric term :class:`Photometric` (render-and-compare rows over synthetic cameras), solved by
:func:`splatreg.pipelines.photometric_refine.refine_photometric`.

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

from typing import Any, Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from splatreg.core import lie
from splatreg.core.types import Gaussians
from splatreg.core.validation import check_int, check_option
from splatreg.geometry.sh import render_sh_degree
from splatreg.render.cameras import camera_ring, pinhole_intrinsics, source_cameras
from splatreg.residuals.base import PreparedResidual, RobustKernel, Rows, dof_of
from splatreg.residuals.image_ops import dssim_map, fit_exposure, gaussian_blur

__all__ = ["Photometric", "PhotometricState", "Charbonnier", "ring_for", "center_radius",
           "check_config", "check_ladder", "require_colors", "STEP_TOL"]

_JAC_MODES = ("fwd", "vmap")
STEP_TOL = 1e-3  # "converged": the next proposed step is below 1e-3 (rad + unit-radius length)


# --------------------------------------------------------------------------- cameras


def ring_for(target, n_views, width, height, radius=None, radius_mult=2.5, fov_deg=60.0):
    """``(cams (n_views, 4, 4), K (3, 3), near)`` (float64) of :func:`camera_ring` around a
    splat's centroid at ``radius`` (``None``: ``radius_mult`` x its 95th-percentile radius)."""
    c, r95 = center_radius(target)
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
        check_option(exposure, "exposure", (True, False))
        check_config(n_views=n_views, width=width, height=height, radius=radius,
                      radius_mult=radius_mult, fov_deg=fov_deg, dssim_weight=dssim_weight,
                      jac_mode=jac_mode, sh_degree=sh_degree, render_fn=render_fn)
        if capacity is not None:
            check_int(capacity, "refine_kwargs['capacity']", 1)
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
        require_colors(target, source)
        target, source = _hide(target, target_mask), _hide(source, source_mask)
        cams, K, near = self._cameras(target)
        dtype = jnp.asarray(source.means).dtype
        cast = lambda x: jnp.asarray(x, dtype)  # noqa: E731
        src = tuple(cast(a) for a in (source.means, source.quats, source.scales,
                                      jnp.reshape(source.opacities, (-1,)), source.colors))
        cams, K, near = cast(cams), cast(K), cast(near)
        cap = self.capacity
        if cap is None and self.render_fn is None:
            cap = _capacity(target, source, cams, K, self.width, self.height, near)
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
        sh = render_sh_degree(self.sh_degree, arrays[4])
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


def require_colors(target, source) -> None:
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
    renderer, and left out of :func:`center_radius`)."""
    if mask is None:
        return g
    m = jnp.asarray(mask, bool).reshape(-1)
    op = jnp.reshape(g.opacities, (-1,))
    return g.replace(opacities=jnp.where(m, op, jnp.asarray(-40.0, op.dtype)))


def center_radius(g):
    """Centroid and 95th-percentile radius of the visible rows (see :func:`_hide`)."""
    m = np.asarray(g.means, np.float64)
    vis = np.asarray(g.opacities, np.float64).reshape(-1) > -39.0
    m = m[vis] if vis.any() else m
    c = m.mean(0)
    r = float(np.percentile(np.linalg.norm(m - c, axis=1), 95)) if len(m) > 1 else 0.0
    return c, (r if r > 0 else 1.0)


def _capacity(target, source, cams, K, width, height, near) -> int:
    """Overlap capacity (2x the most overlaps over the cameras) for rendering the target and
    the source moved onto the target's centroid (where the solve starts)."""
    from splatreg.render import overlap_capacity

    means = jnp.asarray(source.means)
    moved = means + jnp.asarray(center_radius(target)[0] - center_radius(source)[0], means.dtype)
    views = [(target.means, target.quats, target.scales, target.opacities, cams,
              target.log_scales),
             (moved, source.quats, source.scales, source.opacities, cams, source.log_scales)]
    return overlap_capacity(views, K, width, height, near=near)


def _check_pos(v, name, allow_none=False):
    if v is None and allow_none:
        return
    try:
        ok = np.isfinite(float(v)) and float(v) > 0
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"refine_kwargs['{name}']: expected a positive number, got {v!r}")


def check_config(*, n_views, width, height, radius, radius_mult, fov_deg, dssim_weight,
                  jac_mode, sh_degree, render_fn) -> None:
    check_int(n_views, "refine_kwargs['n_views']", 1)
    check_int(width, "refine_kwargs['width']", 8)
    check_int(height, "refine_kwargs['height']", 8)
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


def check_ladder(ladder) -> tuple:
    try:
        lad = tuple(float(f) for f in ladder)
    except TypeError:
        lad = ()
    if not lad or any(not (np.isfinite(f) and f >= 1) for f in lad):
        raise ValueError(f"refine_kwargs['ladder']: expected a non-empty sequence of factors "
                         f">= 1 (coarsest first), got {ladder!r}")
    return lad


def __getattr__(name: str):
    """``refine_photometric`` / ``validate_refine_inputs`` at their documented path here (they
    live in :mod:`splatreg.pipelines.photometric_refine`, a layer above)."""
    if name in ("refine_photometric", "validate_refine_inputs"):
        from splatreg.pipelines import photometric_refine

        return getattr(photometric_refine, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
