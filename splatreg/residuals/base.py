"""The :class:`Residual` base, robust kernels, and helpers shared by the builtin residuals.

A residual is a frozen configuration object (an :class:`equinox.Module`, so every subclass is a
dataclass *and* a pytree: array fields are traced, everything else is static configuration under
``equinox.filter_jit``). It exposes two layers:

* the documented user-facing API: ``residual(T, target, source) -> (..., dim)``, an optional
  analytic ``jacobian(T, target, source) -> (..., dim, dof)`` (``None`` means "autodiff it"),
  ``dim()`` and ``requires()``;
* the compiled-solve protocol the solvers call: ``target_needs(quality)`` says what the term
  reads of the target (k-NN lists, spatial index, hop graph, normals); ``prepare(target, source,
  *, quality, transform, source_mask) -> state`` runs **once per solve** with ``target`` the
  solve's :class:`~splatreg.residuals.target.PreparedTarget` (the same object for every term),
  then the pure ``rows(T, state)`` and ``linearize(T, state, transform)`` run inside the
  solver's loop. The defaults route through ``residual`` / ``jacobian`` (with ``jax.jacfwd``
  over the right-perturbation tangent when ``jacobian`` returns ``None``), so a user subclass
  only has to implement ``residual`` and ``dim``.

Jacobians are taken with respect to the right perturbation ``T @ Exp(delta)``, tangent order
``[v, omega]`` (se(3), dof 6) or ``[v, omega, sigma]`` (sim(3), dof 7). A 7-column Jacobian is
accepted for SE(3) solves (the ``sigma`` column is dropped).

Residuals return **raw** residuals: the solver applies ``weight`` and the robust IRLS weight
exactly once.
"""

from __future__ import annotations

import abc
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from splatreg.core import lie
from splatreg.core.quality_config import QualityConfig
from splatreg.residuals.blocks import (
    map_rows, plane_jacobian, point_jacobian, sample_rows, spatial_order,
)
from splatreg.residuals.robust import Cauchy, Huber, RobustKernel, Truncated, resolve_robust
from splatreg.core.validation import mask_of, points_of
from splatreg.residuals.target import (
    PreparedTarget, TargetNeeds, anchor_normals, is_traced, prepare_target,
)

__all__ = [
    "Residual", "RobustKernel", "Huber", "Cauchy", "Truncated", "resolve_robust", "Rows", "Inputs",
    "dof_of", "points_of", "mask_of", "sample_rows", "point_jacobian", "plane_jacobian", "map_rows",
    "anchor_normals", "PreparedResidual", "opt_int", "opt_float", "TargetNeeds",
    "PreparedTarget", "prepare_state", "spatial_order", "SearchResidual", "source_sample",
    "rows_jit", "linearize_jit", "SearchBound",
]

_TRANSFORMS = {"se3": 6, "sim3": 7}


def dof_of(transform: str) -> int:
    """Tangent dimension of ``"se3"`` (6) or ``"sim3"`` (7); ``ValueError`` otherwise."""
    if transform not in _TRANSFORMS:
        raise ValueError(f"transform: expected 'se3' or 'sim3', got {transform!r}")
    return _TRANSFORMS[transform]


class Rows(NamedTuple):
    """Raw residual rows of one residual at one pose.

    ``r (n, dim)`` residuals, ``mask (n,)`` which rows count (padded or rejected rows never
    contribute), ``stats`` a dict of scalar diagnostics (e.g. ``rmse`` / ``overlap``), and a
    constant floor: ``n_floor`` rejected rows that each add ``rho(floor_value)`` to the cost (the
    truncated least-squares penalty of a maximum correspondence distance; no gradient).
    ``gate (n,)``: each row's correspondence distance, which a rejecting kernel
    (:class:`~splatreg.residuals.robust.Truncated`) reads instead of the row norm (``None``:
    the row norm).
    """

    r: Any
    mask: Any
    stats: dict
    n_floor: Any = 0
    floor_value: Any = 0.0
    gate: Any = None


class Inputs(NamedTuple):
    """The default prepared state: the raw ``(target, source)`` handed to ``residual``."""

    target: Any
    source: Any


# --------------------------------------------------------------------------- Residual


