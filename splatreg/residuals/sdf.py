"""Gaussian-SDF residual: the target's signed-distance proxy at transformed source samples.

``r_i = d(T p_i)`` with ``d`` the Gaussian-SDF field of the target
(:mod:`splatreg.geometry.gaussian_sdf`: anchors = target means, outward anchor normals,
bandwidth ``sigma``), one row per source sample. The field returns ``d`` and its exact gradient
``grad d`` in closed form, so the Jacobian needs no autodiff::

    dr/d delta = grad d(T p)^T  d(T Exp(delta) p)/d delta = [a, p x a, a . p],  a = (sR)^T grad d

(the last column only for Sim(3)). Prepared once per solve: anchor normals (k-NN PCA, outward),
anchor weights, ``sigma`` (auto: twice the median Gaussian scale of the target), the source
sample and, for the truncated field, a spatial index over the anchors (and, with
``neighbours="graph"``, the anchors' k-NN lists). Target-side work comes from the solve's
:class:`~splatreg.residuals.target.PreparedTarget`, so it is shared with an ICP term of the same
solve and reused across a :class:`splatreg.Tracker`'s frames.
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from splatreg.core import lie
from splatreg.core.validation import check_option
from splatreg.core.types import Gaussians
from splatreg.geometry.gaussian_sdf import finalize_field, trunc_block, sdf_field, sdf_field_trunc
from splatreg.geometry.gaussian_sdf import field_inputs as _sdf_inputs
from splatreg.residuals.base import (
    Rows, SearchResidual, TargetNeeds, dof_of, index_tiers, map_rows, opt_float, opt_int,
    plane_jacobian, source_sample, warm_match,
)
from splatreg.search.index import nearest

__all__ = ["SDF", "SDFState", "auto_sdf_sigma"]

_SIGMA_MULT = 2.0
_NEIGHBOURS = ("index", "graph")


class SDFState(eqx.Module):
    """Once-per-solve SDF state (target field inputs and the source sample)."""

    anchors: Any
    normals: Any
    weights: Any
    anchor_mask: Any
    sigma: Any
    trunc_sigmas: Any
    index: Any
    source_points: Any
    source_mask: Any
    graph: Any
    hop: Any  # splatreg.search.warm.HopGraph (warm-started search, graph mode) or None
    k: int = eqx.field(static=True)
    chunk: int = eqx.field(static=True)
    sdf_chunk: int = eqx.field(static=True)


def auto_sdf_sigma(target: Gaussians, mask=None):
    """``2 x`` the median Gaussian scale (per Gaussian its largest linear axis), the same rule
    as ``register``'s default residual set."""
    # host-side numpy: no per-size compilation before the solve (shapes stay bucketed)
    raw = np.asarray(target.scales)
    s = (np.exp(raw) if target.log_scales else raw).max(-1)
    if mask is not None:
        s = s[np.asarray(mask, bool)]
    sigma = jnp.asarray(_SIGMA_MULT * np.median(s), raw.dtype)
    if not bool(jnp.isfinite(sigma) & (sigma > 0)):
        raise ValueError(
            "SDF(sigma=None): cannot derive sigma from the target's scales (median scale is "
            f"{float(sigma) / _SIGMA_MULT!r}); pass sigma= explicitly"
        )
    return sigma


