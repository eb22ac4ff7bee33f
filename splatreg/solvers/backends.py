"""Solver backends and the one solve entry point, :func:`solve`.

``backend=`` picks the engine that minimises the prepared objective:

* ``"builtin"`` (default, fastest): :func:`splatreg.solvers.lm.run_lm`, closed-form Jacobians,
  one ``lax.while_loop``.
* ``"optimistix"``: ``optimistix.least_squares`` with ``optimistix.LevenbergMarquardt``.
* ``"jaxopt"``: ``jaxopt.LevenbergMarquardt`` (Cholesky on the materialised ``J^T J``).

Both external engines see the *same tangent problem*: ``y`` is the dimensionless tangent
``u = delta / [L, L, L, 1, ...]`` around the fixed initial pose, ``T(u) = T0 @ Exp(u * scale)``
(so their additive update is a right perturbation, the builtin convention), and the residual
vector stacks every term's rows whitened by ``sqrt(weight * irls)``. Correspondences are re-found
**inside the residual function** at every evaluation (nearest neighbours under
``stop_gradient``; their derivative vanishes), so one engine solve is the whole ICP; robust IRLS
weights are likewise recomputed per evaluation (same fixed point as the builtin). The engines
autodiff that function (the SDF rows carry the closed-form field gradient as their derivative).
The final pose is then scored by the builtin assembly, so ``info`` has the same fields and
meanings as the builtin's (``cost_history`` holds only the initial and final cost; the engines
expose no per-step history). ``stop_reason`` is ``"converged"``, ``"max_iters"`` or
``"nonfinite"``; ``info["engine_result"]`` carries the engine's own status.

``"pypose"`` / ``"theseus"`` are PyTorch engines in the reference library; a JAX objective
cannot be handed to them, so they raise :class:`UnsupportedBackendError` (both an ``ImportError``
and a ``ValueError``) pointing to the JAX engines. ``"gtsam"`` raises ``NotImplementedError`` as
documented (a factor-graph backend needs hand-written analytic factor Jacobians).
"""

from __future__ import annotations

import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from splatreg.core import lie
from splatreg.residuals.base import resolve_robust
from splatreg.solvers.base import (
    Objective, _robust_scale, _row_gate, evaluate, tangent_scale,
)
from splatreg.solvers.lm import (
    LMResult, _covariance, lm_info, prepare_run, run_lm,
)

__all__ = ["solve", "BACKENDS", "UnsupportedBackendError", "whitened_residuals",
           "run_optimistix", "run_jaxopt"]

BACKENDS = ("builtin", "optimistix", "jaxopt")
_TORCH_ENGINES = ("pypose", "theseus")


class UnsupportedBackendError(ImportError, ValueError):
    """A backend of the PyTorch reference that a JAX objective cannot use."""


def whitened_residuals(objective: Objective, T):
    """Stacked residual vector ``f`` with ``0.5 * |f|^2`` the objective's (IRLS) cost at ``T``.

    Each term's rows are scaled by ``sqrt(weight * irls_weight)`` (weights under
    ``stop_gradient``), masked rows are zero, and a truncation floor adds one constant entry.
    """
    out = []
    for res, st in zip(objective.residuals, objective.states):
        rows = res.rows(T, st)
        m = rows.mask
        r = jnp.where(m[:, None], rows.r, 0)
        e = jax.lax.stop_gradient(jnp.sqrt(jnp.sum(r * r, -1)))
        gate = _row_gate(rows, e)
        kernel = resolve_robust(res.robust)
        s = _robust_scale(kernel, e, m, gate)
        irls = jnp.ones_like(e) if kernel is None else kernel.row_weight(e, gate, s)
        w = jax.lax.stop_gradient(jnp.asarray(res.weight, r.dtype) * jnp.where(m, irls, 0))
        out.append((jnp.sqrt(w)[:, None] * r).reshape(-1))
        fv = jnp.asarray(rows.floor_value, r.dtype)
        rho_f = 0.5 * fv * fv if kernel is None else kernel.rho(fv, s)
        nf = jnp.asarray(rows.n_floor, r.dtype)
        out.append(jax.lax.stop_gradient(jnp.sqrt(2 * res.weight * nf * rho_f))[None])
    return jnp.concatenate(out)


def _pose_of(u, T0, scale):
    return lie.retract(T0, u * scale)


def _residual_fn(u, args):
    """Engine-facing residual: ``u`` may be wider than the objective's dtype (see below)."""
    objective, T0, scale = args
    T = _pose_of(u, T0.astype(u.dtype), scale.astype(u.dtype)).astype(T0.dtype)
    return whitened_residuals(objective, T).astype(u.dtype)


