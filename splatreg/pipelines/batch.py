"""Many pairs, one compiled program: :func:`register_batch` and its pure cores.

:func:`register_batch` registers ``sources[i]`` onto ``targets[i]`` for every ``i``:

1. **host**: validation, quality, each pair's own conditioning (centroids and power-of-two
   length ``L``, as :func:`splatreg.register`; one shared ``L`` only when the pairs' rescaled
   residual configs would otherwise differ), the init, and every cloud padded (with a mask) to
   the largest target / source bucket of the batch, stacked on a leading ``pairs`` axis;
2. **device**: one compiled program. The batch is split across ``devices`` with
   ``jax.shard_map`` over a one-axis ``Mesh(devices, ("pairs",))``; each device runs
   ``lax.map`` over its share, and each map step prepares that pair's objective (spatial index,
   samples) and runs the builtin LM to its own convergence. No ``vmap``: a vmapped
   ``while_loop`` runs every pair to the batch's largest trip count and vmapped data-dependent
   searches lose their early exits; ``lax.map`` keeps each pair's solve exactly as
   :func:`splatreg.register` runs it, minus the per-pair Python, dispatch and transfers;
3. **host**: each pose mapped back to its pair's caller frames and packaged like
   :func:`splatreg.register` packages it.

``search="tiled"`` (default) gives the plain ``ICP`` terms the exact kd-tile nearest-neighbour
search (:mod:`splatreg.residuals.tiled_icp`); ``search="index"`` keeps the voxel-hash index. Residual
sets whose preparation needs host values (point-to-plane / SDF normal estimation) are prepared
pair by pair on the host, stacked, and solved by the same mapped, sharded LM.

Pure cores (jit-able, usable inside a user's ``jit``): :func:`register_batch_fn` (re-exported
as ``splatreg.functional.register_batch``: stacked point arrays in, stacked
:class:`~splatreg.solvers.lm.LMResult` out) and :func:`lm_solve_batch` (stacked prepared
objectives in).
"""

from __future__ import annotations

import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from splatreg.core import conditioning as cond
from splatreg.residuals.rescale import rescale_residual
from splatreg.residuals.tiled_icp import plain_residuals, with_tiled_search
from splatreg.core.types import Gaussians, validate_gaussians, validate_transform
from splatreg.quality import QualityConfig, resolve_quality
from splatreg.solvers import lm as _lm
from splatreg.solvers.base import Objective, prepare_objective, prepared_dtype
from splatreg.solvers.lm import LMParams, LMResult, check_max_iters, lm_info, lm_params, lm_solve
from splatreg.pipelines.steps import COLD_LAMBDA, check_choice, initial_pose, package

__all__ = ["register_batch", "register_batch_fn", "lm_solve_batch", "stack_objectives",
           "unstack", "shard_batch", "pairs_mesh"]

_BATCH_INITS = ("global",)
_SEARCHES = ("tiled", "index")
_AXIS = "pairs"


# --------------------------------------------------------------------------- mapping


def pairs_mesh(devices=None) -> Mesh:
    """A one-axis ``Mesh(devices, ("pairs",))`` (``None`` = ``jax.local_devices()``)."""
    return Mesh(np.asarray(_resolve_devices(devices)), (_AXIS,))


def _map_pairs(fn, mapped, shared, mesh: Mesh | None, vectorize: bool):
    """``fn(mapped[i], shared)`` for every ``i`` of the leading axis of the array pytree
    ``mapped``: ``lax.map`` (``vectorize``: ``vmap``) on each device of ``mesh``, the leading
    axis split across the mesh's single axis with ``shard_map`` (``None``: no sharding)."""

    def local(m, s):
        if vectorize:
            return jax.vmap(lambda x: fn(x, s))(m)
        return lax.map(lambda x: fn(x, s), m)

    if mesh is None:
        return local(mapped, shared)
    if len(mesh.axis_names) != 1:
        raise ValueError(f"mesh: expected a one-axis Mesh, got axes {mesh.axis_names}")
    n_dev = mesh.devices.size
    for leaf in jax.tree_util.tree_leaves(mapped):
        if leaf.shape[0] % n_dev:
            raise ValueError(f"mesh: the batch ({leaf.shape[0]} pairs) must be a multiple of the "
                             f"mesh size ({n_dev}); pad it")
    ax = mesh.axis_names[0]
    return jax.shard_map(local, mesh=mesh, in_specs=(P(ax), P()), out_specs=P(ax),
                         check_vma=False)(mapped, shared)