class Residual(eqx.Module):
    """Base of every residual term: ``Residual(weight=1.0, robust=None)``.

    Subclass it with class-level annotated fields (no ``@dataclass`` decorator needed: the class
    is an :class:`equinox.Module`, i.e. a frozen dataclass and a pytree; give the fields defaults,
    since they follow the base's, or write an ``__init__``) and implement :meth:`residual` and
    :meth:`dim`; optionally :meth:`jacobian` and :meth:`requires`. Array fields are traced by the
    solver's ``equinox.filter_jit``; other fields are static configuration (a new value compiles a
    new program). The builtins override :meth:`prepare` / :meth:`rows` / :meth:`linearize` for a
    lean compiled loop.

    Args:
        weight: non-negative multiplier of this term's cost (applied once, by the solver).
        robust: ``None``, ``"huber"``, ``"cauchy"``, ``(name, scale)`` or a
            :class:`RobustKernel` (see :func:`resolve_robust`).
    """

    weight: float = 1.0
    robust: Any = eqx.field(default=None, static=True)

    def __check_init__(self):
        if not _is_traced(self.weight):
            w = np.asarray(self.weight)
            if w.shape != () or not np.isfinite(w) or w < 0:
                raise ValueError(
                    f"{type(self).__name__}.weight: expected a finite scalar >= 0, "
                    f"got {self.weight!r}"
                )
        resolve_robust(self.robust)

    # ----- documented user-facing API

    @abc.abstractmethod
    def residual(self, T, target, source):
        """Return ``r`` with shape ``(..., dim)`` at the 4x4 pose ``T``."""

    def jacobian(self, T, target, source):
        """Optional analytic Jacobian ``(..., dim, dof)`` w.r.t. the right-perturbation tangent.

        Return ``None`` (the default) to let the solver differentiate :meth:`residual` with
        ``jax.jacfwd`` over the 6 / 7-dim tangent.
        """
        return None

    @abc.abstractmethod
    def dim(self) -> int:
        """Residual output dimension (last axis of :meth:`residual`)."""

    def requires(self) -> frozenset:
        """Inputs this residual needs: ``"target_points"``, ``"source_points"``,
        ``"target_gaussians"``, ``"source_gaussians"``, or a :class:`Frame` field name of the
        source (``"depth"``, ``"K"``, ``"rgb"``, ``"mask"``, ``"point_cloud"``)."""
        return frozenset()

    # ----- compiled-solve protocol

    def target_needs(self, quality) -> TargetNeeds:
        """What this term reads of the :class:`~splatreg.residuals.target.PreparedTarget`
        beyond its points and mask (default: nothing)."""
        return TargetNeeds()

    traced_prepare = True  # prepare works on traced inputs (register_batch prepares in jit)

    def prepare(self, target, source, *, quality, transform, source_mask=None):
        """Once-per-solve preparation; the default state is ``Inputs(target.target, source)``.

        ``target`` is the solve's :class:`~splatreg.residuals.target.PreparedTarget`, the same
        object every term of the solve receives (``target.target`` the target as handed in,
        ``target.mask`` its validity mask, plus what :meth:`target_needs` asked for). Runs
        outside the iteration loop. The returned pytree is what :meth:`rows` and
        :meth:`linearize` receive each iteration.
        """
        return Inputs(target.target, source)

    def rows(self, T, state) -> Rows:
        """Raw rows at pose ``T`` (pure, differentiable in ``T``). Default: :meth:`residual`."""
        r = jnp.reshape(self.residual(T, state.target, state.source), (-1, self.dim()))
        return Rows(r, jnp.ones(r.shape[:1], bool), {})

    def linearize(self, T, state, transform: str):
        """``(rows, J (n, dim, dof))`` at pose ``T``.

        Default: :meth:`jacobian` when the state is the default :class:`Inputs` and it returns an
        array, else ``jax.jacfwd`` of :meth:`rows` over the tangent at ``delta = 0``.
        """
        dof = dof_of(transform)
        J = None
        if isinstance(state, Inputs):
            J = self.jacobian(T, state.target, state.source)
        if J is None:
            return _autodiff_linearize(self, T, state, dof)
        rows = self.rows(T, state)
        return rows, _fit_jacobian(J, rows.r.shape[0], self.dim(), dof, type(self).__name__)


def _autodiff_linearize(res: Residual, T, state, dof: int):
    def f(delta):
        rows = res.rows(lie.retract(T, delta), state)
        return rows.r, rows

    J, rows = jax.jacfwd(f, has_aux=True)(jnp.zeros((dof,), T.dtype))
    return rows, J


