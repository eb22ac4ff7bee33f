"""``render`` / ``render_gaussians``: the differentiable Gaussian rasteriser's entry points.

:func:`render` is a pure function of arrays (jit-, vmap- and grad-able; ``width``, ``height``,
``tile``, ``max_per_tile``, ``sh_degree`` and the two flags are static Python values). It checks
shapes and static arguments where they enter (raising :class:`ValueError` naming the problem) and
then calls one compiled kernel. Camera and pixel conventions: :mod:`splatreg.render.projection`;
compositing and truncation: :mod:`splatreg.render.rasterize`.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from splatreg.core.validation import check_option
from splatreg.core.types import Gaussians, validate_gaussians
from splatreg.render.projection import project_gaussians, splat_colors
from splatreg.render.rasterize import capacity_bucket, rasterize
from splatreg.render.rasterize import count_overlaps as count_overlaps_projected

__all__ = ["render", "render_gaussians", "count_overlaps"]

_STATIC = ("width", "height", "tile", "chunk", "capacity", "max_per_tile", "sh_degree",
           "log_scales", "opacity_is_logit", "return_info")


def render(means, quats, scales, opacities, colors, T_WC, K, width, height, *,
           sh_degree=None, background=None, near=0.01, tile=8, chunk=128, capacity=None,
           max_per_tile=None, log_scales=False, opacity_is_logit=True, eps2d=0.3,
           alpha_min=1.0 / 255.0, t_min=1e-4, return_info=False):
    """Render Gaussians from a pinhole camera; differentiable in the pose and every splat array.

    Args:
      means ``(N, 3)``, quats ``(N, 4)`` wxyz (normalised here), scales ``(N, 3)`` (linear, or
        natural-log when ``log_scales``), opacities ``(N,)`` or ``(N, 1)`` (logits passed through
        a sigmoid when ``opacity_is_logit``, the 3DGS PLY convention; else used as is, in [0, 1]).
      colors ``(N, 3)`` RGB used directly, or ``(N, K, 3)`` SH coefficients evaluated at the view
        direction (:func:`splatreg.render.projection.splat_colors`: ``eval_sh + 0.5``, clamped
        at 0) with degree ``sh_degree`` (None: the full degree of ``K``).
      T_WC ``(4, 4)`` camera-to-world rigid pose (OpenCV camera: x right, y down, z forward), or
        ``(B, 4, 4)`` for ``B`` cameras rendered in one call (outputs get a leading ``B``; this
        is faster than ``jax.vmap``, see :mod:`splatreg.render.rasterize`). To differentiate
        with respect to the pose, pass ``retract(T_WC, delta)`` and take the gradient in the
        6-vector ``delta`` (:func:`splatreg.core.lie.retract`).
      K ``(3, 3)`` (or ``(B, 3, 3)``) pinhole intrinsics; pixel centres sit at ``(j + 0.5,
        i + 0.5)`` (:mod:`splatreg.render.projection`). width, height: image size (static ints).
      background ``(3,)`` colour behind the splat (None: black). near: Gaussians with camera
        depth ``<= near`` are dropped. eps2d: screen-space dilation added to the 2D covariance
        (3DGS uses 0.3). alpha_min: per-pixel alpha below this is treated as 0 (3DGS: 1/255).
      tile, chunk: tile size in pixels and Gaussians composited per work item.
      capacity: the most (Gaussian, tile) overlaps kept (static; the farthest Gaussians' beyond
        it are dropped). None: when the inputs are concrete, the overlaps are counted first and
        the capacity set to the :func:`~splatreg.render.rasterize.capacity_bucket` holding them
        (exact; one compile per bucket); under ``jit`` / ``grad`` / ``vmap`` tracing,
        :func:`~splatreg.render.rasterize.default_capacity` (``8 N + 32 n_tiles``, a guess:
        size it with :func:`count_overlaps` instead).
      max_per_tile: optionally keep only the nearest this many Gaussians per tile. t_min: a
        tile stops compositing once all its pixels have transmittance below it (0: never).
        Rules and bounds: :mod:`splatreg.render.rasterize`.
      return_info: also return ``info``: ``tile_counts (ceil(H/tile), ceil(W/tile))`` (valid
        Gaussians overlapping each tile, within capacity), ``n_overlaps`` and ``n_dropped``
        (overlaps beyond ``capacity``), ``capacity``, ``n_truncated_tiles`` (tiles over
        ``max_per_tile``; 0 when it is None).

    Returns:
      ``dict(rgb (H, W, 3), depth (H, W), alpha (H, W))`` (plus ``info`` on request) in the dtype
      of ``means``. ``rgb`` includes ``(1 - alpha) * background``; ``depth`` is the
      alpha-normalised expected camera depth ``sum w_i z_i / alpha`` (0 where ``alpha < 1e-6``);
      ``alpha`` the accumulated opacity ``1 - prod (1 - alpha_i)``.

    Raises:
      ValueError: wrong shapes (means, quats, scales, opacities, colors, T_WC, K, background),
        non-positive or non-integer width / height / tile / chunk / capacity / max_per_tile, or
        an SH degree the colours lack.
    """
    means = jnp.asarray(means)
    dtype = means.dtype if jnp.issubdtype(means.dtype, jnp.floating) else jnp.float32
    n = _check_geometry(means, quats, scales, opacities, T_WC, K)
    _check_colors(colors, n)
    _check_static(dict(width=width, height=height, tile=tile, chunk=chunk, capacity=capacity,
                       max_per_tile=max_per_tile), sh_degree, colors)
    cast = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    bg = jnp.zeros(3, dtype) if background is None else cast(background)
    if bg.shape != (3,):
        raise ValueError(f"background: expected (3,), got shape {tuple(bg.shape)}")
    geom = (cast(means), cast(quats), cast(scales), cast(opacities).reshape(n), cast(T_WC),
            cast(K), cast(near), cast(eps2d), cast(alpha_min))
    flags = dict(width=int(width), height=int(height), tile=int(tile), log_scales=bool(log_scales),
                 opacity_is_logit=bool(opacity_is_logit))
    if capacity is None and not any(isinstance(x, jax.core.Tracer) for x in geom):
        capacity = capacity_bucket(int(_count_kernel(*geom, **flags)))
    opt = lambda v: None if v is None else int(v)  # noqa: E731
    return _render_kernel(
        *geom, cast(colors), bg, cast(t_min), **flags, chunk=int(chunk), capacity=opt(capacity),
        max_per_tile=opt(max_per_tile), sh_degree=opt(sh_degree), return_info=bool(return_info),
    )


def count_overlaps(means, quats, scales, opacities, T_WC, K, width, height, *, tile=8,
                   near=0.01, log_scales=False, opacity_is_logit=True, eps2d=0.3,
                   alpha_min=1.0 / 255.0) -> int:
    """Number of (Gaussian, tile) overlaps :func:`render` must hold: pass a value at least this
    large as ``capacity`` when rendering under ``jit`` / ``grad`` / ``vmap`` (with margin for
    the poses to come, e.g. ``capacity_bucket(2 * count_overlaps(...))``). For ``(B, 4, 4)``
    poses, the largest count over the cameras. Arguments as for :func:`render`; eager only.
    """
    check_option(log_scales, "log_scales", (True, False))
    check_option(opacity_is_logit, "opacity_is_logit", (True, False))
    means = jnp.asarray(means)
    dtype = means.dtype if jnp.issubdtype(means.dtype, jnp.floating) else jnp.float32
    n = _check_geometry(means, quats, scales, opacities, T_WC, K)
    _check_static(dict(width=width, height=height, tile=tile), None, None)
    cast = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    geom = (cast(means), cast(quats), cast(scales), cast(opacities).reshape(n), cast(T_WC),
            cast(K), cast(near), cast(eps2d), cast(alpha_min))
    return int(_count_kernel(*geom, width=int(width), height=int(height), tile=int(tile),
                             log_scales=bool(log_scales), opacity_is_logit=bool(opacity_is_logit)))


def overlap_capacity(views, K, width, height, *, near=0.01, margin: int = 2) -> int:
    """A ``capacity`` for every render of ``views``: :func:`capacity_bucket` of ``margin`` x the
    most overlaps :func:`count_overlaps` finds in any of them (one capacity, so the renders
    share one compiled program; the margin leaves room for poses still to move). Each view is
    ``(means, quats, scales, opacities, T_WC, log_scales)``; eager only."""
    n = max(count_overlaps(means, quats, scales, jnp.reshape(opac, (-1,)), T_WC, K, width,
                           height, near=near, log_scales=bool(log_scales))
            for means, quats, scales, opac, T_WC, log_scales in views)
    return capacity_bucket(int(margin) * int(n))


def _project_all(means, quats, scales, opacities, T_WC, K, near, eps2d, alpha_min, *, width,
                 height, log_scales, opacity_is_logit):
    """``(poses (B, 4, 4), Projected with a leading camera axis)``."""
    Ts = T_WC[None] if T_WC.ndim == 2 else T_WC
    Ks = jnp.broadcast_to(K, Ts.shape[:1] + (3, 3))
    lin_scales = jnp.exp(scales) if log_scales else scales
    opac = jax.nn.sigmoid(opacities) if opacity_is_logit else opacities
    proj = jax.vmap(lambda T, Kc: project_gaussians(
        means, quats, lin_scales, opac, T, Kc, width, height, near=near, eps2d=eps2d,
        alpha_min=alpha_min))(Ts, Ks)
    return Ts, proj


@partial(jax.jit, static_argnames=("width", "height", "tile", "log_scales", "opacity_is_logit"))
def _count_kernel(*geom, width, height, tile, log_scales, opacity_is_logit):
    _, proj = _project_all(*geom, width=width, height=height, log_scales=log_scales,
                           opacity_is_logit=opacity_is_logit)
    return jnp.max(jax.vmap(lambda p: count_overlaps_projected(p, width, height, tile))(proj))


@partial(jax.jit, static_argnames=_STATIC)
def _render_kernel(means, quats, scales, opacities, T_WC, K, near, eps2d, alpha_min, colors,
                   background, t_min, *, width, height, tile, chunk, capacity, max_per_tile,
                   sh_degree, log_scales, opacity_is_logit, return_info):
    Ts, proj = _project_all(means, quats, scales, opacities, T_WC, K, near, eps2d, alpha_min,
                            width=width, height=height, log_scales=log_scales,
                            opacity_is_logit=opacity_is_logit)
    rgb_n = jax.vmap(lambda T: splat_colors(colors, means, T, sh_degree))(Ts)
    rgb, dep, alpha, info = rasterize(proj, rgb_n, width, height, tile=tile, chunk=chunk,
                                      capacity=capacity, max_per_tile=max_per_tile,
                                      alpha_min=alpha_min, t_min=t_min)
    rgb = rgb + (1.0 - alpha)[..., None] * background
    has = alpha >= 1e-6
    depth = jnp.where(has, dep / jnp.where(has, alpha, 1.0), 0.0)
    out = {"rgb": rgb, "depth": depth, "alpha": alpha}
    if return_info:
        counts = info["tile_counts"]
        over = counts > max_per_tile if max_per_tile is not None else jnp.zeros_like(counts, bool)
        out["info"] = dict(info, n_truncated_tiles=jnp.sum(over, (-2, -1)))
    if T_WC.ndim == 2:
        out = jax.tree_util.tree_map(lambda x: x[0], out)
    return out


def render_gaussians(g: Gaussians, T_WC, K, width, height, **kw):
    """:func:`render` of a :class:`~splatreg.core.types.Gaussians` (its ``log_scales`` is used).

    ``g`` is validated with :func:`~splatreg.core.types.validate_gaussians` and must carry
    ``colors``. Opacities are treated as logits (``opacity_is_logit=True``, what
    :func:`splatreg.io.load_ply` returns) unless ``opacity_is_logit=False`` is passed.
    """
    validate_gaussians(g, "g")
    if g.colors is None:
        raise ValueError("g.colors: missing (None); rendering needs (N, 3) RGB or (N, K, 3) SH")
    if "log_scales" in kw:
        raise ValueError("log_scales: taken from g.log_scales, do not pass it to render_gaussians")
    return render(g.means, g.quats, g.scales, g.opacities, g.colors, T_WC, K, width, height,
                  log_scales=g.log_scales, **kw)


# --------------------------------------------------------------------------- validation


def _shape(x, name):
    if x is None:
        raise ValueError(f"{name}: missing (got None)")
    return tuple(np.shape(x))


def _check_geometry(means, quats, scales, opacities, T_WC, K) -> int:
    ms = _shape(means, "means")
    if len(ms) != 2 or ms[1] != 3:
        raise ValueError(f"means: expected (N, 3), got shape {ms}")
    n = ms[0]
    if n == 0:
        raise ValueError("means: empty splat (0 Gaussians); at least one is required")
    for name, x, want in (("quats", quats, 4), ("scales", scales, 3)):
        s = _shape(x, name)
        if s != (n, want):
            raise ValueError(f"{name}: expected ({n}, {want}), got shape {s}")
    so = _shape(opacities, "opacities")
    if so not in ((n,), (n, 1)):
        raise ValueError(f"opacities: expected ({n},) or ({n}, 1), got shape {so}")
    st = _shape(T_WC, "T_WC")
    if st[-2:] != (4, 4) or len(st) not in (2, 3):
        raise ValueError(f"T_WC: expected a (4, 4) or (B, 4, 4) camera-to-world pose, got {st}")
    sk = _shape(K, "K")
    if sk != (3, 3) and not (len(st) == 3 and sk == (st[0], 3, 3)):
        want = "(3, 3)" if len(st) == 2 else f"(3, 3) or ({st[0]}, 3, 3)"
        raise ValueError(f"K: expected {want} pinhole intrinsics, got shape {sk}")
    return n


def _check_colors(colors, n: int) -> None:
    sc = _shape(colors, "colors")
    if not (sc == (n, 3) or (len(sc) == 3 and sc[0] == n and sc[2] == 3)):
        raise ValueError(f"colors: expected ({n}, 3) RGB or ({n}, K, 3) SH, got shape {sc}")
    if len(sc) == 3 and int(round(np.sqrt(sc[1]))) ** 2 != sc[1]:
        raise ValueError(f"colors: SH axis K={sc[1]} is not a square (1, 4, 9, 16)")
    if len(sc) == 3 and sc[1] > 16:
        raise ValueError(f"colors: SH axis K={sc[1]} exceeds degree 3 (K <= 16 supported)")


def _check_static(ints: dict, sh_degree, colors) -> None:
    for name, v in ints.items():
        if v is None and name in ("capacity", "max_per_tile"):
            continue
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            raise ValueError(f"{name}: expected a positive Python int (static), got {v!r}")
        if v <= 0:
            raise ValueError(f"{name}: must be positive, got {v}")
    if sh_degree is not None:
        if isinstance(sh_degree, bool) or not isinstance(sh_degree, (int, np.integer)):
            raise ValueError(f"sh_degree: expected None or an int in 0..3, got {sh_degree!r}")
        if np.ndim(colors) != 3:
            raise ValueError(f"sh_degree={sh_degree} given but colors are (N, 3) RGB, not SH")
        have = int(round(np.sqrt(np.shape(colors)[1]))) - 1
        if not 0 <= sh_degree <= have:
            raise ValueError(f"sh_degree: {sh_degree} outside 0..{have} (the degree of colors)")