# --------------------------------------------------------------------------- pure cores


def _solve_one(objective: Objective, T0, params: LMParams, max_iters: int) -> LMResult:
    """One pair's LM, as :func:`splatreg.register` runs it (coarse-to-fine when the builtin
    LM's automatic stride asks for it)."""
    stride_fn = getattr(_lm, "auto_coarse_stride", None)
    stride = stride_fn(objective) if stride_fn is not None else 1
    if stride > 1:
        return _lm.lm_solve_coarse_to_fine(objective, T0, params, max_iters=max_iters,
                                           stride=stride)[0]
    return lm_solve(objective, T0, params, max_iters=max_iters)


def lm_solve_batch(objectives: Objective, T0s, params: LMParams | None = None, *,
                   max_iters: int = 50, mesh: Mesh | None = None,
                   vectorize: bool = False) -> LMResult:
    """Pure batched LM over stacked prepared objectives (leading axis ``B``).

    Args:
        objectives: an :class:`~splatreg.solvers.base.Objective` whose array leaves carry a
            leading batch axis ``B`` (see :func:`stack_objectives`).
        T0s: ``(B, 4, 4)`` initial poses (the objectives' dtype).
        params: shared :class:`~splatreg.solvers.lm.LMParams` (``None`` = defaults).
        max_iters: iteration cap (static).
        mesh: optional one-axis :class:`jax.sharding.Mesh`: the pairs are split across its
            devices (``B`` must be a multiple of its size).
        vectorize: ``False`` (default): ``lax.map``, each pair runs to its own convergence;
            ``True``: ``vmap`` (every pair's loop runs until the slowest stops; finished pairs
            are frozen, so results are the same).

    Returns:
        an :class:`~splatreg.solvers.lm.LMResult` whose leaves have the leading axis ``B``.
        Jit it with ``equinox.filter_jit`` (residual configs hold static fields).
    """
    dtype = prepared_dtype(objectives)
    params = lm_params(dtype) if params is None else params
    dyn, static = eqx.partition(objectives, eqx.is_array)

    def one(x, p):
        o, T0 = x
        return _solve_one(eqx.combine(o, static), T0, p, max_iters)

    return _map_pairs(one, (dyn, jnp.asarray(T0s, dtype)), params, mesh, vectorize)


