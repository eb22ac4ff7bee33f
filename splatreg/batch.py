"""Many pairs, one compiled solve: :func:`register_batch` and its pure core :func:`lm_solve_batch`.

:func:`register_batch` registers ``sources[i]`` onto ``targets[i]`` for every ``i`` with **one**
``vmap``-ed, compiled Levenberg-Marquardt over stacked, padded pairs:

1. every pair is re-centred on its own centroids and divided by **one shared length** ``L`` (the
   median of the targets' RMS radii), so identical residual configs stay identical after
   rescaling (a residual's length fields are static configuration, and stacking needs equal
   static configuration);
2. every target is padded (with a mask) to the largest target bucket of the batch, every source
   to the largest source bucket, and each pair's objective is prepared
   (:func:`splatreg.solvers.base.prepare_objective`: spatial index, normals, samples) -- one
   compiled preparation program reused by every pair;
3. the prepared objectives are stacked on a leading ``pairs`` axis, the batch is padded to a
   multiple of the device count and laid out with ``NamedSharding(Mesh(devices, ("pairs",)),
   P("pairs"))``, and :func:`lm_solve_batch` runs once; ``jit`` follows the input sharding, so
   each device solves its share of the pairs;
4. each pose is mapped back to its pair's caller frames and packaged like
   :func:`splatreg.register` packages it.

:func:`lm_solve_batch` is the JAX-native part (re-exported as
``splatreg.functional.register_batch``): a pure function of stacked objectives that a user can call
inside their own ``jit``. Under ``vmap`` the ``while_loop`` runs until the slowest pair stops;
finished pairs are frozen (their carry is selected, not updated), so every pair's result equals its
own unbatched solve.
"""

from __future__ import annotations

import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from splatreg import _conditioning as cond
from splatreg.core.types import Gaussians, validate_gaussians, validate_transform
from splatreg.quality import QualityConfig, resolve_quality
from splatreg.solvers.base import Objective, prepare_objective, prepared_dtype
from splatreg.solvers.lm import LMParams, LMResult, _check_max_iters, lm_info, lm_params, lm_solve

__all__ = ["register_batch", "lm_solve_batch", "stack_objectives", "unstack", "shard_batch"]

_BATCH_INITS = ("global",)


# --------------------------------------------------------------------------- pure core


def lm_solve_batch(objectives: Objective, T0s, params: LMParams | None = None, *,
                   max_iters: int = 50) -> LMResult:
    """Pure batched LM: ``vmap`` of :func:`splatreg.solvers.lm.lm_solve` over a leading axis.

    Args:
        objectives: an :class:`~splatreg.solvers.base.Objective` whose array leaves carry a
            leading batch axis ``B`` (see :func:`stack_objectives`).
        T0s: ``(B, 4, 4)`` initial poses (the objectives' dtype).
        params: shared :class:`~splatreg.solvers.lm.LMParams` (``None`` = defaults).
        max_iters: iteration cap (static).

    Returns:
        an :class:`~splatreg.solvers.lm.LMResult` whose leaves have the leading axis ``B``.
        Jit it with ``equinox.filter_jit`` (residual configs hold static fields).
    """
    dtype = prepared_dtype(objectives)
    params = lm_params(dtype) if params is None else params
    core = lambda o, t: lm_solve(o, t, params, max_iters=max_iters)  # noqa: E731
    return eqx.filter_vmap(core)(objectives, jnp.asarray(T0s, dtype))


_lm_batch_jit = eqx.filter_jit(lm_solve_batch)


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
    from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

    mesh = Mesh(np.asarray(devices), ("pairs",))
    sharding = NamedSharding(mesh, P("pairs"))
    return jax.tree_util.tree_map(lambda x: jax.device_put(x, sharding), tree)


# --------------------------------------------------------------------------- shell helpers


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


def _normalizers(targets, sources):
    """Per-pair centroids with one shared length (median target RMS radius)."""
    norms = [cond.make_normalizer(t, s) for t, s in zip(targets, sources)]
    L = float(np.median([n.L for n in norms]))
    return [cond.Normalizer(n.c_t, n.c_s, L) for n in norms]


