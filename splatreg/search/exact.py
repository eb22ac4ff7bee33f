"""Exact fixed-shape k-nearest search over the voxel-hash grid (private kernels).

Tiers, each exact on the rows it accepts, so the answer is always the brute-force one:

1. **Blocks.** Queries are sorted along a Hilbert curve and cut into blocks of neighbours (4
   for k < 8, else 1). A block lists the anchors of ONE cell box (its queries' bounding box
   grown by a radius guess, at most ``w`` cells a side) as a few contiguous ranges of
   bucket-sorted anchors, and its queries are distance-tested against that one candidate list
   (at most ``c`` slots). A row is accepted when the list was complete and its k-th distance
   is below the distance from the query to the box boundary (less a rounding allowance): then
   no anchor outside the box can be closer. Queries with fewer than ``k`` anchors in the few
   cells around them (off the anchor surface) skip this tier: it would rarely accept them.
2. **Retry.** Rejected rows whose tier-1 list gave a k-th distance bound (an upper bound on the
   true one) that fits a cell box run again, each in a box of its own grown by that bound.
   Tiers 1 and 2 are phases of one compiled loop.
3. **Leaves.** The rest (queries off the anchor surface, several cells from it; cells denser
   than the slot budget) runs in groups of 16 Hilbert neighbours against the *leaves*: runs of
   32 Hilbert-ordered anchors with their bounding boxes. A group scans its unscanned leaves
   nearest-box-first, 8 at a time, until every unscanned leaf box lies beyond the group's
   widest k-th distance bound (the best found so far). Any anchor closer than that bound lies
   in a scanned leaf, so the result is exact, and the work follows the number of anchors near
   the queries' balls (a best-first search, as in a k-d tree, over one level of boxes).
4. **Brute force.** Rows with fewer than ``k`` valid anchors in reach (only when the index
   holds fewer than ``k``) are scanned against every anchor and padded with masked rows.

Tiers 2-4 loop over the compacted rejected rows only, so their cost follows the number of
rejected rows and every shape stays static. Ties (equal distances) are broken by the internal
anchor order, not by anchor index.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
from jax import lax

from splatreg.search.grid import LEAF, SB, box_ranges, cell_coords, expand_ranges, spatial_order
from splatreg.search.metric import min_slot, sq_dist

_BLOCK = 4  # queries per tier-1 block
_CHUNK = 1024  # queries per loop step of tiers 1-2 (keeps the working set in cache)
_GROUP3 = 32  # brute-force rows per loop step
_PHASES = 2  # tier-1 pass, then one retry
_SCAN3 = 2048  # anchors per inner step of the brute force
_LEAF_GROUP = 16  # leaf tier: queries per group (sharing one leaf list)
_LEAF_BATCH = 8  # leaf tier: groups per loop step
_LEAF_WINDOW = 8  # leaf tier: leaves scanned per inner step
_ITERSEL_MAX_K = 32  # select by repeated min up to this k, lax.top_k above
_UNROLL_K = 4  # unroll the repeated min up to this k (compile time vs. loop overhead)
_GROUP_SLOTS = 4  # slots per group in the pruned selection


def plan(k: int) -> dict:
    """Static tier parameters for ``k`` neighbours: radii in cells, box widths, slot budgets.

    Sized for the auto cell (about 11 anchors within a cell of an anchor): boxes grow by ``rho``
    cells, about 1.5x the expected k-th neighbour distance. Small k shares one box between 4
    Hilbert neighbours (gathers amortised); from k = 8 the selection dominates and each query
    gets its own tighter box (fewer candidates to select from).
    """
    rho = max(0.75, 1.45 * (k / 11.0) ** 0.5)
    if k < 8:
        block, w1 = _BLOCK, min(SB, max(4, math.ceil(2 * rho + 2)))
        c1 = max(8 * w1 * w1, 4 * k)
    else:
        block, w1 = 1, min(SB, max(4, math.ceil(2 * rho + 1.5)))
        c1 = max(16 * -(-(8 * w1 * w1) // 25), 4 * k)  # about a third of the box
    # a retried query's own box [q - u, q + u] spans at most 2u + 2 cells: u <= (w1 - 2) / 2
    return dict(block=block, rho=rho, w1=w1, c1=c1, u2=(w1 - 2) / 2)


def _select_flat(d, k: int):
    """``select_k`` without the group pruning (repeated min, or ``lax.top_k`` for large k).

    Each step takes the row minimum and its first slot, then retires that slot by setting it
    to ``inf``; ``inf`` inputs (no candidate) are first lifted to the largest finite value,
    so a retired slot is never taken again and a row with fewer than ``k`` finite values
    still returns ``k`` distinct slots (its missing values come back as ``inf``).
    """
    c = d.shape[-1]
    if k > _ITERSEL_MAX_K:
        neg, slot = lax.top_k(-d, k)
        return -neg, slot.astype(jnp.int32)
    iota = jnp.arange(c, dtype=d.dtype)
    if k == 1:
        return min_slot(d, iota, keepdims=True)
    top = jnp.finfo(d.dtype).max
    d = jnp.minimum(d, top)

    def step(d):
        m, j = min_slot(d, iota, keepdims=True)
        return m, j, jnp.where(iota == j.astype(d.dtype), jnp.inf, d)

    if k <= _UNROLL_K:
        vals, slots = [], []
        for _ in range(k):
            m, j, d = step(d)
            vals.append(m)
            slots.append(j)
        vals, slots = jnp.concatenate(vals, -1), jnp.concatenate(slots, -1)
    else:
        def body(i, st):
            d, vals, slots = st
            m, j, d = step(d)
            return (d, lax.dynamic_update_index_in_dim(vals, m[..., 0], i, -1),
                    lax.dynamic_update_index_in_dim(slots, j[..., 0], i, -1))

        init = (d, jnp.zeros(d.shape[:-1] + (k,), d.dtype),
                jnp.zeros(d.shape[:-1] + (k,), jnp.int32))
        _, vals, slots = lax.fori_loop(0, k, body, init)
    return jnp.where(vals >= top, jnp.inf, vals), slots


def select_k(d, k: int):
    """The ``k`` smallest of ``d (..., C)`` ascending, with their slots (``k <= C``).

    Exact repeated min + first-slot extraction (two fused reductions per step: much faster on
    CPU than ``lax.top_k`` for small k). For ``k > 1`` the slots are first cut into groups of 4
    and only the ``k`` groups with the smallest minima are searched: every value below the k-th
    smallest lies in those groups and they hold at least ``k`` values no larger than it, so the
    selected VALUES are exact (which of several exactly tied slots is returned may differ).
    """
    c = d.shape[-1]
    g = _GROUP_SLOTS
    if k == 1 or k > _ITERSEL_MAX_K or c < 4 * k * g:
        return _select_flat(d, k)
    pad = -c % g
    dp = jnp.concatenate([d, jnp.full(d.shape[:-1] + (pad,), jnp.inf, d.dtype)], -1) if pad else d
    groups = dp.reshape(d.shape[:-1] + (-1, g))
    _, gsel = _select_flat(jnp.min(groups, -1), k)
    gidx = jnp.broadcast_to(gsel[..., None], gsel.shape + (g,))
    sub = jnp.take_along_axis(groups, gidx, -2).reshape(d.shape[:-1] + (k * g,))
    vals, s = _select_flat(sub, k)
    slots = (gsel[..., None] * g + jnp.arange(g, dtype=jnp.int32)).reshape(sub.shape)
    return vals, jnp.take_along_axis(slots, s, -1)


def _sq_dists(cx, cy, cz, q):
    """``(nb, B, C)`` squared distances of block queries ``q (nb, B, 3)`` to candidates."""
    return sq_dist(cx[:, None, :], cy[:, None, :], cz[:, None, :], q[..., 0:1], q[..., 1:2],
                   q[..., 2:3])


def block_knn(g: dict, qb, u, w: int, c: int, k: int, n_sb: int):
    """One box per block: ``(ids (nb,B,k), d2 (nb,B,k), ok (nb,B))`` (see the module doc).

    ``qb (nb, B, 3)`` queries, ``u (nb, B)`` radii the box is grown by (``inf`` gives an empty
    box). ``ids`` are anchor rows, ``d2`` squared distances, ascending.
    """
    dt = qb.dtype
    cell, origin = g["cell"].astype(dt), g["origin"].astype(dt)
    lo = jnp.min(qb - u[..., None], 1)
    hi = jnp.max(qb + u[..., None], 1)
    a = cell_coords(lo, origin, 1 / cell)
    b = cell_coords(hi, origin, 1 / cell)
    seg_s, seg_l, b = box_ranges(g["start"], a, b, w, n_sb)
    pos, valid, total = expand_ranges(seg_s, seg_l, c)
    d2 = _sq_dists(g["sx"][pos].astype(dt), g["sy"][pos].astype(dt), g["sz"][pos].astype(dt), qb)
    d2 = jnp.where(valid[:, None, :], d2, jnp.inf)
    vals, slot = select_k(d2, k)
    apos = jnp.take_along_axis(jnp.broadcast_to(pos[:, None, :], d2.shape), slot, -1)
    lo_r = origin + a.astype(dt) * cell
    hi_r = origin + (b + 1).astype(dt) * cell
    margin = jnp.minimum(qb - lo_r[:, None, :], hi_r[:, None, :] - qb).min(-1)
    eps = jnp.finfo(dt).eps
    slack = 8 * eps * (jnp.max(jnp.abs(origin)) + jnp.max(jnp.abs(qb - origin), -1) + cell)
    margin = jnp.maximum(margin - slack, 0)
    ok = (total[:, None] <= c) & (vals[..., -1] < margin * margin)
    return g["perm"][apos], vals, ok


def _passes(g, qs, start_here, k: int, p: dict, n_sb: int):
    """Tiers 1 and 2: phases of ONE loop over chunks of blocks (one compiled body).

    Phase 0 runs the (Hilbert-sorted) queries flagged ``start_here`` (the others go straight
    to the leaf tier), in blocks of ``p["block"]`` neighbours grown by ``rho`` cells. Phase 1
    runs each rejected query whose best k-th distance so far (an upper bound) is at most
    ``u2`` cells as a block of copies of itself, grown by that bound.
    Each phase reads a worklist fixed at its start, so the loop only writes its carried
    results (in place). Returns ``(ids, d2, ok, retried)`` over the ``n`` sorted queries; a
    rejected row keeps its best (uncertified) k-th distance, an upper bound for the leaf tier.
    """
    n, dt = qs.shape[0], qs.dtype
    bsz = p["block"]
    chunk = min(_CHUNK, n)
    size = bsz * n + chunk
    cell = g["cell"].astype(dt)
    rho, ucap = jnp.asarray(p["rho"], dt) * cell, jnp.asarray(p["u2"], dt) * cell

    first = jnp.nonzero(start_here, size=size, fill_value=n)[0].astype(jnp.int32)
    n_first = jnp.sum(jnp.where(start_here, 1, 0), dtype=jnp.int32)
    n_first = -(-n_first // bsz) * bsz  # whole blocks (the padding rows are dropped)

    def phase(ph, st):
        ids, d2, ok, tried = st
        retry = ~ok[:n] & (d2[:n, -1] <= ucap * ucap)
        tried = tried | ((ph > 0) & jnp.concatenate([retry, jnp.zeros((1,), bool)]))
        bad = jnp.nonzero(retry, size=n, fill_value=n)[0].astype(jnp.int32)
        again = jnp.concatenate([jnp.repeat(bad, bsz), jnp.full((chunk,), n, jnp.int32)])
        todo = jnp.where(ph == 0, first, again)
        n_todo = jnp.where(ph == 0, n_first,
                           bsz * jnp.sum(jnp.where(retry, 1, 0), dtype=jnp.int32))
        bound = jnp.sqrt(d2[:, -1])

        def step(j, st):
            ids, d2, ok = st
            cid = lax.dynamic_slice(todo, (j * chunk,), (chunk,))
            safe = jnp.minimum(cid, n - 1)
            bq = bound[safe]
            u = jnp.where(ph == 0, rho, jnp.minimum(bq, ucap))
            ap, v, o = block_knn(g, qs[safe].reshape(-1, bsz, 3), u.reshape(-1, bsz),
                                 p["w1"], p["c1"], k, n_sb)
            ap, v = ap.reshape(chunk, k), v.reshape(chunk, k)
            o = o.reshape(chunk) & (cid < n)
            # keep the answer, or a tighter bound for the next tier (phase 0 keeps every row)
            dst = jnp.where(o | (ph == 0) | (v[:, -1] < bq * bq), cid, n)
            return ids.at[dst].set(ap), d2.at[dst].set(v), ok.at[dst].set(o)

        steps = (n_todo + chunk - 1) // chunk
        return lax.fori_loop(0, steps, step, (ids, d2, ok)) + (tried,)

    init = (jnp.zeros((n + 1, k), jnp.int32), jnp.full((n + 1, k), jnp.inf, dt),
            jnp.zeros((n + 1,), bool), jnp.zeros((n + 1,), bool))
    ids, d2, ok, tried = lax.fori_loop(0, _PHASES, phase, init)
    return ids[:n], d2[:n], ok[:n], tried[:n]


def _compact(bad, group: int):
    """Row ids of ``bad`` rows first (padded with ``n``), and the number of loop steps."""
    n = bad.shape[0]
    ids = jnp.nonzero(bad, size=n, fill_value=n)[0].astype(jnp.int32)
    ids = jnp.concatenate([ids, jnp.full((group,), n, jnp.int32)])
    steps = (jnp.sum(jnp.where(bad, 1, 0), dtype=jnp.int32) + group - 1) // group
    return ids, steps


def _leaf_candidates(g, q, leaves, lvalid):
    """Squared distances ``(S, G, W * LEAF)`` of group queries ``q (S, G, 3)`` to the anchors
    of ``leaves (S, W)`` (``inf`` where invalid) and those anchors' rows ``(S, W * LEAF)``."""
    dt = q.dtype
    m = g["perm"].shape[0] // 2
    raw = (leaves[..., None] * LEAF + jnp.arange(LEAF, dtype=jnp.int32)).reshape(
        leaves.shape[0], -1)
    ok = jnp.repeat(lvalid, LEAF, -1) & (raw < g["start"][-1])
    pos = m + jnp.minimum(raw, m - 1)
    dd = _sq_dists(g["sx"][pos].astype(dt), g["sy"][pos].astype(dt), g["sz"][pos].astype(dt), q)
    return jnp.where(ok[:, None, :], dd, jnp.inf), g["perm"][pos]