def register_batch_fn(target_points, source_points, T0s=None, *, target_mask=None,
                      source_mask=None, residuals=None, transform: str = "se3",
                      max_iters: int = 50, quality=None, params: LMParams | None = None,
                      search: str = "tiled", mesh: Mesh | None = None,
                      vectorize: bool = False) -> LMResult:
    """Pure batched registration of stacked point clouds (``splatreg.functional.register_batch``).

    Args:
        target_points: ``(B, M, 3)`` float array; source_points: ``(B, N, 3)`` (same dtype).
        T0s: ``(B, 4, 4)`` initial poses (``None`` = identities).
        target_mask, source_mask: optional ``(B, M)`` / ``(B, N)`` bool validity masks (pad
            unequal clouds to a common size and mark the padding ``False``).
        residuals: residual configs shared by every pair (``None`` = ``(ICP(),)``); they must be
            preparable under ``jit`` (the point-to-plane / SDF normal estimation is not: use
            :func:`splatreg.register_batch`).
        transform: ``"se3"`` or ``"sim3"``; max_iters: LM cap (static).
        quality: a :class:`~splatreg.quality.QualityConfig` (``None`` = full quality).
        params: :class:`~splatreg.solvers.lm.LMParams` (``None`` = defaults).
        search: ``"tiled"`` (kd-tile nearest neighbours for plain ``ICP`` terms) or ``"index"``.
        mesh: optional one-axis :class:`jax.sharding.Mesh` splitting the pairs across its devices
            (``B`` a multiple of its size); vectorize: ``vmap`` instead of ``lax.map``.

    Returns:
        a stacked :class:`~splatreg.solvers.lm.LMResult` (``T`` ``(B, 4, 4)``, ...). Unlike
        :func:`splatreg.register_batch` there is no validation, re-centring or bucket padding:
        the clouds are solved in the frames given (centre and scale them yourself for large
        offsets or unusual units).
    """
    from splatreg.residuals import ICP

    _check_search(search)
    res = tuple((ICP(),) if residuals is None else residuals)
    res = with_tiled_search(res) if search == "tiled" else res
    res_dyn, res_static = eqx.partition(res, eqx.is_array)
    q = QualityConfig() if quality is None else quality
    tp = jnp.asarray(target_points)
    sp = jnp.asarray(source_points, tp.dtype)
    B = tp.shape[0]
    tm = jnp.ones(tp.shape[:2], bool) if target_mask is None else jnp.asarray(target_mask, bool)
    sm = jnp.ones(sp.shape[:2], bool) if source_mask is None else jnp.asarray(source_mask, bool)
    T0s = jnp.broadcast_to(jnp.eye(4, dtype=tp.dtype), (B, 4, 4)) if T0s is None else \
        jnp.asarray(T0s, tp.dtype)
    params = lm_params(tp.dtype) if params is None else params
    res_dyn = jax.tree_util.tree_map(lambda v: jnp.broadcast_to(v, (B,) + jnp.shape(v)), res_dyn)
    return _solve_arrays(res_static, q, transform, max_iters, params,
                         (res_dyn, tp, sp, tm, sm, T0s), mesh, vectorize)


def _solve_arrays(res_static, q, transform, max_iters, params, data, mesh, vectorize=False):
    """Prepare + solve every pair of ``data = (residual arrays, targets, sources, tmasks,
    smasks, T0s)``; each pair's residuals are ``eqx.combine(its arrays, res_static)``."""

    def one(x, p):
        r, t, s, a, b, T0 = x
        obj = prepare_objective(eqx.combine(r, res_static), t, s, transform=transform, quality=q,
                                target_mask=a, source_mask=b)[0]
        return _solve_one(obj, T0, p, max_iters)

    return _map_pairs(one, data, params, mesh, vectorize)


def _split_residuals(per_pair):
    """Per-pair residual tuples -> ``(stacked array leaves, shared static part)``."""
    parts = [eqx.partition(tuple(r), eqx.is_array) for r in per_pair]
    dyn = jax.tree_util.tree_map(lambda *v: jnp.stack([jnp.asarray(x) for x in v]),
                                 *[d for d, _ in parts])
    return dyn, parts[0][1]


_solve_arrays_jit = eqx.filter_jit(_solve_arrays)
_lm_batch_jit = eqx.filter_jit(lm_solve_batch)


# --------------------------------------------------------------------------- stacking helpers


def stack_objectives(objectives) -> Objective:
    """Stack equally-shaped objectives on a new leading axis.

    Raises:
        ValueError: the objectives differ in static configuration (residual types or fields,
            transform) or in array shapes (pad every pair to the same bucket sizes).
    """
    objectives = list(objectives)
    ref = jax.tree_util.tree_structure(objectives[0])
    for i, o in enumerate(objectives[1:], 1):
        if jax.tree_util.tree_structure(o) != ref:
            raise ValueError(
                f"objectives[{i}]: static configuration differs from objectives[0] (residual "
                "types / static fields / transform must agree across a batch)")
        for a, b in zip(jax.tree_util.tree_leaves(objectives[0]), jax.tree_util.tree_leaves(o)):
            if np.shape(a) != np.shape(b):
                raise ValueError(f"objectives[{i}]: array shape {np.shape(b)} differs from "
                                 f"objectives[0]'s {np.shape(a)}; pad pairs to equal sizes")
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *objectives)


