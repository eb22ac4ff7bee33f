"""Hand the heap an XLA compile leaves behind back to the operating system (glibc only).

Compiling one of the solve programs allocates a few hundred megabytes on the C heap and frees
them when it is done, but glibc keeps freed pages mapped for reuse: a process that compiled
its programs holds several hundred megabytes more than one that loaded them from the cache,
and at capture scale that memory sits under the peak of the large arrays that come next. :func:`install` registers a ``jax.monitoring`` listener that calls glibc's
``malloc_trim(0)`` after every XLA compile that took at least :data:`MIN_COMPILE_SECS` seconds
(a trim takes milliseconds; the compiles it follows take seconds). It changes no result, only
the resident memory.

It is a no-op where the C library has no ``malloc_trim`` (macOS, Windows, musl) and when the
environment variable ``SPLATREG_TRIM_HEAP`` is ``0`` / ``off`` / ``false`` / ``no``.
:mod:`splatreg.program_store` installs it when it is imported (the solve programs compile
through it), so ``import splatreg`` alone still does not import JAX.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os

__all__ = ["ENV", "MIN_COMPILE_SECS", "COMPILE_EVENT", "install", "trim"]

ENV = "SPLATREG_TRIM_HEAP"
#: compiles at least this long are followed by a trim
MIN_COMPILE_SECS = 0.5
#: the ``jax.monitoring`` duration event of one XLA compile
COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"
_OFF = frozenset({"0", "off", "false", "no"})
_installed = False  # whether this process registered the listener (install runs once)


@functools.lru_cache(maxsize=1)
def _malloc_trim():
    """glibc's ``malloc_trim``, or ``None`` where the C library has none."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
    except OSError:
        return None
    fn = getattr(libc, "malloc_trim", None)
    if fn is not None:
        fn.argtypes, fn.restype = [ctypes.c_size_t], ctypes.c_int
    return fn


def trim() -> bool:
    """Return the free pages at the top and inside the C heap to the OS now; ``False`` where
    that is not available."""
    fn = _malloc_trim()
    if fn is None:
        return False
    fn(0)
    return True


def _after_compile(event: str, duration: float, **_) -> None:
    if event == COMPILE_EVENT and duration >= MIN_COMPILE_SECS:
        trim()


def install(environ=None) -> bool:
    """Register the listener (once per process); returns whether trimming is active."""
    global _installed
    env = os.environ if environ is None else environ
    if env.get(ENV, "").strip().lower() in _OFF or _malloc_trim() is None:
        return False
    if not _installed:
        import jax.monitoring

        jax.monitoring.register_event_duration_secs_listener(_after_compile)
        _installed = True
    return True
