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

Writes are atomic: the file is written to a temporary name in the destination folder and
renamed over ``path`` only when complete, so an interrupted save never leaves a partial file
(durability against power loss is left to the filesystem; there is no ``fsync``).
"""

from __future__ import annotations

import os
import re
import secrets
from pathlib import Path
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from splatreg.core.types import Gaussians, validate_gaussians
from splatreg.sh import SH_C0, sh_degree_of
from splatreg.torch_compat import torch_compat

__all__ = ["load_ply", "save_ply", "from_gsplat", "to_gsplat", "RAW_PREFIX", "LAYOUT_PREFIX"]

RAW_PREFIX = "_raw_"
LAYOUT_PREFIX = "_ply_layout:"
_XYZ = ("x", "y", "z")
_NORMALS = ("nx", "ny", "nz")
_DC = ("f_dc_0", "f_dc_1", "f_dc_2")
_OPACITY = ("opacity",)
_SCALE = ("scale_0", "scale_1", "scale_2")
_ROT = ("rot_0", "rot_1", "rot_2", "rot_3")
_REQUIRED = _XYZ + _DC + _OPACITY + _SCALE + _ROT
_F_REST = re.compile(r"f_rest_(\d+)$")
_PLY_TYPES = {"i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort",
              "i4": "int", "u4": "uint", "f4": "float", "f8": "double"}
_CHUNK = 1 << 16  # rows per write chunk (16 MiB for the 62-property SH3 layout)


# --------------------------------------------------------------------------- shared row maps
# The loader's conversions, used again by save_ply to decide which rows are unchanged: the same
# numpy operations on the same values give bit-identical results.


def _aligned_empty(shape, dtype, align: int = 64) -> np.ndarray:
    """Uninitialised array with a 64-byte aligned buffer (lets ``jax.device_put`` alias it)."""
    dtype = np.dtype(dtype)
    nbytes = int(np.prod(shape)) * dtype.itemsize
    raw = np.empty(nbytes + align, np.uint8)
    off = (-raw.ctypes.data) % align
    return raw[off:off + nbytes].view(dtype).reshape(shape)


def _fill_cast(dst: np.ndarray, src: np.ndarray) -> None:
    dst[...] = src


def _fill_rot(dst: np.ndarray, src: np.ndarray) -> None:
    """Stored ``rot_*`` -> unit wxyz quaternions; zero-norm rows become the identity."""
    dst[...] = src
    w, x, y, z = dst[:, 0], dst[:, 1], dst[:, 2], dst[:, 3]
    norm = np.sqrt(w * w + x * x + y * y + z * z)
    zero = ~(norm > 0)
    dst /= np.where(zero, 1, norm)[:, None]
    dst[zero] = (1, 0, 0, 0)


def _fill_rgb(dst: np.ndarray, src: np.ndarray) -> None:
    """Stored ``f_dc_*`` -> RGB ``0.5 + SH_C0 * f_dc`` (DC-only files)."""
    dst[...] = src
    np.multiply(dst, SH_C0, out=dst)
    np.add(dst, 0.5, out=dst)


def _loaded(fill: Callable) -> Callable:
    """``(raw, dtype) -> field values`` exactly as the loader computes them with ``fill``."""
    def load(raw: np.ndarray, dtype) -> np.ndarray:
        out = np.empty(raw.shape, dtype)
        fill(out, raw)
        return out
    return load


_load_cast, _load_rot, _load_rgb = (_loaded(f) for f in (_fill_cast, _fill_rot, _fill_rgb))


def _store_rgb(rgb: np.ndarray) -> np.ndarray:
    return (rgb - 0.5) / SH_C0


def _identity(a: np.ndarray) -> np.ndarray:
    return a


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


class _Columns:
    """Column groups of a structured vertex array, as 2-D slice views when the layout allows."""

    def __init__(self, data: np.ndarray):
        self.data = data
        names = data.dtype.names
        self.pos = {name: i for i, name in enumerate(names)}
        fields = [data.dtype.fields[name] for name in names]
        base = fields[0][0]
        packed = all(f[0] == base and f[1] == i * base.itemsize for i, f in enumerate(fields))
        self.flat = None
        if packed and data.dtype.itemsize == len(names) * base.itemsize:
            self.flat = data.view(base).reshape(len(data), len(names))

    def get(self, names) -> np.ndarray:
        """``(N, len(names))`` columns: a view for a contiguous run, else a copy."""
        idx = [self.pos[n] for n in names]
        if self.flat is not None:
            if idx == list(range(idx[0], idx[0] + len(idx))):
                return self.flat[:, idx[0]:idx[0] + len(idx)]
            return self.flat[:, idx]
        return np.stack([self.data[n] for n in names], -1)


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
            returned tensors (:func:`~splatreg.torch_compat.torch_compat`).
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


class _Group(NamedTuple):
    """One block of PLY properties: current values, how to store them, and the raw columns."""

    names: tuple[str, ...]
    current: Callable[[slice], np.ndarray]  # rows -> field values (field-space shape)
    store: Callable[[np.ndarray], np.ndarray] = _identity  # field values -> stored (m, P)
    load: Callable | None = None  # (raw (m, P), dtype) -> stored-shape field values, as loaded
    raw: np.ndarray | None = None  # (N, P) stored columns kept by the loader
    view: Callable[[np.ndarray], np.ndarray] = _identity  # stored (m, P) -> field-space view

    def write_into(self, block: np.ndarray, rows: slice) -> None:
        """Fill ``block`` (m, P) with the values to store for ``rows``.

        A row takes its raw stored value when loading that value reproduces the current row
        exactly, and the (converted) current value otherwise.
        """
        cur = self.current(rows)
        if self.store is _identity:
            self.view(block)[...] = cur
        else:
            block[...] = self.store(cur)
        if self.raw is not None:
            raw = self.raw[rows]
            same = self.view(self.load(raw, cur.dtype)) == cur
            same = np.all(same.reshape(len(same), -1), axis=1)
            block[same] = raw[same]


def _raw_for(extras: dict, key: str, n: int, width: int):
    r = extras.get(RAW_PREFIX + key)
    if r is None or np.shape(r) != (n, width):
        return None
    return np.asarray(r)


def _core_groups(g: Gaussians, extras: dict) -> list[_Group]:
    n = len(g)
    means, quats, scales = (np.asarray(a) for a in (g.means, g.quats, g.scales))
    opac = np.asarray(g.opacities).reshape(n, 1)
    log = g.log_scales
    groups = {
        "xyz": _Group(_XYZ, lambda s: means[s], _identity, _load_cast,
                      _raw_for(extras, "xyz", n, 3)),
        "opacity": _Group(_OPACITY, lambda s: opac[s], _identity, _load_cast,
                          _raw_for(extras, "opacity", n, 1)),
        "scale": _Group(_SCALE, lambda s: scales[s], _identity if log else np.log, _load_cast,
                        _raw_for(extras, "scale", n, 3) if log else None),
        "rot": _Group(_ROT, lambda s: quats[s], _identity, _load_rot,
                      _raw_for(extras, "rot", n, 4)),
    }
    groups.update(_color_groups(g.colors, extras, n, means.dtype))
    order = ("xyz", "f_dc", "f_rest", "opacity", "scale", "rot")
    return [groups[k] for k in order if k in groups]


def _color_groups(colors, extras: dict, n: int, dtype) -> dict:
    if colors is None:
        return {"f_dc": _Group(_DC, lambda s: np.zeros((len(range(n)[s]), 3), dtype))}
    c = np.asarray(colors)
    raw_dc = _raw_for(extras, "f_dc", n, 3)
    if c.ndim == 2:
        return {"f_dc": _Group(_DC, lambda s: c[s], _store_rgb, _load_rgb, raw_dc)}
    out = {"f_dc": _Group(_DC, lambda s: c[s, 0, :], _identity, _load_cast, raw_dc)}
    k = c.shape[1]
    if k > 1:
        names = tuple(f"f_rest_{i}" for i in range(3 * (k - 1)))
        out["f_rest"] = _Group(  # stored channel-major: (m, 3(K-1)) <-> (m, K-1, 3)
            names, lambda s: c[s, 1:, :], _identity, _load_cast,
            _raw_for(extras, "f_rest", n, 3 * (k - 1)),
            lambda b: b.reshape(len(b), 3, k - 1).transpose(0, 2, 1),
        )
    return out


def _extra_groups(extras: dict, n: int, taken: set) -> list[_Group]:
    groups = []
    for key, value in extras.items():
        if key.startswith("_"):
            continue
        v = np.asarray(value)
        v = v.reshape(n, int(np.prod(v.shape[1:], dtype=np.int64)))
        names = (key,) if np.ndim(value) == 1 else tuple(f"{key}_{i}" for i in range(v.shape[1]))
        for name in names:
            if not name or not name.isascii() or any(ch.isspace() for ch in name):
                raise ValueError(f"save_ply: extras[{key!r}]: {name!r} is not a valid PLY name")
            if name in taken or _F_REST.match(name):
                raise ValueError(
                    f"save_ply: extras[{key!r}]: {name!r} collides with a 3DGS property")
            taken.add(name)
        _ply_code(v.dtype, f"extras[{key!r}]")
        groups.append(_Group(names, lambda s, v=v: v[s]))
    return groups


def _ply_code(dtype, what: str) -> str:
    dt = np.dtype(dtype)
    code = {"b1": "u1", "f2": "f4"}.get(f"{dt.kind}{dt.itemsize}", f"{dt.kind}{dt.itemsize}")
    if code not in _PLY_TYPES:
        raise ValueError(f"save_ply: {what}: dtype {dt} has no PLY property type")
    return code


def _layout(groups: list[_Group], extras: dict) -> list[tuple[str, str]]:
    """``[(name, code)]`` in file order: the loaded file's layout when it still fits."""
    names = [nm for grp in groups for nm in grp.names]
    for key in extras:
        if key.startswith(LAYOUT_PREFIX):
            stored = [tuple(item.rsplit(":", 1)) for item in key[len(LAYOUT_PREFIX):].split()]
            if sorted(nm for nm, _ in stored) == sorted(names):
                return stored
    codes = {nm: "f4" for nm in names}
    for grp in groups:
        if grp.names[0] not in _REQUIRED and not _F_REST.match(grp.names[0]):
            codes.update({nm: _ply_code(grp.current(slice(0, 0)).dtype, nm) for nm in grp.names})
    front = [nm for nm in _XYZ + _NORMALS if nm in codes]
    return [(nm, codes[nm]) for nm in front + [nm for nm in names if nm not in front]]


