"""The torch-compatible surface: torch tensors in, torch tensors out, JAX in between.

Every documented function is decorated with :func:`torch_compat` where it is defined
(``splatreg.io.load_ply``, ``splatreg.pipelines.register.register``, ``splatreg.pipelines.bundle.bundle_register``, ...),
so its module path and the flat ``splatreg`` name are the same torch-compatible function;
``splatreg/__init__.py`` wraps the remaining flat functions when a name is first resolved, and
the documented classes (``Tracker``, ``SpatialIndex``, ``ObjectPoseEstimator``) wrap their
methods with :func:`torch_compat_methods`. :mod:`splatreg.functional` stays pure JAX. So a
PyTorch user's script runs unchanged::

    g = splatreg.load_ply("scene.ply", dtype=torch.float32)    # torch-backed Gaussians
    g2 = splatreg.apply_transform(g, T)                        # T a (4, 4) torch tensor
    splatreg.save_ply(g2, "out.ply")

Rules of the wrapper:

* **Detection without importing torch.** If ``torch`` is not in ``sys.modules`` the caller cannot
  hold a tensor, so the wrapped function is called directly (the fast path). Otherwise the
  arguments are scanned: lists, tuples, dicts, dataclasses (``Gaussians``, ``Frame``, residual
  configs, ...) are searched for ``torch.Tensor`` leaves. A ``torch.dtype`` or ``torch.device``
  given as an argument (``load_ply(path, dtype=torch.float32)``) also makes the call a torch call;
  a device *string* in ``device=`` is read as a torch device when the call is a torch call.
* **Inputs.** Tensors become JAX arrays through DLPack, zero-copy where the buffer allows it
  (CPU, contiguous, aligned). ``requires_grad`` tensors are detached (gradients do not flow
  through this boundary), non-contiguous ones made contiguous first, and tensors on a device
  JAX cannot read (CUDA with a CPU-only JAX) are copied through host memory. Without
  ``jax_enable_x64`` a float64 / int64 tensor is narrowed to 32 bits before the hand-over (JAX
  would do so anyway) and float outputs are cast back to float64. A ``torch.dtype`` argument is
  handed on as the matching NumPy dtype, a torch device as ``None`` (JAX's default device).
* **Outputs** of a torch call: every JAX / NumPy array in the result, recursing into
  ``Gaussians`` / ``Frame`` / ``RegisterResult`` and the result classes that set
  ``__torch_compat_output__ = True`` (``ObjectPose``, ``BundleResult``; ``info`` values
  included), tuples, lists and dicts, becomes a torch tensor (``torch.from_dlpack``, zero-copy on CPU) on the device of the
  first torch input (or the ``device=`` argument); floating arrays take the float dtype of the
  first floating torch input (or the ``dtype=`` argument), integer and bool arrays keep theirs.
  Python scalars, strings and other objects (a ``SpatialIndex``, say) are returned as they are.
* ``Gaussians.extras`` columns keep their own dtype both ways (they carry a PLY file's raw
  values for byte-exact round trips): torch tensors there become host NumPy arrays of the same
  dtype, and arrays there come back as tensors of the same dtype, on the output device.
* Zero-copy means aliasing: a tensor modified in place after the hand-over changes the JAX
  array that views it (a ``Tracker`` holding its target, say). Clone first if you mutate.
* Calls without torch return exactly what the wrapped function returns.

Classes whose documented methods take arrays opt in with :func:`torch_compat_methods`; module
owners may also decorate functions directly (``from splatreg.core.torch_compat import torch_compat``).
:func:`to_jax`, :func:`to_torch` and :func:`uses_torch` are the conversions on their own.
"""

from __future__ import annotations

import dataclasses
import functools
import sys
from typing import Any, Callable, Iterable

import numpy as np

from splatreg.core.types import Frame, Gaussians, RegisterResult

__all__ = ["torch_compat", "torch_compat_methods", "to_jax", "to_torch", "uses_torch"]

_ATOMS = (type(None), bool, int, float, complex, str, bytes)
_MAX_DEPTH = 32
_JIT_ATTRS = ("lower", "trace", "eval_shape", "clear_cache")


def _torch_module():
    """``torch`` if the process already imported it, else ``None`` (never imports it)."""
    return sys.modules.get("torch")


