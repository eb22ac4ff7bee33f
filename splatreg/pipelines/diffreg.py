"""Differentiable registration: a pure ``register`` whose pose has gradients through the optimum.

:func:`register_fn` (re-exported as ``splatreg.functional.register``) prepares the objective and
runs the builtin Levenberg-Marquardt (:func:`splatreg.solvers.lm.lm_solve`) on ``(N, 3)`` point
arrays; it is pure and jit-able. Its derivative is **not** the derivative of the LM iterations:
it is defined by the implicit function theorem at the optimum (a ``jax.custom_vjp``).

At the optimum ``T*`` write the tangent objective ``f(delta; x) = 1/2 |r(T* Exp(delta); x)|^2``
(``x`` = target and source points, ``r`` the whitened residual vector,
:func:`splatreg.solvers.backends.whitened_residuals`). Optimality says ``g(0; x) = 0`` with
``g = df/d delta``; differentiating that identity gives

    d delta* / dx = -H^{-1} dg/dx,      H = d^2 f / d delta^2 at delta = 0,

and the pose ``T = T* Exp(delta*)`` moves by ``dT = T* hat(d delta*)``. The backward pass
therefore solves one ``dof x dof`` system with the exact Hessian ``H`` (``jax.hessian`` of ``f``)
and takes one vector-Jacobian product of ``g`` with respect to the points.

Correspondences are treated as fixed at the optimum: nearest neighbours are re-found under
``stop_gradient`` and an argmin is piecewise constant, so this is the exact derivative wherever
the assignment does not switch under an infinitesimal change of the points. Robust IRLS weights
are likewise held at their optimum values. The derivative with respect to ``T0`` is zero (the
optimum does not depend on where the solve started). The returned gradient is only meaningful
at a converged solve: run enough ``max_iters`` with tight tolerances (the defaults here).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from splatreg.core import lie
from splatreg.quality import QualityConfig
from splatreg.solvers.backends import whitened_residuals
from splatreg.solvers.base import evaluate, prepare_objective
from splatreg.solvers.lm import lm_params, lm_solve

__all__ = ["register_fn"]


def _default_residuals():
    from splatreg.residuals import ICP

    return (ICP(),)


def register_fn(target_points, source_points, T0=None, *, residuals=None, transform="se3",
                max_iters: int = 50, xtol=1e-12, polish_steps: int = 2, quality=None):
    """Pure, differentiable registration of ``source_points`` onto ``target_points``.

    Args:
        target_points: ``(M, 3)`` float array.
        source_points: ``(N, 3)`` float array (same dtype).
        T0: ``(4, 4)`` initial pose (``None`` = identity); gradients with respect to it are zero.
        residuals: residual configs (``None`` = ``(ICP(),)``, point-to-point nearest neighbour).
            The points are handed to each residual as the target / source; residuals that need
            ``Gaussians`` do not apply here.
        transform: ``"se3"`` or ``"sim3"``.
        max_iters: LM iteration cap (static).
        xtol: LM step tolerance (floored at ``10 eps`` of the dtype); tight by default so the
            optimum, where the implicit gradient is taken, is resolved.
        polish_steps: undamped Gauss-Newton steps after the LM (static). The LM's relative
            cost test stops within ``~sqrt(eps)`` of the optimum; these steps resolve it to
            ``~eps`` so the implicit gradient matches the solve's finite differences.
        quality: a :class:`~splatreg.quality.QualityConfig` (``None`` = full quality: every source
            point is used, no sampling).

    Returns:
        the ``(4, 4)`` pose taking source points into the target frame (input dtype).
        ``jax.grad`` / ``jax.vjp`` through it use the implicit function theorem at the optimum
        (see the module docstring). Unlike :func:`splatreg.register` there is no re-centring,
        bucket padding, validation or init search: this is the kernel-level function for use
        inside a user's ``jit`` / ``grad``.
    """
    res = tuple(_default_residuals() if residuals is None else residuals)
    q = QualityConfig() if quality is None else quality
    tp = jnp.asarray(target_points)
    sp = jnp.asarray(source_points, tp.dtype)
    T0 = jnp.eye(4, dtype=tp.dtype) if T0 is None else jnp.asarray(T0, tp.dtype)

    def objective(t, s):
        return prepare_objective(res, t, s, transform=transform, quality=q)[0]

    def forward(t, s, T_init):
        obj = objective(t, s)
        params = lm_params(t.dtype, xtol=xtol, ftol=0.0, gtol=0.0)
        T = lm_solve(obj, T_init, params, max_iters=max_iters).T
        return _polish(obj, T, polish_steps)

    def tangent_grad(delta, t, s, T_star):
        def f(d):
            r = whitened_residuals(objective(t, s), lie.retract(T_star, d))
            return 0.5 * jnp.sum(r * r)

        return jax.grad(f)(delta)

    @jax.custom_vjp
    def solve(t, s, T_init):
        return forward(t, s, T_init)

    def solve_fwd(t, s, T_init):
        T_star = forward(t, s, T_init)
        return T_star, (t, s, T_star, T_init)

    def solve_bwd(saved, T_bar):
        t, s, T_star, T_init = saved
        zero = jnp.zeros((lie_dof(transform),), t.dtype)
        H = jax.jacfwd(tangent_grad)(zero, t, s, T_star)
        _, pose_vjp = jax.vjp(lambda d: lie.retract(T_star, d), zero)
        v = pose_vjp(T_bar)[0]
        w = jnp.linalg.solve(0.5 * (H + H.T), v)
        _, g_vjp = jax.vjp(lambda tt, ss: tangent_grad(zero, tt, ss, T_star), t, s)
        t_bar, s_bar = g_vjp(-w)
        return t_bar, s_bar, jnp.zeros_like(T_init)

    solve.defvjp(solve_fwd, solve_bwd)
    return solve(tp, sp, T0)


def _polish(objective, T, steps: int):
    """``steps`` Gauss-Newton updates ``T <- T Exp(-H^-1 g)``; a step that is not finite, or
    that raises the cost beyond its round-off, is skipped."""
    for _ in range(steps):
        ev = evaluate(objective, T)
        delta = -jnp.linalg.solve(ev.H, ev.g)
        T_try = lie.retract(T, jnp.where(jnp.all(jnp.isfinite(delta)), delta, 0))
        slack = 1e3 * jnp.finfo(ev.cost.dtype).eps * jnp.abs(ev.cost)  # cost round-off
        ok = evaluate(objective, T_try).cost <= ev.cost + slack
        T = jnp.where(ok, T_try, T)
    return T


def lie_dof(transform: str) -> int:
    """Tangent dimension of ``transform`` (6 for ``"se3"``, 7 for ``"sim3"``)."""
    from splatreg.residuals.base import dof_of

    return dof_of(transform)
