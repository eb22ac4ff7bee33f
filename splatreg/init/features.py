"""Feature-based registration: FPFH + batched RANSAC seeds and the partial-overlap registrar.

Every entry point returns ``(T, info)``: ``T`` a float64 NumPy ``(4, 4)`` ``[[s R, t], [0, 1]]``
mapping SOURCE points into the TARGET frame (the convention of :func:`splatreg.pipelines.register.register`),
``info`` plain-Python diagnostics.

* :func:`feature_align` ``mode="fast"`` (``register(init="fast")``): FPFH descriptors on
  voxel keypoints, ratio-test mutual-NN correspondences, one batched RANSAC call and a few
  overlap-aware ICP steps on the keypoints (``polish_iters``: 8 here; under
  ``register(init="fast")``, whose LM refines the seed next, 2 for sources over 24k rows and
  none below; ``0`` returns the refitted RANSAC winner with ``fitness`` ``None``). It returns
  only the SEED for the LM. When the descriptors cannot be computed or RANSAC finds no
  consensus it raises
  :class:`FeaturesUnavailable`, so ``register`` can fall back to ``"global"``, then identity.
* :func:`feature_align` ``mode="features"`` (``register(init="features")``): the complete
  partial-overlap registrar. The ``n_seeds`` best distinct RANSAC hypotheses, plus (when the
  descriptors are not discriminative, or ``sweep=True``) the best distinct poses of a
  super-Fibonacci basin sweep of overlap-aware ICP, are refined by the overlap-aware
  point-to-plane ICP of :mod:`splatreg.init.overlap_icp` and scored by their truncated overlap
  RMS. The best is returned with honest diagnostics (below).
* :func:`robust_feature_align` (``init="robust"``): Open3D's FPFH + RANSAC (seeded, on the same
  auto-sized voxels) as the first seed, joined by the distinct hypotheses of our own FPFH +
  RANSAC, all refined, scored and diagnosed together like ``"features"`` (a lone Open3D pose
  could not be tested against anything, and on partial overlaps it can sit in a wrong basin).
* :func:`learned_feature_align` (``init="learned"``): a learned correspondence model
  (:class:`CorrespondenceModel`) supplies correspondences for the same RANSAC + refine. The
  reference's pretrained GeoTransformer weights cannot be shipped or fetched, so without a
  ``model`` it falls back to ``"robust"`` (then identity) with a logged note.

**Frames and scale.** Both clouds are centred on their centroids; SE(3) divides both by the
target's RMS radius (one metric unit), Sim(3) divides each by its OWN RMS radius, so voxels and
feature radii see the same object size at any scale; the ratio of the radii is the scale prior
(``info["feature"]["scale_prior"]``, which assumes comparable coverage) and Umeyama RANSAC plus
the scale-solving refine recover the rest. The voxel (``voxel=None``) is chosen so that the
target has about ``n_keypoints`` keypoints (default: a quarter of its points, at most 1351);
FPFH uses radius ``5 voxel`` (at most 100 neighbours: a host k-d tree query, or an exact
on-device scan when traced), normals ``12``-NN PCA
(:func:`splatreg.geometry.normals.estimate_anchor_normals`), RANSAC inlier distance
``1.5 voxel``. The two clouds' normals and descriptors are computed in parallel threads.
Keypoint clouds are padded to a few bucket sizes (one compiled program each);
the internals live in :mod:`splatreg.init.keypoints` (inputs, keypoints),
:mod:`splatreg.init.stages` (matching, RANSAC, sweep, refine, decision) and
:mod:`splatreg.init.overlap_icp` (batched overlap-aware ICP kernels and their lookup grid).

**Diagnostics** (``"features"`` / ``"robust"`` / ``"learned"``): ``info["ambiguous"]`` is set
when the best distinct runner-up (rotation more than ``gap_deg`` away, or translation more than
``gap_trans`` RMS radii) scores within ``ambiguity_ratio`` of the winner, or when the winner
covers less than ``min_fitness`` of the smaller cloud; ``info["confidence"]`` in ``[0, 1]`` is
the score margin ``1 - best / runner_up`` times the overlap fitness; ``info["feature"]`` holds the
keypoint, correspondence and inlier counts. A pose the geometry cannot pin down (a symmetric
object, a crop that removed the disambiguating part) comes back flagged, never as a confident
answer. Every path decides among several distinct hypotheses; where only one exists (no
descriptor consensus of our own, or ``n_seeds=1``), ``sweep="auto"`` adds the basin sweep so
the runner-up test has alternatives to read.
"""

from __future__ import annotations

import logging
import time
from typing import Protocol

