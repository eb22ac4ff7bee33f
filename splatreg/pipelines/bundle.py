"""Multi-splat bundle registration: pairwise edges + one joint, robust pose-graph solve.

:func:`bundle_register` measures a relative pose ``T_ij`` for every edge ``(i, j)`` with
:func:`splatreg.register` (``register(splats[i], splats[j]).T``, splat ``j`` into splat ``i``'s
frame), then finds the absolute poses ``T_i`` (splat ``i`` into the reference frame) that make
every edge ``T_i @ T_ij ~ T_j`` hold at once. The residual of an edge is the tangent vector
``e_ij = Log(T_ij^-1 T_i^-1 T_j)`` (se(3) ``[v, omega]`` or sim(3) ``[v, omega, sigma]``); the
joint solve (:func:`splatreg.solvers.pose_graph.solve_pose_graph`, one compiled call) is damped
Gauss-Newton over all poses with the reference pinned to the identity, re-weighting each edge by
a Huber / Cauchy kernel of ``||e_ij||`` (IRLS) at the MAD scale ``1.4826 median ||e_ij||`` and a
graduated schedule that starts close to least squares and tightens, so a gross wrong edge in a
redundant graph is located by the consensus of the others and down-weighted.

Unlike chaining the edges (the sequential merge), the joint optimum spreads the loop-closure
error over the whole graph; :func:`pairwise_consistency` measures the per-edge inconsistency
that it drives down. Everything Python (validation, the pairwise ``register`` calls, padding
the graph to a shape bucket so graphs of similar size reuse one compiled program, packaging)
lives here; the maths lives in :mod:`splatreg.solvers.pose_graph`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import jax
import jax.numpy as jnp
import numpy as np

from splatreg.core.types import Gaussians, concat_gaussians, validate_gaussians, validate_transform
from splatreg.pipelines.bundle_graph import (
    _check_connected, _check_edges, _padded_graph, _solve_dtype, auto_pairs, chain_poses, joins,
    spanning_tree,
)
from splatreg.pipelines.overlap_pairs import edge_confidence, overlap_edges
from splatreg.solvers import pose_graph as pg
from splatreg.core.validation import INIT_MODES, check_option
from splatreg.core.torch_compat import torch_compat

__all__ = ["bundle_register", "pairwise_consistency", "BundleResult", "auto_pairs", "chain_poses",
           "spanning_tree"]

_ROBUST = ("huber", "cauchy")


@dataclass(frozen=True)
class BundleResult:
    """Diagnostics of a :func:`bundle_register` call (host-side NumPy / Python values).

    Attributes:
        poses: ``(N, 4, 4)`` float64 jointly optimised absolute poses (reference = identity).
        edges: the edge list ``[(i, j), ...]``; every per-edge array below follows its order.
        rel: ``{(i, j): T_ij}`` the measured relative poses (``T_i @ T_ij ~ T_j``).
        weights: ``(E,)`` final IRLS weight of each edge (all 1 for ``robust=None``).
        residual_norms: ``(E,)`` final ``||e_ij||`` (tangent norm: radians mixed with units).
        rejected_edges: edges whose final weight is below ``reject_threshold``.
        max_inconsistency, mean_inconsistency: :func:`pairwise_consistency` of ``poses``.
        chain_poses: ``(N, 4, 4)`` the sequential alternative -- edges composed outward from the
            reference along a spanning tree (the ``"auto"`` chain ``0 -> 1 -> ... -> N-1``).
        chain_max_inconsistency, chain_mean_inconsistency: their consistency, for comparison.
        robust_scale: the final kernel scale ``c`` (``inf`` without a kernel).
        n_iters, converged, cost: Gauss-Newton iterations, whether ``||delta||`` fell below
            ``convergence_tol``, and ``0.5 sum w ||e||^2`` at the optimum.
        edge_info: per-edge diagnostics of the pairwise registrations (``rmse``,
            ``converged``, ``overlap_estimate``, ...; empty dicts for measurements passed in).
        edge_overlap: ``(E,)`` the overlap each edge's registration estimated (1 when unknown).
        edge_weight: ``(E,)`` each edge's confidence in the joint solve, multiplying its IRLS
            weight: 1 for ``"auto"`` / listed pairs, the edge's overlap for ``"overlap"``
            (a tenth of it when its registration did not converge).
        timings: ``pairwise_s``, ``solve_s`` (includes compilation the first time a graph
            bucket is seen), ``total_s``.

    A torch call of :func:`bundle_register` gets the array fields back as torch tensors.
    """

    __torch_compat_output__ = True  # splatreg.core.torch_compat converts its arrays for torch calls

    poses: np.ndarray
    edges: list
    rel: dict
    weights: np.ndarray
    residual_norms: np.ndarray
    rejected_edges: list
    max_inconsistency: float
    mean_inconsistency: float
    chain_poses: np.ndarray
    chain_max_inconsistency: float
    chain_mean_inconsistency: float
    robust_scale: float
    n_iters: int
    converged: bool
    cost: float
    edge_info: list = field(default_factory=list)
    timings: dict = field(default_factory=dict)
    edge_overlap: np.ndarray | None = None
    edge_weight: np.ndarray | None = None


# --------------------------------------------------------------------------- consistency


def _check_transform(transform):
    if transform not in ("se3", "sim3"):
        raise ValueError(f"transform: expected 'se3' or 'sim3', got {transform!r}")


def _edge_norms(poses, edges, rel, transform) -> np.ndarray:
    """``||e_ij||`` of every edge at ``poses``: the compiled solve with ``max_iters=0`` (the
    same program as the joint solve of a graph in this bucket, so no extra compilation)."""
    n = poses.shape[0]
    nb, ei, ej, R, mask = _padded_graph(n, edges, rel)
    P = np.tile(np.eye(4), (nb, 1, 1))
    P[:n] = poses
    dt = _solve_dtype()
    sol = pg.solve_pose_graph(jnp.asarray(P, dt), ei, ej, jnp.asarray(R, dt), transform=transform,
                              robust="none", max_iters=0, edge_mask=mask)
    return np.linalg.norm(np.asarray(sol.residuals, np.float64), axis=-1)[: len(edges)]


def _as_poses(poses, name="poses") -> np.ndarray:
    P = np.asarray([np.asarray(p, np.float64) for p in poses] if isinstance(poses, (list, tuple))
                   else np.asarray(poses, np.float64))
    validate_transform(P, name)
    if P.ndim != 3:
        raise ValueError(f"{name}: expected (N, 4, 4) or a list of 4x4 poses, got {P.shape}")
    return P


@torch_compat
def pairwise_consistency(poses, rel, transform="se3"):
    """Max and mean per-edge tangent inconsistency of absolute poses against measurements.

    Args:
        poses: the ``N`` absolute ``4x4`` poses (a list or an ``(N, 4, 4)`` array).
        rel: ``{(i, j): T_ij}``, each ``T_ij`` taking splat ``j`` into splat ``i``'s frame.
        transform: ``"se3"`` or ``"sim3"`` (which logarithm measures the residual).

    Returns:
        ``(max ||e_ij||, mean ||e_ij||)`` as floats, ``e_ij = Log(T_ij^-1 T_i^-1 T_j)``. The norm
        mixes rotation (radians), translation (splat units) and, for Sim(3), log-scale.

    Raises:
        ValueError: bad ``transform``, poses that are not 4x4 transforms, an empty ``rel`` or an
            edge index out of range.
    """
    _check_transform(transform)
    P = _as_poses(poses)
    if not isinstance(rel, dict) or not rel:
        raise ValueError("rel: expected a non-empty dict {(i, j): T_ij}")
    edges = _check_edges(list(rel), P.shape[0])
    R = np.stack([np.asarray(validate_transform(np.asarray(rel[e], np.float64), f"rel[{e}]"))
                  for e in edges])
    norms = _edge_norms(P, edges, R, transform)
    return float(norms.max()), float(norms.mean())


# --------------------------------------------------------------------------- bundle


def _check_options(robust, robust_scale, reject_threshold, max_iters, damping, convergence_tol):
    check_option(robust, "robust", _ROBUST + (None,))
    if not (isinstance(robust_scale, str) and robust_scale == "auto"):
        c = _num(robust_scale, "robust_scale", "'auto' or a positive float")
        if not (np.isfinite(c) and c > 0):
            raise ValueError(f"robust_scale: expected 'auto' or a positive float, "
                             f"got {robust_scale!r}")
    if not 0 <= _num(reject_threshold, "reject_threshold") <= 1:
        raise ValueError(f"reject_threshold: expected a weight in [0, 1], got {reject_threshold!r}")
    if isinstance(max_iters, bool) or not isinstance(max_iters, (int, np.integer)) or max_iters < 1:
        raise ValueError(f"max_iters: expected an int >= 1, got {max_iters!r}")
    for v, name in ((damping, "damping"), (convergence_tol, "convergence_tol")):
        if not (np.isfinite(_num(v, name)) and float(v) >= 0):
            raise ValueError(f"{name}: expected a finite value >= 0, got {v!r}")


def _num(v, name, what="a number") -> float:
    if isinstance(v, (str, bool)):
        raise ValueError(f"{name}: expected {what}, got {v!r}")
    try:
        return float(v)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected {what}, got {v!r}") from None


def _resolve_init(init, n: int, ref: int):
    """``(per-edge init function, absolute initial poses or None)``."""
    if init is None or isinstance(init, str):
        if init is not None:
            check_option(init, "init", INIT_MODES)
        return (lambda i, j: init), None
    A = np.asarray(validate_transform(np.asarray(init, np.float64), "init"), np.float64)
    if A.shape == (4, 4):
        return (lambda i, j: A), None
    if A.shape != (n, 4, 4):
        raise ValueError(f"init: expected a string, None, one (4, 4) edge init or ({n}, 4, 4) "
                         f"absolute poses, got shape {A.shape}")
    A = np.linalg.inv(A[ref]) @ A  # gauge: the reference at the identity
    return (lambda i, j: np.linalg.inv(A[i]) @ A[j]), A


def _measure_edges(splats, edges, init_of, transform, register_kwargs):
    from splatreg.pipelines.register import register

    kw = dict(register_kwargs or {})
    for bad in ("init", "transform"):
        if bad in kw:
            raise ValueError(f"register_kwargs: {bad!r} is set by bundle_register's own "
                             f"{bad} argument; pass it there")
    rel, infos = [], []
    for i, j in edges:
        r = register(splats[i], splats[j], init=init_of(i, j), transform=transform, **kw)
        rel.append(np.asarray(r.T, np.float64))
        info = {k: r.info[k] for k in ("rmse", "converged", "n_iters", "ambiguous", "confidence",
                                       "overlap", "overlap_estimate") if k in r.info}
        info["register_s"] = r.info.get("timings", {}).get("register_s")
        infos.append(info)
    return np.stack(rel), infos


def _measured_pairs(pairs, n):
    edges = _check_edges(list(pairs), n)
    rel = np.stack([np.asarray(validate_transform(np.asarray(pairs[e], np.float64),
                                                  f"pairs[{e}]"), np.float64) for e in edges])
    return edges, rel


def _joint_solve(P0, edges, rel, ref, transform, robust, robust_scale, max_iters, damping,
                 convergence_tol, prior):
    n = P0.shape[0]
    nb, ei, ej, R, mask = _padded_graph(n, edges, rel)
    wts = np.ones(len(mask))
    wts[: len(edges)] = prior
    P = np.tile(np.eye(4), (nb, 1, 1))
    P[:n] = P0
    dt = _solve_dtype()
    sol = pg.solve_pose_graph(
        jnp.asarray(P, dt), ei, ej, jnp.asarray(R, dt), ref=ref, transform=transform,
        robust="none" if robust is None else robust,
        robust_scale=None if isinstance(robust_scale, str) else float(robust_scale),
        max_iters=int(max_iters), damping=float(damping), convergence_tol=float(convergence_tol),
        edge_mask=mask, edge_weights=jnp.asarray(wts, dt))
    sol = jax.tree_util.tree_map(np.asarray, sol)
    poses = sol.poses[:n].astype(np.float64)
    poses[ref] = np.eye(4)
    return poses, sol, len(edges)


def _fuse(splats, poses, dedupe, ref):
    from splatreg.pipelines import fuse
    from splatreg.geometry.transform import apply_transform

    ls = splats[ref].log_scales
    moved = [apply_transform(g, T) for g, T in zip(splats, poses)]
    moved = [g if g.log_scales == ls else g.replace(
        scales=jnp.log(g.scales) if ls else jnp.exp(g.scales), log_scales=ls) for g in moved]
    fused = concat_gaussians(moved)
    return fuse.voxel_dedupe(fused, fuse.auto_voxel_size(splats[ref])) if dedupe else fused


@torch_compat
def bundle_register(splats, ref=0, pairs="auto", *, transform="se3", init="global",
                    register_kwargs=None, max_iters=30, damping=1e-6, convergence_tol=1e-9,
                    robust="huber", robust_scale="auto", reject_threshold=0.1, fuse=False,
                    return_info=False, dedupe=True):
    """Jointly register ``N`` splats into one loop-consistent frame via a pose-graph solve.

    Every edge ``(i, j)`` of ``pairs`` becomes a measurement ``T_ij = register(splats[i],
    splats[j]).T`` (``j`` into ``i``'s frame); then all absolute poses ``T_i`` are optimised so
    ``T_i @ T_ij ~ T_j`` holds for every edge at once -- Gauss-Newton in the SE(3)/Sim(3)
    tangent on ``e_ij = Log(T_ij^-1 T_i^-1 T_j)``, the reference pinned to the identity, per-edge
    IRLS weights (see the module docstring). The solve starts from the sequential chain
    (:func:`chain_poses`) or from the absolute poses given as ``init``.

    Args:
        splats: the ``N >= 1`` :class:`~splatreg.core.types.Gaussians` to register together.
        ref: index of the reference splat, held at the identity. Default 0.
        pairs: ``"auto"`` (chain ``0-1-...-(N-1)`` plus loop closure ``(N-1, 0)``), an explicit
            ``[(i, j), ...]`` list, or (extension) a dict ``{(i, j): T_ij}`` of relative poses
            measured elsewhere -- then no ``register`` call is made. (Extension) ``"overlap"``:
            every pair whose surfaces overlap at the initial poses (the ``(N, 4, 4)`` ``init``,
            else the chain of the ``"auto"`` edges, registered first), each edge weighted by
            the overlap its registration estimated (:mod:`splatreg.pipelines.overlap_pairs`);
            ``"auto"`` edges are added where the overlapping pairs leave a splat unconnected.
        transform: ``"se3"`` or ``"sim3"`` (edges and poses).
        init: the pairwise init: a string / ``None`` forwarded to every :func:`register`
            (default ``"global"``), one ``(4, 4)`` used for every edge, or (extension) an
            ``(N, 4, 4)`` stack of initial absolute poses, which seeds each edge with
            ``inv(P_i) @ P_j`` and the joint solve with ``P`` (re-gauged to ``P_ref = I``).
        register_kwargs: extra keywords for every pairwise :func:`register` (``residuals``,
            ``quality``, ``max_iters``, ...); ``init`` / ``transform`` are not allowed here.
        max_iters: Gauss-Newton iterations of the joint solve.
        damping: Levenberg damping added to the normal equations' diagonal (keeps them SPD).
        convergence_tol: stop when the stacked pose-update norm drops below it.
        robust: ``"huber"`` (default), ``"cauchy"`` or ``None`` (plain least squares).
        robust_scale: ``"auto"`` (``c = 1.4826 median ||e_ij||`` each iteration) or a float.
        reject_threshold: edges whose final IRLS weight is below it are listed in
            ``BundleResult.rejected_edges`` (diagnostic; the down-weighting is continuous).
        fuse: also return one merged splat (every splat baked into its pose, concatenated).
        return_info: also return a :class:`BundleResult`.
        dedupe: voxel-dedupe the fused splat (:func:`splatreg.pipelines.fuse.voxel_dedupe` at the
            reference's :func:`~splatreg.pipelines.fuse.auto_voxel_size`) when ``fuse=True``.

    Returns:
        ``list`` of ``N`` float64 ``(4, 4)`` NumPy poses (splat ``i`` into the reference frame);
        with ``fuse=True`` a ``(poses, fused)`` tuple; with ``return_info=True`` a trailing
        :class:`BundleResult` is appended (``(poses, info)`` or ``(poses, fused, info)``).

    Raises:
        ValueError: an empty list or a non-Gaussians entry, ``ref`` out of range, a bad edge
            (out of range, self-edge, duplicate), a graph that does not connect every splat to
            the reference, or any option out of range (the message names it).
    """
    t0 = time.perf_counter()
    splats = _check_splats(splats, ref)
    n, ref = len(splats), int(ref) % len(splats)
    _check_transform(transform)
    _check_options(robust, robust_scale, reject_threshold, max_iters, damping, convergence_tol)
    for flag, name in ((fuse, "fuse"), (return_info, "return_info"), (dedupe, "dedupe")):
        check_option(flag, name, (True, False))
    init_of, P_init = _resolve_init(init, n, ref)
    if isinstance(pairs, dict):
        edges, rel = _measured_pairs(pairs, n)
        _check_connected(edges, n, ref)
        infos = [{} for _ in edges]
    elif _pair_mode(pairs) == "overlap":
        edges, rel, infos = _overlap_graph(splats, ref, init_of, P_init, transform,
                                           register_kwargs)
    else:
        edges = _check_edges(auto_pairs(n) if _pair_mode(pairs) else list(pairs), n)
        _check_connected(edges, n, ref)
        rel, infos = _measure_edges(splats, edges, init_of, transform, register_kwargs) \
            if edges else (np.zeros((0, 4, 4)), [])
    conf = [edge_confidence(i) for i in infos]
    prior = [w for _, w in conf] if _pair_mode(pairs) == "overlap" else [1.0] * len(conf)
    t1 = time.perf_counter()
    info = _solve_and_package(n, ref, edges, rel, infos, P_init, transform, robust,
                              robust_scale, reject_threshold, max_iters, damping, convergence_tol,
                              np.asarray(prior, np.float64))
    info = replace(info, edge_overlap=np.asarray([o for o, _ in conf], np.float64),
                   edge_weight=np.asarray(prior, np.float64))
    poses = [p.copy() for p in info.poses]
    out = [poses]
    if fuse:
        out.append(_fuse(splats, poses, dedupe, ref))
    info.timings.update(pairwise_s=t1 - t0, total_s=time.perf_counter() - t0)
    if return_info:
        out.append(info)
    return out[0] if len(out) == 1 else tuple(out)


def _pair_mode(pairs):
    """``"auto"`` / ``"overlap"`` for those strings, ``None`` for an edge list or dict."""
    if isinstance(pairs, str):
        if pairs not in ("auto", "overlap"):
            raise ValueError(f"pairs: expected 'auto', 'overlap', an edge list or a dict, "
                             f"got {pairs!r}")
        return pairs
    return None


def _overlap_graph(splats, ref, init_of, P_init, transform, register_kwargs):
    """The ``pairs="overlap"`` edges and their measurements: the overlapping pairs at
    ``P_init`` (else at the chain of the registered ``"auto"`` edges), then the ``"auto"`` edges
    a disconnected graph still needs."""
    n = len(splats)
    edges, rel, infos = [], np.zeros((0, 4, 4)), []
    P = P_init
    if P is None:
        edges = auto_pairs(n)
        rel, infos = _measure_edges(splats, edges, init_of, transform, register_kwargs)
        P = chain_poses(n, edges, rel, ref)
    extra = overlap_edges(splats, P, edges)
    if P_init is not None:
        extra += [e for e in auto_pairs(n) if not joins(extra, e, n)]
    if extra:
        r2, i2 = _measure_edges(splats, extra, lambda i, j: np.linalg.inv(P[i]) @ P[j],
                                transform, register_kwargs)
        edges, rel, infos = edges + extra, np.concatenate([rel, r2]), infos + i2
    _check_connected(edges, n, ref)
    return edges, rel, infos


def _check_splats(splats, ref):
    if isinstance(splats, Gaussians):
        raise ValueError("splats: expected a list of Gaussians, got a single Gaussians")
    splats = list(splats)
    if not splats:
        raise ValueError("splats: empty list; bundle_register needs at least one splat")
    for k, g in enumerate(splats):
        validate_gaussians(g, f"splats[{k}]")
    if isinstance(ref, bool) or not isinstance(ref, (int, np.integer)) \
            or not -len(splats) <= ref < len(splats):
        raise ValueError(f"ref: index {ref!r} out of range for {len(splats)} splats")
    return splats


def _solve_and_package(n, ref, edges, rel, infos, P_init, transform, robust, robust_scale,
                       reject_threshold, max_iters, damping, convergence_tol,
                       prior) -> BundleResult:
    chain = chain_poses(n, edges, rel, ref)
    t = time.perf_counter()
    if not edges:
        return _trivial_result(n, chain)
    P0 = P_init if P_init is not None else chain
    poses, sol, m = _joint_solve(P0, edges, rel, ref, transform, robust, robust_scale, max_iters,
                                 damping, convergence_tol, prior)
    solve_s = time.perf_counter() - t
    norms = np.linalg.norm(sol.residuals[:m].astype(np.float64), axis=-1)
    cnorms = _edge_norms(chain, edges, rel, transform)
    w = sol.weights[:m].astype(np.float64)
    return BundleResult(
        poses=poses, edges=list(edges), rel={e: rel[k] for k, e in enumerate(edges)},
        weights=w, residual_norms=norms,
        rejected_edges=[e for e, wk in zip(edges, w) if wk < reject_threshold],
        max_inconsistency=float(norms.max()), mean_inconsistency=float(norms.mean()),
        chain_poses=chain, chain_max_inconsistency=float(cnorms.max()),
        chain_mean_inconsistency=float(cnorms.mean()), robust_scale=float(sol.scale),
        n_iters=int(sol.n_iters), converged=bool(sol.converged), cost=float(sol.cost),
        edge_info=infos, timings={"solve_s": solve_s})


def _trivial_result(n, chain) -> BundleResult:
    """A single splat: nothing to solve."""
    z = np.zeros(0)
    return BundleResult(poses=chain, edges=[], rel={}, weights=z, residual_norms=z,
                        rejected_edges=[], max_inconsistency=0.0, mean_inconsistency=0.0,
                        chain_poses=chain, chain_max_inconsistency=0.0,
                        chain_mean_inconsistency=0.0, robust_scale=float("nan"), n_iters=0,
                        converged=True, cost=0.0, timings={"solve_s": 0.0})
