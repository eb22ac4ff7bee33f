"""Robust kernels on residual row norms, applied by the solver through IRLS: :class:`Huber`,
:class:`Cauchy` (fixed or adaptive MAD scale) and :func:`resolve_robust` for the ``robust=``
argument of every residual."""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["RobustKernel", "Huber", "Cauchy", "resolve_robust"]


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
