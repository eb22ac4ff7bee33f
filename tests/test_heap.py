"""splatreg.heap: the listener trims after long compiles only, installs once, and is off by
environment variable or where the C library has no malloc_trim."""
import sys

import jax
import numpy as np
import pytest

import splatreg.program_store  # noqa: F401  (installs the listener)
from splatreg import heap


def test_a_long_compile_is_followed_by_a_trim_and_a_short_one_is_not(monkeypatch):
    calls = []
    monkeypatch.setattr(heap, "trim", lambda: calls.append(1) or True)
    heap._after_compile(heap.COMPILE_EVENT, heap.MIN_COMPILE_SECS)
    heap._after_compile(heap.COMPILE_EVENT, heap.MIN_COMPILE_SECS / 10)
    heap._after_compile("/jax/some/other/event", 10.0)
    assert calls == [1]


def test_install_registers_one_listener_and_a_real_compile_reaches_it(monkeypatch):
    from jax._src import monitoring

    if heap._malloc_trim() is None:
        pytest.skip("no malloc_trim in this C library")
    assert heap.install() and heap.install()
    mine = [f for f in monitoring.get_event_duration_listeners() if f is heap._after_compile]
    assert len(mine) == 1
    seen = []
    monkeypatch.setattr(heap, "MIN_COMPILE_SECS", 0.0)
    monkeypatch.setattr(heap, "trim", lambda: seen.append(1) or True)
    jax.jit(lambda x: x * 3 + np.float32(0.125))(np.arange(7, dtype=np.float32)).block_until_ready()
    assert seen  # the compile event came through the registered listener


def test_trimming_is_off_by_environment_or_without_malloc_trim(monkeypatch):
    for value in ("0", "off", "False", " no "):
        assert heap.install({heap.ENV: value}) is False
    heap._malloc_trim.cache_clear()
    try:
        with monkeypatch.context() as m:
            m.setattr(heap.ctypes, "CDLL", lambda name: type("NoTrim", (), {})())
            assert heap.install({}) is False and heap.trim() is False
    finally:
        heap._malloc_trim.cache_clear()  # the real C library again
    assert heap.trim() is (heap._malloc_trim() is not None)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc only")
def test_trim_runs_on_glibc():
    assert heap.trim() is True
