"""Robust kernels on residual row norms, applied by the solver through IRLS: :class:`Huber`,
:class:`Cauchy` (fixed or adaptive MAD scale), :class:`Truncated` (truncated least squares with
an overlap estimated from the data) and :func:`resolve_robust` for the ``robust=`` argument of
every residual."""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["RobustKernel", "Huber", "Cauchy", "Truncated", "resolve_robust"]


class RobustKernel(eqx.Module):
    """A robust loss on row norms ``e = ||r_i||`` applied by IRLS.

    ``scale=None`` makes the scale adaptive: ``tuning * 1.4826 * median(e)`` over the valid rows
    at the current linearisation point (a MAD-style noise estimate). A number fixes it, in the
    residual's units.
    """

    scale: float | None = None

    tuning = 1.0

    def __check_init__(self):
        if self.scale is not None and not isinstance(self.scale, jax.core.Tracer):
            s = float(np.asarray(self.scale))
            if not (np.isfinite(s) and s > 0):
                raise ValueError(f"{type(self).__name__}.scale: expected > 0, got {self.scale!r}")

    def adaptive_scale(self, e, gate, mask):
        """The scale at one linearisation point when ``scale`` is None: ``tuning * 1.4826 *
        median(e)`` over the rows of ``mask`` (``gate``: see :meth:`row_cost`)."""
        k = jnp.sum(mask)
        srt = jnp.sort(jnp.where(mask, e, jnp.inf))
        med = srt[jnp.maximum((k - 1) // 2, 0)]
        return self.tuning * 1.4826 * jnp.where(k > 0, med, 1.0)

    @abc.abstractmethod
    def rho(self, e, s):
        """Loss of row norm ``e`` at scale ``s`` (``~ e^2 / 2`` for small ``e``)."""

    @abc.abstractmethod
    def irls_weight(self, e, s):
        """IRLS weight ``rho'(e) / e``."""

    def row_cost(self, e, gate, s):
        """The cost of rows with norms ``e``; ``gate`` is each row's correspondence distance
        (:attr:`splatreg.residuals.base.Rows.gate`, the row norm when a term gives none), read
        only by a kernel that rejects rows (:class:`Truncated`)."""
        return self.rho(e, s)

    def row_weight(self, e, gate, s):
        """The IRLS weight of rows with norms ``e`` (``gate``: see :meth:`row_cost`)."""
        return self.irls_weight(e, s)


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


class Truncated(RobustKernel):
    """Truncated least squares: ``min(e, s)^2 / 2``, so a row beyond ``s`` counts as a constant
    and pulls on nothing (a correspondence with no counterpart in the other cloud).

    The rows it cuts are those whose correspondence distance (the term's ``gate``: an ICP
    pair's point distance, also for point-to-plane rows; the row norm otherwise) exceeds ``s``.
    Adaptive scale (``scale=None``): the trimmed-ICP overlap estimate of Chetverikov et al.
    (2005) at each linearisation point. With the valid distances sorted, ``e_(1) <= ... <=
    e_(n)``, the kept fraction is ``xi* = argmin mse(xi) / xi^(1 + lam)`` over ``xi`` in
    ``[min_overlap, 1]`` (``mse(xi)`` the mean square of the ``xi n`` smallest norms, ``lam = 2``),
    and ``s = e_(xi* n)``. Rows drawn from one distribution are all kept (the ratio falls
    while the tail grows slower than ``xi^3``); a far group (the part of the source the target
    never saw) is cut where its norms jump. The scale is held while the solver tries a step,
    so the trial cost is the same truncated loss.

    Args:
        scale: a fixed truncation distance (the residual's units), or None (adaptive).
        min_overlap: the smallest kept fraction the adaptive scale may choose.
    """

    min_overlap: float = eqx.field(default=0.2, static=True)

    lam = 2.0

    def adaptive_scale(self, e, gate, mask):
        k = jnp.sum(mask)
        srt = jnp.sort(jnp.where(mask, gate, jnp.inf))
        rank = jnp.arange(1, srt.shape[0] + 1, dtype=e.dtype)
        fin = jnp.isfinite(srt)
        mse = jnp.cumsum(jnp.where(fin, srt * srt, 0)) / rank
        xi = rank / jnp.maximum(k, 1).astype(e.dtype)
        ok = fin & (xi >= jnp.minimum(self.min_overlap, 1.0))
        psi = jnp.where(ok, mse / xi ** (1.0 + self.lam), jnp.inf)
        j = jnp.argmin(psi)
        return jnp.where(k > 0, srt[j], 1.0)

    def rho(self, e, s):
        return 0.5 * jnp.minimum(e, s) ** 2

    def search_bound(self, scale, overlap, trimmed_rmse):
        """A distance ``B`` past which the adaptive scale should not need exact distances,
        from the current iterate's scale, kept fraction ``xi`` (``overlap``) and trimmed RMS.

        Give every row beyond ``B`` the distance ``B`` (its lower bound). The overlap
        objective over those rows, ``mse(xi') / xi'^(1 + lam)`` for ``xi' > xi``, first rises
        and then falls, so it stays above its minimum at ``xi`` when it does at both ends: just
        past ``xi`` (``B^2 > (2 + lam) mse``) and at ``xi' = 1``
        (``B^2 > mse (xi^-(1 + lam) - xi) / (1 - xi)``, the larger). ``B`` is that with a
        factor 2 on ``B^2``, and at least twice the scale; the solver checks the bound at each
        evaluation (:func:`splatreg.solvers.base.assemble`)."""
        dt = jnp.asarray(scale).dtype
        xi = jnp.clip(jnp.asarray(overlap, dt), 1e-3, 0.99)
        ends = (xi ** -(1.0 + self.lam) - xi) / (1.0 - xi)
        need = jnp.sqrt(2.0 * jnp.maximum(ends, 2.0 + self.lam)) * jnp.asarray(trimmed_rmse, dt)
        return jnp.maximum(2.0 * jnp.asarray(scale, dt), need)

    def irls_weight(self, e, s):
        return (e <= s).astype(e.dtype)

    def row_cost(self, e, gate, s):
        return jnp.where(gate <= s, 0.5 * e * e, 0.5 * s * s)

    def row_weight(self, e, gate, s):
        return (gate <= s).astype(e.dtype)


_ROBUST = {"huber": Huber, "cauchy": Cauchy, "truncated": Truncated}


def resolve_robust(spec) -> RobustKernel | None:
    """``None`` / ``"none"`` -> no kernel; ``"huber"`` / ``"cauchy"`` / ``"truncated"`` ->
    adaptive-scale kernel;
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
        f"robust: expected None, 'huber', 'cauchy', 'truncated', (name, scale) or a RobustKernel, "
        f"got {spec!r}"
    )
