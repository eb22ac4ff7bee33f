"""Global (basin-finding) initialisation: a super-Fibonacci SO(3) sweep of vmapped trimmed ICP.

:func:`global_align` finds the SE(3)/Sim(3) transform taking a source cloud onto a target cloud
from *any* relative rotation, without features, as the seed a local solver (the LM of
:func:`splatreg.pipelines.register.register`) polishes. It **assumes full overlap**: both clouds sample the same
object (independent samplings, noise and a few percent of outliers are fine; a crop is not --
use ``init="features"`` for partial overlap).

How it works (one compiled call, whose shapes depend on the sample sizes, never the clouds'):

1. *Normalise* (host). Each cloud is centred on a trimmed centroid (the mean of the 90 % of its
   points nearest the current centre, iterated) and divided by a robust radius (the median
   distance to that centre). The target radius is the working unit; for ``transform="sim3"`` the
   source is divided by its own radius, so the ratio of the radii is the initial scale.
2. *Subsample* (host, seeded): ``refine_samples`` points per cloud, the first ``n_samples`` of
   which feed the sweep.
3. *Lookup tables.* Nearest neighbours come from a ``grid^3`` voxel table over each normalised
   sample: every cell stores the ``k_nn`` sample points nearest its centre, and a query takes
   the closest of its cell's candidates. This is an *approximate* search -- a seed does not need
   exact matches, and the LM that follows re-finds exact ones -- that costs a gather per query
   instead of a scan of the sample, which is what makes hundreds of candidates affordable on CPU.
4. *Sweep.* ``n_rotations`` super-Fibonacci rotations (:func:`super_fibonacci_quaternions`), at
   the aligned centroids, each run ``icp_iters`` trimmed point-to-point ICP steps (Kabsch on the
   best ``trim`` fraction of the source-to-target matches, scale held), all at once under
   ``jax.vmap``, scored by the symmetric trimmed RMS distance.
5. *Refine.* The ``n_refine`` best candidates at least ``gap_deg`` apart in rotation run
   ``refine_iters`` Gauss-Newton steps of symmetric (source-to-target and target-to-source)
   trimmed point-to-plane ICP on the full samples, with PCA normals of each sample; Sim(3) also
   solves the scale (the symmetric terms keep it from collapsing). Point-to-plane lets the
   samples slide along the surface, so independent samplings converge to the surface fit, not
   the sampling pattern.
6. *Decide.* Each refined candidate gets the per-match cost ``c = (n . e)^2 + point_weight |e|^2``
   (``e`` the match error: point-to-plane plus a light point term, which sees in-plane turns of
   flat parts) and the score ``sqrt(mean(min(c, tau^2)))`` over *all* its symmetric matches,
   ``tau = tau_factor x`` the best trimmed RMS. Unlike a trimmed score it keeps the few points
   that tell near-symmetric poses apart (a bump present in one pose only), while a gross outlier
   adds the same ``tau^2`` to every candidate. The best one is returned; the runner-up is the
   best refined candidate more than ``gap_deg`` away in rotation, and a runner-up within
   ``ambiguity_ratio`` of the best sets ``info["ambiguous"]`` (the geometry does not determine
   the pose, e.g. a body of revolution; a near-symmetric shape may be recovered and still be
   flagged, since its margin is a few percent).

Limits: full overlap is assumed. Flat (2D) clouds land in the right basin but only coarsely
(a few degrees: trimming drops the boundary matches that fix in-plane motion). Very small clouds
(tens of points) may not determine the pose at all; they then come back with a low
``info["confidence"]``, usually flagged ambiguous.

:func:`kabsch_umeyama` (weighted closed-form rigid / similarity fit) and
:func:`super_fibonacci_quaternions` are pure kernels, re-exported by :mod:`splatreg.functional`.
"""

from __future__ import annotations

import math
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from splatreg.core import lie
from splatreg.core.device import to_device
from splatreg.core.types import Gaussians, validate_gaussians
from splatreg.core.validation import check_option, host_points
from splatreg.init.ambiguity import decide, distinct_best, rotation_angle_cos
from splatreg.program_store import stored_program

__all__ = ["global_align", "kabsch_umeyama", "super_fibonacci_quaternions"]

