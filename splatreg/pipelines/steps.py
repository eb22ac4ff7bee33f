"""The steps every registration pipeline shares, written once: the initial pose between a
conditioned pair (identity, a matrix, or a string init: ``"global"``, ``"fast"``,
``"features"``, ``"robust"``, ``"learned"``) and the packaging of a normalised-frame pose and its
``info`` into a :class:`~splatreg.core.types.RegisterResult` in the caller's frames and units.

:func:`splatreg.register` and :func:`splatreg.register_batch` are the same sequence: condition
each pair (:func:`splatreg.core.conditioning.condition_pair`), :func:`initial_pose`, solve,
:func:`package`.
"""

from __future__ import annotations

import logging
import time

import numpy as np

from splatreg.core import lie
from splatreg.core import conditioning as cond
from splatreg.core.types import Gaussians, RegisterResult, validate_transform

from splatreg.core.validation import INIT_MODES

__all__ = ["INITS", "check_choice", "initial_pose", "string_init", "feature_init", "package",
           "exact_similarity"]

log = logging.getLogger("splatreg")

INITS = INIT_MODES  # the string inits, as validated at entry (core.validation)
# initial LM damping (relative to diag(H)) of a cold-start solve: a Gauss-Newton step of
# point-to-plane rows far from the optimum can jump to another basin
COLD_LAMBDA = 1.0
# init="fast": keypoint ICP steps polishing the RANSAC seed before the LM, only for sources of
# more rows than this (an LM iteration costs in proportion to the source rows, a keypoint step
# does not; the README's feature-init results measure both sides)
_SEED_POLISH_ITERS = 2
_SEED_POLISH_ROWS = 24576


def check_choice(value, name, choices):
    """``ValueError`` naming ``name`` and the valid ``choices`` unless ``value`` is one."""
    if value not in choices:
        raise ValueError(f"{name}: expected one of {', '.join(map(repr, choices))}, got {value!r}")


def _rows(x) -> int:
    return len(x) if isinstance(x, Gaussians) else 0


def initial_pose(init, cp: cond.Conditioned, transform):
    """Resolve ``init`` to a pose between the conditioned clouds ``cp``, plus an info dict (in
    the normalised frame; :meth:`~splatreg.core.conditioning.Normalizer.caller_info` maps it)."""
    if init is None:
        return cp.norm.to_normalized(np.eye(4)), {"init": "identity"}
    if isinstance(init, str):
        check_choice(init, "init", INITS)
        return string_init(init, cp.target, cp.source, transform)
    T0 = np.asarray(validate_transform(np.asarray(init, np.float64), "init"), np.float64)
    return cp.norm.to_normalized(T0), {"init": "matrix"}


def string_init(init, tn, sn, transform):
    if init == "global":
        from splatreg.init.global_sweep import global_align

        t0 = time.perf_counter()
        T, info = global_align(tn, sn, transform=transform)
        return np.asarray(T, np.float64), {"init": "global", "init_info": info,
                                             "init_s": time.perf_counter() - t0}
    return feature_init(init, tn, sn, transform)


def feature_init(init, tn, sn, transform):
    from splatreg.init import features as af  # core dependencies only: always importable
    t0 = time.perf_counter()
    if init == "fast":
        try:
            # the LM refines the seed next: 0 or 2 overlap-aware ICP steps on the keypoints
            # instead of feature_align's 8 (same accuracy after the LM)
            polish = _SEED_POLISH_ITERS if _rows(sn) > _SEED_POLISH_ROWS else 0
            T, info = af.fast_init(tn, sn, transform=transform, polish_iters=polish)
        except af.FeaturesUnavailable as e:  # documented fallback: "global", then identity
            log.info("init='fast': features unavailable (%s); falling back to 'global'", e)
            from splatreg.init.global_sweep import global_align

            try:
                T, info = global_align(tn, sn, transform=transform)
                info = dict(info, fallback="global", fallback_reason=str(e))
            except ValueError as e2:
                log.info("init='fast': global fallback failed (%s); using identity", e2)
                T, info = np.eye(4), {"fallback": "identity", "fallback_reason": f"{e}; {e2}"}
    elif init == "features":
        T, info = af.feature_align(tn, sn, transform=transform, mode="features")
    elif init == "robust":
        T, info = af.robust_or_identity(tn, sn, transform=transform)
    else:
        T, info = af.learned_feature_align(tn, sn, transform=transform)
    return np.asarray(T, np.float64), {"init": init, "init_info": info,
                                       "init_s": time.perf_counter() - t0}


