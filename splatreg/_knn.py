"""Exact fixed-shape k-nearest search over the voxel-hash grid (private kernels).

Three tiers, each exact on the rows it accepts, so the answer is always the brute-force one:

1. **Blocks.** Queries are sorted along a Hilbert curve and cut into blocks of 4 neighbours. A
   block lists the anchors of ONE shared cell box (its queries' bounding box grown by a radius
   guess, at most ``w`` cells a side) as a few contiguous ranges of bucket-sorted anchors, and all
   its queries are distance-tested against that one candidate list (dense, gather-light work).
   A row is accepted when the list was complete (not cut at ``c`` slots) and its k-th distance is
   below the distance from the query to the box boundary (less a rounding allowance): then no
   anchor outside the box can be closer.
2. **Per query.** Rejected rows are compacted and re-run one per box, grown by their own tier-1
   k-th distance (an upper bound on the true one), or by a probe radius when tier 1 found fewer
   than ``k`` anchors. Same acceptance test.
3. **Brute force.** Rows still rejected (far from every anchor, or in cells denser than the
   candidate budget) are scanned against every anchor.

Tiers 2 and 3 run in ``lax.while_loop`` over fixed-size groups of the compacted rows, so their
cost follows the number of rejected rows and every shape stays static. Ties (equal distances)
are broken by the internal bucket order, not by anchor index.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax import lax

from splatreg._grid import SB, box_ranges, cell_coords, expand_ranges, spatial_order

_BLOCK = 4  # queries per tier-1 block
_CHUNK = 1024  # tier-1 queries per lax.map step (keeps the working set in cache)
_GROUP3 = 32  # tier-3 rows per loop step
_SCAN3 = 2048  # tier-3 anchors per inner step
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
        c1 = max(16 * math.ceil(0.4 * w1 * w1), 4 * k)
    # a retried query's own box [q - u, q + u] spans at most 2u + 2 cells: u <= (w1 - 2) / 2
    return dict(block=block, rho=rho, w1=w1, c1=c1, u2=(w1 - 2) / 2)


def _min_slot(d, alive, iota):
    """Smallest live value per row and its first live slot (live: not yet selected).

    ``iota`` is a float iota (a float where-min vectorises better on CPU than an int one).
    """
    m = jnp.min(d, -1, keepdims=True)
    hit = d == m if alive is None else (d == m) & alive
    j = jnp.min(jnp.where(hit, iota, jnp.inf), -1, keepdims=True)
    return m, jnp.minimum(j, d.shape[-1] - 1).astype(jnp.int32)


def _select_flat(d, k: int):
    """``select_k`` without the group pruning (repeated min, or ``lax.top_k`` for large k).

    Selected slots are retired through ``alive`` (not just set to ``inf``), so a row with
    fewer than ``k`` finite values still returns ``k`` distinct slots.
    """
    c = d.shape[-1]
    if k > _ITERSEL_MAX_K:
        neg, slot = lax.top_k(-d, k)
        return -neg, slot.astype(jnp.int32)
    iota = jnp.arange(c, dtype=d.dtype)
    if k == 1:
        m, j = _min_slot(d, None, iota)
        return m, j
    islot = jnp.arange(c, dtype=jnp.int32)
    alive = jnp.ones(d.shape, bool)
    if k <= _UNROLL_K:
        vals, slots = [], []
        for i in range(k):
            m, j = _min_slot(d, alive, iota)
            vals.append(m)
            slots.append(j)
            if i + 1 < k:
                alive = alive & (islot != j)
                d = jnp.where(alive, d, jnp.inf)
        return jnp.concatenate(vals, -1), jnp.concatenate(slots, -1)

    def body(i, st):
        d, alive, vals, slots = st
        m, j = _min_slot(d, alive, iota)
        vals = lax.dynamic_update_index_in_dim(vals, m[..., 0], i, -1)
        slots = lax.dynamic_update_index_in_dim(slots, j[..., 0], i, -1)
        alive = alive & (islot != j)
        return jnp.where(alive, d, jnp.inf), alive, vals, slots

    init = (d, alive, jnp.zeros(d.shape[:-1] + (k,), d.dtype),
            jnp.zeros(d.shape[:-1] + (k,), jnp.int32))
    return lax.fori_loop(0, k, body, init)[2:]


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
    return ((cx[:, None, :] - q[..., 0:1]) ** 2 + (cy[:, None, :] - q[..., 1:2]) ** 2
            + (cz[:, None, :] - q[..., 2:3]) ** 2)


def block_knn(g: dict, qb, u, w: int, c: int, k: int, n_sb: int):
    """One box per block: ``(pos (nb,B,k), d2 (nb,B,k), ok (nb,B))`` (see the module doc).

    ``qb (nb, B, 3)`` queries, ``u (nb, B)`` radii the box is grown by (``inf`` gives an empty
    box). ``pos`` are sorted-anchor positions, ``d2`` squared distances, ascending.
    """
    dt = qb.dtype
    cell = g["cell"].astype(dt)
    origin = g["origin"].astype(dt)
    inv = 1 / cell
    lo = jnp.min(qb - u[..., None], 1)
    hi = jnp.max(qb + u[..., None], 1)
    a = cell_coords(lo, origin, inv)
    b = cell_coords(hi, origin, inv)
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
    return apos, vals, ok


def _passes(g, qs, k: int, p: dict, n_sb: int):
    """Tiers 1 and 2 as ONE worklist loop over chunks of blocks (one compiled body).

    The worklist starts as every (Hilbert-sorted) query, in blocks of ``p["block"]``
    neighbours grown by ``rho`` cells. A query rejected there is appended as a block of copies
    of itself, grown by its own k-th distance (capped at ``u2`` cells; the cap when tier 1
    found fewer than k). A query rejected a second time is left for the brute-force tier.
    Results are stored by worklist position (in-place slice updates) and merged once at the
    end. Returns ``(pos, d2, ok, retried)`` over the ``n`` sorted queries.
    """
    n, dt = qs.shape[0], qs.dtype
    bsz = p["block"]
    chunk = min(_CHUNK, n)
    cap = n + bsz * n + bsz * chunk
    cell = g["cell"].astype(dt)
    rho, ucap = jnp.asarray(p["rho"], dt) * cell, jnp.asarray(p["u2"], dt) * cell
    ids0 = jnp.concatenate([jnp.arange(n, dtype=jnp.int32), jnp.full((cap - n,), n, jnp.int32)])
    init = (ids0, jnp.int32(0), jnp.int32(n), jnp.zeros((cap, k), jnp.int32),
            jnp.full((cap, k), jnp.inf, dt), jnp.zeros((cap,), bool))

    def body(st):
        ids, read, write, r_pos, r_d2, r_ok = st
        cid = lax.dynamic_slice(ids, (read,), (chunk,))
        live = cid < n
        retry = read >= n  # the first pass fills whole chunks
        safe = jnp.minimum(cid, n - 1)
        u = jnp.where(retry, jnp.minimum(jnp.sqrt(r_d2[safe, -1]), ucap), rho)
        ap, v, o = block_knn(g, qs[safe].reshape(-1, bsz, 3), u.reshape(-1, bsz),
                             p["w1"], p["c1"], k, n_sb)
        o = o.reshape(chunk) & live
        r_pos = lax.dynamic_update_slice(r_pos, ap.reshape(chunk, k), (read, jnp.int32(0)))
        r_d2 = lax.dynamic_update_slice(r_d2, v.reshape(chunk, k), (read, jnp.int32(0)))
        r_ok = lax.dynamic_update_slice(r_ok, o, (read,))
        bad = live & ~o & ~retry
        at = jnp.nonzero(bad, size=chunk, fill_value=chunk)[0]
        again = jnp.where(at < chunk, cid[jnp.minimum(at, chunk - 1)], n)
        ids = lax.dynamic_update_slice(ids, jnp.repeat(again, bsz), (write,))
        n_again = jnp.sum(jnp.where(bad, 1, 0)).astype(jnp.int32)
        return ids, read + chunk, write + bsz * n_again, r_pos, r_d2, r_ok

    ids, _, _, r_pos, r_d2, r_ok = lax.while_loop(lambda st: st[1] < st[2], body, init)
    rid = ids[n::bsz]  # one row per retry block (the sentinel n past the end)
    live = rid < n
    dst = jnp.where(live & r_ok[n::bsz], rid, n)

    def merge(first, again):
        return jnp.concatenate([first[:n], first[:1]]).at[dst].set(again)[:n]

    retried = jnp.zeros((n + 1,), bool).at[jnp.where(live, rid, n)].set(True)[:n]
    ok = r_ok[:n] | jnp.zeros((n + 1,), bool).at[dst].set(True)[:n]
    return merge(r_pos, r_pos[n::bsz]), merge(r_d2, r_d2[n::bsz]), ok, retried


def _compact(bad, group: int):
    """Row ids of ``bad`` rows first (padded with ``n``), and the number of loop steps."""
    n = bad.shape[0]
    ids = jnp.nonzero(bad, size=n, fill_value=n)[0].astype(jnp.int32)
    ids = jnp.concatenate([ids, jnp.full((group,), n, jnp.int32)])
    steps = (jnp.sum(jnp.where(bad, 1, 0)).astype(jnp.int32) + group - 1) // group
    return ids, steps


def _tier3(g, qs, k, state):
    """Brute force over every sorted anchor; masked ones never beat a valid one."""
    apos, d2, ok = state
    n, dt = qs.shape[0], qs.dtype
    m = g["sx"].shape[0]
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
        bp = jnp.where(jnp.isinf(bv), slot, bp)
        dst = jnp.where(ids < n, ids, n)
        return apos.at[dst].set(bp, mode="drop"), d2.at[dst].set(bv, mode="drop")

    return lax.fori_loop(0, steps, body, (apos, d2))


def knn_sorted_positions(g: dict, queries, k: int, n_sb: int):
    """Exact ``k``-NN of ``queries (Q, 3)`` in sorted-anchor terms.

    Returns ``(pos (Q, k), d2 (Q, k), stats)``: sorted-anchor positions, squared distances
    (ascending), and ``stats = [rows retried per query, rows brute-forced]`` (diagnostics).
    """
    q_n = queries.shape[0]
    p = plan(k)
    order = spatial_order(queries, g["origin"].astype(queries.dtype),
                          1 / g["cell"].astype(queries.dtype), g["order_shift"])
    n = q_n if q_n <= _CHUNK else -(-q_n // _CHUNK) * _CHUNK
    n = -(-n // _BLOCK) * _BLOCK  # a multiple of every block size
    order_p = jnp.concatenate([order, jnp.broadcast_to(order[-1:], (n - q_n,))])
    qs = queries[order_p]
    apos, d2, ok, tried = _passes(g, qs, k, p, n_sb)
    apos, d2 = _tier3(g, qs, k, (apos, d2, ok))
    pos = jnp.zeros((q_n, k), jnp.int32).at[order].set(apos[:q_n])
    dist2 = jnp.zeros((q_n, k), d2.dtype).at[order].set(d2[:q_n])
    stats = jnp.stack([jnp.sum(jnp.where(tried[:q_n], 1, 0)), jnp.sum(jnp.where(ok[:q_n], 0, 1))])
    return pos, dist2, stats
