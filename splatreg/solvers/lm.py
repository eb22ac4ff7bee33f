"""The builtin Levenberg-Marquardt: one ``lax.while_loop`` under ``jit``.

Entry points:

* :func:`run_lm` -- the shell. Validates, prepares every residual once
  (:func:`splatreg.solvers.base.prepare_objective`), runs the compiled core and returns
  ``(T, info)`` with plain-Python diagnostics. ``splatreg.register`` calls this (through
  :func:`splatreg.solvers.solve`).
* :func:`lm_solve` -- the pure compiled core over a prepared
  :class:`~splatreg.solvers.base.Objective`: jit / vmap-able (use ``equinox.filter_jit`` /
  ``equinox.filter_vmap`` when residual configs hold non-array fields), returns an
  :class:`LMResult` pytree.

Each iteration (the four visible steps of ICP, inside the loop):

1. **associate + linearise** at the trial pose: every residual re-finds its correspondences
   (spatial-index nearest neighbour for ICP) and returns rows and Jacobians (closed form for ICP
   and SDF, ``jax.jacfwd`` over the tangent otherwise);
2. **build** ``J^T W J`` and ``J^T W r`` (``dof x dof``) with the IRLS robust weight and the
   residual weight applied once (:func:`splatreg.solvers.base.evaluate`);
3. **solve** ``(J^T W J + lambda diag(D)) delta = -J^T W r`` (Marquardt scaling ``D = diag(H)``,
   floored) with the plugged :class:`~splatreg.solvers.base.Solver`;
4. **update** ``T <- T @ Exp(delta)`` if the trial cost (under the current robust scales) is
   lower (then ``lambda /= factor``), else keep ``T`` and raise ``lambda`` by ``factor``, to at
   least a tenth of the smallest eigenvalue of the scaled ``D^-1/2 H D^-1/2`` (a smaller damping
   gives the rejected step again); test convergence.

The trial pose's linearisation is reused as the next iterate's when accepted, so one iteration
costs one correspondence search and one assembly. The loop's first trip evaluates the start pose
through the same body (its search takes more hops from its seeds), so the compiled program holds
one copy of the search per stage; the start cost under the final robust scales is re-assembled
from the start's matches, without searching again. Terms that search the same target from the
same source sample (the ICP and SDF terms of one solve) share one search per evaluation
(:func:`~splatreg.solvers.base.evaluate`), warm-started from the previous iterate's answers
(:mod:`splatreg.search.warm`); shared arrays are passed to the compiled program once.
A term whose rows beyond its robust scale cost a constant (the default set's truncated ICP) needs
exact matches only within a bound a few scales out: rows whose previous distance, less how far
they moved, still exceeds it keep that lower bound unsearched (:func:`trip` checks the bound
held, and re-evaluates without it where it did not and once at the end).

Coarse to fine (``run_lm(coarse=...)``, what ``register`` uses from a cold start):
:func:`lm_solve_coarse_to_fine` first solves on every ``stride``-th source row with loose
tolerances, then on all rows from that pose, in one compiled program. Far from the optimum the
exact correspondence searches are slowest (queries off the surface, which no local certificate
covers), so the coarse stage runs an APPROXIMATE search instead: greedy descent over the target's
k-NN lists (:func:`splatreg.search.warm.greedy_nearest`; about 98% of its answers are the exact
ones, the rest a nearby anchor). Its pose only seeds the full stage, whose searches are exact,
so the solution is still a fixed point of the exact nearest-neighbour problem.

Stopping (``info["stop_reason"]``): ``"converged_step"`` (an accepted step with scaled norm
``<= xtol``, or a rejected one ``<= 100 xtol``: the damped Gauss-Newton direction cannot lower
the cost at that scale, typically correspondences switching at the optimum; the translation part
of the step is divided by the source's RMS radius), ``"converged_cost"`` (an accepted step
decreased the cost by ``<= ftol * cost``), ``"converged_gradient"`` (scaled gradient
``<= gtol * cost``, e.g. an exact fit), ``"max_iters"``, ``"nonfinite"`` (the initial cost is NaN
/ Inf) and ``"stalled"`` (damping exceeded ``lambda_max`` without a decrease). The first three
set ``converged``.
"""