def _merge_full(best, dd, rows, k: int):
    """Running top-k ``best = (ids, d2)`` merged with candidates ``dd (S, G, C)`` whose anchor
    rows are ``rows (S, C)``, by one selection over both."""
    v, s = select_k(jnp.concatenate([best[1], dd], -1), k)
    allp = jnp.concatenate([best[0], jnp.broadcast_to(rows[:, None, :], dd.shape)], -1)
    return jnp.take_along_axis(allp, s, -1), v


def _merge_insert(best, dd, rows, k: int):
    """:func:`_merge_full` for a window that few candidates improve: a loop moving each
    query's smallest candidate below its k-th distance into its sorted list, as long as any
    query has one (the loop runs as often as the most-improved query needs)."""
    if k == 1:
        return _merge_full(best, dd, rows, k)
    iota = jnp.arange(dd.shape[-1], dtype=dd.dtype)
    ik = jnp.arange(k, dtype=jnp.int32)
    rows = jnp.broadcast_to(rows[:, None, :], dd.shape)

    def more(st):
        dd, (_, bv) = st
        return jnp.any(jnp.min(dd, -1) < bv[..., -1])

    def body(st):
        dd, (bi, bv) = st
        m, j = min_slot(dd, iota, keepdims=True)
        hit = m < bv[..., -1:]
        r = jnp.sum(jnp.where(bv <= m, 1, 0), -1, keepdims=True, dtype=jnp.int32)
        row = jnp.take_along_axis(rows, j, -1)
        sv = jnp.concatenate([bv[..., :1], bv[..., :-1]], -1)
        si = jnp.concatenate([bi[..., :1], bi[..., :-1]], -1)
        nv = jnp.where(ik < r, bv, jnp.where(ik == r, m, sv))
        ni = jnp.where(ik < r, bi, jnp.where(ik == r, row, si))
        dd = jnp.where(hit & (iota == j), jnp.inf, dd)
        return dd, (jnp.where(hit, ni, bi), jnp.where(hit, nv, bv))

    return lax.while_loop(more, body, (dd, best))[1]