def _require_torch():
    torch = _torch_module()
    if torch is not None:
        return torch
    try:
        import torch  # noqa: PLC0415 - the caller asked for torch outputs explicitly
    except ImportError as e:  # pragma: no cover - torch is installed in the test env
        raise ImportError(
            'to_torch needs PyTorch: pip install "splatreg[torch]"'
        ) from e
    return torch


def _x64() -> bool:
    import jax

    return bool(jax.config.jax_enable_x64)


class _Spec:
    """What a torch call looked like: output device and float dtype, first seen wins."""

    __slots__ = ("torch", "found", "device", "float_dtype")

    def __init__(self, torch):
        self.torch = torch
        self.found = False
        self.device = None
        self.float_dtype = None

    def note_tensor(self, t, dtype: bool = True) -> None:
        self.found = True
        if self.device is None:
            self.device = t.device
        if dtype and self.float_dtype is None and t.is_floating_point():
            self.float_dtype = t.dtype


# --------------------------------------------------------------------------- tree walking


def _walk(x, leaf: Callable[[Any, bool], Any], containers: Callable | None, depth: int = 0,
          keep: bool = False):
    """Map ``leaf(obj, keep)`` over ``x``; containers are rebuilt only where a leaf changed.

    ``leaf`` returns the replacement or the object itself. ``containers`` is a predicate on a
    dataclass instance saying whether to enter it (``None``: every one). ``keep`` is true below
    ``Gaussians.extras``: those per-Gaussian columns keep their own dtype (they carry the PLY
    file's raw values for byte-exact round trips) and stay host-side NumPy on the JAX side.
    """
    if isinstance(x, _ATOMS) or depth > _MAX_DEPTH:
        return x
    y = leaf(x, keep)
    if y is not x:
        return y
    d = depth + 1
    if isinstance(x, (list, tuple)):
        new = [_walk(v, leaf, containers, d, keep) for v in x]
        if all(a is b for a, b in zip(new, x)):
            return x
        if isinstance(x, list):
            return new
        return type(x)(*new) if hasattr(x, "_fields") else type(x)(new)
    if isinstance(x, dict):
        new = {k: _walk(v, leaf, containers, d, keep) for k, v in x.items()}
        if all(new[k] is v for k, v in x.items()):
            return x
        return new if type(x) is dict else type(x)(new)
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        if containers is not None and not containers(x):
            return x
        changed = {}
        for f in dataclasses.fields(x):
            if not f.init:
                continue
            v = getattr(x, f.name)
            k = keep or (f.name == "extras" and isinstance(x, Gaussians))
            w = _walk(v, leaf, containers, d, k)
            if w is not v:
                changed[f.name] = w
        return dataclasses.replace(x, **changed) if changed else x
    return x


def _tensor_to_jax(t, torch, keep: bool = False):
    """One tensor to a JAX array: DLPack (zero-copy where possible), else a host copy.

    With ``keep`` the tensor becomes a host NumPy array of the same dtype (no x64 narrowing).
    """
    import jax
    import jax.numpy as jnp

    t = t.detach()
    if t.is_conj():
        t = t.resolve_conj()
    if t.is_neg():
        t = t.resolve_neg()
    if keep:
        return t.cpu().numpy()
    if not _x64():
        narrow = {torch.float64: torch.float32, torch.int64: torch.int32,
                  torch.complex128: torch.complex64}
        if t.dtype in narrow:
            t = t.to(narrow[t.dtype])
    if not t.is_contiguous():
        t = t.contiguous()
    try:
        return jax.dlpack.from_dlpack(t)
    except Exception:  # device JAX cannot read, or a dtype DLPack does not carry
        return jnp.asarray(t.cpu().numpy())


def _is_array(x) -> bool:
    import jax

    if isinstance(x, np.ndarray):
        return x.dtype.kind in "biufc"
    return isinstance(x, jax.Array) and not isinstance(x, jax.core.Tracer)