# Super-Fibonacci constants (Alexa, "Super-Fibonacci Spirals", CVPR 2022): two irrational
# frequencies, sqrt(2) and the real root psi of psi^4 = psi + 4, chosen so that the two angle
# sequences are as independent as possible.
_PHI = math.sqrt(2.0)
_PSI = 1.533751168755204288118041

_TRANSFORMS = ("se3", "sim3")


# --------------------------------------------------------------------------- kernels


def super_fibonacci_quaternions(n: int, dtype=jnp.float32):
    """``n`` near-uniform unit quaternions (wxyz, ``w >= 0``) from a super-Fibonacci spiral.

    Sample ``i`` uses ``u = (i + 1/2) / n`` and the two angles ``a = 2 pi (i + 1/2) / sqrt(2)``,
    ``b = 2 pi (i + 1/2) / psi``; the point ``(sqrt(u) sin a, sqrt(u) cos a, sqrt(1-u) sin b,
    sqrt(1-u) cos b)`` lies on the 3-sphere. For a uniform point of the 3-sphere the squared norm
    of its first two coordinates is uniform on ``[0, 1]``, so stepping ``u`` evenly and the two
    angles by irrational fractions of a turn spreads the samples evenly by volume. Antipodal
    quaternions are one rotation, so the sample is mapped to the ``w >= 0`` hemisphere; the
    rotations stay uniform. ``n`` is static (a Python int): the samples are computed on the host
    in float64 and returned as a constant ``(n, 4)`` array of ``dtype`` (usable inside ``jit``).
    """
    n = int(n)
    if n < 1:
        raise ValueError(f"n: need at least 1 rotation, got {n}")
    s = np.arange(n, dtype=np.float64) + 0.5
    u = s / n
    r, rc = np.sqrt(u), np.sqrt(1.0 - u)
    a, b = (2.0 * math.pi / _PHI) * s, (2.0 * math.pi / _PSI) * s
    q = np.stack([r * np.sin(a), r * np.cos(a), rc * np.sin(b), rc * np.cos(b)], -1)
    return to_device(np.where(q[:, :1] < 0, -q, q), dtype)


def kabsch_umeyama(P, Q, w=None, *, with_scale: bool = False):
    """Closed-form ``(R, t, s)`` minimising ``sum_i w_i |s R p_i + t - q_i|^2`` (Kabsch / Umeyama).

    Args:
        P, Q: ``(..., N, 3)`` corresponding points (source ``p_i``, target ``q_i``); leading batch
            axes broadcast, so ``jax.vmap`` and plain batching both work.
        w: optional ``(..., N)`` non-negative weights; a boolean or 0/1 array is a row mask
            (zero-weight rows never contribute). ``None`` weighs every row 1.
        with_scale: solve the similarity scale ``s`` (Umeyama); otherwise ``s = 1`` (Kabsch).

    Returns:
        ``R (..., 3, 3)`` a proper rotation (``det R = +1``, the reflection case is corrected),
        ``t (..., 3)``, ``s (...)``, in the (float) dtype of ``P``. With zero total weight the
        result is the identity; when the weighted spread of ``P`` is zero to machine precision
        the scale is undetermined and returned as 1. Pure and jit / vmap safe; differentiable
        where the cross-covariance's singular values are distinct (the SVD's derivative is
        undefined at repeated ones).
    """
    check_option(with_scale, "with_scale", (True, False))
    P = jnp.asarray(P)
    Q = jnp.asarray(Q, P.dtype)
    w = jnp.ones(P.shape[:-1], P.dtype) if w is None else jnp.asarray(w).astype(P.dtype)
    tiny = jnp.finfo(P.dtype).tiny
    W = jnp.sum(w, -1)
    wn = w / jnp.maximum(W, tiny)[..., None]
    mp = jnp.einsum("...n,...nk->...k", wn, P)
    mq = jnp.einsum("...n,...nk->...k", wn, Q)
    Pc, Qc = P - mp[..., None, :], Q - mq[..., None, :]
    H = jnp.einsum("...n,...ni,...nj->...ij", wn, Qc, Pc)  # target x source cross-covariance
    U, S, Vt = jnp.linalg.svd(H)
    d = jnp.sign(jnp.linalg.det(U @ Vt))
    D = jnp.stack([jnp.ones_like(d), jnp.ones_like(d), jnp.where(d == 0, 1.0, d)], -1)
    R = (U * D[..., None, :]) @ Vt
    R = jnp.where((W > 0)[..., None, None], R, jnp.eye(3, dtype=P.dtype))
    if with_scale:
        var = jnp.einsum("...n,...n->...", wn, jnp.sum(Pc * Pc, -1))
        mag = jnp.einsum("...n,...n->...", wn, jnp.sum(P * P, -1))
        ok = (var > jnp.finfo(P.dtype).eps * mag + tiny) & (W > 0)
        s = jnp.where(ok, jnp.sum(S * D, -1) / jnp.where(ok, var, 1.0), 1.0)
    else:
        s = jnp.ones(W.shape, P.dtype)
    t = mq - s[..., None] * jnp.einsum("...ij,...j->...i", R, mp)
    return R, t, s