def _nearest_leaves(lb2, w: int):
    """The ``w`` smallest box distances ``(S, w)`` of ``lb2 (S, NL)`` and their leaves."""
    neg, lv = lax.top_k(-lb2, w)
    return -neg, lv.astype(jnp.int32)


def _sort_groups(qs, todo, gq: int, sb: int):
    """Regroup the compacted rows ``todo`` (groups of ``gq`` consecutive ones) so that each
    loop step's ``sb`` groups have similar query boxes (the step runs as long as its widest
    group needs): groups sorted by the edge of their query box, padding groups last."""
    n = qs.shape[0]
    ng = -(-todo.shape[0] // (gq * sb)) * sb
    ids = jnp.concatenate([todo, jnp.full((ng * gq - todo.shape[0],), n, jnp.int32)])
    ids = ids.reshape(ng, gq)
    use = ids < n
    q = qs[jnp.minimum(ids, n - 1)]
    ext = (jnp.max(jnp.where(use[..., None], q, -jnp.inf), 1)
           - jnp.min(jnp.where(use[..., None], q, jnp.inf), 1)).max(-1)
    ext = jnp.where(use[:, 0], jnp.where(jnp.isfinite(ext), ext, 0), jnp.inf)
    return ids[jnp.argsort(ext)].reshape(-1)


def _leaf_tier(g, qs, k: int, state, cap=None):
    """Tier 3 (module docstring): rejected rows, ``_LEAF_BATCH`` groups of ``_LEAF_GROUP``
    Hilbert neighbours per loop step, against the leaves, nearest leaf box first.

    Each inner step scans, per group, the ``_LEAF_WINDOW`` unscanned leaves whose boxes are
    nearest the group's query box, and the loop stops once every unscanned leaf of every group
    lies beyond the group's widest k-th distance bound ``u`` (the best found so far, or the
    earlier tiers' bound). Every anchor closer than ``u`` then was scanned: exact. Accepts the
    rows that found ``k`` anchors. ``cap`` (a distance): ``u`` starts at it, so a row with
    fewer than ``k`` anchors within ``cap`` stops there with other anchors, all beyond it."""
    ids, d2, ok = state
    n, dt = qs.shape[0], qs.dtype
    gq, sb = _LEAF_GROUP, _LEAF_BATCH
    lo_l, hi_l = g["leaf_lo"].astype(dt).T, g["leaf_hi"].astype(dt).T  # (3, NL)
    nl = lo_l.shape[1]
    win = min(_LEAF_WINDOW, nl)
    todo, steps = _compact(~ok, gq * sb)
    todo = _sort_groups(qs, todo, gq, sb)
    grow = 1 + 64 * jnp.finfo(dt).eps  # rounding allowance of the box-distance test
    rows = jnp.arange(sb, dtype=jnp.int32)[:, None]

    def body(i, st):
        ids, d2, ok = st
        rid = lax.dynamic_slice(todo, (i * gq * sb,), (gq * sb,)).reshape(sb, gq)
        use = rid < n
        safe = jnp.minimum(rid, n - 1)
        q = qs[safe]
        prior = jnp.where(use, d2[safe, -1], 0)
        if cap is not None:
            prior = jnp.minimum(prior, jnp.asarray(cap, dt) ** 2)
        qlo = jnp.min(jnp.where(use[..., None], q, jnp.inf), 1)
        qhi = jnp.max(jnp.where(use[..., None], q, -jnp.inf), 1)
        lb2 = 0
        for ax in range(3):  # (S, NL): inf for empty leaves (and empty groups)
            gap = jnp.maximum(jnp.maximum(lo_l[ax][None] - qhi[:, ax:ax + 1],
                                          qlo[:, ax:ax + 1] - hi_l[ax][None]), 0)
            lb2 = lb2 + gap * gap

        def bound(best):  # (S,) the group's widest k-th distance bound, squared
            return jnp.max(jnp.where(use, jnp.minimum(best[1][..., -1], prior), 0), 1) * grow

        def more(st):  # scanned leaves are at inf
            lbm, best = st
            near = jnp.min(lbm, 1)
            return jnp.any((near < jnp.inf) & (near <= bound(best)))

        def window(st):
            lbm, best = st
            v, lv = _nearest_leaves(lbm, win)
            dd, cand = _leaf_candidates(g, q, lv, (v < jnp.inf) & (v <= bound(best)[:, None]))
            return lbm.at[rows, lv].set(jnp.inf), _merge_insert(best, dd, cand, k)

        v, lv = _nearest_leaves(lb2, win)
        dd, cand = _leaf_candidates(g, q, lv, v < jnp.inf)
        init = (jnp.zeros((sb, gq, k), jnp.int32), jnp.full((sb, gq, k), jnp.inf, dt))
        best = _merge_full(init, dd, cand, k)
        _, (bi, bd) = lax.while_loop(more, window, (lb2.at[rows, lv].set(jnp.inf), best))
        hit = use & jnp.isfinite(bd[..., -1])
        dst = jnp.where(hit, rid, n).reshape(-1)
        return (ids.at[dst].set(bi.reshape(-1, k), mode="drop"),
                d2.at[dst].set(bd.reshape(-1, k), mode="drop"), ok.at[dst].set(True, mode="drop"))

    return lax.fori_loop(0, steps, body, (ids, d2, ok))


def _brute(g, qs, k, state):
    """Tier 4: brute force over every anchor (bucket order); masked ones never beat a valid
    one."""
    apos, d2, ok = state
    n, dt = qs.shape[0], qs.dtype
    m = g["sx"].shape[0] // 2  # the bucket-sorted copy only
    n_valid = g["start"][-1]
    scan = min(_SCAN3, m)
    nblk = -(-m // scan)
    ids_all, steps = _compact(~ok, _GROUP3)
    slot = jnp.arange(k, dtype=jnp.int32)

    def body(i, st):
        apos, d2 = st
        ids = lax.dynamic_slice(ids_all, (i * _GROUP3,), (_GROUP3,))
        q = qs[jnp.minimum(ids, n - 1)]

        def inner(j, best):
            raw = j * scan + jnp.arange(scan, dtype=jnp.int32)
            posn = jnp.minimum(raw, m - 1)
            dd = _sq_dists(g["sx"][posn][None].astype(dt), g["sy"][posn][None].astype(dt),
                           g["sz"][posn][None].astype(dt), q[None])[0]
            dd = jnp.where((raw < n_valid)[None, :], dd, jnp.inf)
            v, s = select_k(jnp.concatenate([best[1], dd], -1), k)
            allp = jnp.concatenate([best[0], jnp.broadcast_to(posn, dd.shape)], -1)
            return jnp.take_along_axis(allp, s, -1), v

        init = (jnp.zeros((_GROUP3, k), jnp.int32), jnp.full((_GROUP3, k), jnp.inf, dt))
        bp, bv = lax.fori_loop(0, nblk, inner, init)
        # every valid anchor has a finite distance, so inf slots exist only when k > n_valid;
        # slot j >= n_valid then takes sorted position j, a distinct masked row
        bp = g["perm"][jnp.where(jnp.isinf(bv), slot, bp)]
        dst = jnp.where(ids < n, ids, n)
        return apos.at[dst].set(bp, mode="drop"), d2.at[dst].set(bv, mode="drop")

    return lax.fori_loop(0, steps, body, (apos, d2))


def _near_anchors(g, qs, k: int, n_sb: int):
    """Whether each query has at least ``k`` anchors in the 2 x 2 x 2 cells around its nearest
    cell corner (3 x 3 x 3 around its cell from k = 8). The others lie off the anchors (or at
    their rim): tier 1 would rarely certify them, so they start in the leaf tier (a speed
    choice only: every tier is exact)."""
    dt = qs.dtype
    cell, origin = g["cell"].astype(dt), g["origin"].astype(dt)
    w = 2 if k < 8 else 3
    a = cell_coords(qs - (w - 1) / 2 * cell, origin, 1 / cell)
    _, run_len, _ = box_ranges(g["start"], a, a + (w - 1), w, n_sb)
    return jnp.sum(run_len, (-2, -1)) >= k


def leaf_nearest(g: dict, queries, cap=None):
    """Exact nearest anchor of each query by the leaf tier alone: ``(ids (Q,), d2 (Q,))``.

    No Hilbert sort and no block tiers: the queries run in their own order, 16 consecutive
    ones per group, so they should come in spatially coherent order (rows of a spatially
    sorted cloud). For the few rows a warm search leaves uncertified; :func:`knn_ids` is the
    search for many unsorted queries near the anchors. ``cap`` as in :func:`knn_ids`. A row
    finds an anchor whenever the grid holds a valid one (``d2`` is ``inf`` otherwise)."""
    n, dt = queries.shape[0], queries.dtype
    state = (jnp.zeros((n, 1), jnp.int32), jnp.full((n, 1), jnp.inf, dt), jnp.zeros((n,), bool))
    if n == 0:
        return state[0][:, 0], state[1][:, 0]
    ids, d2, _ = _leaf_tier(g, queries, 1, state, cap)
    return ids[:, 0], d2[:, 0]


def knn_ids(g: dict, queries, k: int, n_sb: int, cap=None):
    """Exact ``k``-NN of ``queries (Q, 3)`` (with ``cap``: exact for the neighbours within
    ``cap``; a row's other slots hold anchors beyond it, not necessarily the nearest ones).

    Returns ``(ids (Q, k), d2 (Q, k), stats)``: anchor rows, squared distances (ascending), and
    ``stats = [rows retried, rows sent to the leaf tier, rows brute-forced]`` (diagnostics).
    """
    q_n = queries.shape[0]
    p = plan(k)
    order = spatial_order(queries, g["origin"].astype(queries.dtype),
                          1 / g["cell"].astype(queries.dtype), g["order_shift"])
    n = q_n if q_n <= _CHUNK else -(-q_n // _CHUNK) * _CHUNK
    n = -(-n // _BLOCK) * _BLOCK  # a multiple of every block size
    order_p = jnp.concatenate([order, jnp.broadcast_to(order[-1:], (n - q_n,))])
    qs = queries[order_p]
    ids, d2, ok, tried = _passes(g, qs, _near_anchors(g, qs, k, n_sb), k, p, n_sb)
    ids, d2, ok1 = _leaf_tier(g, qs, k, (ids, d2, ok), cap)
    ids, d2 = _brute(g, qs, k, (ids, d2, ok1))
    out_ids = jnp.zeros((q_n, k), jnp.int32).at[order].set(ids[:q_n])
    out_d2 = jnp.zeros((q_n, k), d2.dtype).at[order].set(d2[:q_n])
    stats = jnp.stack([jnp.sum(jnp.where(x[:q_n], 1, 0), dtype=jnp.int32)
                       for x in (tried, ~ok, ~ok1)])
    return out_ids, out_d2, stats
