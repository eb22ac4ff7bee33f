"""Traced programs on disk: the main solve programs, exported once and loaded by later processes.

JAX's persistent compilation cache (:mod:`splatreg.compile_cache`) keeps compiled executables,
but it is consulted only after a program has been traced and lowered, and for the solve
programs those two steps cost seconds in every new process. :class:`StoredProgram` wraps such a
function. On a call it

1. splits the arguments like ``equinox.filter_jit``: array leaves are traced inputs, every
   other leaf (and the pytree structure, with the static fields of equinox modules) is static;
2. derives a key (:func:`program_key`) from the function's name, the static part, the inputs'
   shapes and dtypes, :func:`code_fingerprint` (splatreg's source files and the versions of the
   libraries it traces through), the backend and the JAX options that change a trace;
3. loads ``<key>.program`` from :func:`program_folder` when it is there: a
   :mod:`jax.export` serialization of the traced and lowered program plus its output
   structure; otherwise traces and exports the function, writes that file (atomically: a
   temporary file renamed into place, so concurrent processes never see half a file) and uses
   the exported program;
4. runs it with ``jax.jit(exported.call)``: the XLA compile then goes through the compilation
   cache as usual.

The results are those of ``equinox.filter_jit(fn)(*args)`` (the same lowered program). A call
that cannot be keyed (a static value with no stable description, such as a closure or an
object with the default ``repr``), a call under a JAX transformation, ``jax.disable_jit``, a
missing ``flatbuffers`` package (JAX's serializer) or a store switched off runs plain
``equinox.filter_jit``; so does a function whose trace cannot be exported (the failure is
logged). A file that fails to load (truncated, from another format) is replaced.

The folder (:func:`program_folder`) is ``<cache root>/programs``, the cache root of
:func:`splatreg.compile_cache.cache_root`: ``SPLATREG_CACHE_DIR`` moves it or (``off``)
switches the store off with the compilation cache. Files are pickles of the output structure
and the serialized program; the folder belongs to the user like the rest of their cache, and
deleting it is always safe. Its size is bounded (:data:`MAX_BYTES`, least recently used files
dropped first, see :func:`trim`).
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import hashlib
import importlib.metadata
import logging
import os
import pickle
import tempfile
import types
from pathlib import Path
from typing import Any, Callable, NamedTuple

import equinox as eqx
import jax
import numpy as np

from splatreg import compile_cache, heap

__all__ = ["FORMAT", "MAX_BYTES", "StoredProgram", "Unkeyable", "stored_program", "program_folder",
           "program_key", "code_fingerprint", "describe_static", "trim"]

#: version of the file layout; part of every key
FORMAT = 1
#: the folder's size bound: a write that passes it deletes the least recently used files
MAX_BYTES = 256 << 20
_SUFFIX = ".program"
_LIBRARIES = ("jax", "jaxlib", "equinox", "optimistix", "lineax", "jaxopt", "numpy")
_log = logging.getLogger(__name__)
heap.install()  # freed compile heap back to the OS after each long compile (splatreg.heap)


class Unkeyable(TypeError):
    """A static value with no description that is stable across processes."""


def program_folder(environ=None) -> Path | None:
    """``<cache root>/programs`` (see :func:`splatreg.compile_cache.cache_root`), or ``None``
    when the cache is off."""
    root = compile_cache.cache_root(environ)
    return None if root is None else root / "programs"


@functools.lru_cache(maxsize=1)
def code_fingerprint() -> str:
    """sha256 over splatreg's ``.py`` files (paths and contents) and the installed versions of
    the libraries its programs trace through: any change to either makes new keys."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes() + b"\0")
    for dist in _LIBRARIES:
        try:
            version = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            version = "-"
        h.update(f"{dist}={version}\0".encode())
    return h.hexdigest()


def _qualname(obj) -> str:
    return f"{obj.__module__}.{obj.__qualname__}"


def _describe_function(fn) -> str:
    """A module-level splatreg function by name (its code is in :func:`code_fingerprint`)."""
    if not (fn.__module__ or "").startswith("splatreg") or "<locals>" in fn.__qualname__ \
            or fn.__closure__:
        raise Unkeyable(f"function {fn.__qualname__!r} is not a module-level splatreg function")
    return f"fn:{_qualname(fn)}"


