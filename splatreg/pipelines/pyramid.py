"""Thinned levels for large pairs: solve on a few ten thousand Gaussians of each cloud, then on
4x more per level, then on every row, each stage from the last one's pose.

The full-size solve's own coarse stage thins only the source: its correspondence search still
runs over the whole target, whose k-NN hops shrink with the target's spacing, so on a dense
capture each coarse step can follow only a short motion and the stage stops far from the
optimum, leaving the expensive full-size iterations to crawl the rest. A first level that thins
both clouds to :data:`LEVEL_ROWS` rows (uniformly, without replacement, with fixed seeds) has
the spacing of a small pair whatever the capture's size, so it converges in the iterations a
small pair needs. Each further level holds :data:`GROWTH` times the rows of the one before and
starts at its pose (a warm start, no coarse stage), and so does the full solve: each level
moves the pose only by the difference between two samplings, a handful of iterations. The
levels' sizes are fixed rungs of the size-class ladder, so their programs are shared by every
capture.

Used by :func:`splatreg.register` from a cold start with the builtin backend, when one cloud
holds at least :data:`FROM_ROWS` Gaussians and every term is a correspondence-search term
(:class:`~splatreg.residuals.base.SearchResidual`: ICP, SDF). A level whose pose is not finite
or is worse than its start is not used: the next level (and the full solve) then starts from
the last used level's pose, and runs cold (with its coarse stage) when no level was used.
"""

from __future__ import annotations

import time

import numpy as np

from splatreg.core.conditioning import Conditioned
from splatreg.core.types import Gaussians
from splatreg.residuals.base import SearchResidual

__all__ = ["LEVEL_ROWS", "FROM_ROWS", "levels", "seed_pose"]

LEVEL_ROWS = 24576  # rows per cloud at the first level (a rung of the size-class ladder)
FROM_ROWS = 2 * LEVEL_ROWS  # a level is used when a cloud holds at least twice its rows
GROWTH = 4  # each further level holds this many times the previous level's rows


def levels(cp: Conditioned, residuals, rows: int = LEVEL_ROWS) -> list:
    """The thinned levels of ``cp``, coarsest first: each cloud thinned to at most ``rows *
    GROWTH**j`` rows, for every ``j`` at which a cloud holds at least twice that; empty when
    the pair is small, a cloud is not a :class:`Gaussians`, or a term is not a search term."""
    if not (isinstance(cp.target, Gaussians) and isinstance(cp.source, Gaussians)):
        return []
    if not all(isinstance(r, SearchResidual) for r in residuals):
        return []
    n, out = max(len(cp.target), len(cp.source)), []
    while n >= 2 * rows:
        out.append(cp._replace(target=_thin(cp.target, rows, 0), source=_thin(cp.source, rows, 1)))
        rows *= GROWTH
    return out


def _thin(g: Gaussians, rows: int, seed: int) -> Gaussians:
    n = len(g)
    if n <= rows:
        return g
    keep = np.random.default_rng(seed).choice(n, rows, replace=False)
    return g.subset(np.sort(keep))


def seed_pose(solve_level, pyramid: list, Tn0):
    """Run ``solve_level(level, T, warm) -> (pose, info)`` on each level of ``pyramid`` in turn,
    each from the last used level's pose (a warm start after a used level, else cold). A level
    whose pose is not finite or is worse than its start is not used. Returns ``(pose, used,
    records)``: the last used level's pose (``Tn0`` if none), whether one was used, and one
    record per level for ``info["pyramid"]`` (row counts, iterations, used, seconds)."""
    T, used_any, records = Tn0, False, []
    for level in pyramid:
        t0 = time.perf_counter()
        T1, info = solve_level(level, T, used_any)
        used = bool(np.all(np.isfinite(T1))) and not info.get("worse_than_start", False)
        records.append({"rows": (len(level.target), len(level.source)),
                        "n_iters": info.get("n_iters"), "coarse_iters": info.get("coarse_iters"),
                        "converged": info.get("converged"), "used": used,
                        "seconds": time.perf_counter() - t0})
        if used:
            T, used_any = T1, True
    return T, used_any, records