import jax
import numpy as np

from splatreg.core import lie
from splatreg.init.keypoints import (
    _FPFH_MAX_NN, _FPFH_RADIUS, FeaturesUnavailable, _as_points, _prepare,
    voxel_downsample,  # noqa: F401  (re-exported)
)
from splatreg.init.stages import (
    _INLIER, _cat, _coarse, _fast, _features, _from_seeds, _learned, _poses_from_matrix,
    _ransac_seeds,
)
from splatreg.core.torch_compat import torch_compat

__all__ = [
    "FeaturesUnavailable", "CorrespondenceModel", "feature_align", "fast_init",
    "robust_feature_align", "robust_or_identity", "learned_feature_align", "voxel_downsample",
]

log = logging.getLogger("splatreg")

_MODES = ("fast", "features")
_TRANSFORMS = ("se3", "sim3")


class CorrespondenceModel(Protocol):
    """The seam for a learned correspondence model (``init="learned"``).

    ``model(target_points, source_points)`` gets two float32 ``(N, 3)`` NumPy clouds (normalised
    as in the module docstring) and returns ``(src_idx, tgt_idx, weights)``: ``(C,)`` integer
    rows of each cloud that correspond and ``(C,)`` non-negative confidences.
    """

    def __call__(self, target_points: np.ndarray, source_points: np.ndarray) -> tuple: ...


def _check(transform, mode=None):
    if transform not in _TRANSFORMS:
        raise ValueError(f"transform: expected one of {_TRANSFORMS}, got {transform!r}")
    if mode is not None and mode not in _MODES:
        raise ValueError(f"mode: expected one of {_MODES}, got {mode!r}")


def _key(seed):
    if isinstance(seed, (bool, np.bool_)) or seed is None:
        raise ValueError(f"seed: expected an int or a JAX PRNG key, got {seed!r}")
    if isinstance(seed, (int, np.integer)):
        return jax.random.key(int(seed))
    return seed



# --------------------------------------------------------------------------- entry points


@torch_compat
def feature_align(target, source, *, transform: str = "se3", mode: str = "fast", seed=0,
                  voxel: float | None = None, n_keypoints: int | None = None, ratio: float = 0.9,
                  n_hypotheses: int = 4096, n_draw: int = 16384, edge_tol: float = 0.1,
                  polish_iters: int = 8, sweep="auto", sweep_rotations: int = 64,
                  sweep_iters: int = 12, sweep_keep: int = 8, n_seeds: int = 8,
                  refine_iters: int = 24, gap_deg: float = 10.0, gap_trans: float = 0.1,
                  ambiguity_ratio: float = 1.1, min_fitness: float = 0.5):
    """FPFH + batched-RANSAC registration of ``source`` onto ``target`` (module docstring).

    Args:
        target, source: ``Gaussians`` (means), ``Frame`` (point_cloud) or ``(N, 3)`` float arrays.
        transform: ``"se3"`` or ``"sim3"`` (scale from the RMS-radius prior, Umeyama RANSAC and
            the scale-solving refine).
        mode: ``"fast"`` (the LM seed) or ``"features"`` (the partial-overlap registrar).
        seed: int or JAX PRNG key; the same inputs and seed give a bit-identical result.
        voxel: keypoint voxel in target units; ``None`` sizes it for ``n_keypoints``.
        n_keypoints: target keypoints of the auto voxel; ``None``: about a quarter of the
            target's points, at most 1351 (88 % of a padded size, see ``_default_keypoints``).
        ratio: Lowe ratio of the descriptor matches (relaxed to mutual-NN if too few pass).
        n_hypotheses, n_draw: RANSAC hypotheses scored / samples drawn for the prefilter.
        edge_tol: edge-length consistency tolerance of the prefilter.
        polish_iters: overlap-aware ICP steps on the ``"fast"`` seed (``0``: none, and no
            overlap score: ``info["feature"]["fitness"]`` is ``None``).
        sweep: ``"features"`` basin sweep: ``"auto"`` (only when the feature result is ambiguous,
            poorly overlapping or unavailable), ``True`` or ``False``.
        sweep_rotations, sweep_iters, sweep_keep: super-Fibonacci candidates, their ICP steps,
            and how many distinct ones are refined.
        n_seeds: distinct RANSAC hypotheses refined in ``"features"`` mode.
        refine_iters: overlap-aware ICP steps per refined seed.
        gap_deg, gap_trans: a runner-up is distinct beyond this rotation (deg) or translation
            (target RMS radii).
        ambiguity_ratio, min_fitness: the ambiguity test (module docstring).

    Returns ``(T, info)``: ``T`` the ``(4, 4)`` source-to-target transform as a float64
    ``numpy`` array (as every ``splatreg.init`` registrar); ``info["feature"]`` has
    ``n_keypoints`` (target, source), ``n_correspondences``, ``inliers``, ``inlier_ratio``,
    ``hypotheses_passed``, ``voxel`` (target units), ``scale_prior``, ``fitness``; ``"features"``
    adds ``ambiguous``, ``confidence``, ``score`` / ``runner_up_score`` (target units),
    ``rotation_gap_deg``, ``overlap`` (matched fraction of target, source) and ``path``.

    Raises:
        ValueError: malformed clouds or options.
        FeaturesUnavailable: ``mode="fast"`` without usable descriptors or RANSAC consensus.
    """
    _check(transform, mode)
    t0 = time.perf_counter()
    opts = _options(sweep, sweep_rotations=sweep_rotations, sweep_iters=sweep_iters,
                    sweep_keep=sweep_keep, n_seeds=n_seeds, refine_iters=refine_iters,
                    gap_deg=gap_deg,
                    gap_trans=gap_trans, ambiguity_ratio=ambiguity_ratio,
                    min_fitness=min_fitness)
    fr, v, _, _, kt, ks = _prepare(target, source, transform, voxel, n_keypoints)
    with_scale = transform == "sim3"
    args = dict(with_scale=with_scale, ratio=float(ratio), n_hypotheses=int(n_hypotheses),
                n_draw=int(n_draw), edge_tol=float(edge_tol))
    if mode == "fast":
        coarse = _coarse(ks, kt, v, _key(seed), **args)
        T, info = _fast(coarse, ks, kt, v, fr, int(polish_iters), with_scale)
    else:
        T, info = _features(ks, kt, v, fr, _key(seed), args, opts)
    info["feature"].update(voxel=v * fr.Lt, scale_prior=fr.Lt / fr.Ls)
    info.update(mode=mode, scale=lie.host_scale(T),
                time_s=time.perf_counter() - t0)
    return T, info


