"""Gaussian-SDF field: a kernel-weighted signed-distance proxy with its exact gradient.

The proxy (anchors ``q_i`` = Gaussian means, unit outward normals ``n_i``, bandwidth ``sigma``)::

    w_i(p) = omega_i * exp(-|p - q_i|^2 / (2 sigma^2))      omega_i = 1, or sigmoid(opacity_i)
    W = sum_i w_i,   q~ = sum_i w_i q_i / W,   S_n = sum_i w_i n_i,   n~ = S_n / |S_n|
    d(p) = (p - q~) . n~                                     (> 0 outside for outward normals)

and its closed-form spatial gradient (``u = p - q~``, ``a_i = p - q_i``, ``c_i = q_i - q~``)::

    dq~/dp = Cov_w / sigma^2,   Cov_w = (1/W) sum_i w_i c_i c_i^T
    grad d = n~ - Cov_w n~ / sigma^2 - (1 / (sigma^2 |S_n|)) sum_i w_i (n_i . x) a_i,
    x = u - d n~

(derivation: ``dw_i/dp = -w_i a_i / sigma^2``; ``grad d = (du/dp)^T n~ + (dn~/dp)^T u`` with
``dn~/dp = (I - n~ n~^T) dS_n/dp / |S_n|`` and ``(I - n~ n~^T) u = x``).

**Opacity.** With ``use_opacity`` the shell multiplies each kernel weight by
``sigmoid(opacities)``: :func:`splatreg.io.load_ply` keeps the stored logits, so the activation
is always applied. A caller holding already-activated opacities passes them as ``weights`` to the
array kernels instead.

**Numerics and support.** Every ratio above is invariant to a common per-query factor on the
weights, so the kernels evaluate ``w_i`` relative to the nearest contributing anchor (no
underflow at any distance, in float32 or float64) and track the true weight sum in log space. A
query has *support* when ``W >= 1e-12`` (an anchor within about 7.4 sigma at unit weight) and
``|S_n| > sqrt(eps) W`` (the normals do not cancel). With support the gradient is the exact
closed form; without it (degenerate far queries, where the reference's weight-sum clamp would
activate) the gradient falls back to the bounded unit normal ``n~``. If no anchor contributes at
all (every anchor beyond the truncation radius, or zero weights) the field falls back to the
nearest anchor: ``n~ = n_nearest`` and ``d = (p - q_nearest) . n_nearest``.

**Truncation.** :func:`sdf_field_trunc` keeps, per query, the ``k`` nearest anchors (exact
chunked brute force, or :func:`splatreg.search.index.knn_query` when an index is given -- the
same neighbours either way) and zeroes the weight of those beyond ``trunc_sigmas * sigma``. All
sums run over that set, so its gradient is the exact gradient of the truncated proxy; it equals
the full field when ``k = M`` and the radius covers every anchor.

**Precision.** The truncated path works in per-query relative coordinates. The full path forms
its moments with one ``(chunk, M) @ (M, 25)`` product about the anchor centroid, so in float32
its relative error grows like ``eps * (R / sigma)^2`` for a cloud of radius ``R``; use float64 or
the truncated path when ``R / sigma`` is in the thousands.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from splatreg.core.types import validate_gaussians, validate_points
from splatreg.core.validation import as_positive_int
from splatreg.search.host import knn_brute, map_chunks, pairwise_sq_dists
from splatreg.core.validation import check_option
from splatreg.core.torch_compat import torch_compat

__all__ = ["gaussian_sdf", "gaussian_sdf_grad", "sdf_field", "sdf_field_trunc", "field_inputs",
           "trunc_block", "finalize_field"]

_LOG_W_FLOOR = math.log(1e-12)
_HI = jax.lax.Precision.HIGHEST  # no reduced-precision (TF32) contractions on GPU


def _ein(spec, *ops):
    return jnp.einsum(spec, *ops, precision=_HI)


# --------------------------------------------------------------------------- kernels


def field_inputs(anchors, normals, weights, points, anchor_mask):
    """Cast to the points' dtype; fold the validity mask into the per-anchor weights."""
    dt = points.dtype if jnp.issubdtype(points.dtype, jnp.floating) else jnp.float32
    q = jnp.asarray(anchors, dt)
    n = jnp.asarray(normals, dt)
    m = q.shape[0]
    valid = jnp.ones((m,), bool) if anchor_mask is None else jnp.asarray(anchor_mask, bool)
    om = jnp.ones((m,), dt) if weights is None else jnp.reshape(jnp.asarray(weights, dt), (m,))
    return jnp.asarray(points, dt), q, n, jnp.where(valid, om, 0), valid


