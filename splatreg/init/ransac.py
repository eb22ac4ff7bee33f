"""Feature correspondences and RANSAC as vmapped hypothesis scoring (pure JAX kernels).

* :func:`match_features` — mutual nearest neighbours in descriptor space with Lowe's ratio test,
  computed in row blocks (``lax.scan``) so memory stays ``O(chunk x M)``; each block of the
  distance matrix serves both directions.
* :func:`ransac_hypotheses` — the whole RANSAC in one compiled call, no Python loop per
  hypothesis:

  1. *Draw* ``n_draw`` minimal samples (3 correspondences each) from one PRNG key, uniformly
     among the valid correspondences.
  2. *Prefilter* (:func:`edge_consistent`): a rigid map keeps the three pairwise edge lengths
     (``|l_src - l_tgt| <= edge_tol * max(l_src, l_tgt)``), a similarity scales all three by one
     factor (the ratios ``l_tgt / l_src`` agree within ``edge_tol`` and lie in ``scale_range``);
     every edge must also be at least ``min_edge`` long (no near-collinear / duplicate samples).
     The first ``n_hypotheses`` samples that pass are kept (static shapes: if fewer pass, the
     rest are scored ``-inf``).
  3. *Solve* Kabsch / Umeyama for every kept sample at once (:func:`kabsch3`: the same
     solution as :func:`splatreg.init.global_sweep.kabsch_umeyama`, in closed form for 3 points).
  4. *Score* every hypothesis against every valid correspondence in one batched call
     (:func:`score_hypotheses`, the truncated-quadratic MSAC score
     ``sum_c max(0, 1 - |s R p_c + t - q_c|^2 / eps^2)``, blocked over hypotheses).
  5. *Refit* the best one on its inliers (``refit_iters`` weighted Umeyama steps).

  Deterministic for a given key (same inputs, same key -> bit-identical outputs).
* :func:`distinct_best` — the ``n`` best hypotheses pairwise more than a rotation gap apart,
  the runner-up set the pipelines use to tell an ambiguous pose from a determined one.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
from jax import lax

from splatreg.init.ambiguity import distinct_best, rotation_angle_cos
from splatreg.init.global_sweep import kabsch_umeyama  # a pure kernel (jit / vmap-able)

__all__ = [
    "match_features", "edge_consistent", "kabsch3", "score_hypotheses", "ransac_hypotheses",
    "distinct_best", "rotation_angle_cos",
]


# --------------------------------------------------------------------------- correspondences


def _min_first(d, axis: int, ids):
    """Minimum of ``d`` along ``axis`` and the lowest of ``ids`` attaining it (plain min
    reductions: cheaper on CPU than a variadic argmin or a top-k)."""
    m = jnp.min(d, axis)
    hit = d == jnp.expand_dims(m, axis)
    return m, jnp.min(jnp.where(hit, ids, jnp.iinfo(jnp.int32).max), axis)


def _nn_both_ways(a, b, a_mask, b_mask, chunk: int):
    """One pass over ``(block, Mb)`` squared-distance blocks of ``a`` against ``b``: the two
    nearest valid ``b`` rows of every ``a`` row (indices, squared distances) and the nearest
    valid ``a`` row of every ``b`` row (ties: lowest index). Blocks are balanced
    (``ceil(Ma / ceil(Ma / chunk))`` rows), so no block is bigger than ``chunk``."""
    ma, mb = a.shape[0], b.shape[0]
    n_blocks = -(-ma // max(1, int(chunk)))
    rows = -(-ma // n_blocks)
    pad = n_blocks * rows - ma
    b2 = jnp.sum(b * b, -1)
    cols = jnp.arange(mb, dtype=jnp.int32)
    xs = (jnp.pad(a, ((0, pad), (0, 0))), jnp.pad(a_mask, (0, pad)),
          jnp.arange(n_blocks * rows, dtype=jnp.int32))
    xs = tuple(x.reshape((n_blocks, rows) + x.shape[1:]) for x in xs)

    def step(carry, blk):
        x, ok, rid = blk
        d2 = jnp.maximum(jnp.sum(x * x, -1)[:, None] + b2[None, :] - 2.0 * x @ b.T, 0.0)
        d_row = jnp.where(b_mask[None, :], d2, jnp.inf)
        d1, j = _min_first(d_row, 1, cols[None, :])
        d_2nd = jnp.min(jnp.where(cols[None, :] == j[:, None], jnp.inf, d_row), 1)
        bm, bi = _min_first(jnp.where(ok[:, None], d2, jnp.inf), 0, rid[:, None])
        better = bm < carry[0]  # strict: an earlier block keeps a tie
        carry = (jnp.where(better, bm, carry[0]), jnp.where(better, bi, carry[1]))
        return carry, (j, d1, d_2nd)

    init = (jnp.full((mb,), jnp.inf, a.dtype), jnp.zeros((mb,), jnp.int32))
    (_, back), (j, d1, d2) = lax.scan(step, init, xs)
    return j.reshape(-1)[:ma], d1.reshape(-1)[:ma], d2.reshape(-1)[:ma], back


@partial(jax.jit, static_argnames=("chunk",))
def match_features(feat_src, feat_tgt, src_mask=None, tgt_mask=None, ratio=0.9, *,
                   chunk: int = 1024):
    """Mutual-nearest-neighbour descriptor matches with a ratio test (jit-able kernel).

    Args:
      feat_src: ``(Ms, D)`` source descriptors; ``feat_tgt``: ``(Mt, D)`` target descriptors
        (``Mt >= 2``).
      src_mask, tgt_mask: optional ``(Ms,)`` / ``(Mt,)`` bool validity (padding ``False``);
        masked rows are never matched and never returned as a match.
      ratio: Lowe's ratio test on distances, ``d_1 / d_2 < ratio`` (traced; 1 disables it).
      chunk: source rows per block (static); memory is ``O(chunk x Mt)``. Each block of the
        distance matrix serves both directions (source -> target and target -> source).

    Returns ``(tgt_idx, valid, lowe)``: ``(Ms,)`` int32 nearest target row of every source row,
    ``(Ms,)`` bool ``mutual & ratio-test & masks``, and the ``(Ms,)`` distance ratio
    ``d_1 / d_2`` (0 where both are 0). Ties go to the lowest index.
    """
    ms, mt = feat_src.shape[0], feat_tgt.shape[0]
    sm = jnp.ones(ms, bool) if src_mask is None else jnp.asarray(src_mask, bool)
    tm = jnp.ones(mt, bool) if tgt_mask is None else jnp.asarray(tgt_mask, bool)
    j, d1, d2, back = _nn_both_ways(feat_src, feat_tgt, sm, tm, chunk)
    mutual = back[j] == jnp.arange(ms, dtype=jnp.int32)
    d1, d2 = jnp.sqrt(d1), jnp.sqrt(d2)
    lowe = jnp.where(d2 > 0, d1 / jnp.where(d2 > 0, d2, 1.0), 0.0)
    valid = sm & tm[j] & mutual & (lowe < ratio)
    return j, valid, lowe


# --------------------------------------------------------------------------- RANSAC pieces


def _edges(X):
    """``(..., 3, 3)`` triangles -> ``(..., 3)`` edge lengths (01, 12, 20)."""
    return jnp.linalg.norm(X - jnp.roll(X, -1, axis=-2), axis=-1)


def edge_consistent(P3, Q3, *, with_scale: bool, edge_tol, min_edge, scale_range=(0.0, jnp.inf)):
    """Pairwise edge-length prefilter of minimal samples (step 2 of the module docstring).

    ``P3``, ``Q3``: ``(..., 3, 3)`` source / target triangles. Returns ``(...)`` bool.
    """
    lp, lq = _edges(P3), _edges(Q3)
    long_enough = jnp.all(jnp.minimum(lp, lq) >= min_edge, -1)
    if with_scale:
        r = lq / jnp.where(lp > 0, lp, 1.0)
        rmin, rmax = jnp.min(r, -1), jnp.max(r, -1)
        ok = (rmin >= (1.0 - edge_tol) * rmax) & (rmin >= scale_range[0]) & (rmax <= scale_range[1])
    else:
        ok = jnp.all(jnp.abs(lp - lq) <= edge_tol * jnp.maximum(lp, lq), -1)
    return long_enough & ok


def _frame(a):
    """Orthonormal frames ``(..., 3, 3)`` (columns ``u, v, n``) of centred triangles ``a (..., 3,
    3)``: ``u`` along the longest vertex, ``n`` the plane normal; the identity for degenerate
    (collinear) ones."""
    n = jnp.cross(a[..., 1, :] - a[..., 0, :], a[..., 2, :] - a[..., 0, :])
    r2 = jnp.sum(a * a, -1)
    u = jnp.take_along_axis(a, jnp.argmax(r2, -1)[..., None, None], -2)[..., 0, :]
    nn, un = jnp.linalg.norm(n, axis=-1, keepdims=True), jnp.linalg.norm(u, axis=-1, keepdims=True)
    tiny = jnp.finfo(a.dtype).tiny
    ok = (nn > jnp.finfo(a.dtype).eps * un * un) & (un > tiny)
    n = jnp.where(ok, n / jnp.where(ok, nn, 1.0), jnp.asarray([0.0, 0.0, 1.0], a.dtype))
    u = jnp.where(ok, u / jnp.where(ok, un, 1.0), jnp.asarray([1.0, 0.0, 0.0], a.dtype))
    return jnp.stack([u, jnp.cross(n, u), n], -1)


def kabsch3(P3, Q3, *, with_scale: bool = False):
    """:func:`splatreg.init.global_sweep.kabsch_umeyama` of 3-point samples ``(..., 3, 3)`` in closed form
    (no SVD: several times faster batched on CPU).

    Centred triangles are planar, so with frames ``F_p``, ``F_q`` of their planes the
    cross-covariance is ``F_q diag(M, 0) F_p^T`` for a ``2 x 2`` ``M``; the best rotation maps
    plane to plane with the best in-plane rotation, or flips the plane over with the best
    in-plane reflection (also a proper rotation in 3-D), whichever scores higher (the two
    scores' maximum is ``M``'s nuclear norm, as the SVD solution's). Collinear samples get
    some rotation (they are never a sound hypothesis)."""
    mp, mq = jnp.mean(P3, -2), jnp.mean(Q3, -2)
    a, b = P3 - mp[..., None, :], Q3 - mq[..., None, :]
    Fa, Fb = _frame(a), _frame(b)
    ca = jnp.einsum("...ni,...ij->...nj", a, Fa[..., :2])  # in-plane coordinates (..., 3, 2)
    cb = jnp.einsum("...ni,...ij->...nj", b, Fb[..., :2])
    x, y, X, Y = ca[..., 0], ca[..., 1], cb[..., 0], cb[..., 1]
    m11, m12 = jnp.sum(X * x, -1), jnp.sum(X * y, -1)
    m21, m22 = jnp.sum(Y * x, -1), jnp.sum(Y * y, -1)
    c_rot, s_rot = m11 + m22, m21 - m12  # best rotation: angle atan2(s, c)
    c_ref, s_ref = m11 - m22, m12 + m21  # best reflection
    v_rot, v_ref = jnp.hypot(c_rot, s_rot), jnp.hypot(c_ref, s_ref)
    flip = v_ref > v_rot
    c, s_, v = (jnp.where(flip, c_ref, c_rot), jnp.where(flip, s_ref, s_rot),
                jnp.maximum(v_rot, v_ref))
    safe = jnp.where(v > 0, v, 1.0)
    cs, sn = jnp.where(v > 0, c / safe, 1.0), jnp.where(v > 0, s_ / safe, 0.0)
    # in-plane map in frame coordinates: rotation [[c, -s], [s, c]] or reflection
    # [[c, s], [s, -c]] (then the normal flips: det +1 overall)
    one, zero = jnp.ones_like(cs), jnp.zeros_like(cs)
    g = jnp.where(flip, -1.0, 1.0)
    Rp = jnp.stack([jnp.stack([cs, -g * sn, zero], -1),
                    jnp.stack([sn, g * cs, zero], -1),
                    jnp.stack([zero, zero, g * one], -1)], -2)
    R = Fb @ Rp @ jnp.swapaxes(Fa, -1, -2)
    if with_scale:
        var = jnp.sum(a * a, (-2, -1))
        ok = var > jnp.finfo(P3.dtype).eps * jnp.sum(P3 * P3, (-2, -1)) + jnp.finfo(P3.dtype).tiny
        s = jnp.where(ok, v / jnp.where(ok, var, 1.0), 1.0)
    else:
        s = jnp.ones(v.shape, P3.dtype)
    t = mq - s[..., None] * jnp.einsum("...ij,...j->...i", R, mp)
    return R, t, s


def score_hypotheses(R, t, s, P, Q, w, eps, *, block: int = 256):
    """MSAC scores and inlier counts of hypotheses over correspondences (batched kernel).

    Args:
      R ``(H, 3, 3)``, t ``(H, 3)``, s ``(H,)``: hypotheses ``x -> s R x + t``.
      P, Q: ``(C, 3)`` corresponding source / target points; ``w``: ``(C,)`` weights (0 for
        padding / invalid correspondences).
      eps: inlier distance (target units).
      block: hypotheses per block (static); memory is ``O(block x C)``.

    Returns ``(score (H,), inliers (H,))``: ``sum_c w_c max(0, 1 - d_c^2 / eps^2)`` and
    ``sum_c w_c [d_c < eps]``.

    The squared residuals come from one ``(H, 15) @ (15, C)`` product, expanding
    ``|s R p + t - q|^2 = s^2|p|^2 + |t|^2 + |q|^2 - 2 t.q + 2 s (R^T t).p - 2 s vec(R).vec(q p^T)``
    (clamped at 0); callers keep coordinates O(1) (the pipelines work in RMS-normalised frames)
    so the expansion loses nothing that matters at the inlier scale.
    """
    n = R.shape[0]
    blk = min(int(block), n)
    pad = (-n) % blk
    feat = jnp.concatenate([(Q[:, :, None] * P[:, None, :]).reshape(-1, 9), P, Q], -1).T
    p2, q2 = jnp.sum(P * P, -1), jnp.sum(Q * Q, -1)
    e2 = eps * eps

    def padded(a):
        return jnp.concatenate([a, jnp.repeat(a[-1:], pad, 0)]) if pad else a

    def one(xs):
        Rb, tb, sb = xs
        coef = jnp.concatenate([-2.0 * sb[:, None] * Rb.reshape(-1, 9),
                                2.0 * sb[:, None] * jnp.einsum("hji,hj->hi", Rb, tb),
                                -2.0 * tb], -1)
        d2 = (coef @ feat + (sb * sb)[:, None] * p2[None, :] + jnp.sum(tb * tb, -1)[:, None]
              + q2[None, :])
        d2 = jnp.maximum(d2, 0.0)
        return (jnp.sum(w * jnp.maximum(0.0, 1.0 - d2 / e2), -1), jnp.sum(w * (d2 < e2), -1))

    xs = tuple(padded(a).reshape((-1, blk) + a.shape[1:]) for a in (R, t, s))
    score, inl = lax.map(one, xs)
    return score.reshape(-1)[:n], inl.reshape(-1)[:n]


def _refit(R, t, s, P, Q, w, eps, iters: int, with_scale: bool):
    """Weighted Umeyama re-fits of one hypothesis on its inliers (``d < eps``)."""

    def step(_, pose):
        R, t, s = pose
        d2 = jnp.sum((s * P @ R.T + t - Q) ** 2, -1)
        wi = w * (d2 < eps * eps)
        R2, t2, s2 = kabsch_umeyama(P, Q, wi, with_scale=with_scale)
        ok = jnp.sum(wi) >= 3
        return (jnp.where(ok, R2, R), jnp.where(ok, t2, t), jnp.where(ok, s2, s))

    return lax.fori_loop(0, iters, step, (R, t, s))


@partial(jax.jit, static_argnames=("n_draw", "n_hypotheses", "with_scale", "refit_iters",
                                   "max_corr", "block"))
def ransac_hypotheses(key, P, Q, valid, eps, edge_tol=0.1, min_edge=0.0,
                      scale_range=(0.0, jnp.inf), *, n_draw: int = 16384,
                      n_hypotheses: int = 4096, with_scale: bool = False,
                      refit_iters: int = 3, max_corr: int | None = None, block: int = 256):
    """RANSAC over correspondences ``P[c] <-> Q[c]`` as one batched call (module docstring).

    Args:
      key: a JAX PRNG key (the only source of randomness).
      P, Q: ``(C, 3)`` source / target points of the candidate correspondences.
      valid: ``(C,)`` bool; invalid rows are never sampled and never score.
      eps: inlier distance in target units (traced).
      edge_tol, min_edge, scale_range: the prefilter (:func:`edge_consistent`; traced).
      n_draw, n_hypotheses: samples drawn / hypotheses solved and scored (static).
      with_scale: Umeyama similarity (Sim(3)) instead of Kabsch (SE(3)).
      refit_iters: inlier re-fits of the winner.
      max_corr: the valid correspondences are compacted to the first ``max_corr`` rows
        (static; ``None`` keeps all ``C``). Scoring costs ``O(n_hypotheses x max_corr)``, so a
        caller that knows the valid count passes a bound just above it; valid rows beyond it
        are dropped.
      block: hypotheses per scoring block (static).

    Returns a dict of arrays: ``R (H, 3, 3)``, ``t (H, 3)``, ``s (H,)``, ``score (H,)``
    (``-inf`` for samples that failed the prefilter), ``inliers (H,)``, ``n_pass`` (samples that
    passed, of ``n_draw``), ``best`` (argmax score) and the refitted winner ``R_best``,
    ``t_best``, ``s_best`` with its ``score_best`` / ``inliers_best``.
    """
    dtype = P.dtype
    valid = jnp.asarray(valid, bool)
    order = jnp.argsort(~valid, stable=True)[:max_corr]
    P, Q, valid = P[order], Q[order], valid[order]  # valid rows first
    n_valid = jnp.sum(valid)
    u = jax.random.uniform(key, (n_draw, 3), dtype)
    samp = jnp.clip(jnp.floor(u * n_valid).astype(jnp.int32), 0, jnp.maximum(n_valid - 1, 0))
    P3, Q3 = P[samp], Q[samp]
    ok = edge_consistent(P3, Q3, with_scale=with_scale, edge_tol=edge_tol, min_edge=min_edge,
                         scale_range=scale_range) & (n_valid >= 3)
    # the first n_hypotheses passing samples (a compaction: much cheaper than a sort on CPU);
    # the slots past the number that passed repeat sample 0 and score -inf
    keep = jnp.nonzero(ok, size=n_hypotheses, fill_value=0)[0]
    R, t, s = kabsch3(P3[keep], Q3[keep], with_scale=with_scale)
    w = valid.astype(dtype)
    score, inl = score_hypotheses(R, t, s, P, Q, w, eps, block=block)
    score = jnp.where(jnp.arange(n_hypotheses) < jnp.sum(ok), score, -jnp.inf)
    best = jnp.argmax(score)
    Rb, tb, sb = _refit(R[best], t[best], s[best], P, Q, w, eps, refit_iters, with_scale)
    sc_b, in_b = score_hypotheses(Rb[None], tb[None], sb[None], P, Q, w, eps, block=1)
    return dict(R=R, t=t, s=s, score=score, inliers=inl, n_pass=jnp.sum(ok), best=best,
                R_best=Rb, t_best=tb, s_best=sb, score_best=sc_b[0], inliers_best=in_b[0])
