"""6-DoF object pose of a known model splat, a tracker for it, and the ADD / ADD-S / AUC metrics.

``T_SO`` maps points of the model (object frame ``O``) into the observation (scene / camera
frame ``S``): :func:`estimate_object_pose` is ``register(target=observation, source=model)``,
so the transform ``register`` recovers is exactly the object pose.

Honest limits: an observation that is a heavily occluded view may not determine the pose (the
visible part fits the model in several places). Besides any flag the init path raises,
:func:`estimate_object_pose` runs a partial-view check (``check_ambiguity=True``): it perturbs
the estimate by a super-Fibonacci set of rotations about the observed part, refines each
candidate with a few vmapped one-sided ICP steps (every observed point must lie on the posed
model; the model's unseen side is free) and flags ``info["ambiguous"]`` when a candidate more
than ``gap_deg`` away in rotation fits the observation within ``ambiguity_ratio`` of the best.
A symmetric object is therefore flagged too -- its pose is not determined -- which is why
ADD-S, not ADD, is its metric.

Metrics follow the BOP / YCB-Video conventions: :func:`add_metric` (Hinterstoisser ADD),
:func:`adds_metric` (closest-point ADD-S, both sides deterministically strided to ``max_pts``)
and :func:`add_auc` (area under the accuracy-threshold curve, 0 to 10 cm).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from splatreg.core import lie
from splatreg.core.types import Frame, Gaussians, validate_gaussians, validate_points
from splatreg.core.types import validate_transform
from splatreg.core.validation import INIT_MODES, check_option, points_as_gaussians
from splatreg.init.ambiguity import decide, runner_up
from splatreg.quality import QualityConfig, resolve_quality
from splatreg.core.torch_compat import torch_compat, torch_compat_methods

log = logging.getLogger("splatreg")

__all__ = ["estimate_object_pose", "ObjectPoseEstimator", "ObjectPose", "add_metric", "view_ambiguity",
           "adds_metric", "add_auc"]


@dataclass(frozen=True)
class ObjectPose:
    """An estimated object pose.

    ``T_SO`` the float64 ``(4, 4)`` transform taking model (object-frame) points into the
    observation frame (``[[s R, t], [0, 1]]`` for Sim(3)); ``scale`` the recovered ``s`` (1.0
    for SE(3)); ``converged`` the solver's flag; ``info`` the :func:`splatreg.register`
    diagnostics plus ``mode`` (``"cold"`` or ``"track"``) and, when checked, ``ambiguous`` /
    ``confidence`` / ``ambiguity`` (the partial-view check's scores). ``T`` is ``T_SO`` under
    the name :class:`~splatreg.core.types.RegisterResult` uses. A torch call gets the array
    fields (and array ``info`` entries) back as torch tensors.
    """

    __torch_compat_output__ = True  # splatreg.core.torch_compat converts its arrays for torch calls

    T_SO: np.ndarray
    scale: float = 1.0
    converged: bool = False
    info: dict = field(default_factory=dict)

    @property
    def T(self):
        """``T_SO``, the transform taking model points into the observation frame."""
        return self.T_SO

    @property
    def ambiguous(self) -> bool:
        """Whether the observation leaves the pose undetermined (``info["ambiguous"]``)."""
        return bool(self.info.get("ambiguous", False))


# --------------------------------------------------------------------------- inputs


def _points_of(x, name: str) -> np.ndarray:
    """Host float array of a model / observation: Gaussians means, a Frame's point cloud, or an
    ``(N, 3)`` array."""
    if isinstance(x, Gaussians):
        return np.asarray(validate_gaussians(x, name).means)
    if isinstance(x, Frame):
        if x.point_cloud is None:
            raise ValueError(f"{name}: a Frame observation needs a point_cloud (P, 3)")
        return np.asarray(validate_points(x.point_cloud, f"{name}.point_cloud", allow_empty=False))
    return np.asarray(validate_points(x, name, allow_empty=False))


def _as_splat(observation, name: str = "observation") -> Gaussians:
    """A Gaussians target for ``register``: a Frame's point cloud becomes tiny isotropic
    Gaussians (:func:`splatreg.core.validation.points_as_gaussians`)."""
    if isinstance(observation, Gaussians):
        return validate_gaussians(observation, name)
    if isinstance(observation, Frame):
        return points_as_gaussians(_points_of(observation, name), f"{name}.point_cloud")
    raise ValueError(f"{name}: expected a Gaussians or a Frame with a point_cloud, "
                     f"got {type(observation).__name__}")


def _even(p: np.ndarray, m: int) -> np.ndarray:
    """Deterministic, evenly spaced subsample of exactly ``min(m, len(p))`` rows (a fixed
    shape, so clouds of any size above ``m`` reuse one compiled check)."""
    if len(p) <= m:
        return p
    return p[np.linspace(0, len(p) - 1, m).round().astype(np.int64)]


# --------------------------------------------------------------------------- ambiguity check


def _nn_dist2(a, b):
    """Squared distance of each row of ``a`` to its nearest row of ``b`` (exact, brute force)."""
    return jnp.min(jnp.sum((a[:, None, :] - b[None, :, :]) ** 2, -1), -1)


def _knn_normals(p, k: int = 12):
    """PCA normals of ``p`` from its exact ``k`` nearest neighbours (brute force)."""
    from splatreg.geometry.normals import pca_normals

    d2 = jnp.sum((p[:, None, :] - p[None, :, :]) ** 2, -1)
    return pca_normals(p, lax.top_k(-d2, k)[1])


def _match(R, t, obs, model):
    y = model @ R.T + t
    d2 = jnp.sum((obs[:, None, :] - y[None, :, :]) ** 2, -1)
    j = jnp.argmin(d2, -1)
    return j, y[j]


def _candidate_icp(R, t, obs, model, normals, iters: int, keep: float, point_weight: float):
    """One-sided trimmed point-to-point ICP of ``model`` onto ``obs`` from ``(R, t)``, then the
    trimmed plane-plus-point RMS of the observed points against the posed model."""
    from splatreg.init.global_sweep import kabsch_umeyama

    k = max(3, int(round(keep * obs.shape[0])))

    def step(carry, _):
        R, t = carry
        j, yj = _match(R, t, obs, model)
        dmin = jnp.sum((obs - yj) ** 2, -1)
        w = (dmin <= jnp.sort(dmin)[k - 1]).astype(obs.dtype)
        R2, t2, _ = kabsch_umeyama(model[j], obs, w)
        return (R2, t2), None

    (R, t), _ = lax.scan(step, (R, t), None, length=iters)
    j, yj = _match(R, t, obs, model)
    e = obs - yj
    c = jnp.sum(e * (normals[j] @ R.T), -1) ** 2 + point_weight * jnp.sum(e * e, -1)
    return R, t, jnp.sqrt(jnp.mean(jnp.sort(c)[:k]))


@partial(jax.jit, static_argnames=("iters", "keep", "point_weight"))
def _score_candidates(R0, t0, obs, model, *, iters: int, keep: float, point_weight: float):
    normals = _knn_normals(model)
    return jax.vmap(lambda R, t: _candidate_icp(R, t, obs, model, normals, iters, keep,
                                                point_weight))(R0, t0)


def _rodrigues(axis: np.ndarray, angle: float) -> np.ndarray:
    k = axis / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)


def _axis_turns(points: np.ndarray) -> np.ndarray:
    """Rotations by 90, 180, 270 degrees about the three principal axes of ``points``."""
    c = points - points.mean(0)
    axes = np.linalg.eigh(c.T @ c)[1].T
    return np.stack([_rodrigues(ax, np.radians(a)) for ax in axes for a in (90.0, 180.0, 270.0)])


def _quat_rotmats(q: np.ndarray) -> np.ndarray:
    """wxyz unit quaternions ``(K, 4)`` -> rotation matrices ``(K, 3, 3)`` (host NumPy)."""
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


def _candidates(T, obs, model_p, n_random: int):
    """Candidate ``(R0, t0)`` around the estimate: identity, quarter / half turns about the
    observed part's and the posed model's principal axes, and super-Fibonacci rotations."""
    from splatreg.init.global_sweep import super_fibonacci_quaternions

    s = lie.host_scale(T)
    R, t = T[:3, :3] / s, T[:3, 3]
    posed = s * model_p @ R.T + t
    q = np.asarray(super_fibonacci_quaternions(int(n_random), jnp.float32), np.float64)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    groups = [(np.eye(3)[None], obs.mean(0)), (_axis_turns(obs), obs.mean(0)),
              (_axis_turns(posed), posed.mean(0)), (_quat_rotmats(q), obs.mean(0))]
    R0 = np.concatenate([rots @ R for rots, _ in groups])
    t0 = np.concatenate([pv + np.einsum("kij,j->ki", rots, t - pv) for rots, pv in groups])
    return R0, t0, s


@torch_compat
def view_ambiguity(model, observation, T_SO, *, n_random=24, n_obs=256, n_model=1024, iters=12,
                   keep=0.9, point_weight=0.1, gap_deg=25.0, ambiguity_ratio=1.25):
    """Does the observation determine the pose? Returns a diagnostics dict.

    Candidates around the estimate (scale held): the estimate itself, quarter and half turns
    about the principal axes of the observed part and of the posed model (the usual symmetric
    confusions) and ``n_random`` super-Fibonacci rotations about the observed centroid. Each
    runs ``iters`` one-sided trimmed ICP steps (``keep`` of the observed points; one vmapped
    call on ``n_obs`` / ``n_model`` evenly subsampled points) and is scored by the trimmed RMS of
    ``(n . e)^2 + point_weight |e|^2`` over the observed points (``e`` the offset to the nearest
    posed model point, ``n`` its PCA normal): surface sliding is free, so only geometry the view
    actually shows tells poses apart. Keys: ``best_score``, ``runner_up_score`` (best candidate
    more than ``gap_deg`` from the best in rotation; ``inf`` if none), ``rotation_gap_deg``,
    ``ambiguous`` (runner-up within ``ambiguity_ratio`` of the best, or the estimate's basin
    lost), ``confidence`` (``1 - best / runner_up`` in ``[0, 1]``), ``estimate_is_best``.
    """
    T = np.asarray(T_SO, np.float64)
    obs = _even(_points_of(observation, "observation").astype(np.float64), n_obs)
    model_p = _even(_points_of(model, "model").astype(np.float64), n_model)
    R0, t0, s = _candidates(T, obs, model_p, n_random)
    dt = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32
    Rk, _, score = _score_candidates(jnp.asarray(R0, dt), jnp.asarray(t0, dt), jnp.asarray(obs, dt),
                                     jnp.asarray(s * model_p, dt), iters=int(iters),
                                     keep=float(keep), point_weight=float(point_weight))
    Rk, score = np.asarray(Rk, np.float64), np.asarray(score, np.float64)
    b = int(np.argmin(score))
    r, ang = runner_up(Rk, score, b, gap_deg)
    best, runner = float(score[b]), float(score[r]) if r is not None else float("inf")
    est_best = bool(ang[0] <= gap_deg or score[0] <= ambiguity_ratio * best)
    ambiguous, confidence = decide(best, runner, ambiguity_ratio)
    return dict(best_score=best, runner_up_score=runner,
                rotation_gap_deg=float(ang[r]) if r is not None else float("nan"),
                ambiguous=ambiguous or not est_best, confidence=confidence,
                estimate_is_best=est_best)


# --------------------------------------------------------------------------- estimation


def _package(res, mode: str, extra: dict | None = None) -> ObjectPose:
    info = dict(res.info)
    init_info = info.get("init_info") or {}
    for k in ("ambiguous", "confidence"):
        if k not in info and k in init_info:
            info[k] = init_info[k]
    info["mode"] = mode
    if extra:
        info["ambiguity"] = extra
        info["ambiguous"] = bool(info.get("ambiguous", False) or extra["ambiguous"])
        info["confidence"] = min(float(info.get("confidence", 1.0)), extra["confidence"])
    return ObjectPose(T_SO=np.asarray(res.T, np.float64), scale=float(res.scale),
                      converged=bool(res.converged), info=info)


def _no_features(e: Exception) -> bool:
    from splatreg.init.features import FeaturesUnavailable

    return isinstance(e, FeaturesUnavailable)


@torch_compat
def estimate_object_pose(model, observation, *, init="fast", transform="se3", residuals=None,
                         backend="builtin", max_iters=None, quality="full", check_ambiguity=True):
    """Estimate the 6-DoF pose ``T_SO`` of a known model splat from an observation.

    Internally ``register(target=observation, source=model, ...)``: the observation is the
    target, so the recovered transform moves the model onto the observation -- the object pose.

    Args:
        model: the canonical object splat (a ``Gaussians`` in its own object frame).
        observation: the observed instance in the scene / camera frame -- a ``Gaussians`` or a
            :class:`~splatreg.core.types.Frame` with a ``point_cloud`` (turned into tiny
            isotropic Gaussians).
        init: coarse init per :func:`splatreg.register`: ``"fast"`` (default, FPFH + batched
            RANSAC; when the features find no consensus it falls back to ``"global"``, noted in
            ``info["init_fallback"]``), ``"global"`` (blind super-Fibonacci sweep), another init
            string, or a 4x4 prior pose to warm-start from.
        transform: ``"se3"`` (default, rigid) or ``"sim3"`` (unknown metric scale).
        residuals, backend, max_iters, quality: forwarded to :func:`splatreg.register`. The
            default residuals reject the observation rows with no counterpart in the model
            (:func:`splatreg.pipelines.register.default_residuals`), so a partial view needs no
            list of its own.
        check_ambiguity: run :func:`view_ambiguity` on the result (extension; ~one vmapped call).

    Returns:
        :class:`ObjectPose` whose ``T_SO`` maps model points into the observation frame;
        ``info["ambiguous"]`` flags a pose the observation does not determine.

    Raises:
        ValueError: a bad model / observation or options (from :func:`splatreg.register`).
    """
    from splatreg.pipelines.register import register

    check_option(check_ambiguity, "check_ambiguity", (True, False))
    model = validate_gaussians(model, "model")
    target = _as_splat(observation)
    kw = dict(residuals=residuals, transform=transform, backend=backend, max_iters=max_iters,
              quality=quality)
    try:
        res = register(target, model, init=init, **kw)
    except RuntimeError as e:  # the documented "fast" -> "global" fallback, should register
        if not (isinstance(init, str) and init == "fast" and _no_features(e)):  # let it through
            raise
        log.info("estimate_object_pose: init='fast' found no feature consensus (%s); "
                 "falling back to init='global'", e)
        res = register(target, model, init="global", **kw)
        res.info["init_fallback"] = f"fast -> global ({e})"
    extra = view_ambiguity(model, target, res.T) if check_ambiguity else None
    return _package(res, "cold", extra)


class ObjectPoseEstimator:
    """Stateful 6-DoF object-pose tracker for a fixed known model (the FoundationPose regime).

    The first :meth:`estimate` runs :func:`estimate_object_pose` with ``init`` (the cold,
    basin-finding init plus the ambiguity check); every later frame warm-starts from the
    previous ``T_SO`` through :func:`splatreg.track` (``track_iters`` LM iterations of ICP plus a
    truncated SDF, no global search). ``residuals`` (extension, default ``None``) replaces the
    residual set of both the cold frame and the tracked ones, e.g. an overlap-safe trimmed ICP
    for partial views. JAX note: the estimator holds Python state (the last pose); each
    frame's solve is the same pure compiled function ``register`` uses. Torch inputs (the
    model, observations) give torch results, and the kept warm-start pose (:attr:`pose`) is the
    last returned ``T_SO``, in the caller's framework.
    """

    def __init__(self, model, *, transform="se3", init="fast", track_iters=4, quality="full",
                 residuals=None):
        if transform not in ("se3", "sim3"):
            raise ValueError(f"transform: expected 'se3' or 'sim3', got {transform!r}")
        if isinstance(track_iters, bool) or not isinstance(track_iters, (int, np.integer)) \
                or track_iters < 1:
            raise ValueError(f"track_iters: expected an int >= 1, got {track_iters!r}")
        if isinstance(init, str):
            check_option(init, "init", INIT_MODES)
        elif init is not None:
            init = np.asarray(validate_transform(np.asarray(init, np.float64), "init"))
        if not isinstance(quality, QualityConfig):
            resolve_quality(quality)  # ValueError naming the valid choices, at construction
        self.model = validate_gaussians(model, "model")
        self.transform, self.init, self.quality = transform, init, quality
        self.residuals = None if residuals is None else list(residuals)
        self.track_iters = int(track_iters)
        self._pose = None

    @property
    def pose(self):
        """The most recent estimated ``T_SO`` (``None`` before the first :meth:`estimate`)."""
        return self._pose

    def reset(self):
        """Drop the warm start so the next :meth:`estimate` re-runs the cold init."""
        self._pose = None

    def estimate(self, observation) -> ObjectPose:
        """Estimate ``T_SO`` for a new observation, warm-started after the first frame."""
        out = _estimate_frame(self.model, observation, self._pose, transform=self.transform,
                              init=self.init, residuals=self.residuals, quality=self.quality,
                              track_iters=self.track_iters)
        self._pose = out.T_SO
        return out


torch_compat_methods(ObjectPoseEstimator, ["__init__"])


@torch_compat
def _estimate_frame(model, observation, prev_pose, *, transform, init, residuals, quality,
                    track_iters) -> ObjectPose:
    """One :meth:`ObjectPoseEstimator.estimate` step with its state passed in: the cold
    :func:`estimate_object_pose` when ``prev_pose`` is ``None``, else :func:`splatreg.track`
    from ``prev_pose``. The pose comes back in the caller's framework (torch for torch calls),
    which is what the estimator keeps as its warm start."""
    if prev_pose is None:
        return estimate_object_pose(model, observation, init=init, transform=transform,
                                    residuals=residuals, quality=quality)
    from splatreg.pipelines.register import track

    res = track(_as_splat(observation), model, np.asarray(prev_pose, np.float64),
                residuals=residuals, transform=transform, max_iters=track_iters,
                quality=quality)
    return _package(res, "track")


# --------------------------------------------------------------------------- metrics


def _metric_inputs(model, T_pred, T_gt):
    pts = _points_of(model, "model")
    A = np.asarray(validate_transform(np.asarray(T_pred), "T_pred"))
    B = np.asarray(validate_transform(np.asarray(T_gt), "T_gt"))
    for M, name in ((A, "T_pred"), (B, "T_gt")):
        if M.shape != (4, 4):
            raise ValueError(f"{name}: expected one (4, 4) transform, got {M.shape}")
    dt = jnp.result_type(pts.dtype, A.dtype, B.dtype)
    return jnp.asarray(pts, dt), jnp.asarray(A, dt), jnp.asarray(B, dt)


def _apply(T, p):
    return p @ T[:3, :3].T + T[:3, 3]


@jax.jit
def _add(p, A, B):
    return jnp.mean(jnp.linalg.norm(_apply(A, p) - _apply(B, p), axis=-1))


@torch_compat
def add_metric(model, T_pred, T_gt) -> float:
    """Hinterstoisser ADD: ``mean_i ||T_pred x_i - T_gt x_i||`` over the model points ``x_i``.

    ``model`` is a ``Gaussians`` (its means), a ``Frame`` point cloud or an ``(N, 3)`` array;
    returned in the model's units. The metric for asymmetric objects.
    """
    return float(_add(*_metric_inputs(model, T_pred, T_gt)))


@partial(jax.jit, static_argnames=("chunk",))
def _adds(p, A, B, chunk: int = 256):
    x, y = _apply(A, p), _apply(B, p)
    n = x.shape[0]
    pad = (-n) % chunk
    xs = jnp.pad(x, ((0, pad), (0, 0))).reshape(-1, chunk, 3)
    d2 = lax.map(lambda q: _nn_dist2(q, y), xs).reshape(-1)[:n]
    return jnp.mean(jnp.sqrt(d2))


@torch_compat
def adds_metric(model, T_pred, T_gt, *, max_pts=4000) -> float:
    """ADD-S: ``mean_i min_j ||T_pred x_i - T_gt x_j||`` (closest-point ADD, symmetric objects).

    Both sides use the model points deterministically strided to at most ``max_pts`` (every
    ``ceil(N / max_pts)``-th point), which bounds the exact brute-force ``max_pts^2`` distance
    scan. A rotation about a symmetry axis is not penalised. Returned in model units.
    """
    if isinstance(max_pts, bool) or not isinstance(max_pts, (int, np.integer)) or max_pts < 1:
        raise ValueError(f"max_pts: expected an int >= 1, got {max_pts!r}")
    p, A, B = _metric_inputs(model, T_pred, T_gt)
    return float(_adds(p[:: max(1, math.ceil(p.shape[0] / int(max_pts)))], A, B))


@torch_compat
def add_auc(errors, *, max_threshold=0.1, n_steps=1000) -> float:
    """Area under the ADD / ADD-S accuracy-threshold curve (the YCB-Video AUC), in ``[0, 1]``.

    Sweeps ``n_steps`` thresholds ``d`` evenly from 0 to ``max_threshold`` (default 0.1 = 10 cm
    in metres, the YCB-Video convention), takes the fraction of poses with error ``<= d`` at each,
    and returns the trapezoidal area under that curve divided by ``max_threshold`` (x100 gives the
    usual reported AUC). ``inf`` errors count as failures.

    Raises:
        ValueError: empty, non-1-D, negative or NaN ``errors``; ``max_threshold <= 0``;
            ``n_steps < 2``.
    """
    e = np.asarray(errors, np.float64).reshape(-1) if np.ndim(errors) <= 1 else None
    if e is None or e.size == 0:
        raise ValueError(f"errors: expected a non-empty 1-D sequence, got shape {np.shape(errors)}")
    if np.isnan(e).any() or (e < 0).any():
        raise ValueError("errors: must be >= 0 and not NaN (use inf for a failed pose)")
    thr = float(max_threshold)
    if not (np.isfinite(thr) and thr > 0):
        raise ValueError(f"max_threshold: expected a finite value > 0, got {max_threshold!r}")
    if isinstance(n_steps, bool) or not isinstance(n_steps, (int, np.integer)) or n_steps < 2:
        raise ValueError(f"n_steps: expected an int >= 2, got {n_steps!r}")
    d = np.linspace(0.0, thr, int(n_steps))
    acc = (np.sort(e)[None, :] <= d[:, None]).mean(-1)
    return float(np.trapezoid(acc, d) / thr)