def _write_vertex(f, groups: list[_Group], layout: list[tuple[str, str]], n: int) -> None:
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property {_PLY_TYPES[code]} {name}" for name, code in layout]
    f.write(("\n".join(header + ["end_header"]) + "\n").encode("ascii"))
    dtype = np.dtype([(name, "<" + code) for name, code in layout])
    buf = np.empty(min(n, _CHUNK), dtype)
    cols = _Columns(buf)
    plan = []
    for grp in groups:
        idx = [cols.pos[nm] for nm in grp.names]
        run = idx == list(range(idx[0], idx[0] + len(idx)))
        plan.append((grp, slice(idx[0], idx[0] + len(idx)) if run else idx))
    for start in range(0, n, _CHUNK):
        rows = slice(start, min(n, start + _CHUNK))
        m = rows.stop - rows.start
        for grp, where in plan:
            if cols.flat is not None and isinstance(where, slice):
                grp.write_into(cols.flat[:m, where], rows)  # straight into the output buffer
                continue
            block = np.empty((m, len(grp.names)), _block_dtype(grp, buf.dtype))
            grp.write_into(block, rows)
            for j, name in enumerate(grp.names):
                buf[name][:m] = block[:, j]
        f.write(buf[:m].data)


def _block_dtype(grp: _Group, out: np.dtype) -> np.dtype:
    """A staging dtype that holds the group's current and raw values without loss."""
    dts = [out[nm] for nm in grp.names] + [grp.current(slice(0, 0)).dtype]
    if grp.raw is not None:
        dts.append(grp.raw.dtype)
    return np.result_type(*dts)


def _atomic_write(path: Path, write: Callable) -> None:
    """Write via ``write(file)`` to a temporary file beside ``path``, then rename it over.

    The temporary file is created with mode ``0o666`` (so the umask applies, as for a plain
    ``open``); an existing destination's permissions are carried over. On any exception,
    ``KeyboardInterrupt`` included, the temporary file is removed and ``path`` is untouched.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = _create_temp(path)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
        if path.exists():
            os.chmod(tmp, path.stat().st_mode & 0o7777)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def _create_temp(path: Path) -> tuple[int, str]:
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)
    for _ in range(100):
        tmp = str(path.parent / f".{path.name}.{secrets.token_hex(6)}.tmp")
        try:
            return os.open(tmp, flags, 0o666), tmp
        except FileExistsError:
            continue
    raise FileExistsError(f"save_ply: could not create a temporary file beside {str(path)!r}")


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
    (:func:`~splatreg.torch_compat.torch_compat`).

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
