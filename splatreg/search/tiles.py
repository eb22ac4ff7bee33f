"""Exact nearest neighbour for ICP-style iterations through kd-tiles (private kernels).

A batch-friendly alternative to the voxel-hash search for the one query ICP repeats every
iteration: the nearest target anchor of every (moved) source sample. Everything is fixed-shape
and gather-light, so it runs well inside ``lax.map`` / ``vmap`` / ``shard_map``:

* :func:`kd_order` sorts a cloud into ``2^d`` equal **tiles** by recursive median splits along
  each group's widest axis (a balanced kd-tree's leaves). Masked rows sort last.
* :func:`build_tiles` stores the target's tiles (sorted coordinates, original row ids, validity,
  per-tile bounding boxes): a :class:`Tiles` pytree whose shapes depend only on the anchor count.
* :func:`tiled_nearest` answers ``(Q, 3)`` queries laid out in query tiles of ``tq`` consecutive
  rows (sort them once with :func:`kd_order`: a rigid motion keeps a tile compact), in tiers:

  1. each query tile tests its ``m`` candidate tiles with the smallest box-to-box distance; a
     query is **certified** when its best squared distance is no larger than its point-to-box
     squared distance to each of the next ``m2`` tiles and than the box-to-box distance of the
     tile after those (rounding is monotone, so a computed box distance never exceeds the
     computed distance to any anchor inside the box: the certificate is exact in floating
     point);
  2. uncertified queries are compacted and each searches its own nearest tiles (point-to-box),
     certified against every other tile;
  3. what is left is scanned against every anchor.

  Tiers 2 and 3 run ``chunk`` rows per step of a ``while_loop`` whose trip count follows the
  number of rows left, so their cost is near zero once the source sits on the target.

The answer is the brute-force one: distances are ``sqrt((ax-qx)^2 + (ay-qy)^2 + (az-qz)^2)``
(the summation order of :mod:`splatreg.search.index`, so both return identical distances);
among exactly tied anchors the returned one may differ. Query order only affects speed.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from splatreg.search.metric import min_slot, sq_dist

__all__ = ["Tiles", "kd_order", "tile_layout", "build_tiles", "tiled_nearest"]

_MIN_TILE = 32  # anchors per tile at least (tiles hold 32..63 rows)
_CANDIDATE_TILES = 8  # tiles tested per query tile
_CERT_TILES = 8  # further tiles certified per point (farther ones by their tile box)
_QUERY_TILE = 32  # queries per query tile
_CHUNK = 64  # uncertified queries per brute-force step
_OWN_TILES = 8  # tiles an uncertified query then searches on its own (tier 2)
_BLOCK = 16  # query tiles per step (512 queries: the distance block stays in cache)


class Tiles(NamedTuple):
    """A target cloud in kd-tiles, coordinates split per axis (vectorises on CPU):
    ``x, y, z (nt, ta)`` sorted coordinates (``+inf`` in masked / padded slots, so their
    distances are ``inf``), ``ids (nt, ta)`` int32 original rows, ``valid (nt, ta)``, tile boxes
    ``lo`` / ``hi`` ``(3, nt)`` over valid rows (empty tiles ``+inf`` / ``-inf``)."""

    x: jax.Array
    y: jax.Array
    z: jax.Array
    ids: jax.Array
    valid: jax.Array
    lo: jax.Array
    hi: jax.Array


def tile_layout(n: int, min_tile: int = _MIN_TILE) -> tuple[int, int]:
    """``(depth, tile)``: ``2^depth`` tiles of ``tile`` rows, ``2^depth * tile >= n``."""
    depth = max(0, (max(n, 1) // min_tile).bit_length() - 1)
    return depth, -(-n // (1 << depth))


def kd_order(points, valid, depth: int, tile: int):
    """Permutation of ``2^depth * tile`` rows (``points`` padded with masked rows) into kd-tiles.

    Returns ``perm (2^depth * tile,)`` int32; entries ``>= len(points)`` are padding. Masked /
    padded rows come last.
    """
    n = points.shape[0]
    total = (1 << depth) * tile
    key = jnp.where(valid[:, None], points, jnp.inf)
    key = jnp.concatenate([key, jnp.full((total - n, 3), jnp.inf, points.dtype)])
    perm = jnp.arange(total, dtype=jnp.int32)
    for level in range(depth):
        rows = perm.reshape(1 << level, -1)
        p = key[rows]  # (groups, size, 3)
        fin = jnp.isfinite(p)
        ext = (jnp.max(jnp.where(fin, p, -jnp.inf), 1) - jnp.min(jnp.where(fin, p, jnp.inf), 1))
        axis = jnp.argmax(jnp.where(jnp.isfinite(ext), ext, -1), -1)
        k = jnp.take_along_axis(p, axis[:, None, None], 2)[..., 0]
        perm = jnp.take_along_axis(rows, jnp.argsort(k, axis=1), 1).reshape(-1)
    return perm


def build_tiles(points, mask=None, min_tile: int = _MIN_TILE) -> Tiles:
    """Tile a ``(M, 3)`` target (``mask`` ``(M,)`` bool marks valid rows; ``None`` = all)."""
    m = points.shape[0]
    valid = jnp.ones((m,), bool) if mask is None else jnp.asarray(mask, bool)
    depth, ta = tile_layout(m, min_tile)
    perm = kd_order(points, valid, depth, ta)
    inside = perm < m
    rows = jnp.where(inside, perm, 0)
    ok = (inside & valid[rows]).reshape(1 << depth, ta)
    pts = jnp.where(ok[..., None], points[rows].reshape(1 << depth, ta, 3), jnp.inf)
    lo = jnp.min(pts, 1).T
    hi = jnp.max(jnp.where(ok[..., None], pts, -jnp.inf), 1).T
    return Tiles(pts[..., 0], pts[..., 1], pts[..., 2],
                 rows.reshape(1 << depth, ta).astype(jnp.int32), ok, lo, hi)


def _gap(lo, hi, q):
    return jnp.maximum(jnp.maximum(lo - q, q - hi), 0)


def _candidates(t: Tiles, qx, qy, qz, m: int, m2: int):
    """Per query tile (``qx, qy, qz (nq, tq)``): the best ``(d2, id)`` over its ``m`` nearest
    tiles (by box-to-box distance) and a certificate: no anchor outside those tiles is closer."""
    nq, tq = qx.shape
    qs = (qx, qy, qz)
    qlo = [jnp.min(c, 1)[:, None] for c in qs]
    qhi = [jnp.max(c, 1)[:, None] for c in qs]
    g = [jnp.maximum(jnp.maximum(t.lo[i][None] - qhi[i], qlo[i] - t.hi[i][None]), 0)
         for i in range(3)]
    box = g[0] ** 2 + g[1] ** 2 + g[2] ** 2  # (nq, nt); empty tiles: inf
    nt = box.shape[1]
    kk = min(m + m2 + 1, nt)
    neg, order = lax.top_k(-box, kk)  # nearest tiles first
    sel = order[:, :m]
    c = [a[sel].reshape(nq, 1, -1) for a in (t.x, t.y, t.z)]  # (nq, 1, m*ta)
    ci = t.ids[sel].reshape(nq, -1)
    d2 = sq_dist(*c, qx[..., None], qy[..., None], qz[..., None])  # masked slots: inf
    best, slot = min_slot(d2)  # (nq, tq)
    ids = jnp.take_along_axis(ci, slot, -1)
    # the next m2 tiles per point (point-to-box), every farther tile by the box-to-box bound
    full = kk == m + m2 + 1
    nxt = order[:, m:kk - 1] if full else order[:, m:]
    if nxt.shape[1]:
        gp = [_gap(t.lo[i][nxt][:, None], t.hi[i][nxt][:, None], qs[i][..., None])
              for i in range(3)]
        bound = jnp.min(gp[0] ** 2 + gp[1] ** 2 + gp[2] ** 2, -1)
    else:
        bound = jnp.full((nq, tq), jnp.inf, qx.dtype)
    if full:
        bound = jnp.minimum(bound, -neg[:, -1:])
    return best, ids, best <= bound


def _rows_fix(ok, state, chunk: int, step):
    """Run ``step(rows, live, state) -> state`` over the rows where ``ok`` is False, ``chunk``
    at a time (compacted once; a ``while_loop`` whose trip count follows their number)."""
    n = ok.shape[0]
    n_bad = jnp.sum(~ok)
    todo = jnp.nonzero(~ok, size=n + chunk, fill_value=n)[0].astype(jnp.int32)

    def body(c):
        i, st = c
        rows = lax.dynamic_slice_in_dim(todo, i * chunk, chunk)
        live = rows < n
        return i + 1, step(jnp.where(live, rows, 0), live, st)

    return lax.while_loop(lambda c: c[0] * chunk < n_bad, body,
                          (jnp.asarray(0, jnp.int32), state))[1]


def _own_tiles(t: Tiles, q, best, ids, ok, m: int, chunk: int):
    """Tier 2: each uncertified query searches its own ``m`` nearest tiles (point-to-box) and is
    certified against every other tile. Returns ``(best, ids, hard)``; ``hard`` marks rows that
    are still uncertified."""
    n = q.shape[0]

    def step(rows, live, st):
        best, ids, hard = st
        qr = q[rows]
        g = [_gap(t.lo[i][None], t.hi[i][None], qr[:, i:i + 1]) for i in range(3)]
        lb = g[0] ** 2 + g[1] ** 2 + g[2] ** 2  # (chunk, nt)
        _, sel = lax.top_k(-lb, m)
        c = [a[sel].reshape(chunk, -1) for a in (t.x, t.y, t.z)]  # (chunk, m*ta)
        d2 = sq_dist(*c, qr[:, 0:1], qr[:, 1:2], qr[:, 2:3])
        d_min, slot = min_slot(d2)
        chosen = jnp.zeros(lb.shape, bool).at[jnp.arange(chunk)[:, None], sel].set(True)
        cert = d_min <= jnp.min(jnp.where(chosen, jnp.inf, lb), -1)
        w = jnp.where(live, rows, n)
        best = best.at[w].set(d_min, mode="drop")
        ids = ids.at[w].set(jnp.take_along_axis(t.ids[sel].reshape(chunk, -1), slot[:, None],
                                                -1)[:, 0], mode="drop")
        return best, ids, hard.at[jnp.where(live & ~cert, rows, n)].set(True, mode="drop")

    return _rows_fix(ok, (best, ids, jnp.zeros((n,), bool)), chunk, step)


def _brute_fix(t: Tiles, q, best, ids, ok, chunk: int):
    """Tier 3: scan every anchor for the rows where ``ok`` is False."""
    n = q.shape[0]
    ax, ay, az = (a.reshape(1, -1) for a in (t.x, t.y, t.z))
    ai = t.ids.reshape(-1)

    def step(rows, live, st):
        best, ids = st
        qr = q[rows]
        d_min, slot = min_slot(sq_dist(ax, ay, az, qr[:, 0:1], qr[:, 1:2], qr[:, 2:3]))
        w = jnp.where(live, rows, n)
        return best.at[w].set(d_min, mode="drop"), ids.at[w].set(ai[slot], mode="drop")

    return _rows_fix(ok, (best, ids), chunk, step)


def tiled_nearest(t: Tiles, queries, *, m: int = _CANDIDATE_TILES, m2: int = _CERT_TILES,
                  tq: int = _QUERY_TILE, chunk: int = _CHUNK, block: int = _BLOCK):
    """Exact nearest anchor of each query: ``(idx int32 (Q,), dist (Q,))`` (see module doc).

    ``queries (Q, 3)`` in the anchors' dtype; consecutive rows form query tiles of ``tq`` (a
    final partial tile is padded with its last row). ``m`` candidate tiles per query tile, ``m2``
    further tiles certified per point, ``chunk`` uncertified rows per brute-force step, ``block``
    query tiles per step (bounds the working set). Rows with no valid anchor get distance ``inf``.
    """
    n = queries.shape[0]
    m = min(m, t.lo.shape[1])
    pad = -n % tq
    q = jnp.concatenate([queries, jnp.broadcast_to(queries[-1:], (pad, 3))]) if pad else queries
    qx, qy, qz = (q[:, i].reshape(-1, tq) for i in range(3))
    nq = qx.shape[0]
    if nq <= block:
        best, ids, ok = _candidates(t, qx, qy, qz, m, m2)
    else:  # query tiles in blocks: bounded (cache-sized) distance blocks
        nb = -(-nq // block)
        padb = nb * block - nq
        cols = [jnp.concatenate([c, jnp.broadcast_to(c[-1:], (padb, tq))]).reshape(nb, block, tq)
                for c in (qx, qy, qz)]
        best, ids, ok = lax.map(lambda c: _candidates(t, *c, m, m2), tuple(cols))
        best, ids, ok = (a.reshape(nb * block, tq)[:nq] for a in (best, ids, ok))
    best, ids = best.reshape(-1), ids.reshape(-1)
    if m < t.lo.shape[1]:
        m_own = min(_OWN_TILES, t.lo.shape[1])
        best, ids, hard = _own_tiles(t, q, best, ids, ok.reshape(-1), m_own, chunk)
        if m_own < t.lo.shape[1]:
            best, ids = _brute_fix(t, q, best, ids, ~hard, chunk)
    return ids[:n], jnp.sqrt(best[:n])