def finalize_field(m0, u, cov, s, bc, log_w, a_near, n_near, inv_s2):
    """(d, n~, grad) from the weighted moments of one block of queries.

    ``m0`` (C,) relative weight sum, ``u`` (C,3) = p - q~, ``cov`` (C,3,3) = Cov_w, ``s`` (C,3) =
    S_n, ``bc`` (C,3,3) = sum w c_i n_i^T (relative weights), ``log_w`` (C,) true log W,
    ``a_near`` / ``n_near`` (C,3) offset to / normal of the nearest anchor.
    """
    dt = u.dtype
    has = m0 > 0
    s_norm = jnp.linalg.norm(s, axis=-1)
    coherent = has & (s_norm > jnp.sqrt(jnp.finfo(dt).eps) * m0)
    s_safe = jnp.where(coherent, s_norm, 1)
    nn_norm = jnp.linalg.norm(n_near, axis=-1, keepdims=True)
    n_fb = n_near / jnp.where(nn_norm > 0, nn_norm, 1)
    nt = jnp.where(coherent[:, None], s / s_safe[:, None], n_fb)
    d = jnp.where(has, jnp.sum(u * nt, -1), jnp.sum(a_near * n_fb, -1))
    x = u - d[:, None] * nt
    sx = jnp.sum(s * x, -1)
    term_cov = _ein("cij,cj->ci", cov, nt) * inv_s2
    term_n = (u * sx[:, None] - _ein("cij,cj->ci", bc, x)) * (inv_s2 / s_safe)[:, None]
    supported = coherent & (log_w >= _LOG_W_FLOOR)
    grad = jnp.where(supported[:, None], nt - term_cov - term_n, nt)
    return d, nt, grad


def _full_block(p, qc, feats, n, om, valid, inv_s2):
    """Moments over every anchor for a block of (centred) queries: one (C, M) @ (M, 25) product."""
    d2 = jnp.where(valid[None, :], pairwise_sq_dists(p, qc), jnp.inf)
    i_near = jnp.argmin(d2, axis=1)
    d2min = jnp.take_along_axis(d2, i_near[:, None], axis=1)[:, 0]
    base = jnp.where(jnp.isfinite(d2min), d2min, 0)
    w = om[None, :] * jnp.exp(-(d2 - base[:, None]) * (0.5 * inv_s2))
    mom = jnp.matmul(w, feats, precision=_HI)
    m0 = mom[:, 0]
    m0s = jnp.where(m0 > 0, m0, 1)[:, None]
    qt = mom[:, 1:4] / m0s
    cov = mom[:, 4:13].reshape(-1, 3, 3) / m0s[..., None] - qt[:, :, None] * qt[:, None, :]
    s = mom[:, 13:16]
    bc = mom[:, 16:25].reshape(-1, 3, 3) - qt[:, :, None] * s[:, None, :]
    log_w = jnp.log(m0) - base * (0.5 * inv_s2)
    return m0, p - qt, cov, s, bc, log_w, p - qc[i_near], n[i_near]


def trunc_block(p, idx, q, n, om, valid, inv_s2, r2):
    """Moments over each query's gathered neighbours ``idx`` (C, k), in relative coordinates."""
    m = q.shape[0]
    ok = (idx >= 0) & (idx < m)
    idx = jnp.clip(idx, 0, m - 1)
    a = p[:, None, :] - q[idx]
    ng = n[idx]
    d2 = jnp.where(ok & valid[idx], jnp.sum(a * a, -1), jnp.inf)
    i0 = jnp.argmin(d2, axis=1)
    d2min = jnp.take_along_axis(d2, i0[:, None], axis=1)[:, 0]
    base = jnp.where(jnp.isfinite(d2min), d2min, 0)
    w = jnp.where(d2 <= r2, om[idx] * jnp.exp(-(d2 - base[:, None]) * (0.5 * inv_s2)), 0)
    m0 = jnp.sum(w, 1)
    m0s = jnp.where(m0 > 0, m0, 1)
    u = _ein("ck,cki->ci", w, a) / m0s[:, None]
    a2 = _ein("ck,cki,ckj->cij", w, a, a) / m0s[:, None, None]
    cov = a2 - u[:, :, None] * u[:, None, :]
    s = _ein("ck,cki->ci", w, ng)
    bc = u[:, :, None] * s[:, None, :] - _ein("ck,cki,ckj->cij", w, a, ng)
    log_w = jnp.log(m0) - base * (0.5 * inv_s2)
    near = jnp.take_along_axis(a, i0[:, None, None], axis=1)[:, 0]
    n_near = jnp.take_along_axis(ng, i0[:, None, None], axis=1)[:, 0]
    return m0, u, cov, s, bc, log_w, near, n_near


