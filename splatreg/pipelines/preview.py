"""Before / after pictures of a registration: :func:`save_before_after`.

One PNG, left half BEFORE, right half AFTER, one row per view. Every row shows, for each half,

* the **colour** render of both splats together (the target and the source, the source as
  given on the left and moved by ``T`` on the right), and
* an **overlay** of the same scene with the target drawn red and the source cyan, composited
  with occlusion: where one splat covers the other the front one shows, so misaligned surfaces
  appear as solid red / cyan regions and aligned ones as a red-cyan speckle (grey from afar).

Both halves use the same cameras (look-at views framing everything that is drawn), so what
moves between them is the source. Rendering is :func:`splatreg.render.render` on the CPU /
default device; SH colours are evaluated per view on the host side first, so all renders of a
picture share one compiled program. The PNG encoder and the label font are built in (no
imaging dependency).
"""

from __future__ import annotations

import os
import struct
import tempfile
import zlib
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from splatreg.core.types import Gaussians, validate_gaussians, validate_transform

__all__ = ["save_before_after", "before_after_image", "half_columns", "write_png"]

_TARGET_GREY = (0.55, 0.62, 0.75)  # flat colours for splats without colours
_SOURCE_GREY = (0.85, 0.6, 0.35)
_OVERLAY_INK = 0.75
_HEADER, _FOOTER, _GAP = 22, 18, 6


def save_before_after(target, source, T, path, *, width=320, height=240, n_views=2,
                      fov_deg=50.0, T_before=None, up=(0.0, 0.0, 1.0), background=(1.0, 1.0, 1.0)):
    """Render the pair before and after alignment side by side and write a PNG to ``path``.

    Args:
        target: the reference :class:`~splatreg.core.types.Gaussians`.
        source: the moving splat, or a sequence of them (e.g. every non-reference splat of a
            ``merge``), each drawn with its own transform.
        T: ``(4, 4)`` transform taking ``source`` into the target frame (``RegisterResult.T``),
            or one per source.
        path: output file (``.png``); parent folders must exist. Written atomically.
        width, height: size of each panel in pixels. n_views: rows (look-at views from
            evenly spaced azimuths about ``up``, alternating 25 / 10 deg elevation).
        fov_deg: horizontal field of view. T_before: optional transform(s) for the BEFORE half
            (default identity: the source as given). background: colour behind the splats.

    Returns:
        The written path (a :class:`pathlib.Path`).

    Raises:
        ValueError: bad splats, transforms (shape / count), sizes or path.
    """
    img = before_after_image(target, source, T, width=width, height=height, n_views=n_views,
                             fov_deg=fov_deg, T_before=T_before, up=up, background=background)
    return write_png(path, img)