def describe_static(value) -> str:
    """A description of a static value that is the same in every process and differs between
    values a trace can tell apart. Raises :class:`Unkeyable` for anything else."""
    if value is None or isinstance(value, (bool, int, float, complex, str, bytes)):
        return f"{type(value).__name__}:{value!r}"
    if isinstance(value, enum.Enum):
        return f"enum:{_qualname(type(value))}.{value.name}"
    if isinstance(value, type):
        return f"type:{_qualname(value)}"
    if isinstance(value, np.dtype):
        return f"dtype:{value.str}"
    if isinstance(value, np.ndarray):
        digest = hashlib.sha256(np.ascontiguousarray(value).tobytes()).hexdigest()
        return f"ndarray:{value.dtype.str}{value.shape}:{digest}"
    if isinstance(value, tuple) and hasattr(value, "_fields"):  # namedtuple
        return f"{_qualname(type(value))}({_join(value)})"
    if isinstance(value, (tuple, list)):
        return f"{type(value).__name__}({_join(value)})"
    if isinstance(value, (set, frozenset)):
        return f"{type(value).__name__}({','.join(sorted(map(describe_static, value)))})"
    if isinstance(value, dict):
        items = sorted(f"{describe_static(k)}={describe_static(v)}" for k, v in value.items())
        return f"dict({','.join(items)})"
    if isinstance(value, types.FunctionType):
        return _describe_function(value)
    if dataclasses.is_dataclass(value):  # equinox modules included
        fields = [f"{f.name}={describe_static(getattr(value, f.name))}"
                  for f in dataclasses.fields(value)]
        return f"{_qualname(type(value))}({','.join(fields)})"
    if type(value).__module__.startswith("equinox") and not getattr(value, "__dict__", None):
        return f"sentinel:{_qualname(type(value))}"  # equinox's stateless markers
    raise Unkeyable(f"no stable description for a static {type(value).__qualname__}")


def _join(values) -> str:
    return ",".join(describe_static(v) for v in values)


def _describe_tree(treedef) -> str:
    """The pytree structure with its nodes' static data (equinox static fields)."""
    data = treedef.node_data()
    if data is None:
        return "*"
    kind, aux = data
    children = ",".join(_describe_tree(c) for c in treedef.children())
    return f"{_qualname(kind)}[{describe_static(aux)}]({children})"


def program_key(name: str, treedef, leaves) -> str:
    """The store key of a call: sha256 of the name, :data:`FORMAT`, :func:`code_fingerprint`,
    backend, x64 / matmul-precision options, the argument structure, the static leaves'
    descriptions and the array leaves' shapes, dtypes and weak types."""
    parts = [name, str(FORMAT), code_fingerprint(), jax.default_backend(),
             str(jax.config.jax_enable_x64), str(jax.config.jax_default_matmul_precision),
             _describe_tree(treedef)]
    for leaf in leaves:
        if eqx.is_array(leaf):
            weak = getattr(leaf, "weak_type", False)
            parts.append(f"array:{np.dtype(leaf.dtype).str}{tuple(leaf.shape)}:{weak}")
        else:
            parts.append(describe_static(leaf))
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()


class _Loaded(NamedTuple):
    """An exported program ready to run, with its output structure."""
    run: Callable
    out_tree: Any