_DECISION_DEFAULTS = dict(sweep_rotations=64, sweep_iters=12, sweep_keep=8, n_seeds=8,
                          refine_iters=24,
                          gap_deg=10.0, gap_trans=0.1, ambiguity_ratio=1.1, min_fitness=0.5)


def _options(sweep, **kw) -> dict:
    """Validated refine / sweep / decision options (defaults for the ones not given)."""
    if not (sweep == "auto" or isinstance(sweep, (bool, np.bool_))):
        raise ValueError(f"sweep: expected 'auto', True or False, got {sweep!r}")
    unknown = set(kw) - set(_DECISION_DEFAULTS)
    if unknown:
        raise TypeError(f"unexpected option(s) {sorted(unknown)}; valid: "
                        f"{sorted(_DECISION_DEFAULTS)}")
    opts = dict(_DECISION_DEFAULTS, **kw)
    for k in ("sweep_rotations", "sweep_iters", "sweep_keep", "n_seeds", "refine_iters"):
        if int(opts[k]) < 1:
            raise ValueError(f"{k}: expected a positive integer, got {opts[k]!r}")
        opts[k] = int(opts[k])
    for k in ("gap_deg", "gap_trans", "ambiguity_ratio", "min_fitness"):
        opts[k] = float(opts[k])
    if opts["ambiguity_ratio"] < 1.0:
        raise ValueError(f"ambiguity_ratio: expected >= 1, got {opts['ambiguity_ratio']}")
    return dict(opts, sweep=sweep if sweep == "auto" else bool(sweep))


def fast_init(target, source, *, transform: str = "se3", seed=0, voxel=None, **kwargs):
    """``feature_align(..., mode="fast")``: the ``register(init="fast")`` seed."""
    return feature_align(target, source, transform=transform, mode="fast", seed=seed,
                         voxel=voxel, **kwargs)


# --------------------------------------------------------------------------- robust / learned


def _open3d(what: str):
    try:
        import open3d as o3d
    except ImportError as e:
        raise ImportError(f'{what} needs Open3D, an optional extra: pip install '
                          f'"splatreg[open3d]" ({e})') from e
    return o3d