class _NNTable(NamedTuple):
    """Approximate nearest-neighbour lookup over a ``G^3`` voxel grid of ``points``."""

    points: jax.Array  # (M, 3)
    lo: jax.Array  # (3,) grid origin
    inv_h: jax.Array  # (3,) inverse cell edge per axis
    cand: jax.Array  # (G, G, G, k) int32: the k points nearest each cell centre


def _build_table(points, grid: int, k: int, chunk: int = 1024) -> _NNTable:
    """Grid over the points' 1-99 % box (+15 % margin); per cell the ``k`` nearest points."""
    lo = jnp.quantile(points, 0.01, axis=0)
    hi = jnp.quantile(points, 0.99, axis=0)
    margin = 0.15 * jnp.max(hi - lo)
    lo, hi = lo - margin, hi + margin
    h = (hi - lo) / grid
    ii = jnp.arange(grid, dtype=points.dtype) + 0.5
    centres = jnp.stack(jnp.meshgrid(ii, ii, ii, indexing="ij"), -1).reshape(-1, 3) * h + lo
    chunk = math.gcd(grid**3, chunk)
    p2 = jnp.sum(points * points, -1)

    def nearest(c):
        return lax.top_k(2.0 * c @ points.T - p2, k)[1]  # max of -|c-p|^2 + |c|^2

    cand = lax.map(nearest, centres.reshape(-1, chunk, 3)).astype(jnp.int32)
    return _NNTable(points, lo, 1.0 / h, cand.reshape(grid, grid, grid, k))


def _lookup(table: _NNTable, q):
    """``(..., 3)`` queries -> (squared distance, index) of the nearest of their cell's ``k``."""
    g = table.cand.shape[0]
    ijk = jnp.clip(jnp.floor((q - table.lo) * table.inv_h).astype(jnp.int32), 0, g - 1)
    c = table.cand[ijk[..., 0], ijk[..., 1], ijk[..., 2]]  # (..., k)
    d2 = jnp.sum((table.points[c] - q[..., None, :]) ** 2, -1)
    j = jnp.argmin(d2, -1)[..., None]
    return jnp.take_along_axis(d2, j, -1)[..., 0], jnp.take_along_axis(c, j, -1)[..., 0]


def _trim_weights(d2, trim, steps: int = 24):
    """0/1 weights keeping the ``trim`` fraction of smallest ``d2`` (last axis).

    The quantile is found by bisection on the count (``steps`` halvings of ``[0, max]``), which is
    far cheaper than a sort and exact to ``max / 2^steps``; ties at the threshold are all kept.
    """
    need = trim * d2.shape[-1]
    lo, hi = jnp.zeros(d2.shape[:-1], d2.dtype), jnp.max(d2, -1)

    def halve(_, c):
        lo, hi = c
        mid = 0.5 * (lo + hi)
        ok = jnp.sum(d2 <= mid[..., None], -1) >= need
        return jnp.where(ok, lo, mid), jnp.where(ok, mid, hi)

    thr = lax.fori_loop(0, steps, halve, (lo, hi))[1]
    return (d2 <= thr[..., None]).astype(d2.dtype)


# --------------------------------------------------------------------------- batched ICP


class _Pose(NamedTuple):
    R: jax.Array  # (3, 3)
    t: jax.Array  # (3,)
    s: jax.Array  # ()