from __future__ import annotations

import time
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from splatreg.core.device import to_device
from splatreg.core.validation import check_max_iters, initial_pose
from splatreg.program_store import stored_program
from splatreg.solvers.base import (
    DenseSolver, Objective, Solver, assemble, prepare_objective, prepared_dtype, tangent_scale,
)
from splatreg.solvers.lm_report import (
    CONVERGED_GRADIENT, CONVERGED_REASONS, CONVERGED_STEP, MAX_ITERS, RUNNING, STOP_REASONS,
    lm_info, worse_than_start,
)
from splatreg.solvers.lm_trip import Carry, first_carry, no_starts, trip

__all__ = [
    "LMParams", "LMResult", "lm_params", "lm_solve", "run_lm", "STOP_REASONS", "CONVERGED_REASONS",
    "lm_info", "initial_pose", "lm_solve_coarse_to_fine", "coarsen_objective",
    "auto_coarse_stride", "check_max_iters", "worse_than_start",
]

_XTOL = 1e-6  # default step tolerance (scaled), at least 100 eps of the dtype
_WARM_LAMBDA = 1e-4  # default initial damping, and a later stage's (it starts at an optimum)
# Damping floor. With Marquardt's diag(H) scaling a damping of 1e-6 already changes a step by
# about 1e-6 of itself; a lower floor only adds rejected iterations (one per factor of 10) when
# a step fails after a run of accepted ones.
_LAMBDA_MIN = 1e-6


class LMParams(NamedTuple):
    """Traced LM settings (changing them never recompiles)."""

    xtol: Any
    ftol: Any
    gtol: Any
    lambda_init: Any
    lambda_factor: Any
    lambda_min: Any
    lambda_max: Any


def lm_params(dtype=jnp.float32, *, xtol=None, ftol=1e-9, gtol=1e-10, lambda_init=_WARM_LAMBDA,
              lambda_factor=10.0, lambda_min=_LAMBDA_MIN, lambda_max=1e12) -> LMParams:
    """Build :class:`LMParams` in ``dtype``. ``xtol`` is floored at ``10 * eps`` and ``ftol`` at
    ``2 * eps`` of the dtype (a float32 solve cannot resolve finer steps or relative decreases).
    ``xtol=None``: ``max(1e-6, 100 eps)``, i.e. ``1e-6`` in float64 and ``1.2e-5`` in float32,
    where a step that small moves the cost by far less than its rounding, so the cost test
    cannot even tell whether it helped (it only adds a confirming iteration)."""
    eps = float(jnp.finfo(dtype).eps)
    xtol = max(_XTOL, 100 * eps) if xtol is None else xtol
    for name, v in (("xtol", xtol), ("ftol", ftol), ("gtol", gtol), ("lambda_init", lambda_init),
                    ("lambda_min", lambda_min), ("lambda_max", lambda_max)):
        if not isinstance(v, jax.core.Tracer) and not (np.isfinite(v) and v >= 0):
            raise ValueError(f"{name}: expected a finite value >= 0, got {v!r}")
    if not isinstance(lambda_factor, jax.core.Tracer) and not lambda_factor > 1:
        raise ValueError(f"lambda_factor: expected > 1, got {lambda_factor!r}")
    a = lambda v: to_device(v, dtype)  # noqa: E731
    return LMParams(a(_at_least(xtol, 10 * eps)), a(_at_least(ftol, 2 * eps)), a(gtol),
                    a(lambda_init), a(lambda_factor), a(lambda_min), a(lambda_max))


def _at_least(v, lo):
    return jnp.maximum(v, lo) if isinstance(v, jax.core.Tracer) else max(v, lo)


