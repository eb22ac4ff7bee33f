"""What every solver shares: the :class:`Solver` step interface and the prepared objective.

* :class:`Solver` solves the damped normal equations ``(J^T W J + lambda D) delta = -J^T W r``
  for one step (:class:`DenseSolver` is the default: a dense LU solve of the 6x6 / 7x7 system).
* :func:`prepare_objective` validates the inputs, checks the resolved quality, builds (or
  takes) the target's :class:`~splatreg.residuals.target.PreparedTarget` and one source sample
  per sample size, and runs every residual's ``prepare`` **once** with them, returning an
  :class:`Objective` pytree whose ``searches`` name the terms sharing one correspondence search.
* :func:`evaluate` is the one assembly path for every residual term, used inside the compiled
  loops: rows and Jacobians from each residual, masked rows zeroed, the robust IRLS weight and the
  residual ``weight`` applied exactly once, ``J^T W J`` / ``J^T W r`` accumulated (``dof x dof``),
  and the cost ``sum_k weight_k * (sum_i rho_k(||r_ki||) + n_floor_k * rho_k(floor_k))`` with
  ``rho(e) = e^2 / 2`` without a robust kernel.
"""

from __future__ import annotations

import abc
from typing import Any, NamedTuple, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from splatreg.core.device import to_device
from splatreg.core.types import Frame, Gaussians
from splatreg.core.quality_config import QualityConfig
from splatreg.residuals.base import (
    PreparedResidual, Residual, SearchBound, Truncated, dof_of, mask_of, points_of,
    resolve_robust, sample_rows, spatial_order,
)
from splatreg.residuals.target import PreparedTarget, merge_needs, prepare_target

__all__ = [
    "Solver", "DenseSolver", "NormalEquations", "Objective", "Evaluation", "Search",
    "prepare_objective", "evaluate", "search_bounds", "shared_matches", "assemble",
    "tangent_scale", "prepared_dtype", "target_needs",
]


class NormalEquations(NamedTuple):
    """One damped step problem: ``(H + damping * diag(D)) delta = -g``.

    ``H = J^T W J`` ``(dof, dof)``, ``g = J^T W r`` ``(dof,)``, ``damping`` the LM ``lambda``,
    ``D`` ``(dof,)`` the (Marquardt) diagonal scaling.
    """

    H: Any
    g: Any
    damping: Any
    D: Any


class Solver(eqx.Module):
    """Step solver plugged into the builtin Levenberg-Marquardt (pure, jit-able)."""

    @abc.abstractmethod
    def solve(self, problem: NormalEquations):
        """Solve the damped normal equations ``(J^T W J + lambda D) delta = -J^T W r``; return
        ``delta`` ``(dof,)``."""


class DenseSolver(Solver):
    """Dense LU solve of the small damped system (the default)."""

    def solve(self, problem: NormalEquations):
        A = problem.H + jnp.diag(problem.damping * problem.D)
        return -jnp.linalg.solve(A, problem.g)


class Search(NamedTuple):
    """One correspondence search shared by the terms ``members`` (indices into the objective's
    residuals; one source sample, one target hop graph); ``cap``: the term whose rejection
    distance bounds it (``None``: some member reads every exact match)."""

    members: tuple
    cap: int | None = None


class Objective(eqx.Module):
    """A prepared least-squares objective: residual configs, their once-per-solve states, the
    transform kind, the length scale used to make the translation tangent dimensionless, and
    the shared correspondence ``searches`` (static :class:`Search` tuples)."""

    residuals: tuple
    states: tuple
    length_scale: Any
    transform: str = eqx.field(static=True)
    searches: tuple = eqx.field(static=True, default=())

    @property
    def dof(self) -> int:
        return dof_of(self.transform)


class Evaluation(NamedTuple):
    """Assembled objective at one pose (all small arrays; safe to carry in a loop)."""

    H: Any  # (dof, dof) J^T W J
    g: Any  # (dof,) J^T W r
    cost: Any  # scalar, robust scales of this pose
    cost_ref: Any  # scalar, robust scales handed in (for accept / reject)
    scales: Any  # (n_res,) robust scales used (1 where no kernel)
    terms: Any  # (n_res,) per-residual cost
    n_valid: Any  # (n_res,) valid rows per residual
    stats: tuple  # per-residual dict of scalar diagnostics
    warm: tuple = ()  # per shared correspondence search: its answers (next search's start)
    found: tuple = ()  # their distances (lower bounds where a bounded search skipped a row)
    certified: Any = True  # every bounded search's bound held (see assemble)


