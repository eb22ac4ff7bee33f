"""The :class:`Residual` base, robust kernels, and helpers shared by the builtin residuals.

A residual is a frozen configuration object (an :class:`equinox.Module`, so every subclass is a
dataclass *and* a pytree: array fields are traced, everything else is static configuration under
``equinox.filter_jit``). It exposes two layers:

* the documented user-facing API: ``residual(T, target, source) -> (..., dim)``, an optional
  analytic ``jacobian(T, target, source) -> (..., dim, dof)`` (``None`` means "autodiff it"),
  ``dim()`` and ``requires()``;
* the compiled-solve protocol the solvers call: ``prepare(target, source, *, quality,
  transform, target_mask, source_mask) -> state`` runs **once per solve** (target index, normals,
  the source sample), then the pure ``rows(T, state)`` and ``linearize(T, state, transform)`` run
  inside the solver's loop. The defaults route through ``residual`` / ``jacobian`` (with
  ``jax.jacfwd`` over the right-perturbation tangent when ``jacobian`` returns ``None``), so a user
  subclass only has to implement ``residual`` and ``dim``.

Jacobians are taken with respect to the right perturbation ``T @ Exp(delta)``, tangent order
``[v, omega]`` (se(3), dof 6) or ``[v, omega, sigma]`` (sim(3), dof 7). A 7-column Jacobian is
accepted for SE(3) solves (the ``sigma`` column is dropped).

Residuals return **raw** residuals: the solver applies ``weight`` and the robust IRLS weight
exactly once.
"""

from __future__ import annotations

import abc
import contextlib
import contextvars
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from splatreg.core import lie
from splatreg.core.types import Frame, Gaussians, validate_points