def unstack(tree, i: int):
    """Element ``i`` of a pytree stacked on its leading axis."""
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def shard_batch(tree, devices):
    """Place a stacked pytree on ``devices`` split along its leading ``pairs`` axis.

    The leading axis must be a multiple of ``len(devices)``.
    """
    sharding = NamedSharding(pairs_mesh(devices), P(_AXIS))
    return jax.tree_util.tree_map(lambda x: jax.device_put(x, sharding), tree)


# --------------------------------------------------------------------------- shell helpers


def _check_search(search):
    if search not in _SEARCHES:
        raise ValueError(f"search: expected one of {', '.join(map(repr, _SEARCHES))}, "
                         f"got {search!r}")


def _check_pairs(targets, sources):
    targets, sources = list(targets), list(sources)
    if not targets:
        raise ValueError("targets: empty; register_batch needs at least one pair")
    if len(targets) != len(sources):
        raise ValueError(f"targets / sources: lengths differ ({len(targets)} vs {len(sources)})")
    for name, seq in (("targets", targets), ("sources", sources)):
        for i, g in enumerate(seq):
            if not isinstance(g, Gaussians):
                raise ValueError(f"{name}[{i}]: expected a Gaussians, got {type(g).__name__}")
            validate_gaussians(g, f"{name}[{i}]", require_nonempty=True)
    return targets, sources


def _resolve_devices(devices):
    devices = jax.local_devices() if devices is None else list(devices)
    if not devices:
        raise ValueError("devices: empty; pass None (all local devices) or a list of jax devices")
    for i, d in enumerate(devices):
        if not isinstance(d, jax.Device):
            raise ValueError(f"devices[{i}]: expected a jax.Device, got {type(d).__name__}")
    return devices


def _conditioned(targets, sources, residuals):
    """Each pair conditioned as :func:`splatreg.register` does it, or with one shared length
    (the median of the pairs' ``L``) when the pairs' rescaled residual configs would differ (a
    residual's length fields are static configuration; one program needs one config)."""
    cps = [cond.condition_pair(t, s) for t, s in zip(targets, sources)]
    if len({_config_key(residuals, cp.norm) for cp in cps}) <= 1:
        return cps, False
    L = float(np.median([cp.norm.L for cp in cps]))
    return [cond.condition_pair(t, s, (cp.norm.c_t, L, cond.normalize(t, cp.norm.c_t, L)))
            for t, s, cp in zip(targets, sources, cps)], True


def _config_key(residuals, norm):
    """The static part of the rescaled residuals (array leaves may differ per pair: mapped)."""
    scaled = [rescale_residual(r, norm) for r in residuals]
    leaves, treedef = jax.tree_util.tree_flatten(scaled)
    return treedef, tuple(repr(v) for v in leaves if not eqx.is_array(v))


def _initial_poses(init, cps, transform):
    """Each pair's :func:`splatreg.pipelines.steps.initial_pose` (``"global"``: one compiled sweep,
    looped per pair); ``init`` may also be a ``(B, 4, 4)`` array of poses."""
    B = len(cps)
    if isinstance(init, str) and init not in _BATCH_INITS:
        raise ValueError(f"init: expected None, a (B, 4, 4) array or 'global', got {init!r}")
    if init is None or isinstance(init, str):
        out = [initial_pose(init, cp, transform) for cp in cps]
        return [T for T, _ in out], [e for _, e in out]
    T0 = np.asarray(validate_transform(np.asarray(init, np.float64), "init"), np.float64)
    if T0.shape != (B, 4, 4):
        raise ValueError(f"init: expected shape ({B}, 4, 4) for {B} pairs, got {T0.shape}")
    out = [initial_pose(T, cp, transform) for cp, T in zip(cps, T0)]
    return [T for T, _ in out], [e for _, e in out]


