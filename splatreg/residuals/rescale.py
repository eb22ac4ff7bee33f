"""A residual config expressed in the normalised frames of a conditioned pair
(:class:`~splatreg.core.conditioning.Normalizer`): its length fields divided by ``L``."""

from __future__ import annotations

import copy

import jax
import numpy as np

from splatreg.core.conditioning import Normalizer

__all__ = ["rescale_residual"]

_LENGTH_FIELDS = {"ICP": ("max_correspondence_distance",), "SDF": ("sigma",)}
_LENGTH_ROWS = ("ICP", "SDF")  # residuals whose rows are lengths (a fixed robust scale is one)


def rescale_residual(r, norm: Normalizer):
    """A copy of residual ``r`` expressed in the normalised frames.

    Length-valued fields (``ICP.max_correspondence_distance``, ``SDF.sigma`` and any field a
    user residual lists in a ``length_fields`` class attribute) are divided by ``L``. So is a
    fixed robust scale (``Huber(scale)``, ``("cauchy", scale)``) of a residual whose rows are
    lengths: ``ICP``, ``SDF``, and a user residual that lists ``"robust"`` in ``length_fields``
    (an adaptive kernel, ``scale=None``, needs nothing). A ``Prior``'s reference pose is
    conjugated into the normalised frames and its translation sigmas divided by ``L``; its rows
    are dimensionless, so its robust scale is kept.
    """
    from splatreg.residuals.prior import Prior

    if isinstance(r, Prior):
        sig = np.asarray(r.sigmas, np.float64).copy()
        sig[:3] /= norm.L
        return _with_fields(r, T0=norm.to_normalized(r.T0), sigmas=sig)
    fields = _LENGTH_FIELDS.get(type(r).__name__, ()) + tuple(getattr(type(r), "length_fields", ()))
    changes = {n: _same_kind(getattr(r, n), float(np.asarray(getattr(r, n))) / norm.L)
               for n in fields if n != "robust" and getattr(r, n, None) is not None}
    if type(r).__name__ in _LENGTH_ROWS or "robust" in fields:
        robust = _rescaled_robust(getattr(r, "robust", None), norm.L)
        if robust is not None:
            changes["robust"] = robust
    return _with_fields(r, **changes) if changes else r


def _same_kind(old, value: float):
    """``value`` as an array leaf when the field held one (traced), else a float (static)."""
    return np.asarray(value, np.float64) if isinstance(old, (np.ndarray, jax.Array)) else value


def _rescaled_robust(spec, L: float):
    """A fixed-scale robust kernel with its scale divided by ``L`` (``None``: nothing to do)."""
    from splatreg.residuals.base import resolve_robust

    kernel = resolve_robust(spec)
    if kernel is None or kernel.scale is None:
        return None
    return _with_fields(kernel, scale=float(np.asarray(kernel.scale)) / L)


def _with_fields(obj, **changes):
    """Shallow copy of a frozen (equinox / dataclass) object with some fields replaced,
    static ones included, without re-running its ``__init__`` validation."""
    new = copy.copy(obj)
    for k, v in changes.items():
        object.__setattr__(new, k, v)
    return new
