"""splatreg's default persistent compilation cache (JAX's on-disk cache of compiled programs).

A registration compiles a handful of XLA programs that take seconds each; JAX can keep the
compiled executables on disk so that a later process loads them instead of compiling again.
``import splatreg`` and the ``splatreg`` command turn that cache on through
:func:`enable_default`; :func:`enable_compile_cache` is the explicit form.

Where the cache lives (:func:`cache_root`, never the working directory):

* a cache folder the user configured for JAX (``jax.config.jax_compilation_cache_dir`` or
  ``JAX_COMPILATION_CACHE_DIR``) is left as it is and used;
* ``SPLATREG_CACHE_DIR=off`` (also ``0``, ``false``, ``no``, ``none``) disables it;
* ``SPLATREG_CACHE_DIR=/path`` moves it (an absolute path, ``~`` expanded);
* otherwise ``$XDG_CACHE_HOME/splatreg`` (when ``XDG_CACHE_HOME`` is an absolute path),
  else ``~/.cache/splatreg``.

Entries go into a per-machine subfolder of that root (:func:`machine_tag`: CPU architecture
and feature flags), so a home folder shared by different machines never serves one machine's
executables to another. Programs that compile in under ``SPLATREG_CACHE_MIN_COMPILE_SECS``
seconds are not written; the default, :data:`DEFAULT_MIN_COMPILE_SECS` (0), writes every
program: even the small kernels a registration compiles for each new size class load faster
than they compile (the README's sequence results have the numbers).

Concurrent processes: JAX writes an entry with a plain file write, not an atomic rename. With
a size bound (``jax_compilation_cache_max_size``, here :data:`DEFAULT_MAX_BYTES`) its cache
takes an inter-process file lock (the ``filelock`` package, ``<folder>/.lockfile``) around
every read and write, so no process reads a half-written entry; when ``filelock`` is missing
the cache runs unbounded and unlocked. A failed read (for instance an entry left truncated by
a killed process) makes JAX warn and recompile; deleting the folder clears it.

The settings go to ``jax.config`` when JAX is already imported; otherwise to the
``JAX_*`` environment variables JAX reads when it is imported (so ``import splatreg`` does not
import JAX), which child processes inherit.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import os
import platform
import sys
import warnings
from pathlib import Path

__all__ = ["ENV_DIR", "ENV_MIN_COMPILE", "DEFAULT_MIN_COMPILE_SECS", "DEFAULT_MAX_BYTES",
           "cache_root", "machine_tag", "user_jax_cache_dir", "enable_compile_cache",
           "enable_default"]

ENV_DIR = "SPLATREG_CACHE_DIR"
ENV_MIN_COMPILE = "SPLATREG_CACHE_MIN_COMPILE_SECS"
#: programs compiling faster than this are not written (0: every program is)
DEFAULT_MIN_COMPILE_SECS = 0.0
#: LRU bound of the folder; any bound also turns on JAX's inter-process lock
DEFAULT_MAX_BYTES = 2 << 30
_OFF = frozenset({"off", "0", "false", "no", "none"})
_JAX_DIR = "jax_compilation_cache_dir"
_JAX_MIN_TIME = "jax_persistent_cache_min_compile_time_secs"
_JAX_MAX_SIZE = "jax_compilation_cache_max_size"

#: the folder this module configured in this process (``None``: none yet)
_configured: str | None = None


def cache_root(environ=None) -> Path | None:
    """The folder splatreg's cache lives under, from ``environ`` (default ``os.environ``):
    ``SPLATREG_CACHE_DIR``, else ``$XDG_CACHE_HOME/splatreg``, else ``~/.cache/splatreg``;
    ``None`` when ``SPLATREG_CACHE_DIR`` is off or no home folder is known.

    Raises ``ValueError`` for a relative ``SPLATREG_CACHE_DIR``.
    """
    env = os.environ if environ is None else environ
    value = env.get(ENV_DIR, "").strip()
    if value.lower() in _OFF:
        return None
    if value:
        path = Path(value).expanduser()
        if not path.is_absolute():
            raise ValueError(f"{ENV_DIR} must be an absolute path or 'off', got {value!r}")
        return path
    xdg = env.get("XDG_CACHE_HOME", "")
    if xdg and Path(xdg).is_absolute():
        return Path(xdg) / "splatreg"
    home = env.get("HOME", "")
    if not (home and Path(home).is_absolute()):
        try:
            home = str(Path.home())
        except (RuntimeError, KeyError):  # no HOME and no password-database entry
            return None
    return Path(home) / ".cache" / "splatreg"


@functools.lru_cache(maxsize=1)
def machine_tag() -> str:
    """``<arch>-<8 hex>``: the CPU architecture and a hash of its feature flags (the XLA CPU
    target an executable is compiled for)."""
    flags = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line for line in f if line.startswith(("flags", "Features"))), flags)
    except OSError:
        pass
    digest = hashlib.sha256(f"{platform.machine()} {flags}".encode()).hexdigest()[:8]
    return f"{platform.machine() or 'unknown'}-{digest}"


def user_jax_cache_dir() -> str | None:
    """The cache folder configured for JAX by someone other than this module, else ``None``:
    ``jax.config.jax_compilation_cache_dir`` once JAX is imported, before that
    ``JAX_COMPILATION_CACHE_DIR``."""
    jax = sys.modules.get("jax")
    if jax is not None:
        value = getattr(jax.config, _JAX_DIR)
    else:
        value = os.environ.get(_JAX_DIR.upper())
    return value if value and value != _configured else None


def _jax_cache_disabled() -> bool:
    """True when the user switched JAX's persistent cache off (``jax_enable_compilation_cache``)."""
    jax = sys.modules.get("jax")
    if jax is not None:
        return not getattr(jax.config, "jax_enable_compilation_cache", True)
    return os.environ.get("JAX_ENABLE_COMPILATION_CACHE", "").strip().lower() in _OFF


