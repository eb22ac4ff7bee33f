"""The ICP residual with the kd-tile nearest-neighbour search (:mod:`splatreg.search.tiles`).

:class:`TiledICP` is :class:`splatreg.residuals.ICP` (same fields, rows, Jacobians, rejection,
trimming, diagnostics) except for how each iteration finds the nearest target point: the exact
kd-tile search instead of the voxel-hash index. Both return the brute-force nearest neighbour
(and identical distances), so a solve with either converges to the same pose; the source sample
is stored in kd-tile order (sums run in another order: results agree to round-off), and among
exactly tied target points the chosen one may differ.

:func:`with_tiled_search` swaps every plain ``ICP`` of a residual list for its ``TiledICP`` twin;
:func:`splatreg.pipelines.batch.register_batch` uses it (``search="tiled"``) because the tile search is
fixed-shape with a short data-dependent tail, which suits ``lax.map`` / ``shard_map`` better than
the multi-tier hash search.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

from splatreg.search import tiles as tn
from splatreg.residuals import ICP
from splatreg.residuals.icp import ICPState, _select

__all__ = ["TiledICP", "with_tiled_search", "plain_residuals"]


class TiledICP(ICP):
    """:class:`~splatreg.residuals.ICP` whose correspondences come from
    :func:`splatreg.search.tiles.tiled_nearest` (see the module docstring)."""

    def prepare(self, target, source, *, quality, transform, source_mask=None, sample=None):
        st: ICPState = super().prepare(target, source, quality=quality, transform=transform,
                                       source_mask=source_mask, sample=sample)
        tiles = tn.build_tiles(st.target_points, target.mask)
        n = st.source_points.shape[0]
        depth, size = tn.tile_layout(n, tn._QUERY_TILE)
        perm = tn.kd_order(st.source_points, st.source_mask, depth, size)
        inside = perm < n
        rows = jnp.where(inside, perm, 0)
        sp = st.source_points[rows]
        sm = inside & st.source_mask[rows]
        # padded / masked rows sort last: give them the last valid row's position so the final
        # query tiles stay compact (they never count: their mask is False)
        last = sp[jnp.maximum(jnp.sum(sm) - 1, 0)]
        sp = jnp.where(sm[:, None], sp, last)
        return eqx.tree_at(lambda s: (s.index, s.source_points, s.source_mask), st,
                           (tiles, sp, sm))

    def _search(self, index, q, cap=None):  # exact everywhere: a cap only allows less
        return tn.tiled_nearest(index, q)

    reorders_rows = False  # the rows are in kd-tile order already (also spatially coherent)

    def _eval(self, T, state: ICPState, dof: int, match=None):
        # all rows at once: the tiled search wants every query, in kd order
        r, J, dist = self._correspond(T, state.source_points, state, dof, match)
        return _select(r, dist, state), J


def _twin(r: ICP, cls):
    return cls(r.point_to_plane, r.weight, r.robust,
               max_correspondence_distance=r.max_correspondence_distance, trim=r.trim,
               n_points=r.n_points, knn=r.knn)


def with_tiled_search(residuals) -> tuple:
    """``residuals`` with every plain ``ICP`` (exact type) replaced by a :class:`TiledICP`."""
    return tuple(_twin(r, TiledICP) if type(r) is ICP else r for r in residuals)


def plain_residuals(residuals) -> tuple:
    """Inverse of :func:`with_tiled_search` (for reporting: ``TiledICP`` shows as ``ICP``)."""
    return tuple(_twin(r, ICP) if type(r) is TiledICP else r for r in residuals)