def _open3d_seed(o3d, tn, sn, v: float, seed: int, with_scale: bool):
    """Open3D FPFH + RANSAC (seeded) between the normalised clouds; ``(T, stats)``."""
    reg = o3d.pipelines.registration

    def describe(x):
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(x, np.float64)))
        pc = pc.voxel_down_sample(v)
        pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * v, max_nn=30))
        f = reg.compute_fpfh_feature(pc, o3d.geometry.KDTreeSearchParamHybrid(
            radius=_FPFH_RADIUS * v, max_nn=_FPFH_MAX_NN))
        return pc, f

    (pt, ft), (ps, fs) = describe(tn), describe(sn)
    o3d.utility.random.seed(int(seed))
    res = reg.registration_ransac_based_on_feature_matching(
        ps, pt, fs, ft, True, _INLIER * v, reg.TransformationEstimationPointToPoint(with_scale),
        3, [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
            reg.CorrespondenceCheckerBasedOnDistance(_INLIER * v)],
        reg.RANSACConvergenceCriteria(100000, 0.999))
    T = np.asarray(res.transformation, np.float64)
    if not np.isfinite(T).all() or not np.linalg.det(T[:3, :3]) > 0:
        raise FeaturesUnavailable("Open3D RANSAC returned no valid transform")
    return T, dict(open3d_fitness=float(res.fitness), open3d_inlier_rmse=float(res.inlier_rmse),
                   open3d_correspondences=len(res.correspondence_set),
                   open3d_keypoints=(len(pt.points), len(ps.points)))


_RANSAC_DEFAULTS = dict(ratio=0.9, n_hypotheses=4096, n_draw=16384, edge_tol=0.1)


def _robust_seeds(o3d, prep, seed: int, with_scale: bool, opts: dict):
    """The hypotheses of ``init="robust"``: Open3D's RANSAC transform first, then the refitted
    winner and distinct runners-up of our own FPFH + batched RANSAC (``n_seeds`` in all), so the
    decision has alternatives to test the Open3D pose against. Either source may be missing
    (``None`` when both are); ``(seeds, stats)``."""
    fr, v, tn, sn, kt, ks = prep
    parts, stats, notes = [], {}, []
    try:
        T0, o3d_stats = _open3d_seed(o3d, tn, sn, v, seed, with_scale)
        parts.append(_poses_from_matrix(T0))
        stats.update(o3d_stats)
    except FeaturesUnavailable as e:
        notes.append(str(e))
    try:
        coarse = _coarse(ks, kt, v, _key(seed), with_scale=with_scale, **_RANSAC_DEFAULTS)
        parts.append(_ransac_seeds(coarse, opts))
        stats.update(coarse.stats)
    except FeaturesUnavailable as e:
        stats.update(e.stats)
        notes.append(str(e))
    if notes:
        stats["note"] = "; ".join(notes)
    if not parts:
        return None, stats
    return _cat(*parts).take(np.arange(min(opts["n_seeds"], sum(p.s.size for p in parts)))), stats


@torch_compat
def robust_feature_align(target, source, *, transform: str = "se3", seed: int = 0,
                         voxel: float | None = None, n_keypoints: int | None = None, sweep="auto",
                         **options):
    """``init="robust"``: Open3D FPFH + RANSAC seed, then the overlap-aware refine (+ Sim(3)).

    Both clouds are normalised as in the module docstring (each by its own RMS radius for
    ``"sim3"``, so Open3D's fixed-radius voxels and features see the same object size whatever
    the scale), auto-voxelled for ``n_keypoints`` target keypoints, and matched by Open3D's
    ``registration_ransac_based_on_feature_matching`` (mutual filter, edge-length 0.9 and
    distance checkers, 100k iterations; seeded with ``o3d.utility.random.seed(seed)``; Open3D
    runs RANSAC multi-threaded, so unlike ``"fast"`` / ``"features"`` repeats may differ
    slightly). Its transform is the first of ``n_seeds`` hypotheses; the others are the refitted
    winner and distinct runners-up of our own FPFH + batched RANSAC (``feature_align``'s
    defaults, same ``seed``). All of them go through the refine and the winner / runner-up
    decision of ``feature_align(mode="features")``, so an Open3D pose in a wrong basin either
    loses to a better-overlapping one or comes back ``ambiguous`` (``options``:
    ``n_seeds``, ``refine_iters``, ``gap_deg``, ``gap_trans``, ``ambiguity_ratio``,
    ``min_fitness``, ``sweep_*``). If either source yields nothing the other one seeds alone
    (``info["feature"]["note"]`` says why); a single hypothesis, or none, brings in the basin
    sweep under ``sweep="auto"``.

    Returns ``(T, info)`` like :func:`feature_align`, ``info["path"] = "robust"`` (or
    ``"robust+sweep"``); ``info["feature"]`` has our descriptor counts (as ``"features"``) and
    Open3D's ``open3d_fitness``, ``open3d_inlier_rmse``, ``open3d_correspondences`` and
    ``open3d_keypoints`` (target, source).

    Raises:
        ImportError: Open3D is not installed (``pip install "splatreg[open3d]"``).
        ValueError: malformed clouds or options.
    """
    _check(transform)
    o3d = _open3d('init="robust"')
    t0 = time.perf_counter()
    opts = _options(sweep, **options)
    prep = _prepare(target, source, transform, voxel, n_keypoints)
    fr, v, _, _, kt, ks = prep
    with_scale = transform == "sim3"
    seeds, stats = _robust_seeds(o3d, prep, seed, with_scale, opts)
    T, info = _from_seeds(seeds, ks, kt, v, fr, opts, with_scale, "robust")
    info["feature"] = dict(stats, **info["feature"], voxel=v * fr.Lt, scale_prior=fr.Lt / fr.Ls)
    info.update(scale=lie.host_scale(T), time_s=time.perf_counter() - t0)
    return T, info