def _fit_jacobian(J, n: int, dim: int, dof: int, name: str):
    J = jnp.asarray(J)
    if J.shape[-1] == 7 and dof == 6:
        J = J[..., :6]
    if J.shape[-1] != dof or J.size != n * dim * dof:
        raise ValueError(
            f"{name}.jacobian: expected shape (..., {dim}, {dof}) matching {n} residual rows, "
            f"got {tuple(J.shape)}"
        )
    return jnp.reshape(J, (n, dim, dof))


_is_traced = is_traced


def opt_int(v, owner: str, name: str, lo: int):
    """``None`` or an int ``>= lo`` (``ValueError`` naming ``owner.name`` otherwise)."""
    if v is None:
        return None
    if isinstance(v, bool) or not hasattr(v, "__index__") or int(v) < lo:
        raise ValueError(f"{owner}.{name}: expected an int >= {lo} or None, got {v!r}")
    return int(v)


def opt_float(v, owner: str, name: str, ok=lambda f: f > 0, desc: str = "> 0"):
    """``None`` or a finite float passing ``ok`` (``ValueError`` naming ``owner.name``)."""
    if v is None:
        return None
    try:
        f = float(v)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{owner}.{name}: expected a number {desc} or None, got {v!r}") from e
    if not (np.isfinite(f) and ok(f)):
        raise ValueError(f"{owner}.{name}: expected a finite number {desc}, got {v!r}")
    return f


# --------------------------------------------------------------------------- search glue


class SearchBound(NamedTuple):
    """A bound on one correspondence search (:meth:`PreparedResidual.search_bound`): its
    matches must be exact within ``distance``. ``pose`` is the pose of the previous answers and
    ``dist`` their distances (exact, or lower bounds of the true ones): a row whose distance
    minus how far it moved since still exceeds ``distance`` is answered without a search."""

    distance: Any
    pose: Any
    dist: Any


_ROUNDING = 64  # allowance of _known_beyond, in units of the dtype's epsilon (relative)


def _known_beyond(q, q_prev, prev, bound: SearchBound):
    """Rows whose nearest distance is certified above ``bound.distance`` by the triangle
    inequality (``>= dist - |q - q_prev|``, less a rounding allowance): ``(rows, lower)``."""
    moved = jnp.sqrt(jnp.sum((q - q_prev) ** 2, -1))
    d = jnp.asarray(bound.dist, q.dtype)
    eps = _ROUNDING * jnp.finfo(q.dtype).eps
    lower = d - moved - eps * (jnp.sqrt(jnp.sum(q * q, -1)) + d + moved)
    return (prev >= 0) & (lower > bound.distance), lower


def warm_match(search, T, source_points, hop, prev, hops: int = 1, beyond=None, box=None,
               entry=None, bound: SearchBound | None = None, rest=None):
    """Nearest target anchor of each ``T``-moved source row: :func:`splatreg.search.warm.warm_nearest`
    from ``prev`` over ``hop`` (``box``: its box tier, :func:`splatreg.search.index.nearest_within`
    over the same index). ``prev`` ``None`` (a first search): from ``entry(q)`` starts
    (:func:`splatreg.search.index.cell_anchor`: near the surface most rows then certify in a
    few hops, far from it the buffers overflow into ``search``), else the exact ``search``;
    rows of ``prev`` at ``-1`` (no start) likewise (only when some row has none). ``hops``: an
    int or traced. ``bound`` (with a ``prev``): rows certified beyond ``bound.distance`` keep
    their start, with that certified lower bound as their distance. ``rest`` (optional, same
    answers as ``search``): the exact search of the rows the warm tiers leave uncertified
    (:func:`splatreg.search.index.nearest_leaves`); ``search`` otherwise."""
    from splatreg.search.warm import first_nearest, warm_nearest

    q = jax.lax.stop_gradient(lie.act(T, source_points))
    if prev is None:
        if entry is None:
            return first_nearest(search, q)
        prev, hops = entry(q), max(hops, _ENTRY_HOPS)
    given = None if bound is None else \
        _known_beyond(q, lie.act(jnp.asarray(bound.pose, q.dtype), source_points), prev, bound)
    if entry is not None:  # rows without a start (-1) start from entry(q), as above
        no_start = jnp.any(prev < 0)
        prev = jax.lax.cond(no_start, lambda p: jnp.where(p >= 0, p, entry(q)), lambda p: p,
                            jnp.asarray(prev, jnp.int32))
        hops = jnp.where(no_start, jnp.maximum(hops, _ENTRY_HOPS), hops)
    return warm_nearest(search if rest is None else rest, hop, q, prev, hops=hops,
                        beyond=beyond, box=box, given=given)


