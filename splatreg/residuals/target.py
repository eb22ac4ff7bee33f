"""The prepared target: everything the residual terms of a solve read of the target, built once.

A :class:`PreparedTarget` is a pytree holding the target's points and validity mask, and, as the
terms ask for them (:class:`TargetNeeds`, from each term's ``target_needs(quality)``):

* the exact k-NN lists of every anchor, sized to the largest ``k`` any term needs (a shorter
  neighbourhood is a prefix of these lists);
* the :class:`~splatreg.search.index.SpatialIndex` (its cell measured on those lists);
* the warm-search :class:`~splatreg.search.warm.HopGraph` built from the lists;
* anchor normals per ``(knn, orient)`` request, with the neighbour lists their PCA used.

:func:`prepare_target` builds it; :func:`splatreg.solvers.base.prepare_objective` builds one per
solve and hands the same object to every term's ``prepare`` (so an ICP and an SDF term share one
index, one hop graph and one correspondence search), and :class:`splatreg.Tracker` builds one
for its fixed target and passes it to every frame's solve. With traced points (prepared inside
``jit``, as :func:`splatreg.register_batch` does) there is no host search: the hop lists come
from an exact index query.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from splatreg.core.device import to_device
from splatreg.core.validation import host_points, mask_of, points_of

__all__ = ["TargetNeeds", "PreparedTarget", "prepare_target", "merge_needs", "anchor_knn",
           "anchor_normals", "knn_cell", "is_traced"]


class TargetNeeds(NamedTuple):
    """What one term reads of the target: ``knn`` columns of k-NN lists (0: none), a spatial
    ``index``, the warm-search ``hop`` graph, and ``normals`` as ``((knn, orient), ...)``."""

    knn: int = 0
    index: bool = False
    hop: bool = False
    normals: tuple = ()


def merge_needs(needs) -> TargetNeeds:
    """The union of several terms' :class:`TargetNeeds` (the longest lists, every normal set)."""
    needs = list(needs)
    normals = tuple(sorted({n for x in needs for n in x.normals}))
    knn = max([x.knn for x in needs] + [k for k, _ in normals] + [0])
    return TargetNeeds(knn, any(x.index for x in needs), any(x.hop for x in needs), normals)


class PreparedTarget(eqx.Module):
    """A target prepared for the residual terms of a solve (see the module docstring).

    ``target`` is the target as handed in (a ``Gaussians``, ``Frame`` or points: what a user
    term's ``residual`` reads), ``points (M, 3)`` / ``mask (M,)`` its anchors, ``index`` /
    ``knn_ids (M, k)`` / ``hop`` ``None`` unless asked for, ``normals`` a dict from
    ``(knn, orient)`` to ``(normals (M, 3), neighbours (M, knn))``; ``needs`` what it was built
    for (static).
    """

    target: Any
    points: Any
    mask: Any
    index: Any = None
    knn_ids: Any = None
    hop: Any = None
    normals: dict = eqx.field(default_factory=dict)
    needs: TargetNeeds = eqx.field(default=TargetNeeds(), static=True)

    def normals_for(self, knn: int, orient: str):
        """``(normals, neighbours)`` prepared for ``(knn, orient)``; ``ValueError`` if absent."""
        try:
            return self.normals[(knn, orient)]
        except KeyError:
            raise ValueError(f"PreparedTarget: no normals prepared for knn={knn}, "
                             f"orient={orient!r} (built for {self.needs})") from None

    def covers(self, needs: TargetNeeds) -> bool:
        """Whether this target was prepared with everything ``needs`` asks for."""
        have = self.needs
        return (needs.knn <= have.knn and (have.index or not needs.index)
                and (have.hop or not needs.hop) and set(needs.normals) <= set(have.normals))