def _match(pose: _Pose, P, Q, ttab: _NNTable, stab: _NNTable):
    """Symmetric matches: ``P`` (source) into the target table, ``Q`` (target) into the source
    table through the inverse pose; distances in target units."""
    df, jf = _lookup(ttab, pose.s * P @ pose.R.T + pose.t)
    dr, jr = _lookup(stab, ((Q - pose.t) @ pose.R) / pose.s)
    return df, jf, dr * pose.s**2, jr


def _icp(pose: _Pose, P, ttab: _NNTable, trim, iters: int):
    """``iters`` trimmed point-to-point ICP (Kabsch) steps of the source sample ``P`` into the
    target table, from ``pose`` (one candidate; the scale is held)."""

    def step(_, pose):
        df, jf = _lookup(ttab, pose.s * P @ pose.R.T + pose.t)
        R, t, _ = kabsch_umeyama(P, ttab.points[jf], _trim_weights(df, trim))
        return _Pose(R, t, pose.s)

    return lax.fori_loop(0, iters, step, pose)


def _score(pose: _Pose, P, Q, ttab, stab, trim):
    """Symmetric trimmed RMS point distance of one candidate (target units)."""
    df, _, dr, _ = _match(pose, P, Q, ttab, stab)
    wf, wr = _trim_weights(df, trim), _trim_weights(dr, trim)
    return jnp.sqrt((jnp.sum(wf * df) + jnp.sum(wr * dr)) / (jnp.sum(wf) + jnp.sum(wr)))


def _normals(points, k: int = 12):
    """PCA normals ``(S, 3)`` of a sample from its ``k`` nearest sample points (brute force)."""
    p2 = jnp.sum(points * points, -1)
    nb = points[lax.top_k(2.0 * points @ points.T - p2[None, :], k)[1]]  # (S, k, 3)
    c = nb - jnp.mean(nb, 1, keepdims=True)
    return jnp.linalg.eigh(jnp.einsum("ski,skj->sij", c, c))[1][..., 0]


def _surface_terms(pose: _Pose, P, Q, Np, Nq, ttab, stab, trim):
    """Symmetric matches for the refinement: trim weights ``w``, errors ``e = x - y``, moved
    source points ``x`` and normals ``n`` (target frame), each ``(2S, ...)``.

    Forward: ``x = s R p + t``, ``y`` its target match with that match's normal. Reverse:
    ``y = q``, ``x`` the moved source match of ``q`` with the source normal rotated into the
    target frame.
    """
    df, jf, dr, jr = _match(pose, P, Q, ttab, stab)
    move = lambda a: pose.s * a @ pose.R.T + pose.t  # noqa: E731
    x = jnp.concatenate([move(P), move(stab.points[jr])])
    y = jnp.concatenate([ttab.points[jf], Q])
    n = jnp.concatenate([Nq[jf], Np[jr] @ pose.R.T])
    w = jnp.concatenate([_trim_weights(df, trim), _trim_weights(dr, trim)])
    return w, x - y, x, n


def _surface_cost(e, n, eps):
    """Per-match cost ``(n . e)^2 + eps |e|^2``: point-to-plane plus a light point-to-point term
    (which sees the in-plane shifts and turns of flat parts that a plane cannot)."""
    return jnp.sum(n * e, -1) ** 2 + eps * jnp.sum(e * e, -1)


def _surface_icp(pose: _Pose, P, Q, Np, Nq, ttab, stab, trim, scale_dof, iters: int):
    """``iters`` damped Gauss-Newton steps on the trimmed symmetric point-to-plane residual.

    Point-to-plane lets independent samplings slide along the surface, so the fit converges to
    the surface rather than to the sampling pattern (a point-to-point term would pull the fit
    towards matching sample densities, which biases weakly determined rotations). The update is
    a left perturbation ``x -> e^sigma Exp(omega) x + v`` of the moved points (Jacobian rows
    ``[n, x cross n, n . x]``), applied as ``s <- e^sigma s``, ``R <- Exp(omega) R``,
    ``t <- e^sigma Exp(omega) t + v``. ``scale_dof`` (traced: 1 for Sim(3), 0 for SE(3)) switches
    the ``sigma`` column on or off, so both transforms share one program.
    """

    def step(_, pose):
        w, e, x, n = _surface_terms(pose, P, Q, Np, Nq, ttab, stab, trim)
        J = jnp.concatenate([n, jnp.cross(x, n), scale_dof * jnp.sum(n * x, -1, keepdims=True)],
                            -1)
        H = J.T @ (w[:, None] * J)
        H = H + (1e-6 + 1e-4 * jnp.trace(H) / 7.0) * jnp.eye(7, dtype=H.dtype)
        d = -jnp.linalg.solve(H, J.T @ (w * jnp.sum(n * e, -1)))
        dR, ds = lie.so3_exp(d[3:6]), jnp.exp(scale_dof * d[6])
        return _Pose(dR @ pose.R, ds * dR @ pose.t + d[:3], ds * pose.s)

    return lax.fori_loop(0, iters, step, pose)


