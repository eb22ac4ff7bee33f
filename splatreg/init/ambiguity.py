"""Distinct candidate poses and the one ambiguity decision of every pose search.

:func:`distinct_best` (a jit / vmap-able kernel) picks the best candidates that are pairwise
apart in rotation (and translation): the seeds that the global sweep and the feature
registrars refine. A search that scores candidate poses (lower is better) is ambiguous when the
best candidate *distinct* from the winner (farther than a rotation gap, or a translation gap)
scores within ``ratio`` of it: the data do not tell the two apart. The global sweep, the
feature registrars' refinement and ``estimate_object_pose`` all decide this way:

* :func:`runner_up` picks that distinct candidate (host side);
* :func:`decide` turns the two scores into ``(ambiguous, confidence)``, ``confidence`` being the
  margin ``1 - best / runner`` clipped to ``[0, 1]`` (``1`` without a runner-up, ``0`` when the
  runner-up scores zero too).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
from jax import lax

__all__ = ["distinct_best", "rotation_angle_cos", "rotation_gaps_deg", "runner_up", "decide"]


def rotation_angle_cos(Ra, Rb):
    """Cosine of the angle of ``Ra^T Rb`` (broadcasting ``(..., 3, 3)``)."""
    return (jnp.einsum("...ij,...ij->...", Ra, Rb) - 1.0) / 2.0


def distinct_best(R, t, score, n: int, cos_gap, trans_gap=jnp.inf):
    """Indices of the ``n`` highest-``score`` hypotheses, greedily pairwise distinct.

    A pick removes every hypothesis within the rotation gap (``cos angle > cos_gap``) AND
    within ``trans_gap`` in translation of it. When fewer distinct hypotheses exist, the
    remaining picks repeat the best one and ``distinct`` is ``False`` for them.
    Returns ``(idx (n,), distinct (n,))``.
    """

    def pick(alive, _):
        any_alive = jnp.any(alive)
        i = jnp.argmax(jnp.where(alive, score, -jnp.inf))
        i = jnp.where(any_alive, i, jnp.argmax(score))
        near = (rotation_angle_cos(R, R[i]) > cos_gap) & (
            jnp.linalg.norm(t - t[i], axis=-1) <= trans_gap)
        return alive & ~near, (i, any_alive)

    alive0 = jnp.isfinite(score)
    return lax.scan(pick, alive0, None, length=int(n))[1]


def rotation_gaps_deg(R, R_ref) -> np.ndarray:
    """Rotation angle (degrees) between each of ``R (K, 3, 3)`` and ``R_ref (3, 3)``."""
    R, R_ref = np.asarray(R, np.float64), np.asarray(R_ref, np.float64)
    cos = np.clip((np.einsum("kij,ij->k", R, R_ref) - 1.0) / 2.0, -1.0, 1.0)
    return np.degrees(np.arccos(cos))


def runner_up(R, score, best: int, gap_deg: float, t=None, gap_trans: float = math.inf):
    """``(index or None, rotation gaps in degrees to the winner)``: the lowest-``score``
    candidate farther than ``gap_deg`` in rotation from candidate ``best``, or (with ``t``)
    farther than ``gap_trans`` in translation; ``None`` when there is none."""
    gaps = rotation_gaps_deg(R, np.asarray(R)[best])
    distinct = gaps > gap_deg
    if t is not None:
        t = np.asarray(t, np.float64)
        distinct |= np.linalg.norm(t - t[best], axis=1) > gap_trans
    idx = np.flatnonzero(distinct)
    if idx.size == 0:
        return None, gaps
    return int(idx[np.argmin(np.asarray(score, np.float64)[idx])]), gaps


def decide(best: float, runner: float, ratio: float) -> tuple[bool, float]:
    """``(ambiguous, confidence)`` from the winner's score and its distinct runner-up's
    (``inf``: none). Ambiguous when ``runner <= ratio * best``, or when either is NaN."""
    best, runner = float(best), float(runner)
    if math.isnan(best) or math.isnan(runner):  # a score that could not be computed
        return True, 0.0
    if runner == math.inf:
        return False, 1.0
    confidence = float(np.clip(1.0 - best / runner, 0.0, 1.0)) if runner > 0 else 0.0
    return bool(runner <= ratio * best), confidence
