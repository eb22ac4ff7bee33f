"""Inputs, frames and keypoints of the feature registrars (private to
:mod:`splatreg.init.features`, whose module docstring describes the pipeline).

Host-side shell code: validated clouds, the normalised frames, auto-sized voxel keypoints padded
to a few bucket sizes (one compiled program per bucket), their normals and FPFH descriptors
(the neighbour search of the refine stages is fitted later, by
:mod:`splatreg.init.stages`).
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from splatreg.core.device import to_device
from splatreg.core.conditioning import bucket_size
from splatreg.init.overlap_icp import Cloud
from splatreg.core.validation import host_points
from splatreg.geometry.fpfh import fpfh_features
from splatreg.geometry.normals import estimate_anchor_normals

_FPFH_RADIUS, _FPFH_MAX_NN, _NORMAL_KNN = 5.0, 100, 12  # in voxels / neighbours
_MIN_KEYPOINTS = 16
_FILL, _MAX_BUCKET = 0.88, 1536  # default keypoints: this fraction of a bucket, at most this


class FeaturesUnavailable(RuntimeError):
    """Descriptors could not be computed or matched (too few keypoints, degenerate geometry, no
    RANSAC consensus). ``register(init="fast")`` catches it and falls back to ``"global"``.
    ``stats`` holds the keypoint / correspondence counts reached before giving up."""

    def __init__(self, message: str, stats: dict | None = None):
        super().__init__(message)
        self.stats = dict(stats or {})



# --------------------------------------------------------------------------- inputs


def _as_points(x, name: str) -> np.ndarray:
    """Gaussians (means) / Frame (point_cloud) / array / torch tensor -> validated host array."""
    return np.asarray(host_points(x, name, min_points=3))


class _Frames(NamedTuple):
    """``x_n = (x - c) / L`` for each cloud; the prior scale is ``Lt / Ls``."""

    ct: np.ndarray
    Lt: float
    cs: np.ndarray
    Ls: float


def _frames(pt, ps, transform) -> _Frames:
    def centre_rms(p):  # on the (3, N) transpose: row reductions are the fast ones
        pT = np.asarray(p, np.float64).T.copy()
        c = pT.mean(1)
        return c, float(np.sqrt(np.mean(np.sum((pT - c[:, None]) ** 2, 0))))

    (ct, Lt), (cs, Ls) = centre_rms(pt), centre_rms(ps)
    for name, L in (("target", Lt), ("source", Ls)):
        if not L > 0:
            raise FeaturesUnavailable(f"{name}: degenerate cloud (all points coincide)")
    return _Frames(ct, Lt, cs, Ls if transform == "sim3" else Lt)


def _denormalise(R, t, s, fr: _Frames) -> np.ndarray:
    """Pose between the normalised clouds -> ``(4, 4)`` float64 between the inputs."""
    A = float(s) * fr.Lt / fr.Ls * np.asarray(R, np.float64)
    T = np.eye(4)
    T[:3, :3] = A
    T[:3, 3] = fr.ct + fr.Lt * np.asarray(t, np.float64) - A @ fr.cs
    return T


# --------------------------------------------------------------------------- keypoints


def voxel_downsample(points, voxel: float) -> np.ndarray:
    """Centroid of the points in every occupied voxel (grid anchored at the origin), sorted by
    voxel key; float64 NumPy ``(K, 3)``."""
    p = np.asarray(points, np.float64)
    if not voxel > 0:
        raise ValueError(f"voxel: expected > 0, got {voxel!r}")
    _, inv, cnt = np.unique(_voxel_keys(p, voxel), return_inverse=True, return_counts=True)
    out = np.stack([np.bincount(inv, weights=p[:, k], minlength=cnt.size) for k in range(3)], 1)
    return out / cnt[:, None]


def _auto_voxel(points: np.ndarray, n_keypoints: int):
    """Voxel giving about ``n_keypoints`` keypoints (surfaces: count ~ 1 / voxel^2), and the
    keypoints ``voxel_downsample(points, voxel)`` when the search already made them (else
    ``None``)."""
    p = np.asarray(points, np.float64)
    v = 0.05 * float(np.sqrt(np.mean(np.sum((p - p.mean(0)) ** 2, -1))))
    for _ in range(8):
        m = _voxel_count(p, v)
        if abs(m / n_keypoints - 1.0) < 0.03:
            return v, voxel_downsample(p, v)
        v *= math.sqrt(m / n_keypoints)
    return v, None


def _voxel_keys(p: np.ndarray, voxel: float) -> np.ndarray:
    """One int64 key per point: its voxel (grid anchored at the origin), x-major."""
    keys = np.floor(np.ascontiguousarray(p.T) / voxel).astype(np.int64)  # (3, N): fast rows
    keys -= keys.min(1, initial=0)[:, None]
    ext = keys.max(1, initial=0) + 1
    return (keys[0] * ext[1] + keys[1]) * ext[2] + keys[2]


def _voxel_count(p: np.ndarray, voxel: float) -> int:
    """Number of occupied voxels: ``len(voxel_downsample(p, voxel))`` without the centroids."""
    flat = np.sort(_voxel_keys(p, voxel))
    return int(flat.size and 1 + np.count_nonzero(flat[1:] != flat[:-1]))


def _default_keypoints(n_points: int) -> int:
    """About four points per keypoint voxel, at most ~1350 keypoints, and ~12 % below a bucket
    size (:func:`_bucket`) so that sampling jitter does not spill into the next bucket."""
    ladder = [b for k in range(8, 12) for b in (1 << k, 3 << (k - 1))]
    fits = [b for b in ladder if _FILL * b <= n_points / 4 and b <= _MAX_BUCKET]
    return max(_MIN_KEYPOINTS, int(_FILL * (max(fits) if fits else 1 << 8)))


def _bucket(m: int) -> int:
    """Padded keypoint counts: the solve's size-class ladder
    (:func:`splatreg.core.conditioning.bucket_size`: ``2^k`` or ``1.5 x 2^k``), at least 192."""
    return max(192, bucket_size(m))


def _radius_table(points, valid, radius):
    """``(B, 100)`` neighbour table of every keypoint among the valid ones: the nearest (at most
    ``_FPFH_MAX_NN``) within ``radius``, nearest first (ties: lower index first), the point
    itself excluded; empty slots point at the row itself and are masked; padded rows are empty.
    The same table as :func:`splatreg.geometry.fpfh.radius_neighbours` up to that width's
    padding. Concrete inputs: a host k-d tree query (:func:`_radius_table_host`, tested equal
    to the device scan, ties at the cap included); traced ones:
    the on-device brute force (:func:`_radius_table_device`). The two compute the squared
    distance each in its own code, so a neighbour within float rounding of the radius could
    be decided differently (never observed).
    """
    if any(isinstance(x, jax.core.Tracer) for x in (points, valid, radius)):
        return _radius_table_device(points, valid, radius)
    idx, mask = _radius_table_host(np.asarray(points), np.asarray(valid, bool),
                                   np.asarray(radius))
    return to_device(idx), to_device(mask)


def _radius_table_host(points: np.ndarray, valid: np.ndarray, radius, first=None):
    """:func:`_radius_table` through a host k-d tree (pykdtree in the points' dtype, else scipy's
    cKDTree): the nearest ``102`` valid keypoints of each valid one (itself, 100 and one
    sentinel), cut at ``radius``, itself dropped. A row whose sentinel ties the 100th
    neighbour (exact duplicates at the cap) is queried again with more neighbours, and rows
    holding tied distances are ordered by index, as the device table is. ``first``: that
    first query already made, ``(query, d2, nb)`` (:func:`_first_query`)."""
    b = points.shape[0]
    idx = np.repeat(np.arange(b, dtype=np.int32)[:, None], _FPFH_MAX_NN, 1)
    mask = np.zeros((b, _FPFH_MAX_NN), bool)
    vi = np.flatnonzero(valid)
    if vi.size < 2:
        return idx, mask
    query, d2, nb = _first_query(np.ascontiguousarray(points[vi])) if first is None else first
    r2 = np.asarray(radius, d2.dtype) * np.asarray(radius, d2.dtype)
    rows, k = np.arange(vi.size), nb.shape[1]
    while rows.size:
        sel, ok = _table_rows(d2, nb, rows, r2)
        idx[vi[rows]], mask[vi[rows]] = np.where(ok, vi[sel], vi[rows, None]), ok
        # a sentinel tied with the cap: a tied point may not have been returned
        tie = (k < vi.size) & (d2[:, -1] <= r2) & (d2[:, -1] == d2[:, -2])
        rows, k = rows[tie], min(2 * k, vi.size)
        if rows.size:
            d2, nb = query(rows, k)
    return idx, mask


def _first_query(p: np.ndarray):
    """``(query, d2, nb)``: the k-d tree query of :func:`_tree_query` over keypoints ``p`` and
    its first answer, the ``102`` nearest of every row (the radius table's; the normals'
    ``12``-NN lists are its first columns)."""
    query = _tree_query(p)
    d2, nb = query(np.arange(p.shape[0]), min(_FPFH_MAX_NN + 2, p.shape[0]))
    return query, d2, nb


def _tree_query(p: np.ndarray):
    """``query(rows, k) -> (d2, nb)``: squared distances and ids of the ``k`` nearest rows of
    ``p`` to ``p[rows]``, nearest first (:func:`splatreg.search.host.host_tree`)."""
    from splatreg.search.host import host_tree

    tree = host_tree(p)
    return lambda rows, k: tree(p[rows], k, squared=True)


def _table_rows(d2, nb, rows, r2):
    """``(ids, ok)`` ``(R, 100)`` of queried rows: their neighbours within ``r2``, nearest first
    (ties: lower id first), the row itself dropped, padded (``ok`` False) past the last."""
    keep = (d2 <= r2) & (nb != rows[:, None])
    tied = np.flatnonzero(((np.diff(d2, axis=1) == 0) & keep[:, 1:]).any(1))
    if tied.size:  # the tree's order among exactly tied distances is its own
        o = np.lexsort((nb[tied], d2[tied]), axis=-1)
        nb[tied], keep[tied] = (np.take_along_axis(a[tied], o, 1) for a in (nb, keep))
    if np.all(nb[:, 0] == rows):  # each row first (no duplicate point): the rest is a prefix
        sel, ok = nb[:, 1:_FPFH_MAX_NN + 1], keep[:, 1:_FPFH_MAX_NN + 1]
    else:  # drop the row itself and the cut, keeping the order: stable sort on "not kept"
        o = np.argsort(~keep, axis=1, kind="stable")[:, :_FPFH_MAX_NN]
        sel, ok = np.take_along_axis(nb, o, 1), np.take_along_axis(keep, o, 1)
    if sel.shape[1] < _FPFH_MAX_NN:  # fewer valid keypoints than the table's width
        w = _FPFH_MAX_NN - sel.shape[1]
        sel = np.concatenate([sel, np.zeros((sel.shape[0], w), sel.dtype)], 1)
        ok = np.concatenate([ok, np.zeros((ok.shape[0], w), bool)], 1)
    return sel, ok


@jax.jit
def _radius_table_device(points, valid, radius):
    """:func:`_radius_table` by exact brute force on device, in row blocks of 256 (keypoint
    clouds hold at most a few thousand points), with a fixed width so one compiled program
    serves every cloud of a bucket."""
    b = points.shape[0]
    rows = jnp.arange(b)
    r2 = radius * radius
    cols = tuple(points.T)  # (B,) per coordinate: dense (rows, B) differences, no axis of 3

    def block(xs):
        p, i, ok = xs
        d2 = sum((p[:, k, None] - cols[k][None, :]) ** 2 for k in range(3))
        keep = ok[:, None] & valid[None, :] & (d2 <= r2) & (i[:, None] != rows[None, :])
        neg, idx = jax.lax.top_k(jnp.where(keep, -d2, -jnp.inf), _FPFH_MAX_NN)
        mask = neg > -jnp.inf
        return jnp.where(mask, idx, i[:, None]).astype(jnp.int32), mask

    blk = 256
    pad = -b % blk
    xs = (jnp.pad(points, ((0, pad), (0, 0))), jnp.pad(rows, (0, pad)),
          jnp.pad(valid, (0, pad)))
    xs = jax.tree_util.tree_map(lambda x: x.reshape((-1, blk) + x.shape[1:]), xs)
    idx, mask = jax.lax.map(block, xs)
    return idx.reshape(-1, _FPFH_MAX_NN)[:b], mask.reshape(-1, _FPFH_MAX_NN)[:b]


class _Keys(NamedTuple):
    cloud: Cloud  # padded keypoints, normals, mask; index None until the stages fit one
    feats: jax.Array  # (B, 33)
    m: int  # real keypoints


def _voxel_keypoints(points_n: np.ndarray, voxel: float, kp=None) -> np.ndarray:
    """``voxel_downsample(points_n, voxel)`` (``kp`` if already made), checked for size."""
    kp = voxel_downsample(points_n, voxel) if kp is None else kp
    if kp.shape[0] < _MIN_KEYPOINTS:
        raise FeaturesUnavailable(f"only {kp.shape[0]} keypoints at voxel {voxel:.3g} (need "
                                  f"{_MIN_KEYPOINTS}); the cloud is too small or too sparse")
    return kp


def _keypoints(kp: np.ndarray, b: int, voxel: float, dtype, describe: bool = True) -> _Keys:
    """Normals and (with ``describe``) FPFH of keypoints ``kp``, padded to ``b`` rows
    (``feats`` is ``None`` without ``describe``). One host k-d tree query over the keypoints
    serves both: the normals' 12-NN lists are the first columns of the FPFH radius table's
    102-NN query."""
    m = kp.shape[0]
    kpd = np.ascontiguousarray(kp.astype(dtype))
    first = _first_query(kpd)
    normals = estimate_anchor_normals(kpd, knn=_NORMAL_KNN, neighbours=first[2][:, :_NORMAL_KNN])
    # padded rows sit on the first keypoint: masked everywhere (never a neighbour, never a
    # match), with a +z normal
    pad_n = np.broadcast_to(np.asarray([0.0, 0.0, 1.0], dtype), (b - m, 3))
    normals = to_device(np.concatenate([np.asarray(normals, dtype), pad_n]))
    valid = np.arange(b) < m
    pts = np.concatenate([kpd, np.repeat(kpd[:1], b - m, 0)])
    cloud = Cloud(to_device(pts), normals, to_device(valid), None)
    if not describe:
        return _Keys(cloud, None, m)
    idx, mask = _radius_table_host(pts, valid, _FPFH_RADIUS * voxel, first)
    return _Keys(cloud, fpfh_features(cloud.points, normals, to_device(idx), to_device(mask)),
                 m)


class _Prepared(NamedTuple):
    fr: _Frames
    voxel: float  # normalised units
    tn: np.ndarray  # normalised clouds (input dtype)
    sn: np.ndarray
    kt: _Keys
    ks: _Keys


def _prepare(target, source, transform, voxel, n_keypoints, describe: bool = True) -> _Prepared:
    """Points, frames, voxel (normalised units) and keypoints of both clouds."""
    pt, ps = _as_points(target, "target"), _as_points(source, "source")
    dtype = np.result_type(pt.dtype, ps.dtype)
    if n_keypoints is None:
        n_keypoints = _default_keypoints(len(pt))
    if int(n_keypoints) < _MIN_KEYPOINTS:
        raise ValueError(f"n_keypoints: expected >= {_MIN_KEYPOINTS}, got {n_keypoints!r}")
    fr = _frames(pt, ps, transform)
    tn = ((pt - fr.ct) / fr.Lt).astype(dtype)
    sn = ((ps - fr.cs) / fr.Ls).astype(dtype)
    kt = None
    if voxel is None:
        v, kt = _auto_voxel(tn, int(n_keypoints))
    elif not float(voxel) > 0:
        raise ValueError(f"voxel: expected > 0 (target units) or None, got {voxel!r}")
    else:
        v = float(voxel) / fr.Lt
    kt, ks = _voxel_keypoints(tn, v, kt), _voxel_keypoints(sn, v)
    # both clouds share one padded size, so every kernel compiles once per bucket
    b = _bucket(max(len(kt), len(ks)))
    # the two clouds' normals + FPFH are independent: the source's run in a second thread
    # (k-d tree queries and compiled kernels release the GIL; ~1.3x on two cores)
    with ThreadPoolExecutor(1, thread_name_prefix="splatreg-keypoints") as pool:
        src = pool.submit(_keypoints, ks, b, v, dtype, describe)
        keys_t = _keypoints(kt, b, v, dtype, describe)
        keys_s = src.result()
    return _Prepared(fr, v, tn, sn, keys_t, keys_s)


