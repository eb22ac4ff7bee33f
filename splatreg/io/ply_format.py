"""The 3DGS PLY format shared by :mod:`splatreg.io`'s reader and writer: property names and
types, the loader's row conversions (which the writer re-applies to decide which rows are
unchanged, see :mod:`splatreg.io`), and the writer's property groups, layout and atomic write.
"""

from __future__ import annotations

import os
import re
import secrets
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np

from splatreg.core.types import Gaussians

__all__ = ["RAW_PREFIX", "LAYOUT_PREFIX"]
from splatreg.geometry.sh import SH_C0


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
