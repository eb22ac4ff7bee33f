"""Exact radius / k-nearest / box queries over a point set through a voxel-hash grid.

:class:`SpatialIndex` (built by :func:`build_index`) is a pytree: its arrays are leaves and the
hash-table size is static metadata, and every array shape depends only on the anchor count ``M``.
So an index built inside ``jit`` (or passed into it) reuses one compiled program for every cloud
padded to the same ``M`` (use ``mask`` for the padded rows).

Every query returns what a brute-force scan returns; the grid only prunes which anchors are
distance-tested (see :mod:`splatreg.search.grid` and :mod:`splatreg.search.exact` for how each answer is
certified). Distances are Euclidean, computed as ``sqrt(sum((a - q)**2))`` in the promoted dtype
of queries and anchors. Among anchors at exactly equal distance the returned order (and, for
``knn``, which tied anchor fills the last slot) follows the internal bucket order rather than
the anchor index; distances always match brute force.

JAX-native entry points (pure, jit/vmap-able, index passed as an argument):
:func:`knn_query` and :func:`nearest`; for a certified warm search (:mod:`splatreg.search.warm`),
:func:`nearest_within` (one bounded box per query, with a flag saying whether its answer is
certified) and :func:`cell_anchor` (a start anchor per query). The methods of
:class:`SpatialIndex` are the documented host-side API: they validate inputs and raise
:class:`ValueError` naming the problem, and return ``jax.Array`` results (indices int32).
They and the constructor also take torch tensors (:mod:`splatreg.core.torch_compat`): the index
holds JAX arrays, and a call with torch inputs returns torch tensors.
"""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from splatreg.search import grid as _grid
from splatreg.search.exact import block_knn, knn_ids, leaf_nearest
from splatreg.core.device import to_device
from splatreg.core.types import Gaussians, validate_points
from splatreg.core.torch_compat import torch_compat, torch_compat_methods
from splatreg.program_store import stored_program

from splatreg.search.radius import (
    _check_radius, _check_bound, _slack, _pow2, _radius_ranges, _box_ranges, _radius_expand, _region_expand, _in_box, _radius_brute, _cat_pairs,
)

__all__ = ["SpatialIndex", "build_index", "knn_query", "nearest", "nearest_leaves",
           "nearest_within", "cell_anchor"]

_GRID_KEYS = ("sx", "sy", "sz", "perm", "start", "leaf_lo", "leaf_hi", "origin",
              "order_shift")
_RADIUS_CHUNK = 4096  # queries per step of the looped :meth:`SpatialIndex.radius`
_BOX_CELLS = 4  # nearest_within: cells a side of a query's box, at most
_BOX_SLOTS = 256  # ... and anchors distance-tested in it, at most


@partial(jax.jit, static_argnames=("n_sb",))
def _build_traced(points, valid, cell, n_sb: int):
    """One program per (M, dtype): ``cell`` NaN means auto."""
    spacing, cell = _cell(points, valid, cell)
    return spacing, cell, _grid.build_grid(points, valid, cell, n_sb)


def _cell(points, valid, cell):
    spacing, auto_cell = _grid.estimate_spacing(points, valid)
    return spacing, jnp.where(jnp.isnan(cell), auto_cell, cell).astype(points.dtype)


@partial(jax.jit, static_argnames=("n_sb",))
def _build_keys(points, valid, cell, n_sb: int):
    spacing, cell = _cell(points, valid, cell)
    return spacing, cell, _grid.grid_keys(points, valid, cell, n_sb)


_from_perms = jax.jit(_grid.grid_from_perms, static_argnames=("n_sb",))


# the grid keys alone (the spacing given): ``cell`` must be an array (a traced operand)
_keys_only = stored_program(_grid.grid_keys, name="splatreg.search.grid.grid_keys")


