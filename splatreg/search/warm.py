"""Warm-started exact nearest neighbour for the correspondence search of an LM loop (private).

Between two LM iterations each source sample moves by a fraction of the target's point spacing,
so its new nearest target anchor is almost always among the ``K`` nearest anchors of its previous
one. :func:`warm_nearest` tests exactly those ``K`` candidates (the target's k-NN lists, prepared
once per solve) and **certifies** each answer; only the queries it cannot certify go through the
caller's exact search (:func:`splatreg.search.index.nearest`, or for source rows in spatial
order :func:`splatreg.search.index.nearest_leaves`, a much smaller program).

Certificate. Let ``y`` be the previous nearest anchor of query ``q``, ``L(y)`` its k-NN list
(itself included) and ``R(y)`` the distance from ``y`` to the last anchor of the list, so every
anchor closer than ``R(y)`` to ``y`` is in ``L(y)``. Let ``d`` be the distance from ``q`` to the
best candidate of ``L(y)``. The true nearest anchor ``y*`` satisfies ``|q - y*| <= d``, hence
``|y* - y| <= d + |q - y|``; when ``d + |q - y| < R(y)`` (checked with a relative margin far above
the rounding of the three computed distances) ``y*`` lies in ``L(y)`` and the answer is exact.
A list that contains a masked anchor (fewer valid anchors than ``K``) holds every valid anchor:
its radius is infinite.

Tiers: (1) every query tests the first ``HOP_K`` (16) anchors of its start's list, ``hops``
times (each hop from the best so far; the certificate uses the last centre); (2) the uncertified
ones, compacted into a buffer of ``Q / 16`` rows, test the whole list of their best when it is
longer than ``HOP_K`` (``k`` anchors: a larger certified radius; ``max(1, hops - 1)`` hops);
(3) with a ``box`` search (:func:`splatreg.search.index.nearest_within`), what is still
uncertified, compacted and taken 64 rows at a time, tests the anchors of the grid cells within
its best distance so far (a box of at most 4 cells a side and 256 anchors, certified by its
walls);
(4) the rest (queries far from every anchor, dense boxes), when at most ``max(16, 2^22 / M)``
rows remain (``M`` anchors), is compared with every anchor 16 rows at a time (brute force), or,
when more remain, goes through the exact ``search``. Tiers 3 and 4 (and the exact ``search``)
loop over fixed-size chunks, so each is one compiled copy whose trip count follows the number of
rows. When tier 1 leaves more rows than the tier-2 buffer holds (a first iteration, a large
step, or a partial overlap's rows off the target surface), those rows alone go through
``search``. Either way
``search`` runs on the uncertified rows only, ``Q / 16`` at a time (one compiled search shape
per solve: each extra shape would add seconds to the first call). So the answer always
equals the exact search's (distances are computed with the same expression; among exactly tied
anchors the returned one may differ), and the cost follows how far the queries moved. A caller
that rejects every pair beyond a cap passes it as ``beyond`` and a ``search`` capped there
(:func:`splatreg.search.index.nearest`), which stops at the cap for the rows off the overlap.

:func:`greedy_nearest` is the approximate variant for a coarse stage: tier 1's hops without the
certificate or any fallback (from a strided-anchor entry when there is no previous answer).
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax

from splatreg.search.metric import min_slot, sq_dist

__all__ = ["HOP_K", "HopGraph", "hop_graph", "warm_nearest", "first_nearest", "greedy_nearest"]

HOP_K = 16  # candidates tested per query in tier 1 (columns of the k-NN lists)
_CAP_B = 16  # tier-2 buffer: Q / 16 rows
_BRUTE = 1 << 22  # brute-force tier: runs when (rows left) x (anchors) is at most this
_BRUTE_CHUNK = 16  # brute-force tier: rows per loop step
_BOX_CHUNK = 64  # box tier: rows per loop step
_MARGIN = 64  # certificate margin, in units of the dtype's epsilon (relative)
_ENTRY = 256  # greedy search without a start: the nearest of this many strided anchors


class HopGraph(eqx.Module):
    """The target anchors with their k-NN lists, as :func:`warm_nearest` reads them:
    ``near (M, K)`` the first ``HOP_K`` columns and ``ids (M, k)`` the whole lists (int32), their
    certified radii ``r_near`` / ``r_ids (M,)``, ``points (M, 3)`` (masked rows at ``+inf``, so
    a distance to one is ``inf`` without a mask lookup), validity ``mask (M,)``."""

    near: Any
    r_near: Any
    ids: Any
    r_ids: Any
    points: Any
    mask: Any


def _radius(last_id, last, mask, dtype):
    # a list holding a masked anchor holds every valid one; masked anchors sort after every
    # valid one (at distance inf), so the list's last entry tells
    return jnp.where(mask[last_id], jnp.asarray(last, dtype), jnp.inf)


def hop_graph(points, mask, ids, dist) -> HopGraph:
    """:class:`HopGraph` from exact k-NN lists ``ids`` / ``dist`` ``(M, k)`` (nearest first, self
    included, masked anchors after every valid one, as :func:`~splatreg.residuals.base.anchor_knn`
    and :func:`~splatreg.search.index.knn_query` return them) over ``points`` with validity
    ``mask``. Only two columns of ``dist`` are read (the radii of the two list lengths), so
    host lists need not be moved to the device whole."""
    kk = min(HOP_K, ids.shape[1])
    return _hop_graph(points, mask, ids, dist[:, kk - 1], dist[:, -1])


@jax.jit
def _hop_graph(points, mask, ids, last_near, last) -> HopGraph:
    mask = jnp.asarray(mask, bool)
    ids = jnp.asarray(ids, jnp.int32)
    kk = min(HOP_K, ids.shape[1])
    dt = points.dtype
    far = jnp.where(mask[:, None], points, jnp.inf)  # masked anchors: never the nearest
    return HopGraph(ids[:, :kk], _radius(ids[:, kk - 1], last_near, mask, dt), ids,
                    _radius(ids[:, -1], last, mask, dt), far, mask)


def _d2(points, rows, q):
    """Squared distance of ``q (..., 3)`` to ``points[rows]`` (:func:`.metric.sq_dist`)."""
    a = points[rows]
    return sq_dist(a[..., 0], a[..., 1], a[..., 2], q[..., 0], q[..., 1], q[..., 2])


def _hop(g: HopGraph, lists, radius, q, start, beyond=None):
    """Best anchor of ``lists[start]`` for each query and whether it is certified:
    ``(idx, d2, ok)`` (with ``beyond``, also certified: "no anchor within ``beyond``")."""
    cand = lists[start]  # (Q, K)
    d2 = _d2(g.points, cand, q[:, None, :])  # inf at masked anchors (parked at inf)
    j = jnp.argmin(d2, axis=1)
    best = jnp.take_along_axis(cand, j[:, None], 1)[:, 0]
    db2 = jnp.take_along_axis(d2, j[:, None], 1)[:, 0]
    dc = jnp.sqrt(_d2(g.points, start, q))
    eps = _MARGIN * jnp.finfo(q.dtype).eps
    ok = (jnp.sqrt(db2) + dc) * (1 + eps) < radius[start]
    if beyond is not None:  # every anchor, listed or not, is farther than `beyond`
        ok = ok | ((jnp.sqrt(db2) > beyond * (1 + eps)) & ((dc + beyond) * (1 + eps) < radius[start]))
    return best, db2, ok


def _hops(g: HopGraph, lists, radius, q, start, n, beyond=None):
    """``n`` hops of :func:`_hop` (``n >= 1``, an int or traced), each from the best so far:
    the last hop's ``(idx, d2, ok)``."""
    out = _hop(g, lists, radius, q, start, beyond)
    if isinstance(n, int) and n <= 1:
        return out
    return lax.fori_loop(1, n, lambda _, c: _hop(g, lists, radius, q, c[0], beyond), out)