class SDF(SearchResidual):
    """``SDF(sigma=None, weight=1.0, n_points=None, *, robust=None, trunc_sigmas=None,
    use_opacity=False, knn=None, neighbours="index")``.

    Args:
        sigma: kernel bandwidth in the target's units; ``None`` (or ``"auto"``) derives it as
            twice the target's median Gaussian scale (needs a ``Gaussians`` target).
        weight, robust: as :class:`~splatreg.residuals.base.Residual`.
        n_points: source samples (deterministic random subset); ``None`` = every source point
            (the quality policy's ``n_points`` fills only :func:`splatreg.pipelines.register.default_residuals`).
        trunc_sigmas: ``None`` evaluates the full field (every anchor); a value keeps each
            query's ``k`` nearest anchors (through a spatial index) within
            ``trunc_sigmas * sigma`` -- the fast tracking path.
        use_opacity: weight each anchor by ``sigmoid(opacity)`` (opacities are stored logits).
        knn: normal-estimation neighbourhood and truncated top-k size; ``None`` = quality's.
        neighbours: how the truncated field finds each query's ``k`` anchors (only with
            ``trunc_sigmas``). ``"index"``: the exact ``k`` nearest, one k-NN search through
            the spatial index per query. ``"graph"``: the ``k``-NN list (from the normal
            estimation, prepared once) of the query's nearest anchor, one nearest-neighbour
            search per query (several times cheaper). By the triangle inequality the two sets
            agree for a query on the surface and differ only at the rim of the neighbourhood as
            it moves off (by less than the distance to the nearest anchor); the field stays
            the exact truncated proxy over the set used, with its exact gradient.
    """

    sigma: Any = eqx.field(default=None, static=True)
    n_points: Any = eqx.field(default=None, static=True)
    trunc_sigmas: Any = eqx.field(default=None, static=True)
    use_opacity: bool = eqx.field(default=False, static=True)
    knn: Any = eqx.field(default=None, static=True)
    neighbours: str = eqx.field(default="index", static=True)

    def __init__(self, sigma=None, weight=1.0, n_points=None, *, robust=None, trunc_sigmas=None,
                 use_opacity=False, knn=None, neighbours="index"):
        auto = isinstance(sigma, str) and sigma == "auto"
        self.sigma = None if auto else opt_float(sigma, "SDF", "sigma")
        self.weight = weight
        self.n_points = opt_int(n_points, "SDF", "n_points", 1)
        self.robust = robust
        self.trunc_sigmas = opt_float(trunc_sigmas, "SDF", "trunc_sigmas")
        check_option(use_opacity, "SDF.use_opacity", (True, False))
        self.use_opacity = bool(use_opacity)
        self.knn = opt_int(knn, "SDF", "knn", 3)
        if neighbours not in _NEIGHBOURS:
            raise ValueError(f"SDF.neighbours: expected one of {_NEIGHBOURS}, got {neighbours!r}")
        if neighbours == "graph" and self.trunc_sigmas is None:
            raise ValueError("SDF.neighbours='graph' needs trunc_sigmas (the full field reads "
                             "every anchor)")
        self.neighbours = neighbours

    def dim(self) -> int:
        return 1

    def requires(self) -> frozenset:
        need = {"target_points", "source_points"}
        if self.sigma is None or self.use_opacity:
            need.add("target_gaussians")
        return frozenset(need)

    def target_needs(self, quality) -> TargetNeeds:
        """Outward (propagated) normals with their neighbour lists; the index for the truncated
        field; the hop graph for ``neighbours="graph"``."""
        k = self._knn(quality)
        return TargetNeeds(max(k, quality.knn), index=self.trunc_sigmas is not None,
                           hop=self.neighbours == "graph", normals=((k, "propagate"),))

    traced_prepare = False  # the normals and the auto sigma are host computations

    def prepare(self, target, source, *, quality, transform, source_mask=None, sample=None):
        """State over the :class:`~splatreg.residuals.target.PreparedTarget` ``target`` and the
        source sample (``sample``: the solve's shared ``(points, mask)``, else drawn here)."""
        dof_of(transform)
        anchors, tmask = target.points, target.mask
        normals, graph = target.normals_for(self._knn(quality), "propagate")
        g = target.target
        weights = None
        if self.use_opacity:
            if not isinstance(g, Gaussians):
                raise ValueError("SDF(use_opacity=True) needs a Gaussians target (its opacities)")
            weights = jax.nn.sigmoid(jnp.reshape(jnp.asarray(g.opacities, anchors.dtype), (-1,)))
        if self.sigma is None:
            if not isinstance(g, Gaussians):
                raise ValueError(
                    "SDF(sigma=None) derives sigma from the target's Gaussian scales, but the "
                    f"target is a {type(g).__name__}; pass sigma= explicitly"
                )
            sigma = auto_sdf_sigma(g, tmask)
        else:
            sigma = self.sigma
        trunc = None if self.trunc_sigmas is None else jnp.asarray(self.trunc_sigmas,
                                                                    anchors.dtype)
        index = target.index if trunc is not None else None
        graph, hop = (graph, target.hop) if self.neighbours == "graph" else (None, None)
        sp, sm = sample if sample is not None else \
            source_sample(source, source_mask, self.n_points)
        return SDFState(
            anchors, normals, weights, tmask, jnp.asarray(sigma, anchors.dtype), trunc, index,
            sp, sm, graph, hop, k=min(self._knn(quality), int(anchors.shape[0])),
            chunk=quality.jac_row_chunk, sdf_chunk=quality.sdf_chunk_size,
        )

    def _field(self, state: SDFState, q, nearest_ids=None):
        if state.graph is not None:
            return _graph_field(state, q, nearest_ids)
        if state.trunc_sigmas is None:
            return sdf_field(state.anchors, state.normals, state.weights, q, state.sigma,
                             chunk_size=state.sdf_chunk, anchor_mask=state.anchor_mask)
        return sdf_field_trunc(state.anchors, state.normals, state.weights, q, state.sigma,
                               k=state.k, trunc_sigmas=state.trunc_sigmas, index=state.index,
                               chunk_size=state.sdf_chunk, anchor_mask=state.anchor_mask)

    def _eval(self, T, state: SDFState, dof, match=None):
        sR = T[:3, :3]

        def block(p, ids=None):
            q = lie.act(T, p)
            d, grad = self._field(state, jax.lax.stop_gradient(q), ids)
            d, grad = jax.lax.stop_gradient(d), jax.lax.stop_gradient(grad)
            # value d, derivative grad d . dq (exact first order; keeps rows differentiable)
            r = d + jnp.sum(grad * (q - jax.lax.stop_gradient(q)), -1)
            J = plane_jacobian(sR, p, grad, dof) if dof else None
            return r[:, None], J

        rows = (state.source_points,) if match is None else (state.source_points, match[0])
        r, J = map_rows(block, rows, state.chunk)
        m = state.source_mask & jnp.isfinite(r[:, 0])
        cnt = jnp.maximum(jnp.sum(m), 1)
        rmse = jnp.sqrt(jnp.sum(jnp.where(m, r[:, 0] ** 2, 0)) / cnt)
        return Rows(r, m, {"rmse": rmse}), J

    def match(self, T, state: SDFState, prev, hops: int = 1, beyond=None):
        return warm_match(lambda q: nearest(state.index, q), T, state.source_points, state.hop,
                          prev, hops, beyond, **index_tiers(state.index))



def _graph_field(state: SDFState, q, i=None):
    """Truncated field over the prepared k-NN list of each query's nearest anchor (``i``, else
    searched here)."""
    p, a, n, om, valid = _sdf_inputs(state.anchors, state.normals, state.weights, q,
                                     state.anchor_mask)
    if i is None:
        i, _ = nearest(state.index, q)
    inv_s2 = 1 / state.sigma**2
    r2 = (state.trunc_sigmas * state.sigma) ** 2
    d, _, grad = finalize_field(*trunc_block(p, state.graph[i], a, n, om, valid, inv_s2, r2), inv_s2)
    return d, grad