def _surface_scores(pose: _Pose, P, Q, Np, Nq, ttab, stab, trim, eps):
    """``(trimmed RMS, per-match cost)`` of the symmetric :func:`_surface_cost` terms."""
    w, e, _, n = _surface_terms(pose, P, Q, Np, Nq, ttab, stab, trim)
    c = _surface_cost(e, n, eps)
    return jnp.sqrt(jnp.sum(w * c) / jnp.sum(w)), c


@stored_program(name="splatreg.init.global_sweep._sweep")
def _sweep(tgt, src, quats, trim, cos_gap, tau_factor, eps, scale_dof, *, n_coarse, grid, k_nn,
           icp_iters, refine_iters, n_refine):
    """The compiled sweep on normalised samples ``tgt``, ``src`` (``(S, 3)`` each); every float
    option is traced, so SE(3) and Sim(3) (``scale_dof`` 0 / 1) share one program."""
    ttab, stab = _build_table(tgt, grid, k_nn), _build_table(src, grid, k_nn)
    n = quats.shape[0]
    init = _Pose(lie.quat_to_rotmat(quats), jnp.zeros((n, 3), tgt.dtype), jnp.ones(n, tgt.dtype))
    P1, Q1 = src[:n_coarse], tgt[:n_coarse]
    coarse = jax.vmap(lambda p: _icp(p, P1, ttab, trim, icp_iters))(init)
    coarse_score = jax.vmap(lambda p: _score(p, P1, Q1, ttab, stab, trim))(coarse)
    # the best (lowest-scored) candidates pairwise apart in rotation
    idx, _ = distinct_best(coarse.R, jnp.zeros((n, 3), tgt.dtype), -coarse_score, n_refine,
                           cos_gap)
    Np, Nq = _normals(src), _normals(tgt)

    def refine(pose):
        pose = _surface_icp(pose, src, tgt, Np, Nq, ttab, stab, trim, scale_dof, refine_iters)
        return pose, _surface_scores(pose, src, tgt, Np, Nq, ttab, stab, trim, eps)

    fine, (rmse, cost) = jax.vmap(refine)(jax.tree_util.tree_map(lambda a: a[idx], coarse))
    tau = tau_factor * jnp.min(rmse)
    score = jnp.sqrt(jnp.mean(jnp.minimum(cost, tau * tau), -1))
    best = jnp.argmin(score)
    cos_b = rotation_angle_cos(fine.R, fine.R[best])
    other = jnp.where(cos_b < cos_gap, score, jnp.inf)
    runner = jnp.argmin(other)
    return dict(R=fine.R, t=fine.t, s=fine.s, score=score, rmse=rmse, tau=tau, best=best,
                runner_score=other[runner], runner_cos=cos_b[runner], coarse_score=coarse_score,
                seeds=idx)


# --------------------------------------------------------------------------- shell


def _as_points(x, name: str) -> np.ndarray:
    """Gaussians (their means) or an ``(N, 3)`` float array -> validated host array."""
    if isinstance(x, Gaussians):
        validate_gaussians(x, name)
    return np.asarray(host_points(x, name, min_points=3))


def _robust_frame(x: np.ndarray, rng, keep: float = 0.9, iters: int = 3, cap: int = 65536):
    """Trimmed centroid (mean of the ``keep`` fraction nearest the current centre, iterated) and
    the median distance to it, in float64 (on a seeded subsample of ``cap`` rows if larger)."""
    x = np.asarray(x if x.shape[0] <= cap else _sample(x, cap, rng), np.float64)
    c = x.mean(0)
    for _ in range(iters):
        d = np.linalg.norm(x - c, axis=1)
        c = x[d <= np.quantile(d, keep)].mean(0)
    return c, float(np.median(np.linalg.norm(x - c, axis=1)))