def package(Tn, info, norm, transform, q, extra):
    """The :class:`RegisterResult` of a normalised-frame pose ``Tn`` and its ``info`` (+ the
    init's ``extra``), mapped once to the caller's frames and units by ``norm``."""
    T = norm.from_normalized(Tn)
    s = lie.host_scale(T) if transform == "sim3" else 1.0
    T = exact_similarity(T, s)
    info = norm.caller_info(dict(info, **extra))
    info["quality"] = q.label
    info["transform"] = transform
    info["scale"] = s
    return RegisterResult(T=T, scale=s, converged=bool(info.get("converged", False)), info=info)


def exact_similarity(T, s: float):
    """Re-project the linear part onto ``s * SO(3)`` (removes float32 solve round-off, so the
    result is an exact rotation / similarity in float64)."""
    T = np.array(T, np.float64)
    T[:3, :3] = s * lie.host_project_to_so3(T[:3, :3] / s)
    T[3] = [0.0, 0.0, 0.0, 1.0]
    return T


# --------------------------------------------------------------------------- second opinion

_OPINION_CONFIDENCE = 0.25  # an init margin below this gets its runner-up polished too
_OPINION_GAP_DEG = 30.0  # ... when that runner-up is a different rotation
_OPINION_TIE = 1.25  # two polished poses whose trimmed-ICP scores are this close: ambiguous


def runner_up(Tn0, extra):
    """The init's best hypothesis at least 30 deg from ``Tn0`` when the init's margin
    (``confidence``) is below 0.25, else None (normalised frame, as ``extra``)."""
    info = extra.get("init_info") or {}
    hyp, scores = info.get("hypotheses"), info.get("hypothesis_scores")
    if hyp is None or scores is None or not info.get("confidence", 1.0) < _OPINION_CONFIDENCE:
        return None
    rot = lambda T: np.asarray(T, np.float64)[:3, :3] / lie.host_scale(T)  # noqa: E731
    R0 = rot(Tn0)
    far = []
    for H, sc in zip(np.asarray(hyp), np.asarray(scores)):
        c = np.clip((np.trace(R0.T @ rot(H)) - 1.0) / 2.0, -1.0, 1.0)
        if np.degrees(np.arccos(c)) > _OPINION_GAP_DEG:
            far.append((float(sc), H))
    return min(far, key=lambda f: f[0])[1] if far else None


def opinion_score(info) -> float:
    """The trimmed-ICP objective ``trimmed_rmse^2 / overlap_estimate^3`` of a solve's final pose
    (lower fits better; ``inf`` when the solve has no truncated term)."""
    ov, rm = info.get("overlap_estimate"), info.get("trimmed_rmse")
    if ov is None or rm is None or not ov > 0:
        return float("inf")
    return float(rm) ** 2 / float(ov) ** 3


def second_opinion(first, second):
    """``(Tn, info)`` of the better of two polished solves, with ``info["second_opinion"]``;
    a near tie (scores within 25 %) is ``ambiguous`` and not converged."""
    (Ta, ia), (Tb, ib) = first, second
    sa, sb = opinion_score(ia), opinion_score(ib)
    T, info = (Tb, dict(ib)) if sb < sa else (Ta, dict(ia))
    tie = np.isfinite(sa) and np.isfinite(sb) and max(sa, sb) <= _OPINION_TIE * min(sa, sb)
    info["second_opinion"] = {"scores": (sa, sb), "took": "runner_up" if sb < sa else "best",
                              "ambiguous": bool(tie)}
    if tie:
        info.update(ambiguous=True, converged=False)
    return T, info
