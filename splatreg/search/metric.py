"""The distance expression and the row minimum that every search tier shares (private).

The exact grid tiers (:mod:`splatreg.search.exact`), the warm-started search
(:mod:`splatreg.search.warm`) and the kd-tile search (:mod:`splatreg.search.tiles`) certify one
another's answers and must return identical distances, so they compute them with this one
expression (the x, y, z squares summed in that order) and pick a row's first minimum the same way.
"""

from __future__ import annotations

import jax.numpy as jnp

__all__ = ["sq_dist", "min_slot"]

_EXACT_FLOAT_INTS = 1 << 24  # a float32 iota holds every slot index exactly below this


def sq_dist(ax, ay, az, qx, qy, qz):
    """Squared distance between points ``(ax, ay, az)`` and ``(qx, qy, qz)`` (broadcasting)."""
    return (ax - qx) ** 2 + (ay - qy) ** 2 + (az - qz) ** 2


def min_slot(d, iota=None, keepdims: bool = False):
    """Smallest value of each row of ``d (..., C)`` and its first slot (int32).

    A float where-min (it vectorises better on CPU than ``argmin``'s index-carrying reduction)
    over ``iota``, a float ``arange(C)`` (built in ``d``'s dtype when ``None``); ``argmin`` when
    ``C`` is past the integers a float32 holds exactly. ``keepdims`` keeps the reduced axis.
    """
    m = jnp.min(d, -1, keepdims=True)
    c = d.shape[-1]
    if c >= _EXACT_FLOAT_INTS:
        j = jnp.argmin(d, -1, keepdims=True).astype(jnp.int32)
    else:
        iota = jnp.arange(c, dtype=d.dtype) if iota is None else iota
        j = jnp.min(jnp.where(d == m, iota, jnp.inf), -1, keepdims=True)
        j = jnp.minimum(j, c - 1).astype(jnp.int32)
    return (m, j) if keepdims else (m[..., 0], j[..., 0])
