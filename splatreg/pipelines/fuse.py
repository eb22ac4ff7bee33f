"""Fusion dedupe: collapse the double-density overlap left by concatenating registered splats.

* :func:`voxel_dedupe` keeps one Gaussian per occupied voxel of a grid anchored at the splat's
  bounding-box minimum.
* :func:`knn_dedupe` is the translation-invariant radius pass: greedy highest-priority-first
  suppression (a Gaussian survives unless a higher-priority *survivor* lies within ``radius``),
  the non-maximum-suppression rule. Its neighbour search is either the exact O(N^2) chunked
  scan (default) or the voxel-hash :class:`splatreg.search.index.SpatialIndex`; the neighbour
  relation ``|p_i - p_j| <= radius`` is evaluated by the same expression on both paths, so the
  survivor sets are identical.

**Priority** (both passes): higher stored opacity first. ``sigmoid`` is monotonic, so raw
logits (as :func:`splatreg.io.load_ply` keeps them) and activated opacities rank identically;
ties go to the lower index. Survivors are returned in their original order through
:meth:`Gaussians.subset`, so every field, colours, extras, ``log_scales``, device and dtype are
preserved. These are shell functions (the output size depends on the data): the distance scans
run as compiled JAX blocks, the suppression bookkeeping in NumPy.

**Automatic sizes** come from the anchor SPACING, the median nearest-neighbour distance, of a
duplicate-free splat: ``auto_voxel_size = _VOXEL_SPACING_MULT x spacing`` and
``auto_knn_radius = _KNN_RADIUS_MULT x spacing`` (0.5: half a lattice step never reaches a
genuine neighbour). The voxel multiplier 1.5 is a measured compromise between collapsing a
doubled region and thinning a single one: on two independent 20k samplings of the synthetic
``asymmetric`` object the concatenation keeps 1.32 n while one sampling alone keeps 0.80 n; on
the trained donut splat plus a copy jittered by 0.3 spacing, 0.95 n and 0.71 n (a multiplier of
1.0 gives 1.65 n / 0.91 n and 1.25 n / 0.83 n); :func:`knn_dedupe` removes what a grid leaves.
Degenerate inputs (zero spacing, a single Gaussian) fall back to the median linear scale, then to
``1e-3`` of the bounding-box diagonal, then to 1.0.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from splatreg.core.types import Gaussians, validate_gaussians
from splatreg.search.host import pairwise_sq_dists
from splatreg.core.validation import check_option
from splatreg.core.torch_compat import torch_compat

__all__ = ["voxel_dedupe", "knn_dedupe", "auto_voxel_size", "auto_knn_radius"]

_VOXEL_SPACING_MULT = 1.5
_KNN_RADIUS_MULT = 0.5
_BBOX_FRACTION = 1e-3
_SCAN_ELEMS = 1 << 24  # (rows x N) distance entries per brute-force block
_INDEX_SLACK = 1e-6  # relative radius inflation for the index candidate search


# --------------------------------------------------------------------------- sizes


def _spacing(g: Gaussians) -> float:
    """Median nearest-neighbour distance of the means (0.0 for fewer than two Gaussians)."""
    if len(g) < 2:
        return 0.0
    from scipy.spatial import cKDTree

    p = np.asarray(g.means, np.float64)
    d, _ = cKDTree(p).query(p, k=2)
    return float(np.median(d[:, 1]))


def _auto_size(g: Gaussians, mult: float) -> float:
    spacing = _spacing(g)
    if np.isfinite(spacing) and spacing > 0:
        return mult * spacing
    if len(g):
        scale = float(np.median(np.asarray(g.linear_scales, np.float64)))
        if np.isfinite(scale) and scale > 0:
            return mult * scale
        p = np.asarray(g.means, np.float64)
        diag = float(np.linalg.norm(p.max(0) - p.min(0)))
        if diag > 0:
            return mult * _BBOX_FRACTION * diag
    return 1.0


@torch_compat
def auto_voxel_size(g) -> float:
    """Dedupe voxel edge: ``_VOXEL_SPACING_MULT`` x the median nearest-neighbour spacing.

    Call it on a single, duplicate-free splat (e.g. the merge reference): on an already
    concatenated splat the overlap duplicates themselves read as the spacing and the pass
    under-dedupes. Falls back to the median linear scale, then a bounding-box fraction.
    """
    return _auto_size(validate_gaussians(g, "g", require_nonempty=False), _VOXEL_SPACING_MULT)


@torch_compat
def auto_knn_radius(g) -> float:
    """KNN-dedupe radius: ``_KNN_RADIUS_MULT`` (0.5) x the median nearest-neighbour spacing.

    Same spacing basis, caveat and fallbacks as :func:`auto_voxel_size`; half a lattice step
    suppresses a duplicate anywhere within half a step of a kept anchor (including the pairs a
    voxel grid splits across a cell boundary) without reaching a genuine neighbour.
    """
    return _auto_size(validate_gaussians(g, "g", require_nonempty=False), _KNN_RADIUS_MULT)


def _positive(x, name: str) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name}: expected a positive number, got {x!r}") from e
    if not np.isfinite(v) or v <= 0:
        raise ValueError(f"{name}: expected a finite value > 0, got {x!r}")
    return v


def _priority(g: Gaussians) -> np.ndarray:
    """Indices sorted by priority: opacity descending, then index ascending."""
    op = np.asarray(g.opacities).reshape(-1)
    return np.lexsort((np.arange(op.shape[0]), -op))


# --------------------------------------------------------------------------- voxel pass


@torch_compat
def voxel_dedupe(g, voxel=None):
    """Collapse near-coincident Gaussians to one per voxel, keeping the highest-opacity one.

    Args:
      g: the (typically concatenated) splat to dedupe.
      voxel: grid edge in the splat's units; ``None`` derives it via :func:`auto_voxel_size`.
        The grid is anchored at the bounding-box minimum of the means.

    Returns:
      Gaussians: the survivors (at most one per occupied voxel, ties to the lower index) in their
      original order, with fields, colours, extras, ``log_scales``, device and dtype preserved.
      An empty or single-Gaussian input is returned unchanged.

    Raises:
      ValueError: malformed splat, or ``voxel`` not a finite number > 0 (or so small that the
      grid would not fit 64-bit cell indices).
    """
    g = validate_gaussians(g, "g", require_nonempty=False)
    if len(g) <= 1:
        return g
    voxel = auto_voxel_size(g) if voxel is None else _positive(voxel, "voxel")
    p = np.asarray(g.means, np.float64)
    cells = np.floor((p - p.min(0)) / voxel)
    if not np.all(cells < 2.0**62):
        raise ValueError(f"voxel: {voxel!r} is too small for the splat's extent (grid overflow)")
    cells = cells.astype(np.int64)
    ext = cells.max(0) + 1
    if float(ext[0]) * float(ext[1]) * float(ext[2]) < 2.0**62:
        key = cells[:, 0] + ext[0] * (cells[:, 1] + ext[1] * cells[:, 2])
    else:
        key = np.unique(cells, axis=0, return_inverse=True)[1].reshape(-1)
    op = np.asarray(g.opacities).reshape(-1)
    order = np.lexsort((np.arange(len(p)), -op, key))
    ks = key[order]
    first = np.ones(len(p), bool)
    first[1:] = ks[1:] != ks[:-1]
    return g.subset(np.sort(order[first]))


# --------------------------------------------------------------------------- radius pass


@torch_compat
def knn_dedupe(g, radius=None, *, use_index=False):
    """Cross-splat radius dedupe: keep the highest-opacity survivor within every radius ball.

    Greedy suppression in priority order (opacity descending, ties to the lower index): a
    Gaussian survives unless a higher-priority survivor lies within ``radius`` (``<=``).

    Args:
      g: the (typically concatenated) splat to dedupe.
      radius: suppression radius in the splat's units; ``None`` derives it via
        :func:`auto_knn_radius` (half the median anchor spacing of ``g``).
      use_index: route the neighbour search through the voxel-hash
        :class:`splatreg.search.index.SpatialIndex` (near-O(N)) instead of the default exact
        O(N^2) chunked scan. The survivor set is identical either way.

    Returns:
      Gaussians: the survivors in their original order (no survivor within ``radius`` of a
      higher-priority one); fields, colours, extras, ``log_scales``, device and dtype preserved.
      An empty or single-Gaussian input is returned unchanged.

    Raises:
      ValueError: malformed splat or ``radius`` not a finite number > 0.
    """
    check_option(use_index, "use_index", (True, False))
    g = validate_gaussians(g, "g", require_nonempty=False)
    if len(g) <= 1:
        return g
    radius = auto_knn_radius(g) if radius is None else _positive(radius, "radius")
    pts = jnp.asarray(g.means)
    if use_index:
        rows, cols = _pairs_indexed(pts, radius)
    else:
        rows, cols = _pairs_brute(pts, radius)
    keep = _greedy_suppress(len(g), rows, cols, _priority(g))
    return g.subset(np.flatnonzero(keep))


def _greedy_suppress(n: int, rows: np.ndarray, cols: np.ndarray, order: np.ndarray) -> np.ndarray:
    """Keep mask of greedy NMS over the symmetric neighbour pairs ``(rows, cols)``."""
    keep = np.ones(n, bool)
    if rows.size == 0:
        return keep
    srt = np.argsort(rows, kind="stable")
    nbrs = cols[srt]
    indptr = np.searchsorted(rows[srt], np.arange(n + 1))
    has_nbr = indptr[1:] > indptr[:-1]
    suppressed = np.zeros(n, bool)
    for v in order[has_nbr[order]].tolist():
        if suppressed[v]:
            keep[v] = False
        else:
            suppressed[nbrs[indptr[v]:indptr[v + 1]]] = True
    return keep


@partial(jax.jit, static_argnames="cap")
def _pair_block(q, qi, pts, n, r2, cap):
    """Within-radius (query, anchor) pairs of one block, padded to ``cap`` with -1.

    Rows with ``qi < 0`` and anchors at positions ``>= n`` are padding and never pair.
    """
    cols_all = jnp.arange(pts.shape[0])[None, :]
    within = pairwise_sq_dists(q, pts) <= r2
    within &= (qi[:, None] >= 0) & (qi[:, None] != cols_all) & (cols_all < n)
    rows, cols = jnp.nonzero(within, size=cap, fill_value=-1)
    return jnp.sum(within), jnp.where(rows >= 0, qi[jnp.maximum(rows, 0)], -1), cols


def _pairs_brute(pts, radius: float):
    """All ordered pairs ``i != j`` with ``|p_i - p_j| <= radius`` by an exact chunked scan.

    The points are padded to a power-of-two bucket so nearby sizes share one compiled block.
    """
    n = int(pts.shape[0])
    n_pad = 1 << max(3, (n - 1).bit_length())
    padded = jnp.concatenate([pts, jnp.broadcast_to(pts[:1], (n_pad - n, 3))], axis=0)
    rows_per = max(1, min(n_pad, _SCAN_ELEMS // n_pad))
    r2 = jnp.asarray(radius, pts.dtype) ** 2
    cap = 8 * rows_per
    out_r, out_c = [], []
    for start in range(0, n, rows_per):
        qi = np.arange(start, start + rows_per)
        qi = jnp.asarray(np.where(qi < n, qi, -1))
        q = padded[jnp.clip(qi, 0, n - 1)]
        total, r, c = _pair_block(q, qi, padded, n, r2, cap)
        if int(total) > cap:
            cap = 1 << (int(total) - 1).bit_length()
            total, r, c = _pair_block(q, qi, padded, n, r2, cap)
        r, c = np.asarray(r), np.asarray(c)
        out_r.append(r[r >= 0])
        out_c.append(c[r >= 0])
    return np.concatenate(out_r).astype(np.int64), np.concatenate(out_c).astype(np.int64)


def _pairs_indexed(pts, radius: float):
    """Same pair set as :func:`_pairs_brute`, candidates from the voxel-hash spatial index."""
    from splatreg.search.index import build_index

    index = build_index(pts)
    qi, ai = index.radius(pts, radius * (1 + _INDEX_SLACK))
    qi, ai = np.asarray(qi, np.int64), np.asarray(ai, np.int64)
    sel = qi != ai
    qi, ai = qi[sel], ai[sel]
    if qi.size == 0:
        return qi, ai
    p = np.asarray(pts)
    r2 = np.asarray(radius, p.dtype) ** 2
    ok = np.sum((p[qi] - p[ai]) ** 2, axis=-1) <= r2
    return qi[ok], ai[ok]
