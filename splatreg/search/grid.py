"""Voxel-hash grid behind :mod:`splatreg.search.index` (private kernels).

Layout
------
A point ``p`` lies in the integer cell ``c = floor((p - origin) / cell)``. Cells are grouped in
superblocks of ``8 x 8 x 8``; a cell's *bucket* is its residue inside the superblock (x fastest)
plus ``512 * (hash(superblock) mod n_sb)``. Anchors are sorted by bucket and ``start[b]`` is the
first sorted position of bucket ``b`` (``start[T]`` = number of valid anchors; masked anchors sort
after every valid one). Two properties make the queries cheap and exact:

* a run of cells ``x0..x1`` along x inside one superblock is a run of consecutive buckets, hence
  ONE contiguous range of sorted anchors ``[start[b(x0)], start[b(x1) + 1])``: a box of cells is
  enumerated as at most two ranges per (y, z) row;
* the cells of a box at most 8 cells wide have pairwise distinct residues, so they map to
  distinct buckets and a box never yields an anchor twice, even under hash collisions (a
  collision only adds anchors of some far cell, which the exact distance test then rejects).

The index also holds the anchors in a second order, along a Hilbert curve, cut into *leaves* of
``LEAF`` (32) consecutive anchors, each with the bounding box of its anchors: queries far from
the anchors (whose neighbours lie beyond any 8-cell box) prune whole leaves by their box
distance instead of listing cells.

The grid never decides an answer: it only lists candidates, and every query checks that the
listed boxes cover a ball that contains its answer (see :mod:`splatreg.search.exact`).

All shapes depend only on the anchor count ``M`` (and static query parameters), never on data,
so one compiled query serves every cloud padded to the same size.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
from jax import lax

SB_BITS = 3
SB = 1 << SB_BITS  # superblock edge, in cells; also the widest box a query may enumerate
RES = SB**3
_PRIMES = (73856093, 19349663, 83492791)
LEAF = 32  # anchors per leaf (a run of Hilbert-ordered anchors with a bounding box)
_CLAMP = 1 << 28  # cell coordinates are clamped here (far points simply find nothing)
_ORDER_BITS = 10  # Hilbert ordering grid: 1024 cells per axis
_SPACING_SAMPLES = 128
_SUBSET = 32768  # anchors the spacing is measured on (rescaled to the whole cloud)
_TARGET_BALL_COUNT = 11.0  # anchors expected within one cell of an anchor (auto cell size)


def n_superblocks(m: int) -> int:
    """Static hash-table size (in superblocks) for ``m`` anchors: a power of two ~ m / 128."""
    return 1 << max(0, math.ceil(math.log2(max(1, -(-int(m) // 128)))))


def cell_coords(p, origin, inv_cell):
    """Integer cell coordinates ``(..., 3)`` int32 of points ``p`` (clamped to +-2^28)."""
    c = jnp.floor((p - origin) * inv_cell)
    return jnp.clip(c, -_CLAMP, _CLAMP).astype(jnp.int32)


def bucket_ids(c, n_sb: int):
    """Bucket of integer cells ``c (..., 3)`` (see the module docstring)."""
    r = c & (SB - 1)
    res = r[..., 0] + SB * r[..., 1] + (SB * SB) * r[..., 2]
    s = c >> SB_BITS
    h = (s[..., 0] * _PRIMES[0]) ^ (s[..., 1] * _PRIMES[1]) ^ (s[..., 2] * _PRIMES[2])
    return res + RES * (h & (n_sb - 1))


# --------------------------------------------------------------------------- cell size


def _strided(m: int, n: int):
    n = min(n, m)
    return jnp.asarray([(i * m) // n for i in range(n)], jnp.int32)


def _fold_anchors(points, valid, fn, init, chunk: int = 1 << 16):
    """Fold ``fn(carry, xyz (3, n), valid (n,))`` over static anchor slices.

    Each slice is one fused reduction (nothing ``(samples, M)``-sized is materialised).
    """
    m = points.shape[0]
    carry = init
    for lo in range(0, m, chunk):
        hi = min(m, lo + chunk)
        carry = fn(carry, points[lo:hi].T, valid[lo:hi])
    return carry


def estimate_spacing(points, valid):
    """``(spacing, cell)``: median nearest-distinct-neighbour distance and the auto cell edge.

    Measured on an evenly strided subset of at most 32768 anchors (all of them below that):
    the median, over 128 strided samples, of the distance to the nearest subset anchor at a
    positive distance (exact duplicates are not a spacing), and the mean counts ``n(2s)``,
    ``n(4s)`` within 2 and 4 spacings, which give the local dimension ``D = log2(n(4s)/n(2s))``
    (clamped to [1, 3]). The cell holds about 11 anchors within one cell of an anchor:
    ``cell = 2 s (11 / n(2s))^(1/D)``, clamped to ``[s, 8 s]`` (4 s on a uniformly sampled
    surface, 2.5 s in a uniform volume). Both are rescaled from the subset to the whole cloud
    by ``(n_subset / n_valid)^(1/D)``. Degenerate clouds (one distinct position) give
    ``spacing = 0`` and ``cell = 1``. Traceable.
    """
    m = points.shape[0]
    dt = points.dtype
    sub = _strided(m, _SUBSET)
    pts, ok_sub = points[sub], valid[sub]
    rows = _strided(sub.shape[0], _SPACING_SAMPLES)
    sp, sv = pts[rows], ok_sub[rows]

    def sq(p):
        return (sp[:, 0:1] - p[0]) ** 2 + (sp[:, 1:2] - p[1]) ** 2 + (sp[:, 2:3] - p[2]) ** 2

    def nn(carry, p, ok):
        d2 = sq(p)
        d2 = jnp.where(ok[None, :] & (d2 > 0), d2, jnp.inf)
        return jnp.minimum(carry, jnp.min(d2, 1))

    nn2 = _fold_anchors(pts, ok_sub, nn, jnp.full(rows.shape, jnp.inf, dt))
    srt = jnp.sort(jnp.where(sv, nn2, jnp.inf))
    n_fin = jnp.sum(jnp.isfinite(srt))
    s = jnp.where(n_fin > 0, jnp.sqrt(srt[jnp.maximum(n_fin - 1, 0) // 2]), 0)

    def counts(carry, p, ok):
        d2 = jnp.where(ok[None, :], sq(p), jnp.inf)  # int-valued where-sums vectorise on CPU
        c2 = jnp.sum(jnp.where(d2 <= 4 * s * s, 1, 0), 1, dtype=jnp.int32)
        c4 = jnp.sum(jnp.where(d2 <= 16 * s * s, 1, 0), 1, dtype=jnp.int32)
        return carry[0] + c2, carry[1] + c4

    z = jnp.zeros(rows.shape, jnp.int32)
    c2, c4 = _fold_anchors(pts, ok_sub, counts, (z, z))
    c2, c4 = jnp.where(sv, c2 - 1, 0), jnp.where(sv, c4 - 1, 0)  # minus the sample itself
    nsv = jnp.maximum(jnp.sum(sv), 1)
    n2 = jnp.maximum(jnp.sum(c2) / nsv, 1.0).astype(dt)
    n4 = jnp.maximum(jnp.sum(c4) / nsv, 1.0).astype(dt)
    dim = jnp.clip(jnp.log2(n4 / n2), 1.0, 3.0)
    cell = jnp.clip(2 * s * (jnp.asarray(_TARGET_BALL_COUNT, dt) / n2) ** (1 / dim), s, 8 * s)
    scale = (jnp.maximum(jnp.sum(ok_sub), 1) / jnp.maximum(jnp.sum(valid), 1)).astype(dt)
    scale = scale ** (1 / dim)
    s, cell = s * scale, cell * scale
    return s, jnp.where(s > 0, cell, jnp.ones((), dt))


# --------------------------------------------------------------------------- sorting


def sort_perm(keys, key_bits: int):
    """Stable permutation sorting non-negative int ``keys < 2**key_bits`` (ties: by index).

    LSD radix over single-operand sorts: each pass sorts ``digit << b | position`` packed in one
    uint32 (``b`` = bits of the length), cheaper on CPU than a key/value ``lax.sort``.
    """
    n = keys.shape[0]
    ib = max(1, (n - 1).bit_length())
    db = 32 - ib
    if db < 4 or key_bits <= 0:
        return lax.sort((keys, jnp.arange(n, dtype=jnp.int32)), num_keys=1)[1]
    keys = keys.astype(jnp.uint32)
    pos = jnp.arange(n, dtype=jnp.uint32)
    low = jnp.uint32((1 << ib) - 1)
    perm, cur = None, keys
    for shift in range(0, key_bits, db):
        digit = (cur >> shift) & jnp.uint32((1 << min(db, key_bits - shift)) - 1)
        r = jnp.sort((digit << ib) | pos) & low
        perm = r if perm is None else perm[r]
        cur = keys[perm]
    return perm.astype(jnp.int32)


def host_sort_perm(keys):
    """:func:`sort_perm` of concrete non-negative int ``keys`` on the host: the same stable
    permutation (ties by index). One NumPy sort of ``key << 32 | index`` (distinct values, so
    any sort is stable), cheaper on CPU than XLA's sort."""
    k = np.asarray(keys).astype(np.int64)
    return (np.sort((k << 32) | np.arange(k.size, dtype=np.int64)) & 0xFFFFFFFF).astype(np.int32)