_ENTRY_HOPS = 2  # tier-1 hops, at least, from cell_anchor starts (about a cell from the row)


def index_tiers(index, cap=None) -> dict:
    """The keyword arguments of :func:`warm_match` that read ``index`` directly: the box tier
    (:func:`splatreg.search.index.nearest_within`), the first search's starts
    (:func:`splatreg.search.index.cell_anchor`) and, over at most :data:`LEAF_REST_MAX`
    anchors, the exact search of the rows left over (:func:`splatreg.search.index.nearest_leaves`
    with ``cap``: the source rows are in spatial order; a much smaller program than
    :func:`~splatreg.search.index.nearest`, whose block tiers win on larger targets, where a
    leaf scan grows with the anchor count); none for another search structure (the batch
    path's tiles)."""
    from splatreg.search.index import SpatialIndex, cell_anchor, nearest_leaves, nearest_within

    if not isinstance(index, SpatialIndex):
        return {}
    tiers = dict(box=lambda q, bound: nearest_within(index, q, bound),
                 entry=lambda q: cell_anchor(index, q))
    if index.points.shape[0] <= LEAF_REST_MAX:
        tiers["rest"] = lambda q: nearest_leaves(index, q, cap)
    return tiers


#: the largest target (padded anchor rows) whose left-over rows go to the leaf tier alone
LEAF_REST_MAX = 1 << 17


def greedy_match(T, source_points, hop, prev, hops: int = 4):
    """APPROXIMATE nearest target anchor of each ``T``-moved source row:
    :func:`splatreg.search.warm.greedy_nearest` over ``hop`` from ``prev`` (``None``: from a
    strided-anchor start)."""
    from splatreg.search.warm import greedy_nearest

    q = jax.lax.stop_gradient(lie.act(T, source_points))
    return greedy_nearest(hop, q, prev, hops=hops)


class PreparedResidual(Residual):
    """Base of the builtin residuals: ``residual`` / ``jacobian`` go through :meth:`prepare`
    (with the full-quality :class:`~splatreg.quality.QualityConfig`) and the compiled-loop
    :meth:`rows` / :meth:`linearize` (jit-compiled, cached per configuration and shapes), so both
    layers compute the same thing. Rows the solver would ignore (padding, rejected
    correspondences) are returned as zeros."""

    # the solver may put the source sample in spatial order; False: the term keeps its own row
    # order (its rows are then not the shared sample's, so it shares no search)
    reorders_rows = True

    samples_source = False  # prepare takes the solve's shared source sample (``sample=``)

    def sample_size(self, quality):
        """Source rows this term samples (``None``: every row). ``quality`` does not enter:
        an explicit term is honoured as configured (:func:`splatreg.pipelines.register.default_residuals`
        fills ``n_points`` from the quality policy). Terms of one solve with the same sample size
        share one sample, and so one correspondence search."""
        return getattr(self, "n_points", None)

    def has_search(self, state) -> bool:
        """Whether this term finds correspondences by a nearest-neighbour search over the
        prepared target's hop graph (:meth:`match`); the terms of a solve that share a source
        sample share that search (:attr:`splatreg.solvers.base.Objective.searches`)."""
        return False

    def match(self, T, state, prev, hops: int = 1, beyond=None):
        """``(idx (n,), dist (n,))``: the nearest target anchor of each transformed source row,
        warm-started from ``prev`` (the previous answers, or ``None``: exact search; ``hops``,
        ``beyond``: see :func:`splatreg.search.warm.warm_nearest`). Called only for terms whose
        :meth:`has_search` is true; a subclass that returns true must implement it."""
        raise NotImplementedError(f"{type(self).__name__} has no correspondence search")

    def approx_match(self, T, state, prev, hops: int = 4):
        """:meth:`match` without the exactness guarantee, for a coarse stage: ``hops`` greedy
        steps over the target's k-NN lists from ``prev`` (:func:`greedy_match`). This default
        runs the exact :meth:`match`."""
        return self.match(T, state, prev, hops)

    def rejects_beyond(self, state):
        """A distance beyond which this term drops every pair whatever its exact match (``None``:
        it reads every exact match). A shared search may then skip exactness there."""
        return None

    def search_bound(self, state, scale, stats):
        """A distance ``B`` within which this term's evaluation needs exact matches, given its
        robust ``scale`` and diagnostics ``stats`` at the current iterate (``None``, the
        default: every exact match). The solver then calls ``match(..., bound=SearchBound)``:
        rows certified beyond ``B`` keep their previous anchor, their distance a lower bound of
        the true one. It checks that the adaptive robust scale the term picks stays below ``B``
        (see :func:`splatreg.solvers.base.assemble`) and searches again without a bound when
        it does not. Only a term whose gate is its match distance and whose rows beyond the
        robust scale count as a constant (an adaptive
        :class:`~splatreg.residuals.robust.Truncated`) may return one."""
        return None

    def linearize_matched(self, T, state, transform: str, match):
        """:meth:`linearize` with the correspondences ``match`` already found."""
        return self.linearize(T, state, transform)

    def _state(self, target, source, transform):
        return prepare_state(self, target, source, quality=QualityConfig(), transform=transform)

    def residual(self, T, target, source):
        T = jnp.asarray(T)
        rows = rows_jit(self, T, self._state(target, source, "sim3"))
        return jnp.where(rows.mask[:, None], rows.r, 0)

    def jacobian(self, T, target, source, transform: str = "se3"):
        """Closed-form ``(n, dim, dof)`` Jacobian (``dof`` from ``transform``)."""
        T = jnp.asarray(T)
        rows, J = linearize_jit(self, T, self._state(target, source, transform), transform)
        return jnp.where(rows.mask[:, None, None], J, 0)