def _at_least_one(n):
    return max(1, n) if isinstance(n, int) else jnp.maximum(1, n)


def _d2_all(points, q):
    """``(Q, M)`` squared distances of queries ``q`` to every anchor of a :class:`HopGraph`
    (``inf`` at masked ones: they are parked at ``+inf``)."""
    return sq_dist(points[None, :, 0], points[None, :, 1], points[None, :, 2], q[:, 0:1],
                   q[:, 1:2], q[:, 2:3])


def _brute(g: HopGraph, q):
    """Nearest valid anchor of a few queries by comparing every anchor (same distance
    expression; ties: the lowest row). A row minimum, then the first row attaining it: two
    vectorised reductions (much faster on CPU than ``argmin``'s index-carrying one)."""
    m, j = min_slot(_d2_all(g.points, q))
    return j, jnp.sqrt(m)


def _scatter(base, rows, vals, live):
    return base.at[jnp.where(live, rows, base.shape[0])].set(vals.astype(base.dtype), mode="drop")


def warm_nearest(search, g: HopGraph, q, prev, *, hops: int = 1, beyond=None, box=None,
                 given=None):
    """Exact nearest anchor of each query ``q (Q, 3)``: ``(idx int32 (Q,), dist (Q,))``.

    ``search(q) -> (idx, dist)`` is the exact search over the anchors of ``g``
    (:func:`hop_graph`), ``prev (Q,)`` start anchors (the previous answers; ``-1`` = none),
    ``hops`` tier-1 hops (``>= 1``; an int or traced). ``beyond`` (a distance, for callers
    that reject every pair farther than it): a query whose nearest anchor is farther than
    ``beyond`` may get another anchor, also farther than it (certified: every anchor is),
    instead of its exact one; such a caller may pass a ``search`` capped at ``beyond``
    (:func:`splatreg.search.index.nearest`).
    ``box(q, bound) -> (idx, dist, ok)`` (optional,
    :func:`splatreg.search.index.nearest_within` over the same anchors): the box tier, before
    the brute force. ``given`` (``(rows (Q,) bool, dist (Q,))``): rows the caller answers
    itself (:func:`splatreg.residuals.base.warm_match`: rows known to lie beyond its bound);
    they keep ``prev`` with that ``dist`` and are not searched. Pure, fixed-shape, jit-able
    (see the module docstring).
    """
    nq = q.shape[0]
    best, d2, ok = _hops(g, g.near, g.r_near, q, jnp.maximum(prev, 0).astype(jnp.int32),
                         _at_least_one(hops), beyond)
    ok = ok & (prev >= 0)
    if given is not None:
        rows, gd = given
        ok, best = ok | rows, jnp.where(rows, prev, best).astype(best.dtype)
        d2 = jnp.where(rows, jnp.asarray(gd, d2.dtype) ** 2, d2)
    cap_b = max(1, nq // _CAP_B)

    def tier2(_):
        rows = jnp.nonzero(~ok, size=cap_b, fill_value=0)[0]
        live = jnp.arange(cap_b) < jnp.sum(~ok)
        qb, b2, e2, ok2 = q[rows], best[rows], d2[rows], ok[rows]
        if g.ids.shape[1] > g.near.shape[1]:  # longer lists than tier 1's: a larger radius
            b2, e2, ok2 = _hops(g, g.ids, g.r_ids, qb, b2, _at_least_one(hops - 1), beyond)
        idx, dist = _scatter(best, rows, b2, live), jnp.sqrt(_scatter(d2, rows, e2, live))
        bad = live & ~ok2
        if box is not None:
            idx, dist, bad = _box_tier(box, q, rows, jnp.sqrt(e2), idx, dist, bad)
        idx, dist, bad = _brute_tier(g, q, rows, idx, dist, bad)
        return idx, dist, _scatter(jnp.zeros((nq,), bool), rows, bad, bad)

    n_bad = jnp.sum(~ok)
    branch = jnp.where(n_bad == 0, 0, jnp.where(n_bad <= cap_b, 1, 2))
    # branch 2, too many rows for the list / box tiers: every uncertified row is searched
    idx, dist, left = lax.switch(branch, (lambda _: (best, jnp.sqrt(d2), jnp.zeros_like(ok)),
                                          tier2, lambda _: (best, jnp.sqrt(d2), ~ok)), None)
    # the exact search on what no tier certified, at one call site (one copy of the search in
    # the compiled program, Q / 16 rows per call)
    return lax.cond(jnp.any(left), lambda: _search_rows(search, q, left, idx, dist, cap_b),
                    lambda: (idx, dist))


def _search_rows(search, q, bad, idx, dist, size: int):
    """The exact ``search`` on the ``bad`` rows of ``q`` only, ``size`` rows per call (one
    compiled search shape, whatever the count: the tier-2 buffer's), into ``(idx, dist)``."""
    def run(rows, live, carry):
        i3, d3 = search(q[rows])
        return (_scatter(carry[0], rows, i3.astype(jnp.int32), live),
                _scatter(carry[1], rows, d3.astype(carry[1].dtype), live))

    return _in_chunks(bad, size, run, (idx, dist))


def _in_chunks(bad, size: int, run, carry, limit=None):
    """``carry = run(sub, live, carry)`` over the ``bad`` rows compacted, ``size`` at a time
    (``sub`` their positions, ``live`` the filled slots): one compiled copy of ``run``, a trip
    count that follows the number of rows. ``limit``: run only when at most that many rows
    are ``bad`` (else ``carry`` is returned unchanged)."""
    n_bad = jnp.sum(bad)
    order = jnp.nonzero(bad, size=bad.shape[0] + size, fill_value=0)[0]
    trips = (n_bad + size - 1) // size
    if limit is not None:
        trips = jnp.where(n_bad <= limit, trips, 0)

    def step(i, carry):
        return run(lax.dynamic_slice(order, (i * size,), (size,)),
                   i * size + jnp.arange(size) < n_bad, carry)

    return lax.fori_loop(0, trips, step, carry)


def _box_tier(box, q, rows, bound, idx, dist, bad):
    """Tier 3: the ``bad`` rows of the tier-2 buffer (``rows`` of the queries, their best
    distances so far ``bound``), ``_BOX_CHUNK`` at a time, through the single-box search
    ``box``. Returns ``(idx, dist, bad)`` with the rows it certified filled in and cleared
    from ``bad``."""
    def run(sub, live, carry):
        idx, dist, bad = carry
        i3, d3, ok3 = box(q[rows[sub]], bound[sub])
        hit = live & ok3
        return (_scatter(idx, rows[sub], i3, hit), _scatter(dist, rows[sub], d3, hit),
                bad & ~_scatter(jnp.zeros_like(bad), sub, hit, hit))

    return _in_chunks(bad, min(_BOX_CHUNK, bad.shape[0]), run, (idx, dist, bad))


def _brute_tier(g: HopGraph, q, rows, idx, dist, bad):
    """Tier 4: the still-uncertified ``bad`` rows of the tier-2 buffer against every anchor,
    ``_BRUTE_CHUNK`` at a time, when at most ``max(16, 2^22 / M)`` remain (usually only a few
    rows need it). Returns ``(idx, dist, bad)``: ``bad`` cleared where it ran, unchanged when
    more remain (rows of the band just beyond a cap, where no list or box certifies: they go
    on to the exact search)."""
    def run(sub, live, carry):
        idx, dist, bad = carry
        i3, d3 = _brute(g, q[rows[sub]])
        return (_scatter(idx, rows[sub], i3, live), _scatter(dist, rows[sub], d3, live),
                bad & ~_scatter(jnp.zeros_like(bad), sub, live, live))

    cap_c = min(bad.shape[0], max(_BRUTE_CHUNK, _BRUTE // g.points.shape[0]))
    return _in_chunks(bad, min(_BRUTE_CHUNK, bad.shape[0]), run, (idx, dist, bad), cap_c)


def first_nearest(search, q):
    """The exact search, in the dtype / layout :func:`warm_nearest` returns."""
    i, d = search(q)
    return i.astype(jnp.int32), d


def _entry(g: HopGraph, q):
    """A start for queries with none: the nearest valid anchor among ``_ENTRY`` strided ones."""
    m = g.points.shape[0]
    rows = jnp.arange(0, m, max(1, m // _ENTRY), dtype=jnp.int32)
    return rows[jnp.argmin(_d2_all(g.points[rows], q), axis=1)]


def greedy_nearest(g: HopGraph, q, prev=None, *, hops: int = 4):
    """APPROXIMATE nearest anchor of each query: ``(idx int32 (Q,), dist (Q,))``.

    ``hops`` (an int or traced) greedy steps over the k-NN lists of ``g`` from ``prev``
    (``None`` or ``-1``: from
    the nearest of ``_ENTRY`` strided anchors): tier 1's hops (each moves to the nearest anchor
    of the current one's list, which holds its centre, so the distance never grows) without the
    certificate. No exact fallback: an answer may be a local minimum of the distance over the
    graph (a query far off the surface, a thin part). For the coarse stage of
    :func:`splatreg.solvers.lm.lm_solve_coarse_to_fine`, whose pose only seeds the exact
    full-size stage. Pure, fixed-shape, jit-able.
    """
    if prev is None:
        best = _entry(g, q)
    else:  # the entry scan only when some row has no start (never inside an LM loop)
        best = lax.cond(jnp.any(prev < 0), lambda p: jnp.where(p >= 0, p, _entry(g, q)),
                        lambda p: p, prev.astype(jnp.int32))
    best, d2, _ = _hops(g, g.near, g.r_near, q, best, _at_least_one(hops))
    return best.astype(jnp.int32), jnp.sqrt(d2)
