"""Shell-side conditioning for the solve: re-centring, rescaling and shape buckets.

The solver sees both clouds centred on their own centroids and divided by one length ``L`` (the
target's RMS radius rounded to a power of two), so a splat at a 1e5 offset or in millimetre units solves like one at the
origin in unit scale. A transform found in the normalised frames maps back exactly:
``T = N_t^-1 T' N_s`` with ``N = [[I / L, -c / L], [0, 1]]`` (a similarity conjugation keeps SE(3)
poses SE(3)).

Point counts are padded up to a small ladder of bucket sizes with validity masks so two splats of
19,812 and 20,377 Gaussians run one compiled program.

:func:`condition_pair` conditions a pair once (every init and the solve read the same
normalised copies); :meth:`Normalizer.caller_info` maps a solve's or an init's ``info`` back:
lengths (``rmse``, ``score``, ``voxel``, ...) times ``L``, poses (``hypotheses``) through the
conjugation, and the pose ``covariance`` / ``information`` through the tangent map of the
conjugation. Costs stay the solver's (dimensionless: the normalised clouds' units).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from splatreg.core.device import to_device
from splatreg.core.types import Frame, Gaussians

__all__ = ["Normalizer", "Conditioned", "condition_pair", "make_normalizer", "target_frame",
           "source_centroid", "bucket_size", "pair_sizes", "pad_gaussians", "pad_cloud", "pad_pair",
           "pad_host"]

# info keys holding lengths (in the normalised frame while the solve runs) and poses
_LENGTH_KEYS = frozenset({"rmse", "score", "runner_up_score", "hypothesis_scores", "voxel",
                          "open3d_inlier_rmse", "correspondence_distance",
                          "trimmed_rmse"})
_POSE_KEYS = frozenset({"hypotheses"})


class Normalizer(NamedTuple):
    """``c_t``, ``c_s`` centroids (float64 numpy) and the common length ``L``."""

    c_t: np.ndarray
    c_s: np.ndarray
    L: float

    def N(self, c) -> np.ndarray:
        M = np.eye(4)
        M[:3, :3] /= self.L
        M[:3, 3] = -np.asarray(c) / self.L
        return M

    def to_normalized(self, T) -> np.ndarray:
        """Pose in caller frames -> pose between the normalised clouds."""
        return self.N(self.c_t) @ np.asarray(T, np.float64) @ np.linalg.inv(self.N(self.c_s))

    def from_normalized(self, Tn) -> np.ndarray:
        """Pose between the normalised clouds -> pose in caller frames."""
        return np.linalg.inv(self.N(self.c_t)) @ np.asarray(Tn, np.float64) @ self.N(self.c_s)

    def tangent_map(self, dof: int) -> np.ndarray:
        """``A`` with ``delta = A delta_n``: a right perturbation ``Tn Exp(delta_n)`` of the
        normalised pose is ``T Exp(delta)`` of the caller's. ``N_s^-1 Exp(delta_n) N_s`` keeps
        ``omega`` and ``sigma`` and moves ``v`` to ``L v_n + c_s x omega_n - sigma_n c_s``."""
        c = np.asarray(self.c_s, np.float64)
        A = np.eye(dof)
        A[:3, :3] *= self.L
        A[:3, 3:6] = np.array([[0.0, -c[2], c[1]], [c[2], 0.0, -c[0]], [-c[1], c[0], 0.0]])
        if dof == 7:
            A[:3, 6] = -c
        return A

    def caller_info(self, info: dict) -> dict:
        """``info`` with its lengths and poses (nested dicts and lists of dicts included) in the
        caller's units and frames, and ``covariance`` / ``information`` with respect to the
        caller-frame tangent (see the module docstring)."""
        out = {}
        for k, v in info.items():
            if v is None:
                out[k] = v
            elif isinstance(v, dict):
                out[k] = self.caller_info(v)
            elif isinstance(v, list) and v and all(isinstance(e, dict) for e in v):
                out[k] = [self.caller_info(e) for e in v]
            elif k in _LENGTH_KEYS:
                out[k] = _times(v, self.L)
            elif k in _POSE_KEYS:
                out[k] = np.stack([self.from_normalized(T) for T in np.asarray(v)])
            elif k in ("covariance", "information"):
                A = self.tangent_map(np.shape(v)[0])
                out[k] = A @ v @ A.T if k == "covariance" else \
                    np.linalg.solve(A.T, np.linalg.solve(A.T, np.asarray(v)).T)
            else:
                out[k] = v
        return out


def _times(v, L: float):
    """A length (a number, an array, a tuple of numbers) times ``L``."""
    if isinstance(v, tuple):
        return tuple(_times(e, L) for e in v)
    if isinstance(v, (bool, np.bool_)):
        return v
    return float(v) * L if np.ndim(v) == 0 else np.asarray(v, np.float64) * L


class Conditioned(NamedTuple):
    """A pair conditioned once: its :class:`Normalizer` and both clouds in the normalised
    frames (unpadded; :func:`pad_cloud` pads one for the solve)."""

    norm: Normalizer
    target: object
    source: object


def condition_pair(target, source, frame=None) -> Conditioned:
    """Centre and scale ``target`` and ``source`` once. ``frame``: ``(c_t, L, normalised
    target)`` of a target conditioned ahead (a :class:`splatreg.Tracker`'s)."""
    if frame is None:
        c_t, L = target_frame(target)
        tn = normalize(target, c_t, L)
    else:
        c_t, L, tn = frame
    norm = Normalizer(c_t, source_centroid(source, c_t), L)
    return Conditioned(norm, tn, normalize(source, norm.c_s, L))


def pad_cloud(x, size: int | None = None):
    """A normalised cloud bucket-padded for the solve: ``(padded, mask)`` for a Gaussians (to
    ``size`` rows, default :func:`bucket_size`), ``(x, None)`` otherwise."""
    if isinstance(x, Gaussians):
        return pad_gaussians(x, bucket_size(len(x)) if size is None else size)
    return x, None


_SHARED_FROM = 8192  # pair_sizes shares a class when both clouds hold at least this many rows


def pair_sizes(n_target: int, n_source: int) -> tuple[int, int]:
    """Padded row counts of a pair: one shared size class (the larger cloud's) when both hold
    at least 8,192 rows and their sizes are within 2x of each other, so a sequence of similar
    captures compiles one solve program per class rather than one per pair of classes; each
    cloud's own class otherwise (small pairs compile quickly and pay the padding per call)."""
    bt, bs = bucket_size(n_target), bucket_size(n_source)
    lo, hi = min(n_target, n_source), max(n_target, n_source)
    if lo >= _SHARED_FROM and hi <= 2 * lo:
        return (max(bt, bs),) * 2
    return bt, bs


def pad_pair(target, source):
    """``(target, target mask, source, source mask)`` padded by :func:`pair_sizes` (a cloud
    that is not a :class:`Gaussians` passes through with a ``None`` mask)."""
    if isinstance(target, Gaussians) and isinstance(source, Gaussians):
        nt, ns = pair_sizes(len(target), len(source))
        return pad_cloud(target, nt) + pad_cloud(source, ns)
    return pad_cloud(target) + pad_cloud(source)


def _points(x) -> np.ndarray | None:
    if isinstance(x, Gaussians):
        return np.asarray(x.means, np.float64)
    if isinstance(x, Frame):
        return None if x.point_cloud is None else np.asarray(x.point_cloud, np.float64)
    return np.asarray(x, np.float64)


def make_normalizer(target, source) -> Normalizer:
    """Centroids of both clouds and the target's RMS radius (1 for degenerate / absent clouds)."""
    c_t, L = target_frame(target)
    return Normalizer(c_t, source_centroid(source, c_t), L)


def target_frame(target) -> tuple[np.ndarray, float]:
    """``(c_t, L)``: the target's centroid and its RMS radius rounded to a power of two."""
    pt = _points(target)
    c_t = pt.mean(0) if pt is not None and len(pt) else np.zeros(3)
    L = float(np.sqrt(np.mean(np.sum((pt - c_t) ** 2, -1)))) if pt is not None and len(pt) else 1.0
    if not np.isfinite(L) or L <= 0:
        L = 1.0
    # a power of two: exact in floating point, and similar clouds get the same L, so rescaled
    # length parameters (static residual config) stay identical and reuse one compiled solve
    return c_t, float(2.0 ** np.round(np.log2(L)))


def source_centroid(source, c_t) -> np.ndarray:
    """The source's centroid (``c_t`` when it has no points)."""
    ps = _points(source)
    return ps.mean(0) if ps is not None and len(ps) else np.asarray(c_t)


def normalize(x, c, L):
    """Apply ``p -> (p - c) / L`` to a Gaussians (means, scales) / Frame point cloud / array.

    Host-side (numpy, float64 arithmetic, cast back to the input dtype), so calls at different
    sizes compile nothing before the bucket padding.
    """
    def move(a):
        a = np.asarray(a)
        return ((a.astype(np.float64) - np.asarray(c)) / L).astype(a.dtype)

    if isinstance(x, Gaussians):
        s = np.asarray(x.scales)
        scales = (s - np.log(L)).astype(s.dtype) if x.log_scales else (s / L).astype(s.dtype)
        return x.replace(means=move(x.means), scales=scales)
    if isinstance(x, Frame):
        return x if x.point_cloud is None else dataclasses.replace(x, point_cloud=move(x.point_cloud))
    return move(x)


def bucket_size(n: int) -> int:
    """Smallest size class >= n on a two-per-octave ladder (64, 96, 128, 192, 256, ...: 2^k and
    1.5 x 2^k). Padding stays under 50 % (about 20 % on average) and a sequence of clouds from
    15k to 44k rows falls in four classes, so it compiles four solve programs, not eight."""
    n = int(n)
    if n <= 64:
        return 64
    half = 1 << (int(n - 1).bit_length() - 1)  # the largest power of two below n
    return half * 3 // 2 if n <= half * 3 // 2 else half * 2


def pad_gaussians(g: Gaussians, size: int):
    """Pad ``g`` to ``size`` rows by repeating row 0; returns ``(padded, mask)`` as jax arrays.

    Padding runs on the host so only the bucketed shape ever reaches a compiled function.
    """
    padded, mask = pad_host(g, size, colors=True)
    return jax.tree_util.tree_map(to_device, padded), to_device(mask)


def pad_host(g: Gaussians, size: int, *, linear: bool = False, colors: bool = False):
    """``g`` padded to ``size`` rows by repeating row 0, as numpy, and its validity mask;
    geometry only (means, quats, scales, opacities) unless ``colors``; ``linear`` stores
    log-scales as linear scales. ``extras`` are dropped."""
    n = len(g)
    mask = np.arange(size) < n
    idx = np.concatenate([np.arange(n), np.zeros(size - n, int)]) if size > n else None

    def pad(a):
        if a is None:
            return None
        a = np.asarray(a)
        return a[idx] if idx is not None else a

    scales, log = pad(g.scales), g.log_scales
    if linear and log:
        scales, log = np.exp(scales), False
    return Gaussians(pad(g.means), pad(g.quats), scales, pad(g.opacities),
                     pad(g.colors) if colors else None, log, None), mask
