"""Pose-graph kernels: the compiled joint SE(3)/Sim(3) solve behind ``bundle_register``.

Conventions (shared with :mod:`splatreg.core.lie`):

* ``poses`` ``(N, 4, 4)`` are absolute poses ``T_i`` taking splat ``i`` into the common frame.
* An edge ``k = (i, j)`` carries the measurement ``rel[k] = T_ij`` taking splat ``j`` into
  splat ``i``'s frame (``register(splats[i], splats[j]).T``), so a consistent pose set satisfies
  ``T_i @ T_ij == T_j``.
* The edge residual is the tangent vector

      ``e_k = Log(T_ij^-1 @ T_i^-1 @ T_j)``      (``[v, omega]`` for se(3), ``[v, omega, sigma]``
                                                 for sim(3)),

  zero exactly when the edge holds.
* Poses are updated by right perturbation ``T_i <- T_i @ Exp(delta_i)``. With
  ``E = T_ij^-1 T_i^-1 T_j`` the residual Jacobians are ``de/d(delta_j) = Jr^-1(e)`` and
  ``de/d(delta_i) = -Jr^-1(e) Ad(T_j^-1 T_i)``, with ``Jr^-1(e)`` the inverse right Jacobian
  (a Bernoulli series in ``ad(e)``, :func:`right_jacobian_inv`).

The solver (:func:`solve_pose_graph`) is damped Gauss-Newton with iteratively re-weighted least
squares (IRLS) on the per-edge residual norm, all inside one ``lax.while_loop``: each iteration
computes residuals and Jacobians for every edge at once, a robust weight per edge from the
kernel (Huber / Cauchy) at the scale ``c``, assembles the dense ``(N d) x (N d)`` normal
equations ``H = sum_k w_k J_k^T J_k + damping I``, ``b = sum_k w_k J_k^T e_k``, pins the
reference pose (its rows / columns become the identity, its update zero) and solves. The scale
``c`` is either fixed or ``1.4826 * median(||e_k||)`` recomputed every iteration (the MAD
estimate of the inlier spread), multiplied by a graduated factor ``2^max(0, K - t)`` at iteration
``t``: the first iterations are close to least squares and the kernel tightens to its final
scale over ``K`` steps, so a gross wrong edge is first located by the consensus of the rest and
then down-weighted (graduated non-convexity). The loop stops when ``||delta|| < tol`` (not
before the schedule has finished) or after ``max_iters`` iterations.

All functions are pure and jit / vmap-able. Only ``transform`` (the tangent size) is static:
the kernel choice, tolerances, damping, the scale, the schedule length, ``max_iters`` and
``ref`` are traced, so changing them never recompiles; ``max_iters=0`` evaluates the residuals
and weights at ``poses0`` without a step. The solve is a ``lax.while_loop``, so it is forward-
but not reverse-mode differentiable.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from splatreg.core import lie

__all__ = [
    "PoseGraphSolution", "edge_residuals", "edge_jacobians", "right_jacobian_inv", "tangent_ad",
    "robust_weights", "mad_scale",
    "solve_pose_graph",
]

ROBUST_KINDS = ("huber", "cauchy", "none")
_MAD = 1.4826


class PoseGraphSolution(NamedTuple):
    """Output of :func:`solve_pose_graph` (arrays; ``n_iters`` / ``converged`` 0-d)."""

    poses: jax.Array       # (N, 4, 4) optimised absolute poses
    residuals: jax.Array   # (E, d) final edge residuals e_k
    weights: jax.Array     # (E,) final IRLS weights (1 for robust="none"; 0 for masked edges)
    scale: jax.Array       # () final robust scale c (inf for robust="none")
    cost: jax.Array        # () 0.5 * sum_k w_k ||e_k||^2 at the final poses
    n_iters: jax.Array     # () Gauss-Newton iterations taken
    converged: jax.Array   # () ||delta|| < convergence_tol reached before max_iters


def _dof(transform: str) -> int:
    if transform not in ("se3", "sim3"):
        raise ValueError(f"transform: expected 'se3' or 'sim3', got {transform!r}")
    return 6 if transform == "se3" else 7


def _log(T, transform):
    return lie.se3_log(T) if transform == "se3" else lie.sim3_log(T)


def _exp(xi, transform):
    return lie.se3_exp(xi) if transform == "se3" else lie.sim3_exp(xi)


def _edge_error(poses, edge_i, edge_j, rel):
    """``E_k = T_ij^-1 T_i^-1 T_j`` for every edge, ``(E, 4, 4)``."""
    Ti, Tj = poses[edge_i], poses[edge_j]
    return lie.inverse(rel) @ lie.inverse(Ti) @ Tj


def edge_residuals(poses, edge_i, edge_j, rel, transform: str = "se3"):
    """Tangent residuals ``e_k = Log(T_ij^-1 T_i^-1 T_j)``, ``(E, d)``, of every edge.

    ``poses (N, 4, 4)``, integer ``edge_i, edge_j (E,)``, ``rel (E, 4, 4)`` with
    ``rel[k] = T_ij`` (``T_i @ T_ij ~ T_j``).
    """
    _dof(transform)
    return _log(_edge_error(poses, edge_i, edge_j, rel), transform)


def tangent_ad(xi):
    """Matrix ``ad(xi)`` of the Lie bracket, ``ad(a) b = [a, b]``: ``(..., d) -> (..., d, d)``.

    se(3) ``[v, w]``: ``[[W, V], [0, W]]``; sim(3) ``[v, w, s]``:
    ``[[W + s I, V, -v], [0, W, 0], [0, 0, 0]]`` (``W = hat(w)``, ``V = hat(v)``).
    """
    xi = jnp.asarray(xi)
    v, w = xi[..., :3], xi[..., 3:6]
    W, V, Z = lie.hat(w), lie.hat(v), jnp.zeros(xi.shape[:-1] + (3, 3), xi.dtype)
    if xi.shape[-1] == 6:
        return jnp.concatenate([jnp.concatenate([W, V], -1), jnp.concatenate([Z, W], -1)], -2)
    s, lead = xi[..., 6], xi.shape[:-1]
    z3, z1 = jnp.zeros(lead + (3, 1), xi.dtype), jnp.zeros(lead + (1, 7), xi.dtype)
    sI = s[..., None, None] * jnp.eye(3, dtype=xi.dtype)
    top = jnp.concatenate([W + sI, V, -v[..., None]], -1)
    mid = jnp.concatenate([Z, W, z3], -1)
    return jnp.concatenate([top, mid, z1], -2)


# Bernoulli numbers B_2k / (2k)! for k = 1..12 (B_1 / 1! = -1/2 is handled separately)
_BERNOULLI = (1 / 12, -1 / 720, 1 / 30240, -1 / 1209600, 1 / 47900160, -691 / 1307674368000,
              1 / 74724249600, -3617 / 10670622842880000, 43867 / 5109094217170944000,
              -174611 / 802857662698291200000, 77683 / 14101100039391805440000,
              -236364091 / 1693824136731743669452800000)


def right_jacobian_inv(xi):
    """Inverse right Jacobian ``Jr^-1(xi)`` of SE(3) / Sim(3) (``d`` = 6 / 7), ``(..., d, d)``.

    ``Log(Exp(xi) Exp(d)) = xi + Jr^-1(xi) d + O(d^2)``, evaluated as the Bernoulli series
    ``I + ad/2 + sum_k B_2k / (2k)! ad^2k`` of ``ad = ad(xi)`` up to ``ad^24`` (Horner in
    ``ad^2``; twelve small matmuls, no logarithm to differentiate). The series converges for
    rotation angles below ``2 pi`` (a logarithm's angle is at most ``pi``) and its truncation
    error shrinks like ``(theta / 2 pi)^26``: against autodiff of the logarithm it agrees to
    ~1e-15 at 1 rad, ~1e-12 at 2 rad and ~1e-7 at 3 rad. It only enters the Jacobian, never the
    residual, so the optimum itself is exact.
    """
    A = tangent_ad(xi)
    A2 = A @ A
    eye = jnp.eye(A.shape[-1], dtype=A.dtype)
    acc = _BERNOULLI[-1] * eye
    for c in _BERNOULLI[-2::-1]:
        acc = c * eye + A2 @ acc
    return eye + 0.5 * A + A2 @ acc


def edge_jacobians(poses, edge_i, edge_j, rel, transform: str = "se3"):
    """Right-perturbation Jacobians ``(J_i, J_j)``, each ``(E, d, d)``, of :func:`edge_residuals`.

    ``J_j = Jr^-1(e)`` and ``J_i = -Jr^-1(e) Ad(T_j^-1 T_i)`` (see the module docstring), with
    ``Jr^-1`` from :func:`right_jacobian_inv`.
    """
    return _jacobians(edge_residuals(poses, edge_i, edge_j, rel, transform), poses, edge_i,
                      edge_j, transform)


def _jacobians(e, poses, edge_i, edge_j, transform):
    Jj = right_jacobian_inv(e)
    Ad = lie.adjoint(lie.inverse(poses[edge_j]) @ poses[edge_i], transform)
    return -(Jj @ Ad), Jj


def mad_scale(norms, mask=None):
    """``1.4826 * median(norms)`` over the unmasked entries (the MAD inlier-spread estimate)."""
    norms = jnp.asarray(norms)
    if mask is not None:
        norms = jnp.where(mask, norms, jnp.nan)
    return _MAD * jnp.nanmedian(norms)


def robust_weights(norms, scale, robust: str = "huber"):
    """IRLS weights of residual norms ``r`` at kernel scale ``c``.

    Huber: ``min(1, c / r)``; Cauchy: ``1 / (1 + (r / c)^2)``; ``"none"``: 1. ``c <= 0`` (a
    perfectly consistent graph) gives weight 1 wherever ``r == 0`` and is otherwise floored at
    the dtype's tiny value.
    """
    if robust not in ROBUST_KINDS:
        raise ValueError(f"robust: expected one of {ROBUST_KINDS}, got {robust!r}")
    norms = jnp.asarray(norms)
    if robust == "none":
        return jnp.ones_like(norms)
    c = jnp.maximum(jnp.asarray(scale, norms.dtype), jnp.finfo(norms.dtype).tiny)
    if robust == "huber":
        return c / jnp.maximum(norms, c)
    return 1.0 / (1.0 + (norms / c) ** 2)


def _normal_equations(J_i, J_j, e, w, edge_i, edge_j, n: int):
    """Dense ``H (N d, N d)`` and ``b (N d,)`` of ``sum_k w_k |J_k delta + e_k|^2``."""
    d = e.shape[-1]
    wJi, wJj = w[:, None, None] * J_i, w[:, None, None] * J_j
    tr = lambda a: jnp.swapaxes(a, -1, -2)  # noqa: E731
    H = jnp.zeros((n, n, d, d), e.dtype)
    H = H.at[edge_i, edge_i].add(tr(wJi) @ J_i).at[edge_j, edge_j].add(tr(wJj) @ J_j)
    H = H.at[edge_i, edge_j].add(tr(wJi) @ J_j).at[edge_j, edge_i].add(tr(wJj) @ J_i)
    b = jnp.zeros((n, d), e.dtype)
    b = b.at[edge_i].add(jnp.einsum("kab,ka->kb", wJi, e)).at[edge_j].add(
        jnp.einsum("kab,ka->kb", wJj, e))
    return jnp.transpose(H, (0, 2, 1, 3)).reshape(n * d, n * d), b.reshape(n * d)


def _pin(H, b, ref, n: int, d: int, damping):
    """Damp, then replace the reference block by the identity (its update is then zero)."""
    keep = jnp.repeat(jnp.arange(n) != ref, d).astype(H.dtype)
    H = H + damping * jnp.eye(n * d, dtype=H.dtype)
    H = H * keep[:, None] * keep[None, :] + jnp.diag(1.0 - keep)
    return H, b * keep


def _weights(e, edge_mask, t, scale, kind, graduated_steps, prior):
    """IRLS weights (times each edge's ``prior`` weight) and the scale in force at iteration
    ``t``; ``kind`` is the traced index of the kernel in :data:`ROBUST_KINDS` (so one compiled
    solve serves all three)."""
    norms = jnp.linalg.norm(e, axis=-1)
    base = jnp.where(scale > 0, scale, mad_scale(norms, edge_mask))
    c = base * jnp.exp2(jnp.maximum(graduated_steps - t, 0).astype(e.dtype))
    w = jnp.select([kind == 0, kind == 1], [robust_weights(norms, c, "huber"),
                                            robust_weights(norms, c, "cauchy")],
                   jnp.ones_like(norms))
    c = jnp.where(kind == 2, jnp.asarray(jnp.inf, e.dtype), c)
    return w * edge_mask * prior, c


class _State(NamedTuple):
    poses: jax.Array
    t: jax.Array         # Gauss-Newton updates applied so far
    step: jax.Array      # norm of the last update
    done: jax.Array
    e: jax.Array         # residuals / weights / scale at ``poses`` (final once ``done``)
    w: jax.Array
    c: jax.Array


@partial(jax.jit, static_argnames=("transform",))
def _solve(poses0, edge_i, edge_j, rel, edge_mask, ref, kind, scale, max_iters, damping, tol,
           graduated_steps, prior, *, transform):
    n, d = poses0.shape[0], _dof(transform)
    dt = poses0.dtype
    tol = jnp.maximum(tol, 64 * jnp.finfo(dt).eps)  # smaller steps are rounding noise
    graduated_steps = jnp.where(kind == 2, 0, graduated_steps)  # no schedule without a kernel

    def body(s: _State):
        # one pass = residuals at the current poses, then either stop (reporting them) or step;
        # the residual is traced once, so the final diagnostics need no second copy of it
        stop = (s.t >= max_iters) | ((s.step < tol) & (s.t >= graduated_steps))
        e = edge_residuals(s.poses, edge_i, edge_j, rel, transform)
        w, c = _weights(e, edge_mask, jnp.where(stop, jnp.maximum(s.t, graduated_steps), s.t),
                        scale, kind, graduated_steps, prior)
        J_i, J_j = _jacobians(e, s.poses, edge_i, edge_j, transform)
        H, b = _normal_equations(J_i, J_j, e, w, edge_i, edge_j, n)
        H, b = _pin(H, b, ref, n, d, damping)
        delta = jnp.where(stop, 0.0, -jnp.linalg.solve(H, b)).reshape(n, d)
        poses = s.poses @ _exp(delta, transform)
        return _State(poses, s.t + jnp.where(stop, 0, 1), jnp.where(stop, s.step,
                      jnp.linalg.norm(delta)), stop, e, w, c)

    m = edge_i.shape[0]
    init = _State(poses0, jnp.zeros((), jnp.int32), jnp.asarray(jnp.inf, dt),
                  jnp.zeros((), bool), jnp.zeros((m, d), dt), jnp.zeros((m,), dt),
                  jnp.zeros((), dt))
    out = lax.while_loop(lambda s: ~s.done, body, init)
    cost = 0.5 * jnp.sum(out.w * jnp.sum(out.e * out.e, -1))
    conv = (out.step < tol) & (out.t >= graduated_steps)
    return PoseGraphSolution(out.poses, out.e, out.w, out.c, cost, out.t, conv)


def solve_pose_graph(poses0, edge_i, edge_j, rel, *, ref=0, transform: str = "se3",
                     robust: str = "huber", robust_scale=None, max_iters=30, damping=1e-6,
                     convergence_tol=1e-9, graduated_steps: int = 4, edge_mask=None,
                     edge_weights=None):
    """Jointly optimise absolute poses so every edge ``T_i @ T_ij ~ T_j`` holds (compiled).

    Args:
        poses0: ``(N, 4, 4)`` initial absolute poses (float32 or float64; the output follows).
        edge_i, edge_j: ``(E,)`` integer node indices of each edge (``i != j``).
        rel: ``(E, 4, 4)`` measurements ``T_ij`` (splat ``j`` into splat ``i``'s frame).
        ref: index of the pinned pose (kept exactly at its initial value; traced).
        transform: ``"se3"`` (6-dim tangent) or ``"sim3"`` (7-dim).
        robust: ``"huber"``, ``"cauchy"`` or ``"none"`` (plain least squares).
        robust_scale: kernel scale ``c`` (a positive float), or ``None`` for the per-iteration
            MAD estimate ``1.4826 * median(||e_k||)``.
        max_iters: Gauss-Newton iteration cap (traced).
        damping: Levenberg damping added to the normal equations' diagonal (traced).
        convergence_tol: stop when the stacked update norm ``||delta||`` drops below it
            (floored at ``64 eps`` of the dtype, ~1e-5 in float32, where steps are rounding).
        graduated_steps: length ``K`` of the graduated scale schedule ``c * 2^max(0, K - t)``;
            0 disables it. Ignored for ``robust="none"``.
        edge_mask: optional ``(E,)`` bool; masked edges (padding) contribute nothing.
        edge_weights: optional ``(E,)`` non-negative confidence of each edge (e.g. its
            estimated overlap), multiplying its IRLS weight; ``None`` = all 1.

    Returns:
        :class:`PoseGraphSolution`.
    """
    if robust not in ROBUST_KINDS:
        raise ValueError(f"robust: expected one of {ROBUST_KINDS}, got {robust!r}")
    poses0 = jnp.asarray(poses0)
    dt = poses0.dtype
    edge_i, edge_j = jnp.asarray(edge_i, jnp.int32), jnp.asarray(edge_j, jnp.int32)
    mask = jnp.ones(edge_i.shape, bool) if edge_mask is None else jnp.asarray(edge_mask, bool)
    scale = jnp.asarray(-1.0 if robust_scale is None else robust_scale, dt)
    prior = jnp.ones(edge_i.shape, dt) if edge_weights is None else jnp.asarray(edge_weights, dt)
    return _solve(poses0, edge_i, edge_j, jnp.asarray(rel, dt), mask, jnp.asarray(ref, jnp.int32),
                  jnp.asarray(ROBUST_KINDS.index(robust), jnp.int32), scale,
                  jnp.asarray(max_iters, jnp.int32), jnp.asarray(damping, dt),
                  jnp.asarray(convergence_tol, dt), jnp.asarray(graduated_steps, jnp.int32),
                  prior, transform=transform)