def prepare_target(target, needs: TargetNeeds = TargetNeeds(), *, target_mask=None,
                   points=None) -> PreparedTarget:
    """Build the :class:`PreparedTarget` of ``target`` for ``needs`` (once per target).

    ``points`` (optional) are the target's already validated anchor points. A target without
    points (``None``, a ``Frame`` without a point cloud) is accepted when ``needs`` asks for
    nothing: ``points`` and ``mask`` are then ``None``.
    """
    pts = points
    if pts is None:
        try:
            pts = points_of(target, "target")
        except ValueError:
            if needs != TargetNeeds():
                raise
            return PreparedTarget(target, None, None, needs=needs)
    mask = mask_of(target_mask, pts.shape[0], "target_mask")
    traced = is_traced(pts) or is_traced(mask)
    ids = dist = None
    if not traced and needs.knn and (needs.hop or needs.index or needs.normals):
        ids, dist = anchor_knn(pts, mask, needs.knn)
    index = _index(pts, mask, dist) if needs.index else None
    hop = _hop(pts, mask, ids, dist, index) if needs.hop else None
    normals = {(k, orient): anchor_normals(pts, mask, k, orient, return_neighbours=True,
                                           neighbours=ids)
               for k, orient in needs.normals}
    return PreparedTarget(target, pts, mask, index, ids, hop, normals, needs)


def _index(points, mask, dist):
    """The spatial index, its cell measured on the exact k-NN distances when there are any."""
    from splatreg.search.index import build_index, index_with_spacing

    if dist is not None:
        measured = knn_cell(np.asarray(dist), np.asarray(mask, bool))
        if measured is not None:
            return index_with_spacing(points, measured[1], measured[0], mask=mask)
    return build_index(points, mask=mask)


def _hop(points, mask, ids, dist, index):
    """The warm-search hop graph: from the host lists, else (traced points) from an exact index
    query of ``HOP_K`` neighbours; ``None`` when neither exists."""
    from splatreg.search.warm import HOP_K, hop_graph

    if ids is not None:
        return hop_graph(points, mask, ids, dist)
    if index is None:
        return None
    from splatreg.search.index import knn_query

    q_ids, q_dist = knn_query(index, points, min(HOP_K, int(points.shape[0])))
    return hop_graph(points, mask, q_ids, q_dist)


# --------------------------------------------------------------------------- inputs


def is_traced(x) -> bool:
    """Whether ``x`` is a JAX tracer (prepared inside ``jit`` / ``vmap``)."""
    return isinstance(x, jax.core.Tracer)


# --------------------------------------------------------------------------- host k-NN work


def _parked(points, m: np.ndarray) -> np.ndarray:
    """``points`` with the padded rows parked far away on a line, so they never enter a real
    neighbourhood (the kernels then see one shape per bucket)."""
    pts = np.asarray(points)
    valid = np.flatnonzero(m)
    if valid.size == 0:
        raise ValueError("target_mask: no valid target points")
    if valid.size == m.size:
        return pts
    lo, hi = pts[valid].min(0), pts[valid].max(0)
    ext = float(np.max(hi - lo)) or 1.0
    pad = np.flatnonzero(~m)
    parked = pts.copy()
    parked[pad] = hi + 10.0 * ext
    parked[pad, 0] += ext * np.arange(1, pad.size + 1)
    return parked