def tangent_scale(length_scale, dof: int, dtype):
    """Per-dof scale ``[L, L, L, 1, 1, 1(, 1)]``: ``delta / scale`` is dimensionless."""
    one = jnp.ones((dof - 3,), dtype)
    return jnp.concatenate([jnp.full((3,), length_scale, dtype), one])


# --------------------------------------------------------------------------- assembly


def _robust_scale(kernel, e, mask, gate=None):
    """The kernel's fixed scale, or its adaptive scale over the rows of ``mask`` (``gate``:
    the rows' correspondence distances, :attr:`~splatreg.residuals.base.Rows.gate`)."""
    dtype = e.dtype
    if kernel is None:
        return jnp.ones((), dtype)
    if kernel.scale is not None:
        return jnp.asarray(kernel.scale, dtype)
    s = jnp.asarray(kernel.adaptive_scale(e, e if gate is None else gate, mask), dtype)
    return jnp.maximum(s, jnp.finfo(dtype).tiny ** 0.5)


def _row_gate(rows, e):
    """Each row's correspondence distance (the row norm when the term gives none)."""
    return e if rows.gate is None else jax.lax.stop_gradient(jnp.asarray(rows.gate, e.dtype))


def _rho(kernel, e2, s, gate):
    if kernel is None:
        return 0.5 * e2
    return kernel.row_cost(jnp.sqrt(e2), gate, s)


def _inlier_stats(kernel, gate, m, s) -> dict:
    """For :class:`Truncated` only: ``overlap_estimate``, the fraction of valid rows it keeps at
    scale ``s``; ``correspondence_distance``, that scale; ``trimmed_rmse``, the RMS distance of
    the kept rows (``trimmed_rmse^2 / overlap_estimate^3`` is the trimmed-ICP objective, which
    compares poses with different overlaps)."""
    if not isinstance(kernel, Truncated):
        return {}
    keep = m & (gate <= s)
    n = jnp.maximum(jnp.sum(keep), 1)
    return {"overlap_estimate": n / jnp.maximum(jnp.sum(m), 1), "correspondence_distance": s,
            "trimmed_rmse": jnp.sqrt(jnp.sum(jnp.where(keep, gate * gate, 0)) / n)}


def _beyond(objective: Objective, search: Search) -> Any:
    """The distance every term of ``search`` rejects pairs beyond (one shared cap), or None."""
    if search.cap is None:
        return None
    k = search.cap
    return objective.residuals[k].rejects_beyond(objective.states[k])


def _one_term(res: Residual, state, T, transform: str, ref_scale, match=None, bound=None):
    if match is None:
        rows, J = res.linearize(T, state, transform)
    else:
        rows, J = res.linearize_matched(T, state, transform, match)
    m = rows.mask
    r = jnp.where(m[:, None], rows.r, 0)
    J = jnp.where(m[:, None, None], J, 0)
    e2 = jnp.sum(r * r, -1)
    e = jnp.sqrt(e2)
    gate = _row_gate(rows, e)
    kernel = resolve_robust(res.robust)
    # under a search bound, a row beyond it holds a lower bound of its distance: the scale
    # estimate reads the bound itself there (see assemble)
    s = _robust_scale(kernel, e, m, gate if bound is None else jnp.minimum(gate, bound))
    s_ref = s if ref_scale is None else ref_scale
    certified = jnp.asarray(True) if bound is None else \
        ((s < bound) & (s_ref < bound)) | ~jnp.isfinite(bound)
    w = jnp.asarray(res.weight, r.dtype)
    fl = jnp.asarray(rows.floor_value, r.dtype)
    nf = jnp.asarray(rows.n_floor, r.dtype)

    def cost_at(scale):
        rows_cost = jnp.sum(jnp.where(m, _rho(kernel, e2, scale, gate), 0))
        return w * (rows_cost + nf * _rho(kernel, fl * fl, scale, fl))

    irls = jnp.ones_like(e2) if kernel is None else kernel.row_weight(e, gate, s)
    wr = w * jnp.where(m, irls, 0)
    H = jnp.einsum("nki,n,nkj->ij", J, wr, J)
    g = jnp.einsum("nki,n,nk->i", J, wr, r)
    stats = {**rows.stats, **_inlier_stats(kernel, gate, m, s)}
    return H, g, cost_at(s), cost_at(s_ref), s, jnp.sum(m), stats, certified


