"""Seeds, rotations and the solid primitives procedural shapes are built from.

Every primitive is a solid in its own frame (``world = R @ local + center``) that knows its
surface ``area``, draws area-uniform surface samples with outward normals, and evaluates a signed
distance (exact for boxes, capsules and cylinders; a first-order proxy for ellipsoids, exact on
the surface and in sign). All host-side float64 numpy, so ground truth does not depend on JAX's
x64 setting.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import cached_property

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["Ellipsoid", "Box", "Capsule", "Cylinder", "random_rotation", "rotation_matrix"]

# --------------------------------------------------------------------------- seeds


def _rng(seed) -> np.random.Generator:
    """A numpy Generator from an int, a Generator (used as is) or a JAX PRNG key."""
    if isinstance(seed, np.random.Generator):
        return seed
    if isinstance(seed, (bool, np.bool_)) or seed is None:
        raise ValueError(f"seed: expected an int, a numpy Generator or a JAX key, got {seed!r}")
    if isinstance(seed, (int, np.integer)):
        return np.random.default_rng(int(seed))
    try:
        data = jax.random.key_data(seed) if jnp.issubdtype(seed.dtype, jax.dtypes.prng_key) \
            else seed
        words = np.asarray(data).astype(np.uint64).ravel().tolist()
    except Exception as e:
        raise ValueError(f"seed: expected an int, a numpy Generator or a JAX key, got {seed!r}") \
            from e
    return np.random.default_rng(words)


def _streams(seed, k: int) -> list[np.random.Generator]:
    """``k`` independent generators derived from one seed (one per generation step)."""
    if isinstance(seed, np.random.Generator):
        return list(seed.spawn(k))
    return [np.random.default_rng(s) for s in _rng(seed).bit_generator.seed_seq.spawn(k)]


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def rotation_matrix(axis, angle_deg) -> np.ndarray:
    """Rotation by ``angle_deg`` degrees about ``axis`` (normalised here), float64 ``(3, 3)``."""
    a = np.asarray(axis, np.float64)
    if a.shape != (3,) or not np.linalg.norm(a) > 0:
        raise ValueError(f"axis: expected a non-zero 3-vector, got {a.tolist()}")
    x, y, z = a / np.linalg.norm(a)
    t = np.deg2rad(float(angle_deg))
    K = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + np.sin(t) * K + (1 - np.cos(t)) * (K @ K)


def _rz(deg):
    return rotation_matrix([0, 0, 1], deg)


def random_rotation(seed=0) -> np.ndarray:
    """A uniformly distributed random rotation (Haar measure), float64 ``(3, 3)``."""
    w, x, y, z = _unit(_rng(seed).normal(size=4))
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


# --------------------------------------------------------------------------- primitives


@dataclass(frozen=True, eq=False)
class _Primitive:
    """A solid in a local frame: world = R @ local + center. Subclasses give area/sample/sdf."""

    center: tuple = (0.0, 0.0, 0.0)
    R: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(3))

    def sample(self, n: int, rng) -> tuple[np.ndarray, np.ndarray]:
        p, nrm = self._sample_local(n, rng)
        return p @ np.asarray(self.R).T + np.asarray(self.center), nrm @ np.asarray(self.R).T

    def sdf(self, p) -> np.ndarray:
        return self._sdf_local((np.asarray(p) - np.asarray(self.center)) @ np.asarray(self.R))


@dataclass(frozen=True, eq=False)
class Ellipsoid(_Primitive):
    """Ellipsoid with semi-axes ``radii`` along its local x, y, z."""

    radii: tuple = (1.0, 1.0, 1.0)

    @cached_property
    def area(self) -> float:
        # Gauss-Legendre in cos(theta) x uniform phi of abc * |u / r| over the unit sphere
        c, wc = np.polynomial.legendre.leggauss(96)
        phi = (np.arange(192) + 0.5) * (2 * np.pi / 192)
        s = np.sqrt(1 - c[:, None] ** 2)
        u = np.stack(np.broadcast_arrays(s * np.cos(phi), s * np.sin(phi), c[:, None]), -1)
        r = np.asarray(self.radii)
        g = np.prod(r) * np.linalg.norm(u / r, axis=-1)
        return float(np.sum(wc[:, None] * g) * (2 * np.pi / 192))

    def _sample_local(self, n, rng):
        r = np.asarray(self.radii, np.float64)
        out = [np.zeros((0, 3))]
        while sum(len(o) for o in out) < n:
            u = _unit(rng.normal(size=(2 * n + 16, 3)))
            accept = rng.random(len(u)) < np.linalg.norm(u / r, axis=-1) * r.min()
            out.append(u[accept])
        u = np.concatenate(out)[:n]
        return u * r, _unit(u / r)

    def _sdf_local(self, p):
        r = np.asarray(self.radii)
        k0 = np.linalg.norm(p / r, axis=-1)
        k1 = np.maximum(np.linalg.norm(p / r**2, axis=-1), 1e-300)
        return k0 * (k0 - 1.0) / k1


@dataclass(frozen=True, eq=False)
class Box(_Primitive):
    """Axis-aligned (in its frame) box; ``faces`` picks which of -x,+x,-y,+y,-z,+z are surface."""

    half: tuple = (1.0, 1.0, 1.0)
    faces: tuple = (True,) * 6

    def _face_areas(self):
        h = np.asarray(self.half)
        a = 4 * np.array([h[1] * h[2], h[1] * h[2], h[0] * h[2], h[0] * h[2], h[0] * h[1],
                          h[0] * h[1]])
        return a * np.asarray(self.faces, bool)

    @property
    def area(self) -> float:
        return float(self._face_areas().sum())

    def _sample_local(self, n, rng):
        h = np.asarray(self.half, np.float64)
        fa = self._face_areas()
        face = rng.choice(6, size=n, p=fa / fa.sum())
        p = (rng.random((n, 3)) * 2 - 1) * h
        axis, sign = face // 2, np.where(face % 2 == 1, 1.0, -1.0)
        rows = np.arange(n)
        p[rows, axis] = sign * h[axis]
        nrm = np.zeros((n, 3))
        nrm[rows, axis] = sign
        return p, nrm

    def _sdf_local(self, p):
        q = np.abs(p) - np.asarray(self.half)
        return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)


@dataclass(frozen=True, eq=False)
class Capsule(_Primitive):
    """Segment from ``-half_length`` to ``+half_length`` along local z, swept by ``radius``."""

    radius: float = 0.1
    half_length: float = 0.5

    @property
    def area(self) -> float:
        return 4 * np.pi * self.radius * self.half_length + 4 * np.pi * self.radius**2

    def _sample_local(self, n, rng):
        r, h = self.radius, self.half_length
        side = rng.random(n) < (h / (h + r))
        u = _unit(rng.normal(size=(n, 3)))
        ang = rng.random(n) * 2 * np.pi
        z = (rng.random(n) * 2 - 1) * h
        ring = np.stack([np.cos(ang), np.sin(ang), np.zeros(n)], -1)
        nrm = np.where(side[:, None], ring, u)
        p = r * nrm + np.where(side, z, np.sign(u[:, 2]) * h)[:, None] * np.array([0, 0, 1.0])
        return p, nrm

    def _sdf_local(self, p):
        z = np.clip(p[:, 2], -self.half_length, self.half_length)
        return np.linalg.norm(p - z[:, None] * np.array([0, 0, 1.0]), axis=-1) - self.radius


@dataclass(frozen=True, eq=False)
class Cylinder(_Primitive):
    """Capped cylinder about local z: ``radius``, z in ``[-half_height, half_height]``."""

    radius: float = 0.5
    half_height: float = 0.5

    @property
    def area(self) -> float:
        return 4 * np.pi * self.radius * self.half_height + 2 * np.pi * self.radius**2

    def _sample_local(self, n, rng):
        r, h = self.radius, self.half_height
        side = rng.random(n) < (2 * h / (2 * h + r))
        ang = rng.random(n) * 2 * np.pi
        rad = np.where(side, r, r * np.sqrt(rng.random(n)))
        cap = np.where(rng.random(n) < 0.5, -1.0, 1.0)
        z = np.where(side, (rng.random(n) * 2 - 1) * h, cap * h)
        p = np.stack([rad * np.cos(ang), rad * np.sin(ang), z], -1)
        nrm = np.where(side[:, None], np.stack([np.cos(ang), np.sin(ang), np.zeros(n)], -1),
                       np.stack([np.zeros(n), np.zeros(n), cap], -1))
        return p, nrm

    def _sdf_local(self, p):
        d = np.stack([np.linalg.norm(p[:, :2], axis=-1) - self.radius,
                      np.abs(p[:, 2]) - self.half_height], -1)
        return np.minimum(d.max(-1), 0) + np.linalg.norm(np.maximum(d, 0), axis=-1)


def _capsule(a, b, radius) -> Capsule:
    """Capsule between world points ``a`` and ``b``."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    z = _unit(b - a)
    x = _unit(np.cross(z, [0.0, 0.0, 1.0] if abs(z[2]) < 0.9 else [1.0, 0.0, 0.0]))
    R = np.stack([x, np.cross(z, x), z], -1)
    return Capsule(tuple((a + b) / 2), R, radius, float(np.linalg.norm(b - a) / 2))