def before_after_image(target, source, T, *, width=320, height=240, n_views=2, fov_deg=50.0,
                       T_before=None, up=(0.0, 0.0, 1.0), background=(1.0, 1.0, 1.0)):
    """The picture :func:`save_before_after` writes, as an ``(H, W, 3)`` uint8 array.

    Columns ``[0, 2 width + 6)`` are the BEFORE half, ``[2 width + 18, 4 width + 24)`` the AFTER
    half (:func:`half_columns`), separated by a dark divider.
    """
    from splatreg.geometry.transform import apply_transform

    validate_gaussians(target, "target")
    sources = _as_list(source, "source")
    Ts = _transforms(T, len(sources), "T")
    Tb = [np.eye(4)] * len(sources) if T_before is None else _transforms(T_before, len(sources),
                                                                       "T_before")
    for i, g in enumerate(sources):
        validate_gaussians(g, f"source[{i}]" if len(sources) > 1 else "source")
    for name, v, lo in (("width", width, 16), ("height", height, 16), ("n_views", n_views, 1)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
            raise ValueError(f"{name}: expected an int >= {lo}, got {v!r}")
    bg = np.asarray(background, np.float64)
    if bg.shape != (3,) or not np.all((bg >= 0) & (bg <= 1)):
        raise ValueError(f"background: expected 3 values in [0, 1], got {background!r}")
    before = [apply_transform(g, t) for g, t in zip(sources, Tb)]
    after = [apply_transform(g, t) for g, t in zip(sources, Ts)]
    cams, K = _cameras([target] + before + after, int(width), int(height), float(fov_deg),
                       int(n_views), up)
    scenes = [_scene(target, side) for side in (before, after)]
    cap = _capacity(scenes, cams, K, int(width), int(height))
    rows = []
    for cam in cams:
        halves = [_panels(sc, cam, K, int(width), int(height), bg, cap) for sc in scenes]
        rows.append(np.concatenate([halves[0], _vbar(halves[0], 2 * _GAP),
                                    halves[1]], 1))
        rows.append(np.ones((_GAP, rows[-1].shape[1], 3)))
    body = np.concatenate(rows[:-1], 0)
    img = np.concatenate([_header(body.shape[1], int(width)), body,
                          _footer(body.shape[1])], 0)
    return np.clip(np.round(img * 255), 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------- rendering


def _as_list(source, name):
    if isinstance(source, Gaussians):
        return [source]
    try:
        out = list(source)
    except TypeError:
        raise ValueError(f"{name}: expected a Gaussians or a sequence of them, "
                         f"got {type(source).__name__}") from None
    if not out:
        raise ValueError(f"{name}: empty sequence")
    return out


def _transforms(T, n, name):
    A = np.asarray(T, np.float64)
    if A.shape == (4, 4):
        A = A[None]
    if A.ndim != 3 or A.shape[1:] != (4, 4) or len(A) != n:
        raise ValueError(f"{name}: expected {n} (4, 4) transform(s), got shape {A.shape}")
    for i in range(n):
        validate_transform(A[i], name)
    return list(A)


def half_columns(width: int) -> tuple[slice, slice]:
    """Column slices of the BEFORE and AFTER halves of a picture with ``width``-px panels."""
    half = 2 * width + _GAP
    return slice(0, half), slice(half + 2 * _GAP, 2 * half + 2 * _GAP)


def _cameras(splats, width, height, fov_deg, n_views, up):
    from splatreg.render.cameras import look_at

    pts = np.concatenate([np.asarray(g.means, np.float64) for g in splats], 0)
    c = 0.5 * (np.percentile(pts, 2, 0) + np.percentile(pts, 98, 0))
    r = float(np.percentile(np.linalg.norm(pts - c, axis=1), 98)) or 1.0
    half = np.deg2rad(fov_deg) / 2
    half_min = min(half, np.arctan(np.tan(half) * height / width))
    dist = 1.1 * r / np.sin(half_min)
    u = np.asarray(up, np.float64) / np.linalg.norm(up)
    e1 = np.cross(u, [1.0, 0.0, 0.0] if abs(u[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    cams = []
    for k in range(n_views):
        az = np.deg2rad(35.0) + 2 * np.pi * k / n_views
        el = np.deg2rad(25.0 if k % 2 == 0 else 10.0)
        d = np.cos(el) * (np.cos(az) * e1 + np.sin(az) * e2) + np.sin(el) * u
        cams.append(look_at(c + dist * d, c, u))
    f = 0.5 * width / np.tan(half)
    K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
    return cams, K


def _view_rgb(g: Gaussians, cam, flat):
    """``(N, 3)`` RGB of ``g`` seen from ``cam`` (SH evaluated here; a flat colour if none)."""
    from splatreg.render.projection import splat_colors

    if g.colors is None:
        return np.broadcast_to(np.asarray(flat), (len(g), 3))
    return np.asarray(splat_colors(jnp.asarray(g.colors), jnp.asarray(g.means),
                                   jnp.asarray(cam, jnp.asarray(g.means).dtype)))


def _scene(target, sources):
    """Concatenated arrays of target + sources: ``dict`` with the render arrays and the parts."""
    gs = [target] + list(sources)
    dt = jnp.asarray(target.means).dtype

    def cat(fn):
        return jnp.asarray(np.concatenate([np.asarray(fn(g), np.float64) for g in gs], 0), dt)

    ind = cat(lambda g: np.broadcast_to([1.0, 0.0, 0.0] if g is target else [0.0, 1.0, 0.0],
                                        (len(g), 3)))
    return {"parts": gs, "target": target, "dtype": dt, "means": cat(lambda g: g.means),
            "quats": cat(lambda g: g.quats), "scales": cat(lambda g: g.linear_scales),
            "opac": cat(lambda g: np.reshape(g.opacities, (-1,))), "indicator": ind}


def _capacity(scenes, cams, K, width, height) -> int:
    """One overlap capacity for every render of the picture (so they share one program)."""
    from splatreg.render import overlap_capacity

    dt = scenes[0]["dtype"]
    views = [(sc["means"], sc["quats"], sc["scales"], sc["opac"], jnp.asarray(np.stack(cams), dt),
              False) for sc in scenes]
    return overlap_capacity(views, jnp.asarray(K, dt), width, height, margin=1)


def _panels(sc, cam, K, width, height, bg, capacity):
    """``[colour | overlay]`` of one scene from one camera, ``(H, 2W + gap, 3)``."""
    from splatreg.render import render

    dt = sc["dtype"]
    rgb = jnp.asarray(np.concatenate([
        _view_rgb(g, cam, _TARGET_GREY if g is sc["target"] else _SOURCE_GREY)
        for g in sc["parts"]], 0), dt)
    outs = [render(sc["means"], sc["quats"], sc["scales"], sc["opac"], colors,
                   jnp.asarray(cam, dt), jnp.asarray(K, dt), width, height, capacity=capacity)
            for colors in (rgb, sc["indicator"])]
    alpha = np.asarray(outs[0]["alpha"], np.float64)[..., None]
    colour = np.asarray(outs[0]["rgb"], np.float64) + (1 - alpha) * bg
    w = np.asarray(outs[1]["rgb"], np.float64)
    k = _OVERLAY_INK
    overlay = np.stack([1 - k * w[..., 1], 1 - k * w[..., 0], 1 - k * w[..., 0]], -1)
    return np.concatenate([colour, _vbar(colour, _GAP, 1.0), overlay], 1)


def _vbar(like, w, value=0.25):
    return np.full((like.shape[0], w, 3), value)


# --------------------------------------------------------------------------- labels


def _header(total_w, panel_w):
    bar = np.ones((_HEADER, total_w, 3))
    half = 2 * panel_w + _GAP
    for text, x0 in (("BEFORE", 0), ("AFTER", half + 2 * _GAP)):
        _stamp(bar, text, x0 + half // 2, 6, scale=2, center=True)
    for x0 in (0, half + 2 * _GAP):
        _stamp(bar, "COLOUR", x0 + panel_w // 2, 1, scale=1, center=True)
        _stamp(bar, "OVERLAY", x0 + panel_w + _GAP + panel_w // 2, 1, scale=1, center=True)
    return bar


def _footer(total_w):
    bar = np.ones((_FOOTER, total_w, 3))
    x = 4
    for text, color in (("RED: TARGET   ", (0.8, 0.15, 0.15)),
                        ("CYAN: SOURCE   ", (0.1, 0.6, 0.65)),
                        ("SPECKLE: ALIGNED", (0.3, 0.3, 0.3))):
        x = _stamp(bar, text, x, 5, scale=1, color=color)
    return bar


# 5x7 glyphs, one string of 7 rows of 5 bits each
_FONT = {
    "A": "01110100011000111111100011000110001", "B": "11110100011000111110100011000111110",
    "C": "01110100011000010000100001000101110", "D": "11110100011000110001100011000111110",
    "E": "11111100001000011110100001000011111", "F": "11111100001000011110100001000010000",
    "G": "01110100011000010111100011000101111", "H": "10001100011000111111100011000110001",
    "I": "01110001000010000100001000010001110", "K": "10001100101010011000101001001010001",
    "L": "10000100001000010000100001000011111", "N": "10001110011010110011100011000110001",
    "O": "01110100011000110001100011000101110", "P": "11110100011000111110100001000010000",
    "R": "11110100011000111110101001001010001", "S": "01111100001000001110000010000111110",
    "T": "11111001000010000100001000010000100", "U": "10001100011000110001100011000101110",
    "V": "10001100011000110001100010101000100", "W": "10001100011000110101101011101110001",
    "Y": "10001100010101000100001000010000100", "M": "10001110111010110101100011000110001",
    ":": "00000011000110000000011000110000000", " ": "0" * 35,
}


def _stamp(img, text, x, y, *, scale=1, color=(0.1, 0.1, 0.1), center=False):
    """Draw ``text`` into ``img`` at ``(x, y)`` (top-left, or top-centre); returns the end x."""
    adv = 6 * scale
    if center:
        x = x - (len(text) * adv) // 2
    for ch in text:
        bits = _FONT.get(ch.upper(), _FONT[" "])
        g = np.array([int(b) for b in bits], bool).reshape(7, 5)
        g = np.kron(g, np.ones((scale, scale), bool))
        h, w = g.shape
        ys, xs = slice(y, min(y + h, img.shape[0])), slice(x, min(x + w, img.shape[1]))
        if x >= 0 and xs.stop > xs.start and ys.stop > ys.start:
            region = img[ys, xs]
            region[g[: region.shape[0], : region.shape[1]]] = color
        x += adv
    return x


# --------------------------------------------------------------------------- PNG


def write_png(path, img) -> Path:
    """Write an ``(H, W, 3)`` uint8 (or [0, 1] float) image as an 8-bit RGB PNG, atomically
    (temporary file in the same folder, then rename). Returns the path."""
    path = Path(path)
    a = np.asarray(img)
    if a.dtype != np.uint8:
        a = np.clip(np.round(np.asarray(a, np.float64) * 255), 0, 255).astype(np.uint8)
    if a.ndim != 3 or a.shape[2] != 3 or min(a.shape[:2]) < 1:
        raise ValueError(f"img: expected (H, W, 3), got shape {a.shape}")
    if not path.parent.is_dir():
        raise ValueError(f"path: folder {str(path.parent)!r} does not exist")
    raw = b"".join(b"\x00" + a[i].tobytes() for i in range(a.shape[0]))

    def chunk(tag, data):
        return (struct.pack(">I", len(data)) + tag + data
                + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF))

    png = (b"\x89PNG\r\n\x1a\n"
           + chunk(b"IHDR", struct.pack(">IIBBBBB", a.shape[1], a.shape[0], 8, 2, 0, 0, 0))
           + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(png)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path
