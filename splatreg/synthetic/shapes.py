"""Procedural shapes (continuous surfaces with colour fields) and the splats built on them."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Callable, NamedTuple

import numpy as np

from splatreg.core.device import to_device
from splatreg.core.types import Gaussians
from splatreg.geometry.sh import SH_C0
from splatreg.synthetic.primitives import (
    Box, Cylinder, Ellipsoid, _capsule, _rng, _rz, _streams, _unit,
)

__all__ = [
    "Shape", "SurfaceSample", "SHAPE_NAMES", "SH_C0", "get_shape", "sample_surface",
    "splat_from_surface", "asymmetric_object", "symmetric_object", "room_scene",
]


# --------------------------------------------------------------------------- shapes


class SurfaceSample(NamedTuple):
    """Area-uniform samples of a :class:`Shape`: float64 ``points``/``normals``/``colors``
    ``(n, 3)``, ``part`` ``(n,)`` primitive index, and the shape's surface ``area``."""

    points: np.ndarray
    normals: np.ndarray
    colors: np.ndarray
    part: np.ndarray
    area: float


@dataclass(frozen=True, eq=False)
class Shape:
    """A continuous surface: the outer boundary of a union of primitives, with a colour field.

    ``color_fn(points, part) -> (n, 3)`` RGB in ``[0, 1]`` is evaluated at surface points.
    """

    name: str
    parts: tuple
    color_fn: Callable

    def sdf(self, points) -> np.ndarray:
        """Signed distance proxy of the union (``min`` over parts): 0 on the surface, > 0 out."""
        p = np.asarray(points, np.float64).reshape(-1, 3)
        return np.min(np.stack([q.sdf(p) for q in self.parts]), axis=0)

    def _candidates(self, m: int, rng):
        """``m`` area-weighted candidates; keeps those not strictly inside another part."""
        areas = np.array([q.area for q in self.parts])
        counts = rng.multinomial(m, areas / areas.sum())
        ps, ns, ids = [], [], []
        for i, (part, c) in enumerate(zip(self.parts, counts)):
            p, nrm = part.sample(int(c), rng)
            keep = np.ones(len(p), bool)
            for j, other in enumerate(self.parts):
                if j != i and len(p):
                    keep &= other.sdf(p) >= 0
            ps.append(p[keep]), ns.append(nrm[keep]), ids.append(np.full(keep.sum(), i))
        return np.concatenate(ps), np.concatenate(ns), np.concatenate(ids)

    @cached_property
    def area(self) -> float:
        """Area of the union surface (sum of part areas x a fixed-seed acceptance estimate)."""
        m = 50_000
        total = sum(q.area for q in self.parts)
        return total * len(self._candidates(m, np.random.default_rng(12345))[0]) / m

    def sample(self, n: int, seed=0) -> SurfaceSample:
        """``n`` independent area-uniform surface samples, deterministic given ``seed``."""
        n = _check_count(n, "n")
        rng = _rng(seed)
        total = sum(q.area for q in self.parts)
        rate = self.area / total
        chunks, have = [], 0
        while have < n:
            c = self._candidates(int(np.ceil((n - have) / rate * 1.1)) + 32, rng)
            chunks.append(c)
            have += len(c[0])
        p, nrm, part = (np.concatenate(x) for x in zip(*chunks))
        idx = rng.permutation(len(p))[:n]
        p, nrm, part = p[idx], nrm[idx], part[idx]
        return SurfaceSample(p, nrm, np.clip(self.color_fn(p, part), 0.0, 1.0), part, self.area)


def _check_count(n, name) -> int:
    if isinstance(n, (bool, np.bool_)) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"{name}: expected a positive integer count, got {n!r}")
    return int(n)


def _asymmetric_colors(p, part):
    base = np.array([[0.85, 0.45, 0.2], [0.2, 0.4, 0.85], [0.25, 0.75, 0.3], [0.6, 0.3, 0.7],
                     [0.95, 0.85, 0.25], [0.9, 0.9, 0.9]])[part]
    tex = 0.15 * np.sin(7 * p[:, :1] + 2) * np.cos(5 * p[:, 1:2] - 1) + 0.1 * np.sin(9 * p[:, 2:])
    return base + tex


def _asymmetric_shape() -> Shape:
    parts = (
        Ellipsoid((0.0, 0.0, 0.0), np.eye(3), (0.5, 0.35, 0.25)),
        _capsule((0.3, 0.0, 0.05), (0.85, 0.15, 0.3), 0.09),
        _capsule((-0.2, 0.2, 0.0), (-0.45, 0.55, -0.12), 0.06),
        _capsule((0.0, -0.25, -0.1), (0.05, -0.45, -0.32), 0.07),
        Ellipsoid((-0.25, -0.1, 0.2), np.eye(3), (0.15, 0.15, 0.15)),
        Box((0.1, 0.05, 0.27), _rz(20), (0.12, 0.03, 0.08)),
    )
    return Shape("asymmetric", parts, _asymmetric_colors)