def _build(points, valid, cell, n_sb: int, spacing=None):
    """``(spacing, cell, grid arrays)``. Concrete points: the two sorts run on the host
    (:func:`splatreg.search.grid.host_sort_perm`, the same permutations, cheaper than XLA's sort
    on CPU) between two compiled halves; traced points (an index built inside ``jit``): one
    traced program. A given ``spacing`` (concrete, with a concrete ``cell``) skips the
    estimate."""
    if any(isinstance(x, jax.core.Tracer) for x in (points, valid, cell)):
        return _build_traced(points, valid, cell, n_sb)
    if spacing is None:
        spacing, cell, keys = _build_keys(points, valid, cell, n_sb)
    else:
        keys = _keys_only(points, valid, jnp.asarray(cell, points.dtype), n_sb)
    pb, ph = (_grid.host_sort_perm(keys[k]) for k in ("bucket", "hilbert"))
    return spacing, cell, _from_perms(points, valid, keys, pb, ph, n_sb)


def _check_cell(cell, dtype):
    if cell is None:
        return None
    if isinstance(cell, (bool, np.bool_)):
        raise ValueError(f"cell: expected a positive voxel edge, got {cell!r}")
    if isinstance(cell, jax.core.Tracer):
        if cell.shape != ():
            raise ValueError(f"cell: expected a scalar, got shape {tuple(cell.shape)}")
        return cell
    try:
        c = float(np.asarray(cell).reshape(()))
    except (TypeError, ValueError) as e:
        raise ValueError(f"cell: expected a positive scalar voxel edge, got {cell!r}") from e
    if not (math.isfinite(c) and c > 0):
        raise ValueError(f"cell: must be > 0 and finite, got {c!r}")
    return to_device(c, dtype)


def _check_mask(mask, m: int):
    if mask is None:
        return to_device(np.ones((m,), bool))
    shape = tuple(np.shape(mask))
    if shape != (m,):
        raise ValueError(f"mask: expected shape ({m},) (one flag per point), got {shape}")
    return to_device(mask, bool)


def _check_k(k) -> int:
    ok = isinstance(k, (int, np.integer)) and not isinstance(k, (bool, np.bool_)) and k >= 1
    if not ok:
        raise ValueError(f"k: expected an integer >= 1, got {k!r}")
    return int(k)


def _check_queries(queries, full: bool):
    if full:
        q = validate_points(queries, "queries")
    else:
        q = queries
        if getattr(q, "ndim", None) != 2 or q.shape[-1] != 3:
            raise ValueError(f"queries: expected (Q, 3), got shape {tuple(np.shape(q))}")
        if not jnp.issubdtype(q.dtype, jnp.floating):
            raise ValueError(f"queries: expected a floating dtype, got {q.dtype}")
    return jnp.asarray(q)