__all__ = [
    "Residual", "RobustKernel", "Huber", "Cauchy", "resolve_robust", "Rows", "Inputs",
    "dof_of", "points_of", "mask_of", "sample_rows", "point_jacobian", "plane_jacobian", "map_rows",
    "anchor_normals", "PreparedResidual", "opt_int", "opt_float", "TargetCache",
    "target_cache_scope", "target_work", "source_work",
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
    """

    r: Any
    mask: Any
    stats: dict
    n_floor: Any = 0
    floor_value: Any = 0.0


class Inputs(NamedTuple):
    """The default prepared state: the raw ``(target, source)`` handed to ``residual``."""

    target: Any
    source: Any


# --------------------------------------------------------------------------- robust kernels


class RobustKernel(eqx.Module):
    """A robust loss on row norms ``e = ||r_i||`` applied by IRLS.

    ``scale=None`` makes the scale adaptive: ``tuning * 1.4826 * median(e)`` over the valid rows
    at the current linearisation point (a MAD-style noise estimate). A number fixes it, in the
    residual's units.
    """

    scale: float | None = None

    tuning = 1.0

    def __check_init__(self):
        if self.scale is not None and not _is_traced(self.scale):
            s = float(np.asarray(self.scale))
            if not (np.isfinite(s) and s > 0):
                raise ValueError(f"{type(self).__name__}.scale: expected > 0, got {self.scale!r}")

    @abc.abstractmethod
    def rho(self, e, s):
        """Loss of row norm ``e`` at scale ``s`` (``~ e^2 / 2`` for small ``e``)."""

    @abc.abstractmethod
    def irls_weight(self, e, s):
        """IRLS weight ``rho'(e) / e``."""


class Huber(RobustKernel):
    """Huber: quadratic up to ``s``, linear beyond (``tuning = 1.345`` for adaptive scale)."""

    tuning = 1.345

    def rho(self, e, s):
        return jnp.where(e <= s, 0.5 * e * e, s * (e - 0.5 * s))

    def irls_weight(self, e, s):
        return jnp.where(e <= s, jnp.ones_like(e), s / jnp.maximum(e, jnp.finfo(e.dtype).tiny))


class Cauchy(RobustKernel):
    """Cauchy / Lorentzian: ``s^2/2 log(1 + (e/s)^2)`` (``tuning = 2.3849`` for adaptive scale)."""

    tuning = 2.3849

    def rho(self, e, s):
        return 0.5 * s * s * jnp.log1p((e / s) ** 2)

    def irls_weight(self, e, s):
        return 1.0 / (1.0 + (e / s) ** 2)


_ROBUST = {"huber": Huber, "cauchy": Cauchy}


def resolve_robust(spec) -> RobustKernel | None:
    """``None`` / ``"none"`` -> no kernel; ``"huber"`` / ``"cauchy"`` -> adaptive-scale kernel;
    ``("huber", scale)`` -> fixed scale; a :class:`RobustKernel` -> itself."""
    if spec is None or isinstance(spec, RobustKernel):
        return spec
    if isinstance(spec, str):
        key = spec.strip().lower()
        if key == "none":
            return None
        if key in _ROBUST:
            return _ROBUST[key]()
    if isinstance(spec, tuple) and len(spec) == 2 and isinstance(spec[0], str):
        if spec[0].strip().lower() in _ROBUST:
            return _ROBUST[spec[0].strip().lower()](spec[1])
    raise ValueError(
        f"robust: expected None, 'huber', 'cauchy', (name, scale) or a RobustKernel, got {spec!r}"
    )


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

    def prepare(self, target, source, *, quality, transform, target_mask=None, source_mask=None):
        """Once-per-solve preparation; the default state is ``Inputs(target, source)``.

        Runs outside the iteration loop. The returned pytree is what :meth:`rows` and
        :meth:`linearize` receive each iteration.
        """
        return Inputs(target, source)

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


def _is_traced(x) -> bool:
    return isinstance(x, jax.core.Tracer)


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


# --------------------------------------------------------------------------- shared helpers


def points_of(x, name: str):
    """``(N, 3)`` points of a ``Gaussians`` (means), a ``Frame`` (point_cloud) or an array."""
    if isinstance(x, Gaussians):
        pts = x.means
    elif isinstance(x, Frame):
        if x.point_cloud is None:
            raise ValueError(f"{name}: this residual needs points but the Frame has no point_cloud")
        pts = x.point_cloud
    else:
        pts = x if hasattr(x, "shape") else np.asarray(x)
    # validated once per solve (the residuals of one solve ask for the same clouds)
    return source_work(pts, None, ("points",), lambda: jnp.asarray(
        validate_points(pts, f"{name} points", allow_empty=False)))


def mask_of(mask, n: int, name: str):
    """A boolean ``(n,)`` validity mask (all True for ``None``); ``ValueError`` on a bad shape."""
    if mask is None:
        return jnp.ones((n,), bool)
    mask = jnp.asarray(mask)
    if mask.shape != (n,):
        raise ValueError(f"{name}: expected shape ({n},), got {tuple(mask.shape)}")
    return mask.astype(bool)


def sample_rows(points, mask, n_points, seed: int = 0):
    """A deterministic random sample of ``n_points`` valid rows (all rows when ``None`` or when
    there are fewer). Padded rows (``mask`` False) are never drawn while valid ones remain.

    Returns ``(points (n, 3), mask (n,))``; jit-able (static ``n_points``).
    """
    N = points.shape[0]
    if mask is None:
        mask = jnp.ones((N,), bool)
    if n_points is None or n_points >= N:
        return points, mask
    scores = jax.random.uniform(jax.random.PRNGKey(seed), (N,))
    scores = jnp.where(mask, scores, 2.0)
    _, idx = jax.lax.top_k(-scores, int(n_points))
    return points[idx], mask[idx]


def spatial_order(points, mask):
    """Permutation putting the valid rows first, along a Hilbert curve over their bounding box
    (the sort on the host when the inputs are concrete: the same permutation, faster on CPU)."""
    from splatreg import _grid

    if _is_traced(points) or _is_traced(mask):
        return _grid.sort_perm(_order_keys(points, mask), 3 * _grid._ORDER_BITS + 1)
    return jnp.asarray(_grid.host_sort_perm(_order_keys(points, mask)))


@jax.jit
def _order_keys(points, mask):
    from splatreg import _grid

    lo = jnp.min(jnp.where(mask[:, None], points, jnp.inf), 0)
    hi = jnp.max(jnp.where(mask[:, None], points, -jnp.inf), 0)
    ok = jnp.all(jnp.isfinite(lo) & jnp.isfinite(hi))
    lo, ext = jnp.where(ok, lo, 0), jnp.where(ok, jnp.max(hi - lo), 1)
    top = (1 << _grid._ORDER_BITS) - 1
    c = jnp.floor((points - lo) * (top / jnp.maximum(ext, jnp.finfo(points.dtype).tiny)))
    c = jnp.clip(jnp.where(jnp.isfinite(c), c, 0), 0, top).astype(jnp.int32)
    return jnp.where(mask, _grid.hilbert_codes(c), 1 << (3 * _grid._ORDER_BITS))


def point_jacobian(sR, p, dof: int):
    """``d(T Exp(delta) p)/d delta = sR [I, -[p]x, p]`` for source points ``p (n, 3)``:
    ``(n, 3, dof)`` (dof 6 drops the scale column)."""
    n = p.shape[0]
    Jv = jnp.broadcast_to(sR, (n, 3, 3))
    Jw = -jnp.einsum("ij,njk->nik", sR, lie.hat(p))
    cols = [Jv, Jw]
    if dof == 7:
        cols.append((p @ sR.T)[:, :, None])
    return jnp.concatenate(cols, -1)


def plane_jacobian(sR, p, nvec, dof: int):
    """``n^T d(T Exp(delta) p)/d delta`` for per-row vectors ``nvec (n, 3)``: ``(n, 1, dof)``.

    With ``a = (sR)^T n``: ``[a, p x a, a . p]``.
    """
    a = nvec @ sR
    cols = [a, jnp.cross(p, a)]
    if dof == 7:
        cols.append(jnp.sum(a * p, -1, keepdims=True))
    return jnp.concatenate(cols, -1)[:, None, :]


def map_rows(fn, arrays, chunk: int):
    """Apply ``fn(*arrays) -> pytree of (n, ...)`` in row blocks of ``chunk`` (``lax.map``).

    One call when ``n <= chunk``; otherwise rows are zero-padded to a multiple of ``chunk``, mapped
    block by block (bounding the working set) and the padding dropped. Lossless.
    """
    n = arrays[0].shape[0]
    if n <= chunk:
        return fn(*arrays)
    nb = -(-n // chunk)
    pad = nb * chunk - n
    blocks = [jnp.pad(a, [(0, pad)] + [(0, 0)] * (a.ndim - 1)).reshape((nb, chunk) + a.shape[1:])
              for a in arrays]
    out = jax.lax.map(lambda xs: fn(*xs), tuple(blocks))
    return jax.tree_util.tree_map(lambda x: x.reshape((nb * chunk,) + x.shape[2:])[:n], out)


def _parked(points, m: np.ndarray) -> np.ndarray:
    """``points`` with the padded rows parked far away on a line, so they never enter a real
    neighbourhood (the kernels then see one shape per bucket)."""
    pts = np.asarray(points)
    valid = np.flatnonzero(m)
    if valid.size == 0:
        raise ValueError("target_mask: no valid target points")
    if valid.size == m.size:
        return pts
    lo, hi = pts[valid].min(0), pts[valid].max(0)
    ext = float(np.max(hi - lo)) or 1.0
    pad = np.flatnonzero(~m)
    parked = pts.copy()
    parked[pad] = hi + 10.0 * ext
    parked[pad, 0] += ext * np.arange(1, pad.size + 1)
    return parked


def anchor_knn(points, mask, k: int):
    """Exact k-NN lists of every row among the rows: ``(ids int32 (M, k'), dist (M, k'))``,
    ``k' = min(k, M)``, nearest first; ``ids`` on the device, ``dist`` a host (numpy) array in
    the points' dtype (its readers take a few columns). Each valid row lists itself first, then
    its nearest valid rows; when fewer than ``k'`` rows are valid its remaining columns name a
    padded row at distance ``inf`` (so :func:`splatreg._warm_nn.hop_graph` sees a list holding
    every valid row). A padded row lists only itself, at distance 0. Host-side
    (:func:`splatreg.geometry._search.host_self_knn` over the valid rows only), once per target;
    shared by the normal estimation and the warm correspondence search (:mod:`splatreg._warm_nn`)
    through the :class:`TargetCache`."""
    from splatreg.geometry._search import host_self_knn

    m = np.asarray(mask, bool)
    pts = np.asarray(points)
    n, kk = m.size, min(int(k), m.size)
    valid = np.flatnonzero(m)
    if valid.size == 0:
        raise ValueError("target_mask: no valid target points")
    dt = np.dtype(jnp.asarray(points).dtype)
    if valid.size == n:
        d, i = host_self_knn(pts, kk)
        return jnp.asarray(i), d.astype(dt, copy=False)
    kv = min(kk, valid.size)
    prefix = bool(m[:valid.size].all())  # the bucket padding: valid rows first
    d_v, i_v = host_self_knn(pts[:valid.size] if prefix else pts[valid], kv)
    i_v = i_v if prefix else valid[i_v].astype(np.int32)
    if kv < kk:  # fewer valid rows than columns: a padded row at distance inf
        i_v = np.concatenate([i_v, np.full((valid.size, kk - kv), np.flatnonzero(~m)[0],
                                           np.int32)], axis=1)
        d_v = np.concatenate([d_v, np.full((valid.size, kk - kv), np.inf)], axis=1)
    pad = np.flatnonzero(~m).astype(np.int32)
    if prefix:
        ids = np.concatenate([i_v, np.repeat(pad[:, None], kk, axis=1)])
        dist = np.concatenate([d_v.astype(dt), np.zeros((pad.size, kk), dt)])
    else:
        ids = np.repeat(np.arange(n, dtype=np.int32)[:, None], kk, axis=1)
        dist = np.zeros((n, kk), dt)
        ids[valid], dist[valid] = i_v, d_v
    return jnp.asarray(ids), dist


def anchor_normals(points, mask, knn: int, orient: str = "propagate", *,
                   return_neighbours: bool = False, neighbours=None):
    """Unit normals of the valid rows of ``points`` (k-NN PCA over valid rows only, so padding
    never enters a neighbourhood); padded rows get ``+z``. Shell-level (runs once per solve).

    ``neighbours``: optional lists from :func:`anchor_knn` (same points, mask and ``>= knn``
    columns), reused instead of a new search. With ``return_neighbours`` also returns the
    ``(M, min(knn, M))`` int32 k-NN lists the PCA used (each valid row's nearest valid rows,
    itself first; padded rows list padded rows).
    """
    from splatreg.geometry.normals import estimate_anchor_normals

    m = np.asarray(mask, bool)
    pts = points if neighbours is not None else _parked(points, m)  # lists never cross padding
    normals, nb = estimate_anchor_normals(jnp.asarray(pts), knn=knn, orient=orient,
                                          return_neighbours=True, neighbours=neighbours)
    if not m.all():
        normals = _plus_z_where_padded(normals, jnp.asarray(m))
    return (normals, jnp.asarray(nb, jnp.int32)) if return_neighbours else normals


@jax.jit
def _plus_z_where_padded(normals, mask):
    return jnp.where(mask[:, None], normals, jnp.zeros_like(normals).at[:, 2].set(1))


# --------------------------------------------------------------------------- target-side cache


class TargetCache:
    """Target-side prepared work (spatial index, normals, neighbour lists), keyed by the target.

    Entries are keyed by the identity of the ``target`` / ``target_mask`` objects a residual's
    ``prepare`` receives plus a description of the work (e.g. ``("normals", 30, "centroid")``),
    and hold references to those objects, so an entry can never be served for another target.
    :func:`splatreg.solvers.base.prepare_objective` installs a fresh cache for each solve (the
    ICP and SDF terms then share one index); :class:`splatreg.Tracker` keeps one across frames
    (its target never changes). ``hits`` / ``misses`` count lookups.
    """

    def __init__(self):
        self._store = {}
        self._transient = {}
        self.hits = 0
        self.misses = 0

    def get(self, target, mask, key, fn, *, transient: bool = False):
        """``fn()`` computed once per ``(target, mask, key)``; ``transient`` entries (source-side
        work) live only until :meth:`clear_transient` (the end of the solve)."""
        store = self._transient if transient else self._store
        k = (id(target), id(mask), key)
        hit = store.get(k)
        if hit is not None and hit[0] is target and hit[1] is mask:
            self.hits += 1
            return hit[2]
        self.misses += 1
        value = fn()
        store[k] = (target, mask, value)
        return value

    def __len__(self) -> int:
        """Number of kept (target-side) entries."""
        return len(self._store)

    def clear_transient(self):
        """Drop the per-solve (source-side) entries."""
        self._transient.clear()


_ACTIVE_CACHE: contextvars.ContextVar = contextvars.ContextVar("splatreg_target_cache",
                                                               default=None)


@contextlib.contextmanager
def target_cache_scope(cache: TargetCache | None = None):
    """Make ``cache`` (a new one for ``None``) the active :class:`TargetCache` in this block;
    an already active cache is kept when ``cache`` is ``None``. Yields the active cache."""
    active = _ACTIVE_CACHE.get()
    use = cache if cache is not None else (active if active is not None else TargetCache())
    token = _ACTIVE_CACHE.set(use)
    try:
        yield use
    finally:
        _ACTIVE_CACHE.reset(token)


def target_index(target, target_mask, points, mask, knn: int):
    """The target's :class:`~splatreg.spatial_index.SpatialIndex` through the active cache.

    With concrete points its cell and spacing are read off the target's exact k-NN lists
    (``("knn", knn)``, the lists :func:`hop_work` and the normals share) by
    :func:`knn_cell`, instead of the index's own strided-sample estimate (the same quantities,
    measured on every anchor). Traced points, or lists too short to measure the cell on:
    :func:`splatreg.spatial_index.build_index`'s auto cell."""
    from splatreg.spatial_index import build_index, index_with_spacing

    def build():
        if not (_is_traced(points) or _is_traced(mask)):
            _, dist = target_work(target, target_mask, ("knn", knn),
                                  lambda: anchor_knn(points, mask, knn))
            measured = knn_cell(np.asarray(dist), np.asarray(mask, bool))  # host lists
            if measured is not None:
                return index_with_spacing(points, measured[1], measured[0], mask=mask)
        return build_index(points, mask=mask)

    return target_work(target, target_mask, ("index",), build)


_CELL_COLUMN = 11  # the auto cell holds about 11 anchors within one cell of an anchor


def knn_cell(dist: np.ndarray, mask: np.ndarray):
    """``(spacing, cell)`` of an index measured on exact k-NN distance lists ``dist (M, k)``
    (self first) over the valid rows: the median nearest-distinct-neighbour distance and the
    median distance to the 11th other neighbour (the auto cell's definition), clamped to
    ``[s, 8 s]``. ``None`` when the lists are too short or the points (nearly) coincide."""
    if dist.shape[1] <= _CELL_COLUMN or not mask.any():
        return None
    pos, c = dist[mask, 1], dist[mask, _CELL_COLUMN]
    dup = pos <= 0
    if dup.any():  # exact duplicates: their nearest neighbour at a positive distance
        d = dist[mask][dup, 1:]
        pos[dup] = np.where(d > 0, d, np.inf).min(1)
    pos, c = pos[np.isfinite(pos)], c[np.isfinite(c)]
    if pos.size == 0 or c.size == 0:
        return None
    s = float(np.median(pos))
    cell = float(np.clip(np.median(c), s, 8 * s))
    return (s, cell) if s > 0 and np.isfinite(cell) and cell > 0 else None


def hop_work(target, target_mask, points, mask, knn: int, index=None):
    """``(hop, ids)``: the target's k-NN lists ``ids`` (``("knn", knn)``, shared with the normal
    estimation; terms pass the quality's ``knn`` or more, so one search serves every term: a
    shorter neighbourhood is a prefix of these lists) and the warm-search
    :class:`~splatreg._warm_nn.HopGraph` built from them, through the active cache. When
    ``points`` are traced (prepared inside ``jit``, as :func:`splatreg.register_batch` does)
    there is no host search: the hop lists come from the exact ``index`` query (``HOP_K``
    neighbours; ``ids`` is ``None``), or ``(None, None)`` without an index."""
    from splatreg._warm_nn import HOP_K, hop_graph

    if _is_traced(points) or _is_traced(mask):
        if index is None:
            return None, None
        from splatreg.spatial_index import knn_query

        ids, dist = knn_query(index, points, min(HOP_K, int(points.shape[0])))
        return hop_graph(points, mask, ids, dist), None
    ids, dist = target_work(target, target_mask, ("knn", knn),
                            lambda: anchor_knn(points, mask, knn))
    hop = target_work(target, target_mask, ("hop", knn),
                      lambda: hop_graph(points, mask, ids, dist))
    return hop, ids


def warm_match(search, T, source_points, hop, prev, hops: int = 1, beyond=None, box=None,
               entry=None):
    """Nearest target anchor of each ``T``-moved source row: :func:`splatreg._warm_nn.warm_nearest`
    from ``prev`` over ``hop`` (``box``: its box tier, :func:`splatreg.spatial_index.nearest_within`
    over the same index). ``prev`` ``None`` (a first search): from ``entry(q)`` starts
    (:func:`splatreg.spatial_index.cell_anchor`: near the surface most rows then certify in a
    few hops, far from it the buffers overflow into ``search``), else the exact ``search``."""
    from splatreg._warm_nn import first_nearest, warm_nearest

    q = jax.lax.stop_gradient(lie.act(T, source_points))
    if prev is None:
        if entry is None:
            return first_nearest(search, q)
        prev, hops = entry(q), max(hops, _ENTRY_HOPS)
    return warm_nearest(search, hop, q, prev, hops=hops, beyond=beyond, box=box)


_ENTRY_HOPS = 2  # tier-1 hops, at least, from cell_anchor starts (about a cell from the row)


def index_tiers(index) -> dict:
    """The keyword arguments of :func:`warm_match` that read ``index`` directly: the box tier
    (:func:`splatreg.spatial_index.nearest_within`) and the first search's starts
    (:func:`splatreg.spatial_index.cell_anchor`); none for another search structure (the batch
    path's tiles)."""
    from splatreg.spatial_index import SpatialIndex, cell_anchor, nearest_within

    if not isinstance(index, SpatialIndex):
        return {}
    return dict(box=lambda q, bound: nearest_within(index, q, bound),
                entry=lambda q: cell_anchor(index, q))


def greedy_match(T, source_points, hop, prev, hops: int = 4):
    """APPROXIMATE nearest target anchor of each ``T``-moved source row:
    :func:`splatreg._warm_nn.greedy_nearest` over ``hop`` from ``prev`` (``None``: from a
    strided-anchor start)."""
    from splatreg._warm_nn import greedy_nearest

    q = jax.lax.stop_gradient(lie.act(T, source_points))
    return greedy_nearest(hop, q, prev, hops=hops)


def target_work(target, mask, key, fn):
    """``fn()`` through the active :class:`TargetCache` (plain ``fn()`` when none is active).

    For a residual's ``prepare``: ``key`` must describe everything ``fn`` depends on besides
    ``target`` and ``mask`` (sizes, orientation mode...).
    """
    cache = _ACTIVE_CACHE.get()
    return fn() if cache is None else cache.get(target, mask, key, fn)


def source_work(source, mask, key, fn):
    """Like :func:`target_work` for source-side work (the source sample): shared by the
    residuals of one solve (so their correspondence searches are the same computation), never
    kept across solves."""
    cache = _ACTIVE_CACHE.get()
    return fn() if cache is None else cache.get(source, mask, key, fn, transient=True)


class PreparedResidual(Residual):
    """Base of the builtin residuals: ``residual`` / ``jacobian`` go through :meth:`prepare`
    (with the full-quality :class:`~splatreg.quality.QualityConfig`) and the compiled-loop
    :meth:`rows` / :meth:`linearize` (jit-compiled, cached per configuration and shapes), so both
    layers compute the same thing. Rows the solver would ignore (padding, rejected
    correspondences) are returned as zeros."""

    reorders_rows = True  # the solver may permute its source rows (see match_key)

    def match_key(self, state):
        """Identity of this term's nearest-neighbour search at a pose, or ``None`` (no search to
        share or warm-start). :func:`splatreg.solvers.base.evaluate` runs one :meth:`match` per
        distinct key and hands the result to every term with that key."""
        return None

    def match(self, T, state, prev, hops: int = 1, beyond=None):
        """``(idx (n,), dist (n,))``: the nearest target anchor of each transformed source row,
        warm-started from ``prev`` (the previous answers, or ``None``: exact search; ``hops``,
        ``beyond``: see :func:`splatreg._warm_nn.warm_nearest`). Called only for terms whose
        :meth:`match_key` is not ``None``; a subclass that returns a key must implement it."""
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

    def linearize_matched(self, T, state, transform: str, match):
        """:meth:`linearize` with the correspondences ``match`` already found."""
        return self.linearize(T, state, transform)

    def _state(self, target, source, transform):
        from splatreg.quality import QualityConfig

        return self.prepare(target, source, quality=QualityConfig(), transform=transform)

    def residual(self, T, target, source):
        T = jnp.asarray(T)
        rows = _rows_jit(self, T, self._state(target, source, "sim3"))
        return jnp.where(rows.mask[:, None], rows.r, 0)

    def jacobian(self, T, target, source, transform: str = "se3"):
        """Closed-form ``(n, dim, dof)`` Jacobian (``dof`` from ``transform``)."""
        T = jnp.asarray(T)
        rows, J = _linearize_jit(self, T, self._state(target, source, transform), transform)
        return jnp.where(rows.mask[:, None, None], J, 0)


@eqx.filter_jit
def _rows_jit(res, T, state):
    return res.rows(T, state)


@eqx.filter_jit
def _linearize_jit(res, T, state, transform):
    return res.linearize(T, state, transform)