class StoredProgram:
    """``equinox.filter_jit(fn)`` whose traced programs persist on disk (module docstring).

    ``name`` keys the programs (default: the function's qualified name). In-process, each
    key's loaded program is kept on this object, as ``jax.jit`` keeps its traces.
    """

    def __init__(self, fn: Callable, name: str | None = None):
        functools.update_wrapper(self, fn)
        self._fn = fn
        self._name = name or _qualname(fn)
        self._jit = eqx.filter_jit(fn)
        self._programs: dict[str, _Loaded | None] = {}

    def __call__(self, *args, **kwargs):
        folder = program_folder()
        leaves, treedef = jax.tree_util.tree_flatten((args, kwargs))
        if folder is None or not _storable(leaves):
            return self._jit(*args, **kwargs)
        try:
            key = program_key(self._name, treedef, leaves)
        except (Unkeyable, AttributeError) as e:  # AttributeError: a JAX without node_data
            _log.debug("%s: not stored (%s)", self._name, e)
            return self._jit(*args, **kwargs)
        if key not in self._programs:
            self._programs[key] = self._load(folder, key) or self._export(folder, key, treedef,
                                                                          leaves)
        loaded = self._programs[key]
        if loaded is None:
            return self._jit(*args, **kwargs)
        arrays = [leaf for leaf in leaves if eqx.is_array(leaf)]
        return jax.tree_util.tree_unflatten(loaded.out_tree, loaded.run(*arrays))

    def _cache_size(self) -> int:
        """Programs this object holds: stored keys plus the fallback ``filter_jit``'s traces."""
        return len(self._programs) + self._jit._cached._cache_size()

    def _load(self, folder: Path, key: str) -> _Loaded | None:
        path = folder / (key + _SUFFIX)
        try:
            with open(path, "rb") as f:
                fmt, stored_key, out_tree, blob = pickle.load(f)
            if fmt != FORMAT or stored_key != key:
                raise ValueError("format or key mismatch")
            exported = jax.export.deserialize(bytearray(blob))
        except FileNotFoundError:
            return None
        except Exception as e:  # noqa: BLE001 - any unreadable file is rebuilt
            _log.warning("%s: unreadable stored program %s (%s); rebuilding it", self._name,
                         path.name, e)
            return None
        try:
            os.utime(path)  # recently used: the size bound keeps it
        except OSError:
            pass
        return _Loaded(_runner(exported, self._fn.__name__), out_tree)

    def _export(self, folder: Path, key: str, treedef, leaves) -> _Loaded | None:
        is_array = [eqx.is_array(leaf) for leaf in leaves]
        static = [None if dyn else leaf for dyn, leaf in zip(is_array, leaves)]  # no arrays kept
        box = {}

        def flat(*arrays):
            it = iter(arrays)
            full = [next(it) if dyn else leaf for dyn, leaf in zip(is_array, static)]
            args, kwargs = jax.tree_util.tree_unflatten(treedef, full)
            out, box["tree"] = jax.tree_util.tree_flatten(self._fn(*args, **kwargs))
            return out

        flat.__name__ = flat.__qualname__ = self._fn.__name__
        arrays = [leaf for leaf, dyn in zip(leaves, is_array) if dyn]
        try:
            exported = jax.export.export(jax.jit(flat))(*arrays)
            blob = exported.serialize()
        except Exception as e:  # noqa: BLE001 - not exportable: run it the plain way
            _log.info("%s: program not stored (%s: %s)", self._name, type(e).__name__, e)
            return None
        _write(folder / (key + _SUFFIX), pickle.dumps((FORMAT, key, box["tree"], bytes(blob))))
        trim(folder)
        return _Loaded(_runner(exported, self._fn.__name__), box["tree"])


def _runner(exported, name: str) -> Callable:
    def run(*arrays):
        return exported.call(*arrays)

    run.__name__ = run.__qualname__ = name
    return jax.jit(run)


def _storable(leaves) -> bool:
    """Not under a transformation (tracers) nor ``jax.disable_jit``, and JAX can serialize."""
    if jax.config.jax_disable_jit or any(isinstance(x, jax.core.Tracer) for x in leaves):
        return False
    return _has_serializer()


@functools.lru_cache(maxsize=1)
def _has_serializer() -> bool:
    import importlib.util

    return importlib.util.find_spec("flatbuffers") is not None


def _write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (a temporary file in the folder, then a rename);
    a failure only logs (the program still runs)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        # not "*.program": trim() and loads never see a file still being written
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=".part")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
            os.replace(tmp, path)
        except BaseException:
            os.unlink(tmp)
            raise
    except OSError as e:
        _log.warning("could not store program %s (%s)", path.name, e)


def trim(folder: Path, max_bytes: int = MAX_BYTES) -> None:
    """Delete the least recently used program files (oldest modification time: a load
    touches its file) until the folder holds at most ``max_bytes``. A file another process
    deletes first, or one it is reading, is no error: a missing file is rebuilt on its next
    use."""
    files = []
    for path in folder.glob("*" + _SUFFIX):
        try:
            st = path.stat()
        except OSError:
            continue
        files.append((st.st_mtime, st.st_size, path))
    total = sum(size for _, size, _ in files)
    for _, size, path in sorted(files, key=lambda f: f[0]):
        if total <= max_bytes:
            break
        try:
            path.unlink()
        except OSError:
            pass
        total -= size


def stored_program(fn: Callable | None = None, *, name: str | None = None):
    """Decorator form of :class:`StoredProgram` (``@stored_program`` or
    ``@stored_program(name=...)``)."""
    if fn is None:
        return functools.partial(StoredProgram, name=name)
    return StoredProgram(fn, name)