def _array_to_torch(a, torch, device, float_dtype):
    """One JAX / NumPy array to a tensor on ``device`` (floats cast to ``float_dtype``)."""
    if isinstance(a, np.ndarray):
        if not a.dtype.isnative:
            a = a.astype(a.dtype.newbyteorder("="))
        try:
            t = torch.from_numpy(a if a.flags.writeable else a.copy())
        except (TypeError, ValueError):
            t = torch.tensor(np.ascontiguousarray(a))
    else:
        try:
            t = torch.from_dlpack(a)
        except Exception:  # dtype or device DLPack cannot carry here
            t = torch.from_numpy(np.array(a))
    if float_dtype is not None and t.is_floating_point() and t.dtype != float_dtype:
        t = t.to(float_dtype)
    if device is not None and t.device != device:
        t = t.to(device)
    return t


_OUTPUT_CONTAINERS = (Gaussians, Frame, RegisterResult)


def _is_output_container(x) -> bool:
    """Dataclasses whose arrays a torch call gets back as tensors: the core types and result
    classes that opt in with a class attribute ``__torch_compat_output__ = True``
    (:class:`~splatreg.pipelines.object_pose.ObjectPose`, :class:`~splatreg.pipelines.bundle.BundleResult`)."""
    return isinstance(x, _OUTPUT_CONTAINERS) or bool(
        getattr(type(x), "__torch_compat_output__", False))


# --------------------------------------------------------------------------- public helpers


def uses_torch(tree) -> bool:
    """Whether ``tree`` holds a torch tensor, dtype or device (never imports torch)."""
    torch = _torch_module()
    if torch is None:
        return False
    hit = []
    kinds = (torch.Tensor, torch.dtype, torch.device)

    def leaf(x, keep):
        if isinstance(x, kinds):
            hit.append(True)
        return x

    _walk(tree, leaf, None)
    return bool(hit)


def _to_jax(tree, spec: _Spec | None):
    torch = _torch_module()
    if torch is None:
        return tree

    def leaf(x, keep):
        if isinstance(x, torch.Tensor):
            if spec is not None:
                spec.note_tensor(x, dtype=not keep)
            return _tensor_to_jax(x, torch, keep)
        return x

    return _walk(tree, leaf, None)


def to_jax(tree):
    """Replace every ``torch.Tensor`` in ``tree`` by a JAX array (zero-copy through DLPack
    where possible; see the module docstring). Tensors in ``Gaussians.extras`` become host NumPy
    arrays of the same dtype. Other leaves and untouched containers are returned as they are;
    without torch in the process ``tree`` itself is returned."""
    return _to_jax(tree, None)


def to_torch(tree, like=None, *, device=None, dtype=None):
    """Replace every JAX / NumPy array in ``tree`` by a torch tensor (zero-copy on CPU).

    Recurses into ``Gaussians`` / ``Frame`` / ``RegisterResult``, tuples, lists and dicts.
    ``like`` (a tensor, or a tree holding tensors) sets the device and, for floating arrays,
    the dtype; explicit ``device`` / ``dtype`` win over ``like``. Integer and bool arrays keep
    their dtype, and so does everything in ``Gaussians.extras``; scalars and other objects pass
    through. Imports torch (ImportError naming the ``splatreg[torch]`` extra when missing).
    """
    torch = _require_torch()
    if dtype is not None and not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
        raise ValueError(f"to_torch: dtype must be a floating torch dtype, got {dtype!r}")
    spec = _Spec(torch)
    if like is not None:
        _note_tensors(like, spec)
    dev = torch.device(device) if isinstance(device, str) else device
    dev = spec.device if dev is None else dev
    fdt = spec.float_dtype if dtype is None else dtype
    return _to_torch(tree, torch, dev, fdt)


def _note_tensors(tree, spec: _Spec) -> None:
    def leaf(x, keep):
        if isinstance(x, spec.torch.Tensor):
            spec.note_tensor(x)
        return x

    _walk(tree, leaf, None)


def _to_torch(tree, torch, device, float_dtype):
    def leaf(x, keep):
        if _is_array(x):
            return _array_to_torch(x, torch, device, None if keep else float_dtype)
        return x

    return _walk(tree, leaf, _is_output_container)


# --------------------------------------------------------------------------- the wrapper


