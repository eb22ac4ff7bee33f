"""The photometric refine stage: :func:`refine_photometric` polishes a registration by
render-and-compare Levenberg-Marquardt over a ring of synthetic cameras (the
:class:`~splatreg.residuals.photometric.Photometric` term, solved coarse to fine by
:func:`splatreg.solvers.photometric.solve_ladder`); :func:`validate_refine_inputs` runs its
checks before a geometric solve."""

from __future__ import annotations

import inspect
import time

import jax.numpy as jnp
import numpy as np

from splatreg.core.types import validate_gaussians, validate_transform
from splatreg.core.validation import check_int, check_option
from splatreg.render.cameras import source_cameras
from splatreg.residuals.base import dof_of
from splatreg.residuals.photometric import (
    Photometric, STEP_TOL, center_radius, check_config, check_ladder, require_colors, ring_for,
)
from splatreg.solvers.photometric import solve_ladder

__all__ = ["refine_photometric", "validate_refine_inputs"]

_REFINE_KEYS = ("transform", "n_views", "width", "height", "radius", "radius_mult", "fov_deg",
                "dssim_weight", "jac_mode", "max_iters", "render_fn", "sh_degree", "exposure",
                "ladder")


def validate_refine_inputs(target, source, refine_kwargs=None) -> None:
    """The checks :func:`refine_photometric` makes before rendering, for ``register`` /
    ``merge`` to run BEFORE their geometric solve: both splats carry colours, and every
    ``refine_kwargs`` key is known (``transform`` is not one: it comes from ``register``) and
    valid. Raises the same ``ValueError`` s as :func:`refine_photometric`."""
    require_colors(target, source)
    kw = dict(refine_kwargs or {})
    if "transform" in kw:
        raise ValueError("refine_kwargs['transform']: not a refine keyword here; pass "
                         "transform= to register / merge (the stage uses the same one)")
    unknown = sorted(set(kw) - set(_REFINE_KEYS))
    if unknown:
        raise ValueError(f"refine_kwargs: unknown key(s) {unknown}; valid keys are "
                         f"{', '.join(k for k in _REFINE_KEYS if k != 'transform')}")
    full = dict(_DEFAULTS, **kw)  # the documented defaults (below refine_photometric)
    check_option(full["exposure"], "refine_kwargs['exposure']", (True, False))
    check_int(full["max_iters"], "refine_kwargs['max_iters']", 0)
    check_ladder(full["ladder"])
    check_config(**{k: full[k] for k in ("n_views", "width", "height", "radius", "radius_mult",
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
    check_option(exposure, "exposure", (True, False))
    require_colors(target, source)
    validate_gaussians(target, "target")
    validate_gaussians(source, "source")
    T = _check_T(T, transform)
    check_int(max_iters, "refine_kwargs['max_iters']", 0)
    lad = check_ladder(ladder)
    check_config(n_views=n_views, width=width, height=height, radius=radius,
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
            "step_norm": stats["step_norm"], "converged": stats["step_norm"] < STEP_TOL,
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
    c_t, R = center_radius(target)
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
    from splatreg.render import overlap_capacity

    dt = jnp.asarray(sn.means).dtype
    src_cams = np.asarray(source_cameras(jnp.asarray(Tn), jnp.asarray(cams)))
    views = [(g.means, g.quats, g.scales, g.opacities, jnp.asarray(C, dt), g.log_scales)
             for g, C in ((tn, cams), (sn, src_cams))]
    return overlap_capacity(views, jnp.asarray(K, dt), width, height, near=near)
