"""One trip of the builtin Levenberg-Marquardt loop (:mod:`splatreg.solvers.lm`): its carry,
the step, and the carry before the first trip.

A trip evaluates the start pose (the first), or takes a damped step from the carry's pose and
evaluates it (one shared correspondence search per shared search, then the assembly), and then
accepts or rejects it. Bounded searches (:func:`~splatreg.solvers.base.search_bounds`) add two
kinds of trip: a trial whose bound did not hold is evaluated again without it, and a loop that
stops on a bounded evaluation re-evaluates its final pose without one.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from splatreg.core import lie
from splatreg.solvers.base import (
    Evaluation, NormalEquations, Objective, Solver, assemble, search_bounds, shared_matches,
)
from splatreg.solvers.lm_report import (
    CONVERGED_COST, CONVERGED_GRADIENT, CONVERGED_STEP, NONFINITE, RUNNING, STALLED,
)

__all__ = ["Carry", "trip", "first_carry", "no_starts", "pick"]

_REJECTED_XTOL_MULT = 100.0  # a rejected step this small (x xtol) also ends the solve


class Carry(NamedTuple):
    """The loop's state: the accepted pose and its evaluation, the damping, counters, the stop
    reason, the cost history and the flags below."""

    T: Any
    ev: Evaluation
    lam: Any
    it: Any
    n_acc: Any
    reason: Any
    hist: Any
    step: Any
    first: Any  # the first trip: it evaluates the start pose
    start: tuple  # the start pose's matches (shared_matches), once the first trip has run
    redo: Any  # the last trial's bounded evaluation was not certified: evaluate it unbounded
    final: Any  # stopped on a bounded evaluation: re-evaluate the final pose unbounded
    bounded: Any  # ev came from a bounded search (its row diagnostics are not exact)


def _damping_diag(H):
    """Marquardt scaling ``diag(H)``, floored at ``1e-9 max(diag(H))`` so an unconstrained
    direction (a zero column) still gets damped."""
    d = jnp.diag(H)
    return jnp.maximum(d, 1e-9 * jnp.max(d) + jnp.finfo(d.dtype).tiny)


def _felt_damping(H):
    """The smallest damping that changes the step: a tenth of the smallest eigenvalue of the
    Marquardt-scaled ``D^-1/2 H D^-1/2`` (unit diagonal). Below it ``(H + lambda D)`` solves
    to the same step, so a rejected step would only be tried again unchanged."""
    d = jnp.sqrt(_damping_diag(H))
    mu = jnp.linalg.eigvalsh(H / d[:, None] / d[None, :])[0]
    return 0.1 * jnp.where(jnp.isfinite(mu), jnp.maximum(mu, 0), 0)


def _grad_small(ev: Evaluation, scale, params):
    g = jnp.max(jnp.abs(ev.g * scale))
    return g <= params.gtol * ev.cost + jnp.finfo(ev.cost.dtype).tiny


def trip(objective: Objective, solver: Solver, params, scale, hops, max_iters: int, c: Carry,
         exact: bool = True) -> Carry:
    """One trip of the loop: on the first, the evaluation of the start pose (``hops[0]``
    search hops, every row's start from the carry's ``ev.warm``); then a damped step, its
    evaluation (``hops[1]``) and the accept / reject test. One body, so the program holds one
    copy of the correspondence search.

    Searches with a bound (:func:`~splatreg.solvers.base.search_bounds`: the default set's
    truncated ICP) are exact within a few robust scales of the current iterate. A trial whose
    evaluation the bound did not certify is evaluated again, unbounded, on the next trip
    (nothing else changes); when the loop stops on a bounded evaluation, one more trip
    re-evaluates the final pose unbounded, so the reported diagnostics read exact distances."""
    ev, first = c.ev, c.first
    again = first | c.final  # evaluate the carry's own pose: no step
    delta = solver.solve(NormalEquations(ev.H, ev.g, c.lam, _damping_diag(ev.H)))
    finite_step = jnp.all(jnp.isfinite(delta)) & ~again
    delta = jnp.where(finite_step, delta, 0)
    T_try = jnp.where(again, c.T, lie.retract(c.T, delta))
    unbounded = again | c.redo
    bounds = search_bounds(objective, ev, c.T, unbounded) if exact else None
    m = shared_matches(objective, T_try, ev.warm, jnp.where(first, hops[0], hops[1]),
                       exact=exact, bounds=bounds)
    ev_try = assemble(objective, T_try, ev.scales, m, bounds)
    accept = first | (finite_step & jnp.isfinite(ev_try.cost) & (ev_try.cost_ref < ev.cost))
    step = jnp.where(first, jnp.inf, jnp.linalg.norm(delta / scale))
    decrease = ev.cost - ev_try.cost_ref
    T = jnp.where(accept, T_try, c.T)
    new_ev = pick(accept, ev_try, ev)
    lam = jnp.where(first, c.lam,
                    jnp.where(accept, jnp.maximum(c.lam / params.lambda_factor, params.lambda_min),
                              jnp.maximum(c.lam * params.lambda_factor, _felt_damping(ev.H))))
    small = jnp.where(accept, params.xtol, _REJECTED_XTOL_MULT * params.xtol)
    reason = jnp.select(
        [first & ~jnp.isfinite(ev_try.cost),
         first & _grad_small(ev_try, scale, params),
         first,
         finite_step & (step <= small),
         accept & (decrease <= params.ftol * ev.cost),
         accept & _grad_small(new_ev, scale, params),
         lam > params.lambda_max],
        [NONFINITE, CONVERGED_GRADIENT, RUNNING, CONVERGED_STEP, CONVERGED_COST,
         CONVERGED_GRADIENT, STALLED], RUNNING,
    ).astype(jnp.int32)
    it = c.it + (~first).astype(jnp.int32)
    hist = c.hist.at[it].set(new_ev.cost)
    start = pick(first, m, c.start)
    bounded = jnp.where(accept, ~unbounded & _any_bound(bounds), c.bounded)
    stops = (reason != RUNNING) | (it >= max_iters)
    stepped = Carry(T, new_ev, lam, it, c.n_acc + (accept & ~first).astype(jnp.int32), reason,
                     hist, step, jnp.zeros_like(first), start, jnp.zeros_like(first),
                     stops & bounded, bounded)
    final = c._replace(ev=ev_try, final=jnp.zeros_like(first), bounded=jnp.zeros_like(first))
    redo = c._replace(redo=jnp.ones_like(first))
    return pick(c.final, final, pick(ev_try.certified, stepped, redo))


def pick(which, a, b):
    """``a`` where ``which`` (a scalar bool), else ``b``, leaf by leaf."""
    return jax.tree_util.tree_map(lambda x, y: jnp.where(which, x, y), a, b)


def _any_bound(bounds) -> bool:
    """Whether any shared search carries a bound (static)."""
    return bounds is not None and any(b is not None for b in bounds)


def no_starts(objective: Objective) -> tuple:
    """``-1`` (no start) for every row of each shared search."""
    return tuple(jnp.full((objective.states[s.members[0]].source_points.shape[0],), -1, jnp.int32)
                 for s in objective.searches)


def first_carry(objective, T0, params, max_iters, seeds, exact) -> Carry:
    """The carry before the first trip: the start pose, placeholder evaluation and matches of
    the right structure (zeros; ``H`` the identity, so any solver's step is finite) with the
    search seeds as ``warm``."""
    dtype = T0.dtype

    def shapes():
        m = shared_matches(objective, T0, seeds, 1, exact=exact)
        return assemble(objective, T0, None, m), m

    ev, m = jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), jax.eval_shape(shapes))
    ev = ev._replace(H=jnp.eye(ev.H.shape[0], dtype=ev.H.dtype), scales=jnp.ones_like(ev.scales),
                     warm=tuple(jnp.asarray(w, jnp.int32) for w in seeds))
    zero, no = jnp.asarray(0, jnp.int32), jnp.asarray(False)
    return Carry(T0, ev, params.lambda_init, zero, zero, zero + RUNNING,
                  jnp.full((max_iters + 1,), jnp.nan, dtype), jnp.asarray(jnp.inf, dtype),
                  jnp.asarray(True), m, no, no, no)