class SearchResidual(PreparedResidual):
    """A builtin term over a source sample whose rows come from nearest-neighbour
    correspondences in the prepared target (ICP, SDF): its state holds ``source_points``,
    ``source_mask``, ``index`` and ``hop`` (the warm-search graph, ``None`` for no search), and
    it implements ``_eval(T, state, dof, match=None) -> (Rows, J)`` and :meth:`match`. Rows,
    Jacobians, the approximate (coarse-stage) search and the matched linearisation follow."""

    samples_source = True

    def _knn(self, quality) -> int:
        """This term's neighbourhood: its ``knn``, else the quality's."""
        return self.knn or quality.knn

    @abc.abstractmethod
    def _eval(self, T, state, dof: int, match=None):
        """``(Rows, J)`` at ``T`` (``J`` ``None`` for ``dof`` 0), from ``match`` when given."""

    def rows(self, T, state) -> Rows:
        return self._eval(T, state, 0)[0]

    def linearize(self, T, state, transform: str):
        return self._eval(T, state, dof_of(transform))

    def linearize_matched(self, T, state, transform: str, match):
        return self._eval(T, state, dof_of(transform), match)

    def has_search(self, state) -> bool:
        return state.hop is not None

    def approx_match(self, T, state, prev, hops: int = 4):
        return greedy_match(T, state.source_points, state.hop, prev, hops)


@eqx.filter_jit
def rows_jit(res, T, state):
    return res.rows(T, state)


@eqx.filter_jit
def linearize_jit(res, T, state, transform):
    return res.linearize(T, state, transform)


def prepare_state(residual: Residual, target, source, *, quality, transform: str,
                  target_mask=None, source_mask=None):
    """One term's state on its own: the target prepared for just this term, then its
    :meth:`~Residual.prepare` (what :meth:`PreparedResidual.residual` and
    :func:`splatreg.testing.assert_residual_jacobian` evaluate)."""
    prepared = prepare_target(target, residual.target_needs(quality), target_mask=target_mask)
    return residual.prepare(prepared, source, quality=quality, transform=transform,
                            source_mask=source_mask)


def source_sample(source, source_mask, n_points):
    """``(points, mask)``: the deterministic sample of ``n_points`` valid source rows
    (:func:`sample_rows`; every row for ``None``) a builtin term reads when the solve hands it
    no shared sample."""
    src = points_of(source, "source")
    return sample_rows(src, mask_of(source_mask, src.shape[0], "source_mask"), n_points)