def _field_full(anchors, normals, weights, points, sigma, chunk_size, anchor_mask):
    p, q, n, om, valid = field_inputs(anchors, normals, weights, points, anchor_mask)
    cnt = jnp.maximum(jnp.sum(valid), 1).astype(p.dtype)
    centre = jnp.sum(jnp.where(valid[:, None], q, 0), axis=0) / cnt
    qc = q - centre
    outer = lambda a, b: (a[:, :, None] * b[:, None, :]).reshape(-1, 9)  # noqa: E731
    feats = jnp.concatenate([jnp.ones_like(qc[:, :1]), qc, outer(qc, qc), n, outer(qc, n)], 1)
    inv_s2 = 1 / jnp.asarray(sigma, p.dtype) ** 2

    def block(xs):
        return finalize_field(*_full_block(xs[0], qc, feats, n, om, valid, inv_s2), inv_s2)

    return map_chunks(block, (p - centre,), chunk_size)


def _field_trunc(anchors, normals, weights, points, sigma, k, trunc_sigmas, index, chunk_size,
                 anchor_mask):
    p, q, n, om, valid = field_inputs(anchors, normals, weights, points, anchor_mask)
    sig = jnp.asarray(sigma, p.dtype)
    inv_s2 = 1 / sig**2
    r2 = (jnp.asarray(trunc_sigmas, p.dtype) * sig) ** 2
    if index is None:
        def neighbours(x):
            return knn_brute(q, x, k, anchor_mask=anchor_mask, chunk_size=x.shape[0])[0]
    else:
        from splatreg.search.index import knn_query

        def neighbours(x):
            return knn_query(index, x, k)[0]

    def block(xs):
        idx = neighbours(xs[0])
        return finalize_field(*trunc_block(xs[0], idx, q, n, om, valid, inv_s2, r2), inv_s2)

    return map_chunks(block, (p,), chunk_size)


_full_jit = jax.jit(_field_full, static_argnums=(5,))
_trunc_jit = jax.jit(_field_trunc, static_argnums=(5, 8))


def sdf_field(anchors, normals, weights, points, sigma, *, chunk_size: int = 2048,
              anchor_mask=None, with_normal: bool = False):
    """Full Gaussian-SDF field over every anchor: ``(d (N,), grad d (N, 3))`` (jit-able kernel).

    Args:
      anchors: ``(M, 3)`` anchor positions ``q_i``.
      normals: ``(M, 3)`` unit outward anchor normals ``n_i``.
      weights: ``(M,)`` per-anchor weights ``omega_i`` (e.g. activated opacities) or ``None``.
      points: ``(N, 3)`` queries; their dtype is the computation and output dtype.
      sigma: kernel bandwidth (> 0, may be traced).
      chunk_size: queries per ``lax.map`` block (static); memory is ``O(chunk_size * M)``.
      anchor_mask: optional ``(M,)`` bool; ``False`` anchors (padding) never contribute.
      with_normal: also return the unit normal proxy ``n~`` as a third output.

    Returns:
      ``(d, grad)`` (or ``(d, grad, n~)``); see the module docstring for support and fallbacks.
    """
    d, nt, g = _full_jit(anchors, normals, weights, points, sigma, int(chunk_size), anchor_mask)
    return (d, g, nt) if with_normal else (d, g)


def sdf_field_trunc(anchors, normals, weights, points, sigma, *, k: int, trunc_sigmas,
                    index=None, chunk_size: int = 2048, anchor_mask=None,
                    with_normal: bool = False):
    """Truncated Gaussian-SDF field over each query's ``k`` nearest anchors (jit-able kernel).

    Arguments as :func:`sdf_field`, plus ``k`` (static, ``1 <= k <= M``), ``trunc_sigmas``
    (anchors beyond ``trunc_sigmas * sigma`` get zero weight; may be traced) and ``index``, an
    optional :class:`splatreg.search.index.SpatialIndex` over ``anchors`` serving the top-k
    search (built with the same mask as ``anchor_mask``). Without an index the search is the
    exact chunked brute-force scan; the neighbour sets, hence the fields, are the same.
    """
    d, nt, g = _trunc_jit(anchors, normals, weights, points, sigma, int(k), trunc_sigmas, index,
                          int(chunk_size), anchor_mask)
    return (d, g, nt) if with_normal else (d, g)


# --------------------------------------------------------------------------- shell


