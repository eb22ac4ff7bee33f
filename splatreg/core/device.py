"""Host values onto the device without a compiled program.

``jnp.asarray`` of a numpy array or a Python scalar runs a small compiled program on CPU (an
identity copy, or a dtype conversion), one per shape and dtype: a compile in a new process and a
compilation-cache load in a warm one, some tens of milliseconds each on the paths a registration
takes. :func:`to_device` converts on the host with numpy and hands the buffer over with
``jax.device_put``, which needs no program.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["to_device"]


def to_device(x, dtype=None):
    """``x`` as a JAX array (of ``dtype`` when given), like ``jnp.asarray(x, dtype)``.

    A host value (numpy array, Python or numpy scalar, nested list) is converted by numpy and
    transferred by ``jax.device_put``; JAX arrays and tracers go through ``jnp.asarray``. Types
    follow JAX's canonical dtypes (float64 becomes float32 unless x64 is enabled). With no
    ``dtype``, a Python scalar gives a strongly typed array (``jnp.asarray`` would make it
    weakly typed): pass a ``dtype`` for scalars."""
    if isinstance(x, (jax.Array, jax.core.Tracer)):
        return jnp.asarray(x, dtype)
    a = np.asarray(x, None if dtype is None else jnp.dtype(dtype))
    return jax.device_put(a)