def _default_residuals(targets, q):
    """The :func:`splatreg.api.default_residuals` set, built from the target whose automatic SDF
    width is the batch median (one shared config; stacking needs equal static fields)."""
    from splatreg import api

    sig = [api._auto_sdf_sigma(t) for t in targets]
    return api.default_residuals(targets[int(np.argsort(sig)[len(sig) // 2])], q)


def _initial_poses(init, targets, sources, norms, transform):
    B = len(targets)
    if init is None:
        return [n.to_normalized(np.eye(4)) for n in norms], [{"init": "identity"}] * B
    if isinstance(init, str):
        if init not in _BATCH_INITS:
            raise ValueError(f"init: expected None, a (B, 4, 4) array or 'global', got {init!r}")
        from splatreg.align import global_align

        out, extra = [], []
        for t, s, n in zip(targets, sources, norms):  # one compiled sweep, looped per pair
            t0 = time.perf_counter()
            T, info = global_align(cond.normalize(t, n.c_t, n.L), cond.normalize(s, n.c_s, n.L),
                                   transform=transform)
            out.append(np.asarray(T, np.float64))
            extra.append({"init": "global", "init_info": info,
                          "init_s": time.perf_counter() - t0})
        return out, extra
    T0 = np.asarray(validate_transform(np.asarray(init, np.float64), "init"), np.float64)
    if T0.shape != (B, 4, 4):
        raise ValueError(f"init: expected shape ({B}, 4, 4) for {B} pairs, got {T0.shape}")
    return [n.to_normalized(T) for n, T in zip(norms, T0)], [{"init": "matrix"}] * B


def _prepare_all(residuals, targets, sources, norms, transform, q):
    """Normalise and bucket-pad every pair, then prepare all objectives in one vmapped, compiled
    call; a per-pair loop (one compiled program per residual, reused) when a ``Prior``'s pose
    differs per pair, the splats' layouts differ, or a residual's ``prepare`` needs concrete
    values (the point-to-plane / SDF normal estimation does)."""
    nt = max(cond.bucket_size(len(t)) for t in targets)
    ns = max(cond.bucket_size(len(s)) for s in sources)
    tg, sg, tm, sm = [], [], [], []
    for t, s, n in zip(targets, sources, norms):
        a, am = cond.pad_gaussians(cond.normalize(t, n.c_t, n.L), nt)
        b, bm = cond.pad_gaussians(cond.normalize(s, n.c_s, n.L), ns)
        tg.append(_geometry_only(a))
        sg.append(_geometry_only(b))
        tm.append(am)
        sm.append(bm)
    scaled = tuple(cond.rescale_residual(r, norms[0]) for r in residuals)
    same = all(jax.tree_util.tree_structure(g) == jax.tree_util.tree_structure(tg[0]) for g in tg)
    same &= all(jax.tree_util.tree_structure(g) == jax.tree_util.tree_structure(sg[0]) for g in sg)
    key = (scaled, q, transform)
    if not (_has_prior(residuals) or not same or _unbatchable(key)):
        try:
            stacked = _prepare_batched(scaled, q, transform, _stack(tg), _stack(sg),
                                       jnp.stack(tm), jnp.stack(sm))
            # residual configs and weights are shared: pair 0 stands in for every pair's info
            return [unstack(stacked, 0)] * len(targets), stacked
        except _HOST_ONLY:  # a residual's prepare needs concrete values (host-side numpy)
            try:
                _NOT_VMAPPABLE.add(key)
            except TypeError:
                pass
    return [prepare_objective([cond.rescale_residual(r, n) for r in residuals], a, b,
                                  transform=transform, quality=q, target_mask=am,
                                  source_mask=bm)[0]
                for a, b, am, bm, n in zip(tg, sg, tm, sm, norms)], None


_HOST_ONLY = (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError,
              jax.errors.TracerBoolConversionError, jax.errors.TracerIntegerConversionError)
_NOT_VMAPPABLE: set = set()  # residual configs whose prepare cannot be traced (loop instead)


def _unbatchable(key) -> bool:
    try:
        return key in _NOT_VMAPPABLE
    except TypeError:  # an unhashable user config: just try
        return False


def _stack(xs):
    return jax.tree_util.tree_map(lambda *v: jnp.stack(v), *xs)


def _geometry_only(g: Gaussians) -> Gaussians:
    """The fields the solve residuals read (colours and extras dropped, arrays as jax)."""
    return Gaussians(means=jnp.asarray(g.means), quats=jnp.asarray(g.quats),
                     scales=jnp.asarray(g.scales), opacities=jnp.asarray(g.opacities),
                     colors=None, log_scales=g.log_scales, extras=None)


@eqx.filter_jit
def _prepare_batched(residuals, q, transform, targets, sources, tmasks, smasks):
    def one(t, s, a, b):
        return prepare_objective(residuals, t, s, transform=transform, quality=q,
                                 target_mask=a, source_mask=b)[0]

    return eqx.filter_vmap(one)(targets, sources, tmasks, smasks)


def _has_prior(residuals):
    from splatreg.residuals.prior import Prior

    return any(isinstance(r, Prior) for r in residuals)


def _resolve_devices(devices):
    devices = jax.local_devices() if devices is None else list(devices)
    if not devices:
        raise ValueError("devices: empty; pass None (all local devices) or a list of jax devices")
    for i, d in enumerate(devices):
        if not isinstance(d, jax.Device):
            raise ValueError(f"devices[{i}]: expected a jax.Device, got {type(d).__name__}")
    return devices


def _pad_batch(objs, stacked, T0s, n_dev):
    """Stack (when not yet stacked) and repeat pair 0 so the batch divides evenly across the
    devices (the extra results are dropped)."""
    extra = (-len(objs)) % n_dev
    if stacked is None:
        stacked = stack_objectives(objs + [objs[0]] * extra)
    elif extra:
        stacked = jax.tree_util.tree_map(
            lambda x: jnp.concatenate([x, jnp.repeat(x[:1], extra, 0)], 0), stacked)
    return stacked, np.concatenate([T0s, np.repeat(T0s[:1], extra, 0)], 0)


# --------------------------------------------------------------------------- shell


def register_batch(targets, sources, *, residuals=None, init=None, transform="se3",
                   backend="builtin", max_iters=None, quality="full", devices=None):
    """Register ``sources[i]`` onto ``targets[i]`` for every pair in one compiled, vmapped solve.

    Args:
        targets, sources: equal-length sequences of :class:`~splatreg.core.types.Gaussians`.
        residuals: one residual list shared by every pair (``None`` = the
            :func:`splatreg.api.default_residuals` set, its automatic SDF width taken from the
            batch-median target).
        init: ``None`` (identity), a ``(B, 4, 4)`` array of initial poses, or ``"global"``
            (:func:`splatreg.align.global_align` per pair: a Python loop over one compiled
            sweep, before the batched solve).
        transform: ``"se3"`` or ``"sim3"``.
        backend: only ``"builtin"`` (the vmapped LM); other engines raise ``ValueError``.
        max_iters: iteration cap (``None`` = the quality's ``max_iters``).
        quality: anything :func:`splatreg.quality.resolve_quality` accepts, resolved once for the
            largest pair.
        devices: the ``jax.Device`` list to split the pairs across (``None`` = all local devices).

    Returns:
        a list of :class:`~splatreg.core.types.RegisterResult`, one per pair, ``T`` in that pair's
        caller frames; ``info`` as :func:`splatreg.register` (``timings`` holds the batch-wide
        ``prepare_s`` / ``solve_s`` / ``register_s`` and ``batch_size``, ``n_devices``).

    Differences from looping :func:`splatreg.register`: one length ``L`` conditions every pair
    (``register`` uses each pair's own), and ``quality`` and the default SDF width are resolved
    once for the batch, so results agree with the loop to solver tolerance, not bit for bit.

    Raises:
        ValueError: empty or unequal-length inputs, a non-Gaussians entry, bad ``transform``,
            ``init``, ``backend``, ``max_iters`` or ``devices``.
    """
    from splatreg.api import _check_choice, _package

    t0 = time.perf_counter()
    _check_choice(transform, "transform", ("se3", "sim3"))
    _check_choice(backend, "backend", ("builtin",))
    targets, sources = _check_pairs(targets, sources)
    devs = _resolve_devices(devices)
    q = quality if isinstance(quality, QualityConfig) else resolve_quality(
        quality, target_anchors=max(map(len, targets)), source_anchors=max(map(len, sources)))
    iters = _check_max_iters(max_iters, q.max_iters)
    norms = _normalizers(targets, sources)
    Tn0, extras = _initial_poses(init, targets, sources, norms, transform)
    res_list = list(residuals) if residuals is not None else _default_residuals(targets, q)
    objs, stacked = _prepare_all(res_list, targets, sources, norms, transform, q)
    B = len(objs)
    stacked, T0s = _pad_batch(objs, stacked, np.stack(Tn0), len(devs))
    dtype = prepared_dtype(objs[0])
    stacked, T0s = shard_batch((stacked, jnp.asarray(T0s, dtype)), devs)
    jax.block_until_ready(stacked)
    t1 = time.perf_counter()
    out = jax.device_get(_lm_batch_jit(stacked, T0s, lm_params(dtype), max_iters=iters))
    t2 = time.perf_counter()
    timings = {"prepare_s": t1 - t0, "solve_s": t2 - t1, "batch_size": B, "n_devices": len(devs)}
    results = []
    for i in range(B):
        r = unstack(out, i)
        info = lm_info(r, objs[i], quality_label=q.label, timings=dict(timings), backend="builtin")
        res = _package(norms[i].from_normalized(np.asarray(r.T, np.float64)), info, norms[i],
                       transform, q, extras[i])
        results.append(res)
    total = time.perf_counter() - t0
    for res in results:
        res.info["timings"]["register_s"] = total
    return results