class LMResult(NamedTuple):
    """Output of :func:`lm_solve` (a pytree of arrays)."""

    T: Any  # (4, 4) final pose
    cost: Any  # final cost
    cost_history: Any  # (max_iters + 1,) cost after each iteration, NaN past n_iters
    n_iters: Any
    n_accepted: Any
    reason: Any  # index into STOP_REASONS
    converged: Any
    damping: Any  # final lambda
    step_norm: Any  # scaled norm of the last step
    information: Any  # (dof, dof) J^T W J at the final pose
    covariance: Any  # (dof, dof) inverse information (NaN when singular)
    covariance_ok: Any  # False when the information matrix is singular / ill-conditioned
    terms: Any  # (n_res,) per-residual cost at the final pose
    n_valid: Any  # (n_res,) valid rows per residual at the final pose
    stats: tuple  # per-residual scalar diagnostics at the final pose
    start_cost: Any = jnp.nan  # cost at the start pose under the final robust scales


def _covariance(H, scale):
    """Inverse of ``H`` when the dimensionless ``S H S`` is well conditioned, else NaN + flag."""
    Hs = H * scale[:, None] * scale[None, :]
    ev = jnp.linalg.eigvalsh(Hs)
    rcond = 1e3 * jnp.finfo(H.dtype).eps
    ok = jnp.all(jnp.isfinite(Hs)) & (ev[-1] > 0) & (ev[0] > rcond * ev[-1])
    inv = jnp.linalg.inv(jnp.where(ok, H, jnp.eye(H.shape[0], dtype=H.dtype)))
    return jnp.where(ok, inv, jnp.nan), ok


def lm_solve(objective: Objective, T0, params: LMParams | None = None, *, max_iters: int = 50,
             solver: Solver | None = None, warm=None) -> LMResult:
    """Pure compiled LM over a prepared objective (see the module docstring).

    Args:
        objective: from :func:`splatreg.solvers.base.prepare_objective`.
        T0: ``(4, 4)`` initial pose (the objective's dtype).
        params: :class:`LMParams` (traced); ``None`` uses :func:`lm_params` defaults.
        max_iters: iteration cap (static: sizes the cost history).
        solver: step :class:`~splatreg.solvers.base.Solver` (default :class:`DenseSolver`).
        warm: optional start of each shared correspondence search (an ``Evaluation.warm``-like
            tuple of ``(n,)`` anchor ids, ``-1`` for a row without one; ``None``: no row has
            one, and the first search starts each row from the index's cell starts, or from
            scratch without them).

    Returns:
        :class:`LMResult`.
    """
    return _lm_loop(objective, T0, params, max_iters, solver, warm)[0]


def _lm_loop(objective, T0, params, max_iters, solver, warm, exact: bool = True):
    """:func:`lm_solve` returning ``(LMResult, final Evaluation.warm)``; ``exact=False``: the
    greedy correspondence search of a coarse stage (see :func:`lm_solve_coarse_to_fine`).
    ``LMResult.start_cost`` is ``T0``'s cost under the final robust scales."""
    dtype = prepared_dtype(objective)
    params = lm_params(dtype) if params is None else params
    solver = DenseSolver() if solver is None else solver
    T0 = jnp.asarray(T0, dtype)
    scale = tangent_scale(objective.length_scale, objective.dof, dtype)
    # the start's search: seeds are neighbouring rows' answers, not the rows' own (a few greedy
    # hops each); without seeds, every row starts from scratch (-1)
    hops = (_SEED_HOPS, 1) if exact else (_ENTRY_HOPS, _COARSE_HOPS)
    seeds = no_starts(objective) if warm is None else tuple(warm)
    c = jax.lax.while_loop(
        lambda c: c.first | c.redo | c.final | ((c.reason == RUNNING) & (c.it < max_iters)),
        lambda c: trip(objective, solver, params, scale, hops, max_iters, c, exact),
        first_carry(objective, T0, params, max_iters, seeds, exact),
    )
    reason = jnp.where(c.reason == RUNNING, MAX_ITERS, c.reason)
    cov, ok = _covariance(c.ev.H, scale)
    converged = (reason >= CONVERGED_STEP) & (reason <= CONVERGED_GRADIENT)
    # the solver's own measure at the start, for "never worse than the start" (from the
    # start's matches: no second search there)
    start_cost = assemble(objective, T0, c.ev.scales, c.start).cost_ref
    return _result(c, reason, cov, ok, converged, start_cost), c.ev.warm