def _min_compile_secs(value) -> float | None:
    """The threshold to set: the argument, else ``SPLATREG_CACHE_MIN_COMPILE_SECS``; ``None``
    leaves a ``JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS`` the user set."""
    text = os.environ.get(ENV_MIN_COMPILE, "").strip()
    if value is None and text:
        try:
            value = float(text)
        except ValueError:
            raise ValueError(f"{ENV_MIN_COMPILE} must be a number of seconds, got {text!r}") \
                from None
    if value is None:
        return None if _JAX_MIN_TIME.upper() in os.environ else DEFAULT_MIN_COMPILE_SECS
    if not value >= 0:
        raise ValueError(f"min_compile_time_s must be >= 0, got {value!r}")
    return float(value)


def _max_bytes(value) -> int | None:
    """The size bound to set (``None``: leave JAX's): the argument, else the default when the
    user set none and ``filelock`` (which JAX needs for a bound) is installed."""
    if value is not None:
        return int(value)
    if _JAX_MAX_SIZE.upper() in os.environ or importlib.util.find_spec("filelock") is None:
        return None
    return DEFAULT_MAX_BYTES


def _apply(settings: dict) -> None:
    """Set JAX options: through ``jax.config`` once JAX is imported, else as the environment
    variables JAX reads at import."""
    jax = sys.modules.get("jax")
    for name, value in settings.items():
        if jax is not None:
            jax.config.update(name, value)
        else:
            os.environ[name.upper()] = str(value)


def enable_compile_cache(path=None, *, min_compile_time_s: float | None = None,
                         max_bytes: int | None = None) -> Path | None:
    """Turn on JAX's persistent compilation cache in splatreg's folder and return the folder
    in use (``None``: off).

    ``path`` is the cache root (default :func:`cache_root`); entries go into its
    :func:`machine_tag` subfolder, created here. A folder the user configured for JAX is left
    alone and returned; so is a cache switched off with ``jax_enable_compilation_cache``
    (``None``). ``min_compile_time_s`` (default ``SPLATREG_CACHE_MIN_COMPILE_SECS``, else
    :data:`DEFAULT_MIN_COMPILE_SECS`): faster compiles are not written. ``max_bytes``: the
    folder's LRU bound (default :data:`DEFAULT_MAX_BYTES`). Calling it again is harmless.

    Raises ``ValueError`` for a bad ``SPLATREG_CACHE_DIR`` / threshold and ``OSError`` when
    the folder cannot be created.
    """
    global _configured
    if path is not None and not Path(path).expanduser().is_absolute():
        raise ValueError(f"cache folder must be an absolute path, got {str(path)!r}")
    user = user_jax_cache_dir()
    if user is not None:
        return Path(user)
    if _jax_cache_disabled():
        return None
    root = Path(path).expanduser() if path is not None else cache_root()
    if root is None:
        return None
    folder = root / machine_tag()
    folder.mkdir(parents=True, exist_ok=True)
    settings = {_JAX_DIR: str(folder)}
    min_s, size = _min_compile_secs(min_compile_time_s), _max_bytes(max_bytes)
    if min_s is not None:
        settings[_JAX_MIN_TIME] = min_s
    if size is not None:
        settings[_JAX_MAX_SIZE] = size
    switched = _configured is not None and _configured != str(folder)
    _apply(settings)
    _configured = str(folder)
    if switched and "jax" in sys.modules:
        from jax.experimental.compilation_cache import compilation_cache

        compilation_cache.reset_cache()  # JAX opens its folder once; reopen at the new one
    return folder


def enable_default() -> Path | None:
    """:func:`enable_compile_cache` with the defaults, turning a failure into a warning (the
    cache stays off); what ``import splatreg`` and the ``splatreg`` command call."""
    try:
        return enable_compile_cache()
    except (ValueError, OSError) as e:
        warnings.warn(f"splatreg: persistent compilation cache off: {e}", RuntimeWarning,
                      stacklevel=2)
        return None