def _sample(x: np.ndarray, size: int, rng) -> np.ndarray:
    """``size`` rows drawn without replacement (with replacement when there are fewer)."""
    return x[rng.choice(x.shape[0], size, replace=x.shape[0] < size)]


def _check_options(transform, n_rotations, n_samples, refine_samples, trim, n_refine):
    if transform not in _TRANSFORMS:
        raise ValueError(f"transform: expected one of {_TRANSFORMS}, got {transform!r}")
    if int(n_rotations) < 1:
        raise ValueError(f"n_rotations: need at least 1, got {n_rotations}")
    if not 3 <= int(n_samples) <= int(refine_samples):
        raise ValueError(f"n_samples: need 3 <= n_samples <= refine_samples, got {n_samples} "
                         f"and refine_samples={refine_samples}")
    if not 0.0 < float(trim) <= 1.0:
        raise ValueError(f"trim: expected a fraction in (0, 1], got {trim}")
    if not 1 <= int(n_refine) <= int(n_rotations):
        raise ValueError(f"n_refine: need 1 <= n_refine <= n_rotations, got {n_refine}")


def global_align(target_points, source_points, *, transform: str = "se3",
                 n_rotations: int = 512, n_samples: int = 128, refine_samples: int = 1024,
                 icp_iters: int = 20, refine_iters: int = 15, n_refine: int = 8,
                 trim: float = 0.8, gap_deg: float = 25.0, ambiguity_ratio: float = 1.05,
                 tau_factor: float = 3.0, point_weight: float = 0.1, grid: int = 32,
                 k_nn: int = 4, seed: int = 0):
    """Blind SE(3)/Sim(3) basin search: super-Fibonacci rotation sweep + batched trimmed ICP.

    Returns ``(T, info)``: ``T`` the ``(4, 4)`` transform taking SOURCE points into the TARGET
    frame (``[[s R, t], [0, 1]]``, the convention of :func:`splatreg.pipelines.register.register`)
    as a float64 ``numpy`` array, the type every ``splatreg.init`` registrar returns
    (:func:`~splatreg.init.features.feature_align` and the others); the sweep itself runs in the
    inputs' float dtype. It is a seed for a local solver, typically within a degree of the truth
    under noise and outliers. **Assumes full overlap**; the algorithm is in the module docstring.
    Deterministic for a given ``seed``; the compiled program is reused for any cloud sizes with
    the same options and dtype.

    Args:
        target_points, source_points: ``Gaussians`` (their ``means`` are used) or ``(N, 3)``
            float arrays (NumPy, JAX, or torch on any device), at least 3 points each.
        transform: ``"se3"`` (scale 1) or ``"sim3"`` (scale from the ratio of robust radii,
            then solved in the refinement).
        n_rotations: super-Fibonacci candidates swept.
        n_samples: points per cloud each sweep candidate uses.
        refine_samples: points per cloud for the lookup tables, normals and refinement.
        icp_iters: point-to-point ICP steps per sweep candidate.
        refine_iters: point-to-plane Gauss-Newton steps per refined candidate.
        n_refine: distinct best sweep candidates that are refined.
        trim: fraction of matches (per direction) kept by the trimmed ICP steps and RMS.
        gap_deg: rotations closer than this count as one basin.
        ambiguity_ratio: ``info["ambiguous"]`` when runner-up score <= ratio x best score.
        tau_factor: truncation of the deciding score, in multiples of the best trimmed RMS.
        point_weight: weight of the point-to-point term next to point-to-plane in the deciding
            score (it tells apart in-plane turns of flat parts).
        grid, k_nn: lookup-table cells per axis and candidates kept per cell.
        seed: seeds the subsampling.

    ``info`` (Python scalars / NumPy arrays; distances in target units): ``score`` (the winner's
    truncated point-to-plane RMS), ``rmse`` (its trimmed point-to-plane RMS), ``runner_up_score``
    (best distinct basin; ``inf`` when all refined candidates agree), ``rotation_gap_deg``
    (winner to runner-up, ``nan`` without one), ``ambiguous``, ``confidence`` (the margin
    ``1 - score / runner_up_score`` in ``[0, 1]``), ``scale``, ``initial_scale``,
    ``n_candidates``, ``n_samples`` (sweep, refine), ``hypotheses`` ``(n_refine, 4, 4)`` and
    ``hypothesis_scores`` (every refined candidate), ``time_s`` (wall time of the call,
    including compilation the first time a configuration is seen).

    Raises:
        ValueError: an empty, too small (< 3 points) or degenerate cloud, non-finite values,
            wrong shapes or dtypes, or an option out of range; the message names it.
    """
    t_start = time.perf_counter()
    _check_options(transform, n_rotations, n_samples, refine_samples, trim, n_refine)
    tgt = _as_points(target_points, "target_points")
    src = _as_points(source_points, "source_points")
    dtype = jax.dtypes.canonicalize_dtype(jnp.result_type(tgt.dtype, src.dtype))
    rng = np.random.default_rng(seed)
    (ct, rt), (cs, rs) = _robust_frame(tgt, rng), _robust_frame(src, rng)
    for name, r in (("target_points", rt), ("source_points", rs)):
        if not r > 0:
            raise ValueError(f"{name}: degenerate cloud (at least half the points coincide)")
    rs_unit = rs if transform == "sim3" else rt
    tn = (_sample(tgt, int(refine_samples), rng) - ct) / rt
    sn = (_sample(src, int(refine_samples), rng) - cs) / rs_unit
    out = _sweep(to_device(tn, dtype), to_device(sn, dtype),
                 super_fibonacci_quaternions(int(n_rotations), dtype),
                 to_device(trim, dtype), to_device(math.cos(math.radians(gap_deg)), dtype),
                 to_device(tau_factor, dtype), to_device(point_weight, dtype),
                 to_device(transform == "sim3", dtype),
                 n_coarse=int(n_samples), grid=int(grid), k_nn=int(k_nn),
                 icp_iters=int(icp_iters), refine_iters=int(refine_iters),
                 n_refine=int(n_refine))
    out = jax.tree_util.tree_map(np.asarray, out)
    hyps = _denormalise(out["R"], out["t"], out["s"], ct, rt, cs, rs_unit)
    info = _diagnostics(out, hyps, rt, ambiguity_ratio)
    info.update(initial_scale=rt / rs_unit, n_candidates=int(n_rotations),
                n_samples=(int(n_samples), int(refine_samples)))
    info["time_s"] = time.perf_counter() - t_start
    return hyps[int(out["best"])], info


