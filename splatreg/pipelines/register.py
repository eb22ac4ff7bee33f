"""The documented shell: :func:`register`, :func:`merge`, :class:`Tracker`, :func:`track`.

One call = validation, quality resolution, the init path, conditioning (re-centre, rescale,
bucket-pad with masks) and one compiled solve; the result is mapped back to the caller's frames
and packaged as a :class:`~splatreg.core.types.RegisterResult`.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time

import jax.numpy as jnp
import numpy as np

from splatreg.core import lie
from splatreg.core import conditioning as cond
from splatreg.core.device import to_device
from splatreg.residuals.rescale import rescale_residual
from splatreg.core.types import Frame, Gaussians, RegisterResult, concat_gaussians, validate_gaussians
from splatreg.core.types import validate_transform
from splatreg.core.validation import INIT_MODES, check_option, flag_degenerate
from splatreg.core.validation import is_point_array, points_as_gaussians
from splatreg.quality import QualityConfig, resolve_quality
from splatreg.pipelines.colour_check import flag_colour_mismatch
from splatreg.pipelines.pyramid import levels, seed_pose
from splatreg.pipelines.steps import (
    COLD_LAMBDA, INITS, check_choice, exact_similarity, initial_pose, package, runner_up,
    second_opinion,
)
from splatreg.core.torch_compat import torch_compat

__all__ = ["register", "merge", "Tracker", "track", "apply_transform", "default_residuals"]

log = logging.getLogger("splatreg")

_TRACK_SDF_K = 16  # track()'s truncated SDF: nearest anchors per query, then cut at 3 sigma


def apply_transform(g, T, scale=1.0):
    """Bake ``T`` into a splat (re-exported from :func:`splatreg.geometry.transform.apply_transform`)."""
    from splatreg.geometry.transform import apply_transform as _apply

    return _apply(g, T, scale=scale)


def default_residuals(target: Gaussians, q: QualityConfig):
    """The default set ``[ICP(point_to_plane=True, robust=Truncated())]``.

    Point-to-plane ICP whose rows are cut by a truncated least-squares kernel with its
    correspondence distance re-estimated from the data at every linearisation point
    (:class:`~splatreg.residuals.robust.Truncated`: the trimmed-ICP overlap estimate), so
    source rows with no counterpart in the target (partial overlap, outliers) stop pulling
    without a user-set distance. ``info["overlap_estimate"]`` is the fraction it kept and
    ``info["correspondence_distance"]`` the distance it cut at (caller's units). ``n_points``
    comes from the quality policy; ``target`` is unused (kept for the documented signature).

    Point-to-plane rather than point-to-point, and without the reference's Gaussian-SDF term:
    on partial real scans and on full-overlap synthetic pairs it is both more accurate and
    several times faster (the numbers are in the README's results).
    """
    from splatreg.residuals import ICP, Truncated

    return [ICP(point_to_plane=True, weight=1.0, robust=Truncated(), n_points=q.n_points)]


def _shape_note(x) -> str:
    return f" of shape {tuple(x.shape)}" if hasattr(x, "shape") else ""


def _validate_pair(target, source, residuals, check_target=True):
    if check_target and (residuals is None or isinstance(target, Gaussians)):
        validate_gaussians(target, "target", require_nonempty=residuals is None)
    if isinstance(source, Gaussians):
        validate_gaussians(source, "source", require_nonempty=True)
    elif not isinstance(source, Frame):
        raise ValueError(f"source: expected a Gaussians, a Frame or an (N, 3) point array, got "
                         f"{type(source).__name__}{_shape_note(source)}")


class _TargetState:
    """A target conditioned once for many solves (:class:`Tracker`, or a solve whose target is
    prepared in a thread): its normalised, bucket-padded copy and validity mask."""

    def __init__(self, target):
        self.c_t, self.L = cond.target_frame(target)
        self.normalized = cond.normalize(target, self.c_t, self.L)
        self.tn, self.tmask = cond.pad_cloud(self.normalized)

    def frame(self):
        """``(c_t, L, normalised target)`` for :func:`~splatreg.core.conditioning.condition_pair`."""
        return self.c_t, self.L, self.normalized

    def prepare(self, residuals, q):
        """The :class:`~splatreg.residuals.target.PreparedTarget` of the conditioned target for
        ``residuals`` (what their solve's terms read of it)."""
        from splatreg.residuals.target import prepare_target
        from splatreg.solvers.base import target_needs

        return prepare_target(self.tn, target_needs(residuals, q), target_mask=self.tmask)


class _Prefetch:
    """A solve's :class:`~splatreg.residuals.target.PreparedTarget` (k-NN lists, index, hop
    graph, normals) built in a background thread while the caller computes the initial pose,
    then handed over by :meth:`result`. The host k-NN search releases the GIL, so on a machine
    with a spare core it costs almost nothing next to a feature / global init. A failure here
    hands over ``None``: the solve then prepares (and reports) the target itself."""

    def __init__(self, tstate, residuals, q):
        self._out = None
        self._thread = threading.Thread(target=self._run, args=(tstate, residuals, q),
                                        name="splatreg-target-prefetch", daemon=True)
        self._thread.start()

    def _run(self, tstate, residuals, q):
        try:
            self._out = tstate.prepare(residuals, q)
        except Exception as e:  # noqa: BLE001 -- the solve prepares again and raises there
            log.debug("target prefetch failed (%s); the solve prepares the target itself", e)

    def result(self):
        """The prepared target, once the thread has finished (``None`` if it failed)."""
        self._thread.join()
        return self._out


def _solve(residuals, cp: cond.Conditioned, Tn0, *, transform, backend, max_iters, q,
           tstate=None, prepared=None, warm=False):
    """The LM between the conditioned clouds ``cp`` (bucket-padded here; a ``tstate``'s target
    is padded already) from ``Tn0``; ``(pose, info)`` in the normalised frame."""
    from splatreg.solvers import solve

    if tstate is None:
        tn, tmask, sn, smask = cond.pad_pair(cp.target, cp.source)
    else:  # a target conditioned and padded ahead (Tracker): the source pads on its own
        tn, tmask = tstate.tn, tstate.tmask
        sn, smask = cond.pad_cloud(cp.source)
    scaled = [rescale_residual(r, cp.norm) for r in residuals]
    dt = tn.means.dtype if isinstance(tn, Gaussians) else np.dtype(np.float32)
    # from a cold start the builtin LM first solves on a strided source sample (coarse to fine)
    # and damps its first steps (steps.COLD_LAMBDA)
    options = {"coarse": "auto", "lambda_init": COLD_LAMBDA} \
        if backend == "builtin" and not warm else {}
    Tn, info = solve(scaled, tn, sn, to_device(Tn0, dt), transform=transform,
                     backend=backend, max_iters=max_iters, quality=q, target_mask=tmask,
                     source_mask=smask, prepared_target=prepared, **options)
    return np.asarray(Tn, np.float64), info


@torch_compat
def register(target, source, *, residuals=None, init=None, transform="se3", backend="builtin",
             max_iters=None, quality="full", refine=None, refine_kwargs=None):
    """Register ``source`` onto ``target``; returns a :class:`RegisterResult`.

    Parameters follow the API reference. ``T`` maps source points into the target frame
    (``[[s R, t], [0, 1]]`` for ``transform="sim3"``, with ``scale = s``; SE(3) otherwise).
    ``init``: ``None`` (identity), a 4x4, or ``"global"`` / ``"fast"`` / ``"features"`` /
    ``"robust"`` / ``"learned"``. The default residuals reject source rows with no counterpart
    (:func:`default_residuals`), so ``init=T0`` or ``init="fast"`` on a partial overlap needs no
    residual list. The API reference returns the ``"features"`` / ``"robust"`` / ``"learned"``
    registration directly under the default residuals because its defaults assume full overlap;
    these defaults do not, so here the LM polishes that registration like any seed and its
    stop tests decide ``converged``, which is also False when the registrar found the pose
    ``ambiguous``. When both splats carry colour, a pose whose aligned Gaussians' colours
    correlate clearly less than the target's own neighbours' is not converged either
    (:mod:`splatreg.pipelines.colour_check`; ``info["colour_mismatch"]``).
    ``refine="photometric"`` runs the opt-in photometric stage afterwards.

    The solve runs on re-centred, rescaled, bucket-padded copies of both clouds, so large offsets
    and unusual units are handled and similar sizes reuse one compiled program. With the builtin
    backend and 16k or more source samples it runs coarse to fine (a strided sample of >= 2048
    rows first, then every row: ``info["coarse_iters"]`` / ``info["coarse_stride"]``), except
    after a feature seed (``"fast"`` / ``"features"`` / ``"robust"`` / ``"learned"`` without a
    fallback), which already lies within a fraction of a keypoint voxel;
    ``info["n_iters"]`` counts the full-size iterations. A pair with 49,152 or more Gaussians in
    a cloud (and only ICP / SDF terms) is first solved on thinned copies, 24,576 rows a cloud,
    then 4x more per level, each level and the full solve starting at the last one's pose
    (:mod:`splatreg.pipelines.pyramid`; ``info["pyramid"]``: one record per level). Fixed
    robust scales and length fields of ``ICP`` / ``SDF`` are in the caller's units (rescaled
    with the clouds). After a string ``init`` the solve's target preparation (k-NN lists,
    spatial index, normals) runs in a background thread while the init computes the seed, so it
    is mostly hidden on a machine with a spare core; the result is the same.

    ``target`` / ``source`` may also be plain ``(N, 3)`` point arrays: a point cloud becomes
    isotropic Gaussians of radius half its median point spacing
    (:func:`splatreg.core.validation.points_as_gaussians`). Torch tensors in give torch
    tensors out (:mod:`splatreg.core.torch_compat`). A pose the data cannot determine (a cloud of
    fewer than 3 distinct or of collinear points, a rank-deficient normal matrix at the
    solution) comes back with ``converged=False`` and ``info["degenerate"]`` saying why
    (:func:`splatreg.core.validation.degenerate_reason`).

    Raises:
        ValueError: bad inputs, ``transform``, ``init``, ``quality``, ``backend`` or ``max_iters``.
        NotImplementedError: ``backend="gtsam"``.
    """
    target = _as_cloud(target, "target", like=source)
    source = _as_cloud(source, "source", like=target)
    if isinstance(init, str):
        check_option(init, "init", INIT_MODES)
    _check_backend_name(backend)
    res = _register(target, source, residuals=residuals, init=init, transform=transform,
                    backend=backend, max_iters=max_iters, quality=quality, refine=refine,
                    refine_kwargs=refine_kwargs)
    return flag_degenerate(res, target, source)


def _check_backend_name(backend) -> None:
    """``backend`` checked before any work: a ValueError naming the choices for an unknown
    name (the solver itself raises for the recognised engines it cannot run)."""
    from splatreg.solvers import BACKENDS

    known = BACKENDS + ("pypose", "theseus", "gtsam")
    if not (isinstance(backend, str) and backend.strip().lower() in known):
        check_option(backend, "backend", BACKENDS)


def _as_cloud(x, name, like=None):
    """A plain ``(N, 3)`` point array as a splat of isotropic Gaussians (in the dtype of the
    means of ``like`` when that is a splat, so a point array meets a splat in one dtype);
    anything else as is."""
    if not is_point_array(x):
        return x
    return points_as_gaussians(x, name, like.means.dtype if isinstance(like, Gaussians) else None)


def _register(target, source, *, residuals, init, transform, backend="builtin", max_iters,
              quality, refine=None, refine_kwargs=None, tstate=None, prepared=None, warm=False):
    """:func:`register`; ``tstate`` (a :class:`_TargetState`, target already validated) reuses
    a conditioned target and ``prepared`` its
    :class:`~splatreg.residuals.target.PreparedTarget`; ``warm`` marks a warm start (no coarse
    stage)."""
    t0 = time.perf_counter()
    check_choice(transform, "transform", ("se3", "sim3"))
    if refine is not None:
        check_choice(refine, "refine", ("photometric",))
        from splatreg.pipelines.photometric_refine import validate_refine_inputs

        validate_refine_inputs(target, source, refine_kwargs)  # fail before the solve
    _validate_pair(target, source, residuals, check_target=tstate is None)
    q = quality if isinstance(quality, QualityConfig) else resolve_quality(
        quality, target_anchors=_count(target), source_anchors=_count(source))
    # a solve after a string init: its target preparation runs in a thread during the init
    ahead = tstate is None and isinstance(init, str) and init in INITS
    if ahead:
        tstate = _TargetState(target)
    cp = cond.condition_pair(target, source, None if tstate is None else tstate.frame())
    norm = cp.norm
    res_list = residuals if residuals is not None else default_residuals(target, q)
    prefetch = _Prefetch(tstate, [rescale_residual(r, norm) for r in res_list], q) \
        if ahead else None
    try:
        Tn0, extra = initial_pose(init, cp, transform)
    finally:
        if prefetch is not None:
            prepared = prefetch.result()
    warm = warm or _feature_seed(extra)
    # a large pair: thinned levels first (splatreg.pipelines.pyramid)
    pyramid = [] if warm or backend != "builtin" else levels(cp, res_list)
    kw = dict(transform=transform, backend=backend, max_iters=max_iters, q=q)

    def solve(T):
        seeded, records = False, None
        if pyramid:
            T, seeded, records = seed_pose(
                lambda lv, T0, w: _solve(res_list, lv, T0, warm=w, **kw), pyramid, T)
        out = _solve(res_list, cp, T, tstate=tstate, prepared=prepared, warm=warm or seeded, **kw)
        if records is not None:
            out[1]["pyramid"] = records
        return out

    Tn, info = solve(Tn0)
    other = runner_up(Tn0, extra) if isinstance(init, str) else None
    if other is not None:  # a narrow init margin: polish the runner-up, keep the better
        Tn, info = second_opinion((Tn, info), solve(other))
    res = _registrar_ambiguity(package(Tn, info, norm, transform, q, extra))
    res = flag_colour_mismatch(res, target, source)
    if refine is not None:
        res = _refine(res, target, source, transform, q, refine_kwargs)
    res.info["timings"] = dict(res.info.get("timings", {}), register_s=time.perf_counter() - t0)
    return res


def _feature_seed(extra) -> bool:
    """Whether the seed came from a feature registrar (no fallback): it lies within a fraction
    of a keypoint voxel, so the solve skips its coarse stage (a strided-sample pre-solve that
    only pays from a rough start: on the bunny pairs it cost 2-5 iterations for nothing)."""
    info = extra.get("init_info") or {}
    return (extra.get("init") in _FEATURE_INITS and "fallback" not in info
            and info.get("path") != "identity")


_FEATURE_INITS = ("fast", "features", "robust", "learned")


def _registrar_ambiguity(res: RegisterResult) -> RegisterResult:
    """``res`` not converged, with ``info["ambiguous"]``, when a feature registrar
    (``"features"`` / ``"robust"`` / ``"learned"``) found its pose ambiguous."""
    fi = res.info.get("init_info") or {}
    if res.info.get("init") not in _REGISTRARS or not fi.get("ambiguous"):
        return res
    info = dict(res.info, ambiguous=True, converged=False)
    return dataclasses.replace(res, converged=False, info=info)


_REGISTRARS = ("features", "robust", "learned")


def _refine(res, target, source, transform, q, refine_kwargs):
    from splatreg.pipelines.photometric_refine import refine_photometric

    kw = dict(refine_kwargs or {})
    kw.setdefault("max_iters", q.refine_iters)
    T, rinfo = refine_photometric(target, source, res.T, transform=transform, **kw)
    T = np.asarray(T, np.float64)
    info = dict(res.info, refine=rinfo)
    s = lie.host_scale(T) if transform == "sim3" else 1.0
    return RegisterResult(T=exact_similarity(T, s), scale=s, converged=res.converged, info=info)


def _count(x):
    if isinstance(x, Gaussians):
        return len(x)
    if isinstance(x, Frame) and x.point_cloud is not None:
        return int(np.shape(x.point_cloud)[0])
    return None


@torch_compat
def merge(gaussians_list, ref=0, *, residuals=None, transform="sim3", init="global", dedupe=True,
          dedupe_method="voxel", voxel=None, knn_radius=None, max_iters=None, quality="full",
          refine=None, refine_kwargs=None, progress=None):
    """Register every splat onto ``gaussians_list[ref]``, bake, concatenate and dedupe.

    See the API reference. ``progress`` is an optional callable ``progress(i, n, result)``
    invoked after each pairwise registration (the CLI uses it for its progress display).
    Entries may be plain ``(N, 3)`` point arrays (point clouds, as in :func:`register`).
    Raises ``ValueError`` on an empty list, an out-of-range ``ref`` or a bad option (``dedupe``,
    ``dedupe_method``, ``transform``, ``init``), naming it and the valid choices.
    """
    from splatreg.pipelines import fuse
    from splatreg.geometry.transform import apply_transform as _apply

    gs = list(gaussians_list)
    if not gs:
        raise ValueError("gaussians_list: empty; merge needs at least one splat")
    if not isinstance(ref, (int, np.integer)) or not -len(gs) <= ref < len(gs):
        raise ValueError(f"ref: index {ref!r} out of range for {len(gs)} splats")
    check_choice(dedupe_method, "dedupe_method", ("voxel", "knn"))
    check_option(dedupe, "dedupe", (True, False))
    check_option(transform, "transform", ("se3", "sim3"))
    if isinstance(init, str):
        check_option(init, "init", INIT_MODES)
    ref = int(ref) % len(gs)
    gs[ref] = _as_cloud(gs[ref], f"gaussians_list[{ref}]")
    gs = [_as_cloud(g, f"gaussians_list[{i}]", like=gs[ref]) for i, g in enumerate(gs)]
    for i, g in enumerate(gs):
        validate_gaussians(g, f"gaussians_list[{i}]")
    out = []
    for i, g in enumerate(gs):
        if i == ref:
            out.append(gs[ref])
            continue
        r = register(gs[ref], g, residuals=residuals, init=init, transform=transform,
                     max_iters=max_iters, quality=quality, refine=refine,
                     refine_kwargs=refine_kwargs)
        out.append(_apply(g, r.T))
        if progress is not None:
            progress(i, len(gs), r)
    fused = concat_gaussians([_match_log_scales(o, gs[ref].log_scales) for o in out])
    if not dedupe or len(gs) == 1:
        return fused
    if dedupe_method == "voxel":
        v = voxel if voxel is not None else fuse.auto_voxel_size(gs[ref])
        return fuse.voxel_dedupe(fused, v)
    rad = knn_radius if knn_radius is not None else fuse.auto_knn_radius(gs[ref])
    return fuse.knn_dedupe(fused, rad, use_index=True)


def _match_log_scales(g: Gaussians, log_scales: bool) -> Gaussians:
    if g.log_scales == log_scales:
        return g
    s = jnp.asarray(g.scales)
    return g.replace(scales=jnp.log(s) if log_scales else jnp.exp(s), log_scales=log_scales)


class Tracker:
    """Stateful pose tracker: fixed target + residuals, warm-started across frames.

    Each :meth:`track` seeds the LM with the previous pose. The target is normalised, padded
    and prepared once: its :class:`~splatreg.residuals.target.PreparedTarget` (spatial index,
    normals, neighbour lists) is built on the first frame and handed to every later frame's
    solve (``tracker.prepared_target``). JAX note:
    the tracker holds Python state (the last pose, the prepared target); the per-frame solve
    itself is the same pure compiled function :func:`register` uses, so frames of similar size
    reuse one compiled program.
    """

    def __init__(self, target, residuals, *, transform="se3", max_iters=None, init=None,
                 quality="full"):
        check_choice(transform, "transform", ("se3", "sim3"))
        if residuals is None or len(list(residuals)) == 0:
            raise ValueError("residuals: Tracker needs a non-empty residual list")
        if isinstance(target, Gaussians):
            validate_gaussians(target, "target")
        self.target = target
        self.residuals = list(residuals)
        self.transform = transform
        self.max_iters = max_iters
        self.quality = quality if isinstance(quality, QualityConfig) else resolve_quality(
            quality, target_anchors=_count(target))
        self._init = None if init is None else np.asarray(validate_transform(np.asarray(init, np.float64), "init"))
        self._pose = None
        self._tstate = _TargetState(target)
        self._prepared = None

    @property
    def prepared_target(self):
        """The :class:`~splatreg.residuals.target.PreparedTarget` every frame's solve reads
        (``None`` before the first :meth:`track`)."""
        return self._prepared

    @property
    def pose(self):
        """The most recent estimated 4x4 pose (``None`` before the first :meth:`track`)."""
        return self._pose

    def reset(self, init=None):
        """Drop the warm start so the next :meth:`track` starts from ``init`` (or identity)."""
        self._init = None if init is None else np.asarray(validate_transform(np.asarray(init, np.float64), "init"))
        self._pose = None

    def track(self, source_or_frame):
        """Estimate the pose of a new source (Gaussians or Frame), warm-started. The result and
        :attr:`pose` are in the caller's framework (torch tensors for a torch source)."""
        start = self._pose if self._pose is not None else self._init
        if self._prepared is None:
            self._prepared = self._tstate.prepare(self.residuals, self.quality)
        res = _track_frame(self, source_or_frame, start)
        self._pose = res.T
        return res


@torch_compat
def _track_frame(tracker: Tracker, source, start):
    """One :meth:`Tracker.track` solve from ``start`` (torch in, torch out)."""
    return _register(tracker.target, source, residuals=tracker.residuals, init=start,
                     transform=tracker.transform, max_iters=tracker.max_iters,
                     quality=tracker.quality, tstate=tracker._tstate,
                     prepared=tracker._prepared, warm=tracker._pose is not None)


@torch_compat
def track(target, source, init, *, residuals=None, transform="se3", max_iters=4,
          trunc_sigmas=3.0, quality="full"):
    """The warm-start fast path: a few LM iterations from ``init``, no global search.

    With ``residuals=None`` it uses ICP plus a *truncated* SDF (``trunc_sigmas`` kernel radii,
    closed-form gradient over each query's nearest anchors), so a tracked frame costs ``N k``
    rather than ``N M``. ``init`` is the previous pose (4x4, required).
    """
    from splatreg.residuals import ICP, SDF

    if init is None:
        raise ValueError("init: track() needs the previous pose as a (4, 4) matrix")
    if residuals is None:
        validate_gaussians(target, "target")
        residuals = [ICP(weight=1.0), SDF(sigma=None, weight=0.3, trunc_sigmas=trunc_sigmas,
                                          knn=_TRACK_SDF_K, neighbours="graph")]
    return _register(target, source, residuals=residuals, init=init, transform=transform,
                     max_iters=max_iters, quality=quality, warm=True)


def _torch_methods():
    from splatreg.core.torch_compat import torch_compat_methods

    torch_compat_methods(Tracker, ["__init__", "reset"])


_torch_methods()