def _symmetric_colors(colored: bool):
    def fn(p, part):
        z = p[:, 2]
        band = 0.1 * np.cos(12 * z)[:, None]
        if not colored:
            return np.array([0.7, 0.7, 0.65]) + band * np.array([1.0, 0.6, 0.2])
        phi = np.arctan2(p[:, 1], p[:, 0])
        rgb = np.stack([0.55 + 0.35 * np.cos(phi), 0.55 + 0.35 * np.sin(phi),
                        0.5 + 0.2 * np.cos(2 * phi + 1.0)], -1)
        return rgb + band
    return fn


def _symmetric_shape(colored: bool = True) -> Shape:
    parts = (  # a bottle about z: body, shoulder, neck, lip (not mirror-symmetric in z)
        Cylinder((0.0, 0.0, 0.0), np.eye(3), 0.3, 0.35),
        Ellipsoid((0.0, 0.0, 0.35), np.eye(3), (0.3, 0.3, 0.18)),
        Cylinder((0.0, 0.0, 0.53), np.eye(3), 0.1, 0.13),
        Cylinder((0.0, 0.0, 0.66), np.eye(3), 0.13, 0.025),
    )
    return Shape("symmetric" if colored else "symmetric_plain", parts, _symmetric_colors(colored))


_ROOM_BASE = np.array([
    [0.55, 0.4, 0.3], [0.85, 0.82, 0.75], [0.7, 0.78, 0.85], [0.8, 0.75, 0.6],
    [0.45, 0.3, 0.2], [0.45, 0.3, 0.2], [0.45, 0.3, 0.2], [0.45, 0.3, 0.2], [0.45, 0.3, 0.2],
    [0.3, 0.35, 0.6], [0.6, 0.2, 0.2], [0.95, 0.9, 0.5], [0.3, 0.6, 0.35],
])


def _room_colors(p, part):
    rgb = _ROOM_BASE[part].copy()
    floor = part == 0
    checker = (np.floor(p[:, 0] / 0.5) + np.floor(p[:, 1] / 0.5)) % 2
    rgb[floor] *= (0.75 + 0.3 * checker[floor])[:, None]
    wall = (part >= 1) & (part <= 3)
    rgb[wall] *= (0.8 + 0.08 * p[wall, 2])[:, None]
    return rgb + 0.04 * np.sin(3 * p[:, :1] + 5 * p[:, 1:2] + 2 * p[:, 2:])


def _room_shape() -> Shape:
    inner = lambda k: tuple(i == k for i in range(6))  # noqa: E731 - which face is the surface
    legs = tuple(Box((1.0 + dx, 0.4 + dy, 0.355), np.eye(3), (0.03, 0.03, 0.365))
                 for dx, dy in ((-0.55, -0.35), (0.55, -0.35), (-0.55, 0.35), (0.55, 0.35)))
    parts = (
        # floor and walls overlap as solids so no visible face is coincident with another
        Box((0.0, 0.025, -0.05), np.eye(3), (3.05, 2.525, 0.05), inner(5)),  # floor (top)
        Box((0.0, 2.55, 1.35), np.eye(3), (3.1, 0.05, 1.45), inner(2)),      # back wall
        Box((-3.05, 0.05, 1.35), np.eye(3), (0.05, 2.55, 1.45), inner(1)),   # left wall
        Box((3.05, 0.05, 1.35), np.eye(3), (0.05, 2.55, 1.45), inner(0)),    # right wall
        Box((1.0, 0.4, 0.74), np.eye(3), (0.65, 0.45, 0.03)),              # table top
        *legs,
        Box((-0.6, 1.95, 0.34), _rz(-4), (1.1, 0.4, 0.35)),                # sofa
        Box((-2.55, -1.2, 0.9), _rz(12), (0.3, 0.45, 0.91)),               # cabinet
        Ellipsoid((1.25, 0.55, 0.9), np.eye(3), (0.13, 0.13, 0.14)),       # lamp on the table
        Cylinder((2.3, -1.5, 0.22), np.eye(3), 0.2, 0.23),                 # stool
    )
    return Shape("room", parts, _room_colors)


_SHAPES = {"asymmetric": _asymmetric_shape, "symmetric": _symmetric_shape,
           "symmetric_plain": lambda: _symmetric_shape(False), "room": _room_shape}
SHAPE_NAMES = tuple(_SHAPES)
_CACHE: dict[str, Shape] = {}