def _diagnostics(out: dict, hyps: np.ndarray, unit: float, ambiguity_ratio: float) -> dict:
    """Winner / runner-up diagnostics from the compiled sweep's outputs (host side)."""
    b = int(out["best"])
    score, runner = float(out["score"][b]) * unit, float(out["runner_score"]) * unit
    gap = math.degrees(math.acos(float(np.clip(out["runner_cos"], -1.0, 1.0))))
    ambiguous, confidence = decide(score, runner, ambiguity_ratio)
    return dict(
        score=score, rmse=float(out["rmse"][b]) * unit, runner_up_score=runner,
        rotation_gap_deg=gap if np.isfinite(runner) else float("nan"),
        ambiguous=ambiguous, confidence=confidence,
        scale=lie.host_scale(hyps[b]),
        hypotheses=hyps, hypothesis_scores=np.asarray(out["score"], np.float64) * unit,
    )


def _denormalise(R, t, s, ct, rt, cs, rs_unit) -> np.ndarray:
    """Poses between normalised clouds -> ``(K, 4, 4)`` float64 transforms between the inputs.

    ``(x_t - ct) / rt = s R (x_s - cs) / rs_unit + t`` gives
    ``x_t = S R x_s + (ct + rt t - S R cs)`` with ``S = s rt / rs_unit``.
    """
    R, t = np.asarray(R, np.float64), np.asarray(t, np.float64)
    S = np.asarray(s, np.float64) * rt / rs_unit
    T = np.tile(np.eye(4), (R.shape[0], 1, 1))
    T[:, :3, :3] = S[:, None, None] * R
    T[:, :3, 3] = ct + rt * t - np.einsum("kij,j->ki", T[:, :3, :3], cs)
    return T