def search_bounds(objective: Objective, ev: Evaluation, T, unbounded) -> tuple:
    """Per shared search, a :class:`~splatreg.residuals.base.SearchBound` (the distance within
    which its matches must be exact: the
    :meth:`~splatreg.residuals.base.PreparedResidual.search_bound` of its one member at the
    robust scales and diagnostics of ``ev``, the evaluation at pose ``T``, ``inf`` where
    ``unbounded``; ``ev``'s answers as the previous ones), or ``None`` (static: exact
    everywhere, or capped by the member's own rejection distance)."""
    out = []
    for s, search in enumerate(objective.searches):
        k = search.members[0]
        b = None if search.cap is not None or len(search.members) > 1 else \
            objective.residuals[k].search_bound(objective.states[k], ev.scales[k], ev.stats[k])
        out.append(None if b is None else
                   SearchBound(jnp.where(unbounded, jnp.inf, b), T, ev.found[s]))
    return tuple(out)


def evaluate(objective: Objective, T, ref_scales=None, warm=None, hops: int = 1,
             exact: bool = True) -> Evaluation:
    """Assemble the weighted, robustified normal equations and cost at pose ``T``.

    ``ref_scales`` (``(n_res,)``) are the robust scales of the current iterate: ``cost_ref`` uses
    them so a trial step is compared with the current cost under the same loss.

    The terms of each of ``objective.searches`` (an ICP and an SDF term over one source sample
    and target) share ONE nearest-neighbour search per pose (:func:`shared_matches`; ``warm``,
    ``hops``, ``exact`` are its arguments); :func:`assemble` then builds the evaluation from
    those matches.
    """
    return assemble(objective, T, ref_scales, shared_matches(objective, T, warm, hops, exact))


def shared_matches(objective: Objective, T, warm=None, hops: int = 1,
                   exact: bool = True, bounds=None) -> tuple:
    """The correspondences of each of ``objective.searches`` at pose ``T``: one residual
    ``match`` per search, a tuple in their order.

    ``warm`` (an earlier evaluation's ``warm``) starts each search from that pose's answers
    (:mod:`splatreg.search.warm`: the answers stay exact, only the cost changes; ``hops``
    static, see :func:`splatreg.search.warm.warm_nearest`). ``None`` searches from scratch.
    ``exact=False`` (static) runs each shared search as the residual's
    :meth:`~splatreg.residuals.base.PreparedResidual.approx_match` instead: ``hops`` greedy
    steps over the target's k-NN lists, no exactness guarantee (a coarse stage). ``bounds``
    (from :func:`search_bounds`, with ``warm`` their answers): a search with a bound is exact
    only within it.
    """
    out = []
    for s, search in enumerate(objective.searches):
        k0 = search.members[0]
        res, st = objective.residuals[k0], objective.states[k0]
        prev = None if warm is None else warm[s]
        bound = None if bounds is None else bounds[s]
        if not exact:
            out.append(res.approx_match(T, st, prev, hops))
        elif bound is None:
            out.append(res.match(T, st, prev, hops, _beyond(objective, search)))
        else:
            out.append(res.match(T, st, prev, hops, bound=bound))
    return tuple(out)


def assemble(objective: Objective, T, ref_scales, matches: tuple, bounds=None) -> Evaluation:
    """:func:`evaluate` at pose ``T`` from the shared searches' ``matches``
    (:func:`shared_matches` at the same pose, with the same ``bounds``); terms outside every
    shared search find their own correspondences. Matches found once at a pose serve several
    assemblies there (the LM's start cost under its final robust scales).

    A bounded search's term is exact when the robust scale it picks and the reference scale
    both stay below the bound ``B``: its rows beyond ``B`` (true distance ``>= B``, a lower
    bound of it returned) then lie beyond either scale and cost the same constant whatever
    their anchor. With the distances beyond ``B`` replaced by ``B`` (lower bounds), the
    trimmed-overlap objective is exact below ``B`` and no larger beyond it, so a minimiser
    found below ``B`` is the exact one.
    ``Evaluation.certified`` says whether that held for every term; when it did not, the
    evaluation (costs, weights) is not exact and the caller searches again without bounds. The
    rows' own diagnostics (``rmse``, ``overlap``) read every distance: exact only unbounded."""
    by_term = {k: m for search, m in zip(objective.searches, matches) for k in search.members}
    bound_of = {} if bounds is None else \
        {k: b.distance for search, b in zip(objective.searches, bounds) if b is not None
         for k in search.members}
    parts = []
    for k, (res, st) in enumerate(zip(objective.residuals, objective.states)):
        ref = None if ref_scales is None else ref_scales[k]
        parts.append(_one_term(res, st, T, objective.transform, ref, by_term.get(k),
                               bound_of.get(k)))
    H = sum(p[0] for p in parts)
    g = sum(p[1] for p in parts)
    terms = jnp.stack([p[2] for p in parts])
    terms_ref = jnp.stack([p[3] for p in parts])
    return Evaluation(
        H=H, g=g, cost=jnp.sum(terms), cost_ref=jnp.sum(terms_ref),
        scales=jnp.stack([jnp.asarray(p[4], T.dtype) for p in parts]), terms=terms,
        n_valid=jnp.stack([p[5] for p in parts]), stats=tuple(p[6] for p in parts),
        warm=tuple(m[0] for m in matches), found=tuple(m[1] for m in matches),
        certified=jnp.all(jnp.stack([p[7] for p in parts])),
    )


