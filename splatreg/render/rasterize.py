"""Binned front-to-back alpha compositing of projected Gaussians with bounded work.

Compositing rule (per pixel, Gaussians nearest first by the camera depth of their centre)::

    alpha_i = min(0.99, o_i exp(-d_i^T conic_i d_i / 2)),  set to 0 when below alpha_min
    T_i     = prod_{j < i} (1 - alpha_j),   w_i = alpha_i T_i
    rgb     = sum_i w_i c_i,   depth_acc = sum_i w_i z_i,   alpha = 1 - prod_i (1 - alpha_i)

Binning, all in static shapes (so it jits, vmaps and differentiates):

1. Each valid Gaussian covers the rectangle of ``tile x tile`` pixel tiles hit by its alpha box
   (:attr:`Projected.extents`; outside it its alpha is below ``alpha_min``, so tiling alone
   changes nothing). Gaussians are sorted by depth and their (Gaussian, tile) **overlaps** are
   enumerated in that order into a buffer of ``capacity`` slots, then stably sorted by tile:
   each tile gets its overlapping Gaussians as a contiguous, depth-ordered run.
2. Each tile's run is cut into **work items** of ``chunk`` Gaussians (optionally keeping only the
   first ``max_per_tile``). A ``lax.scan`` over the items composites one ``tile^2 x chunk``
   block per step, carrying the tile's transmittance from item to item; a ``lax.cond`` skips an
   item once every pixel of its tile has transmittance below ``t_min`` (what is skipped changes
   a pixel by less than ``t_min`` times its colour) and skips unused groups of items at once.

Bounds and what happens past them: total work is at most ``(capacity + n_tiles * chunk) *
tile^2`` alpha evaluations and memory ``O(capacity)`` feature rows, whatever the scene. If the
overlaps exceed ``capacity`` the **farthest** Gaussians' overlaps are dropped (reported as
``n_dropped``); :func:`splatreg.render.render` sizes the capacity exactly from a count when
called eagerly; callers that jit should size it with ``splatreg.render.count_overlaps``. With
``max_per_tile`` set, a tile keeps only its nearest ``max_per_tile`` Gaussians (reported by the
per-tile counts). Without either cut the result equals per-pixel compositing over all Gaussians
in depth order (checked against a brute-force renderer in ``tests/test_render.py``).

The skips work in forward and reverse mode alike. Under ``jax.vmap`` a ``cond`` with a batched
predicate runs both branches, so a vmapped render pays for the full capacity: to render several
cameras, pass a stacked ``(B, 4, 4)`` pose instead, which keeps the skips. The scan body is
rematerialised in the backward pass (residuals: one ``tile^2 x 5`` state per work item).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from splatreg.render.projection import Projected

__all__ = ["tile_grid", "bin_gaussians", "count_overlaps", "rasterize", "default_capacity",
           "capacity_bucket"]

_ALPHA_MAX = 0.99
_N_FEAT = 10  # means2d (2), conic (3), opacity (1), rgb (3), depth (1)
_GROUP = 16  # work items per outer scan step


def tile_grid(width: int, height: int, tile: int) -> tuple[int, int]:
    """``(n_tiles_x, n_tiles_y)`` covering a ``width x height`` image."""
    return -(-width // tile), -(-height // tile)


def default_capacity(n: int, width: int, height: int, tile: int) -> int:
    """Overlap capacity used when none is given and the inputs are traced: ``8 N + 32 n_tiles``.

    A guess: (Gaussian, 8-pixel tile) overlaps measured 1.4-2.6 N on ``splatreg.synthetic``
    objects at 64^2-256^2, but 2-15 N on the trained splats of ``shared/data`` at 64^2-128^2
    and up to 45 N at 256^2 close up. Size it with :func:`count_overlaps` for jitted loops.
    """
    n_tx, n_ty = tile_grid(width, height, tile)
    return 8 * n + 32 * n_tx * n_ty


def capacity_bucket(n_overlaps: int) -> int:
    """Smallest of ``1024, 1536, 2048, 3072, ...`` (``{1, 1.5} x 2^k``) that holds ``n_overlaps``,
    so capacities sized from counts reuse a few compiled programs."""
    c = 1024
    while c < n_overlaps:
        c = c * 3 // 2 if c & (c - 1) == 0 else c // 3 * 4
    return c


def count_overlaps(proj: Projected, width: int, height: int, tile: int):
    """(Gaussian, tile) overlaps of one camera's projection (what ``capacity`` must hold)."""
    n_tx, n_ty = tile_grid(width, height, tile)
    return jnp.sum(_tile_rects(proj, n_tx, n_ty, tile)[2])


