"""FPFH descriptors (Fast Point Feature Histograms, Rusu et al., ICRA 2009) as JAX kernels.

A point's descriptor is a 33-bin histogram (three 11-bin sub-histograms) of the Darboux-frame
angles between its normal and those of its radius neighbours:

1. **Pair feature** (:func:`pair_features`) of points ``(p1, n1)``, ``(p2, n2)``,
   ``d = p2 - p1``: the *source* of the pair is the point whose normal makes the smaller angle
   with the connecting line (``|n1 . d| >= |n2 . d|`` keeps ``p1``, otherwise the roles swap and
   ``d`` flips). With ``u = n_src``, ``v = (d x u) / |d x u|``, ``w = u x v``::

       f1 = atan2(w . n_tgt, u . n_tgt)  in [-pi, pi]     (binned over 2 pi)
       f2 = v . n_tgt                    in [-1, 1]
       f3 = u . d / |d|                  in [-1, 1]

   A degenerate pair (``d`` parallel to ``u``) gives ``f = (0, 0, 0)``.
2. **SPFH** (:func:`spfh_histograms`): each neighbour adds ``100 / n_neighbours`` to one bin of
   each sub-histogram (``floor(11 (f1 + pi) / 2 pi)``, ``floor(11 (f + 1) / 2)``, clamped to
   ``[0, 10]``), so every sub-histogram of a point with neighbours sums to 100.
3. **FPFH** (:func:`fpfh_features`): the neighbours' SPFHs weighted by ``1 / |p_k - p|^2``, each
   sub-histogram of that sum rescaled to 100, plus the point's own SPFH (each sub-histogram of a
   descriptor with neighbours sums to 200).

This is the histogram Open3D's ``compute_fpfh_feature`` returns on the same points, normals and
neighbourhoods (``tests/test_fpfh.py`` compares them bin by bin). One documented difference:
*coincident* neighbours (distance exactly 0) are left out of a point's neighbourhood here, while
Open3D drops whichever neighbour its search lists first and bins any other coincident one as
the degenerate ``(0, 0, 0)`` feature. The two agree whenever no two points coincide.

The kernels work on a padded neighbour table ``(M, K)`` with a mask (fixed shapes, so jit and
vmap apply; padded slots and masked rows never contribute). :func:`radius_neighbours` builds
that table on the host through :class:`splatreg.search.index.SpatialIndex` (exact radius
search, optionally capped to the ``max_nn`` nearest, Open3D's "hybrid" search), and
:func:`compute_fpfh` is the validating shell over both.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from splatreg.core.types import Gaussians, validate_points
from splatreg.search.host import map_chunks

__all__ = [
    "FPFH_DIM", "pair_features", "spfh_histograms", "fpfh_features", "radius_neighbours",
    "compute_fpfh",
]

FPFH_DIM = 33
_BINS = 11
_DENSE_MAX = 4096  # up to this many points the neighbour sum is a dense (M, M) product


# --------------------------------------------------------------------------- kernels


def _dot(a, b):
    """Dot product of two component triples ``(x, y, z)`` of equal-shaped arrays."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a, b):
    """Cross product of two component triples (the order of :func:`jax.numpy.cross`)."""
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _swap_acos(a1, a2):
    """Whether ``p2`` is the pair's source: ``acos |a1| > acos |a2|``. Compared through arccos,
    so near-ties (``|a1| ~ |a2|``, e.g. pairs on a sphere) resolve as in Open3D (acos can map
    two close cosines to one angle; then ``p1`` stays the source)."""
    return jnp.arccos(jnp.minimum(jnp.abs(a1), 1.0)) > jnp.arccos(jnp.minimum(jnp.abs(a2), 1.0))


_NEAR_SLOTS = 8  # arccos evaluations per table row in _swap_rows before its dense fallback