class SpatialIndex:
    """A voxel-hash grid over a point set supporting radius / knn / region queries.

    Build once from a ``(M, 3)`` point array (or a :class:`~splatreg.core.types.Gaussians` via
    :func:`build_index`), then query repeatedly. All queries return results IDENTICAL to a
    brute-force scan: the grid only prunes which anchors are distance-tested, never the answer.

    Args:
      points: ``(M, 3)`` positions to index (the anchor means), ``M >= 1``, finite floats.
      cell: voxel edge in the points' units. ``None`` auto-derives it from the median anchor
        spacing ``s`` (nearest distinct neighbour, over 128 strided anchors of an evenly strided
        subset of at most 32768) and the local dimension: about 11 anchors within one cell of
        an anchor, i.e. ``4 s`` on a uniformly sampled surface and ``2.5 s`` in a uniform volume
        (clamped to ``[s, 8 s]``). Radii up to 2.5 cells are served from the grid (wider ones
        scan every anchor); knn queries far from the anchors prune runs of 32 anchors by their
        bounding boxes instead. Must be > 0. Any positive cell gives exact answers; a cell far
        from the auto one is only slower.
      mask: optional ``(M,)`` bool; ``False`` rows (padding) are never returned by any query
        (``knn`` fills slots beyond the number of valid anchors with masked rows at distance
        ``inf``, as :func:`splatreg.search.host.knn_brute` does).

    Attributes: ``points``, ``mask``, ``cell`` (grid voxel edge, a scalar array), ``spacing``
    (the median spacing estimate, a scalar array; 0 when every point coincides; use it, not
    ``cell``, as "the typical point spacing"). Difference from the PyTorch reference:
    the index is an immutable pytree, so it can be passed into ``jit`` / ``vmap`` and the
    solvers re-find correspondences inside a compiled loop with :func:`knn_query`.

    Raises:
      ValueError: malformed or empty ``points``, non-finite values, ``cell <= 0``, or a ``mask``
        of the wrong shape.
    """

    def __init__(self, points, cell=None, *, mask=None):
        self._init(points, cell, mask)

    def _init(self, points, cell, mask, spacing=None):
        """Validate and build (``spacing`` given, with a cell: no estimate, see
        :func:`index_with_spacing`)."""
        pts = to_device(validate_points(points, "points", allow_empty=False))
        c = _check_cell(cell, pts.dtype)
        valid = _check_mask(mask, pts.shape[0])
        n_sb = _grid.n_superblocks(pts.shape[0])
        c = to_device(np.nan if c is None else c, pts.dtype)
        sp = None if spacing is None else to_device(spacing, pts.dtype)
        spacing, cell_v, grid = _build(pts, valid, c, n_sb, spacing=sp)
        self._set(pts, valid, cell_v, spacing, grid, n_sb)

    def _set(self, points, mask, cell, spacing, grid, n_sb):
        self.points, self.mask, self.cell, self.spacing = points, mask, cell, spacing
        self._grid_arrays = dict(grid)
        self._n_sb = int(n_sb)  # hash-table size, in superblocks

    # ------------------------------------------------------------------ pytree

    def _tree_flatten(self):
        leaves = (self.points, self.mask, self.cell, self.spacing) + tuple(
            self._grid_arrays[k] for k in _GRID_KEYS)
        return leaves, (self._n_sb,)

    @classmethod
    def _tree_unflatten(cls, aux, leaves):
        obj = object.__new__(cls)
        obj._set(*leaves[:4], dict(zip(_GRID_KEYS, leaves[4:])), aux[0])
        return obj

    @property
    def n(self) -> int:
        """Number of indexed rows ``M`` (valid and masked)."""
        return int(self.points.shape[0])

    @property
    def n_valid(self):
        """Number of valid (unmasked) anchors, a scalar array."""
        return self._grid_arrays["start"][-1]

    def _grid(self) -> dict:
        return dict(self._grid_arrays, cell=self.cell)

    def __repr__(self) -> str:
        return f"SpatialIndex(n={self.n}, dtype={self.points.dtype})"

    # ------------------------------------------------------------------ knn

    def knn(self, queries, k):
        """The ``k`` nearest anchors to each query.

        Returns ``(idx, dist)`` of shape ``(Q, k)`` (int32 indices into ``points``, Euclidean
        distances), sorted nearest-first per query: EXACTLY the brute-force result (ties: see
        the module docstring). ``k`` is clamped to the anchor count ``M``. Raises
        :class:`ValueError` on malformed queries or ``k`` not an integer >= 1.
        """
        return knn_query(self, _check_queries(queries, True), _check_k(k))

    def knn_batch(self, queries, k):
        """Loop-free batch knn: the same ``(Q, k)`` ``(idx, dist)`` result as :meth:`knn`.

        Both run the one compiled, fixed-shape query (:func:`knn_query`); there is no per-query
        loop in either.
        """
        return self.knn(queries, k)

    # ------------------------------------------------------------------ radius / region

    def radius(self, queries, r):
        """All anchors within distance ``r`` of each query, in flat ``(query, anchor)`` pairs.

        Returns ``(pair_query_idx, pair_anchor_idx)``, two ``(P,)`` int32 arrays such that
        ``points[pair_anchor_idx[j]]`` is within ``r`` of ``queries[pair_query_idx[j]]``, sorted
        by query then anchor. EXACT: identical to a brute-force ``cdist <= r``. Queries are
        processed in blocks of 4096 (bounded memory). Raises :class:`ValueError` on malformed
        queries or ``r`` not a finite number >= 0.
        """
        q = _check_queries(queries, True)
        r = _check_radius(r)
        parts = [self._radius_pairs(q[i:i + _RADIUS_CHUNK], r, i)
                 for i in range(0, q.shape[0], _RADIUS_CHUNK)]
        return _cat_pairs(parts)

    def radius_batch(self, queries, r):
        """Loop-free batch radius query: identical pair set (and order) to :meth:`radius`.

        Enumerates every query's candidate anchors in one vectorised pass and distance-tests
        all ``(query, candidate)`` pairs at once.
        """
        q = _check_queries(queries, True)
        return _cat_pairs([self._radius_pairs(q, _check_radius(r), 0)])

    def _radius_pairs(self, q, r: float, offset: int):
        n_real = q.shape[0]
        if n_real == 0:
            return np.zeros((0,), np.int64), np.zeros((0,), np.int64)
        n_pad = max(64, 1 << (n_real - 1).bit_length())  # few compiled query shapes
        q = jnp.concatenate([q, jnp.broadcast_to(q[-1:], (n_pad - n_real, 3))])
        dt = jnp.result_type(q.dtype, self.points.dtype)
        grow = _slack(np.asarray(q, np.float64), np.asarray(self._grid_arrays["origin"]),
                      float(self.cell), np.finfo(dt).eps)
        w = int(np.floor(2 * (r + grow) / float(self.cell))) + 3
        w = next((v for v in (3, 5, _grid.SB) if w <= v), w)  # few static variants
        if w <= _grid.SB:
            seg_s, seg_l = _radius_ranges(self._grid(), q, jnp.asarray(r + grow, dt), w,
                                          self._n_sb)
            seg_l = jnp.where(jnp.arange(n_pad)[:, None] < n_real, seg_l, 0)
            total = int(jnp.sum(seg_l))
            if total == 0:
                return np.zeros((0,), np.int64), np.zeros((0,), np.int64)
            qi, pos, keep = _radius_expand(self._grid_arrays, q, seg_s, seg_l,
                                           jnp.asarray(r, dt), _pow2(total))
            keep = np.asarray(keep)
            qi = np.asarray(qi)[keep]
            ai = np.asarray(self._grid_arrays["perm"][pos])[keep]
        else:
            qi, ai = _radius_brute(self.points, self.mask, q, r)
            keep = qi < n_real
            qi, ai = qi[keep], ai[keep]
        return qi.astype(np.int64) + offset, ai.astype(np.int64)

    def region(self, lo, hi):
        """Indices of every anchor inside the axis-aligned box ``[lo, hi]`` (inclusive).

        ``lo`` / ``hi`` are length-3 (array or sequence). The box's covered cells are gathered
        (boxes up to 8 cells a side; larger boxes scan every anchor) and the exact per-axis
        bound test is applied: the EXACT set ``((points >= lo) & (points <= hi)).all(-1)``
        returns, as sorted int32 indices. Raises :class:`ValueError` on malformed bounds.
        """
        lo_v, hi_v = _check_bound(lo, "lo"), _check_bound(hi, "hi")
        dt = self.points.dtype
        cellf = float(self.cell)
        origin = np.asarray(self._grid_arrays["origin"], np.float64)
        grow = _slack(np.stack([lo_v, hi_v]), origin, cellf, np.finfo(dt).eps)
        a = np.floor((lo_v - grow - origin) / cellf)
        b = np.floor((hi_v + grow - origin) / cellf)
        lo_j, hi_j = jnp.asarray(lo_v, dt), jnp.asarray(hi_v, dt)
        if np.all(b - a + 1 <= _grid.SB) and np.all(np.abs(np.stack([a, b])) < 2**27):
            a_j, b_j = jnp.asarray(a[None], jnp.int32), jnp.asarray(b[None], jnp.int32)
            seg_s, seg_l = _box_ranges(self._grid_arrays["start"], a_j, b_j, self._n_sb)
            total = int(jnp.sum(seg_l))
            if total == 0:
                return jnp.zeros((0,), jnp.int32)
            rows, inside = _region_expand(self._grid_arrays, self.points, seg_s, seg_l, lo_j,
                                          hi_j, _pow2(total))
        else:
            rows, inside = jnp.arange(self.n), _in_box(self.points, self.mask, lo_j, hi_j)
        return jnp.asarray(np.sort(np.asarray(rows)[np.asarray(inside)]), jnp.int32)