def _convert_call(torch, args: tuple, kwargs: dict, spec: _Spec):
    """Arguments of a call, torch replaced by JAX; fills ``spec``. Top-level torch dtypes
    become NumPy dtypes, torch devices (and ``device=`` strings in a torch call) ``None``."""
    x64 = _x64()
    explicit = {}

    def top(v):
        if isinstance(v, torch.dtype):
            spec.found = True
            explicit.setdefault("dtype", v)
            return _numpy_dtype(v, torch, x64)
        if isinstance(v, torch.device):
            spec.found = True
            explicit.setdefault("device", v)
            return None
        return v

    args = tuple(top(a) for a in args)
    kwargs = {k: top(v) for k, v in kwargs.items()}
    args = _to_jax(args, spec)
    kwargs = _to_jax(kwargs, spec)
    dev = kwargs.get("device")
    if spec.found and isinstance(dev, str):
        explicit.setdefault("device", torch.device(dev))
        kwargs["device"] = None
    if "device" in explicit:
        spec.device = explicit["device"]
    dt = explicit.get("dtype")
    if dt is not None and dt.is_floating_point:
        spec.float_dtype = dt
    return args, kwargs


def _numpy_dtype(dt, torch, x64: bool):
    name = str(dt).removeprefix("torch.")
    if not x64:
        name = {"float64": "float32", "int64": "int32", "complex128": "complex64"}.get(name, name)
    if name == "bfloat16":
        import jax.numpy as jnp

        return jnp.bfloat16
    return np.dtype(name)


def _call(fn, torch, args, kwargs, skip_first: bool):
    spec = _Spec(torch)
    head, rest = (args[:1], args[1:]) if skip_first else ((), args)
    rest, kwargs = _convert_call(torch, rest, kwargs, spec)
    out = fn(*head, *rest, **kwargs)
    if not spec.found:
        return out
    return _to_torch(out, torch, spec.device, spec.float_dtype)


def _make_wrapper(fn, skip_first: bool):
    if getattr(fn, "__splatreg_torch_compat__", False):
        return fn

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        torch = sys.modules.get("torch")
        if torch is None:
            return fn(*args, **kwargs)
        return _call(fn, torch, args, kwargs, skip_first)

    wrapper.__splatreg_torch_compat__ = True
    for name in _JIT_ATTRS:  # keep a jitted function's .lower / .trace reachable
        if not hasattr(wrapper, name) and hasattr(fn, name):
            setattr(wrapper, name, getattr(fn, name))
    return wrapper


def torch_compat(fn: Callable) -> Callable:
    """Make ``fn`` accept torch tensors and return torch tensors for torch callers.

    See the module docstring for the rules. Idempotent (a wrapped function is returned as is);
    ``functools.wraps`` keeps the name, docstring and signature (``inspect.signature`` follows
    ``__wrapped__``). Negligible overhead when torch is not imported: the call goes straight
    through.
    """
    return _make_wrapper(fn, skip_first=False)


def torch_compat_methods(cls=None, names: Iterable[str] = ()):
    """Wrap the methods ``names`` of ``cls`` in place (``self`` / ``cls`` is never converted).

    ``torch_compat_methods(Tracker, ["__init__", "track"])`` returns ``Tracker``; called
    without ``cls`` (``@torch_compat_methods(names=["knn", "radius"])``) it is a class
    decorator. Plain methods, ``staticmethod`` and ``classmethod`` are supported; wrapping
    ``__init__`` lets the constructor take torch inputs (it stores JAX arrays). Each call's
    outputs are torch when *that call's* inputs were.
    """
    names = [names] if isinstance(names, str) else list(names)
    if cls is None:
        return lambda c: torch_compat_methods(c, names)
    for name in names:
        raw = _find_raw(cls, name)
        if isinstance(raw, staticmethod):
            new = staticmethod(_make_wrapper(raw.__func__, skip_first=False))
        elif isinstance(raw, classmethod):
            new = classmethod(_make_wrapper(raw.__func__, skip_first=True))
        elif callable(raw):
            new = _make_wrapper(raw, skip_first=True)
        else:
            raise TypeError(
                f"torch_compat_methods: {cls.__name__}.{name} is a {type(raw).__name__}, "
                "not a method (properties take no arguments to convert)"
            )
        setattr(cls, name, new)
    return cls


def _find_raw(cls, name: str):
    for klass in cls.__mro__:
        if name in vars(klass):
            return vars(klass)[name]
    raise AttributeError(f"torch_compat_methods: {cls.__name__} has no attribute {name!r}")