def _result(c: Carry, reason, cov, ok, converged, start_cost) -> LMResult:
    return LMResult(
        T=c.T, cost=c.ev.cost, cost_history=c.hist, n_iters=c.it, n_accepted=c.n_acc,
        reason=reason, converged=converged, damping=c.lam, step_norm=c.step,
        information=c.ev.H, covariance=cov, covariance_ok=ok, terms=c.ev.terms,
        n_valid=c.ev.n_valid, stats=c.ev.stats, start_cost=start_cost,
    )


_lm_jit = eqx.filter_jit(lm_solve)

_SEED_HOPS = 3  # greedy hops from a neighbouring row's answer (see _fine_seeds)
_COARSE_HOPS = 4  # coarse stage: greedy hops from the previous iterate's answers
_ENTRY_HOPS = 8  # coarse stage: greedy hops from a strided-anchor start (first evaluation)
_COARSE_XTOL = 1e-4  # a coarse stage stops at this scaled step (its optimum is a sample's)
_COARSE_FTOL = 1e-6


def coarsen_objective(objective: Objective, stride: int) -> Objective:
    """Every ``stride``-th source row of each builtin residual state (those with
    ``source_points`` / ``source_mask``), its weight multiplied by (valid rows before) / (valid
    rows after), so each term keeps its share of the cost; other states are unchanged (pure).
    Terms sharing a sample get the same rows, so their shared searches stay shared."""
    residuals, states = [], []
    every = lambda a: a[::stride]  # noqa: E731

    for r, st in zip(objective.residuals, objective.states):
        rows = getattr(st, "source_points", None)
        if stride > 1 and hasattr(st, "source_mask") and rows is not None \
                and rows.shape[0] >= 2 * stride:
            full = jnp.sum(st.source_mask)
            st = eqx.tree_at(lambda s: (s.source_points, s.source_mask), st,
                             (every(st.source_points), every(st.source_mask)))
            ratio = full / jnp.maximum(jnp.sum(st.source_mask), 1)
            r = eqx.tree_at(lambda x: x.weight, r, r.weight * ratio.astype(r.weight.dtype))
        residuals.append(r)
        states.append(st)
    return Objective(tuple(residuals), tuple(states), objective.length_scale, objective.transform,
                     objective.searches)


def lm_solve_coarse_to_fine(objective: Objective, T0, params: LMParams | None = None, *,
                            max_iters: int = 50, solver: Solver | None = None,
                            stride: int = 8):
    """Two LM stages in one program: every ``stride``-th source row first (loose tolerances:
    scaled step ``1e-4``, relative decrease ``1e-6``; the greedy approximate correspondence
    search), then all rows from that pose with ``params`` (exact searches; initial damping at
    most a warm start's, since it starts at the coarse optimum).

    Far from the optimum most of the iterations happen on the cheap sample, and the full-size
    correspondence searches start near the surface, where they are fastest. Each stage has
    ``max_iters``. Returns ``(fine LMResult, coarse LMResult)``; the fine one is the solution
    (its cost, history, covariance are the full problem's).
    """
    dtype = prepared_dtype(objective)
    params = lm_params(dtype) if params is None else params
    loose = params._replace(xtol=jnp.maximum(params.xtol, _COARSE_XTOL).astype(dtype),
                            ftol=jnp.maximum(params.ftol, _COARSE_FTOL).astype(dtype))
    coarse, warm = _lm_loop(coarsen_objective(objective, stride), T0, loose, max_iters, solver,
                            None, exact=False)
    T1 = jnp.where(jnp.all(jnp.isfinite(coarse.T)), coarse.T, jnp.asarray(T0, dtype))
    # the full-size stage starts at the coarse optimum: no more damping than a warm start
    warm_params = params._replace(
        lambda_init=jnp.minimum(params.lambda_init, _WARM_LAMBDA).astype(dtype))
    fine = _lm_loop(objective, T1, warm_params, max_iters, solver,
                    _fine_seeds(objective, warm, stride))[0]
    return fine, coarse


