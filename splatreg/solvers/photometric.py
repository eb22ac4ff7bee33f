"""The coarse-to-fine Levenberg-Marquardt behind
:func:`splatreg.residuals.photometric.refine_photometric`.

One compiled ``lax.scan`` over every ladder level with one render linearisation per iteration
(see :func:`_ladder_lm`); the blur of the level is a traced leaf of the prepared photometric
state, so the levels share one program.
"""

from __future__ import annotations

import time
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from splatreg.core import lie

__all__ = ["solve_ladder"]


def _ladder_schedule(ladder, max_iters):
    """Per-evaluation ``(sigma, level, is_level_start)`` arrays: each level gets
    ``max(1, round(max_iters / L))`` steps plus one evaluation of its starting pose."""
    per_level = max(1, int(round(max_iters / len(ladder))))
    sig = [0.5 * f if f > 1 else 0.0 for f in ladder]
    level = np.repeat(np.arange(len(ladder)), per_level + 1)
    start = np.zeros(level.shape, bool)
    start[:: per_level + 1] = True
    return np.asarray(sig)[level], level, start


class _LMCarry(NamedTuple):
    T: Any  # current (accepted) pose
    H: Any
    g: Any
    cost: Any
    stats: dict
    P: Any  # candidate pose to evaluate next
    lam: Any
    n_acc: Any


def _ladder_lm(objective, T0, sigmas, starts, lam0):
    """Coarse-to-fine Levenberg-Marquardt with ONE linearisation per iteration (so the compiled
    program holds one copy of the render and its Jacobian).

    Each step evaluates the candidate pose ``P`` (at the blur of its level) with
    :func:`splatreg.solvers.base.evaluate` (which applies the IRLS weights once) and accepts it
    if its cost beats the current one. A level's first evaluation is of the pose accepted so far
    (costs at different blurs are not comparable, so the previous level's last, unchecked
    proposal is dropped rather than taken on trust). Then it solves
    ``(H + lambda diag(H)) delta = -g`` at the current pose for the next candidate
    ``T @ Exp(delta)``. Returns the final carry and the per-step ``(cost, accepted)`` history.
    """
    from splatreg.solvers.base import evaluate

    dtype = T0.dtype
    dof = objective.dof
    zero_stats = jax.eval_shape(lambda: evaluate(_at_sigma(objective, sigmas[0]), T0).stats[0])
    zero_stats = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), zero_stats)
    c0 = _LMCarry(T0, jnp.zeros((dof, dof), dtype), jnp.zeros((dof,), dtype),
                  jnp.asarray(jnp.inf, dtype), zero_stats, T0, jnp.asarray(lam0, dtype),
                  jnp.zeros((), jnp.int32))

    def body(c: _LMCarry, x):
        sigma, start = x
        P = jnp.where(start, c.T, c.P)  # a level starts from its accepted pose, re-evaluated
        ev = evaluate(_at_sigma(objective, sigma), P)
        ref = jnp.where(start, jnp.inf, c.cost)
        ok = jnp.isfinite(ev.cost) & (ev.cost < ref)
        pick = lambda a, b: jnp.where(ok, a, b)  # noqa: E731
        T, H, g, cost = pick(P, c.T), pick(ev.H, c.H), pick(ev.g, c.g), pick(ev.cost, c.cost)
        stats = jax.tree_util.tree_map(pick, ev.stats[0], c.stats)
        lam = jnp.where(start, lam0, jnp.where(ok, c.lam / 10.0, c.lam * 10.0))
        lam = jnp.clip(lam, 1e-10, 1e10)
        d = jnp.diag(H)
        A = H + jnp.diag(lam * jnp.maximum(d, 1e-9 * jnp.max(d) + jnp.finfo(dtype).tiny))
        delta = -jnp.linalg.solve(A, g)
        delta = jnp.where(jnp.all(jnp.isfinite(delta)), delta, 0.0)
        c = _LMCarry(T, H, g, cost, stats, lie.retract(T, delta), lam,
                     c.n_acc + (ok & ~start).astype(jnp.int32))
        return c, (cost, ok)

    return jax.lax.scan(body, c0, (sigmas, starts))


def _at_sigma(objective, sigma):
    return eqx.tree_at(lambda o: o.states[0].sigma, objective,
                       jnp.asarray(sigma, objective.states[0].sigma.dtype))


_ladder_lm_jit = eqx.filter_jit(_ladder_lm)


def solve_ladder(res, tn, sn, Tn, transform, max_iters, ladder):
    """Prepare the objective and run :func:`_ladder_lm`; returns
    ``(levels, T_n, final stats, prepare-done time)``."""
    from splatreg.solvers.base import prepare_objective

    objective, _ = prepare_objective([res], tn, sn, transform=transform)
    dtype = jnp.asarray(sn.means).dtype
    sig, level, start = _ladder_schedule(ladder, max_iters)
    jax.block_until_ready(objective)
    t1 = time.perf_counter()
    c, (cost, ok) = _ladder_lm_jit(objective, jnp.asarray(Tn, dtype), jnp.asarray(sig, dtype),
                                   jnp.asarray(start), 1e-4)
    c, cost, ok = jax.device_get((c, cost, ok))
    levels = []
    for k, f in enumerate(ladder):
        idx = np.flatnonzero(level == k)
        levels.append({"factor": f, "sigma": float(sig[idx[0]]), "n_iters": len(idx) - 1,
                       "n_accepted": int(ok[idx[1:]].sum()),
                       "cost_initial": float(cost[idx[0]]), "cost": float(cost[idx[-1]])})
    stats = {k: float(v) for k, v in c.stats.items()}
    E = np.linalg.solve(np.asarray(c.T, np.float64), np.asarray(c.P, np.float64))
    cos = np.clip((np.trace(E[:3, :3] / lie.host_scale(E)) - 1) / 2, -1, 1)
    stats["step_norm"] = float(np.hypot(np.arccos(cos), np.linalg.norm(E[:3, 3])))
    return levels, np.asarray(c.T, np.float64), stats, t1
