"""The colour check of a registration: do the aligned Gaussians agree in colour?

Geometry alone does not always determine a pose: a flat or near-symmetric overlap fits a
180 deg flip as tightly as the truth, and on a trained splat's low-opacity floaters a wrong pose
can even fit tighter. Two captures of one scene agree in colour where they overlap, so the
colour of each aligned source Gaussian against its nearest target Gaussian tells a right pose
from a wrong one that geometry cannot.

:func:`colour_mismatch` is that agreement as one number. On the ``overlap`` fraction of source
rows nearest the target it takes the rank (Spearman) correlation of the paired colours, channel
by channel, and divides it by the same correlation of the target's Gaussians with their own
nearest neighbours; the mismatch is one minus that ratio: about 0 for a right pose (as
consistent as the target with itself), about 1 for pairs no better than chance. Ranks make it
blind to a change of exposure or white balance between the captures (any increasing map of each
channel). :func:`flag_colour_mismatch` marks a result above :data:`COLOUR_MISMATCH_MAX` as not
converged, saying why.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from splatreg.core.types import Gaussians, RegisterResult
from splatreg.geometry.sh import SH_C0
from splatreg.search.host import host_tree

__all__ = ["COLOUR_MISMATCH_MAX", "rgb_of", "colour_mismatch", "flag_colour_mismatch"]

COLOUR_MISMATCH_MAX = 0.15  # above this the aligned pairs' colours correlate clearly less than
# the target's own neighbours' (right poses measure -0.01 to 0.03 once polished)
_N_SOURCE = 4096  # source rows sampled for the check
_N_TARGET = 65536  # target rows the nearest neighbours are drawn from
_MIN_SPREAD = 1e-3  # target colours varying less than this (std): uninformative
_MIN_SELF = 0.1  # neighbours' colour correlation below this (colour is noise): uninformative


def rgb_of(g) -> np.ndarray | None:
    """``(N, 3)`` float64 base colour of a splat's Gaussians (RGB, or ``0.5 + C0 * f_dc`` of SH
    coefficients ``(N, K, 3)``), or ``None`` when it carries no colour."""
    if not isinstance(g, Gaussians) or g.colors is None:
        return None
    c = np.asarray(g.colors, np.float64)
    if c.ndim == 3:
        return 0.5 + SH_C0 * c[:, 0, :]
    return c if c.ndim == 2 and c.shape[1] == 3 else None


def _sample(n: int, k: int, rng) -> np.ndarray:
    return np.arange(n) if n <= k else np.sort(rng.choice(n, k, replace=False))


def _ranks(x: np.ndarray) -> np.ndarray:
    """Ordinal ranks of ``x`` (ties in order of appearance), as float64: one stable sort and
    its inverse permutation."""
    r = np.empty(x.shape[0], np.float64)
    r[np.argsort(x, kind="stable")] = np.arange(x.shape[0], dtype=np.float64)
    return r


def _rank_correlation(a: np.ndarray, b: np.ndarray) -> float:
    """Mean over colour channels of the Spearman correlation of ``a`` and ``b`` (``(n, 3)``);
    channels without spread in either are skipped (``nan`` when none is left)."""
    out = []
    for k in range(a.shape[1]):
        if np.ptp(a[:, k]) == 0 or np.ptp(b[:, k]) == 0:
            continue
        ra, rb = _ranks(a[:, k]), _ranks(b[:, k])
        ra -= ra.mean()
        rb -= rb.mean()
        out.append(float(ra @ rb / np.sqrt((ra @ ra) * (rb @ rb))))
    return float(np.mean(out)) if out else float("nan")


def colour_mismatch(target, source, T, overlap: float = 0.5, *, seed: int = 0) -> float | None:
    """How little the colours of ``source`` aligned by ``T`` (4x4, source -> target) agree with
    the target's, on the ``overlap`` fraction of source rows nearest the target (see the module
    docstring: about 0 for a right pose, about 1 for a wrong one). ``None`` when either splat
    has no colour, the target's colours barely vary (std below 1e-3) or do not agree between
    neighbours (rank correlation below 0.1), so colour cannot tell."""
    ct, cs = rgb_of(target), rgb_of(source)
    if ct is None or cs is None or len(ct) < 3 or len(cs) < 3 or not ct.std() > _MIN_SPREAD:
        return None
    rng = np.random.default_rng(seed)
    ti = _sample(len(ct), _N_TARGET, rng)
    si = _sample(len(cs), _N_SOURCE, rng)
    tp, ct = np.asarray(target.means, np.float64)[ti], ct[ti]
    T = np.asarray(T, np.float64)
    sp = np.asarray(source.means, np.float64)[si] @ T[:3, :3].T + T[:3, 3]
    query = host_tree(tp)
    d, j = (a[:, 0] for a in query(sp, 1))
    keep = np.argsort(d, kind="stable")[: max(3, int(np.clip(overlap, 0.05, 1.0) * len(si)))]
    probe = _sample(len(ti), _N_SOURCE, rng)
    _, jj = query(tp[probe], 2)
    self_ = _rank_correlation(ct[jj[:, 1]], ct[probe])
    if not self_ > _MIN_SELF:
        return None
    pair = _rank_correlation(ct[j[keep]], cs[si][keep])
    return float(1.0 - (pair if np.isfinite(pair) else 0.0) / self_)


def flag_colour_mismatch(res: RegisterResult, target, source) -> RegisterResult:
    """``res`` with ``info["colour_mismatch"]`` (:func:`colour_mismatch` at ``res.T`` on the
    solve's ``overlap_estimate``, 0.5 without one) and, above :data:`COLOUR_MISMATCH_MAX`,
    ``converged=False`` and ``info["colour_check"]`` saying why; ``res`` itself when the splats
    carry no usable colour."""
    m = colour_mismatch(target, source, res.T, res.info.get("overlap_estimate") or 0.5)
    if m is None:
        return res
    info = dict(res.info, colour_mismatch=m)
    if not m > COLOUR_MISMATCH_MAX:
        return dataclasses.replace(res, info=info)
    info.update(converged=False, colour_check=(
        f"the aligned Gaussians' colours agree less than the target's own neighbours' "
        f"(mismatch {m:.2f} > {COLOUR_MISMATCH_MAX}); the geometry fits, but the pose is "
        f"likely wrong"))
    return dataclasses.replace(res, converged=False, info=info)
