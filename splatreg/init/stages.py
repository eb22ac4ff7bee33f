"""Stages of the feature registrars (private to :mod:`splatreg.init.features`, whose module
docstring describes the pipeline): descriptor matching + batched RANSAC, the basin sweep, the
batched overlap-aware refine, and the winner / runner-up decision.

Each stage is one or two compiled calls (:mod:`splatreg.init.ransac`, :mod:`splatreg.init.overlap_icp`)
wrapped in host bookkeeping over fixed-size batches, so repeated calls reuse the programs.
"""

from __future__ import annotations

import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from splatreg.core.device import to_device
from splatreg.init.keypoints import FeaturesUnavailable, _denormalise, _Frames, _Keys, _Prepared
from splatreg.init.overlap_icp import Poses, build_table, overlap_icp, overlap_score
from splatreg.init.global_sweep import super_fibonacci_quaternions
from splatreg.core import lie
from splatreg.init.ambiguity import decide, runner_up
from splatreg.init.ransac import distinct_best, match_features, ransac_hypotheses

_INLIER = 1.5  # RANSAC inlier distance, in voxels
_MIN_INLIERS = 8
_SWEEP_TAU = 10.0  # initial match cap of the basin sweep, in voxels
_SWEEP_POINTS = 384  # query rows per cloud in the basin sweep
_REFINE_POINTS = 768  # query rows per cloud while refining candidates
_POLISH_ITERS = 8  # full-resolution ICP steps on the "features" winner


# --------------------------------------------------------------------------- coarse


class _Coarse(NamedTuple):
    poses: Poses  # every scored RANSAC hypothesis
    score: jax.Array  # (H,) MSAC scores (-inf: failed the prefilter)
    best: Poses  # the refitted winner, batch of one
    stats: dict


@jax.jit
def _matches(fs, ft, sm, tm, src_pts, tgt_pts, ratio):
    """Descriptor matches of keypoints with non-zero descriptors: ``(P, Q, valid, n_valid)``."""
    sm = sm & (jnp.sum(fs, -1) > 0)
    tm = tm & (jnp.sum(ft, -1) > 0)
    j, valid, _ = match_features(fs, ft, sm, tm, ratio)
    return src_pts, tgt_pts[j], valid, jnp.sum(valid)


def _correspondences(ks: _Keys, kt: _Keys, ratio: float):
    """Ratio-test mutual NN; relaxed to mutual NN alone when fewer than ``_MIN_INLIERS`` pass."""
    args = (ks.feats, kt.feats, ks.cloud.mask, kt.cloud.mask, ks.cloud.points, kt.cloud.points)
    P, Q, valid, n = _matches(*args, ratio)
    used = float(ratio)
    if int(n) < _MIN_INLIERS and ratio < 1.0:
        P, Q, valid, n = _matches(*args, 1.0 + 1e-6)
        used = 1.0
    return P, Q, valid, int(n), used


def _coarse(ks: _Keys, kt: _Keys, voxel: float, key, *, with_scale: bool, ratio: float,
            n_hypotheses: int, n_draw: int, edge_tol: float) -> _Coarse:
    """Correspondences + one batched RANSAC call (raises FeaturesUnavailable without consensus)."""
    P, Q, valid, n_corr, used = _correspondences(ks, kt, ratio)
    stats = dict(n_keypoints=(kt.m, ks.m), n_correspondences=n_corr, ratio=used,
                 hypotheses_passed=0, n_hypotheses=n_hypotheses, inliers=0, inlier_ratio=0.0)
    if n_corr < 3:
        raise FeaturesUnavailable(f"only {n_corr} descriptor correspondences (need 3)", stats)
    out = _ransac(key, P, Q, valid, n_corr, voxel, edge_tol, n_draw, n_hypotheses, with_scale)
    inl = int(out["inliers_best"])
    stats.update(hypotheses_passed=int(out["n_pass"]), inliers=inl,
                 inlier_ratio=inl / max(n_corr, 1))
    if int(out["n_pass"]) == 0 or inl < _MIN_INLIERS:
        raise FeaturesUnavailable(f"RANSAC found no consensus ({inl} inliers of {n_corr} "
                                  f"correspondences, {int(out['n_pass'])} samples passed)", stats)
    best = Poses(out["R_best"][None], out["t_best"][None], out["s_best"][None])
    return _Coarse(Poses(out["R"], out["t"], out["s"]), out["score"], best, stats)


