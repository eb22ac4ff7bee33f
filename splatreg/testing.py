"""Testing helpers for residual authors.

:func:`assert_residual_jacobian` checks the Jacobian the solver would use for a residual -- its
analytic ``jacobian`` (or closed form for the builtins), else the ``jax.jacfwd`` autodiff one --
against central finite differences over the right-perturbation tangent ``T @ Exp(delta)``.
Run it in float64 (``jax.config.update("jax_enable_x64", True)`` and float64 inputs); in
float32 use ``eps ~ 1e-3`` and a looser ``atol``.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from splatreg.core import lie
from splatreg.core.quality_config import QualityConfig
from splatreg.residuals.base import Residual, linearize_jit, rows_jit, dof_of, prepare_state

__all__ = ["assert_residual_jacobian"]


def assert_residual_jacobian(residual, T, target, source, *, atol=1e-4, eps=1e-6,
                             max_mismatch=0.02, transform="se3"):
    """Assert ``residual``'s Jacobian matches the numerical one on enough rows.

    The residual is prepared once (full quality); the numerical Jacobian differentiates its rows
    by central differences ``(r(T Exp(eps e_k)) - r(T Exp(-eps e_k))) / (2 eps)``, re-finding any
    correspondences at each perturbed pose. A row matches when its largest absolute entry error
    is ``<= atol``; rows that are masked at ``T`` or at a perturbed pose are skipped, and up to a
    ``max_mismatch`` fraction of rows may fail (a correspondence residual's nearest neighbour can
    switch inside the finite-difference stencil).

    Args:
        residual: a :class:`~splatreg.residuals.Residual`.
        T: the ``(4, 4)`` pose to test at.
        target, source: the residual's inputs.
        atol: per-entry absolute tolerance.
        eps: finite-difference step on each tangent coordinate.
        max_mismatch: tolerated fraction of mismatching rows, in ``[0, 1)``.
        transform: ``"se3"`` (6 columns) or ``"sim3"`` (7 columns) -- an additive extension of the
            reference signature, which infers nothing from ``T``.

    Returns:
        float: the largest per-row error over the compared rows.

    Raises:
        AssertionError: more than ``max_mismatch`` of the rows mismatch, or no row is comparable.
        ValueError: bad arguments.
    """
    if not isinstance(residual, Residual):
        raise ValueError(f"residual: expected a Residual, got {type(residual).__name__}")
    if not (0 <= max_mismatch < 1):
        raise ValueError(f"max_mismatch: expected a fraction in [0, 1), got {max_mismatch!r}")
    if not (eps > 0 and atol >= 0):
        raise ValueError(f"eps must be > 0 and atol >= 0, got eps={eps!r}, atol={atol!r}")
    dof = dof_of(transform)
    state = prepare_state(residual, target, source, quality=QualityConfig(), transform=transform)
    T = jnp.asarray(T)
    rows, J = linearize_jit(residual, T, state, transform)
    rows_at = lambda T, s: rows_jit(residual, T, s)  # noqa: E731
    num, ok = [], np.asarray(rows.mask)
    for k in range(dof):
        d = jnp.zeros((dof,), T.dtype).at[k].set(eps)
        rp, rm = rows_at(lie.retract(T, d), state), rows_at(lie.retract(T, -d), state)
        num.append((np.asarray(rp.r) - np.asarray(rm.r)) / (2 * eps))
        ok = ok & np.asarray(rp.mask) & np.asarray(rm.mask)
    num = np.stack(num, -1)
    err = np.max(np.abs(np.asarray(J) - num), axis=(-2, -1))[ok]
    if err.size == 0:
        raise AssertionError(f"{type(residual).__name__}: no residual row is valid at T")
    bad = float(np.mean(~(err <= atol)))
    if bad > max_mismatch:
        worst = int(np.argmax(err))
        raise AssertionError(
            f"{type(residual).__name__} Jacobian mismatch: {bad:.1%} of {err.size} rows exceed "
            f"atol={atol:g} (allowed {max_mismatch:.1%}); worst row error {err[worst]:.3g}"
        )
    return float(np.max(err))
