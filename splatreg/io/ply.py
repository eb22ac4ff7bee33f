"""PLY + gsplat I/O: :func:`load_ply`, :func:`save_ply`, :func:`from_gsplat`, :func:`to_gsplat`.

A 3DGS PLY has one ``vertex`` element with the INRIA/gsplat properties ``x y z``, ``f_dc_0..2``,
``f_rest_*`` (channel-major: all R coefficients, then G, then B), ``opacity`` (logit),
``scale_0..2`` (log-scales) and ``rot_0..3`` (wxyz, usually not unit norm), plus optional extras
(``nx ny nz``, exporter fields). Binary little / big endian and ASCII files are read; writes are
always binary little endian.

Exact round trip. The loader converts two groups: quaternions are normalised, and a DC-only
file's ``f_dc`` becomes RGB ``0.5 + SH_C0 * f_dc``. Neither is bit-invertible, so the stored
columns are kept in ``Gaussians.extras`` under reserved keys (``"_raw_rot"``, ``"_raw_f_dc"``;
also ``"_raw_<group>"`` for any group whose cast to ``dtype`` is lossy, e.g. a float64 file loaded
as float32). :func:`save_ply` writes, row by row, the stored value wherever loading it again
reproduces the current field exactly, and the current field otherwise; so an untouched
load -> save reproduces the vertex data byte for byte, while rows changed by a transform, a
subset or a concatenation are written from their new values. The original property order and
dtypes are recorded in a zero-width ``(N, 0)`` extras entry whose key is ``"_ply_layout:"``
followed by ``name:dtype`` pairs, and reused whenever the same set of properties is written.
Extras keys starting with ``"_"`` are reserved and never written as properties; other extras are
written as vertex properties (``(N, k)`` arrays as ``key_0 .. key_{k-1}``). Other PLY elements
(faces, ...) and header comments are not kept.

The format itself (property names, the loader's row conversions, the writer's property groups
and the atomic write) lives in :mod:`splatreg.io.ply_format`.

Writes are atomic: the file is written to a temporary name in the destination folder and
renamed over ``path`` only when complete, so an interrupted save never leaves a partial file
(durability against power loss is left to the filesystem; there is no ``fsync``).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from splatreg.core.types import Gaussians, validate_gaussians
from splatreg.io.ply_format import (
    _DC, _F_REST, _OPACITY, _REQUIRED, _ROT, _SCALE, _XYZ, LAYOUT_PREFIX, RAW_PREFIX, _Columns,
    _aligned_empty, _atomic_write, _core_groups, _extra_groups, _fill_cast, _fill_rgb, _fill_rot,
    _layout, _write_vertex,
)
from splatreg.geometry.sh import sh_degree_of
from splatreg.core.torch_compat import torch_compat

__all__ = ["load_ply", "save_ply", "from_gsplat", "to_gsplat", "RAW_PREFIX", "LAYOUT_PREFIX"]

# --------------------------------------------------------------------------- reading


def _check_read_path(path) -> Path:
    p = Path(os.fspath(path))
    if not p.exists():
        raise FileNotFoundError(f"load_ply: no such file: {str(p)!r}")
    if p.is_dir():
        raise ValueError(f"load_ply: {str(p)!r} is a directory, not a PLY file")
    return p


def _read_vertex(path: Path) -> np.ndarray:
    """Structured array of the ``vertex`` element (memory-mapped for binary files)."""
    import plyfile

    try:
        ply = plyfile.PlyData.read(str(path))
    except OSError:
        raise
    except plyfile.PlyHeaderParseError as e:
        raise ValueError(f"load_ply: {str(path)!r}: not a PLY file or bad header ({e})") from None
    except plyfile.PlyElementParseError as e:
        what = "truncated file" if "end-of-file" in str(e) else "malformed data"
        raise ValueError(f"load_ply: {str(path)!r}: {what} ({e})") from None
    except Exception as e:  # plyfile surfaces some malformed inputs as numpy / decode errors
        raise ValueError(
            f"load_ply: {str(path)!r}: not a readable PLY file ({type(e).__name__}: {e})"
        ) from None
    elements = [el.name for el in ply.elements]
    if "vertex" not in elements:
        raise ValueError(f"load_ply: {str(path)!r}: no 'vertex' element (found {elements})")
    el = ply["vertex"]
    lists = [p.name for p in el.properties if isinstance(p, plyfile.PlyListProperty)]
    if lists:
        raise ValueError(f"load_ply: {str(path)!r}: list-valued vertex properties {lists}")
    return el.data


def _parse_properties(names, path: Path) -> tuple[list[str], int, list[str]]:
    """``(f_rest names, K, extra names)``; ValueError naming what a 3DGS file lacks."""
    missing = [n for n in _REQUIRED if n not in names]
    if missing:
        raise ValueError(
            f"load_ply: {str(path)!r}: not a 3DGS splat, missing vertex properties {missing} "
            f"(a 3DGS PLY has x y z f_dc_0..2 [f_rest_*] opacity scale_0..2 rot_0..3)"
        )
    rest_idx = sorted(int(m.group(1)) for n in names if (m := _F_REST.match(n)))
    if rest_idx != list(range(len(rest_idx))):
        gaps = sorted(set(range(max(rest_idx) + 1)) - set(rest_idx))[:5]
        raise ValueError(f"load_ply: {str(path)!r}: f_rest_* properties have gaps (missing {gaps})")
    if len(rest_idx) % 3:
        raise ValueError(
            f"load_ply: {str(path)!r}: {len(rest_idx)} f_rest_* properties, not a multiple of 3"
        )
    k = 1 + len(rest_idx) // 3
    try:
        sh_degree_of(k)
    except ValueError as e:
        raise ValueError(f"load_ply: {str(path)!r}: f_rest_*: {e}") from None
    rest = [f"f_rest_{i}" for i in range(len(rest_idx))]
    core = set(_REQUIRED) | set(rest)
    return rest, k, [n for n in names if n not in core]


def _lossy(src, dst) -> bool:
    return not np.can_cast(src, dst, casting="safe")


def _load_arrays(cols: _Columns, rest: list[str], k: int, extra: list[str], dt):
    """Field arrays in ``dt``, the raw columns the round trip needs, and the extra properties.

    One pass over the file in row chunks, so each mapped page is read once while it is cached.
    """
    n = len(cols.data)
    f = {"means": _aligned_empty((n, 3), dt), "quats": _aligned_empty((n, 4), dt),
         "scales": _aligned_empty((n, 3), dt), "opacities": _aligned_empty((n,), dt),
         "colors": _aligned_empty((n, 3) if k == 1 else (n, k, 3), dt)}
    extras, jobs = {}, []

    def group(key, names, dst, fill, always=False):
        src = cols.get(names)
        if always or _lossy(src.dtype, dt):
            extras[RAW_PREFIX + key] = np.empty(src.shape, src.dtype.newbyteorder("="))
            jobs.append((_fill_cast, extras[RAW_PREFIX + key], src))
        jobs.append((fill, dst, src))

    group("xyz", _XYZ, f["means"], _fill_cast)
    group("rot", _ROT, f["quats"], _fill_rot, always=True)
    group("scale", _SCALE, f["scales"], _fill_cast)
    group("opacity", _OPACITY, f["opacities"].reshape(n, 1), _fill_cast)
    if k == 1:
        group("f_dc", _DC, f["colors"], _fill_rgb, always=True)
    else:
        group("f_dc", _DC, f["colors"][:, 0, :], _fill_cast)
        group("f_rest", rest, f["colors"][:, 1:, :], _fill_rest(k))
    for name in extra:
        src = cols.data[name]
        extras[name] = np.empty(n, src.dtype.newbyteorder("="))
        jobs.append((_fill_cast, extras[name], src))
    chunk = max(1, (1 << 22) // max(1, cols.data.dtype.itemsize))  # ~4 MiB of file per chunk
    for start in range(0, n, chunk):
        rows = slice(start, start + chunk)
        for fill, dst, src in jobs:
            fill(dst[rows], src[rows])
    return f, extras


def _fill_rest(k: int) -> Callable:
    """Channel-major ``f_rest`` columns ``(m, 3(K-1))`` into ``colors[:, 1:, :]`` (m, K-1, 3)."""
    def fill(dst: np.ndarray, src: np.ndarray) -> None:
        dst[...] = src.reshape(-1, 3, k - 1).transpose(0, 2, 1)
    return fill


def _resolve_dtype(dtype) -> np.dtype:
    if dtype is None:
        return np.dtype(np.float32)
    text = str(dtype)
    try:
        dt = np.dtype(text[len("torch."):]) if text.startswith("torch.") else np.dtype(dtype)
    except TypeError:
        raise ValueError(f"load_ply: dtype: not a dtype: {dtype!r}") from None
    if not jnp.issubdtype(dt, jnp.floating):
        raise ValueError(f"load_ply: dtype: expected a floating dtype, got {dt}")
    if dt.itemsize == 8 and not jax.config.jax_enable_x64:
        raise ValueError(
            "load_ply: dtype=float64 needs 64-bit JAX: jax.config.update('jax_enable_x64', True)"
        )
    return dt


def _resolve_device(device):
    if device is None or isinstance(device, jax.Device):
        return device
    if isinstance(device, str):
        platform, _, index = device.partition(":")
        platform = {"cuda": "gpu"}.get(platform, platform)
        try:
            return jax.devices(platform)[int(index or 0)]
        except (RuntimeError, IndexError, ValueError) as e:
            raise ValueError(f"load_ply: device: no JAX device {device!r} ({e})") from None
    raise ValueError(
        f"load_ply: device: expected None, a jax.Device or a platform string such as 'cpu', "
        f"got {type(device).__name__}"
    )


@torch_compat
def load_ply(path, device=None, dtype=None) -> Gaussians:
    """Load a standard 3D Gaussian Splatting ``.ply`` into a :class:`Gaussians`.

    Recognises the canonical INRIA/gsplat layout (``x y z``, ``f_dc_0..2``, ``f_rest_*``,
    ``opacity``, ``scale_0..2``, ``rot_0..3``) in binary (either byte order) or ASCII PLY. Stored
    values are raw: the result has ``log_scales=True``, raw (pre-sigmoid) opacities ``(N,)``,
    unit wxyz quats (zero-norm rows become the identity), and ``colors`` as SH coefficients
    ``(N, K, 3)``, or RGB ``(N, 3)`` when only DC is present (``K == 1``). Other vertex
    properties (``nx ny nz``, ...) land in ``extras`` under their own names as host numpy arrays
    in their file dtype, next to the reserved round-trip keys (see the module docstring).

    Args:
        path: path to the ``.ply`` file.
        device: ``None`` (JAX's default device), a ``jax.Device``, or a platform string such as
            ``"cpu"`` / ``"gpu:0"``. On the CPU the arrays alias the loader's buffers (no copy).
            A torch device (or, in a torch call, a device string) selects the device of the
            returned tensors (:func:`~splatreg.core.torch_compat.torch_compat`).
        dtype: floating dtype of the arrays (numpy / JAX dtype or name; default float32).
            float64 requires ``jax_enable_x64``. A torch dtype returns torch tensors.

    Returns:
        Gaussians with ``log_scales=True``.

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        ValueError: naming the path and the problem, for a file that is not a PLY, is
            truncated, has no ``vertex`` element or lacks required 3DGS properties.
    """
    dt = _resolve_dtype(dtype)
    dev = _resolve_device(device)
    p = _check_read_path(path)
    data = _read_vertex(p)
    rest, k, extra_names = _parse_properties(data.dtype.names, p)
    fields, extras = _load_arrays(_Columns(data), rest, k, extra_names, dt)
    n = len(data)
    layout = " ".join(f"{nm}:{data.dtype.fields[nm][0].kind}{data.dtype.fields[nm][0].itemsize}"
                      for nm in data.dtype.names)
    extras[LAYOUT_PREFIX + layout] = np.zeros((n, 0), np.uint8)
    put = {name: jax.device_put(a, dev, may_alias=True) for name, a in fields.items()}
    return Gaussians(put["means"], put["quats"], put["scales"], put["opacities"], put["colors"],
                     log_scales=True, extras=extras)


# --------------------------------------------------------------------------- writing


@torch_compat
def save_ply(gaussians: Gaussians, path) -> None:
    """Write a :class:`Gaussians` to a standard 3D Gaussian Splatting binary ``.ply``.

    The output is the canonical INRIA/gsplat layout (readable by SuperSplat, the antimatter15
    viewer, gsplat, nerfstudio, ...). Values are stored raw: ``scale_*`` are log-scales (linear
    input is log-transformed), ``opacity`` is written as given (the stored logit), and colours as
    SH: RGB ``(N, 3)`` is encoded to DC-only SH, ``(N, K, 3)`` SH is written with full
    ``f_rest``, and ``colors=None`` writes ``f_dc = 0`` (grey). Non-reserved ``extras`` become
    extra vertex properties. A splat from :func:`load_ply` is written back exactly (vertex data
    byte-identical, original property order and dtypes) where its rows are unchanged; see the
    module docstring. The write is atomic (temporary file, then rename).

    Args:
        gaussians: the splat to serialise (validated; an empty splat writes an empty file).
        path: destination ``.ply`` path; parent folders are created.

    Raises:
        ValueError: for an invalid splat (naming the field), an ``extras`` entry that is not a
            valid PLY property, or ``path`` naming a directory.
    """
    g = validate_gaussians(gaussians, "save_ply: gaussians", require_nonempty=False)
    p = Path(os.fspath(path))
    if p.is_dir():
        raise ValueError(f"save_ply: {str(p)!r} is a directory")
    extras = dict(g.extras or {})
    groups = _core_groups(g, extras)
    groups += _extra_groups(extras, len(g), {nm for grp in groups for nm in grp.names})
    layout = _layout(groups, extras)
    _atomic_write(p, lambda f: _write_vertex(f, groups, layout, len(g)))


# --------------------------------------------------------------------------- gsplat tensors


@torch_compat
def from_gsplat(means, quats, scales, opacities, colors=None, log_scales=False) -> Gaussians:
    """Wrap gsplat-style rasteriser arrays as a :class:`Gaussians` (no copy of JAX inputs).

    Only light normalisation: inputs become JAX arrays (``jnp.asarray``; numpy inputs are copied
    onto the default device) and ``(N, 1)`` opacities are viewed as ``(N,)``. Values are left
    untouched. Torch tensors in give a torch-backed result
    (:func:`~splatreg.core.torch_compat.torch_compat`).

    Args:
        means: ``(N, 3)`` centres.
        quats: ``(N, 4)`` rotations, wxyz (gsplat's convention); need not be unit norm.
        scales: ``(N, 3)``; linear unless ``log_scales=True``.
        opacities: ``(N,)`` or ``(N, 1)``, in whatever activation state your gsplat call
            expects; passed back unchanged by :func:`to_gsplat`.
        colors: optional ``(N, 3)`` RGB or ``(N, K, 3)`` SH coefficients.
        log_scales: set True if ``scales`` are log-scales.

    Raises:
        ValueError: naming the field, for wrong shapes, non-float dtypes or non-finite values.
    """
    if not isinstance(log_scales, (bool, np.bool_)):
        raise ValueError(f"from_gsplat: log_scales: expected True or False, got {log_scales!r}")
    opac = jnp.asarray(opacities)
    if opac.ndim == 2 and opac.shape[1] == 1:
        opac = opac.reshape(-1)
    g = Gaussians(
        jnp.asarray(means), jnp.asarray(quats), jnp.asarray(scales), opac,
        None if colors is None else jnp.asarray(colors), log_scales=bool(log_scales),
    )
    return validate_gaussians(g, "from_gsplat", require_nonempty=False)


@torch_compat
def to_gsplat(g: Gaussians) -> dict:
    """Unpack a :class:`Gaussians` into the keyword bundle ``gsplat.rasterization`` consumes.

    Scales are returned linear (``exp`` applied when ``g.log_scales``); means, quats, opacities
    and colours are passed through unchanged, so
    ``rasterization(viewmats=..., Ks=..., width=W, height=H, **to_gsplat(g))`` works.

    Returns:
        ``{"means", "quats", "scales", "opacities", "colors"}`` (``colors`` omitted when
        ``g.colors`` is None).
    """
    g = validate_gaussians(g, "to_gsplat: g", require_nonempty=False)
    out = {"means": g.means, "quats": g.quats, "scales": g.linear_scales, "opacities": g.opacities}
    if g.colors is not None:
        out["colors"] = g.colors
    return out