def anchor_knn(points, mask, k: int):
    """Exact k-NN lists of every row among the rows: ``(ids int32 (M, k'), dist (M, k'))``,
    ``k' = min(k, M)``, nearest first; ``ids`` on the device, ``dist`` a host (numpy) array in
    the points' dtype. Each valid row lists itself first, then its nearest valid rows; when
    fewer than ``k'`` rows are valid its remaining columns name a padded row at distance ``inf``
    (so :func:`splatreg.search.warm.hop_graph` sees a list holding every valid row). A padded row
    lists only itself, at distance 0. Host-side
    (:func:`splatreg.search.host.host_self_knn` over the valid rows only)."""
    from splatreg.search.host import host_self_knn

    m = np.asarray(mask, bool)
    pts = np.asarray(points)
    n, kk = m.size, min(int(k), m.size)
    valid = np.flatnonzero(m)
    if valid.size == 0:
        raise ValueError("target_mask: no valid target points")
    dt = np.dtype(jnp.asarray(points).dtype)
    if valid.size == n:
        d, i = host_self_knn(pts, kk)
        return jnp.asarray(i), d.astype(dt, copy=False)
    kv = min(kk, valid.size)
    prefix = bool(m[:valid.size].all())  # the bucket padding: valid rows first
    d_v, i_v = host_self_knn(pts[:valid.size] if prefix else pts[valid], kv)
    i_v = i_v if prefix else valid[i_v].astype(np.int32)
    if kv < kk:  # fewer valid rows than columns: a padded row at distance inf
        i_v = np.concatenate([i_v, np.full((valid.size, kk - kv), np.flatnonzero(~m)[0],
                                           np.int32)], axis=1)
        d_v = np.concatenate([d_v, np.full((valid.size, kk - kv), np.inf)], axis=1)
    pad = np.flatnonzero(~m).astype(np.int32)
    if prefix:
        ids = np.concatenate([i_v, np.repeat(pad[:, None], kk, axis=1)])
        dist = np.concatenate([d_v.astype(dt), np.zeros((pad.size, kk), dt)])
    else:
        ids = np.repeat(np.arange(n, dtype=np.int32)[:, None], kk, axis=1)
        dist = np.zeros((n, kk), dt)
        ids[valid], dist[valid] = i_v, d_v
    return to_device(ids), dist


def anchor_normals(points, mask, knn: int, orient: str = "propagate", *,
                   return_neighbours: bool = False, neighbours=None):
    """Unit normals of the valid rows of ``points`` (k-NN PCA over valid rows only, so padding
    never enters a neighbourhood); padded rows get ``+z``. Host-side, once per target.

    ``neighbours``: optional lists from :func:`anchor_knn` (same points, mask and ``>= knn``
    columns), reused instead of a new search. With ``return_neighbours`` also returns the
    ``(M, min(knn, M))`` int32 k-NN lists the PCA used (each valid row's nearest valid rows,
    itself first; padded rows list padded rows).
    """
    from splatreg.geometry.normals import estimate_anchor_normals

    m = np.asarray(mask, bool)
    pts = points if neighbours is not None else _parked(points, m)  # lists never cross padding
    if neighbours is None:
        normals, nb = estimate_anchor_normals(to_device(pts), knn=knn, orient=orient,
                                              return_neighbours=True)
    else:  # the given lists are the ones the PCA reads: no host round trip of a copy
        normals = estimate_anchor_normals(to_device(pts), knn=knn, orient=orient,
                                          neighbours=neighbours)
        k = min(knn, m.size)
        nb = neighbours if neighbours.shape[1] == k else neighbours[:, :k]
    if not m.all():
        normals = _plus_z_where_padded(normals, to_device(m))
    return (normals, to_device(nb, jnp.int32)) if return_neighbours else normals


@jax.jit
def _plus_z_where_padded(normals, mask):
    return jnp.where(mask[:, None], normals, jnp.zeros_like(normals).at[:, 2].set(1))


_CELL_COLUMN = 11  # the auto cell holds about 11 anchors within one cell of an anchor


def knn_cell(dist: np.ndarray, mask: np.ndarray):
    """``(spacing, cell)`` of an index measured on exact k-NN distance lists ``dist (M, k)``
    (self first) over the valid rows: the median nearest-distinct-neighbour distance and the
    median distance to the 11th other neighbour (the auto cell's definition), clamped to
    ``[s, 8 s]``. ``None`` when the lists are too short or the points (nearly) coincide."""
    if dist.shape[1] <= _CELL_COLUMN or not mask.any():
        return None
    pos, c = dist[mask, 1], dist[mask, _CELL_COLUMN]
    dup = pos <= 0
    if dup.any():  # exact duplicates: their nearest neighbour at a positive distance
        d = dist[mask][dup, 1:]
        pos[dup] = np.where(d > 0, d, np.inf).min(1)
    pos, c = pos[np.isfinite(pos)], c[np.isfinite(c)]
    if pos.size == 0 or c.size == 0:
        return None
    s = float(np.median(pos))
    cell = float(np.clip(np.median(c), s, 8 * s))
    return (s, cell) if s > 0 and np.isfinite(cell) and cell > 0 else None