def _stack_pairs(cps, extra: int):
    """The conditioned clouds padded to the batch's largest buckets (host numpy, geometry fields
    only), plus ``extra`` repeats of pair 0 so the batch divides across the devices."""
    nt = max(cond.bucket_size(len(cp.target)) for cp in cps)
    ns = max(cond.bucket_size(len(cp.source)) for cp in cps)
    # one scale convention per side (a static field): linear when the batch mixes them
    lin_t = len({cp.target.log_scales for cp in cps}) > 1
    lin_s = len({cp.source.log_scales for cp in cps}) > 1
    tg, tm = zip(*(cond.pad_host(cp.target, nt, linear=lin_t) for cp in cps))
    sg, sm = zip(*(cond.pad_host(cp.source, ns, linear=lin_s) for cp in cps))
    tg, sg, tm, sm = (list(xs) + list(xs[:1]) * extra for xs in (tg, sg, tm, sm))
    stack = lambda gs: jax.tree_util.tree_map(lambda *v: np.stack(v), *gs)  # noqa: E731
    return stack(tg), stack(sg), np.stack(tm), np.stack(sm)


_HOST_ONLY = (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError,
              jax.errors.TracerBoolConversionError, jax.errors.TracerIntegerConversionError)


def _traced_prepare(res_static) -> bool:
    """Whether every residual's ``prepare`` works on traced inputs (its ``traced_prepare``)."""
    return all(getattr(r, "traced_prepare", True) for r in res_static)


def _solve_batch(res_static, q, transform, iters, params, data, mesh):
    """The compiled, mapped, sharded solve; host-prepared objectives when a residual's
    ``prepare`` cannot be traced (it says so, or tracing it fails). Returns
    ``(stacked LMResult, path)``."""
    if _traced_prepare(res_static):
        try:
            return _solve_arrays_jit(res_static, q, transform, iters, params, data,
                                     mesh), "traced"
        except _HOST_ONLY:
            pass
    res_dyn, tg, sg, tm, sm, T0s = data
    objs = [prepare_objective(eqx.combine(unstack(res_dyn, i), res_static), unstack(tg, i),
                              unstack(sg, i), transform=transform, quality=q,
                              target_mask=tm[i], source_mask=sm[i])[0]
            for i in range(T0s.shape[0])]
    return _lm_batch_jit(stack_objectives(objs), T0s, params, max_iters=iters,
                         mesh=mesh), "host-prepared"


def _as_jax(g: Gaussians) -> Gaussians:
    return Gaussians(means=jnp.asarray(g.means), quats=jnp.asarray(g.quats),
                     scales=jnp.asarray(g.scales), opacities=jnp.asarray(g.opacities),
                     colors=None, log_scales=g.log_scales, extras=None)


# --------------------------------------------------------------------------- shell