def robust_or_identity(target, source, *, transform: str = "se3", **kwargs):
    """``register(init="robust")``'s guarded form of :func:`robust_feature_align`.

    Without Open3D it logs a note and returns the identity with ``info["fallback"] =
    "identity"``, ``info["fallback_reason"]`` (the ImportError's message), ``ambiguous=True``
    and ``confidence=0`` -- the API reference's "fall back to identity with a logged note", never
    a silent answer. Other errors propagate.
    """
    _check(transform)
    try:
        return robust_feature_align(target, source, transform=transform, **kwargs)
    except ImportError as e:
        log.warning("init='robust': %s; falling back to the identity", e)
        return np.eye(4), dict(path="identity", fallback="identity", fallback_reason=str(e),
                               ambiguous=True, confidence=0.0, feature={})


@torch_compat
def learned_feature_align(target, source, *, transform: str = "se3", seed=0,
                          voxel: float | None = None, model: CorrespondenceModel | None = None,
                          n_keypoints: int | None = None, sweep="auto", n_hypotheses: int = 4096,
                          n_draw: int = 16384, edge_tol: float = 0.1, **options):
    """``init="learned"``: correspondences from a learned model, batched RANSAC, the refine.

    ``model`` is any :class:`CorrespondenceModel` (the seam: wrap GeoTransformer, a JAX or torch
    network, ...). It receives both normalised clouds (module docstring) and its weighted
    matches feed :func:`splatreg.init.ransac.ransac_hypotheses`; the refitted winner and the distinct
    runners-up (``n_seeds`` in all) seed the same refine and diagnostics as
    ``feature_align(mode="features")`` (``options`` as there).

    The reference's default, pretrained GeoTransformer 3DMatch weights, cannot be shipped or
    downloaded here, so with ``model=None`` this logs a note and falls back to
    :func:`robust_feature_align` (``info["path"]`` says ``"robust"``), and, when Open3D is
    missing too, to the identity with ``info["path"] = "identity"``, ``ambiguous=True`` and
    ``confidence=0`` (never a silent answer). ``info["learned_note"]`` says why.

    Raises:
        ValueError: malformed clouds, options, or model output.
        FeaturesUnavailable: a model was given but yielded fewer than 3 correspondences.
    """
    _check(transform)
    t0 = time.perf_counter()
    opts = _options(sweep, **options)
    _as_points(target, "target"), _as_points(source, "source")  # bad input fails on every path
    with_scale = transform == "sim3"
    if model is not None:
        prep = _prepare(target, source, transform, voxel, n_keypoints, describe=False)
        args = dict(edge_tol=float(edge_tol), n_draw=int(n_draw), n_hypotheses=int(n_hypotheses))
        T, info = _learned(model, prep, _key(seed), opts, with_scale, args)
        info["feature"].update(voxel=prep.voxel * prep.fr.Lt,
                               scale_prior=prep.fr.Lt / prep.fr.Ls)
    else:
        note = ("no learned correspondence model available (the pretrained GeoTransformer "
                "weights cannot be fetched); falling back to init='robust'")
        log.info("init='learned': %s", note)
        try:
            T, info = robust_feature_align(target, source, transform=transform,
                                           seed=int(seed) if isinstance(seed, int) else 0,
                                           voxel=voxel, n_keypoints=n_keypoints, sweep=sweep,
                                           **options)
        except ImportError as e:
            note += f"; {e}; returning the identity"
            log.warning("init='learned': %s", note)
            T = np.eye(4)
            info = dict(path="identity", ambiguous=True, confidence=0.0, feature={})
        info["learned_note"] = note
    info.update(scale=lie.host_scale(T), time_s=time.perf_counter() - t0)
    return T, info