jax.tree_util.register_pytree_node(
    SpatialIndex, SpatialIndex._tree_flatten, SpatialIndex._tree_unflatten)
# torch tensors in (points, queries, bounds) -> JAX inside, torch results out (int64 indices)
torch_compat_methods(SpatialIndex, ["__init__", "knn", "knn_batch", "radius", "radius_batch",
                                    "region"])


def index_with_spacing(points, cell, spacing, *, mask=None) -> SpatialIndex:
    """A :class:`SpatialIndex` over concrete ``points`` whose ``cell`` and ``spacing`` the caller
    already measured (the residuals measure them on the target's exact k-NN lists), skipping
    the strided-sample estimate of the auto cell. Queries are exact for any positive cell."""
    if cell is None:
        raise ValueError("cell: expected a positive voxel edge, got None")
    obj = object.__new__(SpatialIndex)
    obj._init(points, cell, mask, spacing)
    return obj


@torch_compat
def build_index(g, cell=None, mask=None) -> SpatialIndex:
    """Build a :class:`SpatialIndex` over a splat's means (or a raw ``(M, 3)`` array).

    Convenience constructor: accepts a :class:`~splatreg.core.types.Gaussians` (indexes its
    means) or a point array directly. ``cell`` ``None`` auto-sizes from the median anchor
    spacing (see :class:`SpatialIndex`). ``mask`` (``(M,)`` bool) marks padded rows that must
    never be returned. Traceable: may be called inside ``jit``. A torch ``g`` builds the same
    (JAX) index; its query methods take and return torch tensors.
    """
    pts = g.means if isinstance(g, Gaussians) else g
    return SpatialIndex(pts, cell, mask=mask)