def _engine_dtype(dtype):
    """optimistix mixes its float64 damping into float32 operators under ``jax_enable_x64``; run
    the engine's own arithmetic in float64 then (the residuals keep the objective's dtype)."""
    return jnp.dtype(jnp.float64) if jax.config.jax_enable_x64 else jnp.dtype(dtype)


def _final(objective: Objective, T, T0, n_steps, converged, code, max_iters: int) -> LMResult:
    scale = tangent_scale(objective.length_scale, objective.dof, T.dtype)
    ev = evaluate(objective, T)
    cost0 = evaluate(objective, T0).cost
    start_cost = evaluate(objective, T0, ev.scales).cost_ref
    cov, ok = _covariance(ev.H, scale)
    hist = jnp.full((max_iters + 1,), jnp.nan, T.dtype).at[0].set(cost0)
    hist = hist.at[jnp.maximum(n_steps, 1)].set(ev.cost)
    return LMResult(
        T=T, cost=ev.cost, cost_history=hist, n_iters=n_steps, n_accepted=n_steps, reason=code,
        converged=converged, damping=jnp.asarray(jnp.nan, T.dtype),
        step_norm=jnp.asarray(jnp.nan, T.dtype), information=ev.H, covariance=cov,
        covariance_ok=ok, terms=ev.terms, n_valid=ev.n_valid, stats=ev.stats,
        start_cost=start_cost,
    )


@eqx.filter_jit
def _optimistix_core(objective: Objective, T0, rtol, atol, max_iters: int):
    import optimistix as optx

    dtype = T0.dtype
    scale = tangent_scale(objective.length_scale, objective.dof, dtype)
    solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol)
    y0 = jnp.zeros((objective.dof,), _engine_dtype(dtype))
    sol = optx.least_squares(_residual_fn, solver, y0, args=(objective, T0, scale),
                             max_steps=max(max_iters, 1), throw=False)
    T = _pose_of(sol.value.astype(dtype), T0, scale)
    ok = sol.result == optx.RESULTS.successful
    maxed = (sol.result == optx.RESULTS.max_steps_reached) | (
        sol.result == optx.RESULTS.nonlinear_max_steps_reached)
    code = jnp.where(ok, 0, jnp.where(maxed, 1, 2))
    return _final(objective, T, T0, sol.stats["num_steps"], ok, code, max_iters)


@eqx.filter_jit
def _jaxopt_core(objective: Objective, T0, xtol, gtol, max_iters: int):
    import jaxopt

    dtype = T0.dtype
    scale = tangent_scale(objective.length_scale, objective.dof, dtype)
    fun = lambda u, obj, t0, sc: _residual_fn(u, (obj, t0, sc))  # noqa: E731
    lm = jaxopt.LevenbergMarquardt(fun, maxiter=max(max_iters, 1), stop_criterion="madsen-nielsen",
                                   xtol=xtol, gtol=gtol, solver="cholesky", materialize_jac=True,
                                   implicit_diff=False, jit=True)
    u, state = lm.run(jnp.zeros((objective.dof,), dtype), objective, T0, scale)
    T = _pose_of(u, T0, scale)
    finite = jnp.all(jnp.isfinite(T))
    ok = finite & (state.iter_num < max(max_iters, 1))
    code = jnp.where(ok, 0, jnp.where(finite, 1, 2))
    return _final(objective, T, T0, state.iter_num, ok, code, max_iters)


_ENGINE_REASONS = ("converged", "max_iters", "nonfinite")


def _run_engine(core, name, residuals, target, source, T0, *, transform, max_iters, quality,
                target_mask, source_mask, tols, prepared_target=None):
    t0 = time.perf_counter()
    objective, q, dtype, T0, iters = prepare_run(
        residuals, target, source, T0, transform=transform, max_iters=max_iters,
        quality=quality, target_mask=target_mask, source_mask=source_mask,
        prepared_target=prepared_target)
    jax.block_until_ready(objective)
    t1 = time.perf_counter()
    floor = 10 * float(jnp.finfo(dtype).eps)  # finer tolerances are unreachable in this dtype
    tols = [jnp.asarray(max(float(t), floor) if floored else float(t), dtype)
            for t, floored in tols]
    res = jax.device_get(core(objective, T0, *tols, iters))
    t2 = time.perf_counter()
    code = int(res.reason)
    res = res._replace(reason=0)
    info = lm_info(res, objective, quality_label=q.label, backend=name,
                   timings={"prepare_s": t1 - t0, "solve_s": t2 - t1, "total_s": t2 - t0})
    hist = np.asarray(res.cost_history)
    info["cost_history"] = hist[np.isfinite(hist)]
    info["stop_reason"] = _ENGINE_REASONS[code]
    info["engine_result"] = _ENGINE_REASONS[code]
    info["damping"] = None
    return jnp.asarray(res.T, dtype), info