def _tile_rects(proj: Projected, n_tx: int, n_ty: int, tile: int):
    """Inclusive tile rectangle ``lo, hi (N, 2)`` of every Gaussian and its tile count ``(N,)``."""
    lo = jnp.floor((proj.means2d - proj.extents) / tile)
    hi = jnp.floor((proj.means2d + proj.extents) / tile)
    top = jnp.asarray([n_tx - 1, n_ty - 1], lo.dtype)
    hit = proj.valid & jnp.all((hi >= 0) & (lo <= top) & (hi >= lo), -1)
    lo = jnp.clip(lo, 0, top).astype(jnp.int32)
    hi = jnp.clip(hi, 0, top).astype(jnp.int32)
    size = hi - lo + 1
    return lo, size, jnp.where(hit, size[:, 0] * size[:, 1], 0)


def bin_gaussians(proj: Projected, width: int, height: int, tile: int, capacity: int):
    """Depth-ordered per-tile runs of overlapping Gaussians, for one camera.

    Returns ``(gauss (capacity,), start (n_tiles,), count (n_tiles,), total ())``: tile ``t``'s
    Gaussians, nearest first, are ``gauss[start[t] : start[t] + count[t]]``; ``total`` is the
    number of (Gaussian, tile) overlaps before truncation to ``capacity`` (the farthest beyond
    it are dropped). Tiles are numbered row-major.
    """
    n_tx, n_ty = tile_grid(width, height, tile)
    n_tiles = n_tx * n_ty
    lo, size, n_cov = _tile_rects(proj, n_tx, n_ty, tile)
    key = jnp.where(n_cov > 0, jax.lax.stop_gradient(proj.depths), jnp.inf)
    order = jnp.argsort(key, stable=True)
    cov = n_cov[order]
    ends = jnp.cumsum(cov)
    slot = jnp.arange(capacity, dtype=ends.dtype)
    pos = jnp.minimum(jnp.searchsorted(ends, slot, side="right"), order.shape[0] - 1)
    g = order[pos]
    local = slot - (ends[pos] - cov[pos])
    wx = jnp.maximum(size[g, 0], 1)
    tid = (lo[g, 1] + local // wx) * n_tx + lo[g, 0] + local % wx
    tid = jnp.where(slot < ends[-1], tid, n_tiles).astype(jnp.int32)
    tid, g = jax.lax.sort((tid, g.astype(jnp.int32)), num_keys=1, is_stable=True)
    tiles = jnp.arange(n_tiles, dtype=jnp.int32)
    start = jnp.searchsorted(tid, tiles, side="left")
    count = jnp.searchsorted(tid, tiles, side="right") - start
    return g, start.astype(jnp.int32), count.astype(jnp.int32), ends[-1]


def _work_items(start, count, n_items: int, chunk: int):
    """Split every tile's run into ``chunk``-row items: ``(tile, first_row, n_rows, is_first,
    valid)`` per item ``(n_items,)`` and each tile's last item ``(n_tiles,)``."""
    n_blocks = -(-count // chunk)
    ends = jnp.cumsum(n_blocks)
    j = jnp.arange(n_items, dtype=ends.dtype)
    t = jnp.minimum(jnp.searchsorted(ends, j, side="right"), count.shape[0] - 1)
    b = j - (ends[t] - n_blocks[t])
    valid = j < ends[-1]
    rows = jnp.clip(count[t] - b * chunk, 0, chunk)
    return t, start[t] + b * chunk, jnp.where(valid, rows, 0), valid & (b == 0), valid, ends - 1


def _item_features(table, gauss, first_row, n_rows, chunk: int):
    """Gather ``(n_items, chunk, 10)`` features; rows past an item's end get opacity 0."""
    r = jnp.arange(chunk)
    rows = jnp.clip(first_row[:, None] + r, 0, gauss.shape[0] - 1)
    feats = table[gauss[rows]]
    return feats.at[..., 5].multiply((r < n_rows[:, None]).astype(table.dtype))


def _tile_pixels(tile_id, n_tx: int, tile: int, dtype):
    """Pixel-centre coordinates ``(P, 1)`` x and y of tile ``tile_id``."""
    r = jnp.arange(tile, dtype=dtype) + 0.5
    ox = (tile_id % n_tx * tile).astype(dtype)
    oy = (tile_id // n_tx * tile).astype(dtype)
    px = jnp.broadcast_to((ox + r)[None, :], (tile, tile)).reshape(-1, 1)  # columns
    py = jnp.broadcast_to((oy + r)[:, None], (tile, tile)).reshape(-1, 1)  # rows
    return px, py


def _chunk_alpha(ch, px, py, alpha_min):
    """Per-pixel alpha ``(P, C)`` of a chunk of features ``(C, 10)``."""
    mu, conic, opac = ch[:, 0:2], ch[:, 2:5], ch[:, 5]
    dx = px - mu[None, :, 0]
    dy = py - mu[None, :, 1]
    power = -0.5 * (conic[:, 0] * dx * dx + conic[:, 2] * dy * dy) - conic[:, 1] * dx * dy
    alpha = jnp.minimum(_ALPHA_MAX, opac * jnp.exp(jnp.minimum(power, 0.0)))
    return jnp.where(alpha >= alpha_min, alpha, 0.0)


def _composite_items(feats, tile_id, is_first, valid, n_tx: int, tile: int, alpha_min, t_min):
    """Scan the work items in order; returns the state ``(n_items, P, 5)`` after each item
    (columns: transmittance, rgb, depth_acc)."""
    p = tile * tile
    init = jnp.concatenate([jnp.ones((p, 1), feats.dtype), jnp.zeros((p, 4), feats.dtype)], -1)

    def compute(state, xs):
        ch, t = xs
        px, py = _tile_pixels(t, n_tx, tile, ch.dtype)
        alpha = _chunk_alpha(ch, px, py, alpha_min)
        log_t = jnp.log1p(-alpha)
        cum = jnp.cumsum(log_t, axis=1)
        w = alpha * (state[:, :1] * jnp.exp(cum - log_t))
        return state + jnp.concatenate(
            [state[:, :1] * jnp.expm1(cum[:, -1:]), w @ ch[:, 6:9], w @ ch[:, 9:10]], -1
        )

    @jax.checkpoint
    def item(state, xs):
        ch, t, first, ok = xs
        state = jnp.where(first, init, state)
        skip = ~ok | (jnp.max(state[:, 0]) < t_min)
        state = jax.lax.cond(skip, lambda s, _: s, compute, state, (ch, t))
        return state, state

    def group(state, xs):
        run = lambda s, x: jax.lax.scan(item, s, x)  # noqa: E731
        idle = lambda s, x: (s, jnp.zeros((x[1].shape[0], p, 5), s.dtype))  # noqa: E731
        return jax.lax.cond(xs[3][0], run, idle, state, xs)

    n_items = feats.shape[0]
    grouped = [x.reshape((n_items // _GROUP, _GROUP) + x.shape[1:])
               for x in (feats, tile_id, is_first, valid)]
    _, states = jax.lax.scan(group, init, tuple(grouped))
    return states.reshape((n_items, p, 5))


def rasterize(proj: Projected, colors, width: int, height: int, *, tile: int = 8,
              chunk: int = 128, capacity: int | None = None, max_per_tile: int | None = None,
              alpha_min=1.0 / 255.0, t_min=1e-4):
    """Render projected Gaussians of ``B`` cameras with per-Gaussian RGB.

    ``proj`` fields carry a leading camera axis (``means2d (B, N, 2)`` ...), ``colors (B, N, 3)``.
    Returns ``(rgb (B,H,W,3), depth_acc (B,H,W), alpha (B,H,W), info)`` where ``depth_acc =
    sum_i w_i z_i`` (not divided by alpha) and ``info`` holds ``tile_counts (B, n_ty, n_tx)``
    (overlapping Gaussians per tile, after the capacity cut) and ``n_overlaps``, ``n_dropped``,
    ``capacity`` ``(B,)`` (overlaps in total, beyond ``capacity``, and the capacity).
    """
    b, n = proj.depths.shape
    n_tx, n_ty = tile_grid(width, height, tile)
    n_tiles = n_tx * n_ty
    capacity = default_capacity(n, width, height, tile) if capacity is None else capacity
    n_items = -(-(-(-capacity // chunk) + n_tiles) // _GROUP) * _GROUP
    opac = jnp.where(proj.valid, proj.opacities, 0.0)
    table = jnp.concatenate(
        [proj.means2d, proj.conics, opac[..., None], colors, proj.depths[..., None]], -1
    )

    def per_camera(p, tab):
        gauss, start, count, total = bin_gaussians(p, width, height, tile, capacity)
        kept = count if max_per_tile is None else jnp.minimum(count, max_per_tile)
        t, row0, rows, first, ok, last = _work_items(start, kept, n_items, chunk)
        return _item_features(tab, gauss, row0, rows, chunk), t, first, ok, last, count, total

    feats, t, first, ok, last, count, total = jax.vmap(per_camera)(proj, table)
    flat = lambda x: x.reshape((b * n_items,) + x.shape[2:])  # noqa: E731
    states = _composite_items(flat(feats), flat(t), flat(first), flat(ok), n_tx, tile,
                              alpha_min, t_min)
    last = last + n_items * jnp.arange(b, dtype=last.dtype)[:, None]
    empty = jnp.concatenate([jnp.ones((1, 1), states.dtype), jnp.zeros((1, 4), states.dtype)], -1)
    kept = count if max_per_tile is None else jnp.minimum(count, max_per_tile)
    tiles = jnp.where((kept > 0)[..., None, None], states[last], empty)  # (B, n_tiles, P, 5)
    img = tiles.reshape(b, n_ty, n_tx, tile, tile, 5).transpose(0, 1, 3, 2, 4, 5)
    img = img.reshape(b, n_ty * tile, n_tx * tile, 5)[:, :height, :width]
    info = {"tile_counts": count.reshape(b, n_ty, n_tx), "n_overlaps": total,
            "n_dropped": jnp.maximum(total - capacity, 0),
            "capacity": jnp.full((b,), capacity, total.dtype)}
    return img[..., 1:4], img[..., 4], 1.0 - img[..., 0], info