@torch_compat
def gaussian_sdf(gaussians, points, *, sigma, normals=None, trunc_sigmas=None, use_opacity=False,
                 knn=50, chunk_size=2048, index=None):
    """Sample the Gaussian-SDF proxy and its unit surface normal ``n~`` at ``points``.

    See the module docstring for the proxy, support and fallbacks.

    Args:
      gaussians: the splat providing the anchors; only ``means`` (and ``opacities`` with
        ``use_opacity``) are read.
      points: ``(N, 3)`` queries in the splat's frame.
      sigma: kernel bandwidth in the means' units; required, must be > 0.
      normals: optional ``(M, 3)`` anchor normals; ``None`` estimates them once with
        :func:`splatreg.geometry.normals.estimate_anchor_normals` (``knn`` neighbours).
      trunc_sigmas: ``None`` uses every anchor; a value > 0 keeps each query's
        ``min(knn, M)`` nearest anchors and zeroes those beyond ``trunc_sigmas * sigma``.
      use_opacity: multiply each kernel weight by ``sigmoid(opacities)`` (stored logits).
      knn: normal-estimation neighbourhood, and the truncated top-k size.
      chunk_size: queries per block, bounding the ``(chunk, M)`` intermediates.
      index: optional :class:`splatreg.search.index.SpatialIndex` over the means serving the
        truncated top-k search (same result); ignored when ``trunc_sigmas`` is ``None``.

    Returns:
      ``(sdf (N,), n~ (N, 3))`` in ``points``' dtype: signed distances (> 0 outside) and unit
      normals of the proxy. (For the true gradient use :func:`gaussian_sdf_grad`.)

    Raises:
      ValueError: empty splat, mismatched normals, malformed points, or ``sigma <= 0`` (also
      ``trunc_sigmas <= 0``, ``knn < 1``, ``chunk_size < 1``).
    """
    d, nt, _ = _shell(gaussians, points, sigma, normals, trunc_sigmas, use_opacity, knn,
                      chunk_size, index)
    return d, nt


@torch_compat
def gaussian_sdf_grad(gaussians, points, *, sigma, normals=None, use_opacity=False, knn=50,
                      chunk_size=2048, trunc_sigmas=None, index=None):
    """Signed distance and its EXACT spatial gradient ``grad_p d``, in closed form (no autodiff).

    Same proxy, arguments and errors as :func:`gaussian_sdf` (``index`` is an additive extension
    serving the truncated top-k search). The gradient is the closed-form field gradient of the
    module docstring, exact (matches central differences to ~1e-8 in float64) wherever the field
    has support, over the same (possibly truncated) anchor set as the value; at degenerate far
    queries it falls back to the bounded unit normal ``n~``.

    Returns:
      ``(sdf (N,), grad (N, 3))`` where ``grad`` is ``grad_p d`` -- not the surface normal.
    """
    d, _, g = _shell(gaussians, points, sigma, normals, trunc_sigmas, use_opacity, knn,
                     chunk_size, index)
    return d, g


def _shell(gaussians, points, sigma, normals, trunc_sigmas, use_opacity, knn, chunk_size, index):
    g = validate_gaussians(gaussians, "gaussians")
    pts = jnp.asarray(validate_points(points, "points"))
    if not jnp.issubdtype(pts.dtype, jnp.floating):  # pragma: no cover - validate_points checks
        raise ValueError("points: expected a floating dtype")
    _check_positive(sigma, "sigma")
    check_option(use_opacity, "use_opacity", (True, False))
    knn = as_positive_int(knn, "knn")
    chunk_size = as_positive_int(chunk_size, "chunk_size")
    means = jnp.asarray(g.means, pts.dtype)
    m = int(means.shape[0])
    if normals is None:
        from splatreg.geometry.normals import estimate_anchor_normals

        nrm = estimate_anchor_normals(means, knn=max(3, knn))
    else:
        nrm = validate_points(normals, "normals")
        if tuple(nrm.shape) != (m, 3):
            raise ValueError(
                f"normals: expected ({m}, 3) to match the splat's {m} means, got {tuple(nrm.shape)}"
            )
    weights = jax.nn.sigmoid(jnp.reshape(jnp.asarray(g.opacities, pts.dtype), (m,))) \
        if use_opacity else None
    if trunc_sigmas is None:
        d, g, nt = sdf_field(means, nrm, weights, pts, sigma, chunk_size=chunk_size,
                             with_normal=True)
    else:
        _check_positive(trunc_sigmas, "trunc_sigmas")
        d, g, nt = sdf_field_trunc(means, nrm, weights, pts, sigma, k=min(knn, m),
                                   trunc_sigmas=trunc_sigmas, index=index,
                                   chunk_size=chunk_size, with_normal=True)
    return d, nt, g


def _check_positive(x, name: str) -> None:
    """Concrete scalars must be finite and > 0; traced values pass (checked by the caller)."""
    if isinstance(x, jax.core.Tracer):
        return
    try:
        v = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name}: expected a positive scalar, got {x!r}") from e
    if v.shape != () or not np.isfinite(v) or v <= 0:
        raise ValueError(f"{name}: expected a finite scalar > 0, got {x!r}")

