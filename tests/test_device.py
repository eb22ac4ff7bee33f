"""Host values onto the device without compiled programs (``splatreg.core.device``), and the
registration path free of the small programs ``jnp.asarray`` and eager operators compile."""

import contextlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax, monitoring

import splatreg
from splatreg import synthetic as S
from splatreg.core.device import to_device

_TRACE = "/jax/core/compile/jaxpr_trace_duration"
_traced: list = []
_listening: list = []


def _listener(event, duration, **kw):
    if _listening and event == _TRACE:
        _traced.append(kw.get("fun_name"))


monitoring.register_event_duration_secs_listener(_listener)


@contextlib.contextmanager
def traced_programs():
    """The names of the functions JAX traces for compilation inside the block."""
    _traced.clear()
    _listening.append(True)
    try:
        yield _traced
    finally:
        _listening.pop()


@pytest.mark.parametrize("value, dtype", [
    (np.linspace(0, 1, 12, dtype=np.float64).reshape(4, 3), jnp.float32),
    (np.arange(6, dtype=np.float32).reshape(2, 3), None),
    (np.array([True, False, True]), None),
    (np.arange(8, dtype=np.int64).reshape(4, 2), jnp.int32),
    (0.25, jnp.float32),
    (True, jnp.float32),
    ([[1, 2], [3, 4]], jnp.float32),
])
def test_to_device_equals_jnp_asarray_without_a_program(value, dtype):
    want = jnp.asarray(value, dtype)
    with traced_programs() as names:
        got = to_device(value, dtype)
    assert names == []
    assert isinstance(got, jax.Array) and got.dtype == want.dtype and got.shape == want.shape
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def test_to_device_copies_host_buffers_and_passes_jax_values_through():
    a = np.ones(4, np.float32)
    x = to_device(a)
    a[0] = 5.0  # the device array does not alias the host buffer
    np.testing.assert_array_equal(np.asarray(x), np.ones(4))
    y = jnp.arange(3.0)
    assert to_device(y) is y
    assert to_device(y, jnp.int32).dtype == jnp.int32
    out = jax.jit(lambda v: to_device(v, jnp.float32) * 2)(jnp.arange(3))  # a tracer
    np.testing.assert_array_equal(np.asarray(out), [0.0, 2.0, 4.0])


def test_registration_path_compiles_no_conversion_or_eager_operator_programs():
    """``register`` from a global init (what ``splatreg align`` runs) traces only splatreg's own
    programs: no ``jnp.asarray`` copy (``stage``) or conversion, no eager ``lax`` operator."""
    t, s, T_gt = S.make_pair("asymmetric", 1500, rotation_deg=40.0, seed=5)
    with traced_programs() as names:
        res = splatreg.register(t, s, init="global")
    assert S.pose_error(np.asarray(res.T), T_gt)["rot_deg"] < 1.0
    stray = sorted({n for n in names if n == "stage" or hasattr(lax, n)})
    assert stray == [], f"eager programs on the register path: {stray}"


def test_subset_and_concat_gather_on_the_host_like_jax_indexing(rng):
    from splatreg.core.types import Gaussians, concat_gaussians

    n = 50
    g = Gaussians(jnp.asarray(rng.normal(size=(n, 3)), jnp.float32),
                  jnp.asarray(rng.normal(size=(n, 4)), jnp.float32),
                  jnp.asarray(rng.normal(size=(n, 3)), jnp.float32),
                  jnp.asarray(rng.normal(size=(n,)), jnp.float32),
                  jnp.asarray(rng.normal(size=(n, 4, 3)), jnp.float32), True,
                  {"w": jnp.arange(n, dtype=jnp.float32)})
    idx, mask = np.array([3, 1, 49, 3]), np.arange(n) % 3 == 0
    leaves = lambda x: jax.tree_util.tree_leaves((x.means, x.quats, x.scales, x.opacities,  # noqa: E731
                                                  x.colors, x.extras))
    with traced_programs() as names:
        parts = [g.subset(idx), g.subset(mask), g.subset(slice(5, 9))]
        cat = concat_gaussians([g, parts[0]])
    assert names == []
    for got, sel in zip(parts, (idx, mask, slice(5, 9))):
        for a, b in zip(leaves(got), leaves(g)):
            assert isinstance(a, jax.Array)
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[sel])
    for a, b, c in zip(leaves(cat), leaves(g), leaves(parts[0])):
        np.testing.assert_array_equal(np.asarray(a), np.concatenate([b, c]))
    traced = jax.jit(lambda x, i: x.subset(i).means)(g, jnp.asarray(idx))  # traced rows
    np.testing.assert_array_equal(np.asarray(traced), np.asarray(g.means)[idx])