def run_optimistix(residuals, target, source, T0=None, *, transform="se3", max_iters=None,
                   quality=None, target_mask=None, source_mask=None, rtol=1e-8, atol=1e-8,
                   prepared_target=None):
    """``backend="optimistix"``: same inputs and ``(T, info)`` as :func:`run_lm`."""
    return _run_engine(_optimistix_core, "optimistix", residuals, target, source, T0,
                       transform=transform, max_iters=max_iters, quality=quality,
                       target_mask=target_mask, source_mask=source_mask,
                       tols=((rtol, True), (atol, True)), prepared_target=prepared_target)


def run_jaxopt(residuals, target, source, T0=None, *, transform="se3", max_iters=None,
               quality=None, target_mask=None, source_mask=None, xtol=1e-8, gtol=1e-12,
               prepared_target=None):
    """``backend="jaxopt"``: same inputs and ``(T, info)`` as :func:`run_lm`."""
    return _run_engine(_jaxopt_core, "jaxopt", residuals, target, source, T0,
                       transform=transform, max_iters=max_iters, quality=quality,
                       target_mask=target_mask, source_mask=source_mask,
                       tols=((xtol, True), (gtol, False)), prepared_target=prepared_target)


def _check_backend(backend) -> str:
    if not isinstance(backend, str):
        raise ValueError(f"backend: expected one of {BACKENDS}, got {backend!r}")
    key = backend.strip().lower()
    if key in _TORCH_ENGINES:
        raise UnsupportedBackendError(
            f"backend={backend!r} is a PyTorch engine of the reference library and cannot solve "
            f"splatreg's JAX objective; use backend='builtin' (default), 'optimistix' or 'jaxopt'"
        )
    if key == "gtsam":
        raise NotImplementedError(
            "backend='gtsam' is recognised but not implemented: a factor-graph backend needs "
            "hand-written analytic factor Jacobians; use 'builtin', 'optimistix' or 'jaxopt'"
        )
    if key not in BACKENDS:
        raise ValueError(
            f"backend: unknown {backend!r}; valid choices are 'builtin', 'optimistix', 'jaxopt'"
        )
    return key


def solve(residuals, target, source, T0=None, *, transform="se3", backend="builtin",
          max_iters=None, quality=None, target_mask=None, source_mask=None,
          prepared_target=None, **options):
    """The solve entry point: minimise ``residuals`` over the pose of ``source`` in ``target``.

    Args:
        residuals: a :class:`~splatreg.residuals.Residual` or a non-empty sequence of them.
        target, source: ``Gaussians``, ``Frame`` or ``(N, 3)`` points, handed to each residual.
        T0: initial ``(4, 4)`` pose taking source points into the target frame (``None`` =
            identity).
        transform: ``"se3"`` or ``"sim3"``.
        backend: ``"builtin"`` (default), ``"optimistix"`` or ``"jaxopt"`` (see the module
            docstring for ``"pypose"`` / ``"theseus"`` / ``"gtsam"``).
        max_iters: iteration cap (``None`` = the quality's ``max_iters``).
        quality: a resolved :class:`~splatreg.quality.QualityConfig` (``None``: its full-quality
            defaults); resolve a policy name with :func:`splatreg.quality.resolve_quality`.
        target_mask, source_mask: optional ``(N,)`` bool validity masks (padding False).
        prepared_target: the target's :class:`~splatreg.residuals.target.PreparedTarget`, built
            ahead for these residuals (``None``: built for this solve).
        **options: engine tolerances (builtin: ``xtol``, ``ftol``, ``gtol``, ``lambda_init``,
            ``solver``; optimistix: ``rtol``, ``atol``; jaxopt: ``xtol``, ``gtol``).

    Returns:
        ``(T, info)`` as documented in :func:`splatreg.solvers.lm.run_lm`.

    Raises:
        ValueError: unknown backend (naming the valid ones) or bad inputs;
        UnsupportedBackendError: ``"pypose"`` / ``"theseus"``; NotImplementedError: ``"gtsam"``.
    """
    key = _check_backend(backend)
    fn = {"builtin": run_lm, "optimistix": run_optimistix, "jaxopt": run_jaxopt}[key]
    return fn(residuals, target, source, T0, transform=transform, max_iters=max_iters,
              quality=quality, target_mask=target_mask, source_mask=source_mask,
              prepared_target=prepared_target, **options)
