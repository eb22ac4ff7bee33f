"""ICP residual: point-to-point (3 rows per sample) or point-to-plane (1 row per sample).

For each source sample ``p_i`` at pose ``T``: ``q_i = T p_i``, its nearest target point ``y_i``
(re-found every iteration, exactly: inside the LM from the previous iteration's answers over the
target's k-NN lists with a distance certificate, :mod:`splatreg.search.warm`, falling back to the
target's :class:`splatreg.search.index.SpatialIndex`; a plain exact ``k = 1`` index query
otherwise) and

* point-to-point: ``r_i = q_i - y_i``, ``dr/d delta = sR [I, -[p_i]x, p_i]``;
* point-to-plane: ``r_i = n_i . (q_i - y_i)`` with ``n_i`` the target normal at ``y_i``
  (k-NN PCA, :func:`splatreg.geometry.normals.estimate_anchor_normals`),
  ``dr/d delta = [a, p_i x a, a . p_i]``, ``a = (sR)^T n_i``

(the ``p_i`` / ``a . p_i`` column only for Sim(3)). Correspondences are held fixed within one
linearisation (their derivative vanishes at a nearest neighbour); the rows are differentiable in
``T`` through ``q_i`` only.

Rejection: ``max_correspondence_distance`` drops pairs farther than it (each dropped pair adds
the constant ``rho(max_correspondence_distance)`` to the cost -- truncated least squares -- so a
step cannot lower the cost by pushing points out of range); ``trim`` keeps the closest fraction
of the remaining pairs. Diagnostics: ``rmse`` of the kept pair distances, ``overlap`` the fraction
of valid source samples whose nearest target point lies within the overlap distance
(``max_correspondence_distance``, else three median target point spacings).

With an adaptive :class:`~splatreg.residuals.robust.Truncated` kernel (the default set's) and no
cap, the LM bounds the search a few truncation scales out (:meth:`ICP.search_bound`,
:meth:`~splatreg.residuals.robust.Truncated.search_bound`): the rows off the overlap, which the
kernel cuts, stop searching there.
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from splatreg.core import lie
from splatreg.core.device import to_device
from splatreg.core.validation import check_option
from splatreg.residuals.base import (
    Rows, SearchResidual, TargetNeeds, dof_of, index_tiers, map_rows, plane_jacobian, opt_float,
    opt_int, point_jacobian, source_sample, warm_match,
)
from splatreg.residuals.robust import Truncated, resolve_robust
from splatreg.search.index import nearest

__all__ = ["ICP", "ICPState"]

_OVERLAP_SPACINGS = 3.0


class ICPState(eqx.Module):
    """Once-per-solve ICP state: target index / points / normals and the source sample."""

    index: Any
    target_points: Any
    target_normals: Any
    source_points: Any
    source_mask: Any
    max_distance: Any
    trim: Any
    overlap_distance: Any
    hop: Any  # splatreg.search.warm.HopGraph (warm-started search) or None
    chunk: int = eqx.field(static=True)


class ICP(SearchResidual):
    """``ICP(point_to_plane=False, weight=1.0, robust=None, *, max_correspondence_distance=None,
    trim=None, n_points=None, knn=None)``.

    Args:
        point_to_plane: point-to-plane (1 row, needs target normals) instead of point-to-point.
        weight, robust: as :class:`~splatreg.residuals.base.Residual`.
        max_correspondence_distance: absolute distance beyond which pairs are rejected (in the
            points' units); ``None`` keeps every pair. Held as an array leaf, so solves with
            different distances share one compiled program.
        trim: keep only the closest ``trim`` fraction of pairs, in ``(0, 1]``; ``None`` = all.
        n_points: source samples (deterministic random subset); ``None`` = every source point
            (the quality policy's ``n_points`` fills only :func:`splatreg.pipelines.register.default_residuals`).
        knn: normal-estimation neighbourhood (point-to-plane); ``None`` = the quality's ``knn``.
    """

    point_to_plane: bool = eqx.field(default=False, static=True)
    max_correspondence_distance: Any = None  # a 0-d array (traced: new values, no recompile)
    trim: Any = eqx.field(default=None, static=True)
    n_points: Any = eqx.field(default=None, static=True)
    knn: Any = eqx.field(default=None, static=True)

    def __init__(self, point_to_plane=False, weight=1.0, robust=None, *,
                 max_correspondence_distance=None, trim=None, n_points=None, knn=None):
        check_option(point_to_plane, "ICP.point_to_plane", (True, False))
        self.point_to_plane = bool(point_to_plane)
        self.weight = weight
        self.robust = robust
        mcd = opt_float(max_correspondence_distance, "ICP", "max_correspondence_distance")
        self.max_correspondence_distance = None if mcd is None else np.asarray(mcd, np.float64)
        self.trim = opt_float(trim, "ICP", "trim", lambda v: 0 < v <= 1, "in (0, 1]")
        self.n_points = opt_int(n_points, "ICP", "n_points", 1)
        self.knn = opt_int(knn, "ICP", "knn", 3)

    def dim(self) -> int:
        return 1 if self.point_to_plane else 3

    def requires(self) -> frozenset:
        return frozenset({"target_points", "source_points"})

    def target_needs(self, quality) -> TargetNeeds:
        """The index, the hop graph over ``max(knn, quality.knn)``-NN lists, and (point-to-plane)
        centroid-oriented normals: the sign of a normal cancels in ``r^2`` and ``J^T r``."""
        k = self._knn(quality)
        return TargetNeeds(max(k, quality.knn), index=True, hop=True,
                           normals=((k, "centroid"),) if self.point_to_plane else ())

    @property
    def traced_prepare(self) -> bool:
        return not self.point_to_plane  # normals are a host computation

    def prepare(self, target, source, *, quality, transform, source_mask=None, sample=None):
        """State over the :class:`~splatreg.residuals.target.PreparedTarget` ``target`` and the
        source sample (``sample``: the solve's shared ``(points, mask)``, else drawn here)."""
        dof_of(transform)
        tp, index = target.points, target.index
        normals = target.normals_for(self._knn(quality), "centroid")[0] \
            if self.point_to_plane else None
        sp, sm = sample if sample is not None else \
            source_sample(source, source_mask, self.n_points)
        dt = tp.dtype
        tau = None if self.max_correspondence_distance is None else \
            to_device(self.max_correspondence_distance, dt)
        overlap = tau if tau is not None else _spacing(index, tp, dt, _OVERLAP_SPACINGS)
        trim = None if self.trim is None else to_device(self.trim, dt)
        return ICPState(index, tp, normals, sp, sm, tau, trim, overlap, target.hop,
                        chunk=quality.jac_row_chunk)

    def _search(self, index, q, cap=None):
        """Nearest target anchor of each query: ``(idx (Q,), dist (Q,))`` (exact within
        ``cap``, the rejection distance: see :func:`splatreg.search.index.nearest`)."""
        return nearest(index, q, cap)

    def _correspond(self, T, p, state: ICPState, dof: int, found=None):
        """Rows, Jacobian (``dof`` columns, or None when 0) and match distance of sources ``p``
        (``found``: their ``(idx, dist)`` correspondences, else searched here)."""
        sR = T[:3, :3]
        q = lie.act(T, p)
        idx, dist = found if found is not None else \
            self._search(state.index, jax.lax.stop_gradient(q), state.max_distance)
        y = state.target_points[idx]
        if self.point_to_plane:
            nrm = state.target_normals[idx]
            r = jnp.sum(nrm * (q - y), -1, keepdims=True)
            J = plane_jacobian(sR, p, nrm, dof) if dof else None
        else:
            r = q - y
            J = point_jacobian(sR, p, dof) if dof else None
        return r, J, dist

    def _eval(self, T, state: ICPState, dof: int, match=None):
        if match is None:
            r, J, dist = map_rows(lambda p: self._correspond(T, p, state, dof),
                                  (state.source_points,), state.chunk)
        else:
            r, J, dist = map_rows(lambda p, i, d: self._correspond(T, p, state, dof, (i, d)),
                                  (state.source_points,) + tuple(match), state.chunk)
        return _select(r, dist, state), J

    def match(self, T, state: ICPState, prev, hops: int = 1, beyond=None, bound=None):
        # `beyond`: the cap of every term sharing this search (None when one reads them all);
        # `bound`: a SearchBound from search_bound's distance (see PreparedResidual)
        return warm_match(lambda q: self._search(state.index, q, beyond), T,
                          state.source_points, state.hop, prev, hops, beyond,
                          bound=bound, **index_tiers(state.index, beyond))

    def rejects_beyond(self, state: ICPState):
        # a pair beyond the cap only counts as "beyond the cap" (_select): its distance, its
        # anchor and the overlap test (whose distance is the cap) do not read the exact value
        return state.max_distance

    def search_bound(self, state: ICPState, scale, stats):
        # an adaptive truncated kernel, no cap and no trim: a row beyond the truncation scale
        # costs a constant whatever its match. The bound keeps the overlap test's rows exact.
        kernel = resolve_robust(self.robust)
        if not (isinstance(kernel, Truncated) and kernel.scale is None
                and state.max_distance is None and state.trim is None):
            return None
        b = kernel.search_bound(scale, stats["overlap_estimate"], stats["trimmed_rmse"])
        return jnp.maximum(b, state.overlap_distance)


def _select(r, dist, state: ICPState) -> Rows:
    """Masks (padding, max distance, trimming), the truncation floor and the diagnostics."""
    dist = jax.lax.stop_gradient(dist)
    valid = state.source_mask & jnp.isfinite(dist)
    keep = valid
    n_floor, floor = 0, 0.0
    if state.max_distance is not None:
        keep = valid & (dist <= state.max_distance)
        n_floor, floor = jnp.sum(valid & ~keep), state.max_distance
    if state.trim is not None:  # keep the k closest by rank (ties cannot over-keep)
        n_keep = jnp.sum(keep)
        k = jnp.maximum(jnp.floor(state.trim * n_keep).astype(jnp.int32), 1)
        order = jnp.argsort(jnp.where(keep, dist, jnp.inf))
        ar = jnp.arange(order.shape[0], dtype=jnp.int32)
        rank = jnp.zeros_like(ar).at[order].set(ar)
        keep = keep & (rank < k)
    n_keep = jnp.sum(keep)
    n_valid = jnp.maximum(jnp.sum(valid), 1)
    stats = {
        "rmse": jnp.sqrt(jnp.sum(jnp.where(keep, dist * dist, 0)) / jnp.maximum(n_keep, 1)),
        "overlap": jnp.sum(valid & (dist <= state.overlap_distance)) / n_valid,
        "n_inliers": n_keep,
    }
    return Rows(r, keep, stats, n_floor, floor, dist)


def _spacing(index, points, dtype, factor=1.0):
    """``factor`` x the typical target point spacing: the index's median-spacing estimate (a
    bounding-box estimate when every point coincides)."""
    return _spacing_jit(to_device(getattr(index, "spacing", 0.0), dtype), points,
                        to_device(factor, dtype))


@jax.jit
def _spacing_jit(s, points, factor):
    ext = jnp.max(points, 0) - jnp.min(points, 0)
    box = (jnp.prod(jnp.maximum(ext, 1e-12)) / points.shape[0]) ** (1 / 3)
    return (factor * jnp.where(s > 0, s, box)).astype(s.dtype)
