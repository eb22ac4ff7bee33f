"""Overlap-aware ICP refine and scoring for the feature registrars (batched JAX kernels).

Private helper of :mod:`splatreg.init.features`: a batch of ``H`` candidate poses
``x_t = s R x_s + t`` between two keypoint clouds (source ``P``, target ``Q``, with unit normals
and validity masks) is refined and scored in one compiled call. Nearest neighbours come from
:func:`splatreg.search.index.knn_query` over prebuilt indices of both clouds; the queries of all
candidates are flattened into one batch, so no per-candidate Python loop exists.

**Overlap-aware.** The two clouds may see different parts of an object, so a point is only
matched when its nearest neighbour lies within a cap ``tau`` (the rest of the cloud is simply
outside the overlap), and the residual is symmetric: source points into the target AND target
points into the (moved) source, so neither a cropped source nor a cropped target can slide the
pose off to hide its missing part. ``tau`` shrinks linearly over the iterations (a wide capture
radius first, the inlier scale last).

**Step** (damped Gauss-Newton on the capped point-to-plane residual ``r = n . (x - y)``, the
normal ``n`` taken at the target end of the forward terms and at the (rotated) source end of the
reverse terms): left perturbation ``x -> e^sigma Exp(omega) x + v`` with Jacobian rows
``[n, x cross n, n . x]`` (no ``sigma`` column for SE(3)), applied as ``s <- e^sigma s``,
``R <- Exp(omega) R``, ``t <- e^sigma Exp(omega) t + v``. A small point-to-point term (weight
``point_weight``) keeps the step defined where the surface is flat or cylindrical.

**Neighbour search.** :class:`NNTable` is a dense lookup grid over one cloud, aligned with the
keypoint voxels (one keypoint per cell) and grown by a margin: every cell lists the keypoints
of its 27 neighbouring cells, empty slots filled with the keypoint of the nearest occupied cell
(a Euclidean distance transform). A query costs one gather and 27 distances whatever its
distance to the surface, which is what hundreds of candidate poses need; it returns the exact
nearest keypoint whenever that one lies within one voxel of the query (it then sits in a
neighbouring cell), and a near-nearest one farther out, where only "beyond the cap" matters for
the refine (caps are 1.5 to 2 voxels at the end) and a rough pull suffices for the sweep. A
:class:`~splatreg.search.index.SpatialIndex` can stand in for it (exact everywhere, but slower
for queries far from the surface and a heavier compile).

**Score** (:func:`overlap_score`) of a pose at cap ``tau``: the truncated RMS
``sqrt(mean(c^2))``, ``c = min(|r|, tau)`` for matched points and ``c = tau`` for unmatched ones,
averaged over the two directions (each direction's mean weighs equally), plus the *fitness* (the
matched fraction of each cloud). A pose that overlaps more surface scores lower; near-symmetric
poses score alike, which is what the ambiguity test reads.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from splatreg.core.device import to_device
from splatreg.core import lie

__all__ = ["Cloud", "Poses", "NNTable", "build_table", "table_nearest", "overlap_icp",
           "overlap_score"]

_MAX_CELLS = 1 << 24  # int32 owner cells: at most 64 MB
_COARSE = 4  # fallback cells are this many keypoint cells wide


class NNTable(NamedTuple):
    """Dense lookup grid over one cloud (see the module docstring).

    ``owner (C,)`` int32: the keypoint in each cell of an ``n^3`` cube (``-1`` if empty; ``C``
    padded to a bucket); ``fallback (Cc,)`` int32: a keypoint of the nearest occupied cell of a
    ``_COARSE``-times coarser cube; ``lo (3,)`` the cube corner, ``inv_h`` 1 / cell edge, ``n``
    the cube side (traced: cubes of one bucket share a compiled program)."""

    owner: jax.Array
    fallback: jax.Array
    lo: jax.Array
    inv_h: jax.Array
    n: jax.Array


class Cloud(NamedTuple):
    """Keypoints ``(M, 3)``, unit normals ``(M, 3)``, validity ``(M,)`` and their neighbour
    search: an :class:`NNTable` or a :class:`splatreg.search.index.SpatialIndex`."""

    points: jax.Array
    normals: jax.Array
    mask: jax.Array
    index: object


def _cells_bucket(c: int) -> int:
    """Flattened-grid sizes rounded up to ``2^k`` or ``1.5 x 2^k`` (few distinct shapes)."""
    p = 1 << max(10, (c - 1).bit_length())
    return p * 3 // 4 if c <= p * 3 // 4 else p


def build_table(points: np.ndarray, voxel: float, margin: float, dtype=np.float32,
                radius: float | None = None) -> NNTable:
    """Host-side build of the :class:`NNTable` of ``points`` (the VALID keypoints, NumPy
    ``(M, 3)``, at most one per ``voxel`` cell of the origin-anchored grid, as
    :func:`splatreg.init.features.voxel_downsample` makes them); ``dtype`` is the queries'.

    The cube is centred on the centroid with side ``2 (radius + margin)`` plus a border,
    ``radius`` (default: the largest distance from the centroid) at least that, so its size does
    not depend on the cloud's orientation (a rotated copy reuses the compiled program; pass one
    ``radius`` for several clouds to share it). The fallback grid is the nearest occupied coarse
    cell by a Euclidean distance transform.
    """
    from scipy.ndimage import distance_transform_edt

    p = np.asarray(points, np.float64)
    c = p.mean(0)
    r_max = float(np.sqrt(np.max(np.sum((p - c) ** 2, -1))))
    half = max(r_max, 0.0 if radius is None else float(radius)) + float(margin)
    h = float(voxel)
    while True:  # coarsen the cells if a degenerate cloud would make the cube huge
        n = _COARSE * int(np.ceil((2.0 * half / h + 4.0) / _COARSE))
        if n ** 3 <= _MAX_CELLS:
            break
        h *= 2.0
    lo_ijk = np.floor(c / h).astype(np.int64) - n // 2
    ijk = np.floor(p / h).astype(np.int64) - lo_ijk
    owner = np.full((n, n, n), -1, np.int32)
    owner[tuple(ijk.T)] = np.arange(len(p), dtype=np.int32)  # one keypoint per cell at h=voxel
    nc = n // _COARSE
    coarse = np.full((nc, nc, nc), -1, np.int32)
    coarse[tuple((ijk // _COARSE).T)] = np.arange(len(p), dtype=np.int32)
    near = distance_transform_edt(coarse < 0, return_distances=False, return_indices=True)
    fallback = coarse[tuple(near)].reshape(-1)
    owner = owner.reshape(-1)
    owner = np.concatenate([owner, np.full(_cells_bucket(owner.size) - owner.size, -1, np.int32)])
    fallback = np.concatenate([fallback, np.zeros(_cells_bucket(fallback.size) - fallback.size,
                                                  np.int32)])
    return NNTable(to_device(owner), to_device(fallback), to_device(lo_ijk * h, dtype),
                   to_device(1.0 / h, dtype), to_device(n, jnp.int32))


_OFFSETS = np.array([(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)])


def table_nearest(points, tab: NNTable, x):
    """``(Q, 3)`` queries -> (index ``(Q,)``, distance ``(Q,)``): the nearest of the keypoints in
    the 27 cells around each query and the fallback keypoint of its coarse cell (queries
    outside the cube use the nearest cell inside it)."""
    n = tab.n
    ijk = jnp.clip(jnp.floor((x - tab.lo) * tab.inv_h).astype(jnp.int32), 1, n - 2)
    nb = ijk[:, None, :] + jnp.asarray(_OFFSETS, jnp.int32)[None]  # (Q, 27, 3)
    own = tab.owner[(nb[..., 0] * n + nb[..., 1]) * n + nb[..., 2]]
    cc = ijk // _COARSE
    nc = n // _COARSE
    fb = tab.fallback[(cc[:, 0] * nc + cc[:, 1]) * nc + cc[:, 2]]
    cand = jnp.concatenate([own, fb[:, None]], -1)  # (Q, 28)
    d2 = jnp.sum((points[jnp.maximum(cand, 0)] - x[:, None, :]) ** 2, -1)
    d2 = jnp.where(cand >= 0, d2, jnp.inf)
    j = jnp.argmin(d2, -1)
    return jnp.take_along_axis(cand, j[:, None], -1)[:, 0], jnp.sqrt(
        jnp.take_along_axis(d2, j[:, None], -1)[:, 0])


class Poses(NamedTuple):
    """A batch of similarity poses: ``R (H, 3, 3)``, ``t (H, 3)``, ``s (H,)``."""

    R: jax.Array
    t: jax.Array
    s: jax.Array


def _nearest(cloud: Cloud, x):
    """``(H, S, 3)`` queries -> nearest ``(index (H, S), distance (H, S))`` in ``cloud``."""
    h, s = x.shape[:2]
    if isinstance(cloud.index, NNTable):
        idx, dist = table_nearest(cloud.points, cloud.index, x.reshape(-1, 3))
    else:
        from splatreg.search.index import knn_query

        idx, dist = knn_query(cloud.index, x.reshape(-1, 3), 1)
        idx, dist = idx[:, 0], dist[:, 0]
    return idx.reshape(h, s), dist.reshape(h, s)


def _move(poses: Poses, x):
    """``s R x + t`` of ``(M, 3)`` or ``(H, M, 3)`` points under every pose."""
    xb = jnp.broadcast_to(x, (poses.R.shape[0],) + x.shape[-2:])
    xr = jnp.einsum("hij,hmj->hmi", poses.R, xb)
    return poses.s[:, None, None] * xr + poses.t[:, None, :]


def _terms(poses: Poses, src: Cloud, tgt: Cloud, rows, tau):
    """Forward and reverse matched terms of the query rows ``rows = (source rows, target
    rows)``: moved source ``x``, target ``y``, normal ``n``, matched flag ``m``, and the
    per-row direction weight ``wd`` (each direction's valid queries weigh 1/2 in total), each
    ``(H, S_s + S_t, ...)``."""
    sr, tr = rows
    ps, qt = src.points[sr], tgt.points[tr]
    pm, qm = src.mask[sr], tgt.mask[tr]
    xf = _move(poses, ps)
    jf, df = _nearest(tgt, xf)
    qs = jnp.einsum("hji,hmj->hmi", poses.R, qt[None] - poses.t[:, None, :])
    jr, dr = _nearest(src, qs / poses.s[:, None, None])
    xr = _move(poses, src.points[jr])
    nr = jnp.einsum("hij,hmj->hmi", poses.R, src.normals[jr])
    dr = dr * poses.s[:, None]
    mf = pm[None, :] & tgt.mask[jf] & (df < tau)
    mr = qm[None, :] & src.mask[jr] & (dr < tau)
    cat = lambda a, b: jnp.concatenate([a, b], axis=1)  # noqa: E731
    dt = ps.dtype
    wd = 0.5 * jnp.concatenate([pm / jnp.maximum(jnp.sum(pm), 1), qm / jnp.maximum(jnp.sum(qm), 1)])
    return (cat(xf, xr), cat(tgt.points[jf], jnp.broadcast_to(qt, xr.shape)),
            cat(tgt.normals[jf], nr), cat(mf, mr), wd.astype(dt))


def _step(poses: Poses, src: Cloud, tgt: Cloud, rows, tau, point_weight, with_scale: bool):
    """One damped Gauss-Newton step of every pose (module docstring)."""
    x, y, n, m, wd = _terms(poses, src, tgt, rows, tau)
    w = m * wd[None, :]
    dof = 7 if with_scale else 6
    Jp = jnp.concatenate([n, jnp.cross(x, n), jnp.sum(n * x, -1, keepdims=True)], -1)[..., :dof]
    rp = jnp.sum(n * (x - y), -1)
    H = jnp.einsum("hm,hma,hmb->hab", w, Jp, Jp)
    g = jnp.einsum("hm,hma,hm->ha", w, Jp, rp)
    # point-to-point rows: d(x)/d(v, omega, sigma) = [I, -[x]_x, x]
    eye = jnp.eye(3, dtype=x.dtype)
    Jq = jnp.concatenate([jnp.broadcast_to(eye, x.shape[:2] + (3, 3)), -lie.hat(x),
                          x[..., None]], -1)[..., :dof]
    wq = point_weight * w
    H = H + jnp.einsum("hm,hmka,hmkb->hab", wq, Jq, Jq)
    g = g + jnp.einsum("hm,hmka,hmk->ha", wq, Jq, x - y)
    damp = 1e-9 + 1e-4 * jnp.trace(H, axis1=-2, axis2=-1) / dof
    d = -jnp.linalg.solve(H + damp[:, None, None] * jnp.eye(dof, dtype=x.dtype),
                          g[..., None])[..., 0]
    dR = lie.so3_exp(d[:, 3:6])
    ds = jnp.exp(d[:, 6]) if with_scale else jnp.ones_like(poses.s)
    ok = jnp.sum(m, -1) >= dof
    R = jnp.where(ok[:, None, None], dR @ poses.R, poses.R)
    t = jnp.where(ok[:, None], ds[:, None] * jnp.einsum("hij,hj->hi", dR, poses.t) + d[:, :3],
                  poses.t)
    return Poses(R, t, jnp.where(ok, ds * poses.s, poses.s))


@partial(jax.jit, static_argnames=("iters", "with_scale"))
def overlap_icp(poses: Poses, src: Cloud, tgt: Cloud, rows, tau_start, tau_end,
                point_weight=0.05, *, iters: int, with_scale: bool = False):
    """``iters`` overlap-aware ICP steps of every pose in the batch, the cap ``tau`` going
    linearly from ``tau_start`` to ``tau_end``. ``rows = (source rows, target rows)`` are the
    query points (int arrays into each cloud; all rows, or a subsample for a cheap sweep).
    Returns the refined :class:`Poses`."""

    def body(i, p):
        frac = i / jnp.maximum(iters - 1, 1)
        tau = tau_start + (tau_end - tau_start) * frac
        return _step(p, src, tgt, rows, tau, point_weight, with_scale)

    return lax.fori_loop(0, iters, body, poses)


@jax.jit
def overlap_score(poses: Poses, src: Cloud, tgt: Cloud, rows, tau):
    """``(score (H,), fitness_source (H,), fitness_target (H,))`` of every pose at cap ``tau``
    over the query ``rows``: the direction-balanced truncated point-to-plane RMS (module
    docstring) and the matched fraction of each cloud's valid query rows."""
    x, y, n, m, wd = _terms(poses, src, tgt, rows, tau)
    c = jnp.where(m, jnp.minimum(jnp.abs(jnp.sum(n * (x - y), -1)), tau), tau)
    score = jnp.sqrt(jnp.sum(wd[None, :] * c * c, -1))
    ss = rows[0].shape[0]
    fit_s = jnp.sum(m[:, :ss], -1) / jnp.maximum(jnp.sum(src.mask[rows[0]]), 1)
    fit_t = jnp.sum(m[:, ss:], -1) / jnp.maximum(jnp.sum(tgt.mask[rows[1]]), 1)
    return score, fit_s.astype(x.dtype), fit_t.astype(x.dtype)