# --------------------------------------------------------------------------- preparation


def _as_residual_tuple(residuals) -> tuple:
    if isinstance(residuals, Residual):
        residuals = (residuals,)
    if isinstance(residuals, (str, bytes)) or not isinstance(residuals, Sequence):
        raise ValueError(
            f"residuals: expected a non-empty sequence of Residual, got {type(residuals).__name__}"
        )
    residuals = tuple(residuals)
    if not residuals:
        raise ValueError("residuals: empty list; pass at least one Residual")
    for i, r in enumerate(residuals):
        if not isinstance(r, Residual):
            raise ValueError(f"residuals[{i}]: expected a Residual, got {type(r).__name__}")
    return residuals


def _check_requires(res: Residual, i: int, target, source) -> None:
    for need in res.requires():
        side, _, what = need.partition("_")
        if need in ("target_gaussians", "source_gaussians"):
            obj = target if side == "target" else source
            if not isinstance(obj, Gaussians):
                raise ValueError(
                    f"residuals[{i}] ({type(res).__name__}) needs {side} to be a Gaussians, "
                    f"got {type(obj).__name__}"
                )
        elif need in ("target_points", "source_points"):
            points_of(target if side == "target" else source, side)
        elif isinstance(source, Frame) and getattr(source, need, None) is None:
            raise ValueError(
                f"residuals[{i}] ({type(res).__name__}) needs source Frame field {need!r}"
            )


def _dtype_of(target, source):
    for x in (source, target):
        arr = x.means if isinstance(x, Gaussians) else getattr(x, "point_cloud", x)
        if hasattr(arr, "dtype") and jnp.issubdtype(arr.dtype, jnp.floating):
            return jnp.dtype(arr.dtype)
    return jnp.dtype(jnp.result_type(float))  # JAX's default float (float64 under x64)


def _length_scale(source, target, source_mask, dtype):
    for x, m in ((source, source_mask), (target, None)):
        try:
            p = points_of(x, "source")
        except ValueError:
            continue
        m = jnp.ones(p.shape[:1], bool) if m is None else jnp.asarray(m, bool)
        return _rms_radius(p, m).astype(dtype)
    return jnp.ones((), dtype)


@jax.jit
def _rms_radius(p, m):
    """RMS distance of the valid rows to their centroid (1 when it is 0)."""
    c = jnp.sum(jnp.where(m[:, None], p, 0), 0) / jnp.maximum(jnp.sum(m), 1)
    d2 = jnp.sum(jnp.where(m[:, None], (p - c) ** 2, 0)) / jnp.maximum(jnp.sum(m), 1)
    L = jnp.sqrt(d2)
    return jnp.where(L > 0, L, 1.0)


def prepare_objective(residuals, target, source, *, transform: str = "se3", quality=None,
                      target_mask=None, source_mask=None, prepared_target=None):
    """Validate inputs and prepare every residual once.

    Args:
        residuals: a :class:`Residual` or a non-empty sequence of them.
        target, source: what the residuals read (``Gaussians``, ``Frame`` or ``(N, 3)`` points).
        transform: ``"se3"`` or ``"sim3"``.
        quality: a resolved :class:`~splatreg.quality.QualityConfig`, or ``None`` for its
            full-quality defaults. Policy names (``"auto"``, ``"balanced"``, a float) are the
            pipelines' to resolve (:func:`splatreg.quality.resolve_quality`); the solve layer
            takes only the result.
        target_mask, source_mask: optional boolean ``(N,)`` validity masks (padded rows False).
        prepared_target: a :class:`~splatreg.residuals.target.PreparedTarget` of ``target``
            built ahead (a :class:`splatreg.Tracker`'s, or one built in a background thread);
            ``None`` builds one for these residuals.

    Returns:
        ``(objective, quality_config)``.

    Raises:
        ValueError: bad residual list, transform, quality, masks, a residual whose
            ``requires()`` is not met by the inputs, or a ``prepared_target`` lacking what the
            residuals need.
    """
    residuals = _as_residual_tuple(residuals)
    dof_of(transform)
    for i, r in enumerate(residuals):
        _check_requires(r, i, target, source)
    q = _quality_config(quality)
    prepared = _prepared_target(residuals, target, target_mask, q, prepared_target)
    dtype = _dtype_of(target, source)
    samples = _samples(residuals, source, source_mask, q)
    states = tuple(_prepare_term(r, prepared, source, q, transform, source_mask, samples)
                   for r in residuals)
    residuals = tuple(eqx.tree_at(lambda x: x.weight, r, to_device(r.weight, dtype))
                      for r in residuals)
    L = _length_scale(source, target, source_mask, dtype)
    return Objective(residuals, states, L, transform, _searches(residuals, states, q)), q