# --------------------------------------------------------------------------- functional


@partial(jax.jit, static_argnames=("k",))
def _knn_jit(index: SpatialIndex, queries, k: int, cap=None):
    dt = jnp.result_type(queries.dtype, index.points.dtype)
    q = queries.astype(dt)
    if q.shape[0] == 0:
        return jnp.zeros((0, k), jnp.int32), jnp.zeros((0, k), dt), jnp.zeros((3,), jnp.int32)
    ids, d2, stats = knn_ids(index._grid(), q, k, index._n_sb, cap)
    return ids, jnp.sqrt(d2), stats


def knn_query(index: SpatialIndex, queries, k: int):
    """Exact ``k``-nearest anchors of ``queries``: ``(idx int32 (Q, k'), dist (Q, k'))``.

    ``k' = min(k, M)``; rows sorted nearest-first; identical to brute force (ties: module
    docstring). Pure and fixed-shape: usable inside ``jax.jit`` / ``lax.while_loop`` /
    ``jax.vmap`` with the index passed as an argument (``k`` static). Shapes are checked here;
    values are not (use :meth:`SpatialIndex.knn` for validated host calls).
    """
    if not isinstance(index, SpatialIndex):
        raise ValueError(f"index: expected a SpatialIndex, got {type(index).__name__}")
    idx, dist, _ = _knn_jit(index, _check_queries(queries, False), min(_check_k(k), index.n))
    return idx, dist


def nearest(index: SpatialIndex, queries, cap=None):
    """Nearest anchor of each query: ``(idx int32 (Q,), dist (Q,))`` -- :func:`knn_query`, k=1.

    The ICP correspondence hot path (jit / vmap / while_loop-able, exact). ``cap`` (a
    distance, for a caller that rejects every pair beyond it): a query with no anchor within
    ``cap`` gets some anchor beyond it (its true distance), found without searching farther,
    which is what makes a partial overlap's far rows cheap.
    """
    if not isinstance(index, SpatialIndex):
        raise ValueError(f"index: expected a SpatialIndex, got {type(index).__name__}")
    idx, dist, _ = _knn_jit(index, _check_queries(queries, False), 1, cap)
    return idx[:, 0], dist[:, 0]


@jax.jit
def _leaves_jit(index: SpatialIndex, queries, cap=None):
    q = queries.astype(jnp.result_type(queries.dtype, index.points.dtype))
    ids, d2 = leaf_nearest(index._grid(), q, cap)
    return ids, jnp.sqrt(d2)