def _ransac(key, P, Q, valid, n_corr: int, voxel: float, edge_tol: float, n_draw: int,
            n_hypotheses: int, with_scale: bool) -> dict:
    """:func:`ransac_hypotheses` with the pipelines' thresholds (normalised units): inliers
    within ``1.5 voxel``, sample edges >= ``3 voxel``, similarity scale within ``[1/3, 3]`` of
    the prior; correspondences compacted to a quarter, half or all of the rows."""
    dt = P.dtype
    c = int(valid.shape[0])
    max_corr = next(x for x in (c // 4, c // 2, c) if x >= n_corr)  # few compiled sizes
    out = ransac_hypotheses(key, P, Q, valid, to_device(_INLIER * voxel, dt),
                            to_device(edge_tol, dt), to_device(3.0 * voxel, dt),
                            (to_device(1 / 3, dt), to_device(3.0, dt)), n_draw=n_draw,
                            n_hypotheses=n_hypotheses, with_scale=with_scale, max_corr=max_corr)
    return jax.device_get(out)


# --------------------------------------------------------------------------- refine + decide


class _HostPoses(NamedTuple):
    """Host-side float64 batch of poses ``R (H, 3, 3)``, ``t (H, 3)``, ``s (H,)``."""

    R: np.ndarray
    t: np.ndarray
    s: np.ndarray

    @staticmethod
    def of(p) -> "_HostPoses":
        return _HostPoses(*(np.asarray(a, np.float64) for a in p))

    def take(self, idx) -> "_HostPoses":
        return _HostPoses(self.R[idx], self.t[idx], self.s[idx])

    def device(self, dtype) -> Poses:
        return Poses(*(to_device(a, dtype) for a in self))


def _cat(*ps: _HostPoses) -> _HostPoses:
    return _HostPoses(*(np.concatenate(a) for a in zip(*ps)))


def _rows(k: _Keys, n: int | None = None) -> jax.Array:
    """All ``B`` rows of a cloud, or ``n`` rows spread evenly over its valid keypoints."""
    if n is None or n >= k.m:
        return to_device(np.arange(k.cloud.points.shape[0], dtype=np.int32)) if n is None else \
            to_device(np.resize(np.arange(k.m), n), jnp.int32)
    return to_device(np.round(np.linspace(0, k.m - 1, n)).astype(np.int32))


def _distinct_seeds(poses, score, n: int, opts: dict) -> _HostPoses:
    """The ``n`` best pairwise-distinct poses (fixed size: repeats fill the rest)."""
    dt = poses.R.dtype
    idx, _ = _distinct_jit(poses.R, poses.t, score, to_device(
        math.cos(math.radians(opts["gap_deg"])), dt), to_device(opts["gap_trans"], dt), n=n)
    return _HostPoses.of(poses).take(np.asarray(idx))


@partial(jax.jit, static_argnames=("n",))
def _distinct_jit(R, t, score, cos_gap, trans_gap, *, n: int):
    return distinct_best(R, t, score, n, cos_gap, trans_gap)


def _with_tables(ks: _Keys, kt: _Keys, v: float):
    """Swap both clouds' SpatialIndex for :class:`NNTable` grids of one common size (the
    larger cloud's radius plus the sweep's reach), so the compiled kernels are shared."""
    pts = [np.asarray(k.cloud.points, np.float64)[:k.m] for k in (ks, kt)]
    radius = max(float(np.sqrt(np.max(np.sum((p - p.mean(0)) ** 2, -1)))) for p in pts)
    return tuple(k._replace(cloud=k.cloud._replace(index=build_table(
        p, v, (_SWEEP_TAU + 1.0) * v, k.cloud.points.dtype, radius=radius)))
        for k, p in zip((ks, kt), pts))


def _sweep_seeds(ks: _Keys, kt: _Keys, v: float, opts: dict) -> _HostPoses:
    """Overlap-aware ICP from super-Fibonacci rotations at the aligned centroids (on
    ``_SWEEP_POINTS`` query rows per cloud); the ``sweep_keep`` best distinct results seed the
    full refine."""
    dt = ks.cloud.points.dtype
    n = int(opts["sweep_rotations"])
    R = lie.quat_to_rotmat(super_fibonacci_quaternions(n, dt))
    init = Poses(R, jnp.zeros((n, 3), dt), jnp.ones(n, dt))
    rows = (_rows(ks, _SWEEP_POINTS), _rows(kt, _SWEEP_POINTS))
    poses = overlap_icp(init, ks.cloud, kt.cloud, rows, to_device(_SWEEP_TAU * v, dt),
                        to_device(3 * v, dt), iters=int(opts["sweep_iters"]))
    score, _, _ = overlap_score(poses, ks.cloud, kt.cloud, rows, to_device(3 * v, dt))
    return _distinct_seeds(poses, -score, int(opts["sweep_keep"]), opts)


class _Refined(NamedTuple):
    poses: _HostPoses
    score: np.ndarray  # truncated overlap RMS (normalised units), lower is better
    fit_s: np.ndarray
    fit_t: np.ndarray


def _refine(seeds: _HostPoses, ks: _Keys, kt: _Keys, v: float, opts: dict,
            with_scale: bool) -> _Refined:
    """Overlap-aware ICP of every seed (on ``_REFINE_POINTS`` query rows per cloud), then its
    score at ``2 voxel`` over all keypoints."""
    dt = ks.cloud.points.dtype
    sub = (_rows(ks, _REFINE_POINTS), _rows(kt, _REFINE_POINTS))
    poses = overlap_icp(seeds.device(dt), ks.cloud, kt.cloud, sub, to_device(4 * v, dt),
                        to_device(_INLIER * v, dt), iters=int(opts["refine_iters"]),
                        with_scale=with_scale)
    out = overlap_score(poses, ks.cloud, kt.cloud, (_rows(ks), _rows(kt)),
                        to_device(2 * v, dt))
    return _Refined(_HostPoses.of(poses), *(np.asarray(a, np.float64) for a in out))


def _polish(pose: _HostPoses, ks: _Keys, kt: _Keys, v: float, iters: int, with_scale: bool):
    """``iters`` overlap-aware ICP steps of one pose on all keypoints (caps ``2 -> 1 voxel``);
    returns the pose and its ``(score, fit_s, fit_t)`` at ``1.5 voxel``."""
    dt = ks.cloud.points.dtype
    rows = (_rows(ks), _rows(kt))
    p = pose.device(dt)
    if iters > 0:
        p = overlap_icp(p, ks.cloud, kt.cloud, rows, to_device(2 * v, dt), to_device(v, dt),
                        iters=iters, with_scale=with_scale)
    out = overlap_score(p, ks.cloud, kt.cloud, rows, to_device(_INLIER * v, dt))
    return _HostPoses.of(p), tuple(float(np.asarray(a)[0]) for a in out)


def _decide(refined: _Refined, ks: _Keys, kt: _Keys, opts: dict):
    """Pick the winner and read the ambiguity from the best distinct runner-up (host side)."""
    (R, t, s), score = refined.poses, refined.score
    b = int(np.argmin(score))
    r_i, rot_gap = runner_up(R, score, b, opts["gap_deg"], t, opts["gap_trans"])
    runner = float(score[r_i]) if r_i is not None else float("inf")
    fit = float(refined.fit_s[b] if ks.m <= kt.m else refined.fit_t[b])
    ambiguous, margin = decide(score[b], runner, opts["ambiguity_ratio"])
    diag = dict(ambiguous=ambiguous or fit < opts["min_fitness"], confidence=margin * fit,
                score=float(score[b]), runner_up_score=runner,
                rotation_gap_deg=float(rot_gap[r_i]) if r_i is not None else float("nan"),
                overlap=(float(refined.fit_t[b]), float(refined.fit_s[b])),
                n_candidates=int(score.size), hypothesis_scores=score)
    return (R[b], t[b], s[b]), diag


def _fast(coarse: _Coarse, ks: _Keys, kt: _Keys, v: float, fr: _Frames, iters: int,
          with_scale: bool):
    """The RANSAC winner, polished by ``iters`` overlap-aware ICP steps on the keypoints
    (``0``: the refitted winner as it is, no overlap score: ``fitness`` is ``None``)."""
    if iters == 0:
        (R, t, s) = _HostPoses.of(coarse.best)
        return _denormalise(R[0], t[0], s[0], fr), dict(
            feature=dict(coarse.stats, fitness=None), score=None, path="fast")
    ks, kt = _with_tables(ks, kt, v)
    (R, t, s), (score, fit_s, fit_t) = _polish(_HostPoses.of(coarse.best), ks, kt, v, iters,
                                               with_scale)
    feat = dict(coarse.stats, fitness=(fit_t, fit_s))
    return _denormalise(R[0], t[0], s[0], fr), dict(feature=feat, score=score * fr.Lt,
                                                    path="fast")


def _features(ks, kt, v, fr, key, args, opts):
    """The partial-overlap registrar: distinct RANSAC seeds (or none), then :func:`_from_seeds`."""
    try:
        coarse = _coarse(ks, kt, v, key, **args)
    except FeaturesUnavailable as e:
        T, info = _from_seeds(None, ks, kt, v, fr, opts, args["with_scale"], "features")
        info["feature"] = dict(e.stats, **info["feature"], note=str(e))
        return T, info
    T, info = _from_seeds(_ransac_seeds(coarse, opts), ks, kt, v, fr, opts, args["with_scale"],
                          "features")
    info["feature"] = dict(coarse.stats, **info["feature"])
    return T, info


def _ransac_seeds(coarse: _Coarse, opts: dict) -> _HostPoses:
    """The refitted RANSAC winner (replacing its raw 3-point solve), then the next best
    pairwise-distinct hypotheses: ``n_seeds`` poses in all."""
    seeds = _distinct_seeds(coarse.poses, coarse.score, opts["n_seeds"], opts)
    return _cat(_HostPoses.of(coarse.best), seeds.take(np.arange(1, opts["n_seeds"])))


def _from_seeds(seeds, ks, kt, v, fr, opts, with_scale: bool, name: str):
    """Refine + decide over ``seeds`` (padded by repetition to ``n_seeds``); the basin sweep
    joins when ``opts["sweep"]`` is True, or ``"auto"`` and the seeds are missing, are a single
    hypothesis (nothing to test it against) or leave the pose ambiguous / poorly overlapping."""
    path, sweep, parts = name, opts["sweep"], []
    ks, kt = _with_tables(ks, kt, v)
    lone = seeds is not None and seeds.s.shape[0] < 2
    if seeds is not None:
        seeds = seeds.take(np.resize(np.arange(seeds.s.shape[0]), opts["n_seeds"]))
        parts.append(_refine(seeds, ks, kt, v, opts, with_scale))
        best, diag = _decide(parts[0], ks, kt, opts)
    if sweep is True or (sweep == "auto" and (not parts or lone or diag["ambiguous"])):
        path = f"{name}+sweep" if parts else "sweep"
        parts.append(_refine(_sweep_seeds(ks, kt, v, opts), ks, kt, v, opts, with_scale))
        merged = _Refined(_cat(*(p.poses for p in parts)),
                          *(np.concatenate(a) for a in zip(*(p[1:] for p in parts))))
        best, diag = _decide(merged, ks, kt, opts)
    if not parts:
        raise FeaturesUnavailable(f"init={name!r}: no seed and the basin sweep is disabled")
    best, _ = _polish(_HostPoses(*(np.asarray(a)[None] for a in best)), ks, kt, v,
                      _POLISH_ITERS, with_scale)
    best = tuple(a[0] for a in best)
    for k in ("score", "runner_up_score"):
        diag[k] = diag[k] * fr.Lt
    diag["hypothesis_scores"] = diag["hypothesis_scores"] * fr.Lt
    return _denormalise(*best, fr), dict(diag, feature=dict(fitness=diag["overlap"]), path=path)



def _poses_from_matrix(T: np.ndarray) -> _HostPoses:
    """One ``[[s R, t], [0, 1]]`` (normalised frames) as a batch of one pose."""
    s = lie.host_scale(T)
    R = lie.host_project_to_so3(T[:3, :3] / s)
    return _HostPoses(R[None], T[None, :3, 3].copy(), np.array([s]))


def _model_correspondences(model, tn, sn, dtype):
    """Call a :class:`CorrespondenceModel` and validate what it returns."""
    out = model(np.asarray(tn, np.float32), np.asarray(sn, np.float32))
    try:
        si, ti, w = (np.asarray(a) for a in out)
    except (TypeError, ValueError) as e:
        raise ValueError("model: expected (src_idx, tgt_idx, weights) from the correspondence "
                         f"model, got {type(out).__name__}") from e
    if not (si.ndim == ti.ndim == w.ndim == 1 and si.shape == ti.shape == w.shape):
        raise ValueError(f"model: src_idx, tgt_idx, weights must be (C,) arrays of one length, "
                         f"got shapes {si.shape}, {ti.shape}, {w.shape}")
    for name, idx, n in (("src_idx", si, len(sn)), ("tgt_idx", ti, len(tn))):
        if not np.issubdtype(idx.dtype, np.integer) or (idx.size and not
                                                       (0 <= idx.min() and idx.max() < n)):
            raise ValueError(f"model: {name} must be integer rows in [0, {n})")
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValueError("model: weights must be finite and non-negative")
    return (to_device(sn[si], dtype), to_device(tn[ti], dtype), to_device(w > 0))


def _learned(model, prep: _Prepared, key, opts, with_scale, args):
    """RANSAC over the model's correspondences, then the common refine."""
    fr, v, tn, sn, kt, ks = prep
    P, Q, valid = _model_correspondences(model, tn, sn, ks.cloud.points.dtype)
    n_corr = int(jnp.sum(valid))
    if n_corr < 3:
        raise FeaturesUnavailable(f"the correspondence model returned {n_corr} usable matches")
    out = _ransac(key, P, Q, valid, n_corr, v, args["edge_tol"], args["n_draw"],
                  args["n_hypotheses"], with_scale)
    coarse = _Coarse(Poses(out["R"], out["t"], out["s"]), out["score"],
                     Poses(out["R_best"][None], out["t_best"][None], out["s_best"][None]), {})
    T, info = _from_seeds(_ransac_seeds(coarse, opts), ks, kt, v, fr, opts, with_scale,
                          "learned")
    info["feature"] = dict(n_correspondences=n_corr, inliers=int(out["inliers_best"]),
                           **info["feature"])
    return T, info