# --------------------------------------------------------------------------- build


def leaf_count(m: int) -> int:
    """Number of leaves (runs of ``LEAF`` consecutive Hilbert-ordered anchors) for ``m``."""
    return -(-int(m) // LEAF)


def grid_keys(points, valid, cell, n_sb: int) -> dict:
    """The two sort keys of :func:`build_grid` (traceable): ``bucket`` (masked rows: ``T``,
    after every bucket; ``bucket_bits`` bits) and ``hilbert`` (the leaf order, on a half-cell
    grid; masked rows after every code; ``hilbert_bits`` bits), with the ``origin`` and the
    ordering grid's ``order_shift`` they were computed from."""
    dt = points.dtype
    t = RES * n_sb
    big = jnp.asarray(jnp.finfo(dt).max, dt)
    origin = jnp.min(jnp.where(valid[:, None], points, big), 0)
    origin = jnp.where(jnp.any(valid), origin, jnp.zeros((3,), dt))
    c = cell_coords(points, origin, 1 / cell)
    extent = jnp.max(jnp.where(valid[:, None], c, 0))
    shift = jnp.sum((2 * extent + 1) >> (_ORDER_BITS + jnp.arange(22, dtype=jnp.int32)) > 0)
    shift = shift.astype(jnp.int32)
    h = cell_coords(points, origin, 2 / cell)
    code = hilbert_codes(jnp.clip(h >> shift, 0, (1 << _ORDER_BITS) - 1))
    return dict(bucket=jnp.where(valid, bucket_ids(c, n_sb), t),
                hilbert=jnp.where(valid, code, 1 << (3 * _ORDER_BITS)),
                origin=origin, order_shift=shift)


def key_bits(n_sb: int) -> tuple:
    """Bit widths of :func:`grid_keys`' ``(bucket, hilbert)`` keys (for :func:`sort_perm`)."""
    return (RES * n_sb).bit_length(), 3 * _ORDER_BITS + 1


def grid_from_perms(points, valid, keys: dict, perm_bucket, perm_hilbert, n_sb: int) -> dict:
    """:func:`build_grid` from its keys and their stable sorting permutations (traceable)."""
    dt = points.dtype
    t = RES * n_sb
    counts = jnp.zeros((t + 1,), jnp.int32).at[keys["bucket"]].add(1)
    start = jnp.concatenate([jnp.zeros((1,), jnp.int32), jnp.cumsum(counts[:t], dtype=jnp.int32)])
    # leaves: runs of LEAF Hilbert-ordered anchors, each with the tight box of its valid ones
    srt, ok = points[perm_hilbert], valid[perm_hilbert]
    pad = leaf_count(points.shape[0]) * LEAF - points.shape[0]
    inf = jnp.asarray(jnp.inf, dt)
    lo = jnp.concatenate([jnp.where(ok[:, None], srt, inf), jnp.full((pad, 3), inf, dt)])
    hi = jnp.concatenate([jnp.where(ok[:, None], srt, -inf), jnp.full((pad, 3), -inf, dt)])
    both = jnp.concatenate([points[perm_bucket], srt])
    return dict(sx=both[:, 0], sy=both[:, 1], sz=both[:, 2],
                perm=jnp.concatenate([perm_bucket, perm_hilbert]).astype(jnp.int32),
                start=start, leaf_lo=jnp.min(lo.reshape(-1, LEAF, 3), 1),
                leaf_hi=jnp.max(hi.reshape(-1, LEAF, 3), 1), origin=keys["origin"],
                order_shift=keys["order_shift"])


def build_grid(points, valid, cell, n_sb: int) -> dict:
    """Sorted anchors, bucket table and leaves (see the module docstring). Traceable.

    ``sx/sy/sz/perm`` are ``(2M,)``: the bucket-sorted anchors, then the Hilbert-sorted ones
    (the leaf order); ``start`` is ``(T + 1,)``; ``leaf_lo`` / ``leaf_hi`` are
    ``(ceil(M / LEAF), 3)``. (:class:`splatreg.search.index.SpatialIndex` runs the same three
    steps with the two sorts on the host when the points are concrete.)"""
    keys = grid_keys(points, valid, cell, n_sb)
    bb, hb = key_bits(n_sb)
    return grid_from_perms(points, valid, keys, sort_perm(keys["bucket"], bb),
                           sort_perm(keys["hilbert"], hb), n_sb)


# --------------------------------------------------------------------------- boxes


def _rows_center_out(w: int):
    """The ``w x w`` (y, z) row offsets of a box, nearest the box centre first (static)."""
    offs = sorted(((y, z) for y in range(w) for z in range(w)),
                  key=lambda t: ((t[0] - (w - 1) / 2) ** 2 + (t[1] - (w - 1) / 2) ** 2, t))
    return (jnp.asarray([t[0] for t in offs], jnp.int32), jnp.asarray([t[1] for t in offs],
                                                                        jnp.int32))


def box_ranges(start, a, b, w: int, n_sb: int):
    """Sorted-anchor ranges covering the cell box ``[a, min(b, a + w - 1)]`` (``w <= 8``).

    ``a, b`` are ``(..., 3)`` int32 corners. Returns ``(run_start, run_len, b_clipped)`` with
    ``run_* (..., w^2, 2)``: for each (y, z) row of the box, its x-run split at the superblock
    boundary into at most two contiguous ranges. Together they hold every anchor of the box,
    each exactly once. Rows come centre-out, so a candidate list cut at a budget keeps the
    anchors nearest the box centre (a cut list still gives a tight k-th distance bound).
    """
    b = jnp.minimum(b, a + (w - 1))
    oy, oz = _rows_center_out(w)
    y = a[..., 1:2] + oy
    z = a[..., 2:3] + oz
    row_ok = (y <= b[..., 1:2]) & (z <= b[..., 2:3])
    x0, x1 = a[..., 0:1], b[..., 0:1]
    xs = ((x0 >> SB_BITS) + 1) << SB_BITS
    e1 = jnp.minimum(x1, xs - 1)

    def run(xa, xb, ok):
        xa = jnp.broadcast_to(xa, y.shape)
        bk = bucket_ids(jnp.stack([xa, y, z], -1), n_sb)
        s = start[bk]
        e = start[bk + (jnp.broadcast_to(xb, y.shape) - xa) + 1]
        return s, jnp.where(ok, e - s, 0)

    s1, l1 = run(x0, e1, row_ok)
    s2, l2 = run(xs, x1, row_ok & (x1 >= xs))
    return jnp.stack([s1, s2], -1), jnp.stack([l1, l2], -1), b


def expand_ranges(run_start, run_len, c: int):
    """First ``c`` sorted positions of the concatenated ranges: ``(pos, valid, total)``.

    ``run_* (..., R, 2)`` as returned by :func:`box_ranges` (any layout: the ranges are taken
    in row-major order). ``pos (..., c)`` (0 where not valid), ``valid (..., c)`` and
    ``total (...)``, the number of anchors in all ranges (``total > c`` means the list was cut:
    the caller must not trust it). Gather-free: inside a range, ``pos - slot`` is constant, so
    its jumps are scattered at the range starts and prefix-summed over the slots.
    """
    lead = run_len.shape[:-2]
    lens = run_len.reshape(-1, run_len.shape[-2] * run_len.shape[-1])
    starts = run_start.reshape(lens.shape)
    nb = lens.shape[0]
    cum = jnp.cumsum(lens, 1)
    begin = cum - lens
    delta = starts - begin
    jump = delta - jnp.concatenate([jnp.zeros((nb, 1), jnp.int32), delta[:, :-1]], 1)
    rows = jnp.broadcast_to(jnp.arange(nb, dtype=jnp.int32)[:, None], begin.shape)
    marks = jnp.zeros((nb, c), jnp.int32).at[rows, begin].add(jump, mode="drop")
    t = jnp.arange(c, dtype=jnp.int32)
    pos = t + jnp.cumsum(marks, 1)
    total = cum[:, -1]
    valid = t < total[:, None]
    pos = jnp.where(valid, pos, 0)
    return pos.reshape(lead + (c,)), valid.reshape(lead + (c,)), total.reshape(lead)


def hilbert_codes(c):
    """30-bit Hilbert index of 10-bit cell coordinates ``c (..., 3)`` (Skilling's transform)."""
    x = [c[..., i] for i in range(3)]
    q = 1 << (_ORDER_BITS - 1)
    while q > 1:
        p = q - 1
        for i in range(3):
            hit = (x[i] & q) != 0
            if i == 0:
                x[0] = jnp.where(hit, x[0] ^ p, x[0])
            else:
                t = (x[0] ^ x[i]) & p
                x0 = jnp.where(hit, x[0] ^ p, x[0] ^ t)
                x[i] = jnp.where(hit, x[i], x[i] ^ t)
                x[0] = x0
        q >>= 1
    x[1] = x[1] ^ x[0]
    x[2] = x[2] ^ x[1]
    t = jnp.zeros_like(x[0])
    q = 1 << (_ORDER_BITS - 1)
    while q > 1:
        t = jnp.where((x[2] & q) != 0, t ^ (q - 1), t)
        q >>= 1
    x = [v ^ t for v in x]
    return _spread(x[2]) | (_spread(x[1]) << 1) | (_spread(x[0]) << 2)


def _spread(v):
    v = v & 0x3FF
    v = (v | (v << 16)) & 0x030000FF
    v = (v | (v << 8)) & 0x0300F00F
    v = (v | (v << 4)) & 0x030C30C3
    return (v | (v << 2)) & 0x09249249


def spatial_order(queries, origin, inv_cell, shift):
    """Permutation sorting ``queries`` along a Hilbert curve over a half-cell ordering grid."""
    c = cell_coords(queries, origin, 2 * inv_cell)
    c = jnp.clip(c >> shift, 0, (1 << _ORDER_BITS) - 1)
    return sort_perm(hilbert_codes(c), 3 * _ORDER_BITS)