def _fine_seeds(objective: Objective, warm, stride: int) -> tuple:
    """Start anchors of the full stage's searches: for each full row, the coarse answer of the
    nearer (in the source) of the two coarse rows around it (rows are in spatial order, so that
    anchor is a few point spacings from the row's own answer)."""
    out = []
    for search, w in zip(objective.searches, warm):
        p = objective.states[search.members[0]].source_points
        n, nc = p.shape[0], w.shape[0]
        lo = jnp.minimum(jnp.arange(n) // stride, nc - 1)
        hi = jnp.minimum(lo + 1, nc - 1)
        d_lo = jnp.sum((p - p[jnp.minimum(lo * stride, n - 1)]) ** 2, -1)
        d_hi = jnp.sum((p - p[jnp.minimum(hi * stride, n - 1)]) ** 2, -1)
        out.append(jnp.where(d_hi < d_lo, w[hi], w[lo]))
    return tuple(out)


@stored_program(name="splatreg.solvers.lm._run_compiled")
def _run_compiled(objective, T0, params, max_iters, solver, stride):
    if stride > 1:
        res, coarse = lm_solve_coarse_to_fine(objective, T0, params, max_iters=max_iters,
                                              solver=solver, stride=stride)
        return res, (coarse.n_iters, coarse.cost, coarse.start_cost)
    nan = jnp.asarray(jnp.nan, prepared_dtype(objective))
    return lm_solve(objective, T0, params, max_iters=max_iters, solver=solver), (
        jnp.zeros((), jnp.int32), nan, nan)


# --------------------------------------------------------------------------- shell


def prepare_run(residuals, target, source, T0, *, transform, max_iters, quality, target_mask,
                source_mask, prepared_target=None):
    """The host-side prologue every engine shares: ``(objective, quality config, dtype, T0,
    iteration cap)`` with ``T0`` validated and cast, ``max_iters`` defaulted from the quality."""
    objective, q = prepare_objective(residuals, target, source, transform=transform,
                                     quality=quality, target_mask=target_mask,
                                     source_mask=source_mask, prepared_target=prepared_target)
    dtype = prepared_dtype(objective)
    return objective, q, dtype, initial_pose(T0, dtype), check_max_iters(max_iters, q.max_iters)


def run_lm(residuals, target, source, T0=None, *, transform: str = "se3", max_iters=None,
           quality=None, solver: Solver | None = None, target_mask=None, source_mask=None,
           xtol=None, ftol=1e-9, gtol=1e-10, lambda_init=1e-4, coarse=None,
           prepared_target=None):
    """Register ``source`` onto ``target`` with the builtin LM; returns ``(T, info)``.

    Args:
        residuals: a :class:`~splatreg.residuals.Residual` or a sequence of them.
        target, source: ``Gaussians``, ``Frame`` or ``(N, 3)`` points, handed to each residual.
        T0: initial ``(4, 4)`` pose (``None`` = identity); taking source into the target frame.
        transform: ``"se3"`` (dof 6) or ``"sim3"`` (dof 7).
        max_iters: iteration cap; ``None`` takes ``quality.max_iters``.
        quality: a resolved :class:`~splatreg.quality.QualityConfig` (``None``: its full-quality
            defaults); resolve a policy name with :func:`splatreg.quality.resolve_quality`.
        solver: step solver (default :class:`~splatreg.solvers.base.DenseSolver`).
        target_mask, source_mask: optional ``(N,)`` bool validity masks (padding False).
        xtol, ftol, gtol, lambda_init: convergence tolerances and initial damping (traced;
            ``xtol=None``: :func:`lm_params`' dtype-aware default).
        coarse: ``None`` / ``1`` (one stage), a stride ``>= 2`` (first solve on every
            ``coarse``-th source row, :func:`lm_solve_coarse_to_fine`, then on all of them) or
            ``"auto"`` (:func:`auto_coarse_stride`; what ``register`` uses from a cold start).
        prepared_target: the target's :class:`~splatreg.residuals.target.PreparedTarget`, built
            ahead (``None``: built here, see :func:`~splatreg.solvers.base.prepare_objective`).

    Returns:
        ``(T, info)``: ``T`` the ``(4, 4)`` pose (input dtype); ``info`` a dict with ``cost``,
        ``cost_history`` (numpy, ``n_iters + 1`` entries), ``n_iters``, ``n_accepted``,
        ``converged``, ``stop_reason``, ``rmse`` / ``overlap`` (of the first ICP-like term, else
        ``None``), ``scale``, ``information`` (numpy ``(dof, dof)`` ``J^T W J``),
        ``covariance`` (its inverse, ``None`` when singular), ``residuals`` (per-term breakdown:
        ``type``, ``weight``, ``cost``, ``n_valid`` and the term's diagnostics), ``timings``
        (``prepare_s``, ``solve_s`` incl. any compilation, ``total_s``), ``quality`` (label),
        ``transform``, ``backend`` (``"builtin"``), ``damping``, ``start_cost`` and
        ``worse_than_start`` (see :func:`worse_than_start`; then ``converged`` is False); with
        ``coarse``, also ``coarse_iters``, ``coarse_stride`` and ``coarse_worse_than_start``
        (the coarse stage against its own start; ``n_iters`` counts the full-size stage).

    Raises:
        ValueError: bad residuals, inputs, transform, quality, ``T0`` or ``max_iters``.
    """
    t0 = time.perf_counter()
    objective, q, dtype, T0, iters = prepare_run(
        residuals, target, source, T0, transform=transform, max_iters=max_iters,
        quality=quality, target_mask=target_mask, source_mask=source_mask,
        prepared_target=prepared_target)
    params = lm_params(dtype, xtol=xtol, ftol=ftol, gtol=gtol, lambda_init=lambda_init)
    stride = _check_coarse(coarse, objective)
    jax.block_until_ready(objective)
    t1 = time.perf_counter()
    res, (n_c, c_cost, c_start) = jax.device_get(
        _run_compiled(objective, T0, params, iters, solver, stride))
    extra = {"coarse_iters": int(n_c), "coarse_stride": stride,
             "coarse_worse_than_start": worse_than_start(float(c_cost), float(c_start))} \
        if stride > 1 else None
    t2 = time.perf_counter()
    timings = {"prepare_s": t1 - t0, "solve_s": t2 - t1, "total_s": t2 - t0}
    info = lm_info(res, objective, quality_label=q.label, timings=timings, backend="builtin",
                   extra=extra)
    return jnp.asarray(res.T, dtype), info


_COARSE_MIN_ROWS = 2048  # rows the coarse stage keeps at least
_COARSE_FROM_ROWS = 16384  # "auto" coarsens from this many source rows


def auto_coarse_stride(objective: Objective) -> int:
    """``coarse="auto"``: the power-of-two stride leaving >= 2048 rows of the largest builtin
    source sample, when it has >= 16384 rows; else 1 (one stage)."""
    rows = max([int(st.source_points.shape[0]) for st in objective.states
                if getattr(st, "source_points", None) is not None
                and hasattr(st, "source_mask")] or [0])
    if rows < _COARSE_FROM_ROWS:
        return 1
    return 1 << int(np.floor(np.log2(rows / _COARSE_MIN_ROWS)))


def _check_coarse(coarse, objective: Objective) -> int:
    if coarse is None:
        return 1
    if isinstance(coarse, str) and coarse == "auto":
        return auto_coarse_stride(objective)
    if isinstance(coarse, bool) or not hasattr(coarse, "__index__") or coarse < 1:
        raise ValueError(f"coarse: expected None, 'auto' or an int stride >= 1, got {coarse!r}")
    return int(coarse)