def _swap_rows(a1, a2):
    """:func:`_swap_acos` on ``(M, K)`` tables, the arccos evaluated only at near-ties.

    arccos is strictly decreasing with slope <= -1, and computed to a few ulp, so cosines more
    than ``256 eps`` apart compare like their arccos: there the answer is ``|a1| < |a2|``; equal
    cosines have equal arccos (no swap). The rest (a few per table) are picked per row with a
    small top-k and compared through arccos as in :func:`_swap_acos`, so the result is the
    same; a row with more than ``_NEAR_SLOTS`` of them sends the whole table through arccos.
    """
    x1, x2 = jnp.minimum(jnp.abs(a1), 1.0), jnp.minimum(jnp.abs(a2), 1.0)
    # equal cosines (padding slots, coincident normals) have equal arccos: no swap either way
    near = (jnp.abs(x1 - x2) <= 256 * jnp.finfo(x1.dtype).eps) & (x1 != x2)
    k = min(_NEAR_SLOTS, near.shape[-1])
    if k == 0:
        return _swap_acos(x1, x2)

    def sparse():
        _, col = lax.top_k(near.astype(x1.dtype), k)  # the near entries of each row first
        rows = jnp.arange(near.shape[0])[:, None]
        exact = jnp.zeros(near.shape, bool).at[rows, col].set(
            _swap_acos(x1[rows, col], x2[rows, col]))
        return jnp.where(near, exact, x1 < x2)

    return lax.cond(jnp.all(jnp.sum(near, -1) <= k), sparse, lambda: _swap_acos(x1, x2))


def _pair_xyz(p1, n1, p2, n2, swap_rule=_swap_acos):
    """:func:`pair_features` on component triples: ``(f1, f2, f3)``, each of the broadcast
    shape. Every quantity lives in its own dense array (no trailing axis of 3), so the whole
    feature is one fused elementwise pass; ``swap_rule`` (:func:`_swap_acos` or, on tables,
    :func:`_swap_rows`) picks the source."""
    d = tuple(b - a for a, b in zip(p1, p2))
    dist = jnp.sqrt(_dot(d, d))
    safe = jnp.where(dist > 0, dist, 1.0)
    a1 = _dot(n1, d) / safe
    a2 = _dot(n2, d) / safe
    swap = swap_rule(a1, a2)
    u = tuple(jnp.where(swap, b, a) for a, b in zip(n1, n2))
    nt = tuple(jnp.where(swap, a, b) for a, b in zip(n1, n2))
    dn = tuple(jnp.where(swap, -(c / safe), c / safe) for c in d)
    f3 = jnp.where(swap, -a2, a1)
    v = _cross(dn, u)
    vn = jnp.sqrt(_dot(v, v))
    ok = (vn > 0) & (dist > 0)
    v = tuple(c / jnp.where(vn > 0, vn, 1.0) for c in v)
    w = _cross(u, v)
    f1 = jnp.arctan2(_dot(w, nt), _dot(u, nt))
    f2 = _dot(v, nt)
    return tuple(jnp.where(ok, f, 0.0) for f in (f1, f2, f3))


def _xyz(x):
    return x[..., 0], x[..., 1], x[..., 2]


def pair_features(p1, n1, p2, n2):
    """Darboux-frame pair feature ``(..., 3) = (f1, f2, f3)`` of ``(p1, n1)`` and ``(p2, n2)``.

    Pure and broadcasting over leading axes; see the module docstring for the definition and the
    source/target choice. Coincident points and degenerate frames give zeros.
    """
    return jnp.stack(_pair_xyz(_xyz(p1), _xyz(n1), _xyz(p2), _xyz(n2)), -1)


_LO = (-math.pi, -1.0, -1.0)
_WIDTH = (2.0 * math.pi, 2.0, 2.0)


def _bin(f, j: int):
    """int32 bin indices in ``[0, 10]`` of pair feature ``j`` (``f``: that component)."""
    lo, width = jnp.asarray(_LO[j], f.dtype), jnp.asarray(_WIDTH[j], f.dtype)
    return jnp.clip(jnp.floor(_BINS * (f - lo) / width).astype(jnp.int32), 0, _BINS - 1)


def _neighbourhood(points, normals, nbr_idx, nbr_mask):
    """Gathered neighbour components and the neighbour mask with self-references and
    coincident neighbours removed: ``(p1, n1, p2, n2, valid, d2)``, ``p1``/``n1`` ``(M, 1)``
    and the rest ``(M, K)`` per component."""
    pc, nc = tuple(points.T), tuple(normals.T)
    p2 = tuple(c[nbr_idx] for c in pc)
    n2 = tuple(c[nbr_idx] for c in nc)
    p1, n1 = tuple(c[:, None] for c in pc), tuple(c[:, None] for c in nc)
    d = tuple(b - a for a, b in zip(p1, p2))
    d2 = _dot(d, d)
    rows = jnp.arange(points.shape[0], dtype=nbr_idx.dtype)[:, None]
    return p1, n1, p2, n2, nbr_mask & (nbr_idx != rows) & (d2 > 0), d2