def nearest_leaves(index: SpatialIndex, queries, cap=None):
    """:func:`nearest` (same answers, same ``cap``) by the leaf tier alone, with the queries
    in their own order: ``(idx int32 (Q,), dist (Q,))``.

    For a few queries that come in spatially coherent order and mostly lie off the anchors:
    the rows a warm search (:func:`splatreg.search.warm.warm_nearest`) leaves uncertified. It
    compiles to a fraction of :func:`nearest`'s program (no Hilbert sort, no block tiers),
    which matters inside a solve loop. :func:`nearest` is faster for many queries near the
    anchors, and on large indexes: each group of 16 queries reads every leaf's box, so the
    cost grows with the anchor count. Pure, jit-able.
    """
    if not isinstance(index, SpatialIndex):
        raise ValueError(f"index: expected a SpatialIndex, got {type(index).__name__}")
    return _leaves_jit(index, _check_queries(queries, False), cap)


def _grid_queries(index, queries):
    """``(queries in the promoted dtype, grid arrays)`` for the single-pass grid lookups."""
    if not isinstance(index, SpatialIndex):
        raise ValueError(f"index: expected a SpatialIndex, got {type(index).__name__}")
    q = _check_queries(queries, False)
    return q.astype(jnp.result_type(q.dtype, index.points.dtype)), index._grid()


def nearest_within(index: SpatialIndex, queries, bound):
    """Nearest anchor of each query among the anchors of the cell box around it grown by
    ``bound (Q,)``: ``(idx int32 (Q,), dist (Q,), ok bool (Q,))``.

    A bounded, single-box version of :func:`nearest` for a few queries whose nearest distance
    is already bounded (by the distance to some anchor): a row is ``ok`` (certified, its
    distance equal to :func:`nearest`'s) when its box, at most 4 cells a side, holds at most
    256 anchors and its best one lies closer than the box's walls. Rows that are not ``ok``
    carry no answer. No loop, no sort: its cost is the 256 slots per query. Pure, jit-able.
    """
    q, g = _grid_queries(index, queries)
    # grown by 1/64 cell, far above the walls' rounding allowance: an anchor at exactly
    # ``bound`` still certifies
    u = jnp.asarray(bound, q.dtype) + g["cell"].astype(q.dtype) / 64
    ids, d2, ok = block_knn(g, q[:, None, :], u[:, None], _BOX_CELLS, _BOX_SLOTS, 1, index._n_sb)
    return ids[:, 0, 0], jnp.sqrt(d2[:, 0, 0]), ok[:, 0] & jnp.isfinite(d2[:, 0, 0])


def cell_anchor(index: SpatialIndex, queries):
    """A start anchor for each query ``(Q, 3)``: of the first anchors (bucket order) of the
    grid buckets of the 2 x 2 x 2 cells around the query's nearest cell corner, the nearest to
    the query (a hash bucket may also hold a far cell's anchors); ``-1`` when all eight are
    empty. A start for a certified search (:func:`splatreg.search.warm.warm_nearest`), not an
    answer. Eight lookups per query; pure, jit-able."""
    q, g = _grid_queries(index, queries)
    dt = q.dtype
    cell = g["cell"].astype(dt)
    a = _grid.cell_coords(q - cell / 2, g["origin"].astype(dt), 1 / cell)
    best, best_d2 = jnp.full(q.shape[:1], -1, jnp.int32), jnp.full(q.shape[:1], jnp.inf, dt)
    for off in [(i, j, k) for i in (0, 1) for j in (0, 1) for k in (0, 1)]:
        b = _grid.bucket_ids(a + jnp.asarray(off, jnp.int32), index._n_sb)
        s, e = g["start"][b], g["start"][b + 1]
        d2 = ((g["sx"][s].astype(dt) - q[:, 0]) ** 2 + (g["sy"][s].astype(dt) - q[:, 1]) ** 2
              + (g["sz"][s].astype(dt) - q[:, 2]) ** 2)
        take = (e > s) & (d2 < best_d2)
        best, best_d2 = jnp.where(take, g["perm"][s], best), jnp.where(take, d2, best_d2)
    return best
