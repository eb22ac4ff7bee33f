"""Pose prior: pull ``T`` towards a reference pose ``T0`` in the tangent space.

``r = log(T0^{-1} T) / sigmas`` with the Sim(3) logarithm ``[v, omega, sigma]`` (7 rows). For an
SE(3) pose the scale row is identically zero and the first six rows are exactly the SE(3)
logarithm ``[v, omega]``, so one residual serves both transforms. Its Jacobian (the inverse right
Jacobian of the log, scaled) is left to ``jax.jacfwd`` over the tangent: one 4x4 logarithm per
iteration, negligible next to the geometric terms. Inside an SE(3) solve the prepared rows use
the SE(3) logarithm (identical values, no Sim(3) matrix exponential to compile).
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from splatreg.core import lie
from splatreg.residuals.base import Residual, Rows, dof_of

__all__ = ["Prior", "PriorState"]


class Prior(Residual):
    """``Prior(T0=None, sigmas=1.0, weight=1.0, robust=None)``: tangent-space pose prior.

    Args:
        T0: the ``(4, 4)`` reference pose (``None`` = identity), SE(3) or Sim(3).
        sigmas: per-dof standard deviations ``[v (3), omega (3), sigma (1)]``: a scalar, a
            6-vector (the scale row then gets 1.0) or a 7-vector; translation in the points'
            units, rotation in radians, scale in log-scale. All must be > 0.
        weight, robust: as :class:`~splatreg.residuals.base.Residual`.
    """

    T0: Any = None
    sigmas: Any = None

    def __init__(self, T0=None, sigmas=1.0, weight=1.0, robust=None):
        self.T0 = np.eye(4) if T0 is None else _check_pose(T0)
        self.sigmas = _check_sigmas(sigmas)
        self.weight = weight
        self.robust = robust

    def residual(self, T, target=None, source=None):
        """``log(T0^{-1} T) / sigmas``, shape ``(7,)`` (the Sim(3) logarithm)."""
        return self._value(jnp.asarray(T), "sim3")

    def _value(self, T, transform: str):
        E = _inverse(jnp.asarray(self.T0, T.dtype)) @ T
        if transform == "se3":  # same value for SE(3) poses, without Sim(3)'s matrix exponential
            xi = jnp.concatenate([lie.se3_log(E), jnp.zeros((1,), T.dtype)])
        else:
            xi = lie.sim3_log(E)
        return xi / jnp.asarray(self.sigmas, T.dtype)

    def dim(self) -> int:
        return 7

    def prepare(self, target, source, *, quality, transform, source_mask=None):
        return PriorState(dof_of(transform) == 6)

    def rows(self, T, state) -> Rows:
        r = self._value(T, "se3" if state.se3 else "sim3")[None]
        return Rows(r, jnp.ones((1,), bool), {})


class PriorState(eqx.Module):
    """Prepared prior: only which logarithm the solve's transform needs."""

    se3: bool = eqx.field(static=True)


def _inverse(T0):
    """Closed-form inverse of a similarity ``[[sR, t], [0, 1]]`` (``s^2 = |col 0|^2``)."""
    A, t = T0[:3, :3], T0[:3, 3]
    Ainv = A.T / jnp.sum(A[:, 0] ** 2)
    top = jnp.concatenate([Ainv, -(Ainv @ t)[:, None]], 1)
    return jnp.concatenate([top, jnp.asarray([[0, 0, 0, 1]], T0.dtype)], 0)


def _check_pose(T0):
    if isinstance(T0, jax.core.Tracer):
        if tuple(T0.shape) != (4, 4):
            raise ValueError(f"Prior.T0: expected a (4, 4) transform, got shape {tuple(T0.shape)}")
        return T0
    arr = np.asarray(T0, dtype=np.float64)
    if arr.shape != (4, 4):
        raise ValueError(f"Prior.T0: expected a (4, 4) transform, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("Prior.T0: contains non-finite values")
    return arr


def _check_sigmas(sigmas):
    s = np.asarray(sigmas, dtype=np.float64)
    if s.ndim == 0:
        s = np.full((7,), float(s))
    elif s.shape == (6,):
        s = np.concatenate([s, [1.0]])
    elif s.shape != (7,):
        raise ValueError(f"Prior.sigmas: expected a scalar, (6,) or (7,), got shape {s.shape}")
    if not np.all(np.isfinite(s) & (s > 0)):
        raise ValueError(f"Prior.sigmas: every sigma must be finite and > 0, got {s.tolist()}")
    return s