def _spfh(points, normals, nbr_idx, nbr_mask):
    """:func:`spfh_histograms` plus the ``(valid, d2)`` of :func:`_neighbourhood`."""
    p1, n1, p2, n2, valid, d2 = _neighbourhood(points, normals, nbr_idx, nbr_mask)
    f = _pair_xyz(p1, n1, p2, n2, swap_rule=_swap_rows)
    count = jnp.sum(valid, -1)
    incr = jnp.where(count > 0, 100.0 / jnp.maximum(count, 1), 0.0).astype(points.dtype)
    # every valid neighbour adds the same increment, so each bin is increment x (integer
    # count); the counts are one scatter-add of the flat bins row * 33 + 11 j + bin_j
    m, k = nbr_idx.shape
    base = jnp.arange(m, dtype=jnp.int32)[:, None] * FPFH_DIM
    flat = jnp.stack([base + _BINS * j + _bin(fj, j) for j, fj in enumerate(f)])  # (3, M, K)
    ones = jnp.broadcast_to(valid, (3, m, k)).astype(jnp.int32)
    counts = jnp.zeros(m * FPFH_DIM, jnp.int32).at[flat.reshape(-1)].add(ones.reshape(-1))
    hist = counts.reshape(m, FPFH_DIM).astype(points.dtype) * incr[:, None]
    return hist, valid, d2


@jax.jit
def spfh_histograms(points, normals, nbr_idx, nbr_mask):
    """Simplified point feature histograms ``(M, 33)`` (step 2 of the module docstring).

    Args:
      points, normals: ``(M, 3)`` positions and unit normals (same dtype).
      nbr_idx: ``(M, K)`` integer neighbour indices into ``points``.
      nbr_mask: ``(M, K)`` bool, ``True`` for real neighbours (padding ``False``). Self-references
        and coincident points are ignored whatever the mask says.

    Returns ``(M, 33)`` in the points' dtype; a point without neighbours gets zeros.
    """
    return _spfh(points, normals, nbr_idx, nbr_mask)[0]


@jax.jit
def fpfh_features(points, normals, nbr_idx, nbr_mask):
    """FPFH descriptors ``(M, 33)`` from a padded neighbour table (jit / vmap-able kernel).

    Same arguments as :func:`spfh_histograms`. Each row is its SPFH plus the ``1 / d^2``-weighted
    neighbour SPFHs with every sub-histogram of that weighted sum rescaled to 100; rows without
    neighbours are zero. dtype follows ``points``.
    """
    spfh, valid, d2 = _spfh(points, normals, nbr_idx, nbr_mask)
    w = jnp.where(valid, 1.0 / jnp.where(valid, d2, 1.0), 0.0)

    def rescaled(acc):  # each sub-histogram of the weighted sum to 100
        acc = acc.reshape(-1, 3, _BINS)
        tot = jnp.sum(acc, -1, keepdims=True)
        return (acc * jnp.where(tot > 0, 100.0 / jnp.where(tot > 0, tot, 1.0), 0.0)).reshape(
            -1, FPFH_DIM)

    m = points.shape[0]
    if m <= _DENSE_MAX:  # keypoint clouds: one (M, M) weight matrix, one matrix product
        W = jnp.zeros((m, m), w.dtype).at[jnp.arange(m)[:, None], nbr_idx].add(w)
        return spfh + rescaled(W @ spfh)

    def block(xs):  # larger clouds: gathered neighbour histograms, in row chunks
        wi, idx = xs
        return rescaled(jnp.einsum("mk,mkj->mj", wi, spfh[idx]))

    return spfh + map_chunks(block, (w, nbr_idx), 1024)


# --------------------------------------------------------------------------- shell