def register_batch(targets, sources, *, residuals=None, init=None, transform="se3",
                   backend="builtin", max_iters=None, quality="full", devices=None,
                   search="tiled"):
    """Register ``sources[i]`` onto ``targets[i]`` for every pair in one compiled program.

    Args:
        targets, sources: equal-length sequences of :class:`~splatreg.core.types.Gaussians`.
        residuals: one residual list shared by every pair (``None`` = the
            :func:`splatreg.pipelines.register.default_residuals` set).
        init: ``None`` (identity), a ``(B, 4, 4)`` array of initial poses, or ``"global"``
            (:func:`splatreg.init.global_sweep.global_align` per pair: a Python loop over one compiled
            sweep, before the batched solve).
        transform: ``"se3"`` or ``"sim3"``.
        backend: only ``"builtin"`` (the compiled LM); other engines raise ``ValueError``.
        max_iters: iteration cap (``None`` = the quality's ``max_iters``).
        quality: anything :func:`splatreg.quality.resolve_quality` accepts, resolved once for the
            largest pair.
        devices: the ``jax.Device`` list to split the pairs across (``None`` = all local
            devices); pairs are padded with copies of pair 0 to a multiple of their number.
        search: ``"tiled"`` (exact kd-tile nearest neighbours for plain ``ICP`` terms) or
            ``"index"`` (the voxel-hash :class:`~splatreg.search.index.SpatialIndex`).

    Returns:
        a list of :class:`~splatreg.core.types.RegisterResult`, one per pair, ``T`` in that pair's
        caller frames; ``info`` as :func:`splatreg.register` (``timings`` holds the batch-wide
        ``prepare_s`` (host) / ``solve_s`` (the compiled call, compilation included on a first
        call) / ``register_s``, plus ``batch_size``, ``n_devices`` and ``path``: ``"traced"``
        or ``"host-prepared"``).

    Each pair is conditioned and solved as :func:`splatreg.register` does it. With
    ``search="index"`` every pair runs ``register``'s own compiled solve (identical results when
    the pair's buckets are the batch's); with ``"tiled"`` the correspondences are the same but
    rows are summed in kd-tile order (and a coarse stage, for sources of 16k+ rows, samples
    other rows), so results agree to solver tolerance. Other differences: ``quality`` is resolved
    once for the batch, every pair is padded to the batch's largest buckets, and when the static
    parts of the pairs' rescaled residuals differ (a length field such as
    ``ICP.max_correspondence_distance`` divided by different ``L``) one shared ``L`` conditions
    every pair (``info["shared_length"]``). ``info`` has no ``coarse_iters``.

    Raises:
        ValueError: empty or unequal-length inputs, a non-Gaussians entry, bad ``transform``,
            ``init``, ``backend``, ``max_iters``, ``devices`` or ``search``.
    """
    from splatreg.pipelines.register import default_residuals

    t0 = time.perf_counter()
    check_choice(transform, "transform", ("se3", "sim3"))
    check_choice(backend, "backend", ("builtin",))
    _check_search(search)
    targets, sources = _check_pairs(targets, sources)
    devs = _resolve_devices(devices)
    q = quality if isinstance(quality, QualityConfig) else resolve_quality(
        quality, target_anchors=max(map(len, targets)), source_anchors=max(map(len, sources)))
    iters = check_max_iters(max_iters, q.max_iters)
    res_list = list(residuals) if residuals is not None else default_residuals(targets[0], q)
    cps, shared = _conditioned(targets, sources, res_list)
    norms = [cp.norm for cp in cps]
    Tn0, extras = _initial_poses(init, cps, transform)
    B, extra = len(targets), (-len(targets)) % len(devs)
    tg, sg, tm, sm = _stack_pairs(cps, extra)
    dtype = jnp.asarray(tg.means[:1]).dtype
    T0s = np.stack(Tn0 + Tn0[:1] * extra).astype(dtype)
    scaled = [tuple(rescale_residual(r, n) for r in res_list) for n in norms]
    per_pair = [with_tiled_search(r) if search == "tiled" else r for r in scaled]
    res_dyn, res_static = _split_residuals(per_pair + per_pair[:1] * extra)
    data = (res_dyn, _as_jax(tg), _as_jax(sg), jnp.asarray(tm), jnp.asarray(sm),
            jnp.asarray(T0s))
    t1 = time.perf_counter()
    out, path = _solve_batch(res_static, q, transform, iters,
                             lm_params(dtype, lambda_init=COLD_LAMBDA), data,
                             pairs_mesh(devs))
    out = jax.device_get(out)
    t2 = time.perf_counter()
    timings = {"prepare_s": t1 - t0, "solve_s": t2 - t1, "batch_size": B,
               "n_devices": len(devs), "path": path}
    report = Objective(plain_residuals(scaled[0]), (), None, transform)  # names / weights only
    results = []
    for i in range(B):
        info = lm_info(unstack(out, i), report, quality_label=q.label, timings=dict(timings),
                       backend="builtin", extra={"shared_length": shared})
        results.append(package(np.asarray(out.T[i], np.float64), info, norms[i], transform, q,
                               extras[i]))
    total = time.perf_counter() - t0
    for r in results:
        r.info["timings"]["register_s"] = total
    return results