def _quality_config(quality):
    if quality is None:
        return QualityConfig()
    if isinstance(quality, QualityConfig):
        return quality
    raise ValueError(
        f"quality: the solvers take a resolved QualityConfig (or None for full quality), got "
        f"{quality!r}; resolve a policy first, e.g. splatreg.resolve_quality({quality!r}, "
        f"target_anchors=..., source_anchors=...)")


def target_needs(residuals, quality):
    """The merged :class:`~splatreg.residuals.target.TargetNeeds` of a residual list."""
    return merge_needs(r.target_needs(quality) for r in _as_residual_tuple(residuals))


def _prepared_target(residuals, target, target_mask, q, given) -> PreparedTarget:
    needs = target_needs(residuals, q)
    if given is None:
        return prepare_target(target, needs, target_mask=target_mask)
    if not isinstance(given, PreparedTarget):
        raise ValueError(f"prepared_target: expected a PreparedTarget, got {type(given).__name__}")
    if not given.covers(needs):
        raise ValueError(f"prepared_target: built for {given.needs}, but the residuals need "
                         f"{needs}; prepare it with splatreg.solvers.base.target_needs")
    return given


def _sample_key(r: Residual, q):
    """The shared sample a term reads (its size), or ``None`` for a term that takes none."""
    return ("rows", r.sample_size(q)) if getattr(r, "samples_source", False) else None


def _samples(residuals, source, source_mask, q) -> dict:
    """One ``(points, mask)`` sample per distinct sample size of the builtin terms, in spatial
    order (:func:`~splatreg.residuals.base.spatial_order`; a row order change only reorders
    the cost's sums) when a term reading it searches correspondences and every one may be
    reordered. Neighbouring rows then have neighbouring correspondences: the coarse stage's
    every-``k``-th row is an even subsample and its answers seed the full stage's search."""
    users = {}
    for r in residuals:
        key = _sample_key(r, q)
        if key is not None:
            users.setdefault(key, []).append(r)
    if not users:
        return {}
    src = points_of(source, "source")
    smask = mask_of(source_mask, src.shape[0], "source_mask")
    out = {}
    for key, rs in users.items():
        sp, sm = sample_rows(src, smask, key[1])
        if all(r.reorders_rows for r in rs) and any(r.target_needs(q).hop for r in rs):
            sp, sm = _take_rows(sp, sm, spatial_order(sp, sm))
        out[key] = (sp, sm)
    return out


def _prepare_term(r: Residual, prepared, source, q, transform, source_mask, samples):
    key = _sample_key(r, q)
    if key is None:
        return r.prepare(prepared, source, quality=q, transform=transform,
                         source_mask=source_mask)
    return r.prepare(prepared, source, quality=q, transform=transform, source_mask=source_mask,
                     sample=samples[key])


def _searches(residuals, states, q) -> tuple:
    """The shared correspondence searches: the searching terms grouped by their sample. A
    search takes a rejection cap only when it serves a single term that has one."""
    groups = {}
    for k, (r, st) in enumerate(zip(residuals, states)):
        if isinstance(r, PreparedResidual) and r.has_search(st):
            # a term that keeps its own row order reads rows other than the shared sample's
            key = _sample_key(r, q) if r.reorders_rows else ("own", k)
            groups.setdefault(key, []).append(k)
    out = []
    for members in groups.values():
        single = len(members) == 1 and \
            residuals[members[0]].rejects_beyond(states[members[0]]) is not None
        out.append(Search(tuple(members), members[0] if single else None))
    return tuple(out)


@jax.jit
def _take_rows(points, mask, perm):
    return points[perm], mask[perm]


def prepared_dtype(objective: Objective):
    """Floating dtype of an objective (that of its length scale)."""
    return jnp.asarray(objective.length_scale).dtype