def radius_neighbours(points, radius: float, *, max_nn: int | None = None, index=None,
                      pad_to: int = 8):
    """Padded radius-neighbour table of every point among ``points`` (host-side shell).

    Args:
      points: ``(M, 3)`` float array.
      radius: search radius (``|p_j - p_i| <= radius``, the point itself excluded).
      max_nn: keep only the ``max_nn`` nearest within the radius (Open3D's hybrid search);
        ``None`` keeps all (a pure radius search).
      index: optional prebuilt :class:`splatreg.search.index.SpatialIndex` over ``points``
        (padded rows masked there are never neighbours). ``None`` builds one whose cell is
        ``radius``, so the index's grid serves the (exact) query from 3 cells a side.
      pad_to: the table width ``K`` is rounded up to a multiple of this (fewer compiles).

    Returns ``(idx, mask)``: ``(M, K)`` int32 neighbour indices (nearest first, padding points
    at the row itself) and the ``(M, K)`` bool mask of real entries, both NumPy.
    """
    from splatreg.search.index import build_index

    pts = np.asarray(points)
    m = pts.shape[0]
    if not radius > 0:
        raise ValueError(f"radius: expected > 0, got {radius!r}")
    if index is None:
        index = build_index(jnp.asarray(pts), cell=float(radius))
    qi, ai = (np.asarray(a, np.int64) for a in index.radius(jnp.asarray(pts), float(radius)))
    if qi.size and (qi.max() >= m or ai.max() >= m or qi.min() < 0 or ai.min() < 0):
        raise RuntimeError("radius_neighbours: the spatial index returned out-of-range pairs")
    keep = qi != ai
    qi, ai = qi[keep], ai[keep]
    p64 = pts.astype(np.float64)
    d2 = np.sum((p64[qi] - p64[ai]) ** 2, -1)
    # pairs come sorted by (query, anchor); one stable float key then orders each query's
    # neighbours by distance (a fraction in [0, 1/2)), ties keeping the lower anchor first
    order = np.argsort(qi + d2 / (2.0 * max(float(d2.max(initial=0.0)), 1e-300)), kind="stable")
    qi, ai = qi[order], ai[order]
    counts = np.bincount(qi, minlength=m)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    rank = np.arange(qi.size) - start[qi]
    if max_nn is not None:
        sel = rank < int(max_nn)
        qi, ai, rank = qi[sel], ai[sel], rank[sel]
        counts = np.minimum(counts, int(max_nn))
    k = max(int(pad_to), -(-int(counts.max(initial=0)) // int(pad_to)) * int(pad_to))
    idx = np.tile(np.arange(m, dtype=np.int32)[:, None], (1, k))
    mask = np.zeros((m, k), bool)
    idx[qi, rank] = ai
    mask[qi, rank] = True
    return idx, mask


def compute_fpfh(points, normals, *, radius: float, max_nn: int | None = 100, index=None):
    """33-dimensional FPFH descriptors of ``points`` with their ``normals`` (validating shell).

    Args:
      points: ``(M, 3)`` float array or a :class:`~splatreg.core.types.Gaussians` (its means).
      normals: ``(M, 3)`` unit normals (e.g. from
        :func:`splatreg.geometry.normals.estimate_anchor_normals`); their signs matter, so they
        should be consistently oriented.
      radius: neighbourhood radius, in the points' units (about 5 keypoint spacings is usual).
      max_nn: cap on the neighbours used per point (the nearest ones); ``None`` for a pure radius
        search. Open3D's ``KDTreeSearchParamHybrid(radius, max_nn)`` is the same neighbourhood.
      index: optional prebuilt :class:`splatreg.search.index.SpatialIndex` over ``points``.

    Returns ``(M, 33)`` descriptors (``jax.Array``, dtype of ``points``); see the module docstring.

    Raises:
      ValueError: malformed points or normals, mismatched lengths, or ``radius <= 0``.
    """
    pts = points.means if isinstance(points, Gaussians) else points
    pts = validate_points(pts, "points", allow_empty=False)
    nrm = validate_points(normals, "normals", allow_empty=False)
    if nrm.shape[0] != pts.shape[0]:
        raise ValueError(f"normals: expected {pts.shape[0]} rows (one per point), got "
                         f"{nrm.shape[0]}")
    if max_nn is not None and int(max_nn) < 1:
        raise ValueError(f"max_nn: expected a positive integer or None, got {max_nn!r}")
    pts = jnp.asarray(pts)
    idx, mask = radius_neighbours(pts, float(radius), max_nn=max_nn, index=index)
    return fpfh_features(pts, jnp.asarray(nrm, pts.dtype), jnp.asarray(idx), jnp.asarray(mask))
