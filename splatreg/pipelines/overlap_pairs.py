"""The ``pairs="overlap"`` edge set of :func:`splatreg.bundle_register`: every pair of splats
whose surfaces overlap at the estimated poses, not only the chain and its closure.

At absolute poses ``P`` (the caller's initial poses, or the chain of the ``"auto"`` edges), the
overlap of a pair ``(i, j)`` is the fraction of a fixed subsample of splat ``j``'s means, moved
by ``P_i^-1 P_j``, whose nearest mean of splat ``i`` lies within a loose distance (a fraction of
splat ``i``'s bounding-box diagonal: the poses are only estimates). Pairs at or above
``min_overlap`` (either direction) become candidate edges; each candidate is then registered and
weighted in the joint solve by the overlap its registration found, as Open3D's multiway
registration keeps uncertain loop closures with their own information.
"""

from __future__ import annotations

import numpy as np

__all__ = ["estimate_overlaps", "overlap_edges", "edge_confidence"]

_SAMPLE = 2048  # source means tested per pair
_TREE_POINTS = 65536  # target means in each k-d tree (a strided subsample beyond)
_NEAR = 0.02  # the loose distance, as a fraction of the target's bounding-box diagonal
MIN_OVERLAP = 0.3  # candidate pairs: at least this estimated overlap (either direction)
_UNCONVERGED = 0.1  # weight factor of an edge whose registration did not converge


def _means(g, limit: int) -> np.ndarray:
    p = np.asarray(g.means, np.float64)
    return p[:: max(1, -(-len(p) // limit))]


def estimate_overlaps(splats, poses, pairs) -> np.ndarray:
    """``(len(pairs),)`` estimated overlap of each ``(i, j)`` at absolute poses ``poses``:
    the fraction of splat ``j``'s sampled means within the loose distance of splat ``i``."""
    from scipy.spatial import cKDTree

    trees, near = {}, {}
    out = np.zeros(len(pairs))
    for k, (i, j) in enumerate(pairs):
        if i not in trees:
            ti = _means(splats[i], _TREE_POINTS)
            trees[i] = cKDTree(ti)
            near[i] = _NEAR * float(np.linalg.norm(ti.max(0) - ti.min(0)))
        T = np.linalg.inv(poses[i]) @ poses[j]
        q = _means(splats[j], _SAMPLE) @ T[:3, :3].T + T[:3, 3]
        d, _ = trees[i].query(q, distance_upper_bound=near[i])
        out[k] = float(np.mean(np.isfinite(d)))
    return out


def overlap_edges(splats, poses, have, min_overlap: float = MIN_OVERLAP) -> list:
    """Pairs ``(i, j)``, ``i < j``, not in ``have`` (edges in either direction) whose estimated
    overlap at ``poses`` is at least ``min_overlap`` in either direction."""
    seen = {tuple(sorted(e)) for e in have}
    cand = [(i, j) for i in range(len(splats)) for j in range(i + 1, len(splats))
            if (i, j) not in seen]
    if not cand:
        return []
    fwd = estimate_overlaps(splats, poses, cand)
    back = estimate_overlaps(splats, poses, [(j, i) for i, j in cand])
    return [e for e, a, b in zip(cand, fwd, back) if max(a, b) >= min_overlap]


def edge_confidence(info: dict) -> tuple[float, float]:
    """``(overlap, weight)`` of a registered edge from its ``info``: the overlap its solve
    estimated (``overlap_estimate``, else ``overlap``, else 1), and that overlap as the edge's
    weight, cut to a tenth when the registration did not converge."""
    ov = info.get("overlap_estimate")
    ov = info.get("overlap") if ov is None else ov
    ov = 1.0 if ov is None or not np.isfinite(ov) else float(ov)
    return ov, ov * (1.0 if info.get("converged", True) else _UNCONVERGED)