def get_shape(name) -> Shape:
    """The named procedural :class:`Shape` (one of :data:`SHAPE_NAMES`); a Shape passes through."""
    if isinstance(name, Shape):
        return name
    if name not in _SHAPES:
        raise ValueError(f"shape: unknown name {name!r}; choose from {', '.join(SHAPE_NAMES)}")
    if name not in _CACHE:
        _CACHE[name] = _SHAPES[name]()
    return _CACHE[name]


def sample_surface(shape, n: int, seed=0) -> SurfaceSample:
    """``n`` area-uniform samples (points, outward normals, colours) of a shape or shape name."""
    return get_shape(shape).sample(n, seed)


# --------------------------------------------------------------------------- splats


def _disc_quats(normals, rng):
    """wxyz quats whose local z axis is ``normals``, with a uniform random spin about it."""
    n = _unit(np.asarray(normals, np.float64))
    # shortest-arc rotation e_z -> n: (1 + n_z, -n_y, n_x, 0), 180 deg about x when n ~ -e_z
    q = np.stack([1 + n[:, 2], -n[:, 1], n[:, 0], np.zeros(len(n))], -1)
    flip = q[:, 0] < 1e-9
    q[flip] = [0.0, 1.0, 0.0, 0.0]
    w, x, y, _ = _unit(q).T
    half = rng.random(len(n)) * np.pi
    c, s = np.cos(half), np.sin(half)
    # (w, x, y, 0) * (c, 0, 0, s): spin about the local z axis first
    return np.stack([w * c, x * c + y * s, y * c - x * s, w * s], -1)


def _as_colors(rgb, sh_degree):
    if sh_degree is None:
        return rgb
    if isinstance(sh_degree, bool) or sh_degree not in (0, 1, 2, 3):
        raise ValueError(f"sh_degree: expected None or 0..3, got {sh_degree!r}")
    sh = np.zeros((len(rgb), (sh_degree + 1) ** 2, 3))
    sh[:, 0] = (rgb - 0.5) / SH_C0
    return sh


def _to_jnp(a, dtype):
    return to_device(np.asarray(a, dtype=dtype))


def splat_from_surface(sample: SurfaceSample, *, seed=0, sh_degree=None,
                       dtype=np.float32) -> Gaussians:
    """Flat disc Gaussians on a :class:`SurfaceSample` (conventions in the module docstring)."""
    rng = _rng(seed)
    n = len(sample.points)
    spacing = np.sqrt(sample.area / n)
    tang = 0.5 * spacing * np.exp(0.15 * rng.normal(size=(n, 2)))
    scales = np.concatenate([tang, 0.1 * tang.min(-1, keepdims=True)], -1)
    alpha = rng.uniform(0.5, 0.98, size=n)
    return Gaussians(
        means=_to_jnp(sample.points, dtype), quats=_to_jnp(_disc_quats(sample.normals, rng), dtype),
        scales=_to_jnp(scales, dtype), opacities=_to_jnp(np.log(alpha / (1 - alpha)), dtype),
        colors=_to_jnp(_as_colors(sample.colors, sh_degree), dtype), log_scales=False,
    )


def _shape_splat(shape, n, seed, sh_degree, dtype) -> Gaussians:
    s_sample, s_splat = _streams(seed, 2)
    return splat_from_surface(get_shape(shape).sample(n, s_sample), seed=s_splat,
                              sh_degree=sh_degree, dtype=dtype)


def asymmetric_object(n: int = 20000, *, seed=0, sh_degree=None, dtype=np.float32) -> Gaussians:
    """An object with no rotational symmetry (~1.5 units): an ellipsoid body with three limbs of
    different lengths, a bump and a fin, so its rotation is fully determined by geometry."""
    return _shape_splat("asymmetric", n, seed, sh_degree, dtype)


def symmetric_object(n: int = 20000, *, seed=0, colored=True, sh_degree=None,
                     dtype=np.float32) -> Gaussians:
    """A bottle, rotation-symmetric about z (not mirror-symmetric in z), ~0.6 x 0.6 x 0.7.

    With ``colored=True`` its colour varies with azimuth (``cos phi, sin phi``), so only
    photometry determines the rotation about z; with ``colored=False`` the colour depends on
    z only and nothing does.
    """
    return _shape_splat("symmetric" if colored else "symmetric_plain", n, seed, sh_degree, dtype)


def room_scene(n: int = 50000, *, seed=0, sh_degree=None, dtype=np.float32) -> Gaussians:
    """A 6 x 5 x 2.8 m room (z up): checkered floor, three walls (open front), a table with
    legs, a sofa, a rotated cabinet, a lamp and a stool, each with its own colour."""
    return _shape_splat("room", n, seed, sh_degree, dtype)
