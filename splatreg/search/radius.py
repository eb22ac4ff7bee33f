"""The radius and region queries of :class:`~splatreg.search.index.SpatialIndex`: the cell
ranges a ball or a box covers, their expansion into (query, anchor) pairs, and the brute-force
check they are tested against."""

from __future__ import annotations

import math
from functools import partial
import jax
import jax.numpy as jnp
import numpy as np
from splatreg.search import grid as _grid

def _check_radius(r) -> float:
    try:
        v = float(np.asarray(r).reshape(()))
    except (TypeError, ValueError) as e:
        raise ValueError(f"r: expected a finite radius >= 0, got {r!r}") from e
    if not (math.isfinite(v) and v >= 0):
        raise ValueError(f"r: expected a finite radius >= 0, got {v!r}")
    return v


def _check_bound(x, name: str) -> np.ndarray:
    try:
        v = np.asarray(x, np.float64).reshape(-1)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name}: expected 3 finite coordinates, got {x!r}") from e
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name}: expected 3 finite coordinates, got {x!r}")
    return v


def _slack(q: np.ndarray, origin: np.ndarray, cell: float, eps: float) -> float:
    """Rounding allowance so a box built in floating point covers the exact ball."""
    return float(8 * eps * (np.abs(origin).max() + np.abs(q - origin).max() + cell))


def _pow2(n: int) -> int:
    """Static pair-buffer size for ``n`` pairs: a power of two >= max(n, 1024)."""
    return 1 << max(10, math.ceil(math.log2(max(n, 1))))


@partial(jax.jit, static_argnames=("w", "n_sb"))
def _radius_ranges(g, q, r, w: int, n_sb: int):
    dt = q.dtype
    origin, inv = g["origin"].astype(dt), 1 / g["cell"].astype(dt)
    a = _grid.cell_coords(q - r, origin, inv)
    b = _grid.cell_coords(q + r, origin, inv)
    seg_s, seg_l, _ = _grid.box_ranges(g["start"], a, b, w, n_sb)
    return seg_s.reshape(q.shape[0], -1), seg_l.reshape(q.shape[0], -1)


@partial(jax.jit, static_argnames=("n_sb",))
def _box_ranges(start, a, b, n_sb: int):
    seg_s, seg_l, _ = _grid.box_ranges(start, a, b, _grid.SB, n_sb)
    return seg_s.reshape(a.shape[0], -1), seg_l.reshape(a.shape[0], -1)


def _expand_pairs(seg_s, seg_l, p_pad: int):
    """Flat (row, sorted position, valid) of the first ``p_pad`` pairs of all ranges."""
    ns = seg_s.shape[1]
    fs, fl = seg_s.reshape(-1), seg_l.reshape(-1)
    cum = jnp.cumsum(fl)
    t = jnp.arange(p_pad, dtype=jnp.int32)
    gi = jnp.minimum(jnp.searchsorted(cum, t, side="right"), fl.shape[0] - 1).astype(jnp.int32)
    valid = t < cum[-1]
    pos = jnp.where(valid, fs[gi] + t - (cum[gi] - fl[gi]), 0)
    return gi // ns, pos, valid


@partial(jax.jit, static_argnames=("p_pad",))
def _radius_expand(g, q, seg_s, seg_l, r, p_pad: int):
    qi, pos, valid = _expand_pairs(seg_s, seg_l, p_pad)
    dt = q.dtype
    qq = q[qi]
    d2 = ((g["sx"][pos].astype(dt) - qq[:, 0]) ** 2 + (g["sy"][pos].astype(dt) - qq[:, 1]) ** 2
          + (g["sz"][pos].astype(dt) - qq[:, 2]) ** 2)
    return qi, pos, valid & (jnp.sqrt(d2) <= r)


@partial(jax.jit, static_argnames=("p_pad",))
def _region_expand(g, points, seg_s, seg_l, lo, hi, p_pad: int):
    _, pos, valid = _expand_pairs(seg_s, seg_l, p_pad)
    rows = g["perm"][pos]
    return rows, valid & jnp.all((points[rows] >= lo) & (points[rows] <= hi), -1)


@jax.jit
def _in_box(points, mask, lo, hi):
    return mask & jnp.all((points >= lo) & (points <= hi), -1)


@jax.jit
def _within(q, points, mask, r):
    dt = jnp.result_type(q.dtype, points.dtype)
    d2 = ((q[:, None, 0].astype(dt) - points[None, :, 0]) ** 2
          + (q[:, None, 1].astype(dt) - points[None, :, 1]) ** 2
          + (q[:, None, 2].astype(dt) - points[None, :, 2]) ** 2)
    return (jnp.sqrt(d2) <= r) & mask[None, :]


def _radius_brute(points, mask, q, r: float):
    """Chunked exact scan for radii wider than the grid serves (> ~3 cells)."""
    rows = max(1, (1 << 22) // max(1, points.shape[0]))
    rows = 1 << (rows.bit_length() - 1)  # one compiled chunk shape (plus the tail)
    dt = jnp.result_type(q.dtype, points.dtype)
    out_q, out_a = [], []
    for i in range(0, q.shape[0], rows):
        hit = np.asarray(_within(q[i:i + rows], points, mask, jnp.asarray(r, dt)))
        qi, ai = np.nonzero(hit)
        out_q.append(qi + i)
        out_a.append(ai)
    return np.concatenate(out_q), np.concatenate(out_a)


def _cat_pairs(parts):
    qi = np.concatenate([p[0] for p in parts]) if parts else np.zeros((0,), np.int64)
    ai = np.concatenate([p[1] for p in parts]) if parts else np.zeros((0,), np.int64)
    order = np.lexsort((ai, qi))
    return jnp.asarray(qi[order], jnp.int32), jnp.asarray(ai[order], jnp.int32)
