"""Host values onto the device without a compiled program.

``jnp.asarray`` of a numpy array or a Python scalar runs a small compiled program on CPU (an
identity copy, or a dtype conversion), one per shape and dtype: a compile in a new process and a
compilation-cache load in a warm one, some tens of milliseconds each on the paths a registration
takes. :func:`to_device` converts on the host with numpy and hands the buffer over with
``jax.device_put``, which needs no program. The caller's buffer is copied on the host first, as
``jnp.asarray`` copies it, so a later change to it never shows in the array (``device_put``'s
own copy may run after it returns).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["to_device", "on_host"]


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
    if a is x or a.base is not None:  # the caller's buffer (it may change later): copy it here
        a = a.copy()
    return jax.device_put(a, may_alias=True)  # a buffer only the new array holds


def on_host(values) -> bool:
    """Whether numpy can compute on ``values`` in place of a compiled program: none is a tracer,
    and each is a host value or a JAX array on CPU devices only (where reading it is a view)."""
    for v in values:
        if isinstance(v, jax.core.Tracer):
            return False
        if isinstance(v, jax.Array) and any(d.platform != "cpu" for d in v.devices()):
            return False
    return True
